"""EN 15610 one-third-octave bands of wavelength, band levels and the ISO 3095 limit.

Base-10 bands (docs/derivation.md; Carrigan, Fidler & Talbot 2019): band k is centred on the spatial frequency
kappa_k = 10^(k/10) cycles/m exactly, with edges 10^(+-1/20) kappa_k; its nominal
wavelength is the R10 rounding of 1/kappa_k (1 m, 0.8, 0.63, 0.5, 0.4, 0.315, ...).
Band mean squares are sums of PSD x line width over the lines inside a band, the
two lines straddling an edge counted for the part of their width inside the band
(EN 15610 Annex C). All functions are pure.
"""

from __future__ import annotations

import math

import numpy as np

# R10 preferred numbers (mantissas of one decade), ISO 3 / IEC 61260 rounding.
_R10 = (1.0, 1.25, 1.6, 2.0, 2.5, 3.15, 4.0, 5.0, 6.3, 8.0)

# ISO 3095:2013 rail roughness limit, dB re 1 um, by band index k (lambda = 10^(-k/10) m):
# k = 4 is 40 cm ... k = 25 is 3.15 mm (docs/derivation.md; Carrigan, Fidler & Talbot 2019).
_ISO3095_DB = (17.1, 15.0, 13.0, 11.0, 9.0, 7.0, 4.9, 2.9, 0.9, -1.1, -3.2,
               -5.0, -5.6, -6.2, -6.8, -7.4, -8.0, -8.6, -9.2, -9.8, -10.4, -11.0)
_ISO3095_K0 = 4
EXTENSIONS = ("slope", "flat")


def band_index(wavelength_m) -> np.ndarray:
    """Base-10 band index k of nominal (or exact) centre wavelengths: k = round(10 lg(1/lambda)).

    Raises ValueError for a wavelength that is not finite and positive or that is
    more than 2 % (in band-index terms 0.1) away from a band centre.
    """
    lam = np.asarray(wavelength_m, dtype=float)
    if not np.all(np.isfinite(lam)) or np.any(lam <= 0):
        raise ValueError(f"wavelength_m must be finite and > 0, got {wavelength_m!r}")
    kf = -10.0 * np.log10(lam)
    k = np.round(kf)
    if np.any(np.abs(kf - k) > 0.1):
        raise ValueError(f"wavelength_m {wavelength_m!r} is not a one-third-octave band centre")
    return k.astype(int)


