"""A day of service: one route, one timetable, many passes of the same tram (docs/scenario.md "Service day").

A service-day scenario is a TOML file with a ``[day]`` table (docs/scenario.md):
the route's rail roughness ``[roughness]`` (one profile along the whole route,
route chainage 0..length_m), the track stretches ``[track]`` (``sim.route_model``),
the bogie ``[bogie]``, the timetable ``[day]`` (passes, headway, cruise speeds,
stops, braking for traffic) and the usual ``[run]``, ``[vehicle_track]``,
``[acquisition]``, ``[gps]``, ``[route]`` tables of a single-run scenario.

    day = load_day("service-day")
    report = write_day(day, "out/")   # out/pass-01/raw.mcap ..., out/rail.csv, out/wheel.csv, out/track.json, out/day.json

Each pass is simulated by ``sim.route_model.PassModel`` (the fast pass) and written
as the daemon writes a run (``sim.run._write_stream``: raw MCAP v1, the pass's own
UTC and monotonic times, GPS NMEA and fixes). The wheel's angle runs on from pass
to pass: the rolled distance at the start of pass k+1 is the one at the end of pass
k (going back the wheel rolls the other way: the tram does not turn round, so the
measured axle box stays on the same rail and the other axle of the bogie stays at
chainage - axle_spacing_m).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from edge.core.params import VehicleTrack
from sim.scenario import (BUILTIN_DIR, AcquisitionConfig, GpsConfig, RoughnessConfig, RouteConfig, RunInfo,
                          ScenarioError, SpeedConfig, _read_channels, _read_outages, _read_roughness, _read_table,
                          _read_vehicle_track, _as_mapping)
from sim import route_model as rm

DAY_DIR = BUILTIN_DIR / "days"  # built-in service days (apart: sim.scenario.builtin_names lists single runs)
LEAD_IN_S = 2.0  # each recording starts this long before departure (standing at the terminus)
TAIL_S = 2.0     # and ends this long after arrival


@dataclass(frozen=True)
class StretchConfig:
    """One [[track.stretches]] entry: a kind (built-in values) and/or explicit foundation keys, up to end_m."""

    end_m: float = 0.0
    kind: str = "ballast"
    name: str | None = None
    foundation_stiffness_n_per_m2: float | None = None
    foundation_damping_ns_per_m2: float | None = None

    def _validate(self, where: str) -> None:
        if self.kind not in rm.BUILTIN_TRACKS and (self.foundation_stiffness_n_per_m2 is None
                                                   or self.foundation_damping_ns_per_m2 is None):
            raise ScenarioError(f"{where}.kind must be one of {', '.join(rm.BUILTIN_TRACKS)} "
                                f"or both foundation keys given, got {self.kind!r}")
        for key in rm.TRACK_KEYS:
            v = getattr(self, key)
            if v is not None and (v < 0 or (v == 0 and key.startswith("foundation_stiffness"))):
                raise ScenarioError(f"{where}.{key} must be > 0, got {v!r}")


@dataclass(frozen=True)
class TrackConfig:
    """[track]: stretches along the route chainage (each up to its end_m) and the transition length."""

    transition_m: float = 2.0
    stretches: tuple[StretchConfig, ...] = (StretchConfig(end_m=1e9),)

    def layout(self, base: VehicleTrack) -> rm.TrackLayout:
        out = []
        start = -1e6  # the first stretch continues before chainage 0 (the mesh reaches out there)
        for i, s in enumerate(self.stretches):
            vals = dict(rm.BUILTIN_TRACKS.get(s.kind, {}))
            for key in rm.TRACK_KEYS:
                if getattr(s, key) is not None:
                    vals[key] = getattr(s, key)
            end = s.end_m if i < len(self.stretches) - 1 else max(s.end_m, start + 1.0) + 1e6
            out.append(rm.Stretch(s.name or f"{i + 1}-{s.kind}", start, end, vals["foundation_stiffness_n_per_m2"],
                                  vals["foundation_damping_ns_per_m2"], kind=s.kind))
            start = s.end_m
        try:
            return rm.TrackLayout(tuple(out), self.transition_m)
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None


def _read_track(values: Any, where: str) -> TrackConfig:
    def stretches(v: Any, w: str) -> tuple[StretchConfig, ...]:
        if not isinstance(v, (list, tuple)) or not v:
            raise ScenarioError(f"{w} must be a non-empty array of tables ([[{w}]])")
        out = tuple(_read_table(StretchConfig, x, f"{w}[{i}]") for i, x in enumerate(v))
        for i in range(1, len(out)):
            if out[i].end_m <= out[i - 1].end_m:
                raise ScenarioError(f"{w}[{i}].end_m ({out[i].end_m}) must be > {w}[{i - 1}].end_m ({out[i - 1].end_m})")
        return out

    cfg = _read_table(TrackConfig, values, where, {"stretches": stretches})
    if cfg.transition_m < 0:
        raise ScenarioError(f"{where}.transition_m must be >= 0, got {cfg.transition_m!r}")
    return cfg


@dataclass(frozen=True)
class BogieConfig:
    """[bogie]: the other axle of the measured wheel's bogie on the same rail (0: one wheel alone)."""

    axle_spacing_m: float = 1.8

    def _validate(self, where: str) -> None:
        if not 0 <= self.axle_spacing_m <= 4.0:
            raise ScenarioError(f"{where}.axle_spacing_m must be 0 (none) .. 4 m (within the moving mesh), "
                                f"got {self.axle_spacing_m!r}")


