"""Sequence repair shared by the CAN and serial ADC decoders.

Every ADC frame carries the ADC's sample counter of its first sample slot (the
"sequence counter"; 16 bits on classic CAN, 32 bits on CAN FD and serial). The
`Sequencer` turns frames in arrival order into `SampleBlock`s in counter order:

- the wire counter is unwrapped by chaining the signed modular difference between
  consecutive frames (so a batch may span many wraps as long as consecutive frames
  are less than half the counter range apart);
- a frame whose slots were already received (still pending, or emitted recently:
  a ring of the last `history` emitted frame starts) is a duplicate and dropped;
- a frame older than the emitted horizon that was NOT received before is "late":
  its slots were already emitted as a gap, so it is dropped (its gap stays marked);
- frames that arrive out of order are held in a small window and put back in place
  (`reorder_window_frames` frames, or `hold_s` seconds of receive time, whichever
  releases first); a slot still missing when the window passes is emitted as a
  gap: zeros with ``valid == False`` at its right counter, never a shift;
- a jump forward by more than `max_gap_slots` starts a new block at the new
  counter (the gap is not materialised, to keep memory fixed: consumers see
  ``block.first_counter > previous.end_counter``);
- a jump backward by more than `restart_slots` (default `max_gap_slots`; at most
  a quarter of the counter range) is an ADC restart: pending frames are emitted, the state is
  reset and `counters.restarts` incremented; the next block's `first_counter`
  is then lower than the previous block's end.

Everything is vectorised per batch with numpy (no per-sample Python).
"""

from __future__ import annotations

import numpy as np

from .types import DriverCounters, SampleBlock


