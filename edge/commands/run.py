"""`roughlog run`: the daemon; `roughlog run --simulate`: the same daemon on the simulated tram.

With ``--simulate [SCENARIO]`` (default: the built-in ``line``, about 1 km between
two stops) the scenario is simulated once (cached under ``DATA_DIR/.simcache``),
then played through the REAL drivers: the emulated ADC of `hil.emulators` sends
its samples as CAN FD frames (the drivers' own encoder) on python-can's
``virtual`` bus, paced by its own clock, and the emulated GPS receiver writes the
run's NMEA sentences to a real pseudo-terminal that the daemon opens like a
serial port. The daemon is the one `roughlog run` starts on the tram
(`edge.daemon.Daemon`), told only that its clock runs ``--speedup`` times fast.
When the run has been played it finishes its sections, closes its files, prints
the table of sections and exits 0 (``--loop``: the tram drives on, stop after
stop, until Ctrl-C / SIGTERM).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

LOG = logging.getLogger("roughlog.run")

DEFAULT_SCENARIO = "line"
DEFAULT_SPEEDUP = 4.0


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "examples:\n"
        "  roughlog run                              # the service (reads /etc/roughlog/roughlog.toml)\n"
        "  roughlog run --config my.toml\n"
        "  roughlog run --simulate                   # the simulated tram, ~1 km line, writes ./roughlog-data\n"
        "  roughlog run --simulate paper --speedup 2 --data-dir /tmp/rl\n"
        "exit status: 0 stopped cleanly (or the simulated run ended), 1 error, 2 bad configuration")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML configuration (default /etc/roughlog/roughlog.toml; with --simulate: "
                             "its derivation/vehicle_track/storage/upload tables are used)")
    parser.add_argument("--simulate", nargs="?", const=DEFAULT_SCENARIO, metavar="SCENARIO",
                        help=f"run on the built-in simulated tram: a built-in scenario name or a scenario "
                             f"TOML file (default {DEFAULT_SCENARIO!r})")
    parser.add_argument("--data-dir", metavar="DIR",
                        help="data directory (default: the configuration's; ./roughlog-data with --simulate)")
    parser.add_argument("--speedup", type=float, default=DEFAULT_SPEEDUP,
                        help=f"with --simulate: play the run this many times faster than real time "
                             f"(default {DEFAULT_SPEEDUP:g})")
    parser.add_argument("--loop", action="store_true",
                        help="with --simulate: keep driving (one run after the other) until stopped")
    parser.add_argument("--quiet", action="store_true", help="only warnings and errors in the log")


def _setup_logging(quiet: bool) -> None:
    # journald stamps time and unit: keep lines short; stderr is line buffered
    logging.basicConfig(stream=sys.stderr, level=logging.WARNING if quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", force=True)


def _config_error(exc) -> int:
    print(f"roughlog run: invalid configuration, nothing started.\n{exc}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    _setup_logging(args.quiet)
    if args.simulate is None:
        for opt in ("loop",):
            if getattr(args, opt):
                print(f"roughlog run: --{opt} needs --simulate", file=sys.stderr)
                return 2
        return _run_service(args)
    return run_simulated(args.simulate, data_dir=Path(args.data_dir or "roughlog-data"), speedup=args.speedup,
                         loop=args.loop, config_path=args.config)


def _run_service(args: argparse.Namespace) -> int:
    from edge.service.config import ConfigError, load_config
    from edge.service.daemon import Daemon
    from edge.core.params import ParameterError

    try:
        cfg = load_config(args.config)
        if args.data_dir:
            cfg = dataclasses.replace(cfg, storage=dataclasses.replace(cfg.storage, data_dir=Path(args.data_dir)))
    except ConfigError as exc:
        return _config_error(exc)
    try:
        daemon = Daemon(cfg)
        return daemon.run_until_signal()
    except ParameterError as exc:  # e.g. an unsafe upload token file: refuse to start
        return _config_error(exc)


def run_simulated(scenario_name: str, data_dir: Path, speedup: float = DEFAULT_SPEEDUP, loop: bool = False,
                  config_path: str | None = None, out=sys.stdout) -> int:
    from edge.service.config import ConfigError
    from edge.service.daemon import Daemon
    from edge.progress import Progress, stream_is_terminal
    from hil.tram import SimulatedTram, load_simulated_run, place_truth_csv, simulated_config
    from sim.scenario import ScenarioError, load_scenario

    if not (speedup > 0 and math.isfinite(speedup)):
        print(f"roughlog run: --speedup must be > 0, got {speedup}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(scenario_name)
    except (ScenarioError, OSError) as exc:
        print(f"roughlog run: scenario {scenario_name!r}: {exc}", file=sys.stderr)
        return 2
    data_dir.mkdir(parents=True, exist_ok=True)
    # ROUGHLOG_SIM_CACHE: where simulated runs are kept (tests share one); default DATA_DIR/.simcache
    cache_dir = Path(os.environ.get("ROUGHLOG_SIM_CACHE") or data_dir / ".simcache")
    run = load_simulated_run(scenario, cache_dir)
    truth = data_dir / "truth" / f"{scenario.run.name}.csv"
    truth.parent.mkdir(exist_ok=True)
    place_truth_csv(scenario, run, cache_dir, truth)  # not rewritten from a warm cache

    tram = SimulatedTram(run, speedup, loop=loop)
    try:
        cfg = simulated_config(scenario, run, data_dir, tram, config_path)
    except ConfigError as exc:
        tram.stop()
        return _config_error(exc)
    run_id = f"{scenario.run.vehicle_id}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-sim-{scenario.run.name}"
    finished_at: list[float] = []

    def played_out() -> bool:
        # the run has been played, and a moment has passed for the last bytes in the pty
        if not tram.finished:
            return False
        if not finished_at:
            finished_at.append(time.monotonic())
        return time.monotonic() - finished_at[0] > 0.5

    daemon = Daemon(cfg, run_id=run_id, speedup=speedup, source_label="sim",
                    metadata_extra={"scenario": scenario.to_mapping()}, stop_when=played_out)
    stop_requested = threading.Event()

    def on_signal(signum, frame):
        stop_requested.set()
        daemon.request_stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    print(f"roughlog: simulated tram, scenario {scenario.run.name!r} ({scenario.run_length_m:.0f} m, "
          f"{tram.duration_s:.0f} s of run{', looping' if loop else ''}) at {speedup:g}x real time; "
          f"data in {data_dir}", file=out, flush=True)
    try:
        try:
            daemon.start()
        except Exception:
            tram.stop()
            raise
        # the daemon's CAN bus and GPS port are open (READY): the tram sets off
        tram.start()
        total = None if loop else tram.duration_s
        tty = stream_is_terminal(sys.stderr)
        next_line = time.monotonic() + 5.0
        with Progress(total=total, label="run", unit="s of run") as bar:
            while not daemon.stop_event.wait(0.25):
                bar.update(tram.played_s - bar.count)
                if not tty and time.monotonic() >= next_line:
                    print(f"played {tram.played_s:.0f}/{tram.duration_s * (tram.lap + 1):.0f} s of run, "
                          f"{daemon.sections_done} section records", file=sys.stderr, flush=True)
                    next_line = time.monotonic() + 5.0
                for e in tram.errors():
                    daemon.error(e)
                    daemon.request_stop()
            bar.update(tram.played_s - bar.count)
        ok = daemon.stop()
    finally:
        tram.stop()
        for s, h in old.items():
            signal.signal(s, h)
    records = [r for r in _read_records(cfg.storage.summaries_dir, run_id)]
    print_section_table(records, out=out)
    st = daemon.status()
    print(f"{len(records)} section records in {cfg.storage.summaries_dir}, raw MCAP in {cfg.storage.raw_dir}, "
          f"truth profile {truth}", file=out)
    if st["last_errors"]:
        print(f"{st['errors_total']} error(s) during the run, last: {st['last_errors'][-1]}", file=out)
    if tram.errors():
        return 1
    return 0 if ok else 1


# The simulated tram (hil.tram) is imported when --simulate asks for it: the service does
# not load the emulators. Its names stay importable from here for scripts.
_TRAM_NAMES = ("SimulatedTram", "load_simulated_run", "simulated_config", "simulated_mapping")


def __getattr__(name: str) -> Any:
    if name in _TRAM_NAMES:
        import hil.tram

        return getattr(hil.tram, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _read_records(summaries_dir: Path, run_id: str) -> list[dict]:
    out = []
    for p in sorted(summaries_dir.glob(f"{run_id}-*.jsonl")):
        with open(p, encoding="utf-8") as f:
            for line in f:
                try:
                    out.append(json.loads(line))
                except ValueError:
                    continue
    return out


def print_section_table(records: list[dict], out=sys.stdout) -> None:
    """One line per section record: where, how fast, how many segments, the 0.1 m band, the worst exceedance."""
    if not records:
        print("no sections were derived", file=out)
        return
    header = (f"{'ch':>2} {'sect':>4} {'chainage m':>15} {'v mean':>6} {'segs':>4}  {'L(0.1 m)':>8}  "
              f"{'max L-limit':>11} {'at':>7}  quality")
    print(header, file=out)
    print("-" * len(header), file=out)
    for r in sorted(records, key=lambda r: (r.get("section", 0), r.get("channel", 0))):
        bands = r.get("bands_m") or []
        levels = r.get("levels_db") or []
        exc = r.get("exceedance_db") or []
        l01 = next((lv for b, lv in zip(bands, levels) if abs(b - 0.1) < 1e-6), None)
        worst = max(((e, b) for e, b in zip(exc, bands) if e is not None), default=(None, None))
        v = r.get("speed_mean_mps")
        print(f"{r.get('channel', 0):>2} {r.get('section', 0):>4} "
              f"{r.get('chainage_start_m', 0):>7.1f}-{r.get('chainage_end_m', 0):<7.1f} "
              f"{(f'{v:.1f}' if v is not None else '-'):>6} {r.get('segments_used', 0):>4}  "
              f"{(f'{l01:.1f}' if l01 is not None else '-'):>8}  "
              f"{(f'{worst[0]:+.1f} dB' if worst[0] is not None else '-'):>11} "
              f"{(f'{worst[1]:g} m' if worst[1] is not None else ''):>7}  "
              f"{','.join(r.get('quality') or []) or 'ok'}", file=out)