@dataclass(frozen=True)
class DayConfig:
    """[day]: the timetable."""

    passes: int = 12
    first_departure_utc: str = "2026-03-02T06:00:00Z"
    headway_s: float = 900.0
    start_m: float = 10.0          # the terminus at the low-chainage end (route chainage)
    end_m: float | None = None     # the other terminus (default roughness.length_m - start_m)
    stops_m: tuple[float, ...] = ()
    dwell_s: float = 20.0
    cruise_min_mps: float = 6.0
    cruise_max_mps: float = 16.0
    accel_mps2: float = 1.0
    brake_mps2: float = 1.0
    traffic_slowdowns: float = 0.5   # probability per leg of braking to a lower speed for a while
    seed: int | None = None

    def _validate(self, where: str) -> None:
        RunInfo(start_utc=self.first_departure_utc)._validate(f"{where}.first_departure_utc")
        if self.passes < 1:
            raise ScenarioError(f"{where}.passes must be >= 1, got {self.passes!r}")
        for name in ("headway_s", "accel_mps2", "brake_mps2", "cruise_min_mps"):
            if getattr(self, name) <= 0:
                raise ScenarioError(f"{where}.{name} must be > 0, got {getattr(self, name)!r}")
        if self.cruise_max_mps < self.cruise_min_mps:
            raise ScenarioError(f"{where}.cruise_max_mps must be >= cruise_min_mps")
        if self.dwell_s < 0 or not 0 <= self.traffic_slowdowns <= 1:
            raise ScenarioError(f"{where}.dwell_s must be >= 0 and traffic_slowdowns within 0..1")


