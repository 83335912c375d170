"""Inverse mode: the pre-whitened acceleration resampled onto distance cells, Welch in distance.

The cells, the batched transforms and the response per line (docs/derivation.md,
"Inverse mode"; edge.core.inverse for G and the cell means). `InverseMode` is a part of
`edge.core.derivation.SectionDeriver` (docs/architecture.md "The derivation's parts").
"""

from __future__ import annotations

import math

import numpy as np

from edge.core.deriver.grid import _EPS_M
from edge.core.deriver.record import Section
from edge.core.inverse import cell_means
from edge.core import dsp
from edge.core.spectra import one_sided_density_scale
from edge.core.wheel import harmonic_basis, sync_harmonic_sums
from edge.core.deriver.state import DeriverState

sfft = dsp.fft  # scipy.fft's transform without its 0.6 s import (edge.core.dsp, docs/performance.md)
_STRETCHES = 32        # inverse mode: stretches of a segment with their own speed in the response


class InverseMode(DeriverState):
    """SectionDeriver's inverse-mode part: the cells and the batched periodograms in distance."""

    def _init_inverse(self, cfg, l: float) -> None:
        self._wheel_bins = 0
        if self._inverse:
            nc = cfg.inverse_cells_per_segment
            self._nc = nc
            self._dx = l / nc
            if cfg.wheel_circumference_m is not None:
                k_hi = 1.0 / (cfg.band_lambda_min_m * 10 ** -0.05)
                self._wheel_harmonics = int(math.floor(cfg.wheel_circumference_m * k_hi))
                self._wheel_step_cells = int(round(self._step / self._dx))
                # cells averaged in fours first (Nyquist 64 cycles/m > 56.2): a quarter of the work
                self._wheel_dec = 4 if self._wheel_step_cells % 4 == 0 else 1
                # the harmonics n = 1 .. N and the half orders n + 1/2 = 1/2 .. N + 1/2 between
                # them: the rail's leak measured beside each harmonic (docs/calibration.md)
                self._wheel_orders = np.concatenate([np.arange(1, self._wheel_harmonics + 1),
                                                     np.arange(self._wheel_harmonics + 1) + 0.5])
                self._wheel_basis = harmonic_basis(self._wheel_step_cells // self._wheel_dec,
                                                   self._dx * self._wheel_dec, cfg.wheel_circumference_m,
                                                   self._wheel_harmonics, orders=self._wheel_orders)
                self._wheel_bins = self._wheel_harmonics
            self._cell_window = dsp.hann_periodic(nc)  # scipy.signal.get_window("hann", n), not its import
            s2 = float(np.sum(self._cell_window ** 2))
            k_top = min(self._n_lines, nc // 2 + 1)
            self._cell_scale = one_sided_density_scale(nc, 1.0 / self._dx, s2, self._n_lines)
            self._cell_lines = k_top
            kap = np.arange(self._n_lines) / l
            self._kappa = kap
            self._sinc2_cell = np.sinc(kap * self._dx) ** 2
            self._f_top = min(self.prewhitening.top_hz, 0.45 * self.fs)
            self.prewhitening._tables()  # build the response tables now, not in the stream
            # segments start on one global grid of cells when the segment step is a whole
            # number of cells (2048 cells per 4 m at 50 % overlap: 1024 per step); then a run
            # of consecutive segments is resampled once and the overlap is not recomputed
            cps = nc * (1.0 - cfg.segment_overlap)
            self._cells_per_step = int(round(cps)) if abs(cps - round(cps)) < 1e-9 and round(cps) >= 1 else None
            self._cell_cache = None   # (first global cell, cells (C, m), edge times (m + 1,)) for the next segment
            # stretch boundaries (cell indices) over which the speed is taken for the response
            self._stretch_cells = np.round(np.arange(_STRETCHES + 1) * (nc / _STRETCHES)).astype(np.intp)

    def _flush_pending(self) -> list[Section]:
        """Inverse mode: transform the waiting kept segments together and add them, in order."""
        if not self._pending:
            return []
        pending, self._pending = self._pending, []
        p, r, valid, noise, sync = self._inverse_batch(pending)
        out: list[Section] = []
        for j, (g, _i0, _i1, kin, ms) in enumerate(pending):
            out.extend(self._accumulate(g, p[j], r[j], valid[j], None if noise is None else noise[j], ms, kin,
                                        None if sync is None else sync[j]))
        return out

    def _inverse_cells(self, pending) -> tuple[np.ndarray, np.ndarray, int]:
        """Cell means of the pre-whitened samples over a run of consecutive kept segments.

        Returns (cells (C, m), edge times (m + 1,) [s, sample clock], cells per step): the
        segment j of the run holds cells j * step .. j * step + nc - 1. On the global grid
        (the step a whole number of cells) the cells the previous run's last segment shares
        with this run's first are taken from the cache, not recomputed (cell means are local
        integrals); otherwise the run is one segment on its own grid.
        """
        nc, dx = self._nc, self._dx
        cps = self._cells_per_step
        g_first, g_last = pending[0][0], pending[-1][0]
        n = self._n
        pos = self._pos[:n]
        b = min(pending[-1][2] + 1, n)
        if cps is None:  # one segment, its own grid from its start
            i0 = pending[0][1]
            a = max(i0 - 1, 0)
            cells, edge_idx = cell_means(pos[a:b], self._y[:, a:b], g_first * self._step, dx, nc,
                                         return_edge_index=True)
            return cells, (edge_idx + (a + self._base)) / self.fs, 0
        k0 = g_first * cps
        k_end = g_last * cps + nc
        cache = self._cell_cache
        reuse = 0
        if cache is not None and cache[0] <= k0 < cache[0] + cache[1].shape[1]:
            reuse = min(cache[0] + cache[1].shape[1], k_end) - k0
        k_new = k0 + reuse
        x_new = k_new * dx
        a = max(int(np.searchsorted(pos, x_new - _EPS_M, "left")) - 1, 0)
        c_new, e_new = cell_means(pos[a:b], self._y[:, a:b], x_new, dx, k_end - k_new, return_edge_index=True)
        e_new += a + self._base
        e_new /= self.fs
        if reuse:
            assert cache is not None  # reuse > 0 only from a cache
            off = k0 - cache[0]
            cells = np.concatenate([cache[1][:, off:off + reuse], c_new], axis=1)
            edge_t = np.concatenate([cache[2][off:off + reuse], e_new])
        else:
            cells, edge_t = c_new, e_new
        keep = nc - cps  # what the next segment shares with the last of this run
        if keep > 0:
            self._cell_cache = (k_end - keep, cells[:, -keep:].copy(), edge_t[-keep - 1:].copy())
        else:
            self._cell_cache = None
        return cells, edge_t, cps

    def _inverse_batch(self, pending):
        """Inverse mode: periodograms in distance of a run of consecutive kept segments.

        The pre-whitened y ~ delta(x(t)) is averaged onto cells of width dx (edge.inverse.
        cell_means), each segment's cells Hann-windowed and their periodogram in distance
        divided by the mean over the segment's length of the response the cell values
        carry: |G H|^2 at f = kappa v(s) (G ~ 1/H is not exact near its corner and top)
        times sinc^4(kappa v(s)/f_s) (linear interpolation of samples) times
        sinc^2(kappa dx) (the cell average), with v(s) the mean speed over each of 32
        equal stretches of the segment (from the times their ends are crossed). A line is
        valid up to the lowest of the cell Nyquist / 2 and top / v_max (the band where G
        inverts H), and only where |G H|^2 >= inverse_min_response on every stretch.

        Returns (p (B, C, L), r (B, C, L), valid (B, L), noise (B, C, L) or None), B the
        number of segments, L the number of lines.
        """
        nc, dx = self._nc, self._dx
        n_b = len(pending)
        cells, edge_t, cps = self._inverse_cells(pending)
        n_ch = cells.shape[0]
        # (B, C, nc): segment j is cells j*cps .. j*cps + nc - 1
        x = np.empty((n_b, n_ch, nc))
        for j in range(n_b):  # B <= _BATCH copies (a strided view costs more to set up)
            x[j] = cells[:, j * cps: j * cps + nc]
        x -= np.add.reduce(x, axis=2, keepdims=True) / nc  # the mean, as ndarray.mean
        sync: list[tuple] | None = None
        if self._wheel_bins:
            assert self.config.wheel_circumference_m is not None  # _wheel_bins > 0 only with a circumference
            # the first step of each segment: the kept segments' cells without overlap
            n_step, q = self._wheel_step_cells, self._wheel_dec
            sync = [sync_harmonic_sums(x[j, :, :n_step].reshape(n_ch, n_step // q, q).mean(axis=2),
                                       pending[j][0] * self._step, dx * q,
                                       self.config.wheel_circumference_m, self._wheel_basis,
                                       taper_m=self.config.section_hop_m, orders=self._wheel_orders)
                    for j in range(n_b)]
        x *= self._cell_window
        cl = self._cell_lines
        spec = sfft.rfft(x, axis=-1)[..., :cl]
        p = np.zeros((n_b, n_ch, self._n_lines))
        pk = spec.real ** 2
        pk += spec.imag ** 2
        np.multiply(pk, self._cell_scale[:cl], out=p[..., :cl])
        # the speed over each stretch of each segment, from the times its edges are crossed
        sb = self._stretch_cells
        t_edges = edge_t[np.arange(n_b)[:, None] * cps + sb[None, :]]      # (B, stretches + 1)
        vp = (np.diff(sb) * dx)[None, :] / np.maximum(np.diff(t_edges, axis=1), 1e-12)
        kin = np.array([q[3][:3] for q in pending])                           # (B, 3): v1, va, v2
        vp = np.where(np.isfinite(vp) & (vp > 0), vp, kin[:, 1:2])
        vp_max, vp_min = vp.max(axis=1), vp.min(axis=1)
        v_hi = np.maximum(vp_max, np.maximum(kin[:, 0], kin[:, 2]))
        if np.all(vp_max - vp_min <= 1e-3 * vp_min):
            vp = np.add.reduce(vp, axis=1, keepdims=True) / vp.shape[1]  # steady speed: one response per segment
        kap = self._kappa
        f_hi = self._f_top if self.config.max_frequency_hz is None else min(self._f_top, self.config.max_frequency_hz)
        k_hi = np.minimum(f_hi / v_hi, 0.25 / dx)
        # lines first_line .. k_last are at or below k_hi (kappa is increasing)
        k_last = np.searchsorted(kap, k_hi, "right") - 1
        valid = np.zeros((n_b, self._n_lines), dtype=bool)
        r = np.zeros((n_b, n_ch, self._n_lines))
        want_noise = self._noise_available()
        noise = np.zeros((n_b, n_ch, self._n_lines)) if want_noise else None
        top = int(k_last.max())
        if top >= self._first_line:
            ks = slice(self._first_line, top + 1)  # lines first_line .. top (a view, not a gather)
            f = vp[:, :, None] * kap[ks]                                       # (B, stretches, lines)
            gh2, gs, gn = self.prewhitening.response_fast(f, noise=want_noise)
            # where G no longer inverts H (below its corner) its memory mixes stretches of
            # different speed: such lines are not valid
            ok = gh2.min(axis=1) >= self.config.inverse_min_response
            ok &= np.arange(self._first_line, top + 1)[None, :] <= k_last[:, None]
            valid[:, ks] = ok
            resp = np.add.reduce(gs, axis=1) / gs.shape[1]  # as np.mean over the stretches
            resp *= self._sinc2_cell[ks]
            resp[~ok] = 1.0
            if sync is not None:
                resp_full = np.ones((n_b, self._n_lines))
                resp_full[:, ks] = resp
                sync = [(a, u1, u2, resp_full[j]) for j, (a, u1, u2) in enumerate(sync)]
            rk = r[:, :, ks]
            np.divide(p[:, :, ks], resp[:, None, :], out=rk, where=ok[:, None, :])
            if noise is not None:
                na = self._noise_at(f)                                         # (C, B, stretches, lines)
                nk = np.add.reduce(vp[None, :, :, None] * na * gn[None], axis=2) / gs.shape[1]
                nk *= (self._sinc2_cell[ks] / resp)[None]
                np.copyto(noise[:, :, ks], nk.transpose(1, 0, 2), where=ok[:, None, :])
        return p, r, valid, noise, sync
