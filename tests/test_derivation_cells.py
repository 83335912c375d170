"""Inverse mode's resampling onto distance cells (edge.inverse.cell_means) and its batching.

cell_means is checked against an independent reference: the piecewise-linear interpolant of
the samples integrated interval by interval over each cell (a double loop, no running sums).
The batched inverse derivation (runs of consecutive segments resampled once, the overlap
reused) is checked against the same derivation one segment at a time, each resampled alone.
"""

import numpy as np
import pytest

import edge.core.derivation as derivation
from edge.core.derivation import DerivationConfig, SectionDeriver
from edge.core.inverse import cell_means


def reference_cells(x, y, x0, dx, n_cells):
    out = np.zeros((y.shape[0], n_cells))
    for k in range(n_cells):
        a, b = x0 + k * dx, x0 + (k + 1) * dx
        for j in range(x.size - 1):
            lo, hi = max(a, x[j]), min(b, x[j + 1])
            if hi <= lo or x[j + 1] <= x[j]:
                continue
            slope = (y[:, j + 1] - y[:, j]) / (x[j + 1] - x[j])
            out[:, k] += 0.5 * (2 * y[:, j] + slope * (lo - x[j] + hi - x[j])) * (hi - lo)
    return out / dx


STEPS = {
    "uniform, 2 samples per cell": lambda rng, n: np.full(n - 1, 1e-3),
    "irregular": lambda rng, n: rng.uniform(0, 3e-3, n - 1),
    "standing now and then": lambda rng, n: np.where(rng.random(n - 1) < 0.3, 0.0, rng.uniform(0, 5e-3, n - 1)),
    "samples sparser than cells": lambda rng, n: np.full(n - 1, 4e-3),
    "4 samples per cell": lambda rng, n: np.full(n - 1, 0.5e-3),
    "samples on the cell edges": lambda rng, n: np.full(n - 1, 1 / 1024),
}


@pytest.mark.parametrize("case", list(STEPS))
def test_cell_means_equal_the_interval_by_interval_integral(case):
    rng = np.random.default_rng(abs(hash(case)) % 2**32)
    n = 120
    x = np.r_[0.0, np.cumsum(STEPS[case](rng, n))] + 10.0
    y = rng.standard_normal((3, n))
    on_edges = case == "samples on the cell edges"
    dx = 1 / 512 if on_edges else 1.953e-3
    x0 = 10.0 if on_edges else 10.0003
    n_cells = int((x[-1] - x0) / dx) - 1
    cells, edge_index = cell_means(x, y, x0, dx, n_cells, return_edge_index=True)
    np.testing.assert_allclose(cells, reference_cells(x, y, x0, dx, n_cells), rtol=0, atol=1e-12)
    # the fractional sample index of each edge lands on the edge's position
    np.testing.assert_allclose(np.interp(edge_index, np.arange(n), x), x0 + np.arange(n_cells + 1) * dx,
                               rtol=0, atol=1e-12)


def _records(fs, accel, pos, cfg):
    d = SectionDeriver(fs, cfg, accel.shape[1])
    out = []
    for s in range(0, pos.size, 1000):
        out += d.feed(accel[s:s + 1000], pos[s:s + 1000])
    return [s.record() for s in out + d.flush()]


def test_batched_inverse_equals_one_segment_at_a_time(monkeypatch):
    fs = 5000.0
    rng = np.random.default_rng(5)
    t = np.arange(int(30 * fs)) / fs
    pos = 1.0 * t + 0.25 * t ** 2            # 1 m/s, accelerating at 0.5 m/s^2
    accel = rng.standard_normal((t.size, 2))
    cfg = DerivationConfig(mode="inverse", noise_density_mps2_per_rthz=1e-3)
    batched = _records(fs, accel, pos, cfg)

    original = SectionDeriver._inverse_cells

    def one_at_a_time(self, pending):
        self._cell_cache = None  # every segment resampled from its own samples alone
        return original(self, pending)

    monkeypatch.setattr(derivation, "_BATCH", 1)
    monkeypatch.setattr(SectionDeriver, "_inverse_cells", one_at_a_time)
    single = _records(fs, accel, pos, cfg)
    assert len(batched) == len(single) > 10
    assert sum(r["segments_used"] for r in batched) > 50
    for a, b in zip(batched, single):
        assert (a["section"], a["channel"], a["segments_used"]) == (b["section"], b["channel"], b["segments_used"])
        la = np.array([np.nan if v is None else v for v in a["levels_db"]])
        lb = np.array([np.nan if v is None else v for v in b["levels_db"]])
        np.testing.assert_array_equal(np.isnan(la), np.isnan(lb))
        np.testing.assert_allclose(la, lb, rtol=0, atol=1e-9, equal_nan=True)
        sa = np.array([np.nan if v is None else v for v in a["snr_db"]])
        sb = np.array([np.nan if v is None else v for v in b["snr_db"]])
        np.testing.assert_allclose(sa, sb, rtol=0, atol=1e-9, equal_nan=True)
