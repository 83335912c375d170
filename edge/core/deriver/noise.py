"""The acceleration noise: the configured white model and the standstill estimate.

N_a [(m/s^2)^2/Hz], one-sided: the accelerometer's noise density squared plus the ADC's
quantisation 2 q^2 / 12 / f_s, or, once measured, the mean Hann-windowed periodogram
of windows of about 4 s with no movement and no lost sample (docs/derivation.md).
`NoiseEstimate` is a part of `edge.core.derivation.SectionDeriver` (docs/architecture.md
"The derivation's parts").
"""

from __future__ import annotations

import math

import numpy as np

from edge.core import dsp
from edge.core.spectra import one_sided_density_scale
from edge.core.deriver.state import DeriverState

sfft = dsp.fft  # scipy.fft's transform without its 0.6 s import (edge.core.dsp, docs/performance.md)


class NoiseEstimate(DeriverState):
    """SectionDeriver's part that knows the acceleration noise PSD (model or standstill measurement)."""

    def _init_noise(self, cfg) -> None:
        # one-sided acceleration noise PSD N_a [(m/s^2)^2/Hz] (white), or None
        na = 0.0
        if cfg.noise_density_mps2_per_rthz is not None:
            na += cfg.noise_density_mps2_per_rthz ** 2
        if cfg.adc_lsb_mps2 is not None:
            na += 2.0 * cfg.adc_lsb_mps2 ** 2 / 12.0 / self.fs
        self._noise_psd = na if (cfg.noise_density_mps2_per_rthz is not None or cfg.adc_lsb_mps2 is not None) else None
        # standstill noise estimator: windows of nw samples (about 4 s), fixed memory
        self._nw = 1 << int(math.ceil(math.log2(4.0 * self.fs)))
        measure = cfg.noise_from_standstill if cfg.noise_from_standstill is not None else self._inverse
        self._nw_buf = np.zeros((self.n_channels, self._nw)) if measure else None
        self._nw_fill = 0
        self._nw_count = 0
        if measure:
            self._nw_psd = np.zeros((self.n_channels, self._nw // 2 + 1))
            self._nw_win = dsp.hann_periodic(self._nw)  # scipy.signal.get_window("hann", n), not its import
            self._nw_scale = one_sided_density_scale(self._nw, self.fs, float(np.sum(self._nw_win ** 2)))
            jj = np.arange(self._nw // 2 + 1)
            self._nw_smooth = (np.clip(np.minimum(np.floor(jj / 1.06), jj - 1), 1, None).astype(np.intp),
                               np.clip(np.maximum(np.ceil(jj * 1.06), jj + 1), None, self._nw // 2).astype(np.intp))

    def _noise_available(self) -> bool:
        return self._nw_count > 0 or self._noise_psd is not None

    def _noise_at(self, f) -> np.ndarray:
        """One-sided acceleration noise PSD N_a [(m/s^2)^2/Hz] per channel at frequencies f.

        Measured at standstill once available (linear interpolation; below the first line
        the first line's value), else the configured white model. Shape (C,) + f.shape.
        """
        f = np.asarray(f, dtype=float)
        if self._nw_count > 0:
            j = np.clip(f * (self._nw / self.fs), 1.0, self._nw // 2 - 1e-6)
            i = j.astype(np.intp)
            w = j - i
            p = self._nw_psd
            return p[:, i] + (p[:, i + 1] - p[:, i]) * w
        return np.full((self.n_channels,) + f.shape, self._noise_psd)

    def _standstill_noise(self, a: np.ndarray, pe: np.ndarray, v: np.ndarray) -> None:
        """Feed the standstill noise estimator: runs of valid samples without movement."""
        assert self._nw_buf is not None  # called only when the standstill is measured (_ingest)
        n = a.shape[0]
        with np.errstate(invalid="ignore"):  # -inf - -inf before the first position: NaN, not still
            steps = np.diff(pe)
        if n >= 2 and steps.min() > 1e-4:
            # moving throughout (the common case): no run of still samples survives the
            # chunk, so the loop below would end with an empty window; skip it
            self._nw_fill = 0
            return
        still = v & np.r_[True, steps <= 1e-4]
        if self._nw_fill and (not still[0] or abs(pe[0] - self._nw_pos) > 1e-3):
            self._nw_fill = 0
        i = 0
        while i < n:
            if not still[i]:
                self._nw_fill = 0
                nxt = np.argmax(still[i:])
                if not still[i + nxt]:
                    return
                i += int(nxt)
                continue
            stop = np.argmin(still[i:])
            j = n if still[i + stop] else i + int(stop)
            take = min(j - i, self._nw - self._nw_fill)
            if self._nw_fill == 0:
                self._nw_pos = float(pe[i])
            if abs(float(pe[i + take - 1]) - self._nw_pos) > 1e-3:
                self._nw_fill = 0
                i += take
                continue
            self._nw_buf[:, self._nw_fill:self._nw_fill + take] = a[i:i + take].T
            self._nw_fill += take
            i += take
            if self._nw_fill == self._nw:
                x = self._nw_buf - self._nw_buf.mean(axis=1, keepdims=True)
                sp = sfft.rfft(x * self._nw_win, axis=-1)
                p = (sp.real ** 2 + sp.imag ** 2) * self._nw_scale
                # smooth over +-6 % in frequency (about 1/6 octave, at least 3 lines): one
                # window's lines scatter by 100 %, and a band maps onto few of them
                cs = np.concatenate([np.zeros((p.shape[0], 1)), np.cumsum(p, axis=1)], axis=1)
                lo, hi = self._nw_smooth
                p = (cs[:, hi + 1] - cs[:, lo]) / (hi - lo + 1)
                self._nw_count += 1
                wgt = 1.0 / min(self._nw_count, 32)  # running mean, then exponential (32 windows)
                self._nw_psd += wgt * (p - self._nw_psd)
                self._nw_fill = 0
