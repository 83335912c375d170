"""The acquisition chain: the ADC's anti-alias filter, as configuration, compensated in the derivation.

A real ADC low-passes the accelerometer signal before it samples it (the simulated
one too: sim/sensor.py, a Butterworth of order n at 0.4 f_s unless configured). Its
power response |A(f)|^2 multiplies the measured acceleration spectrum, so the
roughness derived with eq. (4) of method.md would read 10 lg |A|^2 low at the top of
the band range (at 1340 Hz and 13.4 m/s, the paper's design point, the 25 mm band
-3.6 dB before this was compensated: docs/results.md).

`AntiAliasFilter` describes |A(f)|^2 in one of three ways (docs/config.md,
``[sources.adc.anti_alias]``):

- ``response = "analog"``: a Butterworth low-pass of order n and corner f_c before
  the sampler,  |A(f)|^2 = 1 / (1 + (f / f_c)^(2n));
- ``response = "digital"``: the same designed by the bilinear transform at the sample
  rate (scipy.signal.butter(n, f_c, fs=f_s), as the simulator and sigma-delta ADCs'
  decimation filters do),  |A(f)|^2 = 1 / (1 + (tan(pi f / f_s) / tan(pi f_c / f_s))^(2n));
- ``table_hz`` / ``table_db``: a measured response, the gain in dB at increasing
  frequencies, interpolated linearly in dB; not defined beyond its last frequency.

The derivation divides |A|^2 out of the response it compensates (`compensated`,
which wraps an `edge.core.inverse.Prewhitening`: |G H|^2 -> |G H|^2 |A|^2, in both modes),
but only inside the filter's pass band, which ends where the correction would exceed
``max_correction_db`` (`pass_band_edge_hz`): lines above it are not valid, so the
bands beyond it are reported null (quality "bands-limited").

Pure functions and frozen values, no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.core.inverse import Prewhitening
from edge.core.params import ParameterError

RESPONSES = ("analog", "digital")


@dataclass(frozen=True)
class AntiAliasFilter:
    """The ADC's anti-alias low-pass (see the module docstring).

    Attributes:
        corner_hz: f_c, the -3 dB corner [Hz] (Butterworth forms), or None with a table.
        order: n, the Butterworth order (1..12).
        response: "analog" or "digital" (bilinear at the sample rate).
        table_hz, table_db: a measured response, gain [dB] at increasing frequencies [Hz]
            (instead of corner_hz/order).
        max_correction_db: the most the compensation may raise a line [dB]; the pass band
            ends where 1/|A|^2 reaches it.
    """

    corner_hz: float | None = None
    order: int = 4
    response: str = "analog"
    table_hz: tuple[float, ...] = ()
    table_db: tuple[float, ...] = ()
    max_correction_db: float = 6.0

    def __post_init__(self) -> None:
        if self.response not in RESPONSES:
            raise ParameterError(f"anti_alias.response must be one of {RESPONSES}, got {self.response!r}")
        if not (isinstance(self.max_correction_db, (int, float)) and not isinstance(self.max_correction_db, bool)
                and math.isfinite(self.max_correction_db) and 0 < self.max_correction_db <= 40):
            raise ParameterError(f"anti_alias.max_correction_db must be > 0 and <= 40 dB, got "
                                 f"{self.max_correction_db!r}")
        if self.table_hz or self.table_db:
            if self.corner_hz is not None:
                raise ParameterError("anti_alias: give corner_hz/order or table_hz/table_db, not both")
            f = np.asarray(self.table_hz, dtype=float)
            g = np.asarray(self.table_db, dtype=float)
            if f.ndim != 1 or f.shape != g.shape or f.size < 2:
                raise ParameterError(f"anti_alias.table_hz and table_db must be lists of the same length >= 2, "
                                     f"got {len(self.table_hz)} and {len(self.table_db)}")
            if not (np.all(np.isfinite(f)) and np.all(np.isfinite(g)) and f[0] >= 0 and np.all(np.diff(f) > 0)):
                raise ParameterError("anti_alias.table_hz must be finite, >= 0 and increasing; table_db finite")
            return
        if not (isinstance(self.corner_hz, (int, float)) and not isinstance(self.corner_hz, bool)
                and math.isfinite(self.corner_hz) and self.corner_hz > 0):
            raise ParameterError(f"anti_alias.corner_hz must be a finite number > 0 Hz, got {self.corner_hz!r}")
        if isinstance(self.order, bool) or not isinstance(self.order, int) or not 1 <= self.order <= 12:
            raise ParameterError(f"anti_alias.order must be an integer 1..12, got {self.order!r}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], where: str = "anti_alias") -> AntiAliasFilter:
        """From a TOML table; unknown keys are refused by name."""
        known = {f.name for f in dataclasses.fields(cls)}
        for key in values:
            if key not in known:
                raise ParameterError(f"unknown key {where}.{key} (known: {', '.join(sorted(known))})")
        vals = dict(values)
        for k in ("table_hz", "table_db"):
            if k in vals:
                if not isinstance(vals[k], (list, tuple)):
                    raise ParameterError(f"{where}.{k} must be a list of numbers, got {vals[k]!r}")
                vals[k] = tuple(float(x) for x in vals[k])
        if isinstance(vals.get("corner_hz"), int) and not isinstance(vals.get("corner_hz"), bool):
            vals["corner_hz"] = float(vals["corner_hz"])
        try:
            return cls(**vals)
        except ParameterError as exc:
            raise ParameterError(str(exc).replace("anti_alias.", f"{where}.", 1)) from None

    def to_mapping(self) -> dict[str, Any]:
        """The TOML/JSON form (what the run metadata carries)."""
        if self.table_hz:
            return {"table_hz": list(self.table_hz), "table_db": list(self.table_db),
                    "max_correction_db": float(self.max_correction_db)}
        return {"corner_hz": float(self.corner_hz or 0.0), "order": int(self.order), "response": self.response,
                "max_correction_db": float(self.max_correction_db)}

    def magnitude_sq(self, freq_hz, sample_rate_hz: float) -> np.ndarray:
        """|A(f)|^2 (power gain, dimensionless) at 0 <= f <= f_s / 2; NaN beyond a table's end."""
        f = np.asarray(freq_hz, dtype=float)
        if self.table_hz:
            fi = np.asarray(self.table_hz)
            g_db = np.interp(f, fi, np.asarray(self.table_db))
            out = 10.0 ** (g_db / 10.0)
            return np.where(f <= fi[-1] * (1 + 1e-12), out, np.nan)
        assert self.corner_hz is not None
        if self.response == "digital":
            fs = float(sample_rate_hz)
            ratio = np.tan(np.pi * np.clip(f, 0.0, 0.5 * fs) / fs) / math.tan(math.pi * self.corner_hz / fs)
        else:
            ratio = f / self.corner_hz
        return 1.0 / (1.0 + ratio ** (2 * self.order))

    def pass_band_edge_hz(self, sample_rate_hz: float) -> float:
        """The highest frequency where 1/|A|^2 <= max_correction_db (at most f_s / 2) [Hz].

        Closed form for the Butterworth forms (|A|^2 = 1/(1 + r^2n) = 10^(-c/10) gives
        r = (10^(c/10) - 1)^(1/2n)); for a table, searched on a 0.1 Hz grid.
        """
        nyq = 0.5 * float(sample_rate_hz)
        c = self.max_correction_db
        if self.table_hz:
            f = np.arange(0.0, min(self.table_hz[-1], nyq) + 0.05, 0.1)
            ok = 10.0 * np.log10(self.magnitude_sq(f, sample_rate_hz)) >= -c
            bad = np.flatnonzero(~ok)
            return float(f[bad[0] - 1]) if bad.size and bad[0] > 0 else (0.0 if bad.size else float(f[-1]))
        assert self.corner_hz is not None
        r = (10.0 ** (c / 10.0) - 1.0) ** (1.0 / (2 * self.order))
        if self.response == "digital":
            edge = float(sample_rate_hz) / math.pi * math.atan(r * math.tan(math.pi * self.corner_hz / sample_rate_hz))
        else:
            edge = r * self.corner_hz
        return min(edge, nyq)


