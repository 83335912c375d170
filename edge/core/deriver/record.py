"""The section record: `Section`, one section of one channel, and its summary record.

The record's keys and units are docs/summary.schema.json (schema_version 1; 2 with the
`calibration` payload, docs/calibration.md). Part of the derivation (edge.core.derivation,
docs/architecture.md "The derivation's parts").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from edge.core.params import VehicleTrack
from edge.core.segmenter import DISCARD_REASONS
from edge.core.utc import utc_iso

SCHEMA_VERSION = 1
CALIBRATION_SCHEMA_VERSION = 2  # records carrying the `calibration` payload (docs/calibration.md)


def _iso_utc(t: float | None) -> str | None:
    return utc_iso(t, 3)


def _nan_to_none(a) -> list:
    return [None if not math.isfinite(x) else float(x) for x in np.asarray(a, dtype=float).ravel()]


_RECORD_META = ("vehicle_id", "sensor_id", "axle_box", "rail", "run_id", "chainage_ref", "direction",
                "lat_deg", "lon_deg", "time_start_utc", "time_end_utc", "snr_db")


@dataclass(frozen=True, eq=False)
class Section:
    """One section of one accelerometer channel.

    Attributes (arrays per band are longest wavelength first):
        index: section index on the fixed grid (chainage_start = index x hop).
        channel: accelerometer channel.
        chainage_start_m, chainage_end_m: the section's span [m].
        mode: derivation mode.
        bands_m: nominal band centre wavelengths [m].
        levels_db: band levels [dB re 1 um], NaN where not valid.
        limit_db: ISO 3095 limit per band [dB re 1 um].
        kappa_cpm, roughness_psd: the section's roughness PSD [m^2/(cycle/m)] on
            kappa_j = j / l_s (NaN where not valid).
        prewhitened_psd: mean windowed periodogram of the pre-whitened signal per line
            index (at constant speed: exactly Welch of that signal) [(units of y)^2/Hz].
        segments_used, segments_discarded: kept segments and discards by reason.
        speed_min_mps, speed_mean_mps, speed_max_mps: over the segments with known kinematics.
        rms_accel_mps2: RMS of the acceleration (mean removed per segment) over the kept segments.
        time_start_s, time_end_s: sample-clock span (sample index / f_s) [s].
        utc_start_s, utc_end_s: UTC span (POSIX seconds) when UTC was fed, else None.
        quality: flag strings.
        snr_db: per band, 10 lg(band power / expected noise power), when a noise model
            is configured (else None).
        kept_speeds_mps: the average speed of each kept segment [m/s].
        vehicle_track: the parameters of the H the PSD was compensated with, when the
            record is to carry the calibration payload (else None).
        line_spacing_cpm: 1 / l_s, the spacing of kappa_cpm [cycle/m].
    """

    index: int
    channel: int
    chainage_start_m: float
    chainage_end_m: float
    mode: str
    bands_m: np.ndarray
    levels_db: np.ndarray
    limit_db: np.ndarray
    kappa_cpm: np.ndarray
    roughness_psd: np.ndarray
    prewhitened_psd: np.ndarray
    segments_used: int
    segments_discarded: dict
    speed_min_mps: float | None
    speed_mean_mps: float | None
    speed_max_mps: float | None
    rms_accel_mps2: float | None
    time_start_s: float | None
    time_end_s: float | None
    utc_start_s: float | None
    utc_end_s: float | None
    quality: tuple
    include_psd: bool = False
    snr_db: np.ndarray | None = None
    kept_speeds_mps: tuple = ()
    vehicle_track: VehicleTrack | None = None
    line_spacing_cpm: float = 0.25
    wheel: dict | None = None
    axle_spacing_m: float = 0.0

    @property
    def exceedance_db(self) -> np.ndarray:
        return self.levels_db - self.limit_db

    def record(self, **meta) -> dict:
        """The shared summary record (schema_version 1, docs/summary.schema.json).

        Keyword arguments fill the metadata keys (vehicle_id, sensor_id, axle_box, rail,
        run_id, chainage_ref, direction, lat_deg, lon_deg, time_start_utc, time_end_utc,
        snr_db); `extra_discarded` ({reason: count}) adds discards counted outside the
        derivation (off-route, queue-overflow, below-min-rate). Unknown keys raise
        ValueError naming them.
        """
        extra = meta.pop("extra_discarded", None) or {}
        for key in meta:
            if key not in _RECORD_META:
                raise ValueError(f"unknown record key {key!r} (known: {', '.join(_RECORD_META)}, extra_discarded)")
        discarded = dict(self.segments_discarded)
        for reason, count in extra.items():
            if reason not in DISCARD_REASONS:
                raise ValueError(f"unknown discard reason {reason!r} (known: {', '.join(DISCARD_REASONS)})")
            if not isinstance(count, int) or count < 0:
                raise ValueError(f"discard count for {reason!r} must be an integer >= 0, got {count!r}")
            discarded[reason] = discarded.get(reason, 0) + count
        rec = {
            "schema_version": SCHEMA_VERSION,
            "mode": self.mode,
            "vehicle_id": None, "sensor_id": None,
            "channel": int(self.channel),
            "axle_box": None, "rail": None, "run_id": None,
            "section": int(self.index),
            "chainage_start_m": float(self.chainage_start_m),
            "chainage_end_m": float(self.chainage_end_m),
            "chainage_ref": "run", "direction": None,
            "time_start_utc": _iso_utc(self.utc_start_s),
            "time_end_utc": _iso_utc(self.utc_end_s),
            "lat_deg": None, "lon_deg": None,
            "speed_min_mps": self.speed_min_mps,
            "speed_mean_mps": self.speed_mean_mps,
            "speed_max_mps": self.speed_max_mps,
            "segments_used": int(self.segments_used),
            "segments_discarded": discarded,
            "bands_m": [float(b) for b in self.bands_m],
            "levels_db": _nan_to_none(self.levels_db),
            "limit_db": _nan_to_none(self.limit_db),
            "exceedance_db": _nan_to_none(self.exceedance_db),
            "rms_accel_mps2": self.rms_accel_mps2,
            "quality": list(self.quality),
        }
        if self.snr_db is not None:
            rec["snr_db"] = _nan_to_none(self.snr_db)
        rec.update(meta)
        if self.vehicle_track is not None:
            rec["schema_version"] = CALIBRATION_SCHEMA_VERSION
            rec["calibration"] = self.calibration_payload()
        if self.include_psd:
            sel = np.isfinite(self.roughness_psd)
            rec["psd"] = {"kappa_cpm": [float(k) for k in self.kappa_cpm[sel]],
                          "roughness_m2_per_cpm": [float(r) for r in self.roughness_psd[sel]]}
        return rec


    def calibration_payload(self) -> dict:
        """What the depot needs to re-compensate this section with another track.

        {"track": the VehicleTrack fields of the H used, "segment_speeds_mps": the kept
        segments' average speeds, "line0": index j0 of the first line given,
        "dkappa_cpm": 1 / l_s, "roughness_m2_per_cpm": the section's roughness PSD on
        kappa_j = j dkappa, j = j0, j0 + 1, ... (null where not valid)}; the lines from the
        first to the last valid one (docs/calibration.md, "What the vehicle keeps").
        """
        r = np.asarray(self.roughness_psd, dtype=float)
        ok = np.flatnonzero(np.isfinite(r))
        j0, j1 = (int(ok[0]), int(ok[-1]) + 1) if ok.size else (0, 0)
        vt = self.vehicle_track or VehicleTrack()
        out = {
            "track": {f.name: float(getattr(vt, f.name)) for f in fields(vt)},
            "segment_speeds_mps": [round(float(v), 4) for v in self.kept_speeds_mps],
            "line0": j0,
            "dkappa_cpm": float(self.line_spacing_cpm),
            "roughness_m2_per_cpm": [None if not math.isfinite(x) else float(f"{x:.5g}") for x in r[j0:j1]],
        }
        if self.wheel is not None:
            out["wheel"] = self.wheel
        if self.axle_spacing_m:
            out["axle_spacing_m"] = float(self.axle_spacing_m)
        return out
