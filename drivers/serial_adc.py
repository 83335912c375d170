"""The accelerometer ADC over a serial line: framing, encoder, decoder, reader.

Framing (`docs/protocols/serial-adc.md`), all little-endian::

    A5 5A | LEN u16 | BODY (LEN bytes) | CRC u32

    BODY = TYPE u8 | ADC u8 | C u8 | FLAGS u8 | COUNTER u32 | payload
      TYPE 1, samples:  K slots x C int16 (slot-major), LEN = 8 + 2 K C
      TYPE 2, config:   rate float32 Hz | scale float32 m/s² per count, LEN = 16
    CRC = zlib.crc32 (CRC-32/ISO-HDLC) of LEN and BODY

The decoder resynchronises after garbage, a torn frame or a wrong CRC by searching
the next sync word one byte after the failed one; it never raises on what the
line sends, and its buffer is bounded.
"""

from __future__ import annotations

import collections
import struct
import threading
import zlib

import numpy as np

from .sequencer import Sequencer
from .serial_io import SerialReader
from .types import AdcConfig, DriverCounters, SampleBlock

SYNC = b"\xa5\x5a"
TYPE_SAMPLES = 1
TYPE_CONFIG = 2
HEADER_LEN = 8               # TYPE ADC C FLAGS COUNTER
MAX_BODY = 8 + 2 * 2048      # at most 2048 int16 values per frame
_LEN = struct.Struct("<H")
_HDR = struct.Struct("<BBBBI")
_CFG = struct.Struct("<ff")
_CRC = struct.Struct("<I")


def _frame(body: bytes) -> bytes:
    ln = _LEN.pack(len(body))
    return SYNC + ln + body + _CRC.pack(zlib.crc32(ln + body))


def encode_config_frame(config: AdcConfig) -> bytes:
    if not (0 <= config.adc_id <= 255):
        raise ValueError(f"adc_id must be 0..255, got {config.adc_id}")
    body = _HDR.pack(TYPE_CONFIG, config.adc_id, config.n_channels, 0, config.counter % (1 << 32))
    return _frame(body + _CFG.pack(config.sample_rate_hz, config.scale_mps2_per_count))


def encode_sample_frame(adc_id: int, first_counter: int, counts: np.ndarray) -> bytes:
    """One frame carrying counts (K, C) int16 starting at `first_counter`."""
    c = np.asarray(counts)
    if c.ndim != 2 or c.dtype != np.int16:
        raise ValueError(f"counts must be (K, C) int16, got {c.dtype} {c.shape}")
    if not (1 <= c.shape[1] <= 255) or c.size == 0 or 2 * c.size + HEADER_LEN > MAX_BODY:
        raise ValueError(f"frame of shape {c.shape} does not fit the serial framing")
    body = _HDR.pack(TYPE_SAMPLES, adc_id, c.shape[1], 0, first_counter % (1 << 32))
    return _frame(body + c.astype("<i2").tobytes())


class SerialAdcEncoder:
    """The emulated serial ADC: counts in, byte stream out (K slots per frame)."""

    def __init__(self, config: AdcConfig, slots_per_frame: int = 50, first_counter: int = 0) -> None:
        if slots_per_frame < 1 or 2 * slots_per_frame * config.n_channels + HEADER_LEN > MAX_BODY:
            raise ValueError(f"slots_per_frame {slots_per_frame} out of range for {config.n_channels} channels")
        self.config = config
        self.k = int(slots_per_frame)
        self.counter = int(first_counter)
        self._rest = np.zeros((0, config.n_channels), np.int16)

    def frames(self, counts: np.ndarray) -> list[bytes]:
        c = np.asarray(counts, np.int16)
        if c.ndim == 1:
            c = c[:, None]
        if c.shape[1] != self.config.n_channels:
            raise ValueError(f"counts must be (n, {self.config.n_channels}), got {c.shape}")
        c = np.concatenate((self._rest, c)) if self._rest.size else c
        nfr = c.shape[0] // self.k
        out = [encode_sample_frame(self.config.adc_id, self.counter + i * self.k,
                                   c[i * self.k:(i + 1) * self.k]) for i in range(nfr)]
        self.counter += nfr * self.k
        self._rest = c[nfr * self.k:].copy()
        return out

    def feed(self, counts: np.ndarray) -> bytes:
        return b"".join(self.frames(counts))

    def config_frame(self) -> bytes:
        from dataclasses import replace
        return encode_config_frame(replace(self.config, counter=self.counter))


