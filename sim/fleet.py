"""A synthetic fleet's summary records, for the depot's tests and bench/depot.py.

Not physics: records shaped like the daemon's (docs/summary.schema.json) on one
closed route around a city centre, with band levels that are known in advance so
the depot's aggregates can be checked against them:

    L(section, band, day, pass) = limit(band) + base(section) + trend(section) * day_index
                                  + noise(pass)         dB re 1 µm

`base` varies along the route (-8 .. +6 dB), `trend` is +0.3 dB a day on the
stretch `worn_sections` and 0 elsewhere, and noise is Gaussian (sigma `noise_db`).
A band is null (not valid) with probability `null_fraction`.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.core.bands import iso3095_limit_db, nominal_wavelengths_m

__all__ = ["FleetSpec", "fleet_day_records", "route_lat_lon", "write_upload_tree"]

HOP_M = 20.0
SECTION_M = 22.0
_CENTRE = (52.2053, 0.1218)  # the route's centre, degrees
_RAILS = ("left", "right", "left", "right")


@dataclass(frozen=True)
class FleetSpec:
    """The fleet: `vehicles` trams, `channels` axle boxes each (left/right rails
    alternately), `passes` passes a day over the route's `sections` sections, the days
    from `first_day` on."""

    vehicles: int = 3
    days: int = 3
    sections: int = 40
    passes: int = 4
    channels: int = 2
    first_day: str = "2026-12-07"
    noise_db: float = 1.5
    null_fraction: float = 0.02
    psd_lines: int = 0
    schema_version: int = 1
    seed: int = 7

    def day(self, i: int) -> str:
        return (_dt.date.fromisoformat(self.first_day) + _dt.timedelta(days=i)).isoformat()

    def vehicle(self, v: int) -> str:
        return f"T{v:03d}"

    @property
    def worn_sections(self) -> range:
        """The stretch that grows rougher by 0.3 dB a day."""
        return range(self.sections // 4, self.sections // 4 + max(1, self.sections // 8))


def route_lat_lon(section: int, sections: int) -> tuple[float, float]:
    """The centre of `section` on a closed route of `sections` sections (an ellipse
    about 2 x 1.3 km around a city centre), degrees."""
    a = 2 * math.pi * (section + 0.5) / sections
    return (_CENTRE[0] + 0.006 * math.sin(a), _CENTRE[1] + 0.014 * math.cos(a))


def base_db(section: int, sections: int) -> float:
    """The route's level offset at `section` from the limit, dB (-8 .. +6)."""
    return -1.0 + 7.0 * math.sin(3 * 2 * math.pi * section / sections)


def fleet_day_records(spec: FleetSpec, vehicle_index: int, day_index: int) -> Iterator[dict]:
    """The summary records one vehicle writes on one day, in time order."""
    rng = np.random.default_rng([spec.seed, vehicle_index, day_index])
    bands = [float(b) for b in nominal_wavelengths_m(0.02, 1.0)]
    limit = np.asarray(iso3095_limit_db(bands), dtype=float)
    day = _dt.datetime.fromisoformat(spec.day(day_index) + "T00:00:00+00:00")
    vid = spec.vehicle(vehicle_index)
    worn = spec.worn_sections
    kappa = [0.25 * j for j in range(1, spec.psd_lines + 1)]
    for p in range(spec.passes):
        direction = "increasing" if p % 2 == 0 else "decreasing"
        order = range(spec.sections) if direction == "increasing" else range(spec.sections - 1, -1, -1)
        t0 = day + _dt.timedelta(hours=5, minutes=17 * vehicle_index % 60 + 60 * p * 18 / max(spec.passes, 1))
        for k, s in enumerate(order):
            t = t0 + _dt.timedelta(seconds=2.0 * k)
            lat, lon = route_lat_lon(s, spec.sections)
            trend = 0.3 * day_index if s in worn else 0.0
            for ch in range(spec.channels):
                levels = limit + base_db(s, spec.sections) + trend + rng.normal(0.0, spec.noise_db, limit.size)
                levels = np.round(levels, 3)
                valid = rng.random(limit.size) >= spec.null_fraction
                lv = [float(x) if ok else None for x, ok in zip(levels, valid)]
                rec = {
                    "schema_version": spec.schema_version, "mode": "inverse", "vehicle_id": vid,
                    "sensor_id": f"{vid}-ab{ch}", "channel": ch, "axle_box": f"{ch // 2 + 1}{'LR'[ch % 2]}",
                    "rail": _RAILS[ch % 4], "run_id": f"{vid}-{spec.day(day_index)}-{p:02d}",
                    "section": s, "chainage_start_m": HOP_M * s, "chainage_end_m": HOP_M * s + SECTION_M,
                    "chainage_ref": "route", "direction": direction,
                    "time_start_utc": t.strftime("%Y-%m-%dT%H:%M:%S.000Z"),
                    "time_end_utc": (t + _dt.timedelta(seconds=2)).strftime("%Y-%m-%dT%H:%M:%S.000Z"),
                    "lat_deg": round(lat, 7), "lon_deg": round(lon, 7),
                    "speed_min_mps": 9.0, "speed_mean_mps": round(float(10 + rng.normal(0, 0.5)), 3),
                    "speed_max_mps": 11.5, "segments_used": 5, "segments_discarded": {},
                    "bands_m": bands, "levels_db": lv, "limit_db": [float(x) for x in limit],
                    "exceedance_db": [None if v is None else round(float(v - m), 3) for v, m in zip(lv, limit)],
                    "rms_accel_mps2": round(float(rng.uniform(1.0, 3.0)), 4), "quality": [],
                }
                if kappa:
                    rec["psd"] = {"kappa_cpm": kappa, "roughness_m2_per_cpm": [1e-12] * len(kappa)}
                yield rec


def write_upload_tree(root: str | Path, spec: FleetSpec) -> list[Path]:
    """The fleet's summaries as the uploader puts them on the depot server
    (docs/upload.md): ROOT/{vehicle}/{date}/summaries-{date}.jsonl, one file per
    vehicle and day. Returns the files written."""
    root = Path(root)
    files = []
    for v in range(spec.vehicles):
        for d in range(spec.days):
            path = root / spec.vehicle(v) / spec.day(d) / f"summaries-{spec.day(d)}.jsonl"
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "w", encoding="utf-8") as f:
                for rec in fleet_day_records(spec, v, d):
                    f.write(json.dumps(rec, separators=(",", ":")) + "\n")
            files.append(path)
    return files
