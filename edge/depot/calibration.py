"""The track from the data: fit k' and c' per stretch of chainage, re-compensate the summaries.

Method (docs/calibration.md): a section's roughness PSD as derived with the configured
receptance H_0 is, at each wavenumber kappa and for kept segments at speeds v_m,

    r_0(kappa) = R(kappa) * (1/M) sum_m |H(kappa v_m)|^2 / |H_0(kappa v_m)|^2       (1)

with R the true roughness PSD and H the true track's transfer (edge.receptance.transfer):
the receptance is a function of frequency f = kappa v, the roughness of wavenumber. With
theta = (ln k'/k'_0, ln c'/c'_0[, ln k_H/k_H0]) the track's unknowns,

    y_p(kappa; theta) = ln r_0,p(kappa) - ln rho_p(kappa; theta),
    rho_p = (1/M_p) sum_m |H_theta(kappa v_m)|^2 / |H_0(kappa v_m)|^2               (2)

is the pass p's estimate of ln R(kappa). Every pass over the same rail (same section, same
sensor) must give the same ln R, so the fit minimises (variable projection: ln R of each
group and line is the mean over its passes, eliminated in closed form)

    e_p(kappa) = y_p(kappa) - mean_{q in group(p)} y_q(kappa),   min_theta sum e^2      (3)

Below P2 |H| -> omega^2 whatever the track, which anchors the scale. With one speed (the
passes' speeds within 15 %), (3) carries no information; the fit then asks the
compensated spectrum to be smooth in ln kappa (a cubic per pass, robust loss against
corrugation peaks): the P2 peak that a wrong k' leaves in it (`method` "p2-peak", wider
uncertainty).

Uncertainty: the Gauss-Newton covariance s^2 (J^T J)^-1 of theta at the optimum, s^2 the
residual variance per degree of freedom, times the correlation length of the residuals
along kappa (Hann-windowed lines are not independent): tau = 1 + 2 sum_{k=1..4} rho_k.

Stretch boundaries: every section is fitted alone; the piecewise-constant theta along
chainage with the least weighted squared deviation plus a penalty per boundary
(optimal partitioning) gives the stretches, which are then fitted with all their passes.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from edge.core.bands import BandGrid, exact_centres_cpm
from edge.core.params import VehicleTrack
from edge.core.receptance import transfer, transfer_magnitude_sq, wheel_transfer_magnitude_sq
from edge.errors import RoughlogError

__all__ = [
    "CALIBRATION_SCHEMA_VERSION",
    "CalibrationError",
    "FitConfig",
    "Observation",
    "TrackFit",
    "calibrate",
    "calibrate_record",
    "calibrate_records",
    "fit_route",
    "fit_track",
    "observations_from_records",
    "p2_frequency_hz",
    "read_calibration",
    "recompensation_ratio",
    "remove_wheel",
    "stretch_record",
    "track_from_mapping",
    "wheel_spectra",
]

CALIBRATION_SCHEMA_VERSION = 1
_FIT_NAMES = ("foundation_stiffness_n_per_m2", "foundation_damping_ns_per_m2", "contact_stiffness_n_per_m")
_TABLE_F = np.geomspace(0.2, 20000.0, 6000)   # Hz: the grid ln|H|^2 is interpolated on
_LOG_TABLE_F = np.log(_TABLE_F)


class CalibrationError(RoughlogError, ValueError):
    """Input that cannot be calibrated; the message names what is wrong."""


@dataclass(frozen=True)
class FitConfig:
    """What the fit uses.

    kappa_min_cpm, kappa_max_cpm: wavenumbers used [cycle/m] (default: the edges of the
        1 m and 20 mm bands).
    fit_contact: also fit the contact stiffness k_H (needs content near P1, above ~1 kHz).
    one_speed_ratio: passes whose speeds span less than this ratio (max / min) count as one
        speed: the P2-peak fit.
    min_passes: a group (section and sensor) needs this many passes to enter the
        multi-speed fit.
    penalty: cost of one stretch boundary in the optimal partitioning, in units of
        chi^2 of the per-section parameter estimates.
    max_sigma_db: a re-compensated band whose level uncertainty (propagated from the
        parameter covariance) exceeds it is not published.
    min_stretch_m: a stretch found shorter than this (about two sections) is not fitted
        on its own: at either end of the route it joins its neighbour, between two
        stretches it is a transition (method "transition": a section holding two tracks,
        not calibrated).
    axle_spacing_m: > 0: the model's H_theta is the rail's coupled transfer with the
        bogie's other wheel that far (edge.core.receptance.transfer_magnitude_sq); 0: the
        single wheel.
    """

    kappa_min_cpm: float = 1.0 / 1.122
    kappa_max_cpm: float = 1.0 / 0.0178
    fit_contact: bool = False
    one_speed_ratio: float = 1.15
    min_passes: int = 2
    penalty: float = 25.0
    max_sigma_db: float = 1.0
    axle_spacing_m: float = 0.0
    min_stretch_m: float = 50.0


@dataclass(frozen=True, eq=False)
class Observation:
    """One section record's calibration payload (docs/summary.schema.json, `calibration`).

    key: the group of passes over the same rail seen by the same sensor
        (section, vehicle_id, sensor_id, channel).
    kappa_cpm, psd: the valid lines of the section's roughness PSD [cycle/m, m^2/(cycle/m)].
    speeds_mps: the kept segments' average speeds.
    track: the parameters of the H the PSD was compensated with.
    """

    key: tuple
    section: int
    chainage_start_m: float
    chainage_end_m: float
    run_id: str | None
    kappa_cpm: np.ndarray
    psd: np.ndarray
    speeds_mps: np.ndarray
    track: VehicleTrack
    line0: int
    dkappa_cpm: float
    axle_spacing_m: float = 0.0


def track_from_mapping(values: dict) -> VehicleTrack:
    """A VehicleTrack from a record's `track` object (unknown keys refused)."""
    try:
        return VehicleTrack.from_mapping(dict(values), "track")
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"bad track parameters: {exc}") from None


def observations_from_records(records: Iterable[dict]) -> tuple[list[Observation], int]:
    """The records that carry a calibration payload, as Observations; also the number without.

    A record without `calibration` (schema_version 1) is counted, not an error; a payload
    that is malformed raises CalibrationError naming the record.
    """
    out: list[Observation] = []
    skipped = 0
    for n, rec in enumerate(records):
        cal = rec.get("calibration")
        if not isinstance(cal, dict):
            skipped += 1
            continue
        where = f"record {n} (section {rec.get('section')}, run {rec.get('run_id')})"
        try:
            vals = np.array([np.nan if v is None else float(v) for v in cal["roughness_m2_per_cpm"]])
            line0 = int(cal["line0"])
            dk = float(cal["dkappa_cpm"])
            speeds = np.array([float(v) for v in cal["segment_speeds_mps"]])
            track = track_from_mapping(cal["track"])
            spacing = float(cal.get("axle_spacing_m") or 0.0)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: malformed calibration payload ({exc})") from None
        if not (dk > 0 and line0 >= 0) or np.any(~np.isfinite(speeds)) or np.any(speeds <= 0):
            raise CalibrationError(f"{where}: calibration payload needs dkappa_cpm > 0, line0 >= 0 "
                                   "and finite positive speeds")
        if speeds.size == 0 or vals.size == 0:
            skipped += 1
            continue
        kappa = (line0 + np.arange(vals.size)) * dk
        key = (int(rec["section"]), rec.get("vehicle_id"), rec.get("sensor_id"), rec.get("channel"))
        out.append(Observation(key=key, section=int(rec["section"]),
                               chainage_start_m=float(rec["chainage_start_m"]),
                               chainage_end_m=float(rec["chainage_end_m"]), run_id=rec.get("run_id"),
                               kappa_cpm=kappa, psd=vals, speeds_mps=speeds, track=track,
                               line0=line0, dkappa_cpm=dk, axle_spacing_m=spacing))
    return out, skipped


@lru_cache(maxsize=256)
def _log_h2_table(track: VehicleTrack, axle_spacing_m: float = 0.0) -> np.ndarray:
    """ln |H(2 pi f)|^2 on _TABLE_F (edge.receptance.transfer_magnitude_sq, the rail's coupled
    transfer for axle_spacing_m > 0); read-only."""
    t = np.log(np.maximum(transfer_magnitude_sq(_TABLE_F, track, axle_spacing_m), 1e-300))
    t.flags.writeable = False
    return t


SPEED_CLASS_REL = 0.01


