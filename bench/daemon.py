"""CPU share and RSS of the daemon over a simulated hour at the reference load.

Reference load: 4 accelerometer channels at 10 kHz, GPS at 10 Hz (NMEA on a real
pty). The simulated tram is the 1 km `line` scenario with 4 channels, driven lap
after lap (`hil.tram.SimulatedTram`, as `roughlog run --simulate --loop`)
`--speedup` times faster than real time, for `--minutes` of run time.

By default the daemon is measured as deployed and alone: `roughlog run --config
FILE` in a process of its own (`hil.looped.LoopedDaemon`; its monotonic clock
scaled by `hil.timewarp`, so that its 5 s trims, 2 s fsyncs and 60 s rotations
come at their run-time pace), the ADC on a serial pty (`hil.emulators.
EmulatedSerialAdc`, the serial ADC framing of docs/protocols/serial-adc.md) or,
with `--bus slcan|udp_multicast|vcan`, as CAN FD frames on that HIL rig
(`hil.rigs`; udp_multicast carries about 3x real time here, `--speedup 3`). Its
CPU (user + system of all its threads, /proc/PID/stat) and RSS (/proc/PID/status)
are the daemon process's alone; the emulators and this script are not in them.
CPU share at real-time pace = daemon CPU seconds / seconds of run.

`--in-process` runs `edge.daemon.Daemon` in this process instead, with the CAN FD
emulator on python-can's virtual bus (which does not cross processes), as
`roughlog run --simulate` does. CPU is then the daemon's own threads' (readers,
pipeline, storage, status; /proc/self/task/*/stat), and the RSS figures are the
WHOLE process's: the daemon plus the emulators and this script (every lap's NMEA
synthesised before the measurement, so the emulators allocate nothing that stays
while the RSS is watched). `--emulators-only` is its control run: the same
emulators and laps drained by a bare reader, no daemon. `--breakdown` adds the
mappings (/proc/self/smaps) whose resident size changed most (in-process only).

RSS is sampled every 0.2 s of wall time; the RSS "at" a moment is the median of
the samples over one lap (85 s of run): at minute 1 the lap from minute 1 on, at
every 5 min and at the end the lap up to it. That is the level, not whichever
transient buffer (a block, a chunk, a section's FFTs: all given back at once) or
phase of the lap (standing at a stop, cruising, braking) one instant fell on; the
peaks of the first and the last 5 min are printed too. The "memory at" lines split
the RSS into anonymous / file-backed / shared and show glibc malloc's in-use and
free-but-held totals (`edge.memory`).

    python bench/daemon.py [--minutes 60] [--speedup 10] [--bus serial|udp_multicast|slcan|vcan]
    python bench/daemon.py --in-process [--emulators-only] [--breakdown] [--trace]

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

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/daemon.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.daemon", *sys.argv[1:]])

EMULATOR_THREADS = ("hil-adc", "hil-gps", "sim-laps", "MainThread", "drain-can", "drain-gps")


SAMPLE_WALL_S = 0.2


def level(samples: list[tuple[float, int]], t0_s: float, t1_s: float) -> int:
    """Median RSS of the samples taken between run times `t0_s` and `t1_s`: the level over
    one lap, not whichever in-flight buffer (a block, a chunk, a section's FFTs, all
    mmapped and given back at once) or phase of the lap (stop, cruise, braking) the
    instant fell on."""
    window = sorted(r for t, r in samples if t0_s <= t <= t1_s)
    if not window:
        window = [min(samples, key=lambda x: abs(x[0] - t1_s))[1]]
    return window[len(window) // 2]


class Drain:
    """The control run's bare reader: takes every CAN frame and NMEA byte off the emulators' bus and pty."""

    def __init__(self, cfg) -> None:
        import can

        self.bus = can.Bus(interface="virtual", channel=cfg.adc.can.channel, receive_own_messages=False)
        self.fd = os.open(cfg.gps.port, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        self.frames = 0
        self.nmea_bytes = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, name=n, daemon=True)
                         for f, n in ((self._can, "drain-can"), (self._gps, "drain-gps"))]
        for t in self._threads:
            t.start()

    def _can(self) -> None:
        while not self._stop.is_set():
            if self.bus.recv(timeout=0.1) is not None:
                self.frames += 1

    def _gps(self) -> None:
        import select

        while not self._stop.is_set():
            if select.select([self.fd], [], [], 0.1)[0]:
                try:
                    self.nmea_bytes += len(os.read(self.fd, 65536))
                except BlockingIOError:
                    pass

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.bus.shutdown()
        os.close(self.fd)


def smaps() -> dict[str, tuple[str, int, int]]:
    """Every mapping of this process: start address -> (name, size KiB, Rss KiB)."""
    out: dict[str, tuple[str, int, int]] = {}
    key = None
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split(None, 1)[0]
            if "-" in head and not head.endswith(":"):
                parts = line.split()
                a, b = head.split("-")
                key = a
                out[key] = (parts[5] if len(parts) > 5 else f"[anon {parts[1]}]", (int(b, 16) - int(a, 16)) // 1024, 0)
            elif head == "Rss:" and key is not None:
                name, size, _ = out[key]
                out[key] = (name, size, int(line.split()[1]))
    return out


def memory_line(mem: dict) -> str:
    def mib(k):
        v = mem.get(k)
        return "-" if v is None else f"{v / 2**20:.1f}"

    return (f"RSS {mib('rss_bytes')} = anon {mib('rss_anon_bytes')} + file {mib('rss_file_bytes')} + shmem "
            f"{mib('rss_shmem_bytes')} MiB; malloc in use {mib('malloc_in_use_bytes')} (mmapped "
            f"{mib('malloc_mmapped_bytes')}), free held {mib('malloc_free_bytes')} MiB")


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
    from hil.tram import lap_gps_lines

    return [(x.receive_time_s, x.text, x.fix_index) for x in lap_gps_lines(scenario, lap, duration_s)]


def print_rss(what: str, samples: list[tuple[float, int]], rss_track: list[tuple[float, int]],
              lap_s: float, played: float) -> None:
    """The RSS lines: every 5 min, at minute 1 and at the end (each the level over one lap), the peaks."""
    rss_1 = level(samples, 60.0, 60.0 + lap_s)  # the lap from minute 1 on
    rss_end = level(samples, played - lap_s, played)  # the last lap
    peak_first = max(r for t, r in samples if t <= 300.0)
    peak_last = max(r for t, r in samples if t >= played - 300.0)
    print(f"RSS ({what}; each figure the median over one lap of {lap_s:.0f} s of run: at minute 1 the lap "
          f"from minute 1 on, otherwise the lap up to that moment):")
    if rss_track:
        print("RSS every 5 min of run: " + ", ".join(f"{t / 60:.0f} min {r / 2**20:.1f}" for t, r in rss_track)
              + " MiB")
    print(f"RSS at minute 1: {rss_1 / 2**20:.1f} MiB, at minute {played / 60:.0f}: {rss_end / 2**20:.1f} MiB, "
          f"growth {(rss_end - rss_1) / 2**20:+.2f} MiB = {(rss_end - rss_1) / 1e6:+.2f} MB (goal < 2 MB)")
    print(f"RSS peak in the first 5 min: {peak_first / 2**20:.1f} MiB, in the last 5 min: {peak_last / 2**20:.1f} MiB, "
          f"growth {(peak_last - peak_first) / 2**20:+.2f} MiB")


def print_malloc(status_memory: dict | None, mem_1: dict | None, mem_end: dict) -> None:
    """The daemon's malloc tuning and trims (its status), and the memory split at minute 1 and at the end."""
    if status_memory is not None:
        m = status_memory
        print(f"malloc tuned at start: {m['malloc_tuned']}; malloc_trim: {m['trims']} calls, "
              f"{1e3 * m['trim_cpu_s']:.1f} ms CPU in all ({1e6 * m['trim_cpu_s'] / max(1, m['trims']):.0f} µs each)")
    if mem_1 is not None:
        print(f"memory at minute 1 (at that instant): {memory_line(mem_1)}")
    print(f"memory at the end (at that instant):  {memory_line(mem_end)}")