@dataclass(frozen=True)
class ServiceDay:
    """A whole service-day scenario (docs/scenario.md "Service day")."""

    run: RunInfo = RunInfo()
    vehicle_track: VehicleTrack = VehicleTrack()
    roughness: RoughnessConfig = RoughnessConfig()
    track: TrackConfig = TrackConfig()
    bogie: BogieConfig = BogieConfig()
    day: DayConfig = DayConfig()
    acquisition: AcquisitionConfig = AcquisitionConfig()
    gps: GpsConfig = GpsConfig()
    route: RouteConfig = RouteConfig()
    source: str | None = field(default=None, compare=False)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str | None = None) -> "ServiceDay":
        builders = {
            "run": lambda v, w: _read_table(RunInfo, v, w),
            "vehicle_track": _read_vehicle_track,
            "roughness": _read_roughness,
            "track": _read_track,
            "bogie": lambda v, w: _read_table(BogieConfig, v, w),
            "day": lambda v, w: _read_table(DayConfig, v, w, {"stops_m": lambda x, ww: tuple(float(y) for y in x)}),
            "acquisition": lambda v, w: _read_table(AcquisitionConfig, v, w, {"channels": _read_channels}),
            "gps": lambda v, w: _read_table(GpsConfig, v, w, {"outages": _read_outages}),
            "route": lambda v, w: _read_table(RouteConfig, v, w),
        }
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            if key not in builders:
                raise ScenarioError(f"unknown key {key} (known tables of a service day: {', '.join(builders)})")
            kwargs[key] = builders[key](value, key)
        out = cls(source=source, **kwargs)
        out._validate_together()
        return out

    def _validate_together(self) -> None:
        a, b = self.day.start_m, self.end_m
        if not (self.bogie.axle_spacing_m + 1.0 <= a < b <= self.roughness.length_m - 1.0):
            raise ScenarioError(f"day.start_m ({a}) .. day.end_m ({b}) must lie within the roughness "
                                f"(1 m + bogie.axle_spacing_m .. roughness.length_m - 1 m)")
        for i, s in enumerate(self.day.stops_m):
            if not a + 20 < s < b - 20:
                raise ScenarioError(f"day.stops_m[{i}] ({s}) must be more than 20 m inside the termini ({a} .. {b})")
        if self.route.polyline:
            raise ScenarioError("route.polyline: a service day runs on a straight route (start point and heading)")
        if self.gps.outages:
            raise ScenarioError("gps.outages are not supported in a service day")
        self.track.layout(self.vehicle_track)

    @property
    def end_m(self) -> float:
        return self.roughness.length_m - self.day.start_m if self.day.end_m is None else self.day.end_m

    def with_passes(self, n: int) -> "ServiceDay":
        """The same day cut to its first n passes (tests, quick looks)."""
        return dataclasses.replace(self, day=dataclasses.replace(self.day, passes=min(n, self.day.passes)))

    def to_mapping(self) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(self):
            if f.name == "source":
                continue
            value = getattr(self, f.name)
            out[f.name] = dataclasses.asdict(value) if f.name == "vehicle_track" else _as_mapping(value)
        return out


def builtin_day_names() -> list[str]:
    return sorted(p.stem for p in DAY_DIR.glob("*.toml"))


def is_day_file(name_or_path: str | os.PathLike) -> bool:
    """True if the scenario (a built-in name or a TOML file) is a service day (has a [day] table)."""
    path = _resolve(name_or_path)
    if path is None:
        return False
    try:
        return "day" in tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError):
        return False


def _resolve(name_or_path: str | os.PathLike | None) -> Path | None:
    if name_or_path is None:
        return None
    text = os.fspath(name_or_path)
    p = Path(text)
    if p.is_file():
        return p
    b = DAY_DIR / f"{text}.toml"
    if os.sep not in text and not text.endswith(".toml") and b.is_file():
        return b
    return None


def load_day(name_or_path: str | os.PathLike) -> ServiceDay:
    path = _resolve(name_or_path)
    if path is None:
        raise ScenarioError(f"no service-day scenario {os.fspath(name_or_path)!r} (a TOML file or a built-in name)")
    try:
        values = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    if "day" not in values:
        raise ScenarioError(f"{path}: not a service day (no [day] table)")
    return ServiceDay.from_mapping(values, source=str(path))


# ---------------------------------------------------------------------------
# The timetable: each pass's speed profile


@dataclass(frozen=True)
class PassPlan:
    """One pass: where from and to, when, how fast (a time table of speed, piecewise constant acceleration)."""

    index: int
    direction: int            # +1: towards increasing chainage
    start_chainage_m: float
    end_chainage_m: float
    departure_utc_ns: int     # when the tram leaves the terminus (the recording starts LEAD_IN_S before)
    speed_points: tuple[tuple[float, float], ...]  # (t_s from the recording's start, speed_mps)
    cruise_mps: tuple[float, ...]                  # per leg
    wheel_start_m: float = 0.0                     # rolled distance of the wheel at the start

    @property
    def length_m(self) -> float:
        return abs(self.end_chainage_m - self.start_chainage_m)

    @property
    def recording_start_utc_ns(self) -> int:
        return self.departure_utc_ns - int(round(LEAD_IN_S * 1e9))

    @property
    def duration_s(self) -> float:
        return self.speed_points[-1][0]