def _speed_classes(speeds_mps, rel: float = SPEED_CLASS_REL) -> tuple[np.ndarray, np.ndarray]:
    """Speeds merged in classes of `rel` in ln v (1 %: a steady pass has one or two), each
    at its mean speed, with their weights (sum 1). The mean of |H(kappa v)|^2 over a class
    differs from |H| at its mean speed in second order only: (rel x d ln|H|^2/d ln f)^2 / 24,
    below 0.1 % for a slope of 10 (a P2 peak of zeta 0.1)."""
    v = np.asarray(speeds_mps, dtype=float)
    q = np.round(np.log(v) / rel)
    keys, inv = np.unique(q, return_inverse=True)
    w = np.bincount(inv).astype(float)
    vals = np.bincount(inv, weights=v) / w
    del keys
    return vals, w / w.sum()


def recompensation_ratio(kappa_cpm, speeds_mps, used: VehicleTrack, new: VehicleTrack,
                         used_spacing_m: float = 0.0, new_spacing_m: float = 0.0, wheel: bool = False) -> np.ndarray:
    """rho(kappa) = (1/M) sum_m |H_new(kappa v_m)|^2 / |H_used(kappa v_m)|^2, eq. (2).

    A PSD compensated with H_used divided by rho is the PSD compensated with H_new
    (exact at constant speed within each segment). Dimensionless, per line. The spacings:
    the coupled transfers (transfer_magnitude_sq); wheel: H_new is the wheel's own
    |T00|^2 (wheel_transfer_magnitude_sq), for the wheel's harmonics.
    """
    k = np.asarray(kappa_cpm, dtype=float)
    v = np.asarray(speeds_mps, dtype=float)
    f = v[:, None] * k[None, :]
    num = wheel_transfer_magnitude_sq(f, new, new_spacing_m) if wheel else transfer_magnitude_sq(f, new, new_spacing_m)
    ratio = num / transfer_magnitude_sq(f, used, used_spacing_m)
    return ratio.mean(axis=0)


_SUB = 8                                          # sub-lines per line of the leakage kernel
_KERNEL_D = np.arange(-6 * _SUB, 6 * _SUB + 1) / _SUB


def _hann_kernel(d_lines: np.ndarray) -> np.ndarray:
    """|W(u)|^2 of a Hann window of the segment length, u in lines (1 / l_s) from the line.

    W(u) = sinc(u) / (1 - u^2) (up to a constant), sinc(u) = sin(pi u) / (pi u); the limit
    at u = +-1 is 1/2.
    """
    u = np.asarray(d_lines, dtype=float)
    near = np.abs(np.abs(u) - 1.0) < 1e-9
    den = np.where(near, 1.0, 1.0 - u * u)
    w = np.where(near, 0.5, np.sinc(u) / den)
    return w * w


_KERNEL = _hann_kernel(_KERNEL_D)


def leaky_recompensation_ratio(kappa_cpm, roughness_est, speeds_mps, used: VehicleTrack, new: VehicleTrack,
                               dkappa_cpm: float, used_spacing_m: float = 0.0,
                               new_spacing_m: float = 0.0) -> np.ndarray:
    """rho_eff(kappa_j): eq. (2) seen through the segment window's leakage.

    A line of a windowed periodogram is the spectrum around it weighted by the Hann
    window's |W|^2 (main lobe +-2 lines). The signal the window saw, compensated with
    H_used, is R(kappa) rho(kappa), so its line j holds sum_u K(u) R rho / sum_u K(u),
    while the same data compensated with H_new would hold sum_u K(u) R / sum_u K(u):

        rho_eff(j) = sum_u K(u) R(kappa_j + u dk) rho(kappa_j + u dk) / sum_u K(u) R(kappa_j + u dk)

    over u = -6 .. 6 lines in steps of 1/8, R interpolated log-linearly from the estimate
    (held at the ends). Where rho changes by tens of dB within a few lines (a P2 of the
    true track far from the configured one) this differs from rho(kappa_j) by dB.
    """
    k = np.asarray(kappa_cpm, dtype=float)
    ks, rho = _rho_on_kernel(k, speeds_mps, used, new, dkappa_cpm, used_spacing_m, new_spacing_m)
    return _leaky_weighting(k, ks, rho, roughness_est)


