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
