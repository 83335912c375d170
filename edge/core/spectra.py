"""Per-segment periodograms and their roughness translation (docs/derivation.md; Carrigan, Fidler & Talbot 2019).

A segment of N samples (the samples whose position lies in [x0, x0 + l_s)) is
Hann-windowed (the periodic Hann of scipy.signal.get_window, as scipy.signal.welch uses),
its mean removed first (scipy's default detrend="constant"), and its one-sided
periodogram taken (eq. 5-7):

    P(f_k) = c_k |sum_n y[n] w[n] e^{-2 pi i k n / N}|^2 / (f_s S_2),  S_2 = sum w^2,
    c_k = 2 except c_0 = 1 and c_{N/2} = 1 (N even),   f_k = k f_s / N.

The segment's average speed is taken as v = l_s f_s / N (its duration rounded to whole
samples, a relative error below 1/N), so that kappa_k = f_k / v = k / l_s exactly: every
segment lands on the common grid kappa_j = j / l_s without interpolation. The roughness
periodogram (eq. 4) is

    S_delta(kappa_k) = v P(f_k) / |G(f_k) H(f_k)|^2,

with G the fixed pre-whitening applied before the window (edge.inverse; G = 1 for the
paper's procedure as written). Lines above the segment's Nyquist (k > N/2) or above
an anti-alias cutoff are NaN (not valid).
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from edge.core import dsp
from edge.core.inverse import Prewhitening

# scipy.fft's transform and scipy.signal's window without their imports (start-up: docs/performance.md)
sfft = dsp.fft


def one_sided_density_scale(n_samples: int, sample_rate_hz: float, window_sq_sum: float,
                            n_lines: int | None = None) -> np.ndarray:
    """The factors c_k / (f_s S_2) that make a windowed segment's |DFT|^2 a one-sided density.

    P(f_k) = c_k |sum_n y[n] w[n] e^{-2 pi i k n / N}|^2 / (f_s S_2),  S_2 = sum w^2,
    c_k = 2 for 0 < k < N/2, c_0 = 1, and c_{N/2} = 1 when N is even (eq. 5-7 of the
    method, docs/derivation.md); scipy.signal.periodogram(..., scaling="density",
    return_onesided=True) is the same estimate (a test checks it against that).

    Parameters
    ----------
    n_samples : int
        N, the segment's length in samples.
    sample_rate_hz : float
        f_s [Hz]; for a profile in distance give samples per metre (1 / dx) and the
        density is per cycle/m.
    window_sq_sum : float
        S_2 = sum of the squared window (N for no window).
    n_lines : int or None
        Lines k = 0 .. n_lines - 1 (default N // 2 + 1, every line rfft gives);
        lines above N / 2 do not exist and get 0.

    Returns
    -------
    ndarray (n_lines,)
        Units 1 / (Hz x y-units^0): P = scale x |Y_k|^2 is in y^2 / Hz.
    """
    n = int(n_samples)
    k_nyq = n // 2
    lines = k_nyq + 1 if n_lines is None else int(n_lines)
    if n < 1 or not (sample_rate_hz > 0 and window_sq_sum > 0) or lines < 0:
        raise ValueError(f"need n_samples >= 1, sample_rate_hz > 0, window_sq_sum > 0, n_lines >= 0; got "
                         f"{n_samples!r}, {sample_rate_hz!r}, {window_sq_sum!r}, {n_lines!r}")
    base = 1.0 / (float(sample_rate_hz) * float(window_sq_sum))
    scale = np.zeros(lines)
    top = min(lines, k_nyq + 1)
    scale[:top] = 2.0 * base
    if lines:
        scale[0] = base
    if n % 2 == 0 and k_nyq < lines:
        scale[k_nyq] = base
    return scale


class SegmentSpectra:
    """Periodograms on the kappa grid for one sample rate and segment length, with small caches.

    Parameters
    ----------
    sample_rate_hz, segment_length_m : float
    n_lines : int
        Lines kappa_j = j / l_s, j = 0 .. n_lines - 1, that are kept.
    first_line : int
        Lines below it are set NaN (no band uses them; G has a zero at DC).
    prewhitening : Prewhitening
        The filter applied before the window (its |G H|^2 is divided out).
    max_frequency_hz : float or None
        Lines above this frequency (an anti-alias filter's pass band) are NaN.
    """

    _CACHE = 64  # distinct segment lengths N kept (bounded: fixed memory)

    def __init__(self, sample_rate_hz: float, segment_length_m: float, n_lines: int, first_line: int,
                 prewhitening: Prewhitening, max_frequency_hz: float | None = None):
        self.fs = float(sample_rate_hz)
        self.l = float(segment_length_m)
        self.n_lines = int(n_lines)
        self.first_line = int(first_line)
        self.pw = prewhitening
        self.max_frequency_hz = max_frequency_hz
        self._cache: OrderedDict[int, tuple] = OrderedDict()
        self._work: np.ndarray | None = None  # (C, >= N) scratch for the windowed segment

    def _for_length(self, n: int):
        hit = self._cache.get(n)
        if hit is not None:
            self._cache.move_to_end(n)
            return hit
        w = dsp.hann_periodic(n)
        s2 = float(np.sum(w * w))
        k_max = min(self.n_lines, n // 2 + 1)  # Nyquist line k = N/2 is valid
        scale = one_sided_density_scale(n, self.fs, s2, k_max)
        f = np.arange(k_max) * self.fs / n
        v = self.l * self.fs / n
        valid = np.zeros(self.n_lines, dtype=bool)
        valid[self.first_line:k_max] = True
        if self.max_frequency_hz is not None:
            valid[:k_max] &= f <= self.max_frequency_hz
        gh2 = np.ones(k_max)
        sel = valid[:k_max]
        gh2[sel] = self.pw.gh_magnitude_sq(f[sel])
        conv = np.zeros(k_max)
        conv[sel] = v / gh2[sel]
        entry = (w, scale, k_max, valid, conv, v)
        self._cache[n] = entry
        if len(self._cache) > self._CACHE:
            self._cache.popitem(last=False)
        return entry

    def periodograms(self, y: np.ndarray):
        """Windowed periodogram P and roughness periodogram S_delta of one segment.

        Parameters
        ----------
        y : ndarray, shape (C, N)
            The (pre-whitened) samples of the segment, one row per channel.

        Returns
        -------
        p : ndarray (C, n_lines)
            P(f_k) of the windowed signal, units of y^2 / Hz (0 beyond Nyquist).
        r : ndarray (C, n_lines)
            S_delta(kappa_k) [m^2 / (cycle/m)] (0 where not valid).
        valid : ndarray (n_lines,) bool
            The lines of r that are valid (the caller masks the others).
        v_mps : float
            The grid speed l_s f_s / N.
        """
        c, n = y.shape
        w, scale, k_max, valid, conv, v = self._for_length(n)
        # the mean is removed before the FFT (as scipy's detrend="constant"): an offset (the
        # leaky integrator turns a sensor offset into a large constant) would otherwise leave
        # its rounding error on the weak lines. np.add.reduce / n is ndarray.mean's arithmetic;
        # the windowed copy goes into a reused work array (this runs once per segment)
        work = self._work
        if work is None or work.shape[0] != c or work.shape[1] < n:
            work = self._work = np.empty((c, max(n, 1024)))
        yd = work[:, :n]
        np.subtract(y, np.add.reduce(y, axis=1, keepdims=True) / n, out=yd)
        yd *= w
        spec = sfft.rfft(yd, axis=-1)[:, :k_max]
        p = np.zeros((c, self.n_lines))
        pk = p[:, :k_max]
        np.multiply(spec.real, spec.real, out=pk)
        pk += spec.imag ** 2
        pk *= scale
        r = np.zeros((c, self.n_lines))
        np.multiply(pk, conv, out=r[:, :k_max])  # conv is 0 on the lines that are not valid
        return p, r, valid, v