def _rho_on_kernel(k: np.ndarray, speeds_mps, used: VehicleTrack, new: VehicleTrack, dkappa_cpm: float,
                   used_spacing_m: float, new_spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(kappa_j + u dk, rho there): eq. (2) on the leakage kernel's sub-lines (lines, 97)."""
    ks = np.maximum(k[:, None] + _KERNEL_D[None, :] * dkappa_cpm, 1e-6)
    v, wv = _speed_classes(speeds_mps)
    lf = np.log(v[:, None] * ks.ravel()[None, :])
    lh = np.interp(lf, _LOG_TABLE_F, _log_h2_table(new, new_spacing_m)) \
        - np.interp(lf, _LOG_TABLE_F, _log_h2_table(used, used_spacing_m))
    return ks, (wv[:, None] * np.exp(lh)).sum(axis=0).reshape(ks.shape)


def _leaky_weighting(k: np.ndarray, ks: np.ndarray, rho: np.ndarray, roughness_est) -> np.ndarray:
    """sum_u K R rho / sum_u K R on the sub-lines, R interpolated log-linearly (held at the ends)."""
    r = np.asarray(roughness_est, dtype=float)
    rs = np.exp(np.interp(ks, k, np.log(np.maximum(r, 1e-300))))
    wr = _KERNEL[None, :] * rs
    return (wr * rho).sum(axis=1) / wr.sum(axis=1)


def recompensated_psd(kappa_cpm, psd, speeds_mps, used: VehicleTrack, new: VehicleTrack, dkappa_cpm: float,
                      iterations: int = 3, used_spacing_m: float = 0.0, new_spacing_m: float = 0.0) -> np.ndarray:
    """The PSD compensated with H_used turned into the PSD compensated with H_new.

    R_0 = psd / rho (eq. 2), then R_{n+1} = psd / rho_eff(R_n) (leakage_aware; three
    iterations). Only finite lines are used; NaN lines stay NaN.
    """
    p = np.asarray(psd, dtype=float)
    k = np.asarray(kappa_cpm, dtype=float)
    out = np.full(p.shape, np.nan)
    ok = np.isfinite(p) & (p > 0)
    if not ok.any():
        return out
    ko = k[ok]
    # rho on the sub-lines does not depend on the estimate: once, then only the weights
    ks, rho = _rho_on_kernel(ko, speeds_mps, used, new, dkappa_cpm, used_spacing_m, new_spacing_m)
    r = p[ok] / rho[:, _KERNEL_D.size // 2]
    for _ in range(iterations):
        r = p[ok] / _leaky_weighting(ko, ks, rho, r)
    out[ok] = r
    return out


MIN_P2_PROMINENCE = 2.0


def p2_prominence(track: VehicleTrack, f_lo_hz: float = 2.0, f_hi_hz: float = 1000.0) -> float:
    """max |Q(f)| / |Q(f_lo)|, Q = H / (-omega^2) the wheel's dynamic amplification
    (docs/derivation.md; Q -> 1 at low frequency): how far the P2 peak stands out
    (Table 2's ballast 6.4, slab k' 300 MN/m^2 13.9, the street's k' 40 with 4 c' 1.5)."""
    f = np.geomspace(f_lo_hz, f_hi_hz, 1400)
    q = np.abs(transfer(2 * np.pi * f, track)) / (2 * np.pi * f) ** 2
    return float(q.max() / q[0])


def p2_frequency_hz(track: VehicleTrack, f_lo_hz: float = 5.0, f_hi_hz: float = 1000.0) -> float:
    """The P2 resonance: the frequency of the peak of |Q| = |H| / omega^2 [Hz].

    Q(omega) = 1 / (1 - m_w omega^2 (H_r + 1/k_H)) is the wheel's dynamic amplification
    (docs/derivation.md, pre-whitening); its peak is the wheel mass bouncing on the track.
    Golden-section refinement of the peak on a 1 % grid.
    """
    f = np.geomspace(f_lo_hz, f_hi_hz, 700)
    q = np.abs(transfer(2 * np.pi * f, track)) / (2 * np.pi * f) ** 2
    i = int(np.argmax(q))
    a, b = f[max(i - 1, 0)], f[min(i + 1, f.size - 1)]

    def neg(x: float) -> float:
        return -float(np.abs(transfer(np.array([2 * np.pi * x]), track))[0] / (2 * np.pi * x) ** 2)

    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    for _ in range(40):
        if neg(c) < neg(d):
            b = d
        else:
            a = c
        c, d = b - g * (b - a), a + g * (b - a)
    return float((a + b) / 2)


@dataclass(frozen=True)
class TrackFit:
    """The fitted track of one stretch.

    track: the prior with k', c' (and k_H) replaced by the fitted values.
    names: the fitted parameters; sigma_ln: their standard uncertainty in ln (relative);
    cov_ln: covariance of the ln parameters.
    method: "multi-speed", "p2-peak" or "none" (nothing to fit: the prior is kept).
    p2_hz, p2_sigma_hz: the fitted P2 frequency and its uncertainty.
    rms_residual_db: RMS of the residuals e (eq. 3) in dB; chi2_per_dof: their variance
        over that expected from averaging `segments` periodograms (1 = as good as the
        data allow).
    """

    track: VehicleTrack
    names: tuple
    sigma_ln: tuple
    cov_ln: tuple
    method: str
    p2_hz: float
    p2_sigma_hz: float
    n_observations: int
    n_passes: int
    n_groups: int
    speed_min_mps: float | None
    speed_max_mps: float | None
    rms_residual_db: float | None
    chi2_per_dof: float | None
    flags: tuple = ()
    axle_spacing_m: float = 0.0

    def sigma_rel(self, name: str) -> float:
        return self.sigma_ln[self.names.index(name)] if name in self.names else 0.0


class _Problem:
    """The flattened fit problem over a set of observations (eqs. 2-3)."""

    def __init__(self, obs: Sequence[Observation], prior: VehicleTrack, names: tuple, cfg: FitConfig,
                 mode: str):
        self.prior, self.names, self.mode = prior, names, mode
        self.spacing = float(cfg.axle_spacing_m)
        self.theta0 = np.log([getattr(prior, n) for n in names])
        rows_y, rows_line, rows_obs = [], [], []
        ent_logf, ent_row, ent_w = [], [], []
        lh_used_cache: dict[tuple, np.ndarray] = {}
        lh_used_parts = []
        self.segments = []
        row = 0
        lines_of_key: dict[tuple, int] = {}
        for o_i, o in enumerate(obs):
            sel = (o.kappa_cpm >= cfg.kappa_min_cpm) & (o.kappa_cpm <= cfg.kappa_max_cpm) \
                & np.isfinite(o.psd) & (o.psd > 0)
            if not sel.any():
                continue
            k = o.kappa_cpm[sel]
            n_l = k.size
            base = lines_of_key.setdefault(o.key, len(lines_of_key))
            rows_y.append(np.log(o.psd[sel]))
            # group-line id: the same key and line index -> the same unknown ln R
            rows_line.append(base * 100000 + (o.line0 + np.flatnonzero(sel)))
            rows_obs.append(np.full(n_l, o_i))
            vc, wc = _speed_classes(o.speeds_mps)
            lf = np.log(vc[:, None] * k[None, :])                       # (classes, lines)
            ent_logf.append(lf.ravel())
            ent_row.append(np.tile(np.arange(row, row + n_l), vc.size))
            ent_w.append(np.repeat(wc, n_l))
            used_key = (o.track, o.axle_spacing_m)
            if used_key not in lh_used_cache:
                lh_used_cache[used_key] = _log_h2_table(*used_key)
            lh_used_parts.append(np.interp(lf.ravel(), _LOG_TABLE_F, lh_used_cache[used_key]))
            self.segments.append(o.speeds_mps.size)
            row += n_l
        if row == 0:
            raise CalibrationError("no valid lines in the wavenumber range to fit")
        self.y = np.concatenate(rows_y)
        self.obs_of_row = np.concatenate(rows_obs)
        gl = np.concatenate(rows_line)
        _, self.gl_idx = np.unique(gl, return_inverse=True)
        self.n_gl = int(self.gl_idx.max()) + 1
        self.gl_count = np.bincount(self.gl_idx, minlength=self.n_gl).astype(float)
        self.logf = np.concatenate(ent_logf)
        self.ent_row = np.concatenate(ent_row)
        self.ent_w = np.concatenate(ent_w)
        self.lh_used = np.concatenate(lh_used_parts)
        self.n_rows = row
        self.k_log = np.log(np.concatenate([o.kappa_cpm[(o.kappa_cpm >= cfg.kappa_min_cpm)
                                                        & (o.kappa_cpm <= cfg.kappa_max_cpm)
                                                        & np.isfinite(o.psd) & (o.psd > 0)] for o in obs]))
        if mode == "p2-peak":
            # per observation, the projection onto a cubic in ln kappa (the smooth roughness)
            self._proj = []
            for o_i in np.unique(self.obs_of_row):
                idx = np.flatnonzero(self.obs_of_row == o_i)
                x = self.k_log[idx]
                x = (x - x.mean()) / max(x.std(), 1e-9)
                a = np.vander(x, 4)
                q, _ = np.linalg.qr(a)
                self._proj.append((idx, q))

    def track_of(self, theta: np.ndarray) -> VehicleTrack:
        return replace(self.prior, **{n: float(math.exp(t)) for n, t in zip(self.names, theta)})

    def y_of(self, theta: np.ndarray) -> np.ndarray:
        """Eq. (2) per row: ln r_0 - ln rho(theta)."""
        lh = np.interp(self.logf, _LOG_TABLE_F, _log_h2_table(self.track_of(theta), self.spacing))
        rho = np.bincount(self.ent_row, weights=self.ent_w * np.exp(lh - self.lh_used), minlength=self.n_rows)
        return self.y - np.log(rho)

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        y = self.y_of(theta)
        if self.mode == "multi-speed":
            mean = np.bincount(self.gl_idx, weights=y, minlength=self.n_gl) / self.gl_count
            return y - mean[self.gl_idx]
        e = np.empty_like(y)
        for idx, q in self._proj:
            yi = y[idx]
            e[idx] = yi - q @ (q.T @ yi)
        return e

    @property
    def dof(self) -> int:
        if self.mode == "multi-speed":
            return int(self.n_rows - self.n_gl - len(self.names))
        return int(self.n_rows - 4 * len(self._proj) - len(self.names))

    def correlation_factor(self, e: np.ndarray) -> float:
        """tau = 1 + 2 sum_{k=1..4} rho_k of the residuals along kappa within each observation."""
        same = self.obs_of_row[1:] == self.obs_of_row[:-1]
        var = float(np.mean(e * e))
        if var <= 0:
            return 1.0
        tau = 1.0
        for k in range(1, 5):
            ok = self.obs_of_row[k:] == self.obs_of_row[:-k]
            if ok.sum() < 10:
                break
            rho = float(np.mean(e[k:][ok] * e[:-k][ok]) / var)
            tau += 2 * max(rho, 0.0)
        del same
        return tau


def _speed_span(obs: Sequence[Observation]) -> tuple[float, float]:
    v = np.concatenate([o.speeds_mps for o in obs])
    return float(v.min()), float(v.max())


def fit_track(obs: Sequence[Observation], prior: VehicleTrack | None = None,
              config: FitConfig = FitConfig(), check_peak: bool = True) -> TrackFit:
    """Fit k', c' (and k_H with config.fit_contact) to passes over one stretch of track.

    Parameters
    ----------
    obs : the stretch's observations (any number of passes, sections and sensors).
    prior : the starting point and the parameters not fitted (EI, m, m_w, k_H); default
        the track the first observation was compensated with.
    config : FitConfig.
    check_peak : a P2-peak fit whose fitted |Q| peak stands less than MIN_P2_PROMINENCE
        over its low-frequency value (p2_prominence) is flagged "no-peak" and its
        uncertainty made 10 in ln (nothing to find; not calibrated).

    Returns
    -------
    TrackFit. Multi-speed (eq. 3) where groups have passes at speeds spanning more than
    config.one_speed_ratio, else the P2-peak (smoothness) fit, flagged "one-speed".
    """
    if not obs:
        raise CalibrationError("no observations to fit")
    prior = prior or obs[0].track
    names = _FIT_NAMES if config.fit_contact else _FIT_NAMES[:2]
    v_lo, v_hi = _speed_span(obs)
    counts: dict[tuple, list[float]] = {}
    for o in obs:
        counts.setdefault(o.key, []).append(float(np.mean(o.speeds_mps)))
    multi = [o for o in obs if len(counts[o.key]) >= config.min_passes
             and max(counts[o.key]) / min(counts[o.key]) >= config.one_speed_ratio]
    flags: list[str] = []
    if multi:
        mode, use = "multi-speed", multi
    else:
        mode, use = "p2-peak", list(obs)
        flags.append("one-speed")
    prob = _Problem(use, prior, names, config, mode)
    loss = "linear" if mode == "multi-speed" else "soft_l1"
    # coarse grid over k' and c' first (the cost has local minima where P2 passes a
    # corrugation line), then Gauss-Newton / trust region from the best
    best = None
    for dk in np.log([0.2, 0.35, 0.6, 1.0, 1.7, 3.0, 5.0]):
        for dc in np.log([0.3, 1.0, 3.0]):
            th = prob.theta0.copy()
            th[0] += dk
            th[1] += dc
            e = prob.residuals(th)
            c = float(np.sum(np.log1p(e * e)) if loss == "soft_l1" else np.sum(e * e))
            if best is None or c < best[0]:
                best = (c, th)
    assert best is not None
    lo = prob.theta0 - np.log(20.0)
    hi = prob.theta0 + np.log(20.0)
    sol = least_squares(prob.residuals, np.clip(best[1], lo + 1e-6, hi - 1e-6), bounds=(lo, hi),
                        loss=loss, f_scale=1.0, x_scale=1.0, diff_step=1e-4, xtol=1e-10, ftol=1e-12)
    theta = sol.x
    e = prob.residuals(theta)
    jac = sol.jac
    dof = max(prob.dof, 1)
    s2 = float(np.sum(e * e)) / dof
    tau = prob.correlation_factor(e)
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2 * tau
    except np.linalg.LinAlgError:
        cov = np.full((len(names), len(names)), np.inf)
        flags.append("singular")
    if mode == "p2-peak":
        # the smooth-roughness assumption is itself uncertain: at least 15 % on each parameter
        cov = cov + np.diag(np.full(len(names), 0.15 ** 2))
        # and it needs a peak to find: where the fitted |Q| = |H| / omega^2 rises less than
        # twice its low-frequency value (a heavily damped track, the street's zeta ~ 3:
        # 1.5), one speed does not tell k' (docs/calibration.md): not calibrated
        if check_peak and p2_prominence(prob.track_of(theta)) < MIN_P2_PROMINENCE:
            cov = cov + np.diag(np.full(len(names), 10.0 ** 2))
            flags.append("no-peak")
    if np.any(np.isclose(theta, lo, atol=1e-3)) or np.any(np.isclose(theta, hi, atol=1e-3)):
        flags.append("at-bound")
    track = prob.track_of(theta)
    p2 = p2_frequency_hz(track)
    grad = np.zeros(len(names))
    for i in range(len(names)):
        h = 0.01
        th = theta.copy()
        th[i] += h
        grad[i] = (p2_frequency_hz(prob.track_of(th)) - p2) / h
    p2_sigma = float(math.sqrt(max(float(grad @ cov @ grad), 0.0))) if np.all(np.isfinite(cov)) else math.inf
    mean_segments = float(np.mean(prob.segments))
    expected = (1.0 / mean_segments)  # var of ln of a mean of M periodograms ~ psi'(M) ~ 1/M
    passes = {(o.run_id, o.key[1:]) for o in use}
    return TrackFit(
        track=track, names=names,
        sigma_ln=tuple(float(math.sqrt(max(cov[i, i], 0.0))) for i in range(len(names))),
        cov_ln=tuple(tuple(float(x) for x in row) for row in cov), method=mode, p2_hz=p2,
        p2_sigma_hz=p2_sigma, n_observations=len(use), n_passes=len(passes),
        n_groups=len({o.key for o in use}), speed_min_mps=v_lo, speed_max_mps=v_hi,
        rms_residual_db=float(10 / math.log(10) * math.sqrt(np.mean(e * e))),
        chi2_per_dof=float(s2 / expected), flags=tuple(flags), axle_spacing_m=float(config.axle_spacing_m))


def _partition(theta: np.ndarray, w: np.ndarray, penalty: float) -> list[tuple[int, int]]:
    """Optimal partitioning of a sequence of estimates into constant stretches.

    Cost of a stretch [a, b): sum_i sum_j w_ij (theta_ij - mean_w)^2 (weighted chi^2 about
    its weighted mean); total = sum of costs + penalty x (number of stretches - 1).
    Exact minimum by dynamic programming, O(n^2). Returns [(a, b), ...].
    """
    n = theta.shape[0]
    cw = np.vstack([np.zeros(theta.shape[1]), np.cumsum(w, axis=0)])
    cwx = np.vstack([np.zeros(theta.shape[1]), np.cumsum(w * theta, axis=0)])
    cwx2 = np.vstack([np.zeros(theta.shape[1]), np.cumsum(w * theta * theta, axis=0)])

    def cost(a: int, b: int) -> float:
        sw = cw[b] - cw[a]
        sx = cwx[b] - cwx[a]
        sx2 = cwx2[b] - cwx2[a]
        return float(np.sum(sx2 - np.where(sw > 0, sx * sx / np.where(sw > 0, sw, 1), 0)))

    best = np.full(n + 1, np.inf)
    best[0] = -penalty
    last = np.zeros(n + 1, dtype=int)
    for b in range(1, n + 1):
        for a in range(b):
            c = best[a] + penalty + cost(a, b)
            if c < best[b]:
                best[b], last[b] = c, a
    out = []
    b = n
    while b > 0:
        out.append((int(last[b]), b))
        b = int(last[b])
    return out[::-1]


@dataclass(frozen=True)
class Stretch:
    """A stretch of chainage with its fit."""

    chainage_start_m: float
    chainage_end_m: float
    sections: tuple
    fit: TrackFit
    section_fits: dict = field(default_factory=dict)


def fit_route(obs: Sequence[Observation], prior: VehicleTrack | None = None,
              config: FitConfig = FitConfig()) -> list[Stretch]:
    """Stretches of constant track from the data, each fitted with all its passes.

    Each section is fitted alone (fit_track); the sequence of per-section ln k', ln c'
    with weights 1/sigma^2 is partitioned (optimal partitioning, config.penalty per
    boundary); sections whose own fit failed join the stretch they lie in. Each stretch is
    then fitted with the observations of all its sections.
    """
    if not obs:
        raise CalibrationError("no observations to fit")
    by_section: dict[int, list[Observation]] = {}
    for o in obs:
        by_section.setdefault(o.section, []).append(o)
    secs = sorted(by_section)
    est, wts, fits = [], [], {}
    for s in secs:
        try:
            # the change points from the estimates as fitted: "no-peak" is a stretch's verdict
            f = fit_track(by_section[s], prior, config, check_peak=False)
        except CalibrationError:
            continue
        fits[s] = f
        sig = np.maximum(np.array(f.sigma_ln[:2]), 0.02)
        if "at-bound" in f.flags:
            sig = sig * 10
        est.append(np.log([f.track.foundation_stiffness_n_per_m2, f.track.foundation_damping_ns_per_m2]))
        wts.append(1.0 / sig ** 2)
    fitted_secs = [s for s in secs if s in fits]
    if not fitted_secs:
        raise CalibrationError("no section could be fitted")
    parts = _partition(np.array(est), np.array(wts), config.penalty)
    span_of = {s: (min(o.chainage_start_m for o in by_section[s]), max(o.chainage_end_m for o in by_section[s]))
               for s in secs}

    def members_of(n_part: int, a: int, b: int, n_parts: int) -> list[int]:
        lo_s = fitted_secs[a] if n_part > 0 else secs[0]
        hi_s = fitted_secs[b] if b < len(fitted_secs) else secs[-1] + 1
        return [s for s in secs if lo_s <= s < hi_s]

    def length(members: list[int]) -> float:
        return max(span_of[s][1] for s in members) - min(span_of[s][0] for s in members)

    # a short stretch at an end of the route joins its neighbour
    while len(parts) > 1 and length(members_of(0, *parts[0], len(parts))) < config.min_stretch_m:
        parts[:2] = [(parts[0][0], parts[1][1])]
    while len(parts) > 1 and length(members_of(len(parts) - 1, *parts[-1], len(parts))) < config.min_stretch_m:
        parts[-2:] = [(parts[-2][0], parts[-1][1])]
    stretches = []
    for n_part, (a, b) in enumerate(parts):
        members = members_of(n_part, a, b, len(parts))
        o_all = [o for s in members for o in by_section[s]]
        if length(members) < config.min_stretch_m and 0 < n_part < len(parts) - 1:
            f = _transition_fit(o_all, prior or o_all[0].track, config)
        else:
            f = fit_track(o_all, prior, config)
        stretches.append(Stretch(chainage_start_m=min(o.chainage_start_m for o in o_all),
                                 chainage_end_m=max(o.chainage_end_m for o in o_all),
                                 sections=tuple(members), fit=f,
                                 section_fits={s: fits[s] for s in members if s in fits}))
    return stretches


def _transition_fit(obs: Sequence[Observation], prior: VehicleTrack, config: FitConfig) -> TrackFit:
    """A transition: a stretch too short to be a track of its own between two others (a
    section that holds the end of one track and the start of the next). Not fitted: the
    prior is kept, method "transition", and calibrate_record publishes no level there."""
    names = _FIT_NAMES if config.fit_contact else _FIT_NAMES[:2]
    v_lo, v_hi = _speed_span(obs)
    return TrackFit(track=prior, names=names, sigma_ln=tuple(math.inf for _ in names),
                    cov_ln=tuple(tuple(0.0 for _ in names) for _ in names), method="transition",
                    p2_hz=p2_frequency_hz(prior), p2_sigma_hz=math.inf, n_observations=len(obs),
                    n_passes=len({(o.run_id, o.key[1:]) for o in obs}), n_groups=len({o.key for o in obs}),
                    speed_min_mps=v_lo, speed_max_mps=v_hi, rms_residual_db=None, chi2_per_dof=None,
                    flags=("transition",), axle_spacing_m=float(config.axle_spacing_m))


def _track_dict(track: VehicleTrack) -> dict:
    return {f.name: float(getattr(track, f.name)) for f in fields(track)}


def stretch_record(stretch: Stretch, stretch_id: str, chainage_ref: str | None = None) -> dict:
    """The JSON Lines record of one stretch (docs/calibration.schema.json, kind "stretch")."""
    f = stretch.fit
    sig = {n: f.sigma_ln[i] for i, n in enumerate(f.names) if math.isfinite(f.sigma_ln[i])}
    return {
        "schema_version": CALIBRATION_SCHEMA_VERSION, "kind": "stretch", "stretch_id": stretch_id,
        "chainage_ref": chainage_ref,
        "chainage_start_m": stretch.chainage_start_m, "chainage_end_m": stretch.chainage_end_m,
        "sections": [int(s) for s in stretch.sections],
        "method": f.method, "track": _track_dict(f.track), "fitted": list(f.names),
        "axle_spacing_m": f.axle_spacing_m,
        "sigma_rel": sig,
        "cov_ln": [list(r) for r in f.cov_ln],
        "p2_hz": f.p2_hz, "p2_sigma_hz": f.p2_sigma_hz if math.isfinite(f.p2_sigma_hz) else None,
        "n_observations": f.n_observations, "n_passes": f.n_passes, "n_groups": f.n_groups,
        "speed_min_mps": f.speed_min_mps, "speed_max_mps": f.speed_max_mps,
        "rms_residual_db": f.rms_residual_db, "chi2_per_dof": f.chi2_per_dof,
        "flags": list(f.flags),
        "section_p2_hz": {str(s): sf.p2_hz for s, sf in stretch.section_fits.items()},
        "section_k_n_per_m2": {str(s): sf.track.foundation_stiffness_n_per_m2
                               for s, sf in stretch.section_fits.items()},
    }


def read_calibration(path) -> list[dict]:
    """Read a calibration JSON Lines file (as written by `roughlog calibrate`)."""
    import json

    out = []
    try:
        with open(path, encoding="utf-8") as fh:
            for n, line in enumerate(fh, start=1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise CalibrationError(f"{path}: line {n}: not JSON ({exc.msg})") from None
                if not isinstance(rec, dict) or rec.get("kind") not in ("stretch", "wheel"):
                    raise CalibrationError(f"{path}: line {n}: not a calibration record (kind 'stretch' or 'wheel')")
                if rec["kind"] == "stretch":
                    for key in ("chainage_start_m", "chainage_end_m", "track", "cov_ln", "fitted"):
                        if key not in rec:
                            raise CalibrationError(f"{path}: line {n}: stretch record without {key!r}")
                out.append(rec)
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return out


def calibrate_record(rec: dict, stretch: dict, max_sigma_db: float = 1.0) -> dict:
    """A summary record's band levels re-compensated with a stretch's fitted track.

    The correction per band is 10 lg(ms_new / ms_used), the band mean squares of the
    payload's PSD divided by rho (eq. 2) over those of the PSD as derived, added to the
    record's levels (so the derivation's noise subtraction and SNR validity are kept).
    Its uncertainty sigma_L = sqrt(g^T C g) (g = d correction / d ln theta by finite
    differences, C = the stretch's cov_ln), and, where a parameter's sigma exceeds 5 %
    (a one-speed fit), at least the largest change of the correction over +-1 sigma of it
    (the linearisation does not hold that far); a band with sigma_L > max_sigma_db is null
    and listed in `calibration_unsure_bands_m`. A record without payload is returned
    with `track_calibrated` null and its levels unchanged (flag "uncalibrated").
    """
    out = dict(rec)
    cal = rec.get("calibration")
    out.pop("calibration", None)
    out["levels_uncalibrated_db"] = rec["levels_db"]
    if not isinstance(cal, dict):
        out["track_calibrated"] = None
        out["quality"] = list(rec.get("quality", [])) + ["uncalibrated"]
        return out
    obs, _ = observations_from_records([rec])
    if not obs:
        out["track_calibrated"] = None
        out["quality"] = list(rec.get("quality", [])) + ["uncalibrated"]
        return out
    o = obs[0]
    if stretch.get("method") == "transition":
        # a section holding two tracks: no one track re-compensates it (docs/calibration.md)
        bands_t = [float(b) for b, v in zip(rec["bands_m"], rec["levels_db"]) if v is not None]
        out["levels_uncalibrated_db"] = rec["levels_db"]
        out["levels_db"] = [None] * len(rec["levels_db"])
        out["exceedance_db"] = [None] * len(rec["levels_db"])
        out["calibration_sigma_db"] = [None] * len(rec["levels_db"])
        out["calibration_unsure_bands_m"] = bands_t
        out["quality"] = list(rec.get("quality", [])) + ["transition"]
        out["track_calibrated"] = {"stretch_id": stretch.get("stretch_id"), "method": "transition",
                                   **{k: float(v) for k, v in stretch["track"].items()}}
        return out
    new = track_from_mapping(stretch["track"])
    new_spacing = float(stretch.get("axle_spacing_m") or 0.0)
    names = list(stretch["fitted"])
    cov = np.array(stretch["cov_ln"], dtype=float)
    bands = np.array(rec["bands_m"], dtype=float)
    centres = exact_centres_cpm(bands)
    n_lines = o.line0 + o.psd.size
    grid = BandGrid(n_lines, o.dkappa_cpm, centres)
    full = np.full(n_lines, np.nan)
    full[o.line0:] = o.psd
    kappa = np.arange(n_lines) * o.dkappa_cpm
    ms_used = grid.mean_squares(full)

    def correction(track: VehicleTrack) -> np.ndarray:
        r = recompensated_psd(kappa, full, o.speeds_mps, o.track, track, o.dkappa_cpm,
                              used_spacing_m=o.axle_spacing_m, new_spacing_m=new_spacing)
        return 10 * np.log10(grid.mean_squares(r) / ms_used)

    corr = correction(new)
    g = np.zeros((len(names), bands.size))
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0)) if cov.size else np.zeros(0)
    wide = np.zeros(bands.size)
    for i, n in enumerate(names):
        g[i] = (correction(replace(new, **{n: getattr(new, n) * math.exp(0.01)})) - corr) / 0.01
        if i < sd.size and sd[i] > 0.05:
            # a wide uncertainty (one speed): the correction is not linear over +-1 sigma;
            # its largest change there, parameter by parameter, bounds sigma_L from below
            for sgn in (1.0, -1.0):
                d = correction(replace(new, **{n: getattr(new, n) * math.exp(sgn * sd[i])})) - corr
                wide = np.maximum(wide, np.abs(d))
    sigma = np.maximum(np.sqrt(np.maximum(np.einsum("ib,ij,jb->b", g, cov, g), 0.0)), wide)
    levels = np.array([np.nan if v is None else v for v in rec["levels_db"]], dtype=float)
    new_levels = levels + corr
    unsure = np.isfinite(new_levels) & ~(sigma <= max_sigma_db)
    new_levels[unsure] = np.nan
    limit = np.array([np.nan if v is None else v for v in rec["limit_db"]], dtype=float)

    def nn(a: np.ndarray) -> list[Any]:
        return [None if not math.isfinite(x) else float(x) for x in a]

    out["levels_uncalibrated_db"] = rec["levels_db"]
    out["levels_db"] = nn(new_levels)
    out["exceedance_db"] = nn(new_levels - limit)
    out["calibration_sigma_db"] = nn(np.where(np.isfinite(new_levels), sigma, np.nan))
    out["calibration_unsure_bands_m"] = [float(b) for b in bands[unsure]]
    out["track_calibrated"] = {"stretch_id": stretch.get("stretch_id"), "method": stretch.get("method"),
                               **{k: float(v) for k, v in stretch["track"].items()}}
    if new_spacing:
        out["track_calibrated"]["axle_spacing_m"] = new_spacing
    return out


def stretch_for(rec: dict, stretches: Sequence[dict]) -> dict | None:
    """The stretch record whose chainage span holds the section's middle (same chainage_ref)."""
    try:
        mid = (float(rec["chainage_start_m"]) + float(rec["chainage_end_m"])) / 2
    except (KeyError, TypeError, ValueError):
        return None
    for s in stretches:
        if s.get("kind") == "stretch" and s["chainage_start_m"] <= mid < s["chainage_end_m"] \
                and s.get("chainage_ref") in (None, rec.get("chainage_ref")):
            return s
    return None


def calibrate_records(records: Iterable[dict], stretches: Sequence[dict], max_sigma_db: float = 1.0) -> list[dict]:
    """calibrate_record of every record with the stretch it lies in, then remove_wheel with
    its sensor's wheel record (kind "wheel" among `stretches`) where there is one.

    A record outside every stretch, or without payload, keeps its levels with
    `track_calibrated` null and quality flag "uncalibrated": nothing is dropped.
    """
    wheels = {(w.get("vehicle_id"), w.get("sensor_id"), w.get("channel")): w
              for w in stretches if w.get("kind") == "wheel"}
    return [remove_wheel(r, wheels[_wheel_key(r)]) if _wheel_key(r) in wheels else r
            for r in _calibrate_each(records, stretches, max_sigma_db)]


def _calibrate_each(records: Iterable[dict], stretches: Sequence[dict], max_sigma_db: float) -> list[dict]:
    out = []
    for rec in records:
        s = stretch_for(rec, stretches)
        if s is None:
            r = dict(rec)
            r.pop("calibration", None)
            r["levels_uncalibrated_db"] = rec["levels_db"]
            r["track_calibrated"] = None
            r["quality"] = list(rec.get("quality", [])) + ["uncalibrated"]
            out.append(r)
        else:
            out.append(calibrate_record(rec, s, max_sigma_db=max_sigma_db))
    return out


def calibrate(records: Sequence[dict], prior: VehicleTrack | None = None,
              config: FitConfig = FitConfig()) -> tuple[list[dict], int]:
    """The calibration records of a set of summary records: one "stretch" record per
    stretch found along each chainage reference (fit_route). Returns (records, number of
    summary records without a calibration payload)."""
    out: list[dict] = []
    skipped_total = 0
    for ref in sorted({str(r.get("chainage_ref")) for r in records}):
        obs, skipped = observations_from_records([r for r in records if str(r.get("chainage_ref")) == ref])
        skipped_total += skipped
        if not obs:
            continue
        for n, st in enumerate(fit_route(obs, prior, config)):
            sid = f"{ref}:{n}:{st.chainage_start_m:.0f}-{st.chainage_end_m:.0f}"
            out.append(stretch_record(st, sid, chainage_ref=None if ref == "None" else ref))
    if not out:
        raise CalibrationError("no summary record carries a calibration payload (derive with "
                               "calibration_data = true, schema_version 2)")
    out.extend(wheel_spectra(records, out))
    return out, skipped_total


def _wheel_key(rec: dict) -> tuple:
    return (rec.get("vehicle_id"), rec.get("sensor_id"), rec.get("channel"))


def wheel_spectra(records: Sequence[dict], stretches: Sequence[dict] = (), min_sections: int = 5,
                  min_snr: float = 2.0, max_leak: float = 1.0) -> list[dict]:
    """The wheel's own roughness per sensor from the sections' synchronous averages.

    For each record with a `wheel` payload (edge.core.wheel: harmonic mean squares M_n of
    the section's wheel-synchronous average over a length L, wheel circumference C) and
    its PSD T (both compensated with H_used, re-compensated with the stretch's track where
    a stretch holds it: M_n / rho(n/C), T by recompensated_psd), the rail's leak into the
    average, T_rail(n/C) / L with T_rail = T - W C (the wheel's lines spread over the
    section PSD at density W_n C), is taken off:

        W_n = (M_n - T(n/C) / L) / (1 - C / L)                                          (4)

    or, where the record carries the sums at the half orders n + 1/2 (`between_ms_m2`,
    where the wheel has no line and the sum holds the rail's leak alone), with the leak
    measured beside the harmonic: W_n = (M_n - leak_n) / rho_wheel, leak_n the mean of the
    two neighbours times T0(n/C) / mean(T0((n -+ 1/2)/C)) (the PSD's curvature), in the
    units the record was derived in (docs/calibration.md, eq. W3); then max_leak does not
    apply (the leak is measured, not modelled),
    and W_n is averaged over the passes of each section, then over the sensor's sections
    (independent stretches of rail: the standard error is over them). Band mean squares are the sums of W_n
    over the harmonics in each band; a band is reported only where its mean exceeds
    min_snr standard errors of the mean over sections, at least min_sections sections
    contributed, and the wheel is at least max_leak times the rail's residue T / L in the
    band (`rail_leak_mean_square_m2`; the residue is about the rail's level minus
    10 lg(L_eff / C), 8 dB for 20 m sections, so the default 1 asks the wheel to be
    within about 8 dB of the rail: below, the leak model's error decides); else null: the wheel cannot be told from the rail there.
    Returns one "wheel" record per (vehicle_id, sensor_id, channel).
    """
    groups: dict[tuple, list[dict]] = {}
    for rec in records:
        cal = rec.get("calibration")
        if isinstance(cal, dict) and isinstance(cal.get("wheel"), dict):
            groups.setdefault(_wheel_key(rec), []).append(rec)
    out = []
    for key, recs in sorted(groups.items(), key=lambda kv: tuple(str(k) for k in kv[0])):
        circ = float(recs[0]["calibration"]["wheel"]["circumference_m"])
        bands = np.array(recs[0]["bands_m"], dtype=float)
        centres = exact_centres_cpm(bands)
        lo = centres * 10 ** -0.05
        hi = centres * 10 ** 0.05
        per_section: list[tuple[int, np.ndarray]] = []
        leak: list[np.ndarray] = []
        one_sided: list[np.ndarray] = []
        modelled = 0
        rail_band = []
        for rec in recs:
            obs, _ = observations_from_records([rec])
            if not obs:
                continue
            o = obs[0]
            w = rec["calibration"]["wheel"]
            if float(w["circumference_m"]) != circ:
                raise CalibrationError(f"sensor {key}: wheel circumference changes within the data "
                                       f"({circ} m, {w['circumference_m']} m)")
            m = np.array(w["harmonic_ms_m2"], dtype=float)
            length = float(w["effective_length_m"])
            if length <= 2 * circ:
                continue
            kh = np.arange(1, m.size + 1) / circ
            ok = np.isfinite(o.psd) & (o.psd > 0)
            if not ok.any():
                continue
            st = stretch_for(rec, stretches)
            if st is not None and st.get("method") == "transition":
                continue
            t = o.psd
            rho_w = np.ones(kh.size)
            if st is not None:
                new = track_from_mapping(st["track"])
                sp_new = float(st.get("axle_spacing_m") or 0.0)
                t = recompensated_psd(o.kappa_cpm, o.psd, o.speeds_mps, o.track, new, o.dkappa_cpm,
                                      used_spacing_m=o.axle_spacing_m, new_spacing_m=sp_new)
                # the wheel's own roughness runs under the measured wheel only: |T00|^2
                rho_w = recompensation_ratio(kh, o.speeds_mps, o.track, new, o.axle_spacing_m, sp_new, wheel=True)
            # only inside the PSD's valid lines (below them G does not invert H: the
            # cells' response there is not known)
            inside = (kh >= o.kappa_cpm[ok][0]) & (kh <= o.kappa_cpm[ok][-1])
            t_h = np.exp(np.interp(kh, o.kappa_cpm[ok], np.log(t[ok])))
            between = w.get("between_ms_m2")
            if between is not None and len(between) == m.size + 1:
                # the leak measured beside each harmonic (eq. W3): the sums at the half orders
                # n -+ 1/2, where the wheel has no line, in the units the record was derived
                # in; their mean corrected for the curvature of the section's PSD T0
                b = np.array(between, dtype=float)
                p0 = o.psd[ok]
                k0 = o.kappa_cpm[ok]

                def t0(k: np.ndarray) -> np.ndarray:
                    return np.exp(np.interp(k, k0, np.log(p0)))

                kb = (np.arange(m.size + 1) + 0.5) / circ
                b_in = (kb >= k0[0]) & (kb <= k0[-1]) & np.isfinite(b)
                lo_in, hi_in = b_in[:-1], b_in[1:]
                wl_, wh_ = lo_in.astype(float), hi_in.astype(float)
                # both neighbours where both lie in the PSD's valid lines, else the one that does
                with np.errstate(invalid="ignore", divide="ignore"):
                    num = wl_ * np.where(lo_in, b[:-1], 0.0) + wh_ * np.where(hi_in, b[1:], 0.0)
                    den = wl_ * t0(kb[:-1]) + wh_ * t0(kb[1:])
                    lk_used = num / den * t0(kh)
                inside &= lo_in | hi_in
                one_sided.append(np.where(inside, (lo_in ^ hi_in).astype(float), np.nan))
                wn = np.where(inside, (m - lk_used) / rho_w, np.nan)
                lk_new = lk_used / recompensation_ratio(kh, o.speeds_mps, o.track, new, o.axle_spacing_m, sp_new) \
                    if st is not None else lk_used
                leak.append(np.where(inside, lk_new, np.nan))
            else:
                # schema 2 records of the first stop: the leak from the model (W2)
                modelled += 1
                wn = np.where(inside, (m / rho_w - t_h / length) / (1 - circ / length), np.nan)
                leak.append(np.where(inside, t_h / length, np.nan))
            per_section.append((int(rec["section"]), wn))
            # the rail's band mean squares in the same section: PSD minus the wheel's density
            rail_band.append((t, o.kappa_cpm, ok))
        if len(per_section) < 1:
            continue
        # passes over the same section see the same rail: average them first, so that the
        # scatter (and the standard error) is over independent stretches of rail
        by_sec: dict[int, list[np.ndarray]] = {}
        for sec, wn in per_section:
            by_sec.setdefault(sec, []).append(wn)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a harmonic outside every PSD: NaN, said as null
            # a pass whose PSD does not reach a harmonic (a low speed, a short wavelength) leaves it to the others
            wmat = np.array([np.nanmean(v, axis=0) for _, v in sorted(by_sec.items())])  # (sections, harmonics)
            kh = np.arange(1, wmat.shape[1] + 1) / circ
            mean = np.full(lo.size, np.nan)
            sem = np.full(lo.size, np.inf)
            n_b = np.zeros(lo.size, dtype=int)
            for b_i, (a, b) in enumerate(zip(lo, hi)):
                inb = (kh >= a) & (kh < b)
                if not inb.any():
                    continue
                # the sections that saw every harmonic of the band
                rows = np.all(np.isfinite(wmat[:, inb]), axis=1)
                n_b[b_i] = int(rows.sum())
                if n_b[b_i] == 0:
                    continue
                bm = wmat[rows][:, inb].sum(axis=1)
                mean[b_i] = bm.mean()
                if n_b[b_i] > 1:
                    sem[b_i] = bm.std(ddof=1) / math.sqrt(n_b[b_i])
            has = n_b >= min_sections
            n_s = wmat.shape[0]
            lk = np.nanmean(np.array(leak), axis=0)
            h_mean = np.nanmean(wmat, axis=0)
        leak_ms = np.array([np.nansum(lk[(kh >= a) & (kh < b)]) for a, b in zip(lo, hi)])
        # the rail's residue in the average must not exceed the wheel: where it does, the
        # estimate rests on the leak model (eq. 4) more than on the wheel
        # the leak's systematic error, which the sections' scatter does not show: 1 dB where
        # it is measured on both sides of the band's harmonics (the curvature correction),
        # 3 dB where on one side mostly (the lowest bands at low speed: the correction then
        # rests on the PSD's slope at its first lines) or where it is modelled (W2)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            os_h = np.nanmean(np.array(one_sided), axis=0) if one_sided else np.zeros(kh.size)
        sys_db = np.array([3.0 if (modelled or np.nanmax(os_h[(kh >= a) & (kh < b)], initial=0.0) > 0.5) else 1.0
                           for a, b in zip(lo, hi)])
        ok_b = has & (mean > min_snr * sem) & (mean > 0)
        if modelled:
            ok_b &= mean >= max_leak * leak_ms
        with np.errstate(divide="ignore", invalid="ignore"):
            levels = np.where(ok_b, 10 * np.log10(mean / 1e-12), np.nan)
            sig_db = np.where(ok_b, 10 / math.log(10) * sem / mean, np.nan)
        out.append({
            "schema_version": CALIBRATION_SCHEMA_VERSION, "kind": "wheel",
            "vehicle_id": key[0], "sensor_id": key[1], "channel": key[2],
            "circumference_m": circ, "n_sections": n_s,
            "distance_m": float(sum(float(r["calibration"]["wheel"]["effective_length_m"]) for r in recs)),
            "bands_m": [float(b) for b in bands],
            "levels_db": [None if not math.isfinite(v) else float(v) for v in levels],
            "sigma_db": [None if not math.isfinite(v) else float(v) for v in sig_db],
            "mean_square_m2": [float(v) if math.isfinite(v) else None for v in mean],
            "rail_leak_mean_square_m2": [float(v) if math.isfinite(v) else None for v in leak_ms],
            "upper_mean_square_m2": [float(v) if (math.isfinite(v) and h) else None
                                     for v, h in zip(np.maximum(mean, 0.0) + 2 * sem, has)],
            "n_sections_per_band": [int(v) for v in n_b],
            "systematic_db": [float(v) for v in sys_db],
            "harmonic_ms_m2": [float(v) if math.isfinite(v) else None for v in h_mean],
        })
    return out


def wheel_band_ms_in_psd(harmonic_ms: Sequence[float], circumference_m: float, bands_m: Sequence[float],
                         dkappa_cpm: float) -> np.ndarray:
    """Band mean squares of the wheel as a section's segment PSD holds them [m^2].

    The Hann window spreads harmonic n (kappa_n = n / C, mean square W_n) over the lines
    kappa_j = j dk as W_n K(j - kappa_n / dk) / sum_i K(i - kappa_n / dk) / dk (K the
    window's |W|^2, _hann_kernel; by Parseval the lines hold W_n whatever the offset), and
    the EN 15610 band weights sum those lines: a harmonic near a band edge is shared
    between two bands as it is in the section's levels.
    """
    w = np.asarray(harmonic_ms, dtype=float)
    w = np.where(np.isfinite(w) & (w > 0), w, 0.0)
    kn = np.arange(1, w.size + 1) / circumference_m
    n_lines = math.ceil(kn[-1] / dkappa_cpm) + 8
    j = np.arange(n_lines)
    psd = np.zeros(n_lines)
    for k, wn in zip(kn, w):
        if wn <= 0:
            continue
        u0 = k / dkappa_cpm
        sel = np.abs(j - u0) <= 6
        kk = _hann_kernel(j[sel] - u0)
        psd[sel] += wn * kk / kk.sum() / dkappa_cpm
    return BandGrid(n_lines, dkappa_cpm, exact_centres_cpm(np.asarray(bands_m, dtype=float))).mean_squares(psd)


def wheel_harmonics_per_band(circumference_m: float, bands_m: Sequence[float]) -> np.ndarray:
    """The number of wheel harmonics n / C inside each EN 15610 band (at least 1: a band
    narrower than 1 / C still shares the nearest harmonic's lines)."""
    centres = exact_centres_cpm(np.asarray(bands_m, dtype=float))
    lo, hi = centres * 10 ** -0.05, centres * 10 ** 0.05
    return np.maximum(np.floor(hi * circumference_m) - np.floor(lo * circumference_m), 1.0)


def remove_wheel(rec: dict, wheel: dict, max_sigma_db: float = 0.75, cross_factor: float = 4.0) -> dict:
    """The rail's band levels of a (calibrated) record without the wheel's roughness.

    Mean squares add (rail and wheel are uncorrelated): ms_rail = ms - ms_wheel, with the
    wheel's band mean squares as the section PSD holds them (wheel_band_ms_in_psd). With
    x = ms_wheel / ms_rail, the rail's relative uncertainty has two parts:

        systematic  s_sys  = x sigma_rel(wheel)      (the same wheel in every pass)
        random      s_rand = sqrt(cross_factor x / (K N_h))

    the second the cross term 2 Re(R W*) of the K averaged segment periodograms at the
    band's N_h wheel harmonics (wheel_harmonics_per_band), which does not average out
    within a pass but does over passes (the wheel meets the rail at another angle every
    pass only where the wheel meets the rail at another angle; docs/calibration.md, eq. 6).
    The record's own level is published where its 1 sigma sqrt(s_sys^2 + s_rand^2) <=
    10^(max_sigma_db/10) - 1 (0.75 dB: 2 sigma within 1.5 dB), else null and listed in
    `wheel_unsure_bands_m`; the estimate itself is kept in `rail_levels_db` with
    `rail_sigma_random_rel` and `rail_sigma_systematic_rel`, for combine_passes (an
    average over passes is surer than any of them). A band where the wheel is not
    determined (null in the wheel record: its mean not 2 standard errors above 0) has the
    harmonics' means (at least 0) taken off all the same, with half the distance to the
    upper bound (`upper_mean_square_m2`, mean + 2 standard errors) as its 1 sigma, and is
    listed in `wheel_not_determined_bands_m`; a band the wheel record has no data for is
    null.
    """
    out = dict(rec)
    levels = np.array([np.nan if v is None else v for v in rec["levels_db"]], dtype=float)
    wl = np.array([np.nan if v is None else v for v in wheel["levels_db"]], dtype=float)
    if len(wl) != len(levels):
        raise CalibrationError("wheel record and summary record have different bands")
    ms = 10 ** (levels / 10)
    dk = float((rec.get("calibration") or {}).get("dkappa_cpm", 0.25))
    # the wheel's band mean squares as the PSD holds them, from the harmonics' means (at
    # least 0): where the wheel record reports the band, and where it does not (not told
    # from the rail: the mean is not 2 standard errors above 0) with that uncertainty
    msw = wheel_band_ms_in_psd(wheel["harmonic_ms_m2"], wheel["circumference_m"], rec["bands_m"], dk) / 1e-12
    known = np.isfinite(wl)
    tol = 10 ** (max_sigma_db / 10) - 1
    sig_w = np.array([np.inf if v is None else v for v in (wheel.get("sigma_db") or [None] * len(levels))],
                     dtype=float) * math.log(10) / 10
    # a systematic part the sections' scatter does not show (the leak's curvature, the
    # wheel's lines in the section PSD): 1 dB, docs/calibration.md
    sys_db = np.array(wheel.get("systematic_db") or [1.0] * len(levels), dtype=float)
    sig_w = np.hypot(sig_w, 10 ** (sys_db / 10) - 1)
    n_h = wheel_harmonics_per_band(float(wheel["circumference_m"]), rec["bands_m"])
    k_seg = max(int(rec.get("segments_used") or 1), 1)

    def opt(name: str) -> np.ndarray:
        return np.array([np.nan if v is None else v for v in (wheel.get(name) or [None] * len(levels))],
                        dtype=float) / 1e-12

    upper, mean_w = opt("upper_mean_square_m2"), opt("mean_square_m2")
    seen = known | np.isfinite(upper)
    with np.errstate(divide="ignore", invalid="ignore"):
        # 1 sigma of the wheel taken off: relative where reported, else half the way to its upper bound
        sig_abs = np.where(known, msw * sig_w,
                           np.hypot(0.5 * (upper - np.maximum(mean_w, 0.0)), msw * (10 ** (sys_db / 10) - 1)))
        rail = ms - np.where(seen, msw, 0.0)
        x = np.where(seen, msw / rail, 0.0)
        s_sys = sig_abs / rail
        s_rand = np.sqrt(cross_factor * np.maximum(x, 0.0) / (k_seg * n_h))
        good = np.isfinite(levels) & (rail > 0) & seen & np.isfinite(s_sys)
        est = np.where(good, 10 * np.log10(np.maximum(rail, 1e-300)), np.nan)
    sig = np.hypot(s_sys, s_rand)
    own = good & (sig <= tol)
    unsure = np.isfinite(levels) & ~own
    new = np.where(own, est, np.nan)
    bands = np.array(rec["bands_m"], dtype=float)
    limit = np.array([np.nan if v is None else v for v in rec["limit_db"]], dtype=float)

    def nn(a: np.ndarray) -> list[Any]:
        return [None if not math.isfinite(v) else float(v) for v in a]

    out["levels_with_wheel_db"] = rec["levels_db"]
    out["levels_db"] = nn(new)
    out["exceedance_db"] = nn(new - limit)
    out["rail_levels_db"] = nn(est)
    out["rail_sigma_random_rel"] = nn(np.where(good, s_rand, np.nan))
    out["rail_sigma_systematic_rel"] = nn(np.where(good, s_sys, np.nan))
    out["wheel_unsure_bands_m"] = [float(b) for b in bands[unsure]]
    out["wheel_not_determined_bands_m"] = [float(b) for b in bands[np.isfinite(levels) & ~known & good]]
    return out


def combine_passes(records: Sequence[dict], key=None, max_sigma_db: float = 0.75,
                   cross_term_averages: bool = False) -> list[dict]:
    """Publish the rail where the average over a group's passes is sure enough.

    Records of the same rail (key: by default section, span, chainage_ref, vehicle,
    sensor, channel; roughlog aggregate passes its own grouping, the period with it) are
    averaged in mean square. A band's estimate ms_i (`rail_levels_db`, remove_wheel) in
    n passes has, relative, the uncertainty

        s^2 = s_rand^2 + (sum_i ms_i s_sys,i / sum_i ms_i)^2,
        s_rand^2 = sum_d (sum_{i in d} ms_i s_rand,i / sum_i ms_i)^2  (the same within a direction d)
        s_rand^2 = sum_i ms_i^2 s_rand,i^2 / (sum_i ms_i)^2           (cross_term_averages)

    the wheel's error common to all passes; the cross term 2 Re(R W*) is the same in every
    pass where the wheel meets the rail at the same angle — on a line the tram runs out and
    back without turning, the wheel rolls back and does, pass after pass in one direction
    (the simulated service day), at another angle in the other direction — and independent
    from pass to pass only where its angle differs every time
    (cross_term_averages, which the data do not tell: the payload keeps |c_n|^2, not the
    phase). Where s <= 10^(max_sigma_db/10) - 1 every pass's estimate is published in `levels_db`
    (the band joins `combined_bands_m`); elsewhere the records keep their own levels.
    Records without `rail_levels_db` pass unchanged. Returns new records, same order.
    """
    tol = 10 ** (max_sigma_db / 10) - 1
    if key is None:
        def key(r: dict) -> tuple:
            return (r.get("section"), round(float(r.get("chainage_start_m") or 0.0), 3),
                    round(float(r.get("chainage_end_m") or 0.0), 3), r.get("chainage_ref"),
                    r.get("vehicle_id"), r.get("sensor_id"), r.get("channel"))
    groups: dict[Any, list[int]] = {}
    for i, r in enumerate(records):
        if r.get("rail_levels_db") is not None:
            groups.setdefault(key(r), []).append(i)
    out = [dict(r) for r in records]

    def arr(r: dict, name: str) -> np.ndarray:
        return np.array([np.nan if v is None else v for v in r[name]], dtype=float)

    for idx in groups.values():
        est = np.array([arr(records[i], "rail_levels_db") for i in idx])
        sr = np.array([arr(records[i], "rail_sigma_random_rel") for i in idx])
        ss = np.array([arr(records[i], "rail_sigma_systematic_rel") for i in idx])
        ms = np.where(np.isfinite(est), 10 ** (est / 10), 0.0)
        tot = ms.sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            if cross_term_averages:
                s_rand2 = np.nansum((ms * sr) ** 2, axis=0) / tot ** 2
            else:
                # the same within a direction of travel (the wheel rolls back on the way
                # back: the same angle at the same place, pass after pass), independent
                # between the two directions (another angle)
                dirs = np.array([str(records[i].get("direction")) for i in idx])
                s_rand2 = sum((np.nansum((ms * sr)[dirs == d], axis=0) / tot) ** 2 for d in set(dirs))
            s_sys = np.nansum(ms * ss, axis=0) / tot
            ok = (tot > 0) & (np.sqrt(s_rand2 + s_sys ** 2) <= tol)
        for i in idx:
            r = out[i]
            e = arr(records[i], "rail_levels_db")
            lv = arr(records[i], "levels_db")
            use = ok & np.isfinite(e)
            lv = np.where(use, e, lv)
            limit = arr(records[i], "limit_db")
            r["levels_db"] = [None if not math.isfinite(v) else float(v) for v in lv]
            r["exceedance_db"] = [None if not math.isfinite(v) else float(v) for v in lv - limit]
            bands = np.array(r["bands_m"], dtype=float)
            r["combined_bands_m"] = [float(b) for b in bands[use]]
            r["combined_passes"] = len(idx)
            r["wheel_unsure_bands_m"] = [b for b in r.get("wheel_unsure_bands_m", []) if b not in set(bands[use])]
    return out
