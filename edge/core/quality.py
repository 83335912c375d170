"""Quality flags a user can act on (docs/derivation.md, "Quality flags"): too few segments,
a band's statistical uncertainty above the tolerance, a speed above v_max.

The statistical uncertainty of a band level (method.md section 2: sigma/m = 1/sqrt(B_e T)
for one line, about 1/sqrt(K) for K averaged segments) is computed for the band's own
lines: a band mean square is sum_j W_j P_j over the lines j it covers (EN 15610 Annex C
weights W_j, edge.core.bands.band_weights), each P_j the mean of K Hann-windowed periodograms
overlapped by a fraction o. For Gaussian data the relative variance of that sum is

    eps^2 = c_K / K * sum_jk W_j W_k |r_(j-k)|^2 / (sum_j W_j)^2,
    c_K = 1 + 2 rho^2 (K - 1) / K,

with r_m = sum_n w[n]^2 e^(-2 pi i m n / N) / sum_n w[n]^2 the correlation of two lines
m apart under the window w (Hann: r_1 = -2/3, r_2 = 1/6, 0 beyond) and
rho = sum_n w[n] w[n + oN] / sum_n w[n]^2 the correlation of two overlapped segments
(Hann at 50 %: 1/6; Welch 1967, eq. 21 with its r(0.5)). The band's uncertainty is
10 lg(1 + eps) [dB]; bands above `UNCERTAINTY_TOLERANCE_DB` are named in the
``uncertain-bands:`` flag.

Pure functions, no I/O.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from edge.core.bands import band_weights
from edge.core.dsp import hann_periodic  # scipy.signal.get_window("hann", n) without its import (docs/performance.md)

UNCERTAINTY_TOLERANCE_DB = 1.0  # a band whose level is uncertain by more than this is flagged


@functools.lru_cache(maxsize=8)
def window_correlations(n: int = 4096, overlap: float = 0.5) -> tuple[np.ndarray, float]:
    """(|r_m|^2 for m = 0, 1, 2, ..., the overlap correlation rho) of the periodic Hann of length n.

    Cached (a few configurations per process) and returned read-only: every section's
    uncertainty asks for it, and computing it (a 4096-point window and FFT, 0.75 ms) was
    a quarter of the derivation's CPU time (docs/performance.md)."""
    w = hann_periodic(n)
    w2 = w * w
    s2 = float(np.sum(w2))
    r = np.fft.fft(w2) / s2  # r_m for every lag; Hann: 1, -2/3, 1/6, 0, ...
    r2 = np.abs(r[: n // 2]) ** 2
    shift = round(overlap * n)
    rho = float(np.sum(w[shift:] * w[: n - shift]) / s2) if 0 < shift < n else 0.0
    r2.setflags(write=False)
    return r2, rho


def band_variance_factors(n_lines: int, line_spacing_cpm: float, centres_cpm) -> np.ndarray:
    """A_b = sum_jk W_j W_k |r_(j-k)|^2 / (sum_j W_j)^2 per band (the K = 1 relative variance
    without overlap); NaN for a band with no line."""
    w = band_weights(int(n_lines), float(line_spacing_cpm), centres_cpm)
    r2, _ = window_correlations()
    lag = np.abs(np.arange(n_lines)[:, None] - np.arange(n_lines)[None, :])
    kern = np.where(lag < r2.size, r2[np.minimum(lag, r2.size - 1)], 0.0)
    num = np.einsum("bj,jk,bk->b", w, kern, w)
    den = w.sum(axis=1) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def band_uncertainty_db(variance_factors: np.ndarray, segments: int, overlap: float = 0.5) -> np.ndarray:
    """10 lg(1 + eps) [dB] per band for `segments` averaged periodograms (module docstring)."""
    k = int(segments)
    if k < 1:
        return np.full(np.shape(variance_factors), np.nan)
    _, rho = window_correlations(overlap=overlap)
    c = 1.0 + 2.0 * rho * rho * (k - 1) / k
    eps = np.sqrt(np.asarray(variance_factors, dtype=float) * c / k)
    return 10.0 * np.log10(1.0 + eps)


def section_flags(used: int, k: int, speed_max_mps: float | None, v_max_mps: float,
                  uncertainty_db: np.ndarray | None, bands_m, valid_bands: np.ndarray | None = None,
                  tolerance_db: float = UNCERTAINTY_TOLERANCE_DB) -> list[str]:
    """The flags: ``few-segments:U/K`` (some segments kept, fewer than K), ``over-v-max``
    (a segment's speed above the configured v_max, where the sampling rule no longer
    holds), ``uncertain-bands:<wavelengths in m>`` (reported bands whose uncertainty
    exceeds the tolerance)."""
    out = []
    if 0 < used < k:
        out.append(f"few-segments:{used}/{k}")
    if speed_max_mps is not None and math.isfinite(speed_max_mps) and speed_max_mps > v_max_mps:
        out.append("over-v-max")
    if uncertainty_db is not None:
        bad = np.asarray(uncertainty_db) > tolerance_db
        if valid_bands is not None:
            bad &= np.asarray(valid_bands, dtype=bool)
        if np.any(bad):
            out.append("uncertain-bands:" + ",".join(f"{b:g}" for b in np.asarray(bands_m)[bad]))
    return out
