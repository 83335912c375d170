"""Streaming Welch equals scipy.signal.welch of the signal it windows (issue 2), and the
pre-whitening filter against its own closed forms."""

import numpy as np
import pytest
from scipy import signal

from edge.core.derivation import DerivationConfig, SectionDeriver
from edge.core.inverse import StreamingPrewhitener, design_prewhitening, prewhiten
from edge.core.receptance import transfer

FS = 10000.0
V = 10.0  # 4 m = 4000 samples exactly


def record(n_ch, seconds=12.0, seed=0):
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    a = rng.standard_normal((n, n_ch)) + 9.81  # with a gravity-like offset
    pos = np.arange(n) * (V / FS)
    return a, pos


def derive_in_blocks(a, pos, block, config):
    d = SectionDeriver(FS, config, a.shape[1])
    out = []
    for i in range(0, a.shape[0], block):
        out.extend(d.feed(a[i:i + block], pos[i:i + block]))
    out.extend(d.flush())
    return d, out


@pytest.mark.parametrize("block", [1, 7, 1000, 4096, 50000, 120000])
def test_streaming_periodogram_average_equals_scipy_welch(block):
    a, pos = record(2)
    config = DerivationConfig(mode="paper")
    d, sections = derive_in_blocks(a, pos, block, config)
    y = prewhiten(a, d.prewhitening)  # the one-shot reference of the signal that is windowed
    full = [s for s in sections if s.segments_used == 10]
    assert len(full) >= 2 * 2  # two channels x at least two complete sections
    lines = np.arange(d._first_line, d._n_lines)
    for s in full:
        i0 = int(round(s.chainage_start_m * FS / V))
        i1 = int(round(s.chainage_end_m * FS / V))
        f, p = signal.welch(y[i0:i1, s.channel], fs=FS, window="hann", nperseg=4000, noverlap=2000)
        np.testing.assert_allclose(s.prewhitened_psd[lines], p[lines], rtol=1e-9)


def test_paper_as_written_windows_the_raw_acceleration():
    a, pos = record(1, seconds=8.0, seed=3)
    d, sections = derive_in_blocks(a, pos, 1000, DerivationConfig(mode="paper", prewhiten=False))
    lines = np.arange(d._first_line, d._n_lines)
    full = [s for s in sections if s.segments_used == 10]
    assert full
    for s in full:
        i0 = int(round(s.chainage_start_m * FS / V))
        i1 = int(round(s.chainage_end_m * FS / V))
        f, p = signal.welch(a[i0:i1, 0], fs=FS, window="hann", nperseg=4000, noverlap=2000)
        np.testing.assert_allclose(s.prewhitened_psd[lines], p[lines], rtol=1e-9)
        # and the roughness PSD is v P / |H|^2 on kappa = f / v (method eq. 4)
        h2 = np.abs(transfer(2 * np.pi * f[lines])) ** 2
        np.testing.assert_allclose(s.roughness_psd[lines], V * p[lines] / h2, rtol=1e-9)


@pytest.mark.parametrize("block", [1, 333, 16384, 100000])
def test_streaming_prewhitener_equals_one_shot(block):
    rng = np.random.default_rng(1)
    x = rng.standard_normal((60000, 3)) + 2.0
    design = design_prewhitening(FS)
    ref = prewhiten(x, design)
    s = StreamingPrewhitener(design, 3)
    y = np.concatenate([s.process(x[i:i + block]) for i in range(0, len(x), block)] + [s.flush()])
    assert y.shape == x.shape
    # rounding only (FFT overlap-save against direct convolution); G_2's gain near the top
    # (it undoes G_1's bilinear warping, x20 at 0.45 f_s) scales it
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-11 * np.max(np.abs(ref)))


def test_prewhitening_inverts_h_in_the_band():
    # G H ~ 1 from the 1 m band at 5 m/s (5 Hz) to the 20 mm band at 20 m/s (1 kHz); the
    # oracle is H itself (edge.receptance), independent of the filter design
    design = design_prewhitening(FS, top_hz=2244.0)
    f = np.array([5.0, 10.0, 44.0, 100.0, 300.0, 1000.0])
    gh = design.response(f) * transfer(2 * np.pi * f)
    assert np.all(np.abs(20 * np.log10(np.abs(gh))) < 1.0)
    assert np.all(np.abs(np.angle(gh, deg=True)) < 15)
    # the exact |G H|^2 used for the division agrees with the direct sum
    np.testing.assert_allclose(design.gh_magnitude_sq(f), np.abs(gh) ** 2, rtol=1e-5)
    # the IIR part is a leaky double integrator: 1/(s + w_c)^2 in the analogue prototype
    wc = 2 * np.pi * design.corner_hz
    g1 = signal.sosfreqz(design.sos, worN=[20.0], fs=FS)[1][0]
    assert abs(g1) == pytest.approx(1 / abs(2j * np.pi * 20.0 + wc) ** 2, rel=1e-3)