def _leg_points(length_m: float, v_c: float, acc: float, brake: float, slow: tuple[float, float, float] | None):
    """(dt, v) corners of one leg from standstill to standstill covering length_m exactly.

    slow: (where along the leg as a fraction, speed_mps, length_m) of a traffic slow-down, or None.
    """
    pts: list[tuple[float, float]] = []
    # distances of the ramps
    d_up = v_c * v_c / (2 * acc)
    d_down = v_c * v_c / (2 * brake)
    if d_up + d_down > 0.8 * length_m:  # a short leg: lower the cruise speed so it is reached
        v_c = math.sqrt(0.8 * length_m / (1 / (2 * acc) + 1 / (2 * brake)))
        d_up, d_down = v_c * v_c / (2 * acc), v_c * v_c / (2 * brake)
        slow = None
    segs: list[tuple[float, float]] = [(v_c / acc, v_c)]  # (duration, speed at its end)
    used = d_up + d_down
    if slow is not None:
        frac, v_s, d_s = slow
        v_s = min(v_s, 0.7 * v_c)
        d_b = (v_c * v_c - v_s * v_s) / (2 * brake)
        d_a = (v_c * v_c - v_s * v_s) / (2 * acc)
        room = length_m - used - d_b - d_a - d_s
        if room > 20.0:
            before = frac * room
            after = room - before
            segs += [(before / v_c, v_c), ((v_c - v_s) / brake, v_s), (d_s / v_s, v_s), ((v_c - v_s) / acc, v_c),
                     (after / v_c, v_c)]
            used = length_m
    if used < length_m:
        segs.append(((length_m - used) / v_c, v_c))
    segs.append((v_c / brake, 0.0))
    for dt, v in segs:
        pts.append((dt, v))
    return pts


def plan_passes(day: ServiceDay) -> list[PassPlan]:
    """Each pass's direction, departure and speed profile, from the timetable and its seed."""
    cfg = day.day
    rng = np.random.default_rng([day.run.seed if cfg.seed is None else cfg.seed, 0xDA7])
    t0 = RunInfo(start_utc=cfg.first_departure_utc).start_utc_ns
    lo, hi = cfg.start_m, day.end_m
    plans = []
    wheel = 0.0
    for k in range(cfg.passes):
        direction = 1 if k % 2 == 0 else -1
        stops = sorted(cfg.stops_m)
        marks = [lo, *stops, hi] if direction > 0 else [hi, *stops[::-1], lo]
        # cruise speeds spread evenly over the range across the day (shuffled), +-5 % per leg
        base = cfg.cruise_min_mps + (cfg.cruise_max_mps - cfg.cruise_min_mps) * ((k * 7) % cfg.passes) / max(1, cfg.passes - 1)
        pts: list[tuple[float, float]] = [(0.0, 0.0), (LEAD_IN_S, 0.0)]
        t = LEAD_IN_S
        cruise = []
        for leg in range(len(marks) - 1):
            length = abs(marks[leg + 1] - marks[leg])
            v_c = float(np.clip(base * (1 + 0.05 * rng.standard_normal()), cfg.cruise_min_mps, cfg.cruise_max_mps))
            slow = None
            if rng.random() < cfg.traffic_slowdowns:
                slow = (float(rng.random()), float(rng.uniform(2.0, 5.0)), float(rng.uniform(20.0, 80.0)))
            corners = _leg_points(length, v_c, cfg.accel_mps2, cfg.brake_mps2, slow)
            cruise.append(round(max(v for _, v in corners), 3))
            for dt, v in corners:
                t += dt
                pts.append((t, v))
            if leg < len(marks) - 2:
                t += cfg.dwell_s
                pts.append((t, 0.0))
        t += TAIL_S
        pts.append((t, 0.0))
        dep = t0 + int(round(k * cfg.headway_s * 1e9))
        plans.append(PassPlan(k + 1, direction, marks[0], marks[-1], dep, tuple(pts), tuple(cruise), wheel))
        wheel += direction * abs(hi - lo)
    return plans


