"""CPU share and RSS of the daemon over a simulated hour at the reference load.

Reference load: 4 accelerometer channels at 10 kHz (CAN FD frames of the drivers'
own encoder on python-can's virtual bus), GPS at 10 Hz (NMEA on a real pty). The
simulated tram is the 1 km `line` scenario with 4 channels, driven lap after lap
(`roughlog run --simulate --loop`) `--speedup` times faster than real time, for
`--minutes` of run time. The daemon is `edge.daemon.Daemon`, in this process with
the emulators; its CPU is the CPU time of its own threads (readers, pipeline,
storage, status), read from /proc/self/task/*/stat, so the emulators' threads are
not counted. CPU share at real-time pace = daemon CPU seconds / seconds of run.
RSS is the whole process's (daemon + emulators, whose buffers are allocated
before minute 1), at minute 1 and at the end of the run.

    python bench/daemon.py [--minutes 60] [--speedup 10] [--data-dir DIR]

Goals (issue 5): < 10 % of one core at real-time pace, RSS growth < 2 MB.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

EMULATOR_THREADS = ("hil-adc", "hil-gps", "sim-laps", "MainThread")


def rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def thread_cpu_s() -> dict[str, float]:
    """CPU time (user + system) per live Python thread name, s."""
    tick = os.sysconf("SC_CLK_TCK")
    by_tid = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[str, float] = {}
    for tid, name in by_tid.items():
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def lap_lines(scenario, lap: int, duration_s: float) -> list[tuple[float, str, int]]:
    """One lap's NMEA as plain tuples (computed in worker processes before the measurement)."""
    from edge.commands.run import _lap_gps_lines

    return [(x.receive_time_s, x.text, x.fix_index) for x in _lap_gps_lines(scenario, lap, duration_s)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="minutes of run time (default 60)")
    ap.add_argument("--speedup", type=float, default=10.0, help="times faster than real time (default 10)")
    ap.add_argument("--config", metavar="FILE", help="daemon TOML whose [storage]/[derivation]/... tables apply")
    ap.add_argument("--trace", action="store_true",
                    help="also print the Python allocations that grew most from minute 1 (tracemalloc; slower)")
    ap.add_argument("--data-dir", help="where the daemon writes (default: a temporary directory, removed)")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "roughlog-bench-simcache"),
                    help="simulation cache directory")
    args = ap.parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from edge.commands.run import SimulatedTram, load_simulated_run, simulated_config
    from edge.daemon import Daemon
    from sim.scenario import load_scenario

    base = load_scenario("line")
    ch = base.acquisition.channels[0]
    channels = tuple(dataclasses.replace(ch, axle_box=box, rail=rail)
                     for box, rail in (("1L", "left"), ("1R", "right"), ("2L", "left"), ("2R", "right")))
    scenario = dataclasses.replace(base, run=dataclasses.replace(base.run, name="line-4ch"),
                                   acquisition=dataclasses.replace(base.acquisition, channels=channels))
    t = time.monotonic()
    run = load_simulated_run(scenario, Path(args.cache))
    print(f"simulated run: {run.counts.shape[1]} channels x {run.sample_rate_hz:g} Hz, "
          f"{run.counts.shape[0] / run.true_sample_rate_hz:.1f} s per lap (ready in {time.monotonic() - t:.1f} s)")

    # Every lap's NMEA is synthesised before the measurement, in worker processes, so
    # that the emulators allocate nothing while the daemon's RSS is watched.
    from concurrent.futures import ProcessPoolExecutor
    from types import SimpleNamespace

    lap_s = run.counts.shape[0] / run.true_sample_rate_hz
    n_laps = int(args.minutes * 60.0 / lap_s) + 2
    t = time.monotonic()
    with ProcessPoolExecutor(max_workers=2) as pool:
        laps = list(pool.map(lap_lines, [scenario] * (n_laps - 1), range(1, n_laps), [lap_s] * (n_laps - 1)))
    laps_ns = {k + 1: [SimpleNamespace(receive_time_s=a, text=b, fix_index=c) for a, b, c in lines]
               for k, lines in enumerate(laps)}
    del laps
    print(f"NMEA of {n_laps} laps synthesised in {time.monotonic() - t:.0f} s")

    data_dir = Path(args.data_dir) if args.data_dir else Path(tempfile.mkdtemp(prefix="roughlog-bench-"))
    tram = SimulatedTram(run, args.speedup, loop=True, lap_lines=laps_ns.__getitem__)
    cfg = simulated_config(scenario, run, data_dir, tram, args.config)
    daemon = Daemon(cfg, run_id="bench-line-4ch", speedup=args.speedup, source_label="sim")
    total_s = args.minutes * 60.0
    try:
        if args.trace:
            import tracemalloc

            tracemalloc.start(4)
        daemon.start()
        tram.start()
        cpu0 = thread_cpu_s()
        wall0 = time.monotonic()
        rss_1 = None
        rss_track: list[tuple[float, int]] = []
        next_sample_s = 300.0
        while tram.played_s < total_s:
            time.sleep(0.2)
            if tram.played_s >= next_sample_s:
                rss_track.append((tram.played_s, rss_bytes()))
                next_sample_s += 300.0
            if rss_1 is None and tram.played_s >= 60.0:
                rss_1 = rss_bytes()
                cpu_1 = thread_cpu_s()
                snap_1 = tracemalloc.take_snapshot() if args.trace else None
                played_1 = tram.played_s
            errs = tram.errors()
            if errs:
                print("emulator error:", errs)
                return 1
        rss_end = rss_bytes()
        cpu_end = thread_cpu_s()
        if args.trace:
            for stat in tracemalloc.take_snapshot().compare_to(snap_1, "traceback")[:8]:
                print(f"grew {stat.size_diff / 1024:+.0f} KiB in {stat.count_diff:+d} blocks at:")
                for line in stat.traceback.format()[-6:]:
                    print("   ", line)
        played = tram.played_s
        wall = time.monotonic() - wall0
        status = daemon.status()
    finally:
        tram.stop()
        daemon.request_stop()
        daemon.stop()
        if not args.data_dir:
            shutil.rmtree(data_dir, ignore_errors=True)

    def daemon_cpu(snap_a, snap_b):
        names = set(snap_a) | set(snap_b)
        return sum(snap_b.get(n, 0.0) - snap_a.get(n, 0.0) for n in names if n not in EMULATOR_THREADS)

    cpu_daemon = daemon_cpu(cpu0, cpu_end)
    cpu_after_1 = daemon_cpu(cpu_1, cpu_end)
    emu = sum(cpu_end.get(n, 0.0) - cpu0.get(n, 0.0) for n in EMULATOR_THREADS)
    adc = next(s for s in status["sources"] if s["name"] == "adc")
    per_thread = {n: cpu_end.get(n, 0.0) - cpu0.get(n, 0.0) for n in cpu_end if n not in EMULATOR_THREADS}
    print(f"run time {played / 60:.1f} min played in {wall:.0f} s wall ({played / wall:.1f}x real time), "
          f"{status['sections_done']} section records, {adc['frames_in']} CAN frames, "
          f"frames lost {adc['frames_lost']}, ADC queue dropped {adc['queue_dropped']}, "
          f"raw dropped {status['disk']['raw_dropped']}, queue high water: ADC {status['queues']['adc_high_water']}"
          f" blocks, storage {status['queues']['storage_high_water']} items")
    print("daemon CPU by thread (s): " + ", ".join(f"{n} {v:.1f}" for n, v in sorted(per_thread.items(),
                                                                                      key=lambda x: -x[1])))
    print(f"daemon CPU share at real-time pace: {100 * cpu_daemon / played:.2f} % of one core "
          f"({cpu_daemon:.1f} s CPU for {played:.0f} s of run; after minute 1: "
          f"{100 * cpu_after_1 / (played - played_1):.2f} %) (goal < 10 %); emulators {100 * emu / played:.2f} %")
    if rss_track:
        print("RSS every 5 min of run: " + ", ".join(f"{t / 60:.0f} min {r / 2**20:.1f}" for t, r in rss_track)
              + " MiB")
    print(f"RSS at minute 1: {rss_1 / 2**20:.1f} MiB, at minute {played / 60:.0f}: {rss_end / 2**20:.1f} MiB, "
          f"growth {(rss_end - rss_1) / 2**20:+.2f} MiB (goal < 2 MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
