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
import hashlib
import json
import logging
import math
import os
import signal
import sys
import threading
import time
import tomllib
import uuid
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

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
        for opt in ("loop",):
            if getattr(args, opt):
                print(f"roughlog run: --{opt} needs --simulate", file=sys.stderr)
                return 2
        return _run_service(args)
    return run_simulated(args.simulate, data_dir=Path(args.data_dir or "roughlog-data"), speedup=args.speedup,
                         loop=args.loop, config_path=args.config)


def _run_service(args: argparse.Namespace) -> int:
    from edge.config import ConfigError, load_config
    from edge.daemon import Daemon
    from edge.params import ParameterError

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


# ---------------------------------------------------------------------------
# The simulated tram


def _scenario_key(scenario) -> str:
    text = json.dumps(scenario.to_mapping(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_simulated_run(scenario, cache_dir: Path):
    """The scenario's simulated run (counts, NMEA lines, truth), from the cache or simulated now."""
    from sim.run import simulate_scenario

    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"{scenario.run.name}-{_scenario_key(scenario)}.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                lines = [SimpleNamespace(receive_time_s=float(t), text=str(x), fix_index=int(i))
                         for t, x, i in zip(z["nmea_t"], z["nmea_text"], z["nmea_fix"])]
                return SimpleNamespace(
                    scenario=scenario, counts=z["counts"], scale_mps2_per_count=float(z["scale"]),
                    sample_rate_hz=float(z["rate"]), true_sample_rate_hz=float(z["true_rate"]),
                    first_counter=int(z["first_counter"]), gps=SimpleNamespace(lines=lines),
                    truth_distance_m=z["truth_x"], truth_roughness_m=z["truth_r"],
                    start_utc_ns=int(z["start_utc_ns"]))
        except (OSError, KeyError, ValueError) as exc:
            LOG.warning("simulation cache %s unreadable (%s): simulating again", path, exc)
    LOG.info("simulating scenario %r (%.0f m, %.0f s of run; cached for the next time)", scenario.run.name,
             scenario.run_length_m, scenario.duration_s)
    from edge.progress import Progress

    t0 = time.monotonic()
    with Progress(total=scenario.duration_s, label="simulating", unit="s of run") as bar:
        run = simulate_scenario(scenario, progress=bar.update)
    LOG.info("simulated in %.1f s", time.monotonic() - t0)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
    np.savez(tmp, counts=run.counts, scale=run.scale_mps2_per_count, rate=run.sample_rate_hz,
             true_rate=run.true_sample_rate_hz, first_counter=run.first_counter,
             nmea_t=np.array([x.receive_time_s for x in run.gps.lines]),
             nmea_text=np.array([x.text for x in run.gps.lines]),
             nmea_fix=np.array([x.fix_index for x in run.gps.lines]),
             truth_x=run.truth_distance_m, truth_r=run.truth_roughness_m, start_utc_ns=run.start_utc_ns)
    os.replace(tmp, path)
    return run


def _lap_gps_lines(scenario, lap: int, duration_s: float):
    """NMEA of lap `lap` (0 = the run itself): the tram drives on from where the last lap ended,
    along the same heading, its clock running on (same roughness again: a repeated track)."""
    import datetime as _dt

    from sim.gps import build_route
    from sim.run import ScenarioRun

    route = build_route(scenario.route, scenario.run_length_m * (lap + 1) + 10.0)
    lat, lon = route.point_at(scenario.run_length_m * lap)
    start = scenario.run.start_datetime() + _dt.timedelta(seconds=duration_s * lap)
    lap_scenario = dataclasses.replace(
        scenario,
        run=dataclasses.replace(scenario.run, start_utc=start.strftime("%Y-%m-%dT%H:%M:%S.%fZ")),
        route=dataclasses.replace(scenario.route, start_lat_deg=float(lat), start_lon_deg=float(lon)))
    return ScenarioRun(lap_scenario).gps.lines


class SimulatedTram:
    """The emulated ADC and GPS (pty) of a simulated run, lap after lap.

    `adc` is "can" (CAN FD frames on `bus`, default a python-can virtual bus of its
    own, `channel`: the daemon must then be in this process) or "serial" (the serial
    ADC framing on a pty of its own, `adc_pty`: the daemon may be another process).
    A `bus` given is the caller's to shut down.
    """

    def __init__(self, run, speedup: float, loop: bool = False, lap_lines=None, adc: str = "can",
                 bus=None) -> None:
        import can

        from hil.ptypair import PtyPair

        if adc not in ("can", "serial"):
            raise ValueError(f"adc must be 'can' or 'serial', got {adc!r}")
        if bus is not None and adc != "can":
            raise ValueError("a bus is for the CAN ADC (adc='can'); the serial ADC has its own pty")
        self.run = run
        self.speedup = float(speedup)
        self.loop = loop
        self.adc_kind = adc
        # lap -> that lap's NMEA lines (default: synthesised while the previous lap plays)
        self.lap_lines = lap_lines or (lambda lap: _lap_gps_lines(run.scenario, lap, self.duration_s))
        self.channel = f"roughlog-sim-{uuid.uuid4().hex[:8]}"
        self._own_bus = adc == "can" and bus is None
        self.bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False) \
            if self._own_bus else bus
        self.adc_pty = PtyPair() if adc == "serial" else None
        self.pty = PtyPair()
        self.duration_s = run.counts.shape[0] / run.true_sample_rate_hz
        self.lap = 0
        self.adc = None
        self.gps = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0: float | None = None

    def _start_lap(self, lap: int, start_mono: float, lines=None) -> None:
        from hil.emulators import EmulatedAdc, EmulatedGps, EmulatedSerialAdc, gps_sentences_from_lines

        run = self.run
        first_counter = run.first_counter + lap * run.counts.shape[0]
        if self.adc_kind == "serial":
            self.adc = EmulatedSerialAdc.from_run(self.adc_pty, run, first_counter=first_counter,
                                                  speedup=self.speedup, adc_id=0)
        else:
            drift = (run.true_sample_rate_hz / run.sample_rate_hz - 1.0) * 1e6
            self.adc = EmulatedAdc(self.bus, run.counts, run.sample_rate_hz, run.scale_mps2_per_count,
                                   first_counter=first_counter, signal_drift_ppm=drift,
                                   speedup=self.speedup, adc_id=0, fd=True)
        if lines is None:
            lines = run.gps.lines if lap == 0 else self.lap_lines(lap)
        self.gps = EmulatedGps(self.pty, gps_sentences_from_lines(lines), speedup=self.speedup)
        self.adc.start(start_mono)
        self.gps.start(start_mono)
        self.lap = lap

    def start(self) -> None:
        self.t0 = time.monotonic()
        self._start_lap(0, self.t0)
        self._thread = threading.Thread(target=self._laps, name="sim-laps", daemon=True)
        self._thread.start()

    def _laps(self) -> None:
        lap = 0
        # the next lap's NMEA is synthesised while this one plays (it takes seconds)
        upcoming = self.lap_lines(1) if self.loop else None
        while not self._stop.is_set():
            self.adc.wait(None if not self.loop else 0.5)
            if not (self.adc.finished.is_set() and self.gps.finished.is_set()):
                continue
            if not self.loop or self._stop.is_set():
                return
            lap += 1
            # the next lap begins where this one's run time ended, so the ADC clock runs on
            self._start_lap(lap, self.t0 + lap * self.duration_s / self.speedup, upcoming)
            upcoming = self.lap_lines(lap + 1)

    @property
    def played_s(self) -> float:
        if self.t0 is None:
            return 0.0
        return min((time.monotonic() - self.t0) * self.speedup, self.duration_s * (self.lap + 1))

    @property
    def finished(self) -> bool:
        return (not self.loop and self.adc is not None and self.adc.finished.is_set()
                and self.gps.finished.is_set())

    def errors(self) -> list[str]:
        return [f"{n}: {e!r}" for n, e in (("adc emulator", self.adc and self.adc.error),
                                           ("gps emulator", self.gps and self.gps.error)) if e]

    def stop(self) -> None:
        self._stop.set()
        for e in (self.adc, self.gps):
            if e is not None:
                e.stop()
                e.join(2.0)
        try:
            if self._own_bus:
                self.bus.shutdown()
        except Exception:  # noqa: BLE001
            pass
        self.pty.close()
        if self.adc_pty is not None:
            self.adc_pty.close()


