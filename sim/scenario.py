"""Scenario files (TOML): what a simulated run is.

A scenario names the track and vehicle (Table 2 by default), the roughness, the
speed profile, the acquisition chain (ADC rate, channels, range, resolution,
noise), the GPS receiver and the route on Earth. Every key is documented in
docs/scenario.md; an unknown key, a value of the wrong type and a physically
impossible value are refused with a `ScenarioError` naming the key
(``roughness.lambda_min_m``, ``speed.accel_mps2``, ...).

    scenario = load_scenario("paper")              # a built-in (sim/scenarios/paper.toml)
    scenario = load_scenario("my-run.toml")        # a file
    scenario = Scenario.from_mapping(tomllib.loads(text))

All tables are frozen dataclasses; `Scenario.to_mapping()` gives back the
normalised TOML-like mapping (stored in the raw file's metadata).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping

from edge.core.params import ParameterError, VehicleTrack

BUILTIN_DIR = Path(__file__).with_name("scenarios")
DEFAULT_SCENARIO = "paper"


class ScenarioError(ParameterError):
    """A scenario is malformed or physically impossible; the message names the key."""


# ---------------------------------------------------------------------------
# Generic table reading: unknown keys refused, types checked, names in messages.

def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _coerce(value: Any, annotation: Any, key: str) -> Any:
    """Check/convert one TOML value against a field annotation; ScenarioError names `key`."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], key)
    if annotation is float:
        if not _is_number(value):
            raise ScenarioError(f"{key} must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ScenarioError(f"{key} must be finite, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{key} must be an integer, got {value!r}")
        return int(value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{key} must be true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{key} must be a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(f"{key} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ScenarioError(f"{key} must be an array of {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    raise TypeError(f"unsupported annotation {annotation!r} for {key}")  # pragma: no cover - programming error


def _read_table(cls, values: Any, where: str, nested: Mapping[str, Any] | None = None):
    """Build dataclass `cls` from a TOML table; `nested` maps field name -> builder(values, where)."""
    if values is None:
        values = {}
    if not isinstance(values, Mapping):
        raise ScenarioError(f"{where} must be a table, got {values!r}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in fields(cls) if f.init]
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key not in known:
            raise ScenarioError(f"unknown key {where}.{key} (known: {', '.join(known)})")
        if nested and key in nested:
            kwargs[key] = nested[key](value, f"{where}.{key}")
        else:
            kwargs[key] = _coerce(value, hints[key], f"{where}.{key}")
    obj = cls(**kwargs)
    validate = getattr(obj, "_validate", None)
    if validate is not None:
        validate(where)
    return obj


def _positive(where: str, name: str, value: float | None, allow_zero: bool = False) -> None:
    if value is None:
        return
    if value < 0 or (value == 0 and not allow_zero):
        rel = ">= 0" if allow_zero else "> 0"
        raise ScenarioError(f"{where}.{name} must be {rel}, got {value!r}")


def _as_mapping(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _as_mapping(getattr(obj, f.name)) for f in fields(obj) if f.init and getattr(obj, f.name) is not None}
    if isinstance(obj, tuple):
        return [_as_mapping(v) for v in obj]
    return obj


# ---------------------------------------------------------------------------
# Tables

@dataclass(frozen=True)
class RunInfo:
    """[run]: identity and clock of the simulated run."""

    name: str = "unnamed"
    description: str = ""
    vehicle_id: str = "sim-tram"
    sensor_id: str = "sim-axlebox"
    run_id: str | None = None
    start_utc: str = "2026-01-01T08:00:00Z"
    seed: int = 1

    def _validate(self, where: str) -> None:
        self.start_datetime(where)

    def start_datetime(self, where: str = "run") -> _dt.datetime:
        text = self.start_utc
        try:
            t = _dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
        except ValueError:
            raise ScenarioError(f"{where}.start_utc must be an ISO 8601 UTC time like 2026-01-01T08:00:00Z, got {text!r}") from None
        if t.tzinfo is None:
            raise ScenarioError(f"{where}.start_utc must say it is UTC (end with Z), got {text!r}")
        return t.astimezone(_dt.timezone.utc)

    @property
    def start_utc_ns(self) -> int:
        """Start of the run, ns since 1970-01-01T00:00:00Z (exact integer arithmetic)."""
        delta = self.start_datetime() - _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
        return (delta // _dt.timedelta(microseconds=1)) * 1000


@dataclass(frozen=True)
class Corrugation:
    """One [[roughness.corrugations]] component: a sine of given wavelength and peak amplitude."""

    wavelength_m: float = 0.1
    amplitude_m: float = 50e-6
    phase_rad: float | None = None  # None: random from the seed

    def _validate(self, where: str) -> None:
        _positive(where, "wavelength_m", self.wavelength_m)
        _positive(where, "amplitude_m", self.amplitude_m, allow_zero=True)


@dataclass(frozen=True)
class RoughnessConfig:
    """[roughness]: the random rail roughness and its corrugation components."""

    length_m: float = 30.5
    lambda_min_m: float = 0.02
    lambda_max_m: float = 1.0
    envelope: str = "iso3095"
    extension: str = "slope"
    envelope_table: tuple[tuple[float, float], ...] = ()
    offset_db: float = 0.0
    taper_m: float = 0.5
    spacing_m: float = 0.0005
    seed: int | None = None
    corrugations: tuple[Corrugation, ...] = (Corrugation(),)
    wheel: "WheelConfig | None" = None

    def _validate(self, where: str) -> None:
        _positive(where, "length_m", self.length_m)
        _positive(where, "lambda_min_m", self.lambda_min_m)
        _positive(where, "lambda_max_m", self.lambda_max_m)
        _positive(where, "taper_m", self.taper_m, allow_zero=True)
        _positive(where, "spacing_m", self.spacing_m)
        if self.seed is not None and self.seed < 0:
            raise ScenarioError(f"{where}.seed must be >= 0, got {self.seed!r}")
        if self.lambda_min_m > self.lambda_max_m:
            raise ScenarioError(
                f"{where}.lambda_min_m ({self.lambda_min_m}) must not exceed {where}.lambda_max_m ({self.lambda_max_m})"
            )
        if self.lambda_max_m > self.length_m:
            raise ScenarioError(f"{where}.lambda_max_m ({self.lambda_max_m}) must not exceed {where}.length_m ({self.length_m})")
        if 2 * self.taper_m >= self.length_m:
            raise ScenarioError(f"{where}.taper_m ({self.taper_m}) leaves nothing of {where}.length_m ({self.length_m})")
        if self.envelope not in ("iso3095", "table"):
            raise ScenarioError(f"{where}.envelope must be 'iso3095' or 'table', got {self.envelope!r}")
        if self.extension not in ("slope", "flat"):
            raise ScenarioError(f"{where}.extension must be 'slope' or 'flat', got {self.extension!r}")
        if self.envelope == "table":
            if len(self.envelope_table) < 2:
                raise ScenarioError(f"{where}.envelope_table needs at least 2 [wavelength_m, level_db] rows when envelope = 'table'")
            for i, (wl, _lv) in enumerate(self.envelope_table):
                if wl <= 0:
                    raise ScenarioError(f"{where}.envelope_table[{i}] wavelength must be > 0, got {wl!r}")
        elif self.envelope_table:
            raise ScenarioError(f"{where}.envelope_table is only used with envelope = 'table'")
        for i, c in enumerate(self.corrugations):
            if c.wavelength_m > self.length_m:
                raise ScenarioError(f"{where}.corrugations[{i}].wavelength_m exceeds {where}.length_m")


@dataclass(frozen=True)
class WheelConfig:
    """[roughness.wheel]: an optional wheel roughness, periodic with the circumference."""

    circumference_m: float = math.pi * 0.92
    lambda_min_m: float = 0.02
    lambda_max_m: float = 0.8
    envelope: str = "iso3095"
    extension: str = "slope"
    envelope_table: tuple[tuple[float, float], ...] = ()
    offset_db: float = -5.0
    corrugations: tuple[Corrugation, ...] = ()

    def _validate(self, where: str) -> None:
        _positive(where, "circumference_m", self.circumference_m)
        _positive(where, "lambda_min_m", self.lambda_min_m)
        _positive(where, "lambda_max_m", self.lambda_max_m)
        if self.lambda_min_m > self.lambda_max_m:
            raise ScenarioError(
                f"{where}.lambda_min_m ({self.lambda_min_m}) must not exceed {where}.lambda_max_m ({self.lambda_max_m})"
            )
        if self.lambda_max_m > self.circumference_m:
            raise ScenarioError(f"{where}.lambda_max_m must not exceed {where}.circumference_m")
        if self.envelope not in ("iso3095", "table"):
            raise ScenarioError(f"{where}.envelope must be 'iso3095' or 'table', got {self.envelope!r}")
        if self.extension not in ("slope", "flat"):
            raise ScenarioError(f"{where}.extension must be 'slope' or 'flat', got {self.extension!r}")
        if self.envelope == "table" and len(self.envelope_table) < 2:
            raise ScenarioError(f"{where}.envelope_table needs at least 2 rows when envelope = 'table'")


def _read_wheel(values: Any, where: str) -> WheelConfig:
    return _read_table(WheelConfig, values, where, {"corrugations": _read_corrugations})


def _read_corrugations(values: Any, where: str) -> tuple[Corrugation, ...]:
    if not isinstance(values, (list, tuple)):
        raise ScenarioError(f"{where} must be an array of tables ([[{where}]]), got {values!r}")
    return tuple(_read_table(Corrugation, v, f"{where}[{i}]") for i, v in enumerate(values))


SPEED_PROFILES = ("constant", "acceleration", "table")


@dataclass(frozen=True)
class SpeedConfig:
    """[speed]: the speed profile (constant; constant acceleration from v0; a table)."""

    profile: str = "constant"
    speed_mps: float | None = None
    v0_mps: float | None = None
    accel_mps2: float | None = None
    against: str = "time"
    points: tuple[tuple[float, float], ...] = ()

    _KEYS = {
        "constant": ("speed_mps",),
        "acceleration": ("v0_mps", "accel_mps2"),
        "table": ("points",),
    }

    def _validate(self, where: str) -> None:
        if self.profile not in SPEED_PROFILES:
            raise ScenarioError(f"{where}.profile must be one of {', '.join(SPEED_PROFILES)}, got {self.profile!r}")
        used = set(self._KEYS[self.profile]) | ({"against"} if self.profile == "table" else set())
        for name in ("speed_mps", "v0_mps", "accel_mps2"):
            if getattr(self, name) is not None and name not in used:
                raise ScenarioError(f"{where}.{name} is not used by profile = {self.profile!r} (it uses {', '.join(sorted(used))})")
        if self.points and self.profile != "table":
            raise ScenarioError(f"{where}.points is not used by profile = {self.profile!r}")
        if self.profile == "constant":
            if self.speed_mps is None:
                raise ScenarioError(f"{where}.speed_mps is required for profile = 'constant'")
            if self.speed_mps <= 0:
                raise ScenarioError(f"{where}.speed_mps must be > 0 (a profile that never moves), got {self.speed_mps!r}")
        elif self.profile == "acceleration":
            for name in ("v0_mps", "accel_mps2"):
                if getattr(self, name) is None:
                    raise ScenarioError(f"{where}.{name} is required for profile = 'acceleration'")
            assert self.v0_mps is not None and self.accel_mps2 is not None  # the loop above
            if self.v0_mps < 0:
                raise ScenarioError(f"{where}.v0_mps must be >= 0 (no reversing), got {self.v0_mps!r}")
            if self.v0_mps == 0 and self.accel_mps2 <= 0:
                raise ScenarioError(f"{where}.accel_mps2 must be > 0 when {where}.v0_mps = 0 (the profile never moves)")
        else:
            if self.against not in ("time", "distance"):
                raise ScenarioError(f"{where}.against must be 'time' or 'distance', got {self.against!r}")
            if len(self.points) < 1:
                raise ScenarioError(f"{where}.points is required for profile = 'table': [[x, speed_mps], ...]")
            if not any(v > 0 for _, v in self.points):
                raise ScenarioError(f"{where}.points: all speeds are 0 (the profile never moves)")
            try:
                self.build()
            except ValueError as exc:
                raise ScenarioError(f"{where}.points: {exc}") from None

    def build(self):
        """The `sim.speed` profile object."""
        from sim import speed as sp

        if self.profile == "constant":
            assert self.speed_mps is not None  # __post_init__ refuses a constant profile without it
            return sp.ConstantSpeed(self.speed_mps)
        if self.profile == "acceleration":
            assert self.v0_mps is not None and self.accel_mps2 is not None  # as __post_init__ checked
            return sp.ConstantAcceleration(self.v0_mps, self.accel_mps2)
        return sp.SpeedTable(points=tuple(tuple(p) for p in self.points), against=self.against)


@dataclass(frozen=True)
class SimulationConfig:
    """[simulation]: which stretch of the roughness is run over, and model options."""

    start_m: float = 0.0
    end_m: float | None = None
    contact: str = "linear"
    lead_in_s: float = 0.0
    model: str = "auto"

    def _validate(self, where: str) -> None:
        if self.model not in ("auto", "fast", "step"):
            raise ScenarioError(f"{where}.model must be 'auto' (fast with the linear contact), 'fast' (convolution) "
                                f"or 'step' (time stepping), got {self.model!r}")
        if self.model == "fast" and self.contact != "linear":
            raise ScenarioError(f"{where}.model = 'fast' needs {where}.contact = 'linear' (use model = 'step')")
        _positive(where, "start_m", self.start_m, allow_zero=True)
        _positive(where, "lead_in_s", self.lead_in_s, allow_zero=True)
        if self.end_m is not None and self.end_m <= self.start_m:
            raise ScenarioError(f"{where}.end_m ({self.end_m}) must be > {where}.start_m ({self.start_m})")
        if self.contact not in ("linear", "hertz"):
            raise ScenarioError(f"{where}.contact must be 'linear' or 'hertz', got {self.contact!r}")


@dataclass(frozen=True)
class ChannelConfig:
    """One [[acquisition.channels]] entry: where the accelerometer is mounted."""

    axle_box: str = "1L"
    rail: str | None = "left"
    name: str | None = None

    def _validate(self, where: str) -> None:
        if self.rail not in (None, "left", "right"):
            raise ScenarioError(f"{where}.rail must be 'left' or 'right', got {self.rail!r}")


def _read_channels(values: Any, where: str) -> tuple[ChannelConfig, ...]:
    if not isinstance(values, (list, tuple)) or not values:
        raise ScenarioError(f"{where} must be a non-empty array of tables ([[{where}]])")
    return tuple(_read_table(ChannelConfig, v, f"{where}[{i}]") for i, v in enumerate(values))


@dataclass(frozen=True)
class AcquisitionConfig:
    """[acquisition]: the accelerometer, its anti-alias filter and the ADC."""

    sample_rate_hz: float = 10000.0
    channels: tuple[ChannelConfig, ...] = (ChannelConfig(),)
    adc_bits: int = 16
    adc_range_mps2: float = 500.0
    noise_density_mps2_per_rthz: float = 0.0
    offset_mps2: float = 0.0
    drift_mps2_per_s: float = 0.0
    drift_random_walk_mps2_per_rts: float = 0.0
    anti_alias_hz: float | None = None
    anti_alias_order: int = 4
    high_pass_hz: float | None = None
    high_pass_order: int = 1
    clock_error_ppm: float = 0.0
    block_samples: int = 500
    latency_s: float = 0.002
    counter_start: int = 0

    def _validate(self, where: str) -> None:
        _positive(where, "sample_rate_hz", self.sample_rate_hz)
        if not 2 <= self.adc_bits <= 16:
            raise ScenarioError(f"{where}.adc_bits must be 2..16 (stored as int16), got {self.adc_bits!r}")
        _positive(where, "adc_range_mps2", self.adc_range_mps2)
        for name in ("noise_density_mps2_per_rthz", "drift_random_walk_mps2_per_rts", "latency_s"):
            _positive(where, name, getattr(self, name), allow_zero=True)
        if self.anti_alias_hz is not None:
            _positive(where, "anti_alias_hz", self.anti_alias_hz)
            if self.anti_alias_hz >= self.sample_rate_hz / 2:
                raise ScenarioError(
                    f"{where}.anti_alias_hz ({self.anti_alias_hz}) must be below Nyquist ({self.sample_rate_hz / 2} Hz)"
                )
        if self.high_pass_hz is not None:
            _positive(where, "high_pass_hz", self.high_pass_hz)
            top = self.anti_alias_hz or 0.4 * self.sample_rate_hz
            if self.high_pass_hz >= top:
                raise ScenarioError(f"{where}.high_pass_hz ({self.high_pass_hz}) must be below the anti-alias cut-off ({top} Hz)")
        if not 1 <= self.high_pass_order <= 8:
            raise ScenarioError(f"{where}.high_pass_order must be 1..8, got {self.high_pass_order!r}")
        if not 0 <= self.anti_alias_order <= 12:
            raise ScenarioError(f"{where}.anti_alias_order must be 0 (no filter) .. 12, got {self.anti_alias_order!r}")
        if abs(self.clock_error_ppm) > 1000:
            raise ScenarioError(f"{where}.clock_error_ppm must be within +-1000 ppm, got {self.clock_error_ppm!r}")
        if not 1 <= self.block_samples <= 100000:
            raise ScenarioError(f"{where}.block_samples must be 1..100000, got {self.block_samples!r}")
        if self.counter_start < 0:
            raise ScenarioError(f"{where}.counter_start must be >= 0, got {self.counter_start!r}")

    @property
    def n_channels(self) -> int:
        return len(self.channels)


def _read_outages(values: Any, where: str) -> tuple[tuple[float, float], ...]:
    out = _coerce(values, tuple[tuple[float, float], ...], where)
    for i, (a, b) in enumerate(out):
        if a < 0 or b <= a:
            raise ScenarioError(f"{where}[{i}] must be [start_s, end_s] with 0 <= start_s < end_s, got {[a, b]!r}")
    return out


@dataclass(frozen=True)
class GpsConfig:
    """[gps]: the receiver: rate, quantisation, noise, outages, sentences."""

    rate_hz: float = 10.0
    noise_m: float = 0.0
    noise_correlation_s: float = 0.0
    speed_noise_mps: float = 0.0
    outages: tuple[tuple[float, float], ...] = ()
    outage_output: str = "void"
    talker: str = "GN"
    sentences: tuple[str, ...] = ("RMC", "GGA", "VTG")
    minute_decimals: int = 5
    speed_decimals: int = 3
    time_decimals: int = 2
    latency_s: float = 0.05
    baud: int = 115200
    satellites: int = 12
    hdop: float = 0.8

    def _validate(self, where: str) -> None:
        if not 0.1 <= self.rate_hz <= 20:
            raise ScenarioError(f"{where}.rate_hz must be 0.1..20 Hz, got {self.rate_hz!r}")
        for name in ("noise_m", "noise_correlation_s", "speed_noise_mps", "latency_s"):
            _positive(where, name, getattr(self, name), allow_zero=True)
        if self.outage_output not in ("void", "silent"):
            raise ScenarioError(f"{where}.outage_output must be 'void' or 'silent', got {self.outage_output!r}")
        if self.talker not in ("GP", "GN", "GL", "GA", "BD", "GB"):
            raise ScenarioError(f"{where}.talker must be one of GP, GN, GL, GA, BD, GB, got {self.talker!r}")
        for i, s in enumerate(self.sentences):
            if s not in ("RMC", "GGA", "VTG"):
                raise ScenarioError(f"{where}.sentences[{i}] must be RMC, GGA or VTG, got {s!r}")
        if "RMC" not in self.sentences and "GGA" not in self.sentences:
            raise ScenarioError(f"{where}.sentences must include RMC or GGA (no position otherwise)")
        if not 2 <= self.minute_decimals <= 7:
            raise ScenarioError(f"{where}.minute_decimals must be 2..7, got {self.minute_decimals!r}")
        if not 0 <= self.speed_decimals <= 4:
            raise ScenarioError(f"{where}.speed_decimals must be 0..4, got {self.speed_decimals!r}")
        if not 0 <= self.time_decimals <= 3:
            raise ScenarioError(f"{where}.time_decimals must be 0..3, got {self.time_decimals!r}")
        if self.time_decimals == 0 and self.rate_hz > 1:
            raise ScenarioError(f"{where}.time_decimals = 0 cannot label fixes at {where}.rate_hz = {self.rate_hz}")
        if self.baud < 1200:
            raise ScenarioError(f"{where}.baud must be >= 1200, got {self.baud!r}")
        if not 0 <= self.satellites <= 99:
            raise ScenarioError(f"{where}.satellites must be 0..99, got {self.satellites!r}")
        _positive(where, "hdop", self.hdop)


@dataclass(frozen=True)
class RouteConfig:
    """[route]: where on Earth the run is: a start point and heading, or a polyline."""

    start_lat_deg: float = 52.2053
    start_lon_deg: float = 0.1218
    heading_deg: float = 90.0
    altitude_m: float = 10.0
    polyline: tuple[tuple[float, float], ...] = ()

    def _validate(self, where: str) -> None:
        if not -90 < self.start_lat_deg < 90:
            raise ScenarioError(f"{where}.start_lat_deg must be within (-90, 90), got {self.start_lat_deg!r}")
        if not -180 <= self.start_lon_deg <= 180:
            raise ScenarioError(f"{where}.start_lon_deg must be within [-180, 180], got {self.start_lon_deg!r}")
        if self.polyline:
            if len(self.polyline) < 2:
                raise ScenarioError(f"{where}.polyline needs at least 2 [lat_deg, lon_deg] points")
            for i, (lat, lon) in enumerate(self.polyline):
                if not (-90 < lat < 90 and -180 <= lon <= 180):
                    raise ScenarioError(f"{where}.polyline[{i}] = {[lat, lon]!r} is not a [lat_deg, lon_deg] on Earth")


def _read_roughness(values: Any, where: str) -> RoughnessConfig:
    cfg = _read_table(RoughnessConfig, values, where, {"corrugations": _read_corrugations, "wheel": _read_wheel})
    # S's RoughnessSpec has further rules (band centres, grid resolution): apply them now, by key.
    roughness_spec(Scenario(roughness=cfg))
    return cfg


def roughness_spec(scenario: "Scenario"):
    """The scenario's roughness as a `sim.roughness.RoughnessSpec` (errors name roughness.* keys)."""
    from sim.roughness import RoughnessSpec, WheelRoughnessSpec

    r = scenario.roughness
    envelope = "iso3095" if r.envelope == "iso3095" else tuple(tuple(row) for row in r.envelope_table)
    corr = tuple((c.wavelength_m, c.amplitude_m) if c.phase_rad is None else (c.wavelength_m, c.amplitude_m, c.phase_rad)
                 for c in r.corrugations)
    wheel = None
    if r.wheel is not None:
        w = r.wheel
        wenv = "iso3095" if w.envelope == "iso3095" else tuple(tuple(row) for row in w.envelope_table)
        wheel = _named(lambda: WheelRoughnessSpec(
            circumference_m=w.circumference_m, lambda_min_m=w.lambda_min_m, lambda_max_m=w.lambda_max_m,
            envelope=wenv, extension=w.extension, offset_db=w.offset_db,
            corrugations=tuple((c.wavelength_m, c.amplitude_m) for c in w.corrugations)), "roughness.wheel")
    return _named(lambda: RoughnessSpec(
        length_m=r.length_m, lambda_min_m=r.lambda_min_m, lambda_max_m=r.lambda_max_m, envelope=envelope,
        extension=r.extension, offset_db=r.offset_db, corrugations=corr, taper_m=r.taper_m,
        spacing_m=r.spacing_m, wheel=wheel), "roughness")


def _named(build: Callable, where: str):
    """Run a constructor of S's; prefix its ValueError (which names the field) with the table."""
    try:
        return build()
    except ValueError as exc:
        raise ScenarioError(f"{where}.{exc}") from None


def _read_vehicle_track(values: Any, where: str) -> VehicleTrack:
    if not isinstance(values, Mapping):
        raise ScenarioError(f"{where} must be a table, got {values!r}")
    for key, value in values.items():
        if not _is_number(value):
            raise ScenarioError(f"{where}.{key} must be a number, got {value!r}")
    try:
        return VehicleTrack.from_mapping(dict(values), where)
    except ParameterError as exc:
        msg = str(exc)
        if "vehicle-track parameter " in msg:  # VehicleTrack names the field; add the table
            msg = msg.replace("vehicle-track parameter ", f"{where}.")
        raise ScenarioError(msg) from None


@dataclass(frozen=True)
class Scenario:
    """A whole scenario (see docs/scenario.md)."""

    run: RunInfo = RunInfo()
    vehicle_track: VehicleTrack = VehicleTrack()
    roughness: RoughnessConfig = RoughnessConfig()
    speed: SpeedConfig = SpeedConfig(profile="constant", speed_mps=10.0)
    simulation: SimulationConfig = SimulationConfig()
    acquisition: AcquisitionConfig = AcquisitionConfig()
    gps: GpsConfig = GpsConfig()
    route: RouteConfig = RouteConfig()
    source: str | None = field(default=None, compare=False)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str | None = None) -> "Scenario":
        """Build and validate from a parsed TOML mapping."""
        if not isinstance(values, Mapping):
            raise ScenarioError(f"a scenario must be a TOML table, got {values!r}")
        builders = {
            "run": lambda v, w: _read_table(RunInfo, v, w),
            "vehicle_track": _read_vehicle_track,
            "roughness": _read_roughness,
            "speed": lambda v, w: _read_table(SpeedConfig, v, w),
            "simulation": lambda v, w: _read_table(SimulationConfig, v, w),
            "acquisition": lambda v, w: _read_table(AcquisitionConfig, v, w, {"channels": _read_channels}),
            "gps": lambda v, w: _read_table(GpsConfig, v, w, {"outages": _read_outages}),
            "route": lambda v, w: _read_table(RouteConfig, v, w),
        }
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            if key not in builders:
                raise ScenarioError(f"unknown key {key} (known tables: {', '.join(builders)})")
            kwargs[key] = builders[key](value, key)
        if "speed" not in kwargs:
            kwargs["speed"] = _read_table(SpeedConfig, {"profile": "constant", "speed_mps": 10.0}, "speed")
        scenario = cls(source=source, **kwargs)
        scenario._validate_together()
        return scenario

    def _validate_together(self) -> None:
        """Checks that need two tables."""
        end = self.end_m
        if end > self.roughness.length_m:
            raise ScenarioError(
                f"simulation.end_m ({end}) is beyond the roughness (roughness.length_m = {self.roughness.length_m})"
            )
        try:
            duration = self.duration_s
        except ValueError as exc:
            raise ScenarioError(f"speed: the profile never reaches simulation.end_m ({end} m): {exc}") from None
        if not math.isfinite(duration):
            raise ScenarioError(f"speed: the profile never reaches simulation.end_m ({end} m)")
        for i, (a, _b) in enumerate(self.gps.outages):
            if a >= duration:
                raise ScenarioError(f"gps.outages[{i}] starts at {a} s, after the run ends ({duration:.3f} s)")

    @property
    def end_m(self) -> float:
        """Where on the roughness the run ends [m]."""
        return self.roughness.length_m if self.simulation.end_m is None else self.simulation.end_m

    @property
    def run_length_m(self) -> float:
        """Length of the roughness run over [m]: simulation.start_m to the end (without the lead-in)."""
        return self.end_m - self.simulation.start_m

    @property
    def lead_in_m(self) -> float:
        """Distance covered during the lead-in [m]: the start speed x simulation.lead_in_s (0 from standstill).

        (sim.run rounds the lead-in to whole samples; its SimRun.lead_in_m is the exact figure.)
        """
        profile = self.speed.build()
        v0 = float(profile.state(profile.time_to_distance(self.simulation.start_m))[1])
        return v0 * self.simulation.lead_in_s

    @property
    def total_length_m(self) -> float:
        """The whole run's distance [m]: lead-in + run_length_m (the GPS chainage at the end)."""
        return self.lead_in_m + self.run_length_m

    @property
    def duration_s(self) -> float:
        """Length of the run in time [s]: the lead-in plus simulation.start_m to the end."""
        profile = self.speed.build()
        return self.simulation.lead_in_s + float(profile.time_to_distance(self.end_m)) - float(
            profile.time_to_distance(self.simulation.start_m))

    @property
    def seed(self) -> int:
        return self.run.seed

    def to_mapping(self) -> dict[str, Any]:
        """The normalised scenario as a TOML-like mapping (every key, defaults filled in)."""
        out = {}
        for f in fields(self):
            if f.name == "source":
                continue
            value = getattr(self, f.name)
            out[f.name] = dataclasses.asdict(value) if f.name == "vehicle_track" else _as_mapping(value)
        return out


def builtin_names() -> list[str]:
    """Names of the built-in scenarios (sim/scenarios/*.toml)."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | os.PathLike | None = None) -> Scenario:
    """A built-in scenario by name (None: the default, 'paper') or a TOML file by path."""
    if name_or_path is None:
        name_or_path = DEFAULT_SCENARIO
    text_name = os.fspath(name_or_path)
    path = Path(text_name)
    builtin = BUILTIN_DIR / f"{text_name}.toml"
    if not path.is_file():
        # a bare name is a built-in (even if a directory of that name exists here, e.g. `--out paper`)
        if os.sep not in text_name and not text_name.endswith(".toml") and builtin.is_file():
            path = builtin
        elif path.exists():
            raise ScenarioError(f"scenario {text_name!r} is not a file")
        elif os.sep not in text_name and not text_name.endswith(".toml"):
            raise ScenarioError(f"no scenario file {text_name!r} and no built-in of that name (built-ins: {', '.join(builtin_names())})")
    try:
        values = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"scenario file {text_name!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{text_name}: not valid TOML: {exc}") from None
    return Scenario.from_mapping(values, source=str(path))
