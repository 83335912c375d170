"""The derivation: axle-box acceleration + position per sample -> roughness spectra per section.

Method (docs/derivation.md; Carrigan, Fidler & Talbot 2019):

* Segments of fixed length l_s (4 m) start on the chainage grid x_g = g * step,
  step = l_s (1 - overlap) (2 m); section i holds the K segments starting at
  i * hop + m * step, m = 0 .. K-1 (hop 20 m, K = 10: 22 m sections). The grid is
  fixed in chainage, so repeated passes land in the same sections.
* A segment is discarded, with the reason counted, when samples are missing in it (or
  the pre-whitening is settling after a start or a gap), its position is unknown or
  jumps (gps-gap), the vehicle reverses, its speed is below v_min (low-speed), or its
  smearing (method section 4, from the entry/exit speeds) exceeds the limit.
* The acceleration is pre-whitened by a fixed filter G ~ 1/H (edge.inverse), each kept
  segment Hann-windowed and its periodogram turned into a roughness periodogram with the
  segment's own average speed and the exact |G H|^2 (edge.spectra), on kappa_j = j / l_s.
  Lines above a segment's Nyquist wavenumber f_s / (2 v) are not valid.
* A section's roughness PSD is the mean of its kept segments; a line is valid only where
  every kept segment covers it, a band only where all its lines are valid. Band levels
  follow EN 15610 (edge.bands); the ISO 3095 limit and the exceedance are reported.

`SectionDeriver` is the streaming form (blocks of any size, fixed memory: the buffer
holds at most one segment at the lowest accepted speed plus one input chunk);
`derive_sections` is the whole-record entry point.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from edge.core.bands import BandGrid, band_edges, exact_centres_cpm, iso3095_limit_db, nominal_wavelengths_m
from edge.core.deriver.assembly import SectionAssembly
from edge.core.deriver.buffers import StagingBuffers
from edge.core.deriver.config import MODES, DerivationConfig, check_sample_rate
from edge.core.deriver.grid import _EPS_M, _F_GPS, _F_MISSING, _F_REVERSE, _F_SETTLE
from edge.core.deriver.inverse_mode import InverseMode
from edge.core.deriver.noise import NoiseEstimate
from edge.core.deriver.paper import PaperMode
from edge.core.deriver.record import CALIBRATION_SCHEMA_VERSION, SCHEMA_VERSION, Section
from edge.core.inverse import StreamingPrewhitener, design_prewhitening, identity_prewhitening
from edge.core.params import SampleRateError
from edge.core.quality import band_variance_factors
from edge.core.segmenter import segment_kinematics
from edge.core.spectra import SegmentSpectra

# what users and the other modules import from here (docs/architecture.md "The derivation's parts")
__all__ = ["CALIBRATION_SCHEMA_VERSION", "MODES", "SCHEMA_VERSION", "DerivationConfig", "SampleRateError",
           "Section", "SectionDeriver", "check_sample_rate", "derive_sections"]

_BATCH = 16            # inverse mode: most segments resampled and transformed together (bounds memory)


class SectionDeriver(NoiseEstimate, InverseMode, PaperMode, SectionAssembly, StagingBuffers):
    """Streaming derivation: feed blocks of samples, get sections as soon as they are complete.

    Parameters
    ----------
    sample_rate_hz : float
        f_s [Hz]; refused (SampleRateError) below 2 v_max / lambda_min.
    config : DerivationConfig, optional
    n_channels : int
        Accelerometer channels C (columns of the acceleration).

    The memory held is fixed by l_s, K, f_s and v_min: the buffer keeps at most the
    samples of one segment at v_min plus one input chunk, the pre-whitening filter state,
    and at most ceil(K / (hop/step)) open section accumulators.
    """

    def __init__(self, sample_rate_hz: float, config: DerivationConfig | None = None, n_channels: int = 1,
                 anti_alias=None):
        cfg = config if config is not None else DerivationConfig()
        if not isinstance(cfg, DerivationConfig):
            raise ValueError("config must be a DerivationConfig")
        check_sample_rate(sample_rate_hz, cfg)
        # the ADC's anti-alias filter (edge.core.acquisition.AntiAliasFilter): divided out of
        # the response within its pass band, the lines above the pass band not valid
        self.anti_alias = anti_alias
        if anti_alias is not None:
            from edge.core.acquisition import effective_max_frequency_hz

            cfg = replace(cfg, max_frequency_hz=effective_max_frequency_hz(cfg.max_frequency_hz, anti_alias,
                                                                           float(sample_rate_hz)))
        if isinstance(n_channels, bool) or not isinstance(n_channels, (int, np.integer)) or n_channels < 1:
            raise ValueError(f"n_channels must be an integer >= 1, got {n_channels!r}")
        self.config = cfg
        self.fs = float(sample_rate_hz)
        self.n_channels = int(n_channels)
        l = cfg.segment_length_m
        self._l = l
        self._step = cfg.segment_step_m
        self._q = int(round(cfg.section_hop_m / self._step))
        self._k = cfg.segments_per_section
        self.bands_m = nominal_wavelengths_m(cfg.band_lambda_min_m, cfg.band_lambda_max_m)
        self._centres = exact_centres_cpm(self.bands_m)
        lo, hi = band_edges(self._centres)
        self._n_lines = int(math.ceil(hi[-1] * l + 0.5)) + 1
        self._first_line = max(int(math.floor(lo[0] * l + 0.5)), 1)
        self._band_grid = BandGrid(self._n_lines, 1.0 / l, self._centres)
        self._band_var = band_variance_factors(self._n_lines, 1.0 / l, self._centres)  # edge.core.quality
        self.limit_db = iso3095_limit_db(self.bands_m, cfg.iso3095_extension)
        if cfg.prewhiten:
            top = min(0.45 * self.fs, 2.0 * cfg.v_max_mps * hi[-1])
            self.prewhitening = design_prewhitening(self.fs, cfg.vehicle_track, top_hz=top,
                                                    corner_hz=cfg.prewhiten_corner_hz,
                                                    fir_duration_s=cfg.prewhiten_fir_s,
                                                    settle_fit_s=cfg.prewhiten_settle_fit_s)
        else:
            self.prewhitening = identity_prewhitening(self.fs, cfg.vehicle_track)
        if cfg.axle_spacing_m:
            self.prewhitening = replace(self.prewhitening, axle_spacing_m=float(cfg.axle_spacing_m), _fast=None)
        if anti_alias is not None:
            from edge.core.acquisition import compensated

            self.prewhitening = compensated(self.prewhitening, anti_alias)
        self._spectra = SegmentSpectra(self.fs, l, self._n_lines, self._first_line, self.prewhitening,
                                       cfg.max_frequency_hz)
        self._pw = StreamingPrewhitener(self.prewhitening, self.n_channels)
        # a segment holding more samples than this is slower than v_min on average
        self._inverse = cfg.mode == "inverse"
        self._v_floor = cfg.inverse_v_min_mps if self._inverse else cfg.v_min_mps
        self._cap_seg = int(math.ceil(l * self.fs / self._v_floor)) + 2
        self._init_noise(cfg)
        self._init_inverse(cfg, l)
        self._init_buffers()

    # ------------------------------------------------------------------ input
    def feed(self, accel_mps2, position_m, valid=None, utc_s=None) -> list[Section]:
        """Add samples; return the sections completed by them (in order, channels within a section).

        Parameters
        ----------
        accel_mps2 : array_like (n,) or (n, C)
            Axle-box acceleration [m/s^2]; must be finite where valid.
        position_m : array_like (n,)
            Position along the track per sample [m]; NaN = unknown (gps-gap).
        valid : array_like (n,) bool, optional
            False for samples that did not arrive (their acceleration is ignored).
        utc_s : array_like (n,), optional
            UTC of each sample, POSIX seconds (for the record's time span).
        """
        if self._flushed:
            raise ValueError("feed() after flush(): create a new SectionDeriver for a new run")
        a = np.asarray(accel_mps2, dtype=float)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[1] != self.n_channels:
            raise ValueError(f"accel_mps2 must have shape (n,) or (n, {self.n_channels}), got {np.shape(accel_mps2)}")
        n = a.shape[0]
        p = np.asarray(position_m, dtype=float)
        if p.shape != (n,):
            raise ValueError(f"position_m must have shape ({n},) to match accel_mps2, got {p.shape}")
        # one pass each (fmax ignores NaN, a NaN sum flags any non-finite value)
        if n and np.fmax.reduce(np.abs(p)) == np.inf:
            raise ValueError(f"position_m is infinite at sample {int(np.nonzero(np.isinf(p))[0][0])} of the block")
        if valid is None:
            v = np.ones(n, dtype=bool)
        else:
            v = np.asarray(valid)
            if v.shape != (n,):
                raise ValueError(f"valid must have shape ({n},) to match accel_mps2, got {v.shape}")
            v = v.astype(bool)
        if n and not math.isfinite(float(a.sum())):
            bad = v & ~np.all(np.isfinite(a), axis=1)
        else:
            bad = None
        if bad is not None and np.any(bad):
            raise ValueError(f"accel_mps2 is not finite at sample {int(np.nonzero(bad)[0][0])} of the block "
                             f"(mark samples that did not arrive with valid=False)")
        if utc_s is None:
            u = None
        else:
            u = np.asarray(utc_s, dtype=float)
            if u.shape != (n,):
                raise ValueError(f"utc_s must have shape ({n},) to match accel_mps2, got {u.shape}")
        out: list[Section] = []
        # stage small blocks into chunks: the per-chunk cost is then amortised over many blocks
        s = 0
        while s < n:
            take = min(n - s, self._chunk - self._st_n)
            sl = slice(self._st_n, self._st_n + take)
            self._st_a[sl] = a[s:s + take]
            self._st_p[sl] = p[s:s + take]
            self._st_v[sl] = v[s:s + take]
            self._st_u[sl] = np.nan if u is None else u[s:s + take]
            if u is not None:
                self._st_has_u = True
            self._st_n += take
            s += take
            if self._st_n == self._chunk:
                out.extend(self._ingest_stage())
        return out

    def mark_gap(self) -> list[Section]:
        """Samples were lost between the last sample fed and the next one (e.g. a dropped block).

        The pre-whitening's memory then holds a discontinuity, as after a long run of
        samples fed with valid=False: the samples within its settling time after the gap
        are flagged missing (their segments are discarded "missing-samples"), and a
        standstill noise window open across it is abandoned. Returns the sections
        completed by the samples staged before the gap.
        """
        if self._flushed:
            raise ValueError("mark_gap() after flush(): create a new SectionDeriver for a new run")
        out = self._ingest_stage()  # the samples before the gap are not flagged
        self._last_bad = max(self._last_bad, self._in)  # the first sample after the gap anchors the settling
        self._resettle = True
        self._nw_fill = 0
        return out

    def flush(self) -> list[Section]:
        """End of the run: finish the pre-whitening, emit the sections still open."""
        if self._flushed:
            return []
        self._flushed = True
        out = self._ingest_stage()
        self._store_y(self._pw.flush_cf())
        out.extend(self._resolve_segments(final=True))
        for idx in sorted(self._acc):
            out.extend(self._emit(self._acc.pop(idx), flushed=True))
        return out

    # --------------------------------------------------------------- internals
    def _ingest(self, a, p, v, u) -> list[Section]:
        n = a.shape[0]
        g0 = self._in
        gidx = g0 + np.arange(n)
        # hold the last valid value through missing samples (no offset step into G)
        if not np.all(v):
            idx = np.where(v, np.arange(n), -1)
            np.maximum.accumulate(idx, out=idx)
            a = a.copy()
            if self._last_valid is None:
                first = int(np.argmax(v)) if np.any(v) else None
                self._last_valid = a[first].copy() if first is not None else np.zeros(self.n_channels)
            filled = np.where(idx[:, None] >= 0, a[np.maximum(idx, 0)], self._last_valid[None, :])
            a = filled
            # runs of missing samples; only a run longer than _gap_free samples leaves a
            # disturbance in G's memory worth waiting for (a short one is a small impulse)
            inv = (~v).astype(np.int8)
            edges = np.diff(np.r_[0, inv, 0])
            starts = np.nonzero(edges == 1)[0]
            ends = np.nonzero(edges == -1)[0]  # exclusive
            lengths = ends - starts
            if starts.size and starts[0] == 0:
                lengths[0] += self._gap_run
            long_ends = ends[lengths > self._gap_free]
            last_bad = int(gidx[long_ends[-1] - 1]) if long_ends.size else None
            self._gap_run = int(lengths[-1]) if ends.size and ends[-1] == n else 0
            if self._gap_run > self._gap_free:
                last_bad = max(last_bad or -1, g0 + n - 1)
        else:
            last_bad = None
            long_ends = np.zeros(0, dtype=np.intp)
            self._gap_run = 0
        if np.any(v):
            self._last_valid = a[np.nonzero(v)[0][-1]].copy()
        # settling after the start and after every long run of missing samples; the missing
        # samples themselves are always flagged
        if last_bad is None and self._last_bad + self._settle < g0:
            flags = np.zeros(n, dtype=np.uint8)  # the common case: nothing long missing lately
        else:
            anchor = np.full(n, -1, dtype=np.int64)
            if long_ends.size:
                anchor[long_ends - 1] = gidx[long_ends - 1]
            if self._gap_run > self._gap_free:
                anchor[n - 1] = g0 + n - 1
            anchor = np.maximum(np.maximum.accumulate(anchor), self._last_bad)
            flags = np.where(gidx - anchor <= self._settle, _F_SETTLE, 0).astype(np.uint8)
        if not np.all(v):
            flags[~v] |= _F_MISSING
        if last_bad is not None:
            self._last_bad = max(self._last_bad, last_bad)
        # positions: NaN -> held (gps-gap), backward jitter held, reversing flagged
        d = np.diff(p)
        if math.isfinite(self._hw) and p[0] >= self._hw and not np.any(d < 0) and math.isfinite(float(d.sum())):
            pe = p  # the common case: finite and non-decreasing
            step = np.empty(n)
            step[0] = p[0] - self._hw
            step[1:] = d
            jump = step > self.config.position_jump_m
        else:
            finite = np.isfinite(p)
            pf = np.where(finite, p, -np.inf)
            run_max = np.maximum.accumulate(np.maximum(pf, self._hw))
            prev_max = np.empty(n)
            prev_max[0] = self._hw
            prev_max[1:] = run_max[:-1]
            flags |= np.where(~finite, _F_GPS, 0).astype(np.uint8)
            flags |= np.where(finite & (pf < prev_max - self.config.position_jitter_m), _F_REVERSE, 0).astype(np.uint8)
            pe = run_max
            with np.errstate(invalid="ignore"):
                step = np.diff(np.r_[self._hw, pe])
            jump = np.isfinite(step) & (step > self.config.position_jump_m) & np.isfinite(np.r_[self._hw, pe[:-1]])
        if np.any(jump):
            flags |= np.where(jump, _F_GPS, 0).astype(np.uint8)
            jb = np.nonzero(jump)[0]
            before = jb - 1
            flags[before[before >= 0]] |= _F_GPS
            if jb[0] == 0 and self._n > 0:
                self._flags[self._n - 1] |= _F_GPS
        self._hw = float(pe[-1]) if np.isfinite(pe[-1]) else self._hw
        self._in += n
        if self._nw_buf is not None and np.isfinite(pe[-1]):
            self._standstill_noise(a, pe, v & np.isfinite(p))
        # pre-whiten (aligned output, with latency); one channel-first copy serves both the
        # filter and the raw buffer (transposed copies are the slow kind)
        a_cf = np.ascontiguousarray(a.T)
        y = self._prewhiten(a_cf, v, long_ends)
        # store metadata for positioned samples (unpositioned samples before any fix are dropped)
        keep = np.isfinite(pe)
        if not np.all(keep):
            # these samples lie before the first position of the run: nothing can contain them
            first = int(np.argmax(keep)) if np.any(keep) else n
            a_cf, pe, flags, gidx_k = a_cf[:, first:], pe[first:], flags[first:], gidx[first:]
            u = None if u is None else u[first:]
            if self._n == 0:
                self._base = int(gidx_k[0]) if gidx_k.size else self._in
        m = pe.shape[0]
        if m:
            if self._n == 0:
                self._base = self._in - m
            self._make_room(m)
            sl = slice(self._n, self._n + m)
            self._pos[sl] = pe
            self._flags[sl] = flags
            self._raw[:, sl] = a_cf
            self._utc[sl] = np.nan if u is None else u
            self._n += m
        self._store_y(y)
        return self._resolve_segments(final=False)

    def _prewhiten(self, a_cf: np.ndarray, v: np.ndarray, long_ends: np.ndarray) -> np.ndarray:
        """G over a chunk, its state estimated again from the first valid sample after each
        long run of missing samples or lost block (StreamingPrewhitener.resettle_cf)."""
        n = a_cf.shape[1]
        cuts = {int(e) for e in long_ends if e < n}
        if self._gap_run > self._gap_free:
            self._resettle = True  # the run is still open: it ends in a later chunk
            cuts.discard(n)
        elif self._resettle and np.any(v):
            cuts.add(int(np.argmax(v)))  # after mark_gap(), or a run that ended with the last chunk
            self._resettle = False
        if not cuts:
            return self._pw.process_cf(a_cf)
        parts = []
        prev = 0
        for c in sorted(cuts):
            if c > prev:
                parts.append(self._pw.process_cf(a_cf[:, prev:c]))
            parts.append(self._pw.resettle_cf())
            prev = c
        if prev < n:
            parts.append(self._pw.process_cf(a_cf[:, prev:]))
        return np.concatenate(parts, axis=1)

    def _resolve_segments(self, final: bool) -> list[Section]:
        out: list[Section] = []
        l = self._l
        while True:
            n = self._n
            if n == 0:
                break
            pos = self._pos[:n]
            if self._g_next is None:
                self._g_next = int(math.ceil((pos[0] - _EPS_M) / self._step))
            g = self._g_next
            x0 = g * self._step
            x1 = x0 + l
            i0 = int(np.searchsorted(pos, x0 - _EPS_M, "left"))
            i1 = int(np.searchsorted(pos, x1 - _EPS_M, "left"))
            ny_rows = self._ny - self._base
            if i1 < n or (final and i1 == n and pos[n - 1] >= x1 - _EPS_M):
                if i1 > ny_rows:
                    break  # the pre-whitened samples are not there yet
                if i0 == i1 and i1 < n and pos[i1] >= x1 + l:
                    out.extend(self._skip_jump(pos[i1]))
                    continue
                out.extend(self._resolve(g, i0, i1))
                self._g_next = g + 1
                continue
            if final:
                break
            if n - i0 > self._cap_seg:
                f = np.bitwise_or.reduce(self._flags[i0:n]) if n > i0 else 0
                out.extend(self._add_discard(g, self._reason_from_flags(f) or "low-speed", None))
                self._g_next = g + 1
                continue
            break
        out.extend(self._flush_pending())  # before the rows they read are dropped
        # drop samples no open segment needs
        if self._n and self._g_next is not None:
            x0 = self._g_next * self._step
            row = int(np.searchsorted(self._pos[:self._n], x0 - _EPS_M, "left"))
            # keep one sample before the segment start for the entry-crossing interpolation
            self._drop_before(min(row - 1, self._ny - self._base) if row > 0 else 0)
        return out

    @staticmethod
    def _reason_from_flags(f: int) -> str | None:
        if f & _F_MISSING:
            return "missing-samples"
        if f & _F_SETTLE:
            return "settling"  # the pre-whitening's memory after a start or a gap
        if f & _F_GPS:
            return "gps-gap"
        if f & _F_REVERSE:
            return "reversing"
        return None

    def _skip_jump(self, landing_m: float) -> list[Section]:
        """The position jumped far past the next segment: count gps-gap in open sections only."""
        assert self._g_next is not None  # set by _resolve_segments before any skip
        g_new = int(math.floor((landing_m - self._l) / self._step)) + 1
        g_new = max(g_new, self._g_next + 1)
        out = self._flush_pending()
        for i in sorted(list(self._acc)):
            acc = self._acc[i]
            first, last = i * self._q, i * self._q + self._k - 1
            lo, hi = max(first, self._g_next), min(last, g_new - 1)
            for _ in range(max(0, hi - lo + 1)):
                acc.discard("gps-gap")
                acc.resolved += 1
            if last < g_new:
                out.extend(self._emit(self._acc.pop(i), flushed=False))
        self._g_next = g_new
        return out

    def _crossing_time(self, x: float, i: int) -> tuple[float, float]:
        """Sample-clock time and UTC at which position x is crossed, between rows i-1 and i."""
        # Python floats (item) rather than NumPy scalars: the same IEEE arithmetic, less overhead
        pos = self._pos
        if i <= 0:
            j = 0.0
        elif i >= self._n:
            j = float(self._n - 1)
        else:
            p0, p1 = pos.item(i - 1), pos.item(i)
            frac = (x - p0) / (p1 - p0) if p1 > p0 else 1.0
            j = (i - 1) + min(max(frac, 0.0), 1.0)
        jf = int(math.floor(j))
        jc = min(jf + 1, self._n - 1)
        uf = self._utc.item(jf)
        u = uf + (self._utc.item(jc) - uf) * (j - jf)
        return (self._base + j) / self.fs, u

    def _resolve(self, g: int, i0: int, i1: int) -> list[Section]:
        l = self._l
        x0 = g * self._step
        nseg = i1 - i0
        if nseg < 16:
            return self._add_discard(g, "gps-gap", None)
        f = int(np.bitwise_or.reduce(self._flags[i0:i1]))
        reason = self._reason_from_flags(f)
        t0, u0 = self._crossing_time(x0, i0)
        tm, _ = self._crossing_time(x0 + l / 2, int(np.searchsorted(self._pos[:self._n], x0 + l / 2 - _EPS_M)))
        t1, u1 = self._crossing_time(x0 + l, i1)
        kin = None
        if not (f & _F_GPS):
            v1, va, v2, _acc = segment_kinematics(t0, tm, t1, l)
            kin = (v1, va, v2, t0, t1, u0, u1)
        if reason is None and kin is not None:
            v1, va, v2 = kin[:3]
            if self._inverse:
                if not (va >= self._v_floor):
                    reason = "low-speed"
                elif not self._noise_available() and not (min(v1, v2, va) >= self.config.v_min_mps):
                    # no noise estimate yet (none configured, no standstill measured): nothing
                    # tells a slow segment's noise-amplified long bands from roughness, so the
                    # paper's speed floor holds until one is known
                    reason = "low-speed"
            elif not (min(v1, v2, va) >= self.config.v_min_mps):
                reason = "low-speed"
            else:
                sm = max(max(va, v1) / min(va, v1), max(va, v2) / min(va, v2)) - 1.0
                if sm * 100.0 > self.config.smearing_max_pct:
                    reason = "smearing"
        elif reason is None:
            reason = "gps-gap"
        if reason is not None:
            return self._add_discard(g, reason, kin)
        sections = self._sections_of(g)
        if len(sections) == 0:
            return []  # a segment between sections (hop > section length)
        raw = self._raw[:, i0:i1]
        mean = np.add.reduce(raw, axis=1) / nseg  # ndarray.mean's arithmetic, without its wrapper
        ms = np.maximum(np.einsum("ij,ij->i", raw, raw) / nseg - mean * mean, 0.0)
        if self._inverse:
            out: list[Section] = []
            if self._pending and self._pending[-1][0] != g - 1:
                out.extend(self._flush_pending())
            self._pending.append((g, i0, i1, kin, ms))
            if len(self._pending) >= _BATCH or self._cells_per_step is None:
                out.extend(self._flush_pending())
            return out
        p, r, valid, _v = self._spectra.periodograms(self._y[:, i0:i1])
        noise = self._paper_noise(nseg, valid) if self._noise_available() else None
        return self._accumulate(g, p, r, valid, noise, ms, kin)


def derive_sections(acceleration, sample_rate, position, config: DerivationConfig | None = None,
                    valid=None, utc_s=None) -> list[Section]:
    """Derive the roughness sections of a whole record.

    Parameters
    ----------
    acceleration : array_like (n,) or (n, C)
        Axle-box acceleration [m/s^2], finite.
    sample_rate : float
        f_s [Hz], at least 2 v_max / lambda_min (SampleRateError otherwise).
    position : array_like (n,)
        Position along the track of each sample [m], non-decreasing up to
        config.position_jitter_m; NaN where unknown (those segments are gps-gap).
    config : DerivationConfig, optional
    valid, utc_s : optional, as for SectionDeriver.feed.

    Returns
    -------
    list of Section, in order of section index, channels within a section; each gives its
    record with `.record(**meta)`. A record that reverses is refused here (use
    SectionDeriver, which discards the segments as "reversing").
    """
    if isinstance(sample_rate, bool) or not isinstance(sample_rate, (int, float, np.floating, np.integer)):
        raise ValueError(f"sample_rate must be a number in Hz, got {sample_rate!r}")
    a = np.asarray(acceleration, dtype=float)
    p = np.asarray(position, dtype=float)
    if a.ndim not in (1, 2) or a.shape[0] == 0:
        raise ValueError(f"acceleration must have shape (n,) or (n, C) with n >= 1, got {a.shape}")
    if p.ndim != 1 or p.shape[0] != a.shape[0]:
        raise ValueError(f"position must have one value per sample: {a.shape[0]} samples but position has shape {p.shape}")
    if valid is None and not np.all(np.isfinite(a)):
        bad = int(np.nonzero(~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1))[0][0])
        raise ValueError(f"acceleration is not finite (NaN or inf) at sample {bad}")
    cfg = config if config is not None else DerivationConfig()
    fin = np.isfinite(p)
    if np.any(np.isinf(p)):
        raise ValueError(f"position is infinite at sample {int(np.nonzero(np.isinf(p))[0][0])}")
    pf = p[fin]
    if pf.size > 1:
        back = np.maximum.accumulate(pf) - pf
        if np.any(back > cfg.position_jitter_m):
            k = int(np.nonzero(fin)[0][np.argmax(back > cfg.position_jitter_m)])
            raise ValueError(f"position goes backwards by {float(back.max()):.3g} m (at sample {k}), more than "
                             f"position_jitter_m = {cfg.position_jitter_m} m")
    deriver = SectionDeriver(float(sample_rate), cfg, 1 if a.ndim == 1 else a.shape[1])
    out = deriver.feed(a, p, valid=valid, utc_s=utc_s)
    out.extend(deriver.flush())
    return out
