"""The derivation's fixed buffers: the staging chunk and the sample buffer.

Fixed memory (docs/derivation.md): the sample buffer holds at most one segment at the
lowest accepted speed plus two input chunks, the pre-whitener's latency and its settling
fit; the staging buffers one chunk (about 0.8 s, at most 8192 samples). `StagingBuffers`
is a part of `edge.core.derivation.SectionDeriver` (docs/architecture.md "The
derivation's parts").
"""

from __future__ import annotations

import math

import numpy as np

from edge.core.deriver.record import Section
from edge.core.deriver.state import DeriverState, _SectionAccumulator

_CHUNK = 8192          # most input samples processed at a time (bounds the buffer)


class StagingBuffers(DeriverState):
    """SectionDeriver's part that owns the staging chunk and the sample buffer."""

    def _init_buffers(self) -> None:
        # samples staged before they are processed: about 0.8 s (bounded latency), at most _CHUNK
        self._chunk = int(min(_CHUNK, max(256, 1 << int(math.ceil(math.log2(0.8 * self.fs))))))
        # the pre-whitener holds up to K outputs back after a start or a break (settling)
        cap = self._cap_seg + 2 * self._chunk + self._pw._nfft + self.prewhitening.fit_samples + 16
        self._cap = cap
        c = self.n_channels
        self._pos = np.zeros(cap)
        self._flags = np.zeros(cap, dtype=np.uint8)
        # channel-first: per-segment FFTs and statistics run along contiguous memory
        self._raw = np.zeros((c, cap))
        self._y = np.zeros((c, cap))
        self._utc = np.full(cap, np.nan)
        self._base = 0        # global index of buffer row 0
        self._n = 0           # rows filled (metadata)
        self._ny = 0          # global count of pre-whitened samples received
        self._in = 0          # global count of samples fed
        self._hw = -math.inf  # high-water position
        self._last_valid = None
        self._last_bad = -1   # global index ending the last long gap (the start counts as one)
        self._gap_run = 0     # length of a run of missing samples still open at the chunk end
        self._resettle = False  # a break ended (or may end) before the next valid sample
        # runs of missing samples up to 50 ms are filled without waiting for G to settle:
        # measured, a 10 ms gap changes the following sections' levels by < 0.001 dB and a
        # 100 ms gap by 0.045 dB (docs/derivation.md)
        self._gap_free = int(0.05 * self.fs)
        self._settle = self.prewhitening.settle_samples
        self._g_next: int | None = None
        self._acc: dict[int, _SectionAccumulator] = {}
        # inverse mode: kept segments waiting to be transformed together, in order; every
        # discard, skip and the end of each resolve pass first completes them
        self._pending: list[tuple] = []
        self._flushed = False
        self._st_a = np.zeros((self._chunk, c))
        self._st_p = np.zeros(self._chunk)
        self._st_v = np.zeros(self._chunk, dtype=bool)
        self._st_u = np.full(self._chunk, np.nan)
        self._st_has_u = False
        self._st_n = 0

    def _ingest_stage(self) -> list[Section]:
        m = self._st_n
        self._st_n = 0
        if m == 0:
            return []
        u = self._st_u[:m].copy() if self._st_has_u else None
        # views of the staging buffers: _ingest copies what it keeps (and copies a before
        # filling missing samples), and the stage is refilled only after it returns
        return self._ingest(self._st_a[:m], self._st_p[:m], self._st_v[:m], u)

    def _store_y(self, y) -> None:
        """Put channel-first pre-whitened samples (C, m) into the rows they belong to."""
        m = y.shape[1]
        if not m:
            return
        g_start = self._ny
        self._ny += m
        # rows of the buffer these outputs belong to
        r0 = g_start - self._base
        r1 = r0 + m
        s0 = max(r0, 0)
        s1 = min(r1, self._n)
        if s1 > s0:
            self._y[:, s0:s1] = y[:, s0 - r0: s1 - r0]

    def _make_room(self, m: int) -> None:
        if self._n + m <= self._cap:
            return
        # should not happen: segments are resolved or discarded before the buffer fills
        raise RuntimeError("derivation buffer overflow (internal error)")  # pragma: no cover

    def _drop_before(self, row: int) -> None:
        if row <= 0:
            return
        row = min(row, self._n)
        keep = self._n - row
        if keep:
            self._pos[:keep] = self._pos[row:self._n]
            self._flags[:keep] = self._flags[row:self._n]
            self._raw[:, :keep] = self._raw[:, row:self._n]
            self._y[:, :keep] = self._y[:, row:self._n]
            self._utc[:keep] = self._utc[row:self._n]
        self._n = keep
        self._base += row
