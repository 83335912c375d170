"""Speed-independent pre-whitening of the axle-box acceleration (a band-limited 1/H in time).

The roughness-to-acceleration transfer H(omega) (method eq. 3) depends on omega only,
so its inverse is a fixed filter in time, whatever the speed. Applying an
approximation G(omega) ~ 1/H(omega) to the acceleration stream before the Hann window
makes the windowed spectrum nearly white in roughness terms, so the window's leakage
no longer carries the omega^2 rise and the 44 Hz resonance of H from strong lines
into weak ones. The derivation then divides each segment's periodogram by the exact
|G H|^2 at that segment's own line frequencies (edge.spectra), so G need not be exact,
only smooth.

G is the cascade of
  * an IIR leaky double integrator G_1(s) = 1 / (s + omega_c)^2 (one biquad, bilinear
    transform): 1/s^2 above the corner f_c; a sensor offset c becomes the constant
    c / omega_c^2, which each segment's mean removal takes out;
  * a linear-phase-delayed FIR G_2 ~ 1/Q(omega), Q = H / (-omega^2) = 1 / (1 - m_w omega^2
    (H_r + 1/k_H)), designed by frequency sampling of the complex 1/Q (magnitude clamped
    above f_top), delayed by D = (M-1)/2 samples and Tukey-windowed. 1/Q contains the rail
    receptance only (no coupled resonance), so a short FIR (0.1 s) represents it.
The FIR's delay D is removed exactly: output sample n is aligned with input sample n.

After a start (or a break in the stream) G_1's state does not hold the unknown past, and
the zero-state output misses a transient that decays only with 1/omega_c (0.32 s at
0.5 Hz; the envelope needs 4.16 s to fall to 1e-4). That transient lies in the span of
G_1's two free responses, so it is estimated from the first seconds of output and taken
off (`settle_initial_state`, docs/derivation.md "Settling"): the output is usable after
the FIR's length instead of the envelope's settling time.

`prewhiten` is the one-shot reference; `StreamingPrewhitener` gives the same samples
for any block sizes, in fixed memory (overlap-save FFT convolution).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from edge.core import dsp
from edge.core.params import VehicleTrack
from edge.core.receptance import transfer, transfer_magnitude_sq

# the design and the stream without importing scipy.signal (1.3 s) or scipy.fft (0.6 s):
# edge.core.dsp computes what they did in the same arithmetic (docs/performance.md, start-up)
sfft = dsp.fft

_TABLE_POINTS = 1 << 17  # fine grid for |G_2 H|^2: fs / 2^17 spacing (0.076 Hz at 10 kHz)


@dataclass(frozen=True, eq=False)
class Prewhitening:
    """A designed pre-whitening filter and its exact response.

    Attributes:
        sample_rate_hz: f_s the filter was designed for [Hz].
        sos: second-order sections of the IIR part G_1 (scipy layout), or an identity section.
        taps: FIR part G_2 (length M, odd).
        delay_samples: D = (M - 1) / 2, removed from the output.
        settle_samples: samples after a start or a gap during which the output is not trusted.
        corner_hz, top_hz: design corner of G_1 and top of the 1/Q design band [Hz].
        params: the VehicleTrack whose H the filter inverts.
        fit_samples: K, the IIR outputs over which the state missing after a start or a
            break is estimated and taken off (`settle_initial_state`); 0: not estimated
            (the output then needs the envelope's settling time).
        axle_spacing_m: > 0: the response the cells carry uses the rail's coupled transfer
            with a second wheel that far (receptance.transfer_magnitude_sq); G is unchanged.
    """

    sample_rate_hz: float
    sos: np.ndarray
    taps: np.ndarray
    delay_samples: int
    settle_samples: int
    corner_hz: float
    top_hz: float
    params: VehicleTrack
    _table: np.ndarray = field(repr=False)
    _fast: tuple | None = field(default=None, repr=False)
    fit_samples: int = 0
    axle_spacing_m: float = 0.0

    def _tables(self) -> tuple:
        """Tables on the grid f_i = i f_s / 2^17 (built on first use, inverse mode only).

        (|G H|^2, |G H|^2 sinc^4(f/f_s), |G|^2 sinc^4(f/f_s)): the response G leaves, that
        response times the linear interpolation's sinc^4, and the gain of G on white noise
        times the same sinc^4.
        """
        if self._fast is None:
            ft = np.arange(_TABLE_POINTS // 2 + 1) * self.sample_rate_hz / _TABLE_POINTS
            h2 = transfer_magnitude_sq(ft, self.params, self.axle_spacing_m)
            gh = self.gh_magnitude_sq(ft)
            s4 = np.sinc(ft / self.sample_rate_hz) ** 4
            g2 = np.empty_like(gh)
            np.divide(gh, h2, out=g2, where=h2 > 0)
            g2[0] = g2[1]  # H(0) = 0: the limit from above (never used below G's corner)
            object.__setattr__(self, "_fast", (gh, gh * s4, g2 * s4))
        assert self._fast is not None
        return self._fast

    def response_fast(self, freq_hz, noise: bool = False):
        """(|G H|^2, |G H|^2 s4, |G|^2 s4 or None) at freq_hz, s4 = sinc^4(f / f_s).

        Linear interpolation in tables of spacing f_s / 2^17 (0.076 Hz at 10 kHz), one index
        computation for all three: for the inverse mode's response averages, where a
        relative error of 1e-3 near the corner of G_1 (below 1 Hz) does not matter;
        elsewhere below 1e-5. Frequencies outside [0, f_s/2] are clamped.
        """
        tables = self._tables()
        j = np.asarray(freq_hz, dtype=float) * (_TABLE_POINTS / self.sample_rate_hz)
        np.clip(j, 0, tables[0].size - 1.000001, out=j)
        i = j.astype(np.intp)
        j -= i
        out = []
        for t in (tables if noise else tables[:2]):
            lo = np.take(t, i)
            v = np.take(t, i + 1)
            v -= lo
            v *= j
            v += lo
            out.append(v)
        return out[0], out[1], (out[2] if noise else None)

    @property
    def is_identity(self) -> bool:
        return self.taps.size == 1 and self.sos.shape[0] == 1 and np.array_equal(self.sos[0], [1, 0, 0, 1, 0, 0])

    def response(self, freq_hz) -> np.ndarray:
        """Exact complex response G(f) of the cascade, with the delay D removed (direct sums)."""
        f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
        g1 = dsp.sos_response(self.sos, f, self.sample_rate_hz)
        n = np.arange(self.taps.size) - self.delay_samples
        g2 = np.exp(-2j * np.pi * np.outer(f, n) / self.sample_rate_hz) @ self.taps
        return g1 * g2

    def gh_magnitude_sq(self, freq_hz) -> np.ndarray:
        """|G(f) H(f)|^2 [dimensionless when G ~ 1/H] at frequencies 0 <= f <= f_s/2.

        |G_1|^2 is evaluated exactly; |G_2 Q|^2 = |G_2 H|^2 / omega^4 (-> 1 at low frequency,
        smooth: G_2 ~ 1/Q) by linear interpolation in a table of spacing f_s / 2^17
        (relative error below 1e-5). Without an FIR (no pre-whitening), |H|^2 is exact.
        """
        f = np.asarray(freq_hz, dtype=float)
        f1 = np.atleast_1d(f)
        g1 = dsp.sos_response(self.sos, f1, self.sample_rate_hz)
        g1sq = g1.real ** 2 + g1.imag ** 2
        if self.taps.size == 1:
            h = transfer(2 * np.pi * f1, self.params)
            out = g1sq * (h.real ** 2 + h.imag ** 2) * self.taps[0] ** 2
        else:
            df = self.sample_rate_hz / _TABLE_POINTS
            w2 = (2 * np.pi * f1) ** 2
            out = g1sq * (w2 * w2) * np.interp(f1 / df, np.arange(self._table.size), self._table)
        if self.axle_spacing_m:
            # the rail's coupled |H_c|^2 in place of |H|^2 (transfer_magnitude_sq): G still inverts H
            h1 = transfer_magnitude_sq(f1, self.params)
            hc = transfer_magnitude_sq(f1, self.params, self.axle_spacing_m)
            out = out * np.divide(hc, h1, out=np.ones_like(hc), where=h1 > 0)
        return out.reshape(f.shape)


def design_prewhitening(sample_rate_hz: float, params: VehicleTrack = VehicleTrack(),
                        top_hz: float | None = None, corner_hz: float = 0.5,
                        fir_duration_s: float = 0.1, settle_rel: float = 1e-4,
                        settle_fit_s: float = 1.0) -> Prewhitening:
    """Design G ~ 1/H for a sample rate.

    Parameters
    ----------
    sample_rate_hz : float
        f_s [Hz], > 0.
    params : VehicleTrack
        Parameters of H (method eq. 3).
    top_hz : float, optional
        Top of the band where G_2 follows 1/Q; above it |G_2| is held (default 0.45 f_s).
    corner_hz : float
        Corner f_c of the leaky double integrator G_1 [Hz] (0.5 Hz: |G_1| (2 pi f)^2 is
        within 0.05 dB of 1 above 5 Hz, the 1 m band at 5 m/s).
    fir_duration_s : float
        Length of G_2 [s] (M = odd number of taps nearest to it).
    settle_rel : float
        Without the state estimate (settle_fit_s = 0), the settling time is where the
        envelope of G_1's impulse response stays below settle_rel times its peak, plus
        the FIR length.
    settle_fit_s : float
        Length [s] of the IIR output after a start or a break over which G_1's missing
        state is estimated and taken off (`settle_initial_state`); the settling time is
        then the FIR's length (its half before and after a sample). 0: no estimate.
    """
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ValueError(f"sample_rate_hz must be finite and > 0, got {sample_rate_hz!r}")
    fs = float(sample_rate_hz)
    if top_hz is None:
        top_hz = 0.45 * fs
    if not (0 < top_hz <= fs / 2):
        raise ValueError(f"top_hz must be in (0, f_s/2 = {fs / 2}], got {top_hz!r}")
    if not (0 < corner_hz < top_hz / 10):
        raise ValueError(f"corner_hz must be in (0, top_hz/10), got {corner_hz!r}")
    if not (fir_duration_s > 0):
        raise ValueError(f"fir_duration_s must be > 0, got {fir_duration_s!r}")
    if not (math.isfinite(settle_fit_s) and settle_fit_s >= 0):
        raise ValueError(f"settle_fit_s must be finite and >= 0, got {settle_fit_s!r}")
    wc = 2 * np.pi * corner_hz
    sos = dsp.double_pole_sos(corner_hz, fs)  # 1 / (s + w_c)^2, bilinear

    m = 2 * int(round(fir_duration_s * fs / 2)) + 1
    m = max(m, 3)
    d = (m - 1) // 2
    nf = 1 << int(math.ceil(math.log2(8 * m)))
    f = np.arange(nf // 2 + 1) * fs / nf
    w = 2 * np.pi * f
    inv_q = np.ones(f.size, dtype=complex)
    inv_q[1:] = (-w[1:] ** 2) / transfer(w[1:], params)
    # the bilinear transform compresses G_1's frequency axis towards f_s/2 (|G_1| omega^2
    # is 0.83 at 0.16 f_s): G_2 also undoes that, so that G H ~ 1 up to its top at any rate
    i_top = int(np.searchsorted(f, top_hz))
    n_w = min(i_top + 1, f.size)  # through the top, so that the magnitude held above it is continuous
    g1_d = dsp.sos_response(sos, f[:n_w], fs)
    inv_q[:n_w] *= (1.0 / (1j * w[:n_w] + wc) ** 2) / g1_d
    if i_top < f.size:
        inv_q[i_top:] *= np.abs(inv_q[i_top]) / np.abs(inv_q[i_top:])
    taps = np.fft.irfft(inv_q * np.exp(-2j * np.pi * f * d / fs), nf)[:m]
    taps = taps * dsp.tukey(m, 0.5)

    # settling of G_1: envelope of its impulse response
    n_imp = int(60 / corner_hz * fs / (2 * np.pi)) + 16
    imp = dsp.sosfilt(sos, np.r_[1.0, np.zeros(n_imp - 1)])
    env = np.abs(imp)
    above = np.nonzero(env > settle_rel * env.max())[0]
    settle = int(above[-1] + 1) + m
    fit_n = int(round(settle_fit_s * fs))
    if fit_n:
        # measured (bench/settle.py): with the state estimated over 1 s, the segments from
        # 0.2 s after a cold start are within 0.006 dB of a long run-in's; what is left
        # is the FIR's reach into the past, one FIR length
        fit_n = max(fit_n, 4 * m)
        settle = m

    # table of |G_2 Q|^2, Q = H / (-omega^2), Q(0) = 1 (the magnitude does not depend on the delay)
    g2 = np.fft.rfft(taps, _TABLE_POINTS)
    ft = np.arange(_TABLE_POINTS // 2 + 1) * fs / _TABLE_POINTS
    q2 = np.ones(ft.size)
    hq = transfer(2 * np.pi * ft[1:], params)
    q2[1:] = (hq.real ** 2 + hq.imag ** 2) / (2 * np.pi * ft[1:]) ** 4
    table = (g2.real ** 2 + g2.imag ** 2) * q2
    return Prewhitening(fs, sos, taps, d, settle, float(corner_hz), float(top_hz), params, table,
                        fit_samples=fit_n)


def _zero_input_responses(sos: np.ndarray, n: int) -> np.ndarray:
    """Phi (2 S, n): the output of the cascade `sos` (S sections) with no input, from each
    unit state of its transposed direct form (scipy's zi layout, (S, 2), flattened)."""
    n_s = sos.shape[0]
    phi = np.empty((2 * n_s, n))
    for j in range(2 * n_s):
        zi = np.zeros((n_s, 2))
        zi.flat[j] = 1.0
        phi[j] = dsp.sosfilt(sos, np.zeros(n), zi=zi)[0]
    return phi


def settle_initial_state(sos: np.ndarray, u: np.ndarray, n_fit: int) -> tuple[np.ndarray, np.ndarray]:
    """The part of G_1's output that a start (or a break) left out, estimated from the output.

    u (C, n) is the output of the cascade `sos` started at rest (or run through a break)
    instead of from the state s the true input's past leaves. By linearity
    u = u_true - Phi^T s, Phi the responses to the unit states (`_zero_input_responses`).
    s is estimated by least squares over the first K = min(n_fit, n) samples, with a
    constant c beside it (the sensor offset through G_1, which the segments' mean removal
    takes out anyway):

        (c, s_hat) = argmin sum_{k<K} (u_k - c - Phi_k^T s)^2,    u_settled = u - Phi^T s_hat

    What s_hat leaves is the true output's own projection on Phi: slow content (below the
    corner) that the steady output carries anyway. Returns (u_settled (C, n), dz (C, S, 2)):
    dz is to be subtracted from the filter's state after the n samples (the same
    correction carried on: the zero-input evolution of s_hat).
    """
    u = np.atleast_2d(np.asarray(u, dtype=float))
    n = u.shape[1]
    n_s = sos.shape[0]
    k = min(int(n_fit), n)
    dz = np.zeros((u.shape[0], n_s, 2))
    if k < 2 * n_s + 2:  # too short to tell the modes from the constant: leave it
        return u.copy(), dz
    phi = _zero_input_responses(sos, n)
    a = np.vstack([np.ones(k), phi[:, :k]]).T  # (K, 1 + 2S)
    coef, *_ = np.linalg.lstsq(a, u[:, :k].T, rcond=None)
    s_hat = coef[1:]  # (2S, C)
    out = np.empty_like(u)
    zeros = np.zeros(n)
    for c in range(u.shape[0]):
        # Phi^T s_hat and the state it ends in from one run, so that the two agree exactly
        y, dz[c] = dsp.sosfilt(sos, zeros, zi=s_hat[:, c].reshape(n_s, 2))
        out[c] = u[c] - y
    return out, dz


def identity_prewhitening(sample_rate_hz: float, params: VehicleTrack = VehicleTrack()) -> Prewhitening:
    """No pre-whitening (the paper's procedure exactly): G = 1, |G H|^2 = |H|^2."""
    fs = float(sample_rate_hz)
    return Prewhitening(fs, np.array([[1.0, 0, 0, 1.0, 0, 0]]), np.array([1.0]), 0, 0, 0.0, fs / 2,
                        params, np.ones(1))


def prewhiten(accel, design: Prewhitening) -> np.ndarray:
    """One-shot reference: y = G a along axis 0, delay removed, the input held at both ends.

    The first sample a[0] is subtracted first (a sensor offset then makes neither a step
    nor a large constant whose rounding would swamp the weak lines; the difference,
    the constant G(0) a[0], is removed with each segment's mean), the input before the
    start is taken as a[0] (zero state), the state that left out is estimated over the
    first `design.fit_samples` outputs and taken off (`settle_initial_state`), the first
    IIR output is held before the start and the last after the end.
    """
    a = np.asarray(accel, dtype=float)
    squeeze = a.ndim == 1
    if squeeze:
        a = a[:, None]
    n = a.shape[0]
    a = a - a[0][None, :]  # G(a - a0) = G a - G(0) a0: a constant, removed with each segment's mean
    if design.fit_samples and n:
        # as the stream does it: the first K outputs settled, the rest from the corrected state
        k = min(n, design.fit_samples)
        u0, zf = dsp.sosfilt(design.sos, a[:k], axis=0, zi=np.zeros((design.sos.shape[0], 2, a.shape[1])))
        u0, dz = settle_initial_state(design.sos, u0.T, k)
        if k < n:
            u1 = dsp.sosfilt(design.sos, a[k:], axis=0, zi=zf - np.moveaxis(dz, 0, 2))[0]
            u = np.concatenate([u0.T, u1])
        else:
            u = u0.T
    else:
        u = dsp.sosfilt(design.sos, a, axis=0)
    m, d = design.taps.size, design.delay_samples
    up = np.concatenate([np.repeat(u[:1], m - 1, axis=0), u, np.repeat(u[-1:], d, axis=0)])
    y = np.stack([np.convolve(up[:, c], design.taps)[m - 1 + d: m - 1 + d + n] for c in range(a.shape[1])], axis=1)
    return y[:, 0] if squeeze else y


class StreamingPrewhitener:
    """Block-wise `prewhiten` in fixed memory: overlap-save FFT convolution after the IIR.

    `process(block)` takes (n, C) samples and returns the output samples complete so far,
    in order (output k is G a at input k); the latency is D plus up to one FFT block,
    and after the start and each `resettle_cf()` K = design.fit_samples more while G_1's
    missing state is estimated (`settle_initial_state`).
    `flush()` returns the rest, holding the last IIR output after the end (as `prewhiten`).
    `process_cf` / `flush_cf` do the same on channel-first (C, n) arrays (no transposes).
    """

    def __init__(self, design: Prewhitening, n_channels: int):
        self.design = design
        self.n_channels = int(n_channels)
        m = design.taps.size
        self._m = m
        # a long FFT block amortises the per-call cost; about 1.6 s of samples at most
        # (latency: D plus one block, 1.6 s at 10 kHz and at 1.34 kHz alike)
        self._nfft = 1 << int(math.ceil(math.log2(max(8 * m, 1.6 * design.sample_rate_hz, 256))))
        self._block = self._nfft - (m - 1)
        self._taps_f = sfft.rfft(design.taps, self._nfft)[None, :]
        self._sos = np.ascontiguousarray(design.sos, dtype=float)
        self._zi: np.ndarray | None = None
        # FIR input window (channel-first): the last M-1 IIR outputs, then up to `block` new ones
        self._buf = np.zeros((self.n_channels, self._nfft))
        self._fill = m - 1
        self._skip = design.delay_samples
        self._identity = design.is_identity
        self._received = 0
        self._emitted = 0
        self._last_u: np.ndarray | None = None
        # settling (settle_initial_state): IIR outputs held back until K of them are in,
        # after the start and after each `resettle_cf()`; K samples at most
        self._fit_n = int(design.fit_samples)
        self._held: list[np.ndarray] = []
        self._n_held = 0
        self._settling = self._fit_n > 0
        self._started = False

    def _iir(self, at: np.ndarray) -> np.ndarray:
        if self._zi is None:
            self._a0 = at[:, :1].copy()
            # scipy's kernel keeps its state as (signals, sections, 2)
            self._zi = np.zeros((self.n_channels, self.design.sos.shape[0], 2))
        u = at - self._a0  # a fresh C-contiguous (C, n) array, filtered in place
        # the kernel scipy.signal.sosfilt runs, called directly on our own array: the
        # same arithmetic without the wrapper's copies of x and zi (about 10 % of G)
        dsp.sosfilt_inplace(self._sos, u, self._zi)
        return u

    def resettle_cf(self) -> np.ndarray:
        """A break in the stream ends before the next sample: estimate G_1's state error
        again over the next K outputs (what the break left in the state is a transient in
        the same span as at a start; the FIR's reach across the break is the caller's to
        discard, one FIR length). Returns the outputs (C, m) this completes (those still
        held from an earlier start or break, settled over what there is)."""
        if not self._fit_n or self._identity:
            return np.zeros((self.n_channels, 0))
        outs = self._feed_fir(self._settle_held()) if self._held else []
        self._settling = True
        return self._collect(outs)

    def _settle_held(self) -> np.ndarray:
        """Estimate and take off the state error over the held outputs; returns them."""
        if not self._held:
            return np.zeros((self.n_channels, 0))
        u = np.concatenate(self._held, axis=1) if len(self._held) > 1 else self._held[0]
        self._held, self._n_held = [], 0
        u, dz = settle_initial_state(self._sos, u, self._fit_n)
        self._zi -= dz
        if not self._started:
            # before the start the FIR sees the first settled output held (as `prewhiten`)
            self._buf[:, : self._fill] = u[:, :1]
        self._settling = False
        return u

    def _run_fir(self) -> np.ndarray:
        spec = sfft.rfft(self._buf, axis=-1)
        spec *= self._taps_f
        n_new = self._fill - (self._m - 1)
        out = sfft.irfft(spec, self._nfft, axis=-1)[:, self._m - 1: self._m - 1 + n_new]
        keep = self._m - 1
        if keep:
            self._buf[:, :keep] = self._buf[:, self._fill - keep: self._fill]
        self._fill = keep
        if self._skip:
            cut = min(self._skip, out.shape[1])
            self._skip -= cut
            out = out[:, cut:]
        return out

    def _push(self, u: np.ndarray) -> list:
        outs = []
        pos = 0
        n = u.shape[1]
        while pos < n:
            take = min(self._nfft - self._fill, n - pos)
            self._buf[:, self._fill: self._fill + take] = u[:, pos: pos + take]
            self._fill += take
            pos += take
            if self._fill == self._nfft:
                outs.append(self._run_fir())
        return outs

    def _collect(self, outs: list, limit: int | None = None) -> np.ndarray:
        y = np.concatenate(outs, axis=1) if outs else np.zeros((self.n_channels, 0))
        if limit is not None:
            y = y[:, : max(0, limit - self._emitted)]
        self._emitted += y.shape[1]
        return y

    def process_cf(self, block_cn: np.ndarray) -> np.ndarray:
        """`process` on a channel-first (C, n) array; returns (C, m)."""
        a = np.asarray(block_cn, dtype=float)
        if a.ndim != 2 or a.shape[0] != self.n_channels:
            raise ValueError(f"block must have shape ({self.n_channels}, n), got {a.shape}")
        if a.shape[1] == 0:
            return np.zeros((self.n_channels, 0))
        self._received += a.shape[1]
        if self._identity:
            self._emitted += a.shape[1]
            return a.copy()
        outs: list = []
        if self._settling:
            # exactly K outputs are held and settled (as `prewhiten` does): the rest of the
            # block is filtered from the corrected state
            need = self._fit_n - self._n_held
            self._held.append(self._iir(np.ascontiguousarray(a[:, :need])))
            self._n_held += min(need, a.shape[1])
            if self._n_held < self._fit_n:
                return np.zeros((self.n_channels, 0))
            outs = self._feed_fir(self._settle_held())
            a = a[:, need:]
        if a.shape[1]:
            outs += self._feed_fir(self._iir(np.ascontiguousarray(a)))
        return self._collect(outs)

    def _feed_fir(self, u: np.ndarray) -> list:
        self._started = True
        self._last_u = u[:, -1].copy()
        return self._push(u)

    def flush_cf(self) -> np.ndarray:
        """`flush` returning channel-first (C, m)."""
        if self._identity:
            return np.zeros((self.n_channels, 0))
        outs = []
        if self._held:  # a run shorter than K: settled over what there is
            outs = self._feed_fir(self._settle_held())
        if self._last_u is None:
            return np.zeros((self.n_channels, 0))
        hold = np.repeat(self._last_u[:, None], self.design.delay_samples, axis=1)
        outs += self._push(hold)
        if self._fill > self._m - 1:
            outs.append(self._run_fir())
        return self._collect(outs, limit=self._received)

    def process(self, block) -> np.ndarray:
        a = np.asarray(block, dtype=float)
        if a.ndim != 2 or a.shape[1] != self.n_channels:
            raise ValueError(f"block must have shape (n, {self.n_channels}), got {a.shape}")
        return self.process_cf(a.T).T

    def flush(self) -> np.ndarray:
        """The remaining outputs (the last D + pending), the last IIR output held after the end."""
        return self.flush_cf().T


def cell_means(x_m: np.ndarray, y: np.ndarray, x0_m: float, dx_m: float, n_cells: int,
               return_edge_index: bool = False):
    """Resample samples y(x) (x non-decreasing) onto n_cells cells of width dx from x0, anti-aliased.

    Each cell gets the mean over its width of the piecewise-linear interpolant of the
    samples: c_k = (1/dx) int_{x0 + k dx}^{x0 + (k+1) dx} y(x) dx, computed exactly (the
    trapezoids of the sample intervals inside the cell plus the parts of the two intervals
    holding its edges). The cell average is a boxcar of width dx in distance
    (response sinc(kappa dx)); the linear interpolation of samples spaced d apart adds
    sinc^2(kappa d). Intervals of zero length (the vehicle standing) contribute nothing.

    Parameters
    ----------
    x_m : ndarray (n,)
        Sample positions, non-decreasing, covering [x0, x0 + n_cells dx].
    y : ndarray (C, n)
        Samples, one row per channel.

    Returns
    -------
    ndarray (C, n_cells), and with return_edge_index the fractional sample index at
    which each cell edge is crossed (n_cells + 1,).
    """
    # Each cell's integral is S_k - L_k + L_{k+1}: S_k the trapezoids of the intervals j
    # whose end x_{j+1} falls in cell k (one weighted bincount per channel, no running
    # sum), L_k the part of the interval m_k holding edge e_k that lies before e_k. Cell
    # membership comes from one integer array (the cell of each sample), so the two
    # terms agree even where a sample sits on an edge.
    n = x_m.size
    n_ch = y.shape[0]
    h = x_m[1:] - x_m[:-1]
    q = x_m - x0_m
    q *= 1.0 / dx_m
    np.clip(q, -1.0, n_cells, out=q)
    idx = np.floor(q).astype(np.intp)          # cell of each sample (-1 before, n_cells after)
    idx += 1                                   # bins 0 (before) .. n_cells + 1 (after)
    per_bin = np.bincount(idx, minlength=n_cells + 2)
    m = np.cumsum(per_bin[:n_cells + 1])       # samples before edge k ...
    m -= 1                                     # ... the last of them: x_m <= e_k <= x_{m+1}
    np.maximum(m, 0, out=m)
    np.minimum(m, n - 2, out=m)
    edges = np.arange(n_cells + 1) * dx_m
    edges += x0_m
    hm = np.take(h, m)
    t = edges - np.take(x_m, m)
    t /= np.where(hm > 0, hm, 1.0)
    np.maximum(t, 0.0, out=t)
    np.minimum(t, 1.0, out=t)
    beta = hm * t
    alpha = beta * (1.0 - 0.5 * t)             # L_k = alpha y_m + beta y_{m+1}
    beta *= 0.5 * t
    lk = np.take(y, m, axis=1)
    lk *= alpha
    m += 1
    y1 = np.take(y, m, axis=1)
    m -= 1
    y1 *= beta
    lk += y1
    means = lk[:, 1:] - lk[:, :-1]
    bins = idx[1:]                             # interval j -> bin of its end sample
    area = y[:, 1:] + y[:, :-1]
    area *= 0.5 * h
    for c in range(n_ch):
        means[c] += np.bincount(bins, weights=area[c], minlength=n_cells + 2)[1:n_cells + 1]
    means *= 1.0 / dx_m
    if return_edge_index:
        return means, m + t
    return means