def recording_anti_alias(extra: Mapping[str, Any], sample_rate_hz: float) -> tuple[AntiAliasFilter | None, str | None]:
    """The anti-alias filter a recording states, and where: the daemon's ``extra.anti_alias``,
    a simulated run's ``extra.scenario.acquisition`` (anti_alias_hz, default 0.4 f_s, and
    anti_alias_order; 0 = none, the simulator's filter is digital); else (None, None)."""
    aa = extra.get("anti_alias") if isinstance(extra, Mapping) else None
    if isinstance(aa, Mapping):
        return AntiAliasFilter.from_mapping(aa, "recording extra.anti_alias"), "recording (extra.anti_alias)"
    scenario = extra.get("scenario") if isinstance(extra, Mapping) else None
    acq = scenario.get("acquisition") if isinstance(scenario, Mapping) else None
    if isinstance(acq, Mapping) and "anti_alias_order" in acq:
        order = int(acq.get("anti_alias_order") or 0)
        if order == 0:
            return None, "recording (extra.scenario.acquisition: no filter)"
        corner = acq.get("anti_alias_hz") or 0.4 * float(sample_rate_hz)
        return (AntiAliasFilter(corner_hz=float(corner), order=order, response="digital"),
                "recording (extra.scenario.acquisition)")
    return None, None


@dataclass(frozen=True, eq=False)
class CompensatedPrewhitening(Prewhitening):
    """A `Prewhitening` whose |G H|^2 includes the anti-alias filter's |A|^2 (so it is divided out)."""

    anti_alias: AntiAliasFilter | None = None

    def gh_magnitude_sq(self, freq_hz) -> np.ndarray:
        out = super().gh_magnitude_sq(freq_hz)
        if self.anti_alias is None:
            return out
        a2 = self.anti_alias.magnitude_sq(freq_hz, self.sample_rate_hz)
        # beyond a measured table (NaN): no correction; those lines are above the pass band edge
        return out * np.where(np.isfinite(a2) & (a2 > 0), a2, 1.0)


def compensated(prewhitening: Prewhitening, anti_alias: AntiAliasFilter | None) -> Prewhitening:
    """The pre-whitening with |A|^2 in its response (unchanged when there is no filter)."""
    if anti_alias is None:
        return prewhitening
    values = {f.name: getattr(prewhitening, f.name) for f in dataclasses.fields(Prewhitening)}
    values["_fast"] = None  # the response tables are rebuilt with |A|^2 in them
    return CompensatedPrewhitening(**values, anti_alias=anti_alias)


def effective_max_frequency_hz(configured_hz: float | None, anti_alias: AntiAliasFilter | None,
                               sample_rate_hz: float) -> float | None:
    """The lowest of a configured line limit and the filter's pass band edge [Hz] (None: no limit)."""
    if anti_alias is None:
        return configured_hz
    edge = anti_alias.pass_band_edge_hz(sample_rate_hz)
    return edge if configured_hz is None else min(configured_hz, edge)
