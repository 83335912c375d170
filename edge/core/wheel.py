"""The wheel-synchronous average: what of the compensated roughness repeats once per wheel turn.

A wheel of circumference C adds its own roughness w(x mod C) to the rail's under the
contact. Its harmonic n (wavenumber n / C) is estimated from the compensated roughness
y(x) (the inverse mode's distance cells, docs/derivation.md, centres x_i) over a stretch
by the tapered Fourier sum at the harmonic's exact wavenumber

    c_n = sum_i u_i y_i e^{-2 pi i n x_i / C} / sum_i u_i,   M_n = 2 |c_n|^2              (1)

with u_i = sin^2(pi (x_i mod hop) / hop) a taper over the section (hop = its length).
This is the synchronous average in wheel angle taken to its harmonics without binning
the angle: bins would put each cell at its bin's angle, and that jitter turns a strong
corrugation line into broadband power in every harmonic. Every revolution adds w in
phase: for a harmonic of amplitude A, M_n = A^2/2. A random rail of one-sided PSD S adds
E[M_n] = S(n/C) / L_eff, L_eff = (sum u)^2 / sum u^2 x cell (the taper's effective
length; docs/calibration.md derives both). Pure functions; the derivation keeps the sums.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["decimation_response", "harmonic_basis", "harmonic_mean_squares", "sync_harmonic_sums"]


def decimation_response(kappa_cpm, cell_m: float, factor: int) -> np.ndarray:
    """|mean of `factor` consecutive cells|^2 response at kappa: (sin(pi f kappa dx) / (f sin(pi kappa dx)))^2.

    The derivation averages `factor` cells before the harmonic sums (the harmonics end at
    56 cycles/m, the cells' Nyquist is 256): a deterministic response it divides out.
    """
    k = np.asarray(kappa_cpm, dtype=float)
    num = np.sin(np.pi * factor * k * cell_m)
    den = factor * np.sin(np.pi * k * cell_m)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(np.abs(den) > 1e-300, num / den, 1.0)
    return r * r


def harmonic_basis(n_cells: int, cell_m: float, circumference_m: float, n_harmonics: int,
                   orders=None) -> np.ndarray:
    """E[i, k] = exp(-2 pi i n_k (i + 1/2) cell / C), n_k = 1 .. n_harmonics (or the given
    orders, e.g. the half orders n + 1/2 between the harmonics, where the wheel is absent
    and the sum measures the rail's leak), as real and imaginary parts side by side:
    (n_cells, 2 len(orders)) float (a real matrix product is some 20 times faster than a
    complex one here)."""
    if not (circumference_m > 0 and cell_m > 0 and n_cells > 0 and n_harmonics > 0):
        raise ValueError(f"harmonic_basis needs positive sizes, got n_cells {n_cells}, cell_m {cell_m}, "
                         f"circumference_m {circumference_m}, n_harmonics {n_harmonics}")
    x = (np.arange(n_cells) + 0.5) * cell_m
    n = np.arange(1, n_harmonics + 1) if orders is None else np.asarray(orders, dtype=float)
    e = np.exp(-2j * np.pi * np.outer(x, n) / circumference_m)
    return np.ascontiguousarray(np.hstack([e.real, e.imag]))


def sync_harmonic_sums(cells: np.ndarray, x0_m: float, cell_m: float, circumference_m: float,
                       basis: np.ndarray, taper_m: float | None = None,
                       orders=None) -> tuple[np.ndarray, float, float]:
    """The sums of eq. (1) for cells (C, m) whose centres are x0 + (i + 1/2) cell_m.

    basis: harmonic_basis(m, cell_m, C, n_h[, orders]) (the same orders here; default
    1 .. n_h). taper_m: the taper's period (the section hop); None: u = 1. Returns
    (sum u y e^{..} (C, n_h) complex, sum u, sum u^2).
    """
    c = np.atleast_2d(np.asarray(cells, dtype=float))
    m = c.shape[1]
    if basis.shape[0] != m:
        raise ValueError(f"basis has {basis.shape[0]} rows for {m} cells")
    x = x0_m + (np.arange(m) + 0.5) * cell_m
    u = np.ones(m) if taper_m is None else np.sin(np.pi * np.mod(x, taper_m) / taper_m) ** 2
    n_h = basis.shape[1] // 2
    n = np.arange(1, n_h + 1) if orders is None else np.asarray(orders, dtype=float)
    # x0 modulo 2C keeps the phase exact for whole and half orders (e^{-2 pi i n 2C / C} = 1)
    # and the argument small; other orders take x0 as it is
    period = 2 * circumference_m if np.all(np.mod(2 * n, 1) == 0) else math.inf
    x0 = x0_m % period if math.isfinite(period) else x0_m
    phase = np.exp(-2j * np.pi * n * x0 / circumference_m)
    # einsum's own loop, not BLAS: a threaded GEMM of this size costs more than it saves
    ri = np.einsum("ci,ih->ch", c * u, basis, optimize=False)
    sums = (ri[:, :n_h] + 1j * ri[:, n_h:]) * phase[None, :]
    return sums, float(u.sum()), float(np.sum(u * u))


def harmonic_mean_squares(sums: np.ndarray, sum_u: float) -> np.ndarray:
    """Eq. (1): M_n = 2 |sums / sum u|^2 [unit^2], per channel and harmonic."""
    s = np.atleast_2d(np.asarray(sums))
    if not sum_u > 0:
        return np.zeros(s.shape)
    c = s / sum_u
    return 2.0 * (c.real ** 2 + c.imag ** 2)


# The coherent removal (docs/calibration.md, "The wheel removed coherently"): the wheel is
# the same angle-referenced signal in every section of a pass, so the depot can estimate its
# complex harmonics b_n and take b_n's lines out of each segment's spectrum, the cross term
# with the rail with them. A segment's windowed spectrum is Y_l = R_l + sum_n b_n e^{2 pi i n
# x_s / C} G_nl (x_s its first cell's left edge, G the kernel below), so for band b
#
#     sum_l w_bl s_l |Y_l - W_l|^2 / resp_l = ms_b - 2 Re sum_n conj(b_n) P_nb + sum_nm b_n conj(b_m) Gamma_nmb
#
# with P_nb = sum_l w_bl s_l Y_l conj(G_nl) e^{-2 pi i n x_s / C} / resp_l (the vehicle sums it,
# it needs Y) and Gamma_nmb = sum_l w_bl s_l G_nl conj(G_ml) e^{2 pi i (n - m) x_s / C} / resp_l
# (the depot computes it from the geometry: coherent_gram).

def segment_line_kernel(n_cells: int, cell_m: float, circumference_m: float, orders, n_lines: int,
                        window: np.ndarray | None = None) -> np.ndarray:
    """G[n, l]: the rfft at line l of one segment's cells of the unit line e^{2 pi i n x / C}
    (x = (i + 1/2) cell, i = 0 .. n_cells - 1), its mean taken off and Hann-windowed as the
    derivation treats the cells (docs/derivation.md, inverse mode) [cell values x cells].

    (orders, n_lines) complex; window: the derivation's (default the periodic Hann,
    edge.core.dsp.hann_periodic).
    """
    from edge.core.dsp import hann_periodic  # scipy.signal.get_window("hann", n), without its import

    n = np.atleast_1d(np.asarray(orders, dtype=float))
    w = hann_periodic(n_cells) if window is None else np.asarray(window, dtype=float)
    x = (np.arange(n_cells) + 0.5) * cell_m
    e = np.exp(2j * np.pi * np.outer(n, x) / circumference_m)
    e -= e.mean(axis=1, keepdims=True)
    return np.fft.fft(e * w[None, :], axis=1)[:, :n_lines]


def coherent_orders_per_band(kernel: np.ndarray, band_w: np.ndarray, rel: float = 1e-4) -> list[tuple[int, int]]:
    """Per band (band_w (bands, lines), the EN 15610 weights), the range [i0, i1) of kernel rows
    whose power inside the band, sum_l w_bl |G_il|^2, is at least rel of the largest: the
    harmonics whose lines reach the band (the rest is below -40 dB of the nearest)."""
    pw = np.abs(kernel) ** 2 @ band_w.T          # (orders, bands)
    out = []
    for b in range(band_w.shape[0]):
        col = pw[:, b]
        idx = np.flatnonzero(col >= rel * col.max()) if col.max() > 0 else np.zeros(0, int)
        out.append((int(idx[0]), int(idx[-1]) + 1) if idx.size else (0, 0))
    return out


def coherent_gram(kernel: np.ndarray, scale: np.ndarray, band_w: np.ndarray, inv_resp: np.ndarray,
                  orders, segment_x_m, circumference_m: float) -> np.ndarray:
    """Gamma[b, n, m] = mean_s sum_l w_bl s_l G_nl conj(G_ml) e^{2 pi i (n - m) x_s / C} / resp_l
    (module note): the band mean square a wheel of harmonics b_n adds to a section's PSD is
    b^T Gamma_b conj(b)... written sum_nm b_n conj(b_m) Gamma_bnm [m^2 per unit^2].

    kernel (N, L) (segment_line_kernel), scale (L,) the one-sided density factors, band_w
    (B, L), inv_resp (L,) 1 / the cells' mean response per line (1 where unknown), orders (N,),
    segment_x_m the section's segments' first-cell edges.
    """
    n = np.asarray(orders, dtype=float)
    xs = np.asarray(segment_x_m, dtype=float)
    q = np.exp(2j * np.pi * np.subtract.outer(n, n)[None, :, :] * xs[:, None, None] / circumference_m).mean(axis=0)
    g = kernel * np.sqrt(scale * inv_resp)[None, :]
    gg = np.einsum("nl,ml,bl->bnm", g, np.conj(g), band_w)
    return gg * q[None, :, :]


COHERENT_MIN_WAVELENGTH_M = 0.1   # the coherent removal's shortest band (docs/calibration.md)


class CoherentSetup:
    """What the derivation needs, once per configuration, to sum the projections P_nb (module
    note) of each segment: the bands from the longest to COHERENT_MIN_WAVELENGTH_M, the lines
    and orders that reach them, and A[l, n, b] = s_l conj(G_nl) w_bl."""

    def __init__(self, n_cells: int, cell_m: float, circumference_m: float, bands_m, band_w: np.ndarray,
                 scale: np.ndarray, line_spacing_cpm: float, window: np.ndarray | None = None):
        bands = np.asarray(bands_m, dtype=float)
        self.band_index = np.flatnonzero(bands >= COHERENT_MIN_WAVELENGTH_M * (1 - 1e-9))
        bw = np.asarray(band_w, dtype=float)[self.band_index]
        used = np.flatnonzero(bw.sum(axis=0) > 0)
        k_top = (used[-1] + 0.5) * line_spacing_cpm if used.size else 0.0
        # the Hann kernel's main lobe is +-2 lines; 6 lines beyond the bands reach -60 dB
        self.n_lines = min(int(used[-1]) + 7 if used.size else 0, bw.shape[1], scale.size)
        n_max = int(math.floor((k_top + 6 * line_spacing_cpm) * circumference_m))
        self.orders = np.arange(1, n_max + 1)
        self.circumference_m = float(circumference_m)
        self.kernel = segment_line_kernel(n_cells, cell_m, circumference_m, self.orders, self.n_lines, window)
        self.band_w = bw[:, :self.n_lines]
        self.scale = np.asarray(scale, dtype=float)[:self.n_lines]
        self.ranges = coherent_orders_per_band(self.kernel, self.band_w)
        # only the (harmonic, band) pairs kept: band k holds pairs offsets[k] .. offsets[k + 1]
        pair_n = np.concatenate([np.arange(i0, i1) for i0, i1 in self.ranges]).astype(int)
        pair_b = np.concatenate([np.full(i1 - i0, k) for k, (i0, i1) in enumerate(self.ranges)]).astype(int)
        self.offsets = np.concatenate([[0], np.cumsum([i1 - i0 for i0, i1 in self.ranges])]).astype(int)
        self._pair_orders = self.orders[pair_n].astype(float)
        a = self.scale[:, None] * np.conj(self.kernel[pair_n]).T * self.band_w[pair_b].T    # (L, pairs)
        # real and imaginary parts apart: a real product without BLAS threads (as edge.core.wheel's sums)
        self._ar = np.ascontiguousarray(np.hstack([a.real, a.imag]))
        self._ai = np.ascontiguousarray(np.hstack([-a.imag, a.real]))

    def projections(self, spec: np.ndarray, inv_resp: np.ndarray, segment_x_m) -> np.ndarray:
        """P[s, c, pair] of segments s (spec (S, C, >= L) their rfft, inv_resp (S, L) 1 / response
        per line, segment_x_m (S,) their first cells' left edges) [unit^2]; the pairs of band k
        are offsets[k] .. offsets[k + 1], harmonics ranges[k]."""
        s, c = spec.shape[:2]
        y = spec[:, :, :self.n_lines] * inv_resp[:, None, :self.n_lines]
        y = y.reshape(s * c, self.n_lines)
        ri = np.einsum("sl,lk->sk", y.real, self._ar, optimize=False)
        ri += np.einsum("sl,lk->sk", y.imag, self._ai, optimize=False)
        n_p = self._pair_orders.size
        p = (ri[:, :n_p] + 1j * ri[:, n_p:]).reshape(s, c, n_p)
        ph = np.exp(-2j * np.pi * np.outer(np.asarray(segment_x_m, float), self._pair_orders) / self.circumference_m)
        return p * ph[:, None, :]