def _simulated_anti_alias(scenario, sample_rate_hz: float) -> dict:
    """The simulated ADC's own anti-alias filter (sim/sensor.py) as [sources.adc.anti_alias]."""
    from edge.core.acquisition import recording_anti_alias

    aa, _ = recording_anti_alias({"scenario": scenario.to_mapping()}, sample_rate_hz)
    return {"anti_alias": aa.to_mapping()} if aa is not None else {}


def simulated_config(scenario, run, data_dir: Path, tram: SimulatedTram, config_path: str | None):
    """The daemon's configuration for the simulated tram (sources: the emulators)."""
    from edge.config import config_from_mapping

    return config_from_mapping(simulated_mapping(scenario, run, data_dir, tram, config_path),
                               source=f"--simulate {scenario.run.name}")


def simulated_mapping(scenario, run, data_dir: Path, tram: SimulatedTram, config_path: str | None) -> dict:
    """The configuration mapping (the TOML's tables) of `simulated_config`: what a daemon
    in a process of its own reads from a file (the tram's ADC then on its serial pty)."""
    base: dict = {}
    if config_path:
        with open(config_path, "rb") as f:
            base = tomllib.load(f)
    for k in ("sources", "channels", "status", "vehicle"):
        base.pop(k, None)
    socket_path = data_dir.absolute() / "status.sock"
    if len(str(socket_path).encode()) > 100:
        socket_path = Path(f"/tmp/roughlog-sim-{os.getpid()}.sock")
    storage = dict(base.pop("storage", {}))
    storage["data_dir"] = str(data_dir)
    storage.setdefault("rotate_interval_s", 60.0)
    if tram.adc_kind == "serial":
        adc = {"kind": "serial", "serial": {"port": tram.adc_pty.slave_path}}
    else:
        adc = {"kind": "can", "can": {"interface": "virtual", "channel": tram.channel, "fd": True}}
    mapping = {
        **base,
        "vehicle": {"id": scenario.run.vehicle_id},
        "sources": {"adc": {**adc, "sample_rate_hz": float(run.sample_rate_hz), "adc_id": 0,
                            **_simulated_anti_alias(scenario, float(run.sample_rate_hz))},
                    "gps": {"port": tram.pty.slave_path, "baud": int(scenario.gps.baud)}},
        "channels": [{"id": i, "axle_box": c.axle_box, "side": c.rail, "sensor_id": scenario.run.sensor_id}
                     for i, c in enumerate(scenario.acquisition.channels)],
        "vehicle_track": {f.name: getattr(scenario.vehicle_track, f.name)
                          for f in dataclasses.fields(scenario.vehicle_track)},
        "storage": storage,
        "status": {"socket": str(socket_path)},
    }
    return mapping


def run_simulated(scenario_name: str, data_dir: Path, speedup: float = DEFAULT_SPEEDUP, loop: bool = False,
                  config_path: str | None = None, out=sys.stdout) -> int:
    from edge.config import ConfigError
    from edge.daemon import Daemon
    from edge.progress import Progress, stream_is_terminal
    from sim.run import write_truth_csv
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
    # said at once: simulating (or reading the cache) takes seconds to a minute
    print(f"roughlog: preparing the simulated tram, scenario {scenario.run.name!r} ...", file=out, flush=True)
    # ROUGHLOG_SIM_CACHE: where simulated runs are kept (tests share one); default DATA_DIR/.simcache
    run = load_simulated_run(scenario, Path(os.environ.get("ROUGHLOG_SIM_CACHE") or data_dir / ".simcache"))
    truth = data_dir / "truth" / f"{scenario.run.name}.csv"
    truth.parent.mkdir(exist_ok=True)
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
    stop_requested = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop_requested.set()
        daemon.request_stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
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
