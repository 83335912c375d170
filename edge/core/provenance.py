"""Which vehicle-track parameters a derivation used, and where they came from (docs/derivation.md).

The receptance H (edge.core.receptance) is only as right as the vehicle-track parameters
it is computed from (a wrong track gives errors of 9-26 dB, docs/results.md). A raw
recording states the parameters it was made with (the daemon writes its own into
the run metadata's ``extra.vehicle_track``; a simulated run its scenario's
``extra.scenario.vehicle_track``); every summary record carries the parameters it
was derived with (``vehicle_track``, docs/summary.schema.json).

Pure functions, no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from edge.core.params import ParameterError, VehicleTrack

# relative difference under which two parameter values are the same (a TOML round trip)
_SAME_REL = 1e-9


def vehicle_track_values(vt: VehicleTrack) -> dict[str, float]:
    """The parameters as a plain mapping {field name: value in SI units} (the record's form)."""
    return {f.name: float(getattr(vt, f.name)) for f in dataclasses.fields(vt)}


def recording_vehicle_track(extra: Mapping[str, Any]) -> tuple[VehicleTrack | None, str | None]:
    """The vehicle-track a recording states in its metadata ``extra``, and where it says so.

    Returns (VehicleTrack, "recording (extra.vehicle_track)") from a daemon recording,
    (VehicleTrack, "recording (extra.scenario.vehicle_track)") from a simulated one,
    (None, None) when the recording states none (files written before this was kept).
    Raises ParameterError when the recording states values that are not valid.
    """
    vt = extra.get("vehicle_track") if isinstance(extra, Mapping) else None
    where = "extra.vehicle_track"
    if not isinstance(vt, Mapping):
        scenario = extra.get("scenario") if isinstance(extra, Mapping) else None
        vt = scenario.get("vehicle_track") if isinstance(scenario, Mapping) else None
        where = "extra.scenario.vehicle_track"
    if not isinstance(vt, Mapping):
        return None, None
    return VehicleTrack.from_mapping(dict(vt), f"recording {where}"), f"recording ({where})"


def differing_fields(a: VehicleTrack, b: VehicleTrack) -> list[str]:
    """Names of the parameters that differ by a relative 1e-9 or more."""
    return [f.name for f in dataclasses.fields(a)
            if not math.isclose(float(getattr(a, f.name)), float(getattr(b, f.name)), rel_tol=_SAME_REL, abs_tol=0.0)]


@dataclass(frozen=True)
class VehicleTrackChoice:
    """The parameters a derivation uses, where they came from, and a warning when two sources disagree."""

    vehicle_track: VehicleTrack
    source: str
    warning: str | None = None


MISMATCH_WARNING = "vehicle-track-mismatch"


def choose_vehicle_track(recorded: VehicleTrack | None, recorded_where: str | None,
                         configured: VehicleTrack | None, configured_where: str | None) -> VehicleTrackChoice:
    """The recording's own parameters unless the configuration states some explicitly.

    `configured` is None when the configuration does not set the vehicle-track (then
    the recording's apply, or Table 2 when the recording states none). A configured
    set that differs from the recording's is used (the user asked for it) with the
    named warning ``vehicle-track-mismatch: <fields>``.
    """
    if configured is not None:
        warning = None
        if recorded is not None:
            diff = differing_fields(configured, recorded)
            if diff:
                values = "; ".join(f"{n} {getattr(configured, n):g} (configuration) vs "
                                   f"{getattr(recorded, n):g} (recording)" for n in diff)
                warning = (f"{MISMATCH_WARNING}: {configured_where} differs from the {recorded_where}: "
                           f"{values}; the configuration's are used")
        return VehicleTrackChoice(configured, str(configured_where), warning)
    if recorded is not None:
        return VehicleTrackChoice(recorded, str(recorded_where))
    return VehicleTrackChoice(VehicleTrack(), "Table 2 defaults (the recording states none)")


__all__ = [
    "MISMATCH_WARNING",
    "ParameterError",
    "VehicleTrackChoice",
    "choose_vehicle_track",
    "differing_fields",
    "recording_vehicle_track",
    "vehicle_track_values",
]
