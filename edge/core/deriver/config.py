"""The derivation's parameters: `DerivationConfig` and the sampling-rate rule.

Defaults are the paper's (docs/derivation.md; Carrigan, Fidler & Talbot 2019); users
import it from edge.core.derivation (or edge.derivation), where it is re-exported
(docs/architecture.md "The derivation's parts").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from edge.core.bands import EXTENSIONS, nominal_wavelengths_m
from edge.core.params import ParameterError, SampleRateError, VehicleTrack, min_sample_rate_hz

MODES = ("paper", "inverse")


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
