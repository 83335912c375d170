"""Frequency-domain synthesis of constant-speed axle-box acceleration (no time integration).

A roughness profile delta(x) on a uniform grid is treated as one period of a periodic
signal (it is tapered to zero at both ends and zero padded, so the wrap-around does
not matter). At constant speed v its Fourier line at spatial frequency kappa becomes a
time line at f = kappa v, and the acceleration line is H(2 pi f) times it (docs/derivation.md
eq. 1 in amplitude form). The time signal is the inverse FFT: exact band-limited
interpolation of the profile at the sample positions, and the exact steady-state
response of the linear vehicle-track model, with no integration error. Used as the
independent oracle for the derivation's round trip and for fast tests.

`random_profile` is a random-phase profile whose one-third-octave band levels follow
the ISO 3095 limit (with a configurable 40 cm - 1 m extension), plus corrugation sines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.core.bands import band_edges, exact_centres_cpm, iso3095_limit_db, nominal_wavelengths_m
from edge.core.params import VehicleTrack
from edge.core.receptance import transfer


@dataclass(frozen=True)
class SyntheticRecord:
    """A constant-speed synthetic record.

    Attributes:
        time_s: sample times, n / f_s [s].
        position_m: contact position along the rail, start_m + v t [m].
        accel_mps2: axle-box vertical acceleration [m/s^2].
        roughness_m: roughness at the contact at each sample [m] (band-limited interpolation).
        speed_mps: the constant speed [m/s].
        sample_rate_hz: f_s [Hz].
    """

    time_s: np.ndarray
    position_m: np.ndarray
    accel_mps2: np.ndarray
    roughness_m: np.ndarray
    speed_mps: float
    sample_rate_hz: float


def random_profile(length_m: float = 200.0, dx_m: float = 0.001, lambda_min_m: float = 0.02,
                   lambda_max_m: float = 1.0, seed: int = 0, corrugations=((0.1, 50e-6),),
                   taper_m: float = 0.5, extension: str = "slope", level_offset_db: float = 0.0):
    """Random-phase roughness with ISO 3095 band levels, plus corrugation sines.

    Each line kappa_j = j / length_m inside a band between the band centres
    1/lambda_max_m and 1/lambda_min_m gets amplitude sqrt(2 S delta_kappa) and a uniform
    random phase, where S = 10^(L/10) r0^2 / (band width) spreads the ISO 3095 band mean
    square L (dB re r0 = 1 um) evenly over the band. Corrugation (wavelength_m,
    peak_amplitude_m) sines are added; the first and last taper_m are tapered by
    half-cosines.

    Returns (distance_m, roughness_m) on the grid x = i dx_m, i = 0 .. length_m/dx_m - 1.
    """
    n = int(round(length_m / dx_m))
    if n < 16 or abs(n * dx_m - length_m) > 1e-9 * length_m:
        raise ValueError(f"length_m ({length_m}) must be a whole number (>= 16) of dx_m ({dx_m})")
    rng = np.random.default_rng(seed)
    bands = nominal_wavelengths_m(lambda_min_m, lambda_max_m)
    centres = exact_centres_cpm(bands)
    lo, hi = band_edges(centres)
    ms = 1e-12 * 10 ** ((iso3095_limit_db(bands, extension) + level_offset_db) / 10)
    d_kappa = 1.0 / length_m
    kappa = np.arange(n // 2 + 1) * d_kappa
    spec = np.zeros(n // 2 + 1, dtype=complex)
    for c_lo, c_hi, m in zip(lo, hi, ms):
        sel = (kappa >= c_lo) & (kappa < c_hi)
        amp = np.sqrt(2 * m / (c_hi - c_lo) * d_kappa)
        spec[sel] = amp * np.exp(2j * np.pi * rng.random(sel.sum()))
    # amplitude a_j of a cosine -> rfft coefficient a_j n / 2
    x = np.fft.irfft(spec * n / 2, n)
    dist = np.arange(n) * dx_m
    for lam, amp in corrugations:
        x = x + amp * np.sin(2 * np.pi * dist / lam)
    if taper_m > 0:
        m_t = int(round(taper_m / dx_m))
        w = 0.5 - 0.5 * np.cos(np.pi * np.arange(m_t) / m_t)
        x[:m_t] *= w
        x[n - m_t:] *= w[::-1]
    return dist, x


def constant_speed_record(distance_m, roughness_m, speed_mps: float, sample_rate_hz: float,
                          params: VehicleTrack = VehicleTrack(), pad_m: float = 0.0,
                          n_channels: int = 1, drop_above_nyquist: bool = False) -> SyntheticRecord:
    """Acceleration at constant speed from a roughness profile, synthesised in the frequency domain.

    Parameters
    ----------
    distance_m, roughness_m : array_like
        Uniform grid x_i = x_0 + i dx and the roughness there [m].
    speed_mps, sample_rate_hz : float
        Constant speed v and sample rate f_s. (length + pad) f_s / v must be a whole
        number of samples; the profile must have no content above f_s / (2 v).
    params : VehicleTrack
        Vehicle-track parameters of H(omega) (method eq. 3).
    pad_m : float
        At least this many metres of zeros are appended before the profile is treated
        as periodic (a few grid points more make the period a whole number of samples).
    n_channels : int
        Columns of the returned acceleration (identical copies) when > 1.
    drop_above_nyquist : bool
        Remove profile content above f_s / (2 v) (an ideal anti-alias filter) instead of
        refusing it.

    Returns
    -------
    SyntheticRecord covering one period, positions x_0 + v n / f_s.
    """
    x = np.asarray(distance_m, dtype=float)
    r = np.asarray(roughness_m, dtype=float)
    if x.ndim != 1 or x.shape != r.shape or x.size < 16:
        raise ValueError("distance_m and roughness_m must be 1-D of equal length >= 16")
    if not (math.isfinite(speed_mps) and speed_mps > 0):
        raise ValueError(f"speed_mps must be > 0, got {speed_mps!r}")
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz!r}")
    dx = (x[-1] - x[0]) / (x.size - 1)
    # pad with at least pad_m of zeros, and as many more grid points as make the period a
    # whole number of time samples (so the time grid is one exact period)
    n_pad = int(round(pad_m / dx))
    for extra in range(0, 100000):
        nt_f = (x.size + n_pad + extra) * dx * sample_rate_hz / speed_mps
        if abs(nt_f - round(nt_f)) <= 1e-6 * max(1.0, nt_f) * 1e-3:
            n_pad += extra
            break
    else:
        raise ValueError(f"no padding makes the period a whole number of samples (dx {dx} m, "
                         f"f_s {sample_rate_hz} Hz, v {speed_mps} m/s)")
    prof = np.concatenate([r, np.zeros(n_pad)])
    period_m = prof.size * dx
    nt = int(round(period_m * sample_rate_hz / speed_mps))
    spec = np.fft.rfft(prof) / prof.size          # Fourier-series coefficients per line j / period
    nyq_t = nt // 2
    if spec.size - 1 > nyq_t:
        tail = spec[nyq_t + 1:]
        if not drop_above_nyquist and np.max(np.abs(tail), initial=0.0) > 1e-6 * np.max(np.abs(spec)):
            raise ValueError("the profile has content above f_s / (2 v): raise the sample rate")
        spec = spec[: nyq_t + 1]
    tspec = np.zeros(nyq_t + 1, dtype=complex)
    tspec[: spec.size] = spec
    freq = np.arange(nyq_t + 1) * speed_mps / period_m
    h = transfer(2 * np.pi * freq, params)
    if nt % 2 == 0:
        # the Nyquist line of a real signal must be real: use Re(H) there (content is ~0 anyway)
        h[-1] = h[-1].real
    rough_t = np.fft.irfft(tspec * nt, nt)
    accel = np.fft.irfft(tspec * h * nt, nt)
    t = np.arange(nt) / sample_rate_hz
    if n_channels > 1:
        accel = np.repeat(accel[:, None], n_channels, axis=1)
    return SyntheticRecord(time_s=t, position_m=x[0] + speed_mps * t, accel_mps2=accel,
                           roughness_m=rough_t, speed_mps=float(speed_mps),
                           sample_rate_hz=float(sample_rate_hz))


def profile_record(profile, speed_mps: float, sample_rate_hz: float, params: VehicleTrack = VehicleTrack(),
                   pad_m: float = 20.0, n_channels: int = 1, drop_above_nyquist: bool = False) -> SyntheticRecord:
    """`constant_speed_record` of a profile object with distance_m and roughness_m
    (e.g. sim.roughness.Profile)."""
    return constant_speed_record(profile.distance_m, profile.roughness_m, speed_mps, sample_rate_hz,
                                 params=params, pad_m=pad_m, n_channels=n_channels,
                                 drop_above_nyquist=drop_above_nyquist)