class Sequencer:
    """Order, de-duplicate and gap-mark ADC frames.

    Parameters
    ----------
    counter_bits : int
        Width of the wire counter (16 or 32).
    reorder_window_frames : int
        How many frames after a missing one may still arrive before it is
        declared lost.
    hold_s : float
        Longest a frame is held waiting for a missing predecessor, s of receive time.
    max_gap_slots : int
        Largest gap materialised as invalid rows; larger gaps start a new block.
    history : int
        Emitted frame starts remembered to tell duplicates from late frames.
    """

    def __init__(self, counter_bits: int, counters: DriverCounters, *,
                 reorder_window_frames: int = 8, hold_s: float = 0.05,
                 max_gap_slots: int = 20000, history: int = 1024,
                 restart_slots: int | None = None) -> None:
        if counter_bits not in (16, 32):
            raise ValueError(f"counter_bits must be 16 or 32, got {counter_bits!r}")
        if reorder_window_frames < 0:
            raise ValueError("reorder_window_frames must be >= 0")
        self.modulus = 1 << counter_bits
        self.counters = counters
        self.window = int(reorder_window_frames)
        self.hold_s = float(hold_s)
        self.max_gap_slots = int(max_gap_slots)
        # a frame this far behind the newest is not a reordering: the ADC restarted
        self.restart_slots = int(restart_slots if restart_slots is not None
                                 else max_gap_slots)
        self.restart_slots = min(self.restart_slots, self.modulus // 4)
        self._hist = np.full(int(history), -1, dtype=np.int64)
        self._hist_pos = 0
        self.reset()

    def reset(self) -> None:
        self.next_counter: int | None = None   # unwrapped counter of the next slot to emit
        self._last_wire: int | None = None
        self._last_full: int = 0
        self._max_seen: int = -1
        self._p_start = np.empty(0, np.int64)
        self._p_len = np.empty(0, np.int64)
        self._p_t = np.empty(0, np.float64)
        self._p_vals: list[np.ndarray] = []   # one (k, C) array per pending frame
        self._hist[:] = -1

    # ------------------------------------------------------------------ helpers
    def _unwrap(self, wire: np.ndarray) -> np.ndarray:
        m = self.modulus
        half = m // 2
        prev = np.empty_like(wire)
        prev[0] = wire[0] if self._last_wire is None else self._last_wire
        prev[1:] = wire[:-1]
        d = (wire - prev) % m
        d = np.where(d >= half, d - m, d)
        base = int(wire[0]) if self._last_wire is None else self._last_full
        if self._last_wire is None:
            d[0] = 0
        full = base + np.cumsum(d)
        self._last_wire = int(wire[-1])
        self._last_full = int(full[-1])
        return full

    def _remember(self, starts: np.ndarray) -> None:
        h = self._hist
        n = starts.size
        if n >= h.size:
            h[:] = starts[-h.size:]
            self._hist_pos = 0
            return
        idx = (self._hist_pos + np.arange(n)) % h.size
        h[idx] = starts
        self._hist_pos = int((self._hist_pos + n) % h.size)

    # ------------------------------------------------------------------ API
    def push(self, wire: np.ndarray, lengths: np.ndarray, values: list[np.ndarray] | np.ndarray,
             rx_s: np.ndarray, n_channels: int, meta: dict) -> list[SampleBlock]:
        """Accept a batch of valid sample frames (arrival order) and return the
        blocks that are now complete.

        `wire` (n,) wire counters, `lengths` (n,) slots per frame, `values` n arrays
        (k_i, C) int16, `rx_s` (n,) receive times. `meta` holds the SampleBlock
        fields scale_mps2_per_count, sample_rate_hz, adc_id.
        """
        out: list[SampleBlock] = []
        n = int(wire.size)
        if n == 0:
            return out
        wire = wire.astype(np.int64)
        full = self._unwrap(wire)
        # Restart detection: a frame far below everything seen before it.
        run_max = np.maximum.accumulate(np.concatenate(([max(self._max_seen, full[0])], full)))[:-1]
        restart = np.flatnonzero(full < run_max - self.restart_slots)
        if restart.size:
            i = int(restart[0])
            if i > 0:
                out += self._accept(full[:i], lengths[:i], values[:i], rx_s[:i], n_channels, meta)
            out += self.flush(n_channels, meta)
            self.counters.restarts += 1
            self.reset()
            # re-unwrap the rest from its own first frame
            out += self.push(wire[i:], lengths[i:], values[i:], rx_s[i:], n_channels, meta)
            return out
        out += self._accept(full, lengths, values, rx_s, n_channels, meta)
        return out

    def _accept(self, full, lengths, values, rx_s, n_channels, meta) -> list[SampleBlock]:
        c = self.counters
        n = full.size
        lengths = np.asarray(lengths, np.int64)
        nxt = self.next_counter
        if (nxt is not None and self._p_start.size == 0 and int(full[0]) == nxt
                and (n == 1 or np.array_equal(full[1:] - full[:-1], lengths[:-1]))):
            # the usual case: in order, contiguous, nothing held -> one block at once
            c.frames_ok += n
            self._max_seen = max(self._max_seen, int(full[-1]))
            self._remember(full)
            if isinstance(values, np.ndarray):
                samples = values.reshape(-1, n_channels)
            else:
                samples = np.concatenate(values, axis=0)
            rows = int(samples.shape[0])
            c.samples_ok += rows
            self.next_counter = nxt + rows
            return [SampleBlock(first_counter=nxt, samples=samples, valid=np.ones(rows, bool),
                                receive_monotonic_s=float(np.max(rx_s)), **meta)]
        values = list(values)
        if nxt is None:
            # counters below 0 can only come from reordering before the very first
            # frame seen: they are treated as late
            nxt = self.next_counter = max(0, int(full.min()))
        old = full < nxt
        # duplicates: already emitted (history), already pending, or earlier in this batch
        in_hist = np.zeros(n, bool)
        if old.any():
            hist = set(self._hist.tolist())
            in_hist = np.fromiter((int(f) in hist for f in full), bool, count=n)
        pend = set(self._p_start.tolist())
        in_pend = np.fromiter((int(f) in pend for f in full), bool, count=n) if pend else np.zeros(n, bool)
        first_in_batch = np.zeros(n, bool)
        first_in_batch[np.unique(full, return_index=True)[1]] = True
        dup = (old & in_hist) | (~old & (in_pend | ~first_in_batch)) | (old & ~first_in_batch)
        late = old & ~dup
        ok = ~dup & ~late
        c.frames_duplicated += int(np.count_nonzero(dup))
        c.frames_late += int(np.count_nonzero(late))
        c.frames_ok += int(np.count_nonzero(ok))
        # reordered: accepted while a later frame had already arrived
        prior_max = np.maximum.accumulate(np.concatenate(([self._max_seen], full)))[:-1]
        c.frames_reordered += int(np.count_nonzero(ok & (full < prior_max)))
        self._max_seen = max(self._max_seen, int(full.max()))
        idx = np.flatnonzero(ok)
        if idx.size:
            self._p_start = np.concatenate((self._p_start, full[idx]))
            self._p_len = np.concatenate((self._p_len, np.asarray(lengths, np.int64)[idx]))
            self._p_t = np.concatenate((self._p_t, np.asarray(rx_s, np.float64)[idx]))
            self._p_vals.extend(values[i] for i in idx)
        return self._emit(n_channels, meta, now_s=float(np.max(rx_s)), force=False)

    def poll(self, now_s: float, n_channels: int, meta: dict) -> list[SampleBlock]:
        """Release frames held longer than `hold_s` (call when no frames arrive)."""
        return self._emit(n_channels, meta, now_s=now_s, force=False)

    def flush(self, n_channels: int, meta: dict) -> list[SampleBlock]:
        """Emit everything pending, gaps marked (end of stream / restart)."""
        return self._emit(n_channels, meta, now_s=np.inf, force=True)

    @property
    def pending_frames(self) -> int:
        return int(self._p_start.size)

    def _trim_overlaps(self) -> None:
        """Make the pending frames disjoint and at or after `next_counter`.

        Frames whose slots overlap (a repeated half frame, a counter off by a few, a
        fuzzer) would otherwise put two values in one slot or move the stream
        backwards. In counter order, a slot already covered (by an earlier-starting
        frame, or already emitted) keeps its first value; the overlapping head of the
        later frame is cut off, and a frame left with nothing new is a duplicate
        (moved from `frames_ok` to `frames_duplicated`, so `consistent` holds).
        """
        nxt = self.next_counter
        st, ln = self._p_start, self._p_len
        if st.size == 0 or nxt is None:
            return
        order = np.argsort(st, kind="stable")
        ends = (st + ln)[order]
        covered = np.maximum.accumulate(np.concatenate(([nxt], ends)))[:-1]
        if not np.any(st[order] < covered):
            return  # the usual case: disjoint
        keep = []
        for j, i in enumerate(order.tolist()):
            cut = int(covered[j] - st[i])
            if cut <= 0:
                keep.append(i)
            elif cut < ln[i]:
                st[i] += cut
                ln[i] -= cut
                self._p_vals[i] = self._p_vals[i][cut:]
                keep.append(i)
            else:
                self.counters.frames_ok -= 1
                self.counters.frames_duplicated += 1
        keep.sort()
        self._p_start, self._p_len, self._p_t = st[keep], ln[keep], self._p_t[keep]
        self._p_vals = [self._p_vals[i] for i in keep]

    def _emit(self, n_channels: int, meta: dict, now_s: float, force: bool) -> list[SampleBlock]:
        if self._p_start.size == 0 or self.next_counter is None:
            return []
        self._trim_overlaps()
        if self._p_start.size == 0:
            return []
        order = np.argsort(self._p_start, kind="stable")
        st = self._p_start[order]
        ln = self._p_len[order]
        tt = self._p_t[order]
        ends = st + ln
        nxt = self.next_counter
        if force:
            n_emit = st.size
        else:
            # the run contiguous from nxt goes out at once
            starts_expected = np.concatenate(([nxt], ends[:-1]))
            brk = np.flatnonzero(st != starts_expected)
            n_contig = int(brk[0]) if brk.size else st.size
            # overdue: enough later frames arrived, or held too long
            typical = int(np.median(ln)) if ln.size else 1
            overdue = (st <= ends.max() - (self.window + 1) * max(typical, 1)) | (tt <= now_s - self.hold_s)
            od = np.flatnonzero(overdue)
            n_over = int(od[-1]) + 1 if od.size else 0
            n_emit = max(n_contig, n_over)
        if n_emit == 0:
            return []
        e_st, e_ln, e_t = st[:n_emit], ln[:n_emit], tt[:n_emit]
        e_vals = [self._p_vals[i] for i in order[:n_emit]]
        keep = order[n_emit:]
        self._p_start, self._p_len, self._p_t = st[n_emit:], ln[n_emit:], tt[n_emit:]
        self._p_vals = [self._p_vals[i] for i in keep]
        self._remember(e_st)

        # split into pieces where a gap is too long to materialise
        prev_end = np.concatenate(([nxt], (e_st + e_ln)[:-1]))
        gap = e_st - prev_end
        cuts = np.flatnonzero(gap > self.max_gap_slots)
        bounds = [0, *cuts.tolist(), n_emit]
        blocks: list[SampleBlock] = []
        c = self.counters
        piece_start = nxt
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a == b:
                continue
            if a > 0 or gap[0] > self.max_gap_slots:
                # un-materialised gap before this piece
                skipped = int(gap[a])
                c.samples_lost += skipped
                typical = int(e_ln[a])
                c.frames_lost += -(-skipped // max(typical, 1))
                piece_start = int(e_st[a])
            s, l = e_st[a:b], e_ln[a:b]
            end = int((s + l).max())
            nrows = end - piece_start
            samples = np.zeros((nrows, n_channels), np.int16)
            valid = np.zeros(nrows, bool)
            offs = s - piece_start
            rows = np.repeat(offs, l) + (np.arange(int(l.sum())) - np.repeat(np.cumsum(l) - l, l))
            samples[rows] = np.concatenate(e_vals[a:b], axis=0)
            valid[rows] = True
            nlost = int(nrows - np.count_nonzero(valid))
            if nlost:
                c.samples_lost += nlost
                # count lost frames per gap run
                edges = np.diff(np.concatenate(([1], valid.view(np.int8), [1])))
                run_len = np.flatnonzero(edges == 1) - np.flatnonzero(edges == -1)
                k = max(int(np.median(l)), 1)
                c.frames_lost += int(np.sum(-(-run_len // k)))
            c.samples_ok += int(nrows - nlost)
            blocks.append(SampleBlock(first_counter=piece_start, samples=samples, valid=valid,
                                      receive_monotonic_s=float(e_t[a:b].max()), **meta))
            piece_start = end
        self.next_counter = piece_start
        return blocks
