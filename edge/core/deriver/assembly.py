"""Sections from segments: the per-section sums over kept segments and the emitted `Section`s.

A section i holds the K segments g = i Q .. i Q + K - 1 (Q = hop / step); its roughness
PSD is the mean of its kept segments' periodograms, a line valid only where every kept
segment covers it, band levels per EN 15610 (edge.core.bands; docs/derivation.md).
`SectionAssembly` is a part of `edge.core.derivation.SectionDeriver` (docs/architecture.md
"The derivation's parts"); it reads the deriver's attributes set in its `__init__`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from edge.core.bands import level_db
from edge.core.deriver.record import Section
from edge.core.deriver.state import DeriverState, _SectionAccumulator
from edge.core.quality import band_uncertainty_db, section_flags
from edge.core.wheel import decimation_response, harmonic_mean_squares


class SectionAssembly(DeriverState):
    """SectionDeriver's part that adds kept and discarded segments to their sections and emits them."""

    def _sections_of(self, g: int) -> range:
        lo = -((-(g - self._k + 1)) // self._q)  # ceil((g - K + 1) / Q)
        hi = g // self._q
        return range(lo, hi + 1)

    def _acc_for(self, i: int) -> _SectionAccumulator:
        acc = self._acc.get(i)
        if acc is None:
            acc = _SectionAccumulator(i, self.n_channels, self._n_lines)
            self._acc[i] = acc
        return acc

    def _accumulate(self, g: int, p, r, valid, noise, ms, kin, sync=None) -> list[Section]:
        """Add one kept segment's periodograms to its sections; emit those it completes."""
        out: list[Section] = []
        for i in self._sections_of(g):
            acc = self._acc_for(i)
            acc.used += 1
            if kin is not None and math.isfinite(kin[1]):
                acc.kept_v.append(float(kin[1]))
            acc.sum_r += r
            if sync is not None:
                resp_j = sync[3] if len(sync) > 3 else np.ones(self._n_lines)
                if acc.sync_sum is None:
                    acc.sync_sum = sync[0].copy()
                    acc.sync_u1 = float(sync[1])
                    acc.sync_resp = np.array(resp_j, dtype=float)
                    acc.sync_u2 = float(sync[2])
                else:
                    assert acc.sync_resp is not None  # set with sync_sum
                    acc.sync_sum += sync[0]
                    acc.sync_u1 += float(sync[1])
                    acc.sync_resp += resp_j
                    acc.sync_u2 += float(sync[2])
            acc.sum_p += p
            acc.valid &= valid
            acc.sum_ms += ms
            if noise is not None:
                acc.sum_n += noise
                acc.noise_segments += 1
                acc.noise_measured = acc.noise_measured or self._nw_count > 0
            self._note_kin(acc, kin)
            acc.resolved += 1
            if g == i * self._q + self._k - 1:
                out.extend(self._emit(self._acc.pop(i), flushed=False))
        return out

    @staticmethod
    def _note_kin(acc: _SectionAccumulator, kin) -> None:
        if kin is None:
            return
        v1, va, v2, t0, t1, u0, u1 = kin
        for s in (v1, v2):
            if math.isfinite(s):
                acc.speeds.append(max(s, 0.0))
        if math.isfinite(va):
            acc.v_avgs.append(va)
        acc.t0 = min(acc.t0, t0)
        acc.t1 = max(acc.t1, t1)
        if math.isfinite(u0):
            acc.u0 = min(acc.u0, u0)
        if math.isfinite(u1):
            acc.u1 = max(acc.u1, u1)

    def _add_discard(self, g: int, reason: str, kin) -> list[Section]:
        out = self._flush_pending()  # the kept segments before it first (sections emit in order)
        for i in self._sections_of(g):
            acc = self._acc_for(i)
            acc.discard(reason)
            self._note_kin(acc, kin)
            acc.resolved += 1
            if g == i * self._q + self._k - 1:
                out.extend(self._emit(self._acc.pop(i), flushed=False))
        return out

    def _emit(self, acc: _SectionAccumulator, flushed: bool) -> list[Section]:
        cfg = self.config
        c = self.n_channels
        kappa = np.arange(self._n_lines) / self._l
        quality = []
        if acc.used:
            r = acc.sum_r / acc.used
            p = acc.sum_p / acc.used
            r[:, ~acc.valid] = np.nan
            p[:, ~acc.valid] = np.nan
            ms = self._band_grid.mean_squares(r)
            snr = None
            if acc.noise_segments == acc.used:
                # the noise's share of each band: report only bands the data support, with
                # the expected noise power taken off
                nz = acc.sum_n / acc.used
                nz[:, ~acc.valid] = np.nan
                ms_n = self._band_grid.mean_squares(nz)
                with np.errstate(divide="ignore", invalid="ignore"):
                    snr = 10.0 * np.log10(ms / ms_n)
                ok = snr >= cfg.snr_min_db
                ms = np.where(ok, ms - ms_n, np.nan)
                if acc.noise_measured:
                    quality.append("noise-measured")
            elif acc.noise_segments:
                quality.append("snr-unknown")
            levels = level_db(ms)
            rms: np.ndarray | list[Any] = np.sqrt(acc.sum_ms / acc.used)
            if np.any(np.isnan(levels[0])):
                quality.append("bands-limited")
        else:
            r = np.full((c, self._n_lines), np.nan)
            p = np.full((c, self._n_lines), np.nan)
            levels = np.full((c, self.bands_m.size), np.nan)
            rms = [None] * c
            snr = None
            quality.append("no-valid-segments")
        if acc.used + sum(acc.discarded.values()) < self._k:
            quality.append("incomplete")
        if flushed:
            quality.append("flushed")
        if not cfg.prewhiten:
            quality.append("no-prewhitening")
        sp = acc.speeds
        vmin = float(min(sp)) if sp else None
        vmax = float(max(sp)) if sp else None
        quality.extend(section_flags(
            acc.used, self._k, vmax, cfg.v_max_mps,
            band_uncertainty_db(self._band_var, acc.used, cfg.segment_overlap) if acc.used else None,
            self.bands_m, np.isfinite(levels[0])))
        vmean = float(np.mean(acc.v_avgs)) if acc.v_avgs else None
        start = acc.index * cfg.section_hop_m
        wheel = None
        if acc.sync_sum is not None:
            assert cfg.wheel_circumference_m is not None  # the sums exist only with a circumference
            hm = harmonic_mean_squares(acc.sync_sum, acc.sync_u1)
            # the cells carry the response |G H|^2 sinc^4 sinc^2 (as the segment spectra)
            resp = (acc.sync_resp if acc.sync_resp is not None else np.ones(self._n_lines)) / acc.used
            k_h = self._wheel_orders / cfg.wheel_circumference_m
            hm = hm / np.interp(k_h, np.arange(self._n_lines) / self._l, resp)[None, :]
            hm = hm / decimation_response(k_h, self._dx, self._wheel_dec)[None, :]
            n_h = self._wheel_harmonics
            wheel = [{"circumference_m": float(cfg.wheel_circumference_m),
                      "effective_length_m": float(acc.sync_u1 ** 2 / max(acc.sync_u2, 1e-300) * self._dx * self._wheel_dec),
                      "harmonic_ms_m2": [float(f"{v:.4g}") for v in hm[ch, :n_h]],
                      "between_ms_m2": [float(f"{v:.4g}") for v in hm[ch, n_h:]]} for ch in range(c)]
        out = []
        for ch in range(c):
            out.append(Section(
                index=acc.index, channel=ch, chainage_start_m=start,
                chainage_end_m=start + cfg.section_length_m, mode=cfg.mode,
                bands_m=self.bands_m, levels_db=levels[ch], limit_db=self.limit_db,
                kappa_cpm=kappa, roughness_psd=r[ch], prewhitened_psd=p[ch],
                segments_used=acc.used, segments_discarded=dict(acc.discarded),
                speed_min_mps=vmin, speed_mean_mps=vmean, speed_max_mps=vmax,
                rms_accel_mps2=None if rms[ch] is None else float(rms[ch]),
                time_start_s=acc.t0 if math.isfinite(acc.t0) else None,
                time_end_s=acc.t1 if math.isfinite(acc.t1) else None,
                utc_start_s=acc.u0 if math.isfinite(acc.u0) else None,
                utc_end_s=acc.u1 if math.isfinite(acc.u1) else None,
                quality=tuple(quality), include_psd=cfg.include_psd,
                snr_db=None if snr is None else snr[ch],
                kept_speeds_mps=tuple(acc.kept_v),
                vehicle_track=cfg.vehicle_track if cfg.calibration_data else None,
                wheel=None if wheel is None else wheel[ch],
                axle_spacing_m=float(cfg.axle_spacing_m or 0.0),
                line_spacing_cpm=1.0 / self._l))
        return out