class SerialAdcDecoder:
    """Byte stream in, `SampleBlock`s out, for ADC `adc_id`.

    Every candidate frame (a sync word followed by a plausible length) is counted
    once in `counters.frames_in` and once in its disposition (see
    `DriverCounters.consistent`); bytes skipped while searching for a sync word are
    `bytes_discarded`, each restart of the search after a failed candidate is a
    `resync`. Sample frames before the first configuration frame are held (at most
    `max_unconfigured_frames`) and decoded when it arrives.
    """

    def __init__(self, adc_id: int = 0, config: AdcConfig | None = None, *,
                 reorder_window_frames: int = 4, hold_s: float = 0.1,
                 max_gap_slots: int = 20000, max_unconfigured_frames: int = 1024) -> None:
        self.adc_id = int(adc_id)
        self.config = config
        self.last_config_frame: AdcConfig | None = None
        self.counters = DriverCounters()
        self._last_rx = 0.0
        self._seq = Sequencer(32, self.counters, reorder_window_frames=reorder_window_frames,
                              hold_s=hold_s, max_gap_slots=max_gap_slots)
        self._buf = bytearray()
        # (counter, samples (k, nch), receive time) of sample frames before any configuration:
        # decoded when the first configuration frame arrives (as drivers.can_adc does)
        self._unconfigured: collections.deque = collections.deque(maxlen=int(max_unconfigured_frames))

    def _meta(self) -> dict:
        c = self.config
        assert c is not None  # samples are decoded only once configured
        return dict(scale_mps2_per_count=c.scale_mps2_per_count, sample_rate_hz=c.sample_rate_hz,
                    adc_id=self.adc_id)

    def feed(self, data: bytes, rx_s: float) -> list[SampleBlock]:
        """Append received bytes; return the blocks that are complete."""
        self.counters.bytes_in += len(data)
        self._buf += data
        self._last_rx = rx_s
        return self._parse(rx_s, final=False)

    def _parse(self, rx_s: float, final: bool) -> list[SampleBlock]:
        c = self.counters
        buf = self._buf
        wire: list[int] = []
        lens: list[int] = []
        vals: list[np.ndarray] = []
        ts: list[float] = []
        out: list[SampleBlock] = []
        pos = 0
        nbuf = len(buf)
        while True:
            j = buf.find(SYNC, pos)
            if j < 0:
                # keep a possible first sync byte at the very end
                keep = 1 if not final and nbuf > pos and buf[-1] == SYNC[0] else 0
                c.bytes_discarded += nbuf - pos - keep
                pos = nbuf - keep
                break
            c.bytes_discarded += j - pos
            pos = j
            if nbuf - pos < 4:
                if final:
                    c.bytes_discarded += nbuf - pos
                    pos = nbuf
                break
            (blen,) = _LEN.unpack_from(buf, pos + 2)
            end = pos + 4 + blen + 4
            bad_length = blen < HEADER_LEN or blen > MAX_BODY
            if not bad_length and end > nbuf:
                if not final:
                    break  # torn so far: wait for the rest
                bad_length = True  # end of stream: a torn frame; look for frames inside it
            if bad_length:
                c.frames_in += 1
                c.bad_length += 1
                c.resyncs += 1
                c.bytes_discarded += 1
                pos += 1
                continue
            c.frames_in += 1
            (crc,) = _CRC.unpack_from(buf, end - 4)
            if zlib.crc32(memoryview(buf)[pos + 2:end - 4]) != crc:
                c.crc_errors += 1
                c.resyncs += 1
                c.bytes_discarded += 1
                pos += 1
                continue
            typ, adc, nch, _flags, counter = _HDR.unpack_from(buf, pos + 4)
            payload = bytes(buf[pos + 4 + HEADER_LEN:end - 4])
            pos = end
            if adc != self.adc_id or typ not in (TYPE_SAMPLES, TYPE_CONFIG):
                c.unknown_id += 1
                continue
            if typ == TYPE_CONFIG:
                if len(payload) != _CFG.size:
                    c.bad_length += 1
                    continue
                rate, scale = _CFG.unpack(payload)
                try:
                    cfg = AdcConfig(adc_id=adc, sample_rate_hz=float(rate), n_channels=nch,
                                    scale_mps2_per_count=float(scale), counter=counter,
                                    receive_monotonic_s=rx_s)
                except ValueError:
                    c.bad_config += 1
                    continue
                c.config_frames += 1
                out += self._push(wire, lens, vals, ts)
                out += self._set_config(cfg)
                continue
            if nch < 1 or len(payload) % (2 * nch):
                c.bad_length += 1
                continue
            if self.config is None:
                c.frames_unconfigured += 1
                self._unconfigured.append((counter, np.frombuffer(payload, "<i2").reshape(-1, nch), rx_s))
                continue
            if nch != self.config.n_channels:
                c.bad_config += 1
                continue
            wire.append(counter)
            v = np.frombuffer(payload, "<i2").reshape(-1, nch).astype(np.int16)
            vals.append(v)
            lens.append(v.shape[0])
            ts.append(rx_s)
        del buf[:pos]
        if len(buf) > 2 * (MAX_BODY + 8):
            # cannot happen with the checks above (a candidate is at most MAX_BODY+8);
            # kept as the memory bound's last line of defence
            c.bytes_discarded += len(buf)
            buf.clear()
        out += self._push(wire, lens, vals, ts)
        if not wire:
            out += self.poll(rx_s)
        return out

    def _push(self, wire, lens, vals, ts) -> list[SampleBlock]:
        if not wire:
            return []
        assert self.config is not None  # frames before the first configuration are held, not decoded
        out = self._seq.push(np.asarray(wire, np.int64), np.asarray(lens, np.int64), list(vals),
                             np.asarray(ts, np.float64), self.config.n_channels, self._meta())
        for pending in (wire, lens, vals, ts):
            pending.clear()
        return out

    def _set_config(self, cfg: AdcConfig) -> list[SampleBlock]:
        self.last_config_frame = cfg
        old = self.config
        if cfg.same_format(old):
            return []
        out = self._seq.flush(old.n_channels, self._meta()) if old is not None else []
        if old is not None:
            self.counters.config_changes += 1
        self.config = cfg
        if self._unconfigured:
            out += self._decode_held()
        return out

    def _decode_held(self) -> list[SampleBlock]:
        """Decode the frames held before the first configuration (they move from
        `frames_unconfigured` to what the sequencer makes of them, or `bad_config`
        when their channel count is not the configuration's)."""
        held = list(self._unconfigured)
        self._unconfigured.clear()
        c = self.counters
        c.frames_unconfigured -= len(held)
        assert self.config is not None  # called by _set_config
        nch = self.config.n_channels
        fit = [h for h in held if h[1].shape[1] == nch]
        c.bad_config += len(held) - len(fit)
        wire = [h[0] for h in fit]
        vals = [h[1].astype(np.int16) for h in fit]
        return self._push(wire, [v.shape[0] for v in vals], vals, [h[2] for h in fit])

    def poll(self, now_s: float) -> list[SampleBlock]:
        """Release frames held for reordering longer than `hold_s`."""
        if self.config is None:
            return []
        return self._seq.poll(now_s, self.config.n_channels, self._meta())

    def flush(self) -> list[SampleBlock]:
        """End of stream: a torn last frame is counted, frames inside it recovered,
        everything held emitted."""
        out = self._parse(self._last_rx, final=True)
        if self.config is None:
            return out
        return out + self._seq.flush(self.config.n_channels, self._meta())


