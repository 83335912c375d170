"""The simulated tram: a simulated run played lap after lap through the emulated ADC and GPS.

`load_simulated_run` simulates a scenario once (`sim.run.simulate_scenario`) and
caches the run (counts, NMEA lines, truth) in an ``.npz``; `SimulatedTram` plays it
through the emulators of `hil.emulators` (CAN FD frames on a python-can bus, or the
serial ADC framing on a pty; the GPS receiver's NMEA on a pty), lap after lap with
``loop``; `simulated_config` / `simulated_mapping` are the daemon configuration whose
sources are those emulators. Used by ``roughlog run --simulate``
(`edge.commands.run`), `hil.looped`, the daemon tests and ``bench/daemon.py``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import threading
import time
import tomllib
import uuid
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from edge.progress import Progress
from edge.service.config import config_from_mapping
from hil.emulators import EmulatedAdc, EmulatedGps, EmulatedSerialAdc, gps_sentences_from_lines
from hil.ptypair import PtyPair

LOG = logging.getLogger("roughlog.run")

__all__ = ["SimulatedTram", "lap_gps_lines", "load_simulated_run", "simulated_config", "simulated_mapping"]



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


def place_truth_csv(scenario, run, cache_dir: Path, dest: Path) -> None:
    """Put the run's truth CSV at `dest`: written once per simulation cache entry (about 4 s
    for the line's 2 M rows), then hard-linked (or copied) into the data directory, so that
    a run with a warm cache does not format it again (docs/performance.md, start-up)."""
    from sim.run import write_truth_csv

    cached = cache_dir / f"{scenario.run.name}-{_scenario_key(scenario)}.truth.csv"
    if not cached.exists():
        tmp = cached.with_name(cached.name + f".{os.getpid()}.tmp")
        write_truth_csv(tmp, run.truth_distance_m, run.truth_roughness_m)
        os.replace(tmp, cached)
    try:
        if dest.exists() and os.path.samefile(cached, dest):
            return
    except OSError:
        pass
    tmp = dest.with_name(dest.name + f".{os.getpid()}.tmp")
    try:
        os.link(cached, tmp)
    except OSError:  # another filesystem, or links refused: a plain copy
        import shutil

        shutil.copyfile(cached, tmp)
    os.replace(tmp, dest)


def lap_gps_lines(scenario, lap: int, duration_s: float):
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

        if adc not in ("can", "serial"):
            raise ValueError(f"adc must be 'can' or 'serial', got {adc!r}")
        if bus is not None and adc != "can":
            raise ValueError("a bus is for the CAN ADC (adc='can'); the serial ADC has its own pty")
        self.run = run
        self.speedup = float(speedup)
        self.loop = loop
        self.adc_kind = adc
        self.duration_s: float = run.counts.shape[0] / run.true_sample_rate_hz  # one lap [s]
        # lap -> that lap's NMEA lines (default: synthesised while the previous lap plays)
        self.lap_lines = lap_lines or (lambda lap: lap_gps_lines(run.scenario, lap, self.duration_s))
        self.channel = f"roughlog-sim-{uuid.uuid4().hex[:8]}"
        self._own_bus = adc == "can" and bus is None
        self.bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False) \
            if self._own_bus else bus
        self.adc_pty = PtyPair() if adc == "serial" else None
        self.pty = PtyPair()
        self.lap = 0
        self.adc: EmulatedAdc | EmulatedSerialAdc | None = None
        self.gps: EmulatedGps | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0: float | None = None

    def _start_lap(self, lap: int, start_mono: float, lines=None) -> None:
        run = self.run
        first_counter = run.first_counter + lap * run.counts.shape[0]
        if self.adc_kind == "serial":
            assert self.adc_pty is not None  # made for the serial ADC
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
        assert self.adc is not None and self.gps is not None and self.t0 is not None  # start() began lap 0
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
                and self.gps is not None and self.gps.finished.is_set())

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


def simulated_config(scenario, run, data_dir: Path, tram: SimulatedTram, config_path: str | None):
    """The daemon's configuration for the simulated tram (sources: the emulators)."""
    return config_from_mapping(simulated_mapping(scenario, run, data_dir, tram, config_path),
                               source=f"--simulate {scenario.run.name}")


def _simulated_anti_alias(scenario, sample_rate_hz: float) -> dict:
    """The simulated ADC's own anti-alias filter (sim/sensor.py) as [sources.adc.anti_alias]."""
    from edge.core.acquisition import recording_anti_alias

    aa, _ = recording_anti_alias({"scenario": scenario.to_mapping()}, sample_rate_hz)
    return {"anti_alias": aa.to_mapping()} if aa is not None else {}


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
        assert tram.adc_pty is not None  # made for the serial ADC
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
