"""The few signal-processing pieces the derivation uses, without importing `scipy.signal`.

Importing `scipy.signal` costs about 1.3 s of CPU (most of it `scipy.stats` and
docstring processing; 68-102 s in the emulated HIL guest) and `scipy.fft` about 0.6 s;
the daemon builds its derivation at every start (docs/performance.md, start-up). What the
derivation needs of them is small: the periodic Hann window, a Tukey window, the
frequency response of second-order sections, the bilinear transform of a double real
pole, and the second-order-section recursion. They are computed here with numpy in the
same arithmetic, in the same order, as scipy.signal does (tests/test_dsp.py checks them
equal to the installed scipy.signal's to the last bit, and against closed forms); the
recursion is scipy's own compiled kernel, loaded from its file without the package
around it (scipy.signal.sosfilt itself where that file is not found).

All functions are pure (the inputs are not modified) except `sosfilt_inplace`.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import math
import sys
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np

fft = np.fft  # numpy's pocketfft: the same transform as scipy.fft's, without its 0.6 s import

_KERNEL_LOCK = threading.Lock()
_KERNEL: list[Callable[..., Any] | None] = []


def hann_periodic(n: int) -> np.ndarray:
    """The periodic ("DFT-even") Hann window of n points, as `scipy.signal.get_window("hann", n)`.

    w[k] = 1/2 - 1/2 cos(2 pi k / n), k = 0 .. n - 1 (dimensionless, peak 1): the
    symmetric window of n + 1 points without its last point, evaluated as
    w = 1/2 cos(0 x) + 1/2 cos(x) on x = linspace(-pi, pi, n + 1).
    """
    n = int(n)
    if n < 0:
        raise ValueError(f"a window needs n >= 0 points, got {n}")
    if n <= 1:
        return np.ones(n)
    fac = np.linspace(-np.pi, np.pi, n + 1)
    w = np.zeros(n + 1)
    for k, a in enumerate((0.5, 0.5)):
        w += a * np.cos(k * fac)
    return w[:-1]


def tukey(m: int, alpha: float) -> np.ndarray:
    """The symmetric Tukey (tapered cosine) window of m points, as `scipy.signal.windows.tukey(m, alpha)`.

    Flat (1) in the middle, a half-cosine taper over a fraction alpha/2 of the length at
    each end (alpha = 0: rectangular, 1: Hann); dimensionless, peak 1.
    """
    m = int(m)
    if m < 0:
        raise ValueError(f"a window needs m >= 0 points, got {m}")
    if m <= 1 or alpha >= 1.0:
        if m <= 1:
            return np.ones(m)
        fac = np.linspace(-np.pi, np.pi, m)  # alpha >= 1: the symmetric Hann
        w = np.zeros(m)
        for k, a in enumerate((0.5, 0.5)):
            w += a * np.cos(k * fac)
        return w
    if alpha <= 0:
        return np.ones(m)
    n = np.arange(0, m, dtype=np.float64)
    width = int(math.floor(alpha * (m - 1) / 2.0))
    n1 = n[0:width + 1]
    n2 = n[width + 1:m - width - 1]
    n3 = n[m - width - 1:]
    w1 = 0.5 * (1 + np.cos(np.pi * (-1 + 2.0 * n1 / alpha / (m - 1))))
    w2 = np.ones(n2.shape)
    w3 = 0.5 * (1 + np.cos(np.pi * (-2.0 / alpha + 1 + 2.0 * n3 / alpha / (m - 1))))
    return np.concatenate((w1, w2, w3))


def _polyval_zm1(c: np.ndarray, zm1: np.ndarray) -> np.ndarray:
    # Horner in z^-1 from the highest power down: c[0] + z^-1 (c[1] + z^-1 c[2] ...)
    c0 = np.full(zm1.shape, c[-1], dtype=complex)
    for i in range(2, c.shape[0] + 1):
        c0 = c[-i] + c0 * zm1
    return c0


def sos_response(sos: np.ndarray, freq_hz, sample_rate_hz: float) -> np.ndarray:
    """Complex response of a cascade of second-order sections at frequencies f [Hz].

    H(f) = prod_j (b0 + b1 z^-1 + b2 z^-2) / (a0 + a1 z^-1 + a2 z^-2), z = exp(j 2 pi f / f_s),
    for `sos` rows (b0, b1, b2, a0, a1, a2) (scipy's layout); as
    `scipy.signal.sosfreqz(sos, worN=f, fs=f_s)[1]`. Returns a complex array of f's shape (1-D at least).
    """
    sos = np.atleast_2d(np.asarray(sos, dtype=float))
    if sos.ndim != 2 or sos.shape[1] != 6 or sos.shape[0] < 1:
        raise ValueError(f"sos must have shape (n_sections >= 1, 6), got {sos.shape}")
    w = np.atleast_1d(np.asarray(freq_hz, dtype=float))
    w = 2 * math.pi * w / float(sample_rate_hz)
    zm1 = np.exp(-1j * w)
    h: Any = 1.0
    for row in sos:
        h *= _polyval_zm1(row[:3], zm1) / _polyval_zm1(row[3:], zm1)
    return h


def double_pole_sos(corner_hz: float, sample_rate_hz: float) -> np.ndarray:
    """The leaky double integrator G_1(s) = 1 / (s + w_c)^2, w_c = 2 pi f_c, bilinear-transformed.

    One second-order section (1, 6) in scipy's layout: the two poles at
    p = (2 f_s - w_c) / (2 f_s + w_c), the two zeros at z = -1 (the zeros at infinity moved
    to Nyquist), gain k = 1 / (2 f_s + w_c)^2 so that the DC gain is 1 / w_c^2 [s^2];
    as `scipy.signal.zpk2sos(*scipy.signal.bilinear_zpk([], [-w_c] * 2, 1, f_s))`.
    """
    fs2 = 2.0 * float(sample_rate_hz)
    wc = 2 * np.pi * float(corner_hz)
    p = (fs2 - wc) / (fs2 + wc)
    k = 1.0 / ((fs2 + wc) * (fs2 + wc))
    b = k * np.poly(np.array([-1.0, -1.0]))
    a = np.poly(np.array([p, p]))
    return np.concatenate([b, a])[None, :]


def _sosfilt_kernel() -> Callable[..., Any] | None:
    """scipy.signal's compiled second-order-section kernel, `_sosfilt(sos, x, zi)` (in place
    on C-contiguous x (signals, n) and zi (signals, sections, 2)), or None.

    Taken from `scipy.signal` when that is imported already; otherwise loaded from its
    extension file next to scipy.signal's package, without running the package's
    `__init__` (which is what costs the second), and registered under its own name so
    that a later `import scipy.signal` shares it.
    """
    with _KERNEL_LOCK:
        if _KERNEL:
            return _KERNEL[0]
        kernel = None
        name = "scipy.signal._sosfilt"
        try:
            module = sys.modules.get(name)
            if module is None:
                import scipy

                spec = None
                for suffix in importlib.machinery.EXTENSION_SUFFIXES:
                    path = Path(scipy.__file__).parent / "signal" / f"_sosfilt{suffix}"
                    if path.exists():
                        spec = importlib.util.spec_from_file_location(
                            name, path, loader=importlib.machinery.ExtensionFileLoader(name, str(path)))
                        break
                if spec is not None and spec.loader is not None:
                    module = importlib.util.module_from_spec(spec)
                    spec.loader.exec_module(module)
                    sys.modules.setdefault(name, module)
            kernel = getattr(module, "_sosfilt", None)
        except Exception:  # noqa: BLE001 - any layout we do not know: scipy.signal.sosfilt below
            kernel = None
        _KERNEL.append(kernel)
        return kernel


def sosfilt_inplace(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> None:
    """y = the cascade `sos` applied to each row of x, in place; zi carries the state.

    x: C-contiguous float64 (signals, n), overwritten with the output; zi: C-contiguous
    float64 (signals, sections, 2), the transposed-direct-form state of each section
    (scipy's zi layout per signal), updated to the state after the last sample. The
    arithmetic of `scipy.signal.sosfilt` (its own kernel when available).
    """
    kernel = _sosfilt_kernel()
    sos = np.ascontiguousarray(sos, dtype=float)
    if kernel is not None:
        kernel(sos, x, zi)
        return
    from scipy import signal  # pragma: no cover - a scipy without the private kernel

    y, zf = signal.sosfilt(sos, x, axis=-1, zi=np.moveaxis(zi, 1, 0))  # pragma: no cover
    x[...] = y  # pragma: no cover
    zi[...] = np.moveaxis(zf, 0, 1)  # pragma: no cover


def sosfilt(sos: np.ndarray, x, axis: int = -1, zi=None):
    """`scipy.signal.sosfilt(sos, x, axis, zi)`: y along `axis`, and the final state when zi is given.

    zi, when given, has scipy's shape (sections, ..., 2, ...) (2 in place of the filtered
    axis); the output has x's shape (float64). Neither input is modified.
    """
    sos = np.ascontiguousarray(np.atleast_2d(np.asarray(sos, dtype=float)))
    n_s = sos.shape[0]
    x = np.asarray(x, dtype=float)
    axis = axis % x.ndim
    xm = np.moveaxis(x, axis, -1)
    shape = xm.shape
    xc = np.array(xm.reshape(-1, shape[-1]), dtype=float, order="C")  # a copy, filtered in place
    if zi is not None:
        zi_a = np.asarray(zi, dtype=float)
        want = (n_s,) + x.shape[:axis] + (2,) + x.shape[axis + 1:]
        if zi_a.shape != want:
            raise ValueError(f"zi must have shape {want} for x of shape {x.shape} along axis {axis}, "
                             f"got {zi_a.shape}")
        zm = np.moveaxis(zi_a, (0, axis + 1), (-2, -1))
        zshape = zm.shape
        zc = np.ascontiguousarray(zm.reshape(-1, n_s, 2)).copy()
    else:
        zshape = None
        zc = np.zeros((xc.shape[0], n_s, 2))
    sosfilt_inplace(sos, xc, zc)
    y = np.moveaxis(xc.reshape(shape), -1, axis)
    if zshape is None:
        return y
    zf = np.moveaxis(zc.reshape(zshape), (-2, -1), (0, axis + 1))
    return y, zf