class SerialAdcReader:
    """A serial ADC read in its own thread; blocks go to a bounded queue.

    `get_blocks()` returns what was decoded so far. When the consumer stalls and
    `capacity_blocks` are waiting, new blocks are dropped and counted
    (`counters.buffer_overflow`); the samples show up as a counter jump.
    """

    def __init__(self, port: str, baudrate: int = 921600, adc_id: int = 0,
                 config: AdcConfig | None = None, capacity_blocks: int = 4096) -> None:
        self.decoder = SerialAdcDecoder(adc_id, config)
        self.counters = self.decoder.counters
        self.capacity = int(capacity_blocks)
        self._q: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self.reader = SerialReader(port, baudrate, self._on_bytes, name="serial-adc")

    def _put(self, blocks) -> None:
        for b in blocks:
            if len(self._q) >= self.capacity:
                self.counters.buffer_overflow += 1
            else:
                self._q.append(b)

    def _on_bytes(self, data: bytes, rx_s: float) -> None:
        with self._lock:
            self._put(self.decoder.feed(data, rx_s))

    def get_blocks(self) -> list[SampleBlock]:
        """Blocks decoded so far (and frames held past their reorder time when the
        line has gone quiet)."""
        import time
        with self._lock:
            self._put(self.decoder.poll(time.monotonic()))
            out = list(self._q)
            self._q.clear()
        return out

    def start(self) -> "SerialAdcReader":
        self.reader.start()
        return self

    def stop(self) -> None:
        self.reader.stop()

    def __enter__(self) -> "SerialAdcReader":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def line_rate_bytes_per_s(sample_rate_hz: float, n_channels: int, slots_per_frame: int) -> float:
    """Bytes per second on the line: f_s (2 C + 16 / K) (12 framing bytes + 4 CRC per frame)."""
    return sample_rate_hz * (2 * n_channels + (4 + HEADER_LEN + 4) / slots_per_frame)


def min_baudrate(sample_rate_hz: float, n_channels: int, slots_per_frame: int) -> float:
    """Smallest 8N1 baud rate (10 bits a byte) that carries the stream."""
    return 10.0 * line_rate_bytes_per_s(sample_rate_hz, n_channels, slots_per_frame)


__all__ = ["SYNC", "SerialAdcEncoder", "SerialAdcDecoder", "SerialAdcReader", "encode_sample_frame",
           "encode_config_frame", "line_rate_bytes_per_s", "min_baudrate"]