def nominal_wavelength_of_index(k) -> np.ndarray:
    """R10 nominal wavelength [m] of band index k (exact centre 10^(-k/10) m)."""
    k = np.asarray(k, dtype=int)
    # lambda = 10^(-k/10) = 10^(-ceil(k/10)) * 10^((10*ceil(k/10) - k)/10)
    decade = -((-k) // 10)  # ceil(k/10)
    mant_idx = 10 * decade - k  # 0..9
    mant = np.asarray(_R10)[mant_idx]
    # round away the binary residue of mantissa x 10^-d (1.6 x 0.1 = 0.16000000000000003)
    return np.round(mant * 10.0 ** (-decade.astype(float)), 12)


def nominal_wavelengths_m(lambda_min_m: float = 0.02, lambda_max_m: float = 1.0) -> np.ndarray:
    """Nominal one-third-octave centre wavelengths [m] from lambda_max_m down to lambda_min_m.

    Parameters
    ----------
    lambda_min_m, lambda_max_m : float
        Shortest and longest nominal band centre to include [m]; both must be band
        centres (R10 numbers such as 0.02, 0.0315, 1.0).

    Returns
    -------
    ndarray
        Nominal wavelengths (R10), longest first, e.g. [1.0, 0.8, 0.63, ..., 0.02].
    """
    for name, v in (("lambda_min_m", lambda_min_m), ("lambda_max_m", lambda_max_m)):
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    if lambda_min_m > lambda_max_m:
        raise ValueError(f"lambda_min_m ({lambda_min_m}) must not exceed lambda_max_m ({lambda_max_m})")
    k_lo = int(band_index(lambda_max_m))
    k_hi = int(band_index(lambda_min_m))
    return nominal_wavelength_of_index(np.arange(k_lo, k_hi + 1))


def exact_centres_cpm(wavelength_m) -> np.ndarray:
    """Exact base-10 centre spatial frequencies 10^(k/10) [cycles/m] of nominal wavelengths."""
    return 10.0 ** (band_index(wavelength_m) / 10.0)


def band_edges(centres) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper band edges 10^(-+1/20) x centre (same units as centres)."""
    c = np.asarray(centres, dtype=float)
    return c * 10.0 ** (-0.05), c * 10.0 ** 0.05


def band_weights(n_lines: int, line_spacing: float, centres) -> np.ndarray:
    """Weights W[b, j]: the width of line j (of [(j-1/2), (j+1/2)] x spacing) inside band b.

    Line 0 (DC) covers [0, spacing/2]. The band mean square is sum_j W[b, j] psd[j].
    """
    if not (isinstance(n_lines, (int, np.integer)) and n_lines >= 1):
        raise ValueError(f"n_lines must be an integer >= 1, got {n_lines!r}")
    if not (np.isfinite(line_spacing) and line_spacing > 0):
        raise ValueError(f"line_spacing must be finite and > 0, got {line_spacing!r}")
    lo, hi = band_edges(centres)
    j = np.arange(n_lines, dtype=float)
    line_lo = np.maximum((j - 0.5) * line_spacing, 0.0)
    line_hi = (j + 0.5) * line_spacing
    w = np.minimum(hi[:, None], line_hi[None, :]) - np.maximum(lo[:, None], line_lo[None, :])
    return np.clip(w, 0.0, None)


def band_mean_squares(psd, line_spacing: float, centres) -> np.ndarray:
    """Band mean squares of a one-sided PSD by EN 15610 Annex C edge sharing.

    Parameters
    ----------
    psd : array_like, shape (..., n_lines)
        One-sided power spectral density on the grid j * line_spacing, j = 0..n_lines-1
        (e.g. m^2 per cycle/m on kappa_j = j / l_s). NaN marks a line that is not
        valid (above a segment's Nyquist wavenumber, say).
    line_spacing : float
        Grid spacing (cycles/m or Hz), > 0.
    centres : array_like, shape (n_bands,)
        Exact band centres in the same units as line_spacing.

    Returns
    -------
    ndarray, shape (..., n_bands)
        sum_j psd[j] * |[lo_b, hi_b] intersect [(j-1/2) d, (j+1/2) d]|, with
        lo_b, hi_b = 10^(-+1/20) centre_b. NaN for a band that touches a NaN line or
        extends beyond the last line of the grid (it is not covered).
    """
    p = np.asarray(psd, dtype=float)
    if p.ndim < 1 or p.shape[-1] < 1:
        raise ValueError("psd must have at least one line along its last axis")
    return BandGrid(p.shape[-1], line_spacing, centres).mean_squares(p)


class BandGrid:
    """`band_mean_squares` on one fixed grid and set of bands, the weights computed once.

    For a caller that sums many spectra on the same grid (the derivation, once per
    section): `BandGrid(n_lines, line_spacing, centres).mean_squares(psd)` equals
    `band_mean_squares(psd, line_spacing, centres)` for psd of n_lines lines.
    """

    def __init__(self, n_lines: int, line_spacing: float, centres):
        c = np.atleast_1d(np.asarray(centres, dtype=float))
        if not np.all(np.isfinite(c)) or np.any(c <= 0):
            raise ValueError(f"centres must be finite and > 0, got {centres!r}")
        self.n_lines = int(n_lines)
        self._w_t = np.ascontiguousarray(band_weights(self.n_lines, line_spacing, c).T)  # (lines, bands)
        self._used_t = (self._w_t > 0).astype(float)
        _, hi = band_edges(c)
        self._beyond = hi > (self.n_lines - 0.5) * line_spacing  # not covered by the grid

    def mean_squares(self, psd) -> np.ndarray:
        """Band mean squares of psd (..., n_lines); NaN where a band touches a NaN line."""
        p = np.asarray(psd, dtype=float)
        if p.ndim < 1 or p.shape[-1] != self.n_lines:
            raise ValueError(f"psd must have {self.n_lines} lines along its last axis, got shape {p.shape}")
        bad = np.isnan(p)
        out = np.where(bad, 0.0, p) @ self._w_t
        invalid = (bad.astype(float) @ self._used_t) > 0
        invalid |= self._beyond
        out[invalid] = np.nan
        return out


def level_db(mean_square_m2, ref: float = 1e-6) -> np.ndarray:
    """Band level L = 10 lg(r_rms^2 / r0^2) [dB], r0 = ref (1 um by default).

    NaN stays NaN (not valid); a zero mean square gives -inf.
    """
    if not (np.isfinite(ref) and ref > 0):
        raise ValueError(f"ref must be finite and > 0, got {ref!r}")
    ms = np.asarray(mean_square_m2, dtype=float)
    if np.any(ms < 0):
        raise ValueError("mean_square_m2 must be >= 0")
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(ms / (ref * ref))


def iso3095_limit_db(wavelength_m, extension: str = "slope") -> np.ndarray:
    """ISO 3095:2013 rail roughness limit [dB re 1 um] at one-third-octave band centres.

    Parameters
    ----------
    wavelength_m : array_like
        Nominal band centre wavelengths [m] (3.15 mm .. 1 m).
    extension : {"slope", "flat"}
        How the limit is continued from 40 cm to 1 m, where ISO 3095 gives none:
        "slope" continues the 40-20 cm slope ((17.1 - 11.0)/3 dB per band, 25.2 dB
        at 1 m), "flat" holds 17.1 dB (CNOSSOS-EU).

    Returns
    -------
    ndarray of the limit per band; NaN outside 3.15 mm .. 1 m.
    """
    if extension not in EXTENSIONS:
        raise ValueError(f"extension must be one of {EXTENSIONS}, got {extension!r}")
    k = np.atleast_1d(band_index(wavelength_m))
    table = np.asarray(_ISO3095_DB)
    out = np.full(k.shape, np.nan)
    inside = (k >= _ISO3095_K0) & (k < _ISO3095_K0 + len(table))
    out[inside] = table[k[inside] - _ISO3095_K0]
    ext = (k >= 0) & (k < _ISO3095_K0)
    if extension == "slope":
        per_band = (table[0] - table[3]) / 3.0
        out[ext] = table[0] + (_ISO3095_K0 - k[ext]) * per_band
    else:
        out[ext] = table[0]
    if np.ndim(wavelength_m) == 0:
        return out[0]
    return out
