"""Issue 17: quality flags a user can act on. Sections with fewer than K segments flagged
with their count, bands whose statistical uncertainty exceeds the tolerance named (the
formula checked against a Monte Carlo of plain numpy periodograms), speeds above v_max
flagged, and the settling of the pre-whitening named as such (not `missing-samples`)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from edge.core.derivation import DerivationConfig, SectionDeriver, derive_sections
from edge.core.quality import band_uncertainty_db, band_variance_factors

FS = 2000.0
NOPW = DerivationConfig(prewhiten=False, mode="paper")


def _noise(n, seed=1):
    return np.random.default_rng(seed).standard_normal(n)


def test_band_uncertainty_matches_a_monte_carlo_of_welch_in_a_band():
    """Relative SD of a band's mean square, 10 Hann segments at 50 % overlap, Gaussian white
    data: the closed form against 1500 independent realisations (scipy/numpy only)."""
    rng = np.random.default_rng(7)
    n, k = 256, 10
    w = signal.get_window("hann", n)
    x = rng.standard_normal((1500, n * (k + 1) // 2))
    segs = np.stack([x[:, i * n // 2: i * n // 2 + n] for i in range(k)], axis=1)
    segs = (segs - segs.mean(axis=2, keepdims=True)) * w
    p = (np.abs(np.fft.rfft(segs, axis=2)) ** 2).mean(axis=1)  # (realisations, lines)
    j = np.arange(p.shape[1])
    for centre in (1.0, 10.6, 34.2):  # a band narrower than a line, ~2.5 lines, ~8 lines
        lo, hi = centre * 10 ** -0.05, centre * 10 ** 0.05
        wgt = np.clip(np.minimum(hi, j + 0.5) - np.maximum(lo, j - 0.5), 0, None)
        ms = p @ wgt
        mc_eps = ms.std() / ms.mean()
        eps = 10 ** (band_uncertainty_db(band_variance_factors(p.shape[1], 1.0, [centre]), k)[0] / 10) - 1
        assert eps == pytest.approx(mc_eps, rel=0.12), centre


def test_few_segments_flagged_with_their_count_and_uncertain_bands_named():
    n = int(100 / 10 * FS)
    pos = np.arange(n) * 10 / FS
    valid = np.ones(n, dtype=bool)
    valid[int(41.0 / 10 * FS):int(55.0 / 10 * FS)] = False  # most of section 2 (40-62 m) lost
    secs = {s.index: s for s in derive_sections(_noise(n), FS, pos, NOPW, valid=valid)}
    s2 = secs[2]
    assert 0 < s2.segments_used < 10
    assert f"few-segments:{s2.segments_used}/10" in s2.quality
    flag = next(q for q in s2.quality if q.startswith("uncertain-bands:"))
    assert "1," in flag or flag.endswith(":1")  # the 1 m band holds less than one line
    full = secs[0]
    assert full.segments_used == 10 and not any(q.startswith("few-segments") for q in full.quality)
    # with all 10 segments only the bands narrower than about 1.5 lines stay uncertain
    full_flag = next((q for q in full.quality if q.startswith("uncertain-bands:")), "")
    assert len(full_flag.split(",")) < len(flag.split(","))


def test_speed_above_v_max_flagged():
    v = 22.0
    n = int(80 / v * FS)
    pos = np.arange(n) * v / FS
    cfg = DerivationConfig(prewhiten=False, mode="paper", v_max_mps=20.0, lambda_min_m=0.03)
    secs = derive_sections(_noise(n), FS, pos, cfg)
    assert secs and all("over-v-max" in s.quality for s in secs if s.segments_used)
    ok = derive_sections(_noise(n), FS, pos, DerivationConfig(prewhiten=False, mode="paper", v_max_mps=25.0,
                                                               lambda_min_m=0.0375))
    assert not any("over-v-max" in s.quality for s in ok)


def test_settling_after_the_start_is_named_settling():
    n = int(200 / 10 * FS)
    pos = np.arange(n) * 10 / FS
    d = SectionDeriver(FS, DerivationConfig(), 1)
    secs = d.feed(_noise(n), pos) + d.flush()
    first = min(secs, key=lambda s: s.index)
    assert first.segments_discarded.get("settling", 0) > 0
    assert all("missing-samples" not in s.segments_discarded for s in secs)