def own_process(args, run, laps_ns: dict, lap_s: float, data_dir: Path) -> int:
    """The daemon as deployed, in a process of its own (`hil.looped.LoopedDaemon`): the ADC on
    a serial pty, or with `--bus` CAN FD on that HIL rig; the GPS on another pty. This process
    only plays the emulators and reads /proc/PID. Prints the same lines as the in-process run."""
    from hil.looped import LoopedDaemon, rss_and_cpu

    rig = None
    if args.bus != "serial":
        from hil.rigs import RigUnavailable, open_rig

        try:
            rig = open_rig(args.bus)
        except RigUnavailable as exc:
            print(f"bus {args.bus} not available here: {exc}")
            return 2
    samples: list[tuple[float, int]] = []
    try:
        looped = LoopedDaemon(run, data_dir, speedup=args.speedup, rig=rig, lap_lines=laps_ns.__getitem__,
                              config_path=args.config)
        try:
            looped.start()
            pid = looped.pid
            _, cpu0 = rss_and_cpu(pid)
            wall0 = time.monotonic()
            rss_track: list[tuple[float, int]] = []
            next_mark_s = 300.0
            total_s = args.minutes * 60.0
            cpu_1 = played_1 = status_1 = None
            while True:
                time.sleep(SAMPLE_WALL_S)
                played = looped.played_s
                rss, cpu = rss_and_cpu(pid)
                samples.append((played, rss))
                if played >= next_mark_s:
                    rss_track.append((next_mark_s, level(samples, next_mark_s - lap_s, next_mark_s)))
                    next_mark_s += 300.0
                if cpu_1 is None and played >= 60.0:
                    cpu_1, played_1 = cpu, played
                    status_1 = looped.status()
                if looped.problems():
                    print("run stopped:", "; ".join(looped.problems()))
                    return 1
                if played >= total_s and played >= 60.0 + lap_s:
                    break
            _, cpu_end = rss_and_cpu(pid)
            played = looped.played_s
            wall = time.monotonic() - wall0
            status = looped.status()
            lag = looped.tram.adc.counters.late_s_max
            overrun = None if looped.tram.adc_pty is None else looped.tram.adc_pty.bytes_overrun
        finally:
            code = looped.stop()
    finally:
        if rig is not None:
            rig.close()
    if status is None:
        print(f"the daemon's status socket did not answer at the end (log: {looped.log_file})")
        return 1
    adc = next(s for s in status["sources"] if s["name"] == "adc")
    print(f"daemon in its own process (pid {pid}, {looped.adc_link}, exit {code} on SIGTERM); "
          f"run time {played / 60:.1f} min played in {wall:.0f} s wall ({played / wall:.1f}x real time), "
          f"{status['sections_done']} section records, frames lost {adc.get('frames_lost')}, "
          f"ADC queue dropped {adc.get('queue_dropped')}, raw dropped {status['disk']['raw_dropped']}, "
          f"emulator at most {1e3 * lag:.0f} ms late"
          + ("" if overrun is None else f", {overrun} bytes overrun on the ADC line"))
    cpu_d = cpu_end - cpu0
    print(f"daemon CPU share at real-time pace: {100 * cpu_d / played:.2f} % of one core "
          f"({cpu_d:.1f} s CPU for {played:.0f} s of run; after minute 1: "
          f"{100 * (cpu_end - cpu_1) / (played - played_1):.2f} %) (goal < 10 %)")
    print_rss("the daemon's process alone", samples, rss_track, lap_s, played)
    print_malloc(status["memory"], None if status_1 is None else status_1["memory"], status["memory"])
    if args.samples:
        with open(args.samples, "w") as f:
            f.writelines(f"{t:.1f} {r}\n" for t, r in samples)
    return 0 if code == 0 else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="minutes of run time (default 60)")
    ap.add_argument("--speedup", type=float, default=10.0, help="times faster than real time (default 10)")
    ap.add_argument("--config", metavar="FILE", help="daemon TOML whose [storage]/[derivation]/... tables apply")
    ap.add_argument("--trace", action="store_true",
                    help="also print the Python allocations that grew most from minute 1 (tracemalloc; slower)")
    ap.add_argument("--breakdown", action="store_true",
                    help="also print the mappings (/proc/self/smaps) whose resident size changed most from minute 1")
    ap.add_argument("--samples", metavar="FILE", help="write every RSS sample (run time s, bytes) to FILE")
    ap.add_argument("--emulators-only", action="store_true",
                    help="control run: the same emulators and laps, drained by a bare reader, no daemon "
                         "(the process's RSS without the daemon)")
    ap.add_argument("--in-process", action="store_true",
                    help="the daemon in this process, its ADC on python-can's virtual bus (RSS: the whole "
                         "process, emulators included); default: the daemon alone in a process of its own")
    ap.add_argument("--bus", default="serial", choices=("serial", "slcan", "udp_multicast", "vcan"),
                    help="the ADC's link to the daemon in its own process (default serial: the serial ADC on a "
                         "pty; the others CAN FD on a HIL rig, slower: udp_multicast about 3x at most)")
    ap.add_argument("--data-dir", help="where the daemon writes (default: a temporary directory, removed)")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "roughlog-bench-simcache"),
                    help="simulation cache directory")
    args = ap.parse_args(argv)
    if (args.breakdown or args.trace) and not (args.in_process or args.emulators_only):
        ap.error("--breakdown and --trace look inside this process: use them with --in-process")
    if args.bus != "serial" and (args.in_process or args.emulators_only):
        ap.error("--bus is for the daemon in its own process (the in-process run is on the virtual bus)")
    logging.basicConfig(stream=sys.stderr, level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from hil.tram import SimulatedTram, load_simulated_run, simulated_config
    from edge.service.daemon import Daemon
    from edge.service.memory import process_memory
    from hil.looped import rss_and_cpu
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
    if not (args.in_process or args.emulators_only):
        try:
            return own_process(args, run, laps_ns, lap_s, data_dir)
        finally:
            if not args.data_dir:
                shutil.rmtree(data_dir, ignore_errors=True)
    tram = SimulatedTram(run, args.speedup, loop=True, lap_lines=laps_ns.__getitem__)
    cfg = simulated_config(scenario, run, data_dir, tram, args.config)
    daemon = None if args.emulators_only else Daemon(cfg, run_id="bench-line-4ch", speedup=args.speedup,
                                                     source_label="sim")
    drain = None
    total_s = args.minutes * 60.0
    # RSS sampled every SAMPLE_WALL_S of wall time: (run time s, bytes)
    samples: list[tuple[float, int]] = []
    try:
        if args.trace:
            import tracemalloc

            tracemalloc.start(4)
        if daemon is not None:
            daemon.start()
        else:
            drain = Drain(cfg)
        tram.start()
        cpu0 = thread_cpu_s()
        wall0 = time.monotonic()
        mem_1 = None
        rss_track: list[tuple[float, int]] = []
        next_mark_s = 300.0
        while True:
            time.sleep(SAMPLE_WALL_S)
            played = tram.played_s
            samples.append((played, rss_and_cpu(os.getpid())[0]))
            if played >= next_mark_s:
                rss_track.append((next_mark_s, level(samples, next_mark_s - lap_s, next_mark_s)))
                next_mark_s += 300.0
            if mem_1 is None and played >= 60.0:
                cpu_1 = thread_cpu_s()
                snap_1 = tracemalloc.take_snapshot() if args.trace else None
                mem_1, maps_1 = process_memory(), smaps()
                played_1 = played
            errs = tram.errors()
            if errs:
                print("emulator error:", errs)
                return 1
            if played >= total_s and played >= 60.0 + lap_s:
                break
        cpu_end = thread_cpu_s()
        mem_end, maps_end = process_memory(), smaps()
        if args.trace:
            for stat in tracemalloc.take_snapshot().compare_to(snap_1, "traceback")[:8]:
                print(f"grew {stat.size_diff / 1024:+.0f} KiB in {stat.count_diff:+d} blocks at:")
                for line in stat.traceback.format()[-6:]:
                    print("   ", line)
        played = tram.played_s
        wall = time.monotonic() - wall0
        status = daemon.status() if daemon is not None else None
    finally:
        tram.stop()
        if daemon is not None:
            daemon.request_stop()
            daemon.stop()
        if drain is not None:
            drain.stop()
        if not args.data_dir:
            shutil.rmtree(data_dir, ignore_errors=True)

    what = "emulators only (no daemon)" if daemon is None else "daemon + emulators"
    if daemon is not None:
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
    else:
        print(f"run time {played / 60:.1f} min played in {wall:.0f} s wall ({played / wall:.1f}x real time), "
              f"{drain.frames} CAN frames and {drain.nmea_bytes} NMEA bytes drained (no daemon)")
    print_rss(what, samples, rss_track, lap_s, played)
    print_malloc(None if status is None else status["memory"], mem_1, mem_end)
    if args.samples:
        with open(args.samples, "w") as f:
            f.writelines(f"{t:.1f} {r}\n" for t, r in samples)
    if args.breakdown:
        grew = []
        for addr in set(maps_1) | set(maps_end):
            n1, s1, r1 = maps_1.get(addr, ("", 0, 0))
            n2, s2, r2 = maps_end.get(addr, (n1, 0, 0))
            grew.append((r2 - r1, n2 or n1, addr, s1, s2, r1, r2))
        grew.sort(key=lambda x: -abs(x[0]))
        for d, name, addr, s1, s2, r1, r2 in grew[:12]:
            print(f"  mapping {addr} {name}: Rss {r1} -> {r2} KiB ({d:+d}), size {s1} -> {s2} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
