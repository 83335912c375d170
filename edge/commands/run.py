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
import sys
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
                             f"TOML file (default {DEFAULT_SCENARIO!r}); a service day (e.g. service-day) "
                             "plays its passes one after the other")
    parser.add_argument("--data-dir", metavar="DIR",
                        help="data directory (default: the configuration's; ./roughlog-data with --simulate)")
    parser.add_argument("--speedup", type=float, default=DEFAULT_SPEEDUP,
                        help=f"with --simulate: play the run this many times faster than real time "
                             f"(default {DEFAULT_SPEEDUP:g})")
    parser.add_argument("--loop", action="store_true",
                        help="with --simulate: keep driving (one run after the other) until stopped")
    parser.add_argument("--passes", type=int, default=None, metavar="K",
                        help="with --simulate of a service day: play only its first K passes")
    parser.add_argument("--quiet", action="store_true", help="only warnings and errors in the log")


def _setup_logging(quiet: bool) -> None:
    # journald stamps time and unit: keep lines short; stderr is line buffered. Under
    # systemd (JOURNAL_STREAM is our stderr) each line carries its <N> priority
    from edge.service.journal import formatter_for

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(formatter_for(sys.stderr, "%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(handlers=[handler], level=logging.WARNING if quiet else logging.INFO, force=True)


def _config_error(exc) -> int:
    print(f"roughlog run: invalid configuration, nothing started.\n{exc}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    _setup_logging(args.quiet)
    if args.simulate is None:
        for opt in ("loop", "passes"):
            if getattr(args, opt):
                print(f"roughlog run: --{opt} needs --simulate", file=sys.stderr)
                return 2
        return _run_service(args)
    return run_simulated(args.simulate, data_dir=Path(args.data_dir or "roughlog-data"), speedup=args.speedup,
                         loop=args.loop, config_path=args.config, passes=args.passes)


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
                  config_path: str | None = None, out=sys.stdout, passes: int | None = None) -> int:
    from hil.tram import load_simulated_run
    from sim.scenario import ScenarioError, load_scenario

    if not (speedup > 0 and math.isfinite(speedup)):
        print(f"roughlog run: --speedup must be > 0, got {speedup}", file=sys.stderr)
        return 2
    from sim.day import is_day_file

    if is_day_file(scenario_name):
        if loop:
            print("roughlog run: --loop is for a single-run scenario (a service day plays its passes)", file=sys.stderr)
            return 2
        if passes is not None and passes < 1:
            print(f"roughlog run: --passes must be >= 1, got {passes}", file=sys.stderr)
            return 2
        return run_simulated_day(scenario_name, data_dir, speedup, config_path, out, passes)
    if passes is not None:
        print("roughlog run: --passes is for a service-day scenario", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(scenario_name)
    except (ScenarioError, OSError) as exc:
        print(f"roughlog run: scenario {scenario_name!r}: {exc}", file=sys.stderr)
        return 2
    data_dir.mkdir(parents=True, exist_ok=True)
    # said at once: simulating (or reading the cache) takes seconds to a minute
    print(f"roughlog: preparing the simulated tram, scenario {scenario.run.name!r} ...", file=out, flush=True)
    # ROUGHLOG_SIM_CACHE: where simulated runs are kept (tests share one); default DATA_DIR/.simcache
    cache_dir = Path(os.environ.get("ROUGHLOG_SIM_CACHE") or data_dir / ".simcache")
    run = load_simulated_run(scenario, cache_dir)
    return _play(scenario, run, data_dir, speedup, loop, config_path, out, cache_dir)


def run_simulated_day(name: str, data_dir: Path, speedup: float, config_path: str | None, out=sys.stdout,
                      passes: int | None = None) -> int:
    """A service day (docs/scenario.md): its passes played one after the other, each its own run.

    Each pass is simulated when it is reached (sim.day.DaySimulator.pass_run) and played
    through the daemon as a run of its own (its own run id, raw file and truth CSV
    DATA_DIR/truth/<day>-passNN.csv); the exit status is the worst of the passes'.
    """
    from sim.day import DaySimulator, load_day
    from sim.scenario import ScenarioError

    try:
        day = load_day(name)
    except (ScenarioError, OSError) as exc:
        print(f"roughlog run: scenario {name!r}: {exc}", file=sys.stderr)
        return 2
    if passes is not None:
        day = day.with_passes(passes)
    data_dir.mkdir(parents=True, exist_ok=True)
    sim = DaySimulator(day)
    print(f"roughlog: service day {day.run.name!r}: {len(sim.plans)} passes played in sequence", file=out, flush=True)
    worst = 0
    for plan in sim.plans:
        run = sim.pass_run(plan)
        worst = max(worst, _play(run.scenario, run, data_dir, speedup, False, config_path, out, None))
    return worst


def _play(scenario, run, data_dir: Path, speedup: float, loop: bool, config_path: str | None, out,
          cache_dir: Path | None) -> int:
    """Play one simulated run through the daemon (see run_simulated); cache_dir None: not cached (a day's pass)."""
    from edge.service.config import ConfigError
    from edge.service.daemon import Daemon, SignalFlag
    from edge.progress import Progress, stream_is_terminal
    from hil.tram import SimulatedTram, place_truth_csv, simulated_config
    from sim.run import write_truth_csv

    truth = data_dir / "truth" / f"{scenario.run.name}.csv"
    truth.parent.mkdir(exist_ok=True)
    if cache_dir is not None:
        place_truth_csv(scenario, run, cache_dir, truth)  # not rewritten from a warm cache
    else:
        write_truth_csv(truth, run.truth_distance_m, run.truth_roughness_m)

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
    signalled = SignalFlag().install()  # restored in the finally below
    print(f"roughlog: simulated tram, scenario {scenario.run.name!r} ({scenario.run_length_m:.0f} m, "
          f"{tram.duration_s:.0f} s of run{', looping' if loop else ''}) at {speedup:g}x real time; "
          f"data in {data_dir}", file=out, flush=True)
    print(f"roughlog: status socket {cfg.status.socket} (roughlog status finds it, or: roughlog status --socket "
          f"{cfg.status.socket})", file=out, flush=True)
    pointer = None
    try:
        try:
            daemon.start()
        except Exception:
            tram.stop()
            raise
        pointer = publish_simulated_socket(cfg.status.socket)
        # the daemon's CAN bus and GPS port are open (READY): the tram sets off
        tram.start()
        total = None if loop else tram.duration_s
        tty = stream_is_terminal(sys.stderr)
        next_line = time.monotonic() + 5.0
        with Progress(total=total, label="run", unit="s of run") as bar:
            while not daemon.stop_event.wait(0.25):
                if signalled:
                    daemon.request_stop()
                    break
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
        if pointer is not None:
            withdraw_simulated_socket(pointer, cfg.status.socket)
        signalled.restore()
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


def simulated_socket_pointer() -> Path:
    """Where `roughlog run --simulate` leaves a symlink to its status socket for `roughlog status`.

    ``$XDG_RUNTIME_DIR/roughlog-simulated.sock``, else ``/tmp/roughlog-<uid>-simulated.sock``.
    """
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isdir(runtime):
        return Path(runtime) / "roughlog-simulated.sock"
    return Path(f"/tmp/roughlog-{os.getuid()}-simulated.sock")


def publish_simulated_socket(socket_path: Path) -> Path | None:
    """Point the well-known name at this run's socket (the newest simulated run wins)."""
    pointer = simulated_socket_pointer()
    tmp = pointer.with_name(f"{pointer.name}.{os.getpid()}")
    try:
        if tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(Path(socket_path).absolute())
        os.replace(tmp, pointer)
    except OSError as exc:
        LOG.warning("cannot publish the status socket at %s: %s", pointer, exc)
        return None
    return pointer


def withdraw_simulated_socket(pointer: Path, socket_path: Path) -> None:
    """Remove the pointer if it still points at this run's socket."""
    try:
        if pointer.is_symlink() and Path(os.readlink(pointer)) == Path(socket_path).absolute():
            pointer.unlink()
    except OSError:
        pass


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