# ---------------------------------------------------------------------------
# Simulation and files


class DaySimulator:
    """The day's fixed parts (rail and wheel profiles, track, model) and one pass at a time."""

    def __init__(self, day: ServiceDay) -> None:
        from sim.roughness import generate_profile
        from sim.scenario import Scenario, roughness_spec

        self.day = day
        seed = day.roughness.seed if day.roughness.seed is not None else day.run.seed
        self.profile = generate_profile(roughness_spec(Scenario(roughness=day.roughness)), seed=seed)
        self.layout = day.track.layout(day.vehicle_track)
        a = day.bogie.axle_spacing_m
        self.wheel_positions_m = (0.0, -a) if a > 0 else (0.0,)
        from sim.model import ModelOptions

        self.model = rm.PassModel(self.layout, day.vehicle_track, ModelOptions(), self.wheel_positions_m,
                                  sample_rate_hz=day.acquisition.sample_rate_hz)
        self.plans = plan_passes(day)
        acq = day.acquisition
        self.true_rate_hz = acq.sample_rate_hz * (1.0 + acq.clock_error_ppm * 1e-6)

    def pass_input(self, plan: PassPlan) -> tuple[rm.PassInput, np.ndarray]:
        """The model's input on the internal grid, and the rolled distance of the wheel there."""
        from sim.speed import SpeedTable

        sp = SpeedTable(points=plan.speed_points, against="time")
        dt_out = 1.0 / self.true_rate_hz
        n_out = int(math.floor(plan.duration_s / dt_out + 1e-9)) + 1
        r = self.model.ratio
        t = np.arange((n_out - 1) * r + 1) * (dt_out / r)
        s, v, a = (np.asarray(x, float) for x in sp.state(t))
        d = plan.direction
        c = plan.start_chainage_m + d * s
        rolled = plan.wheel_start_m + d * s
        rail = self.profile.at(np.clip(c, 0.0, self.day.roughness.length_m))
        delta = [rail + self.profile.wheel_at(rolled)]
        for r_other in self.wheel_positions_m[1:]:
            # the other axle stays at chainage c - spacing both ways (r_other < 0); rail only
            delta.append(self.profile.at(np.clip(c + r_other, 0.0, self.day.roughness.length_m)))
        return rm.PassInput(c, v, a, np.stack(delta, axis=1), d), rolled

    def simulate_pass(self, plan: PassPlan, progress: Callable[[float], None] | None = None):
        """(accel at the output rate, chainage, speed) of one pass (true acceleration, before the sensor)."""
        pi, _ = self.pass_input(plan)
        n_out = (len(pi.speed_mps) - 1) // self.model.ratio + 1
        acc = self.model.accel(pi, n_out, progress)
        sel = slice(0, len(pi.speed_mps), self.model.ratio)
        return acc, pi.chainage_m[sel][:n_out], pi.speed_mps[sel][:n_out]

    def pass_scenario(self, plan: PassPlan):
        """The single-run ``Scenario`` view of one pass (metadata, GPS, sensor, writer reuse it)."""
        from sim.scenario import Scenario

        start = _dt.datetime.fromtimestamp(plan.recording_start_utc_ns / 1e9, tz=_dt.timezone.utc)
        run = dataclasses.replace(self.day.run, name=f"{self.day.run.name}-pass{plan.index:02d}",
                                  run_id=f"sim-{self.day.run.name}-{self.day.run.seed}-pass{plan.index:02d}",
                                  start_utc=start.strftime("%Y-%m-%dT%H:%M:%S") + f".{start.microsecond:06d}Z")
        from sim.scenario import SimulationConfig

        return Scenario(run=run, vehicle_track=self.day.vehicle_track, acquisition=self.day.acquisition,
                        gps=self.day.gps, route=pass_route_config(self.day, plan),
                        simulation=SimulationConfig(end_m=plan.length_m),
                        speed=SpeedConfig(profile="table", against="time", points=plan.speed_points),
                        roughness=dataclasses.replace(self.day.roughness, length_m=max(plan.length_m + 2.0, 2.0),
                                                      corrugations=()),
                        )


    def pass_run(self, plan: PassPlan):
        """One pass as the simulated tram plays it (hil.tram: counts, NMEA lines, truth, clocks).

        The truth is the roughness under the measured wheel (rail + wheel) against run
        distance, every 1 mm.
        """
        from types import SimpleNamespace

        from sim.gps import synthesize_gps
        from sim.run import _RunSpeed
        from sim.sensor import SensorModel
        from sim.speed import SpeedTable

        day = self.day
        acc, chain, speed = self.simulate_pass(plan)
        sensor = SensorModel(day.acquisition, seed=day.run.seed * 1000 + plan.index)
        so = sensor.process(acc)
        route, offset = _route_for(day, plan)
        sp = _RunSpeed(SpeedTable(points=plan.speed_points, against="time"), 0.0, 0.0, 0.0)
        gps = synthesize_gps(day.gps, route, sp, plan.duration_s, plan.recording_start_utc_ns,
                             altitude_m=day.route.altitude_m, chainage_offset_m=offset, seed=day.run.seed + plan.index)
        x = np.arange(0.0, plan.length_m, 0.001)
        c = plan.start_chainage_m + plan.direction * x
        truth = self.profile.at(c) + self.profile.wheel_at(plan.wheel_start_m + plan.direction * x)
        return SimpleNamespace(scenario=self.pass_scenario(plan), counts=so.counts, clipped=so.clipped,
                               scale_mps2_per_count=sensor.scale_mps2_per_count,
                               sample_rate_hz=day.acquisition.sample_rate_hz, true_sample_rate_hz=self.true_rate_hz,
                               first_counter=day.acquisition.counter_start, gps=gps, accel_mps2=acc,
                               position_m=np.abs(chain - plan.start_chainage_m), speed_mps=speed,
                               truth_distance_m=x, truth_roughness_m=truth,
                               start_utc_ns=plan.recording_start_utc_ns, route=route, route_offset_m=offset)


