"""The derivation: axle-box acceleration + position per sample -> roughness spectra per section.

Method (docs/derivation.md; Carrigan, Fidler & Talbot 2019):

* Segments of fixed length l_s (4 m) start on the chainage grid x_g = g * step,
  step = l_s (1 - overlap) (2 m); section i holds the K segments starting at
  i * hop + m * step, m = 0 .. K-1 (hop 20 m, K = 10: 22 m sections). The grid is
  fixed in chainage, so repeated passes land in the same sections.
* A segment is discarded, with the reason counted, when samples are missing in it (or
  the pre-whitening is settling after a start or a gap), its position is unknown or
  jumps (gps-gap), the vehicle reverses, its speed is below v_min (low-speed), or its
  smearing (method section 4, from the entry/exit speeds) exceeds the limit.
* The acceleration is pre-whitened by a fixed filter G ~ 1/H (edge.inverse), each kept
  segment Hann-windowed and its periodogram turned into a roughness periodogram with the
  segment's own average speed and the exact |G H|^2 (edge.spectra), on kappa_j = j / l_s.
  Lines above a segment's Nyquist wavenumber f_s / (2 v) are not valid.
* A section's roughness PSD is the mean of its kept segments; a line is valid only where
  every kept segment covers it, a band only where all its lines are valid. Band levels
  follow EN 15610 (edge.bands); the ISO 3095 limit and the exceedance are reported.

`SectionDeriver` is the streaming form (blocks of any size, fixed memory: the buffer
holds at most one segment at the lowest accepted speed plus one input chunk);
`derive_sections` is the whole-record entry point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from edge.core.bands import (EXTENSIONS, BandGrid, band_edges, exact_centres_cpm, iso3095_limit_db,
                        level_db, nominal_wavelengths_m)

from edge.core.quality import band_uncertainty_db, band_variance_factors, section_flags
from edge.core import dsp
from edge.core.inverse import StreamingPrewhitener, cell_means, design_prewhitening, identity_prewhitening
from edge.core.params import ParameterError, SampleRateError, VehicleTrack, min_sample_rate_hz
from edge.core.receptance import transfer_magnitude_sq
from edge.core.segmenter import DISCARD_REASONS, segment_kinematics
from edge.core.spectra import SegmentSpectra, one_sided_density_scale
from edge.core.utc import utc_iso
from edge.core.wheel import decimation_response, harmonic_basis, harmonic_mean_squares, sync_harmonic_sums

sfft = dsp.fft  # scipy.fft's transform without its 0.6 s import (edge.core.dsp, docs/performance.md)

SCHEMA_VERSION = 1
CALIBRATION_SCHEMA_VERSION = 2  # records carrying the `calibration` payload (docs/calibration.md)
MODES = ("paper", "inverse")
_EPS_M = 1e-9          # positions within 1 nm of a segment boundary count as on it
_CHUNK = 8192          # most input samples processed at a time (bounds the buffer)
_F_MISSING, _F_GPS, _F_REVERSE, _F_SETTLE = 1, 2, 4, 8
_STRETCHES = 32        # inverse mode: stretches of a segment with their own speed in the response
_BATCH = 16            # inverse mode: most segments resampled and transformed together (bounds memory)


@dataclass(frozen=True)
class DerivationConfig:
    """Parameters of the derivation (SI units; defaults are the paper's).

    Attributes:
        segment_length_m: l_s, the segment length (>= 4 x the longest band) [m].
        segment_overlap: overlap of consecutive segments (0.5 = 50 %).
        segments_per_section: K.
        section_hop_m: distance between section starts; a whole multiple of the
            segment step l_s (1 - overlap) [m].
        v_min_mps: segments with an end speed or average speed below it are discarded
            (inverse mode: only while no noise estimate is known; docs/derivation.md).
        smearing_max_pct: paper mode: segments whose smearing exceeds it are discarded [%].
        v_max_mps, lambda_min_m: the sampling-rate rule f_s >= 2 v_max / lambda_min.
        band_lambda_min_m, band_lambda_max_m: the one-third-octave bands reported [m].
        mode: "inverse" (the default: the acceleration inverted in time, resampled onto
            uniform distance cells, Welch in distance: no smearing) or "paper" (segment
            spectra with each segment's average speed, the method as published);
            docs/derivation.md compares them.
        inverse_v_min_mps: the lowest average speed of a segment in inverse mode.
        inverse_cells_per_segment: distance cells per segment in inverse mode.
        inverse_min_response: in inverse mode a line is valid only where |G H|^2 at
            kappa v is at least this over the whole segment (G still inverts H).
        noise_density_mps2_per_rthz: the accelerometer's noise density (one-sided), or
            None; with it (or adc_lsb_mps2) every band gets an SNR and is valid only
            at snr_min_db or more, its level with the noise power subtracted.
        adc_lsb_mps2: the ADC step q (adds quantisation noise q^2/12 per sample), or None.
        snr_min_db: the SNR a band needs to be reported.
        noise_from_standstill: measure the acceleration noise PSD (per channel) while the
            vehicle stands (windows of about 4 s with no movement and no lost sample,
            averaged); once measured it replaces the configured noise model. None (the
            default): on in inverse mode, off in paper mode.
        prewhiten: apply the fixed pre-whitening G ~ 1/H before the window (False: the
            paper's procedure exactly as written).
        prewhiten_corner_hz: corner of the leaky double integrator in G [Hz].
        prewhiten_fir_s: length of G's FIR part [s].
        prewhiten_settle_fit_s: after a start or a break, G's missing state is estimated
            over this much output and taken off, so that the output is usable one FIR
            length later (docs/derivation.md "Settling") [s]; 0: not estimated, the
            output waits for the envelope of G's impulse response (4.16 s at 0.5 Hz).
        max_frequency_hz: lines above it are not valid (an anti-alias filter's pass
            band edge), or None.
        position_jitter_m: backward steps of the position up to this are noise (held);
            larger ones are reversing.
        position_jump_m: a forward step between two samples larger than this is a
            position jump (a GPS correction): the segments around it are gps-gap.
        iso3095_extension: "slope" or "flat", the ISO 3095 limit from 40 cm to 1 m.
        include_psd: put the section's roughness PSD into the record.
        calibration_data: put what the depot needs to re-compensate with another track
            into the record (`calibration`: the receptance's parameters, the kept
            segments' speeds, the PSD on the fine grid; schema_version 2,
            docs/calibration.md).
        wheel_circumference_m: inverse mode with calibration_data: the wheel-synchronous
            average of the compensated roughness over each section, modulo this
            circumference, its harmonics' mean squares in the payload (`wheel`;
            edge.core.wheel, docs/calibration.md). None: not computed.
        axle_spacing_m: the bogie's other axle this far from the measured one on the same
            rail: the rail is compensated with the coupled |H_c|^2 = |T00|^2 + |T01|^2
            (edge.core.receptance.transfer_magnitude_sq, docs/calibration.md "Wheel-to-wheel
            coupling"). None (default): the single wheel's H, the paper's case.
        sample_rate_hz: if given, checked against the sampling-rate rule.
    """

    segment_length_m: float = 4.0
    segment_overlap: float = 0.5
    segments_per_section: int = 10
    section_hop_m: float = 20.0
    v_min_mps: float = 3.8
    smearing_max_pct: float = 19.0
    v_max_mps: float = 20.0
    lambda_min_m: float = 0.03
    band_lambda_min_m: float = 0.02
    band_lambda_max_m: float = 1.0
    mode: str = "inverse"
    inverse_v_min_mps: float = 0.25
    inverse_cells_per_segment: int = 2048
    inverse_min_response: float = 0.7
    noise_density_mps2_per_rthz: float | None = None
    adc_lsb_mps2: float | None = None
    snr_min_db: float = 10.0
    noise_from_standstill: bool | None = None
    prewhiten: bool = True
    prewhiten_corner_hz: float = 0.5
    prewhiten_fir_s: float = 0.1
    prewhiten_settle_fit_s: float = 1.0
    max_frequency_hz: float | None = None
    position_jitter_m: float = 0.1
    position_jump_m: float = 0.1
    iso3095_extension: str = "slope"
    include_psd: bool = False
    calibration_data: bool = False
    wheel_circumference_m: float | None = None
    axle_spacing_m: float | None = None
    vehicle_track: VehicleTrack = field(default_factory=VehicleTrack)
    sample_rate_hz: float | None = None

    def __post_init__(self) -> None:
        def num(name, lo=None, lo_open=True, hi=None):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterError(f"derivation parameter {name} must be a finite number, got {v!r}")
            if lo is not None and (v <= lo if lo_open else v < lo):
                raise ParameterError(f"derivation parameter {name} must be {'>' if lo_open else '>='} {lo}, got {v!r}")
            if hi is not None and v >= hi:
                raise ParameterError(f"derivation parameter {name} must be < {hi}, got {v!r}")

        num("segment_length_m", 0)
        num("segment_overlap", 0, lo_open=False, hi=1)
        if not isinstance(self.segments_per_section, int) or isinstance(self.segments_per_section, bool) \
                or self.segments_per_section < 1:
            raise ParameterError(f"derivation parameter segments_per_section must be an integer >= 1, "
                                 f"got {self.segments_per_section!r}")
        num("section_hop_m", 0)
        num("v_min_mps", 0)
        num("smearing_max_pct", 0)
        num("v_max_mps", 0)
        num("lambda_min_m", 0)
        num("band_lambda_min_m", 0)
        num("band_lambda_max_m", 0)
        num("prewhiten_corner_hz", 0)
        num("prewhiten_fir_s", 0)
        num("prewhiten_settle_fit_s", 0, lo_open=False)
        num("position_jitter_m", 0, lo_open=False)
        num("position_jump_m", 0)
        num("inverse_v_min_mps", 0)
        num("snr_min_db")
        num("inverse_min_response", 0, hi=1)
        for name in ("include_psd", "calibration_data", "prewhiten"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(f"derivation parameter {name} must be true or false, got {getattr(self, name)!r}")
        if self.wheel_circumference_m is not None:
            num("wheel_circumference_m", 0)
            if self.mode != "inverse" or not self.calibration_data:
                raise ParameterError("derivation parameter wheel_circumference_m needs mode = \"inverse\" "
                                     "and calibration_data = true")
        if self.axle_spacing_m is not None:
            num("axle_spacing_m", 0)
        if self.noise_from_standstill not in (None, True, False):
            raise ParameterError(f"derivation parameter noise_from_standstill must be true, false or unset, "
                                 f"got {self.noise_from_standstill!r}")
        if not isinstance(self.inverse_cells_per_segment, int) or self.inverse_cells_per_segment < 64:
            raise ParameterError(f"derivation parameter inverse_cells_per_segment must be an integer >= 64, "
                                 f"got {self.inverse_cells_per_segment!r}")
        for name in ("noise_density_mps2_per_rthz", "adc_lsb_mps2"):
            if getattr(self, name) is not None:
                num(name, 0, lo_open=False)
        if self.v_min_mps >= self.v_max_mps:
            raise ParameterError(f"derivation parameter v_min_mps ({self.v_min_mps}) must be below "
                                 f"v_max_mps ({self.v_max_mps})")
        if self.mode not in MODES:
            raise ParameterError(f"derivation parameter mode must be one of {MODES}, got {self.mode!r}")
        if self.iso3095_extension not in EXTENSIONS:
            raise ParameterError(f"derivation parameter iso3095_extension must be one of {EXTENSIONS}, "
                                 f"got {self.iso3095_extension!r}")
        if not isinstance(self.vehicle_track, VehicleTrack):
            raise ParameterError("derivation parameter vehicle_track must be a VehicleTrack")
        try:
            nominal_wavelengths_m(self.band_lambda_min_m, self.band_lambda_max_m)
        except ValueError as exc:
            raise ParameterError(f"derivation band range: {exc}") from None
        if self.band_lambda_max_m * 4 > self.segment_length_m * (1 + 1e-9):
            raise ParameterError(f"derivation parameter segment_length_m ({self.segment_length_m}) must be "
                                 f">= 4 x band_lambda_max_m ({self.band_lambda_max_m}) (EN 15610)")
        q = self.section_hop_m / self.segment_step_m
        if abs(q - round(q)) > 1e-9 * max(1.0, q) or round(q) < 1:
            raise ParameterError(f"derivation parameter section_hop_m ({self.section_hop_m}) must be a whole "
                                 f"multiple of the segment step {self.segment_step_m} m")
        if self.max_frequency_hz is not None:
            num("max_frequency_hz", 0)
        if self.sample_rate_hz is not None:
            num("sample_rate_hz", 0)
            check_sample_rate(self.sample_rate_hz, self)

    @property
    def segment_step_m(self) -> float:
        return self.segment_length_m * (1.0 - self.segment_overlap)

    @property
    def section_length_m(self) -> float:
        return self.segment_length_m + (self.segments_per_section - 1) * self.segment_step_m

    @property
    def min_sample_rate_hz(self) -> float:
        """2 v_max / lambda_min [Hz] (1333.3 Hz for 20 m/s and 30 mm; `edge.core.params.min_sample_rate_hz`)."""
        return min_sample_rate_hz(self.v_max_mps, self.lambda_min_m)

    @classmethod
    def from_mapping(cls, values: dict, where: str = "derivation") -> "DerivationConfig":
        """Build from a mapping (a TOML table); unknown keys are refused by name."""
        known = {f.name for f in fields(cls)}
        vals = dict(values)
        for key in vals:
            if key not in known:
                raise ParameterError(f"unknown key {where}.{key} (known: {', '.join(sorted(known))})")
        if isinstance(vals.get("vehicle_track"), dict):
            vals["vehicle_track"] = VehicleTrack.from_mapping(vals["vehicle_track"], f"{where}.vehicle_track")
        return cls(**vals)


def check_sample_rate(sample_rate_hz: float, config: DerivationConfig) -> None:
    """Refuse a sample rate below 2 v_max / lambda_min with the numbers in the message."""
    if not (isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ParameterError(f"sample_rate_hz must be a finite number > 0, got {sample_rate_hz!r}")
    need = config.min_sample_rate_hz
    if sample_rate_hz < need * (1 - 1e-12):
        raise SampleRateError(
            f"sample_rate_hz {sample_rate_hz:g} Hz is below the minimum 2 v_max / lambda_min = "
            f"2 x {config.v_max_mps:g} m/s / {config.lambda_min_m:g} m = {need:.1f} Hz")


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


class _SectionAccumulator:
    """Sums over the kept segments of one section (all channels)."""

    def __init__(self, index: int, n_channels: int, n_lines: int):
        self.index = index
        self.used = 0
        self.discarded: dict[str, int] = {}
        self.sum_r = np.zeros((n_channels, n_lines))
        self.sum_p = np.zeros((n_channels, n_lines))
        self.valid = np.ones(n_lines, dtype=bool)
        self.sum_ms = np.zeros(n_channels)
        self.sum_n = np.zeros((n_channels, n_lines))  # noise roughness PSD (when a noise model is known)
        self.noise_segments = 0
        self.noise_measured = False
        self.speeds: list[float] = []      # v1, v2 of segments with kinematics (<= 2K values)
        self.v_avgs: list[float] = []
        self.kept_v: list[float] = []      # v_avg of the kept segments (<= K values)
        self.sync_sum: np.ndarray | None = None   # wheel harmonics' tapered sums (C, harmonics), complex
        self.sync_u1 = 0.0                         # sum of the taper weights
        self.sync_resp: np.ndarray | None = None  # sum over the segments of the cells' response per line
        self.sync_u2 = 0.0                         # sum of the squared taper weights
        self.t0 = math.inf
        self.t1 = -math.inf
        self.u0 = math.inf
        self.u1 = -math.inf
        self.resolved = 0

    def discard(self, reason: str) -> None:
        self.discarded[reason] = self.discarded.get(reason, 0) + 1


class SectionDeriver:
    """Streaming derivation: feed blocks of samples, get sections as soon as they are complete.

    Parameters
    ----------
    sample_rate_hz : float
        f_s [Hz]; refused (SampleRateError) below 2 v_max / lambda_min.
    config : DerivationConfig, optional
    n_channels : int
        Accelerometer channels C (columns of the acceleration).

    The memory held is fixed by l_s, K, f_s and v_min: the buffer keeps at most the
    samples of one segment at v_min plus one input chunk, the pre-whitening filter state,
    and at most ceil(K / (hop/step)) open section accumulators.
    """

    def __init__(self, sample_rate_hz: float, config: DerivationConfig | None = None, n_channels: int = 1,
                 anti_alias=None):
        cfg = config if config is not None else DerivationConfig()
        if not isinstance(cfg, DerivationConfig):
            raise ValueError("config must be a DerivationConfig")
        check_sample_rate(sample_rate_hz, cfg)
        # the ADC's anti-alias filter (edge.core.acquisition.AntiAliasFilter): divided out of
        # the response within its pass band, the lines above the pass band not valid
        self.anti_alias = anti_alias
        if anti_alias is not None:
            from edge.core.acquisition import effective_max_frequency_hz

            cfg = replace(cfg, max_frequency_hz=effective_max_frequency_hz(cfg.max_frequency_hz, anti_alias,
                                                                           float(sample_rate_hz)))
        if isinstance(n_channels, bool) or not isinstance(n_channels, (int, np.integer)) or n_channels < 1:
            raise ValueError(f"n_channels must be an integer >= 1, got {n_channels!r}")
        self.config = cfg
        self.fs = float(sample_rate_hz)
        self.n_channels = int(n_channels)
        l = cfg.segment_length_m
        self._l = l
        self._step = cfg.segment_step_m
        self._q = int(round(cfg.section_hop_m / self._step))
        self._k = cfg.segments_per_section
        self.bands_m = nominal_wavelengths_m(cfg.band_lambda_min_m, cfg.band_lambda_max_m)
        self._centres = exact_centres_cpm(self.bands_m)
        lo, hi = band_edges(self._centres)
        self._n_lines = int(math.ceil(hi[-1] * l + 0.5)) + 1
        self._first_line = max(int(math.floor(lo[0] * l + 0.5)), 1)
        self._band_grid = BandGrid(self._n_lines, 1.0 / l, self._centres)
        self._band_var = band_variance_factors(self._n_lines, 1.0 / l, self._centres)  # edge.core.quality
        self.limit_db = iso3095_limit_db(self.bands_m, cfg.iso3095_extension)
        if cfg.prewhiten:
            top = min(0.45 * self.fs, 2.0 * cfg.v_max_mps * hi[-1])
            self.prewhitening = design_prewhitening(self.fs, cfg.vehicle_track, top_hz=top,
                                                    corner_hz=cfg.prewhiten_corner_hz,
                                                    fir_duration_s=cfg.prewhiten_fir_s,
                                                    settle_fit_s=cfg.prewhiten_settle_fit_s)
        else:
            self.prewhitening = identity_prewhitening(self.fs, cfg.vehicle_track)
        if cfg.axle_spacing_m:
            self.prewhitening = replace(self.prewhitening, axle_spacing_m=float(cfg.axle_spacing_m), _fast=None)
        if anti_alias is not None:
            from edge.core.acquisition import compensated

            self.prewhitening = compensated(self.prewhitening, anti_alias)
        self._spectra = SegmentSpectra(self.fs, l, self._n_lines, self._first_line, self.prewhitening,
                                       cfg.max_frequency_hz)
        self._pw = StreamingPrewhitener(self.prewhitening, self.n_channels)
        # a segment holding more samples than this is slower than v_min on average
        self._inverse = cfg.mode == "inverse"
        self._v_floor = cfg.inverse_v_min_mps if self._inverse else cfg.v_min_mps
        self._cap_seg = int(math.ceil(l * self.fs / self._v_floor)) + 2
        # one-sided acceleration noise PSD N_a [(m/s^2)^2/Hz] (white), or None
        na = 0.0
        if cfg.noise_density_mps2_per_rthz is not None:
            na += cfg.noise_density_mps2_per_rthz ** 2
        if cfg.adc_lsb_mps2 is not None:
            na += 2.0 * cfg.adc_lsb_mps2 ** 2 / 12.0 / self.fs
        self._noise_psd = na if (cfg.noise_density_mps2_per_rthz is not None or cfg.adc_lsb_mps2 is not None) else None
        # standstill noise estimator: windows of nw samples (about 4 s), fixed memory
        self._nw = 1 << int(math.ceil(math.log2(4.0 * self.fs)))
        measure = cfg.noise_from_standstill if cfg.noise_from_standstill is not None else self._inverse
        self._nw_buf = np.zeros((self.n_channels, self._nw)) if measure else None
        self._nw_fill = 0
        self._nw_count = 0
        if measure:
            self._nw_psd = np.zeros((self.n_channels, self._nw // 2 + 1))
            self._nw_win = dsp.hann_periodic(self._nw)  # scipy.signal.get_window("hann", n), not its import
            self._nw_scale = one_sided_density_scale(self._nw, self.fs, float(np.sum(self._nw_win ** 2)))
            jj = np.arange(self._nw // 2 + 1)
            self._nw_smooth = (np.clip(np.minimum(np.floor(jj / 1.06), jj - 1), 1, None).astype(np.intp),
                               np.clip(np.maximum(np.ceil(jj * 1.06), jj + 1), None, self._nw // 2).astype(np.intp))
        self._wheel_bins = 0
        if self._inverse:
            nc = cfg.inverse_cells_per_segment
            self._nc = nc
            self._dx = l / nc
            if cfg.wheel_circumference_m is not None:
                k_hi = 1.0 / (cfg.band_lambda_min_m * 10 ** -0.05)
                self._wheel_harmonics = int(math.floor(cfg.wheel_circumference_m * k_hi))
                self._wheel_step_cells = int(round(self._step / self._dx))
                # cells averaged in fours first (Nyquist 64 cycles/m > 56.2): a quarter of the work
                self._wheel_dec = 4 if self._wheel_step_cells % 4 == 0 else 1
                # the harmonics n = 1 .. N and the half orders n + 1/2 = 1/2 .. N + 1/2 between
                # them: the rail's leak measured beside each harmonic (docs/calibration.md)
                self._wheel_orders = np.concatenate([np.arange(1, self._wheel_harmonics + 1),
                                                     np.arange(self._wheel_harmonics + 1) + 0.5])
                self._wheel_basis = harmonic_basis(self._wheel_step_cells // self._wheel_dec,
                                                   self._dx * self._wheel_dec, cfg.wheel_circumference_m,
                                                   self._wheel_harmonics, orders=self._wheel_orders)
                self._wheel_bins = self._wheel_harmonics
            self._cell_window = dsp.hann_periodic(nc)
            s2 = float(np.sum(self._cell_window ** 2))
            k_top = min(self._n_lines, nc // 2 + 1)
            self._cell_scale = one_sided_density_scale(nc, 1.0 / self._dx, s2, self._n_lines)
            self._cell_lines = k_top
            kap = np.arange(self._n_lines) / l
            self._kappa = kap
            self._sinc2_cell = np.sinc(kap * self._dx) ** 2
            self._f_top = min(self.prewhitening.top_hz, 0.45 * self.fs)
            self.prewhitening._tables()  # build the response tables now, not in the stream
            # segments start on one global grid of cells when the segment step is a whole
            # number of cells (2048 cells per 4 m at 50 % overlap: 1024 per step); then a run
            # of consecutive segments is resampled once and the overlap is not recomputed
            cps = nc * (1.0 - cfg.segment_overlap)
            self._cells_per_step = int(round(cps)) if abs(cps - round(cps)) < 1e-9 and round(cps) >= 1 else None
            self._cell_cache = None   # (first global cell, cells (C, m), edge times (m + 1,)) for the next segment
            # stretch boundaries (cell indices) over which the speed is taken for the response
            self._stretch_cells = np.round(np.arange(_STRETCHES + 1) * (nc / _STRETCHES)).astype(np.intp)
        # samples staged before they are processed: about 0.8 s (bounded latency), at most _CHUNK
        self._chunk = int(min(_CHUNK, max(256, 1 << int(math.ceil(math.log2(0.8 * self.fs))))))
        # the pre-whitener holds up to K outputs back after a start or a break (settling)
        cap = self._cap_seg + 2 * self._chunk + self._pw._nfft + self.prewhitening.fit_samples + 16
        self._cap = cap
        c = self.n_channels
        self._pos = np.zeros(cap)
        self._flags = np.zeros(cap, dtype=np.uint8)
        # channel-first: per-segment FFTs and statistics run along contiguous memory
        self._raw = np.zeros((c, cap))
        self._y = np.zeros((c, cap))
        self._utc = np.full(cap, np.nan)
        self._base = 0        # global index of buffer row 0
        self._n = 0           # rows filled (metadata)
        self._ny = 0          # global count of pre-whitened samples received
        self._in = 0          # global count of samples fed
        self._hw = -math.inf  # high-water position
        self._last_valid = None
        self._last_bad = -1   # global index ending the last long gap (the start counts as one)
        self._gap_run = 0     # length of a run of missing samples still open at the chunk end
        self._resettle = False  # a break ended (or may end) before the next valid sample
        # runs of missing samples up to 50 ms are filled without waiting for G to settle:
        # measured, a 10 ms gap changes the following sections' levels by < 0.001 dB and a
        # 100 ms gap by 0.045 dB (docs/derivation.md)
        self._gap_free = int(0.05 * self.fs)
        self._settle = self.prewhitening.settle_samples
        self._g_next: int | None = None
        self._acc: dict[int, _SectionAccumulator] = {}
        # inverse mode: kept segments waiting to be transformed together, in order; every
        # discard, skip and the end of each resolve pass first completes them
        self._pending: list[tuple] = []
        self._flushed = False
        self._st_a = np.zeros((self._chunk, c))
        self._st_p = np.zeros(self._chunk)
        self._st_v = np.zeros(self._chunk, dtype=bool)
        self._st_u = np.full(self._chunk, np.nan)
        self._st_has_u = False
        self._st_n = 0

    # ------------------------------------------------------------------ input
    def feed(self, accel_mps2, position_m, valid=None, utc_s=None) -> list[Section]:
        """Add samples; return the sections completed by them (in order, channels within a section).

        Parameters
        ----------
        accel_mps2 : array_like (n,) or (n, C)
            Axle-box acceleration [m/s^2]; must be finite where valid.
        position_m : array_like (n,)
            Position along the track per sample [m]; NaN = unknown (gps-gap).
        valid : array_like (n,) bool, optional
            False for samples that did not arrive (their acceleration is ignored).
        utc_s : array_like (n,), optional
            UTC of each sample, POSIX seconds (for the record's time span).
        """
        if self._flushed:
            raise ValueError("feed() after flush(): create a new SectionDeriver for a new run")
        a = np.asarray(accel_mps2, dtype=float)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[1] != self.n_channels:
            raise ValueError(f"accel_mps2 must have shape (n,) or (n, {self.n_channels}), got {np.shape(accel_mps2)}")
        n = a.shape[0]
        p = np.asarray(position_m, dtype=float)
        if p.shape != (n,):
            raise ValueError(f"position_m must have shape ({n},) to match accel_mps2, got {p.shape}")
        # one pass each (fmax ignores NaN, a NaN sum flags any non-finite value)
        if n and np.fmax.reduce(np.abs(p)) == np.inf:
            raise ValueError(f"position_m is infinite at sample {int(np.nonzero(np.isinf(p))[0][0])} of the block")
        if valid is None:
            v = np.ones(n, dtype=bool)
        else:
            v = np.asarray(valid)
            if v.shape != (n,):
                raise ValueError(f"valid must have shape ({n},) to match accel_mps2, got {v.shape}")
            v = v.astype(bool)
        if n and not math.isfinite(float(a.sum())):
            bad = v & ~np.all(np.isfinite(a), axis=1)
        else:
            bad = None
        if bad is not None and np.any(bad):
            raise ValueError(f"accel_mps2 is not finite at sample {int(np.nonzero(bad)[0][0])} of the block "
                             f"(mark samples that did not arrive with valid=False)")
        if utc_s is None:
            u = None
        else:
            u = np.asarray(utc_s, dtype=float)
            if u.shape != (n,):
                raise ValueError(f"utc_s must have shape ({n},) to match accel_mps2, got {u.shape}")
        out: list[Section] = []
        # stage small blocks into chunks: the per-chunk cost is then amortised over many blocks
        s = 0
        while s < n:
            take = min(n - s, self._chunk - self._st_n)
            sl = slice(self._st_n, self._st_n + take)
            self._st_a[sl] = a[s:s + take]
            self._st_p[sl] = p[s:s + take]
            self._st_v[sl] = v[s:s + take]
            self._st_u[sl] = np.nan if u is None else u[s:s + take]
            if u is not None:
                self._st_has_u = True
            self._st_n += take
            s += take
            if self._st_n == self._chunk:
                out.extend(self._ingest_stage())
        return out

    def mark_gap(self) -> list[Section]:
        """Samples were lost between the last sample fed and the next one (e.g. a dropped block).

        The pre-whitening's memory then holds a discontinuity, as after a long run of
        samples fed with valid=False: the samples within its settling time after the gap
        are flagged missing (their segments are discarded "missing-samples"), and a
        standstill noise window open across it is abandoned. Returns the sections
        completed by the samples staged before the gap.
        """
        if self._flushed:
            raise ValueError("mark_gap() after flush(): create a new SectionDeriver for a new run")
        out = self._ingest_stage()  # the samples before the gap are not flagged
        self._last_bad = max(self._last_bad, self._in)  # the first sample after the gap anchors the settling
        self._resettle = True
        self._nw_fill = 0
        return out

    def _ingest_stage(self) -> list[Section]:
        m = self._st_n
        self._st_n = 0
        if m == 0:
            return []
        u = self._st_u[:m].copy() if self._st_has_u else None
        # views of the staging buffers: _ingest copies what it keeps (and copies a before
        # filling missing samples), and the stage is refilled only after it returns
        return self._ingest(self._st_a[:m], self._st_p[:m], self._st_v[:m], u)

    def flush(self) -> list[Section]:
        """End of the run: finish the pre-whitening, emit the sections still open."""
        if self._flushed:
            return []
        self._flushed = True
        out = self._ingest_stage()
        self._store_y(self._pw.flush_cf())
        out.extend(self._resolve_segments(final=True))
        for idx in sorted(self._acc):
            out.extend(self._emit(self._acc.pop(idx), flushed=True))
        return out

    # --------------------------------------------------------------- internals
    def _ingest(self, a, p, v, u) -> list[Section]:
        n = a.shape[0]
        g0 = self._in
        gidx = g0 + np.arange(n)
        # hold the last valid value through missing samples (no offset step into G)
        if not np.all(v):
            idx = np.where(v, np.arange(n), -1)
            np.maximum.accumulate(idx, out=idx)
            a = a.copy()
            if self._last_valid is None:
                first = int(np.argmax(v)) if np.any(v) else None
                self._last_valid = a[first].copy() if first is not None else np.zeros(self.n_channels)
            filled = np.where(idx[:, None] >= 0, a[np.maximum(idx, 0)], self._last_valid[None, :])
            a = filled
            # runs of missing samples; only a run longer than _gap_free samples leaves a
            # disturbance in G's memory worth waiting for (a short one is a small impulse)
            inv = (~v).astype(np.int8)
            edges = np.diff(np.r_[0, inv, 0])
            starts = np.nonzero(edges == 1)[0]
            ends = np.nonzero(edges == -1)[0]  # exclusive
            lengths = ends - starts
            if starts.size and starts[0] == 0:
                lengths[0] += self._gap_run
            long_ends = ends[lengths > self._gap_free]
            last_bad = int(gidx[long_ends[-1] - 1]) if long_ends.size else None
            self._gap_run = int(lengths[-1]) if ends.size and ends[-1] == n else 0
            if self._gap_run > self._gap_free:
                last_bad = max(last_bad or -1, g0 + n - 1)
        else:
            last_bad = None
            long_ends = np.zeros(0, dtype=np.intp)
            self._gap_run = 0
        if np.any(v):
            self._last_valid = a[np.nonzero(v)[0][-1]].copy()
        # settling after the start and after every long run of missing samples; the missing
        # samples themselves are always flagged
        if last_bad is None and self._last_bad + self._settle < g0:
            flags = np.zeros(n, dtype=np.uint8)  # the common case: nothing long missing lately
        else:
            anchor = np.full(n, -1, dtype=np.int64)
            if long_ends.size:
                anchor[long_ends - 1] = gidx[long_ends - 1]
            if self._gap_run > self._gap_free:
                anchor[n - 1] = g0 + n - 1
            anchor = np.maximum(np.maximum.accumulate(anchor), self._last_bad)
            flags = np.where(gidx - anchor <= self._settle, _F_SETTLE, 0).astype(np.uint8)
        if not np.all(v):
            flags[~v] |= _F_MISSING
        if last_bad is not None:
            self._last_bad = max(self._last_bad, last_bad)
        # positions: NaN -> held (gps-gap), backward jitter held, reversing flagged
        d = np.diff(p)
        if math.isfinite(self._hw) and p[0] >= self._hw and not np.any(d < 0) and math.isfinite(float(d.sum())):
            pe = p  # the common case: finite and non-decreasing
            step = np.empty(n)
            step[0] = p[0] - self._hw
            step[1:] = d
            jump = step > self.config.position_jump_m
        else:
            finite = np.isfinite(p)
            pf = np.where(finite, p, -np.inf)
            run_max = np.maximum.accumulate(np.maximum(pf, self._hw))
            prev_max = np.empty(n)
            prev_max[0] = self._hw
            prev_max[1:] = run_max[:-1]
            flags |= np.where(~finite, _F_GPS, 0).astype(np.uint8)
            flags |= np.where(finite & (pf < prev_max - self.config.position_jitter_m), _F_REVERSE, 0).astype(np.uint8)
            pe = run_max
            with np.errstate(invalid="ignore"):
                step = np.diff(np.r_[self._hw, pe])
            jump = np.isfinite(step) & (step > self.config.position_jump_m) & np.isfinite(np.r_[self._hw, pe[:-1]])
        if np.any(jump):
            flags |= np.where(jump, _F_GPS, 0).astype(np.uint8)
            jb = np.nonzero(jump)[0]
            before = jb - 1
            flags[before[before >= 0]] |= _F_GPS
            if jb[0] == 0 and self._n > 0:
                self._flags[self._n - 1] |= _F_GPS
        self._hw = float(pe[-1]) if np.isfinite(pe[-1]) else self._hw
        self._in += n
        if self._nw_buf is not None and np.isfinite(pe[-1]):
            self._standstill_noise(a, pe, v & np.isfinite(p))
        # pre-whiten (aligned output, with latency); one channel-first copy serves both the
        # filter and the raw buffer (transposed copies are the slow kind)
        a_cf = np.ascontiguousarray(a.T)
        y = self._prewhiten(a_cf, v, long_ends)
        # store metadata for positioned samples (unpositioned samples before any fix are dropped)
        keep = np.isfinite(pe)
        if not np.all(keep):
            # these samples lie before the first position of the run: nothing can contain them
            first = int(np.argmax(keep)) if np.any(keep) else n
            a_cf, pe, flags, gidx_k = a_cf[:, first:], pe[first:], flags[first:], gidx[first:]
            u = None if u is None else u[first:]
            if self._n == 0:
                self._base = int(gidx_k[0]) if gidx_k.size else self._in
        m = pe.shape[0]
        if m:
            if self._n == 0:
                self._base = self._in - m
            self._make_room(m)
            sl = slice(self._n, self._n + m)
            self._pos[sl] = pe
            self._flags[sl] = flags
            self._raw[:, sl] = a_cf
            self._utc[sl] = np.nan if u is None else u
            self._n += m
        self._store_y(y)
        return self._resolve_segments(final=False)

    def _prewhiten(self, a_cf: np.ndarray, v: np.ndarray, long_ends: np.ndarray) -> np.ndarray:
        """G over a chunk, its state estimated again from the first valid sample after each
        long run of missing samples or lost block (StreamingPrewhitener.resettle_cf)."""
        n = a_cf.shape[1]
        cuts = {int(e) for e in long_ends if e < n}
        if self._gap_run > self._gap_free:
            self._resettle = True  # the run is still open: it ends in a later chunk
            cuts.discard(n)
        elif self._resettle and np.any(v):
            cuts.add(int(np.argmax(v)))  # after mark_gap(), or a run that ended with the last chunk
            self._resettle = False
        if not cuts:
            return self._pw.process_cf(a_cf)
        parts = []
        prev = 0
        for c in sorted(cuts):
            if c > prev:
                parts.append(self._pw.process_cf(a_cf[:, prev:c]))
            parts.append(self._pw.resettle_cf())
            prev = c
        if prev < n:
            parts.append(self._pw.process_cf(a_cf[:, prev:]))
        return np.concatenate(parts, axis=1)

    def _store_y(self, y) -> None:
        """Put channel-first pre-whitened samples (C, m) into the rows they belong to."""
        m = y.shape[1]
        if not m:
            return
        g_start = self._ny
        self._ny += m
        # rows of the buffer these outputs belong to
        r0 = g_start - self._base
        r1 = r0 + m
        s0 = max(r0, 0)
        s1 = min(r1, self._n)
        if s1 > s0:
            self._y[:, s0:s1] = y[:, s0 - r0: s1 - r0]

    def _make_room(self, m: int) -> None:
        if self._n + m <= self._cap:
            return
        # should not happen: segments are resolved or discarded before the buffer fills
        raise RuntimeError("derivation buffer overflow (internal error)")  # pragma: no cover

    def _drop_before(self, row: int) -> None:
        if row <= 0:
            return
        row = min(row, self._n)
        keep = self._n - row
        if keep:
            self._pos[:keep] = self._pos[row:self._n]
            self._flags[:keep] = self._flags[row:self._n]
            self._raw[:, :keep] = self._raw[:, row:self._n]
            self._y[:, :keep] = self._y[:, row:self._n]
            self._utc[:keep] = self._utc[row:self._n]
        self._n = keep
        self._base += row

    def _sections_of(self, g: int) -> range:
        lo = -((-(g - self._k + 1)) // self._q)  # ceil((g - K + 1) / Q)
        hi = g // self._q
        return range(lo, hi + 1)

    def _acc_for(self, i: int) -> _SectionAccumulator:
        acc = self._acc.get(i)
        if acc is None:
            acc = _SectionAccumulator(i, self.n_channels, self._n_lines)
            self._acc[i] = acc
        return acc

    def _resolve_segments(self, final: bool) -> list[Section]:
        out: list[Section] = []
        l = self._l
        while True:
            n = self._n
            if n == 0:
                break
            pos = self._pos[:n]
            if self._g_next is None:
                self._g_next = int(math.ceil((pos[0] - _EPS_M) / self._step))
            g = self._g_next
            x0 = g * self._step
            x1 = x0 + l
            i0 = int(np.searchsorted(pos, x0 - _EPS_M, "left"))
            i1 = int(np.searchsorted(pos, x1 - _EPS_M, "left"))
            ny_rows = self._ny - self._base
            if i1 < n or (final and i1 == n and pos[n - 1] >= x1 - _EPS_M):
                if i1 > ny_rows:
                    break  # the pre-whitened samples are not there yet
                if i0 == i1 and i1 < n and pos[i1] >= x1 + l:
                    out.extend(self._skip_jump(pos[i1]))
                    continue
                out.extend(self._resolve(g, i0, i1))
                self._g_next = g + 1
                continue
            if final:
                break
            if n - i0 > self._cap_seg:
                f = np.bitwise_or.reduce(self._flags[i0:n]) if n > i0 else 0
                out.extend(self._add_discard(g, self._reason_from_flags(f) or "low-speed", None))
                self._g_next = g + 1
                continue
            break
        out.extend(self._flush_pending())  # before the rows they read are dropped
        # drop samples no open segment needs
        if self._n and self._g_next is not None:
            x0 = self._g_next * self._step
            row = int(np.searchsorted(self._pos[:self._n], x0 - _EPS_M, "left"))
            # keep one sample before the segment start for the entry-crossing interpolation
            self._drop_before(min(row - 1, self._ny - self._base) if row > 0 else 0)
        return out

    @staticmethod
    def _reason_from_flags(f: int) -> str | None:
        if f & _F_MISSING:
            return "missing-samples"
        if f & _F_SETTLE:
            return "settling"  # the pre-whitening's memory after a start or a gap
        if f & _F_GPS:
            return "gps-gap"
        if f & _F_REVERSE:
            return "reversing"
        return None

    def _skip_jump(self, landing_m: float) -> list[Section]:
        """The position jumped far past the next segment: count gps-gap in open sections only."""
        g_new = int(math.floor((landing_m - self._l) / self._step)) + 1
        g_new = max(g_new, self._g_next + 1)
        out = self._flush_pending()
        for i in sorted(list(self._acc)):
            acc = self._acc[i]
            first, last = i * self._q, i * self._q + self._k - 1
            lo, hi = max(first, self._g_next), min(last, g_new - 1)
            for _ in range(max(0, hi - lo + 1)):
                acc.discard("gps-gap")
                acc.resolved += 1
            if last < g_new:
                out.extend(self._emit(self._acc.pop(i), flushed=False))
        self._g_next = g_new
        return out

    def _crossing_time(self, x: float, i: int) -> tuple[float, float]:
        """Sample-clock time and UTC at which position x is crossed, between rows i-1 and i."""
        # Python floats (item) rather than NumPy scalars: the same IEEE arithmetic, less overhead
        pos = self._pos
        if i <= 0:
            j = 0.0
        elif i >= self._n:
            j = float(self._n - 1)
        else:
            p0, p1 = pos.item(i - 1), pos.item(i)
            frac = (x - p0) / (p1 - p0) if p1 > p0 else 1.0
            j = (i - 1) + min(max(frac, 0.0), 1.0)
        jf = int(math.floor(j))
        jc = min(jf + 1, self._n - 1)
        uf = self._utc.item(jf)
        u = uf + (self._utc.item(jc) - uf) * (j - jf)
        return (self._base + j) / self.fs, u

    def _resolve(self, g: int, i0: int, i1: int) -> list[Section]:
        l = self._l
        x0 = g * self._step
        nseg = i1 - i0
        if nseg < 16:
            return self._add_discard(g, "gps-gap", None)
        f = int(np.bitwise_or.reduce(self._flags[i0:i1]))
        reason = self._reason_from_flags(f)
        t0, u0 = self._crossing_time(x0, i0)
        tm, _ = self._crossing_time(x0 + l / 2, int(np.searchsorted(self._pos[:self._n], x0 + l / 2 - _EPS_M)))
        t1, u1 = self._crossing_time(x0 + l, i1)
        kin = None
        if not (f & _F_GPS):
            v1, va, v2, _acc = segment_kinematics(t0, tm, t1, l)
            kin = (v1, va, v2, t0, t1, u0, u1)
        if reason is None and kin is not None:
            v1, va, v2 = kin[:3]
            if self._inverse:
                if not (va >= self._v_floor):
                    reason = "low-speed"
                elif not self._noise_available() and not (min(v1, v2, va) >= self.config.v_min_mps):
                    # no noise estimate yet (none configured, no standstill measured): nothing
                    # tells a slow segment's noise-amplified long bands from roughness, so the
                    # paper's speed floor holds until one is known
                    reason = "low-speed"
            elif not (min(v1, v2, va) >= self.config.v_min_mps):
                reason = "low-speed"
            else:
                sm = max(max(va, v1) / min(va, v1), max(va, v2) / min(va, v2)) - 1.0
                if sm * 100.0 > self.config.smearing_max_pct:
                    reason = "smearing"
        elif reason is None:
            reason = "gps-gap"
        if reason is not None:
            return self._add_discard(g, reason, kin)
        sections = self._sections_of(g)
        if len(sections) == 0:
            return []  # a segment between sections (hop > section length)
        raw = self._raw[:, i0:i1]
        mean = np.add.reduce(raw, axis=1) / nseg  # ndarray.mean's arithmetic, without its wrapper
        ms = np.maximum(np.einsum("ij,ij->i", raw, raw) / nseg - mean * mean, 0.0)
        if self._inverse:
            out: list[Section] = []
            if self._pending and self._pending[-1][0] != g - 1:
                out.extend(self._flush_pending())
            self._pending.append((g, i0, i1, kin, ms))
            if len(self._pending) >= _BATCH or self._cells_per_step is None:
                out.extend(self._flush_pending())
            return out
        p, r, valid, _v = self._spectra.periodograms(self._y[:, i0:i1])
        noise = self._paper_noise(nseg, valid) if self._noise_available() else None
        return self._accumulate(g, p, r, valid, noise, ms, kin)

    def _accumulate(self, g: int, p, r, valid, noise, ms, kin, sync=None) -> list[Section]:
        """Add one kept segment's periodograms to its sections; emit those it completes."""
        out: list[Section] = []
        for i in self._sections_of(g):
            acc = self._acc_for(i)
            acc.used += 1
            if kin is not None and math.isfinite(kin[1]):
                acc.kept_v.append(float(kin[1]))
            acc.sum_r += r
            if sync is not None:
                resp_j = sync[3] if len(sync) > 3 else np.ones(self._n_lines)
                if acc.sync_sum is None:
                    acc.sync_sum = sync[0].copy()
                    acc.sync_u1 = float(sync[1])
                    acc.sync_resp = np.array(resp_j, dtype=float)
                    acc.sync_u2 = float(sync[2])
                else:
                    acc.sync_sum += sync[0]
                    acc.sync_u1 += float(sync[1])
                    acc.sync_resp += resp_j
                    acc.sync_u2 += float(sync[2])
            acc.sum_p += p
            acc.valid &= valid
            acc.sum_ms += ms
            if noise is not None:
                acc.sum_n += noise
                acc.noise_segments += 1
                acc.noise_measured = acc.noise_measured or self._nw_count > 0
            self._note_kin(acc, kin)
            acc.resolved += 1
            if g == i * self._q + self._k - 1:
                out.extend(self._emit(self._acc.pop(i), flushed=False))
        return out

    def _flush_pending(self) -> list[Section]:
        """Inverse mode: transform the waiting kept segments together and add them, in order."""
        if not self._pending:
            return []
        pending, self._pending = self._pending, []
        p, r, valid, noise, sync = self._inverse_batch(pending)
        out: list[Section] = []
        for j, (g, _i0, _i1, kin, ms) in enumerate(pending):
            out.extend(self._accumulate(g, p[j], r[j], valid[j], None if noise is None else noise[j], ms, kin,
                                        None if sync is None else sync[j]))
        return out

    def _noise_available(self) -> bool:
        return self._nw_count > 0 or self._noise_psd is not None

    def _noise_at(self, f) -> np.ndarray:
        """One-sided acceleration noise PSD N_a [(m/s^2)^2/Hz] per channel at frequencies f.

        Measured at standstill once available (linear interpolation; below the first line
        the first line's value), else the configured white model. Shape (C,) + f.shape.
        """
        f = np.asarray(f, dtype=float)
        if self._nw_count > 0:
            j = np.clip(f * (self._nw / self.fs), 1.0, self._nw // 2 - 1e-6)
            i = j.astype(np.intp)
            w = j - i
            p = self._nw_psd
            return p[:, i] + (p[:, i + 1] - p[:, i]) * w
        return np.full((self.n_channels,) + f.shape, self._noise_psd)

    def _standstill_noise(self, a: np.ndarray, pe: np.ndarray, v: np.ndarray) -> None:
        """Feed the standstill noise estimator: runs of valid samples without movement."""
        n = a.shape[0]
        with np.errstate(invalid="ignore"):  # -inf - -inf before the first position: NaN, not still
            steps = np.diff(pe)
        if n >= 2 and steps.min() > 1e-4:
            # moving throughout (the common case): no run of still samples survives the
            # chunk, so the loop below would end with an empty window; skip it
            self._nw_fill = 0
            return
        still = v & np.r_[True, steps <= 1e-4]
        if self._nw_fill and (not still[0] or abs(pe[0] - self._nw_pos) > 1e-3):
            self._nw_fill = 0
        i = 0
        while i < n:
            if not still[i]:
                self._nw_fill = 0
                nxt = np.argmax(still[i:])
                if not still[i + nxt]:
                    return
                i += int(nxt)
                continue
            stop = np.argmin(still[i:])
            j = n if still[i + stop] else i + int(stop)
            take = min(j - i, self._nw - self._nw_fill)
            if self._nw_fill == 0:
                self._nw_pos = float(pe[i])
            if abs(float(pe[i + take - 1]) - self._nw_pos) > 1e-3:
                self._nw_fill = 0
                i += take
                continue
            self._nw_buf[:, self._nw_fill:self._nw_fill + take] = a[i:i + take].T
            self._nw_fill += take
            i += take
            if self._nw_fill == self._nw:
                x = self._nw_buf - self._nw_buf.mean(axis=1, keepdims=True)
                sp = sfft.rfft(x * self._nw_win, axis=-1)
                p = (sp.real ** 2 + sp.imag ** 2) * self._nw_scale
                # smooth over +-6 % in frequency (about 1/6 octave, at least 3 lines): one
                # window's lines scatter by 100 %, and a band maps onto few of them
                cs = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(p, axis=1)], axis=1)
                lo, hi = self._nw_smooth
                p = (cs[:, hi + 1] - cs[:, lo]) / (hi - lo + 1)
                self._nw_count += 1
                wgt = 1.0 / min(self._nw_count, 32)  # running mean, then exponential (32 windows)
                self._nw_psd += wgt * (p - self._nw_psd)
                self._nw_fill = 0

    def _paper_noise(self, nseg: int, valid: np.ndarray) -> np.ndarray:
        """Noise roughness PSD of a paper-mode segment: v N_a / |H(kappa v)|^2 (v = l_s f_s / N)."""
        v = self._l * self.fs / nseg
        out = np.zeros((self.n_channels, self._n_lines))
        k = np.nonzero(valid)[0]
        if k.size:
            f = k * v / self._l
            h2 = transfer_magnitude_sq(f, self.config.vehicle_track, self.config.axle_spacing_m or 0.0)
            out[:, k] = v * self._noise_at(f) / h2
        return out

    def _inverse_cells(self, pending) -> tuple[np.ndarray, np.ndarray, int]:
        """Cell means of the pre-whitened samples over a run of consecutive kept segments.

        Returns (cells (C, m), edge times (m + 1,) [s, sample clock], cells per step): the
        segment j of the run holds cells j * step .. j * step + nc - 1. On the global grid
        (the step a whole number of cells) the cells the previous run's last segment shares
        with this run's first are taken from the cache, not recomputed (cell means are local
        integrals); otherwise the run is one segment on its own grid.
        """
        nc, dx = self._nc, self._dx
        cps = self._cells_per_step
        g_first, g_last = pending[0][0], pending[-1][0]
        n = self._n
        pos = self._pos[:n]
        b = min(pending[-1][2] + 1, n)
        if cps is None:  # one segment, its own grid from its start
            i0 = pending[0][1]
            a = max(i0 - 1, 0)
            cells, edge_idx = cell_means(pos[a:b], self._y[:, a:b], g_first * self._step, dx, nc,
                                         return_edge_index=True)
            return cells, (edge_idx + (a + self._base)) / self.fs, 0
        k0 = g_first * cps
        k_end = g_last * cps + nc
        cache = self._cell_cache
        reuse = 0
        if cache is not None and cache[0] <= k0 < cache[0] + cache[1].shape[1]:
            reuse = min(cache[0] + cache[1].shape[1], k_end) - k0
        k_new = k0 + reuse
        x_new = k_new * dx
        a = max(int(np.searchsorted(pos, x_new - _EPS_M, "left")) - 1, 0)
        c_new, e_new = cell_means(pos[a:b], self._y[:, a:b], x_new, dx, k_end - k_new, return_edge_index=True)
        e_new += a + self._base
        e_new /= self.fs
        if reuse:
            off = k0 - cache[0]
            cells = np.concatenate([cache[1][:, off:off + reuse], c_new], axis=1)
            edge_t = np.concatenate([cache[2][off:off + reuse], e_new])
        else:
            cells, edge_t = c_new, e_new
        keep = nc - cps  # what the next segment shares with the last of this run
        if keep > 0:
            self._cell_cache = (k_end - keep, cells[:, -keep:].copy(), edge_t[-keep - 1:].copy())
        else:
            self._cell_cache = None
        return cells, edge_t, cps

    def _inverse_batch(self, pending):
        """Inverse mode: periodograms in distance of a run of consecutive kept segments.

        The pre-whitened y ~ delta(x(t)) is averaged onto cells of width dx (edge.inverse.
        cell_means), each segment's cells Hann-windowed and their periodogram in distance
        divided by the mean over the segment's length of the response the cell values
        carry: |G H|^2 at f = kappa v(s) (G ~ 1/H is not exact near its corner and top)
        times sinc^4(kappa v(s)/f_s) (linear interpolation of samples) times
        sinc^2(kappa dx) (the cell average), with v(s) the mean speed over each of 32
        equal stretches of the segment (from the times their ends are crossed). A line is
        valid up to the lowest of the cell Nyquist / 2 and top / v_max (the band where G
        inverts H), and only where |G H|^2 >= inverse_min_response on every stretch.

        Returns (p (B, C, L), r (B, C, L), valid (B, L), noise (B, C, L) or None), B the
        number of segments, L the number of lines.
        """
        nc, dx = self._nc, self._dx
        n_b = len(pending)
        cells, edge_t, cps = self._inverse_cells(pending)
        n_ch = cells.shape[0]
        # (B, C, nc): segment j is cells j*cps .. j*cps + nc - 1
        x = np.empty((n_b, n_ch, nc))
        for j in range(n_b):  # B <= _BATCH copies (a strided view costs more to set up)
            x[j] = cells[:, j * cps: j * cps + nc]
        x -= np.add.reduce(x, axis=2, keepdims=True) / nc  # the mean, as ndarray.mean
        sync = None
        if self._wheel_bins:
            # the first step of each segment: the kept segments' cells without overlap
            n_step, q = self._wheel_step_cells, self._wheel_dec
            sync = [sync_harmonic_sums(x[j, :, :n_step].reshape(n_ch, n_step // q, q).mean(axis=2),
                                       pending[j][0] * self._step, dx * q,
                                       self.config.wheel_circumference_m, self._wheel_basis,
                                       taper_m=self.config.section_hop_m, orders=self._wheel_orders)
                    for j in range(n_b)]
        x *= self._cell_window
        cl = self._cell_lines
        spec = sfft.rfft(x, axis=-1)[..., :cl]
        p = np.zeros((n_b, n_ch, self._n_lines))
        pk = spec.real ** 2
        pk += spec.imag ** 2
        np.multiply(pk, self._cell_scale[:cl], out=p[..., :cl])
        # the speed over each stretch of each segment, from the times its edges are crossed
        sb = self._stretch_cells
        t_edges = edge_t[np.arange(n_b)[:, None] * cps + sb[None, :]]      # (B, stretches + 1)
        vp = (np.diff(sb) * dx)[None, :] / np.maximum(np.diff(t_edges, axis=1), 1e-12)
        kin = np.array([q[3][:3] for q in pending])                           # (B, 3): v1, va, v2
        vp = np.where(np.isfinite(vp) & (vp > 0), vp, kin[:, 1:2])
        vp_max, vp_min = vp.max(axis=1), vp.min(axis=1)
        v_hi = np.maximum(vp_max, np.maximum(kin[:, 0], kin[:, 2]))
        if np.all(vp_max - vp_min <= 1e-3 * vp_min):
            vp = np.add.reduce(vp, axis=1, keepdims=True) / vp.shape[1]  # steady speed: one response per segment
        kap = self._kappa
        f_hi = self._f_top if self.config.max_frequency_hz is None else min(self._f_top, self.config.max_frequency_hz)
        k_hi = np.minimum(f_hi / v_hi, 0.25 / dx)
        # lines first_line .. k_last are at or below k_hi (kappa is increasing)
        k_last = np.searchsorted(kap, k_hi, "right") - 1
        valid = np.zeros((n_b, self._n_lines), dtype=bool)
        r = np.zeros((n_b, n_ch, self._n_lines))
        want_noise = self._noise_available()
        noise = np.zeros((n_b, n_ch, self._n_lines)) if want_noise else None
        top = int(k_last.max())
        if top >= self._first_line:
            ks = slice(self._first_line, top + 1)  # lines first_line .. top (a view, not a gather)
            f = vp[:, :, None] * kap[ks]                                       # (B, stretches, lines)
            gh2, gs, gn = self.prewhitening.response_fast(f, noise=want_noise)
            # where G no longer inverts H (below its corner) its memory mixes stretches of
            # different speed: such lines are not valid
            ok = gh2.min(axis=1) >= self.config.inverse_min_response
            ok &= np.arange(self._first_line, top + 1)[None, :] <= k_last[:, None]
            valid[:, ks] = ok
            resp = np.add.reduce(gs, axis=1) / gs.shape[1]  # as np.mean over the stretches
            resp *= self._sinc2_cell[ks]
            resp[~ok] = 1.0
            if sync is not None:
                resp_full = np.ones((n_b, self._n_lines))
                resp_full[:, ks] = resp
                sync = [(a, u1, u2, resp_full[j]) for j, (a, u1, u2) in enumerate(sync)]
            rk = r[:, :, ks]
            np.divide(p[:, :, ks], resp[:, None, :], out=rk, where=ok[:, None, :])
            if noise is not None:
                na = self._noise_at(f)                                         # (C, B, stretches, lines)
                nk = np.add.reduce(vp[None, :, :, None] * na * gn[None], axis=2) / gs.shape[1]
                nk *= (self._sinc2_cell[ks] / resp)[None]
                np.copyto(noise[:, :, ks], nk.transpose(1, 0, 2), where=ok[:, None, :])
        return p, r, valid, noise, sync

    @staticmethod
    def _note_kin(acc: _SectionAccumulator, kin) -> None:
        if kin is None:
            return
        v1, va, v2, t0, t1, u0, u1 = kin
        for s in (v1, v2):
            if math.isfinite(s):
                acc.speeds.append(max(s, 0.0))
        if math.isfinite(va):
            acc.v_avgs.append(va)
        acc.t0 = min(acc.t0, t0)
        acc.t1 = max(acc.t1, t1)
        if math.isfinite(u0):
            acc.u0 = min(acc.u0, u0)
        if math.isfinite(u1):
            acc.u1 = max(acc.u1, u1)

    def _add_discard(self, g: int, reason: str, kin) -> list[Section]:
        out = self._flush_pending()  # the kept segments before it first (sections emit in order)
        for i in self._sections_of(g):
            acc = self._acc_for(i)
            acc.discard(reason)
            self._note_kin(acc, kin)
            acc.resolved += 1
            if g == i * self._q + self._k - 1:
                out.extend(self._emit(self._acc.pop(i), flushed=False))
        return out

    def _emit(self, acc: _SectionAccumulator, flushed: bool) -> list[Section]:
        cfg = self.config
        c = self.n_channels
        kappa = np.arange(self._n_lines) / self._l
        quality = []
        if acc.used:
            r = acc.sum_r / acc.used
            p = acc.sum_p / acc.used
            r[:, ~acc.valid] = np.nan
            p[:, ~acc.valid] = np.nan
            ms = self._band_grid.mean_squares(r)
            snr = None
            if acc.noise_segments == acc.used:
                # the noise's share of each band: report only bands the data support, with
                # the expected noise power taken off
                nz = acc.sum_n / acc.used
                nz[:, ~acc.valid] = np.nan
                ms_n = self._band_grid.mean_squares(nz)
                with np.errstate(divide="ignore", invalid="ignore"):
                    snr = 10.0 * np.log10(ms / ms_n)
                ok = snr >= cfg.snr_min_db
                ms = np.where(ok, ms - ms_n, np.nan)
                if acc.noise_measured:
                    quality.append("noise-measured")
            elif acc.noise_segments:
                quality.append("snr-unknown")
            levels = level_db(ms)
            rms = np.sqrt(acc.sum_ms / acc.used)
            if np.any(np.isnan(levels[0])):
                quality.append("bands-limited")
        else:
            r = np.full((c, self._n_lines), np.nan)
            p = np.full((c, self._n_lines), np.nan)
            levels = np.full((c, self.bands_m.size), np.nan)
            rms = [None] * c
            snr = None
            quality.append("no-valid-segments")
        if acc.used + sum(acc.discarded.values()) < self._k:
            quality.append("incomplete")
        if flushed:
            quality.append("flushed")
        if not cfg.prewhiten:
            quality.append("no-prewhitening")
        sp = acc.speeds
        vmin = float(min(sp)) if sp else None
        vmax = float(max(sp)) if sp else None
        quality.extend(section_flags(
            acc.used, self._k, vmax, cfg.v_max_mps,
            band_uncertainty_db(self._band_var, acc.used, cfg.segment_overlap) if acc.used else None,
            self.bands_m, np.isfinite(levels[0])))
        vmean = float(np.mean(acc.v_avgs)) if acc.v_avgs else None
        start = acc.index * cfg.section_hop_m
        wheel = None
        if acc.sync_sum is not None:
            hm = harmonic_mean_squares(acc.sync_sum, acc.sync_u1)
            # the cells carry the response |G H|^2 sinc^4 sinc^2 (as the segment spectra)
            resp = (acc.sync_resp if acc.sync_resp is not None else np.ones(self._n_lines)) / acc.used
            k_h = self._wheel_orders / cfg.wheel_circumference_m
            hm = hm / np.interp(k_h, np.arange(self._n_lines) / self._l, resp)[None, :]
            hm = hm / decimation_response(k_h, self._dx, self._wheel_dec)[None, :]
            n_h = self._wheel_harmonics
            wheel = [{"circumference_m": float(cfg.wheel_circumference_m),
                      "effective_length_m": float(acc.sync_u1 ** 2 / max(acc.sync_u2, 1e-300) * self._dx * self._wheel_dec),
                      "harmonic_ms_m2": [float(f"{v:.4g}") for v in hm[ch, :n_h]],
                      "between_ms_m2": [float(f"{v:.4g}") for v in hm[ch, n_h:]]} for ch in range(c)]
        out = []
        for ch in range(c):
            out.append(Section(
                index=acc.index, channel=ch, chainage_start_m=start,
                chainage_end_m=start + cfg.section_length_m, mode=cfg.mode,
                bands_m=self.bands_m, levels_db=levels[ch], limit_db=self.limit_db,
                kappa_cpm=kappa, roughness_psd=r[ch], prewhitened_psd=p[ch],
                segments_used=acc.used, segments_discarded=dict(acc.discarded),
                speed_min_mps=vmin, speed_mean_mps=vmean, speed_max_mps=vmax,
                rms_accel_mps2=None if rms[ch] is None else float(rms[ch]),
                time_start_s=acc.t0 if math.isfinite(acc.t0) else None,
                time_end_s=acc.t1 if math.isfinite(acc.t1) else None,
                utc_start_s=acc.u0 if math.isfinite(acc.u0) else None,
                utc_end_s=acc.u1 if math.isfinite(acc.u1) else None,
                quality=tuple(quality), include_psd=cfg.include_psd,
                snr_db=None if snr is None else snr[ch],
                kept_speeds_mps=tuple(acc.kept_v),
                vehicle_track=cfg.vehicle_track if cfg.calibration_data else None,
                wheel=None if wheel is None else wheel[ch],
                axle_spacing_m=float(cfg.axle_spacing_m or 0.0),
                line_spacing_cpm=1.0 / self._l))
        return out


def derive_sections(acceleration, sample_rate, position, config: DerivationConfig | None = None,
                    valid=None, utc_s=None) -> list[Section]:
    """Derive the roughness sections of a whole record.

    Parameters
    ----------
    acceleration : array_like (n,) or (n, C)
        Axle-box acceleration [m/s^2], finite.
    sample_rate : float
        f_s [Hz], at least 2 v_max / lambda_min (SampleRateError otherwise).
    position : array_like (n,)
        Position along the track of each sample [m], non-decreasing up to
        config.position_jitter_m; NaN where unknown (those segments are gps-gap).
    config : DerivationConfig, optional
    valid, utc_s : optional, as for SectionDeriver.feed.

    Returns
    -------
    list of Section, in order of section index, channels within a section; each gives its
    record with `.record(**meta)`. A record that reverses is refused here (use
    SectionDeriver, which discards the segments as "reversing").
    """
    if isinstance(sample_rate, bool) or not isinstance(sample_rate, (int, float, np.floating, np.integer)):
        raise ValueError(f"sample_rate must be a number in Hz, got {sample_rate!r}")
    a = np.asarray(acceleration, dtype=float)
    p = np.asarray(position, dtype=float)
    if a.ndim not in (1, 2) or a.shape[0] == 0:
        raise ValueError(f"acceleration must have shape (n,) or (n, C) with n >= 1, got {a.shape}")
    if p.ndim != 1 or p.shape[0] != a.shape[0]:
        raise ValueError(f"position must have one value per sample: {a.shape[0]} samples but position has shape {p.shape}")
    if valid is None and not np.all(np.isfinite(a)):
        bad = int(np.nonzero(~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1))[0][0])
        raise ValueError(f"acceleration is not finite (NaN or inf) at sample {bad}")
    cfg = config if config is not None else DerivationConfig()
    fin = np.isfinite(p)
    if np.any(np.isinf(p)):
        raise ValueError(f"position is infinite at sample {int(np.nonzero(np.isinf(p))[0][0])}")
    pf = p[fin]
    if pf.size > 1:
        back = np.maximum.accumulate(pf) - pf
        if np.any(back > cfg.position_jitter_m):
            k = int(np.nonzero(fin)[0][np.argmax(back > cfg.position_jitter_m)])
            raise ValueError(f"position goes backwards by {float(back.max()):.3g} m (at sample {k}), more than "
                             f"position_jitter_m = {cfg.position_jitter_m} m")
    deriver = SectionDeriver(float(sample_rate), cfg, 1 if a.ndim == 1 else a.shape[1])
    out = deriver.feed(a, p, valid=valid, utc_s=utc_s)
    out.extend(deriver.flush())
    return out
