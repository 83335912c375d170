"""edge.core.dsp against scipy.signal, the peer library it stands in for (issue 21: the
derivation is built without importing scipy.signal).

Equal to the last bit where both run the same arithmetic on numpy >= 2 (windows, the
bilinear double pole, the recursion's kernel); the response to 1e-15 of its magnitude
(the same Horner sums); plus the closed forms each stands for, so that a change of
scipy's that both followed would still be caught.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from edge.core import dsp

NUMPY2 = int(np.__version__.split(".")[0]) >= 2


@pytest.mark.parametrize("n", [0, 1, 2, 3, 7, 64, 1000, 2048, 65536])
def test_hann_periodic_is_scipys_get_window_hann(n):
    w = dsp.hann_periodic(n)
    ref = signal.get_window("hann", n) if n else np.ones(0)
    assert w.shape == (n,)
    assert np.array_equal(w, ref)
    if n > 1:  # closed form: 1/2 - 1/2 cos(2 pi k / n)
        k = np.arange(n)
        np.testing.assert_allclose(w, 0.5 - 0.5 * np.cos(2 * np.pi * k / n), atol=1e-15)


@pytest.mark.parametrize("m", [1, 2, 3, 5, 1001, 1335])
@pytest.mark.parametrize("alpha", [0.0, 0.25, 0.5, 1.0])
def test_tukey_is_scipys(m, alpha):
    w = dsp.tukey(m, alpha)
    assert np.array_equal(w, signal.windows.tukey(m, alpha))
    if m > 2:
        assert w[0] == pytest.approx(0.0, abs=1e-15) or alpha == 0.0
        np.testing.assert_allclose(w, w[::-1], atol=1e-15)  # symmetric


@pytest.mark.parametrize("fs", [1000.0, 3333.3, 10000.0, 25600.0])
@pytest.mark.parametrize("fc", [0.3, 0.5, 2.0])
def test_double_pole_sos_is_scipys_bilinear(fs, fc):
    sos = dsp.double_pole_sos(fc, fs)
    z, p, k = signal.bilinear_zpk([], [-2 * np.pi * fc] * 2, 1.0, fs)
    assert np.array_equal(sos, signal.zpk2sos(z, p, k))
    # closed form: DC gain 1 / w_c^2 (the analog G_1(0)), a zero at Nyquist
    wc = 2 * np.pi * fc
    h = dsp.sos_response(sos, [0.0, fs / 2], fs)
    # a(1) = 1 - 2p + p^2 = (1 - p)^2 ~ (w_c / f_s)^2 is a difference of O(1) terms: eps / (1 - p)^2
    p = (2 * fs - wc) / (2 * fs + wc)
    assert h[0].real == pytest.approx(1 / wc ** 2, rel=8 * np.finfo(float).eps / (1 - p) ** 2)
    assert abs(h[1]) < 1e-12 / wc ** 2


def test_sos_response_is_scipys_sosfreqz():
    rng = np.random.default_rng(1)
    fs = 10000.0
    sos = np.vstack([dsp.double_pole_sos(0.5, fs), signal.butter(4, 300, fs=fs, output="sos")])
    f = np.concatenate([[0.0], rng.uniform(0, fs / 2, 500), [fs / 2]])
    h = dsp.sos_response(sos, f, fs)
    ref = signal.sosfreqz(sos, worN=f, fs=fs)[1]
    assert np.max(np.abs(h - ref)) <= 1e-15 * np.max(np.abs(ref))
    # one section by its definition, z = exp(j 2 pi f / fs)
    z = np.exp(2j * np.pi * f / fs)
    b, a = sos[0, :3], sos[0, 3:]
    direct = (b[0] + b[1] / z + b[2] / z ** 2) / (a[0] + a[1] / z + a[2] / z ** 2)
    np.testing.assert_allclose(dsp.sos_response(sos[:1], f, fs), direct, rtol=1e-9, atol=1e-30)  # Nyquist: a zero


def test_sosfilt_is_scipys_along_either_axis_with_and_without_state():
    rng = np.random.default_rng(2)
    sos = np.vstack([dsp.double_pole_sos(0.5, 10000.0), signal.butter(2, 0.1, output="sos")])
    x = rng.standard_normal((3, 500))
    assert np.array_equal(dsp.sosfilt(sos, x), signal.sosfilt(sos, x))
    zi = rng.standard_normal((2, 500, 2))
    y, zf = dsp.sosfilt(sos, x.T, axis=0, zi=zi[:, :3, :].transpose(0, 2, 1))
    y_ref, zf_ref = signal.sosfilt(sos, x.T, axis=0, zi=zi[:, :3, :].transpose(0, 2, 1))
    assert np.array_equal(y, y_ref) and np.array_equal(zf, zf_ref)
    x0 = x.copy()
    dsp.sosfilt(sos, x)
    assert np.array_equal(x, x0)  # the input is left alone
    with pytest.raises(ValueError, match="zi must have shape"):
        dsp.sosfilt(sos, x, zi=np.zeros((2, 2)))


def test_sosfilt_first_order_recursion_closed_form():
    # y_n = a y_{n-1} + (1 - a) x_n as a section: a step reaches 1 - a^(n+1)
    a = 0.9
    sos = np.array([[1 - a, 0, 0, 1, -a, 0]])
    y = dsp.sosfilt(sos, np.ones(50))
    np.testing.assert_allclose(y, 1 - a ** np.arange(1, 51), rtol=1e-13)


def test_fft_is_scipys_transform():
    from scipy import fft as sfft

    x = np.random.default_rng(3).standard_normal((4, 4000))
    a, b = dsp.fft.rfft(x, axis=-1), sfft.rfft(x, axis=-1)
    if NUMPY2:  # the same pocketfft: the same bits
        assert np.array_equal(a, b)
    assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b))
    assert math.isclose(float(np.sum(x[0] ** 2)), float(np.sum(np.abs(np.fft.fft(x[0])) ** 2)) / 4000, rel_tol=1e-12)


def test_scipy_signal_imported_after_the_kernel_alone_still_works():
    # the daemon loads the kernel without scipy.signal; a later `import scipy.signal` in the
    # same process (a plot, a depot command) must share it, not fail on a second load
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = """
import sys
import numpy as np
from edge.core import dsp
assert dsp._sosfilt_kernel() is not None and "scipy.signal" not in sys.modules
from scipy import signal
sos = dsp.double_pole_sos(0.5, 1e4)
x = np.random.default_rng(0).standard_normal((2, 500))
assert np.array_equal(signal.sosfilt(sos, x), dsp.sosfilt(sos, x))
print("ok")
"""
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
