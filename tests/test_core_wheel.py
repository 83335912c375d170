"""edge.core.wheel against closed forms: a sine's harmonic, a random rail's leak."""

import numpy as np
import pytest

from edge.core.wheel import harmonic_basis, harmonic_mean_squares, sync_harmonic_sums


def _sums(y, cell, circ, n_h, hop=20.0, step_cells=1024):
    basis = harmonic_basis(step_cells, cell, circ, n_h)
    tot, u1, u2 = None, 0.0, 0.0
    for j in range(y.size // step_cells):
        s, a, b = sync_harmonic_sums(y[None, j * step_cells:(j + 1) * step_cells], j * step_cells * cell, cell,
                                     circ, basis, taper_m=hop)
        tot = s if tot is None else tot + s
        u1 += a
        u2 += b
    return harmonic_mean_squares(tot, u1)[0], u1 * u1 / u2 * cell


def test_wheel_harmonic_amplitude_exact():
    """A wheel harmonic of amplitude A at n / C gives M_n = A^2 / 2, others ~0 (taper)."""
    cell, circ = 4.0 / 2048, 2.136
    x = (np.arange(10 * 1024) + 0.5) * cell
    y = 3e-6 * np.cos(2 * np.pi * 7 * x / circ + 0.4) + 1e-6 * np.cos(2 * np.pi * 40 * x / circ)
    m, l_eff = _sums(y, cell, circ, 60)
    assert m[6] == pytest.approx(0.5 * 9e-12, rel=1e-3)
    assert m[39] == pytest.approx(0.5 * 1e-12, rel=1e-3)
    others = np.delete(m, [6, 39])
    assert others.max() < 1e-4 * m[39]
    assert l_eff == pytest.approx(20.0 / 1.5, rel=1e-6)   # sin^2 taper: (sum u)^2 / sum u^2 = L / 1.5


def test_rail_leak_is_psd_over_effective_length():
    """White rail of one-sided PSD S: E[M_n] = S / L_eff (mean over 60 realisations x 60 harmonics within 5 %)."""
    cell, circ = 4.0 / 2048, 2.136
    rng = np.random.default_rng(0)
    sigma2 = 1e-12
    s_one_sided = 2 * sigma2 * cell       # white noise of variance sigma^2 per cell
    acc = np.zeros(60)
    for _ in range(60):
        m, l_eff = _sums(rng.normal(0, np.sqrt(sigma2), 10 * 1024), cell, circ, 60)
        acc += m
    assert np.mean(acc / 60) == pytest.approx(s_one_sided / l_eff, rel=0.05)


def _sums_at(y, cell, circ, orders, hop=20.0, step_cells=1024):
    basis = harmonic_basis(step_cells, cell, circ, len(orders), orders=orders)
    tot, u1 = None, 0.0
    for j in range(y.size // step_cells):
        s, a, _ = sync_harmonic_sums(y[None, j * step_cells:(j + 1) * step_cells], j * step_cells * cell, cell,
                                     circ, basis, taper_m=hop, orders=orders)
        tot = s if tot is None else tot + s
        u1 += a
    return harmonic_mean_squares(tot, u1)[0]


def test_half_orders_hold_the_rail_not_the_wheel():
    """The sums at n + 1/2: a wheel's lines leak into them through the taper's sidelobe only
    (the sin^2 window's |W(u)|^2 = (sinc u / (1 - u^2))^2 at u = L / (2C) = 4.68 bins:
    -47 dB), while a white rail's expected leak there is S / L_eff as at the harmonics."""
    cell, circ = 4.0 / 2048, 2.136
    orders = np.arange(40) + 0.5
    x = (np.arange(10 * 1024) + 0.5) * cell
    y = 3e-6 * np.cos(2 * np.pi * 7 * x / circ + 0.4)
    m = _sums_at(y, cell, circ, orders)
    u = 20.0 / (2 * circ)
    side = (np.sinc(u) / (1 - u * u)) ** 2
    assert np.max(m[[6, 7]]) <= 2.5 * side * 0.5 * 9e-12          # n = 6.5, 7.5 beside the line
    rng = np.random.default_rng(1)
    acc = np.zeros(orders.size)
    for _ in range(40):
        acc += _sums_at(rng.normal(0, 1e-6, 10 * 1024), cell, circ, orders)
    assert np.mean(acc / 40) == pytest.approx(2 * 1e-12 * cell / (20.0 / 1.5), rel=0.06)