def pass_route_config(day: ServiceDay, plan: PassPlan) -> RouteConfig:
    """The route on Earth of one pass: a straight line from where it starts, along its direction of travel.

    Chainage 0 of this route is the pass's start (route chainage start_chainage_m of the
    day's line, which runs from [route]'s start point along its heading).
    """
    from sim.gps import _course_deg, build_route

    fwd = build_route(day.route, day.roughness.length_m + 20.0)
    lat, lon = fwd.point_at(plan.start_chainage_m)
    course = float(_course_deg(fwd, np.asarray([plan.start_chainage_m]))[0])
    heading = course if plan.direction > 0 else (course + 180.0) % 360.0
    return dataclasses.replace(day.route, start_lat_deg=float(lat), start_lon_deg=float(lon), heading_deg=heading)


def _route_for(day: ServiceDay, plan: PassPlan):
    """The pass's route (``pass_route_config``) and the chainage offset of its start on it (0)."""
    from sim.gps import build_route

    return build_route(pass_route_config(day, plan), plan.length_m + 20.0), 0.0


def write_day(day: ServiceDay, out_dir: str | os.PathLike, progress: Callable[[float], None] | None = None,
              log: Callable[[str], None] | None = None) -> dict:
    """Simulate the day and write every pass and the truth files (docs/scenario.md "Service day files")."""
    from sim.run import SimChunk, _write_stream, run_metadata, write_truth_csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim = DaySimulator(day)
    passes = []
    for plan in sim.plans:
        pdir = out / f"pass-{plan.index:02d}"
        pdir.mkdir(exist_ok=True)
        pr = sim.pass_run(plan)
        scen = pr.scenario
        n = len(pr.accel_mps2)
        fs = sim.true_rate_hz
        chunk = SimChunk(0, np.arange(n) / fs, pr.accel_mps2, pr.counts, pr.clipped, pr.position_m, pr.speed_mps)
        route, offset, gps = pr.route, pr.route_offset_m, pr.gps
        so = pr
        meta = run_metadata(scen, pr.scale_mps2_per_count, 0.0)
        meta = dataclasses.replace(meta, extra={**meta.extra, "service_day": {
            "pass": plan.index, "direction": plan.direction, "start_chainage_m": plan.start_chainage_m,
            "end_chainage_m": plan.end_chainage_m, "wheel_start_m": plan.wheel_start_m,
            "axle_spacing_m": day.bogie.axle_spacing_m}})
        _write_stream(pdir / "raw.mcap", meta, scen, iter([chunk]), gps, plan.recording_start_utc_ns)
        with open(pdir / "route.geojson", "w", encoding="utf-8") as f:
            json.dump(route.to_geojson(), f)
        passes.append({"pass": plan.index, "raw": f"pass-{plan.index:02d}/raw.mcap",
                       "route": f"pass-{plan.index:02d}/route.geojson", "direction": plan.direction,
                       "start_chainage_m": plan.start_chainage_m, "end_chainage_m": plan.end_chainage_m,
                       "route_chainage_offset_m": offset,
                       "recording_start_utc_ns": plan.recording_start_utc_ns, "departure_utc_ns": plan.departure_utc_ns,
                       "duration_s": plan.duration_s, "samples": n, "clipped": so.clipped.tolist(),
                       "cruise_mps": list(plan.cruise_mps), "speed_points": [list(p) for p in plan.speed_points],
                       "wheel_start_m": plan.wheel_start_m})
        if progress is not None:
            progress(plan.duration_s)
        if log is not None:
            log(f"pass {plan.index:2d}: {'out ' if plan.direction > 0 else 'back'} {plan.length_m:.0f} m in "
                f"{plan.duration_s:.1f} s, cruise {', '.join(f'{v:.1f}' for v in plan.cruise_mps)} m/s")
    # truth: the rail along the route, one wheel revolution, the track stretches
    x = np.asarray(sim.profile.distance_m)
    step = max(1, int(round(0.001 / float(x[1] - x[0]))))
    write_truth_csv(out / "rail.csv", x[::step], np.asarray(sim.profile.roughness_m)[::step])
    wx = np.asarray(sim.profile.wheel_distance_m) if sim.profile.wheel_distance_m is not None else np.array([0.0, 1.0])
    wr = np.asarray(sim.profile.wheel_roughness_m) if sim.profile.wheel_roughness_m is not None else np.zeros(2)
    with open(out / "wheel.csv", "w", encoding="ascii") as f:
        f.write("rolled_m,roughness_m\n")
        np.savetxt(f, np.column_stack([wx, wr]), fmt=("%.6f", "%.9e"), delimiter=",")
    track = {"transition_m": sim.layout.transition_m, "axle_spacing_m": day.bogie.axle_spacing_m,
             "vehicle_track": dataclasses.asdict(day.vehicle_track),
             "stretches": [{"name": s.name, "kind": s.kind, "start_m": max(s.start_m, 0.0),
                            "end_m": min(s.end_m, day.roughness.length_m),
                            "foundation_stiffness_n_per_m2": s.foundation_stiffness_n_per_m2,
                            "foundation_damping_ns_per_m2": s.foundation_damping_ns_per_m2}
                           for s in sim.layout.stretches]}
    with open(out / "track.json", "w", encoding="utf-8") as f:
        json.dump(track, f, indent=1)
    manifest = {"format": "roughlog service day 1", "name": day.run.name, "scenario": day.to_mapping(),
                "passes": passes, "rail": "rail.csv", "wheel": "wheel.csv", "track": "track.json",
                "wheel_circumference_m": float(wx[-1])}
    with open(out / "day.json", "w", encoding="utf-8") as f:
        json.dump(manifest, f, indent=1)
    return {"dir": str(out), "passes": len(passes), "samples": int(sum(p["samples"] for p in passes)),
            "duration_s": float(sum(p["duration_s"] for p in passes)), "stats": dataclasses.asdict(sim.model.stats)}
