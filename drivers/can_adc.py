"""The accelerometer ADC's CAN protocol: encoder (emulated ADC) and decoder.

The wire format is specified in `docs/protocols/can-adc.md` (and
`docs/protocols/can-adc.dbc`); in short, for ADC number ``a`` (0..15), all
little-endian, 11-bit identifiers:

=========================  ========  ======  ==========================================
frame                      id        length  payload
=========================  ========  ======  ==========================================
samples, classic CAN       0x100+a   8       u16 counter, 3 x int16
samples, CAN FD            0x120+a   64      u32 counter, 30 x int16
configuration / heartbeat  0x700+a   8       u8 (version<<4 | channels), u8 adc id,
                                             u16 sample rate Hz, float32 m/s² per count
=========================  ========  ======  ==========================================

The counter of a sample frame is the ADC's sample counter of the frame's first
sample slot; the int16 values are slot-major (slot 0 channel 0..C-1, slot 1, ...),
``K = 3 // C`` (classic) or ``K = 30 // C`` (FD) whole slots per frame, unused
values zero.

Decoding is vectorised per batch of frames (`AdcDecoder.decode_messages`); the
sequence repair (gaps, duplicates, reordering) is `drivers.sequencer.Sequencer`.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from typing import Iterable, Sequence

import numpy as np

from .sequencer import Sequencer
from .types import AdcConfig, DriverCounters, SampleBlock

SAMPLE_ID_CLASSIC = 0x100
SAMPLE_ID_FD = 0x120
CONFIG_ID = 0x700
MAX_ADC_ID = 15
PROTOCOL_VERSION = 1

CLASSIC_LEN = 8
FD_LEN = 64
CONFIG_LEN = 8
CLASSIC_VALUES = 3
FD_VALUES = 30

_CLASSIC_DT = np.dtype([("counter", "<u2"), ("v", "<i2", (CLASSIC_VALUES,))])
_FD_DT = np.dtype([("counter", "<u4"), ("v", "<i2", (FD_VALUES,))])
_CONFIG = struct.Struct("<BBHf")


def slots_per_frame(n_channels: int, fd: bool) -> int:
    """Whole sample slots (one int16 per channel) in one sample frame."""
    k = (FD_VALUES if fd else CLASSIC_VALUES) // int(n_channels)
    if k < 1:
        raise ValueError(
            f"{n_channels} channels do not fit a {'CAN FD' if fd else 'classic CAN'} sample frame "
            f"(at most {FD_VALUES if fd else CLASSIC_VALUES})")
    return k


def _check_adc_id(adc_id: int) -> int:
    if not (0 <= int(adc_id) <= MAX_ADC_ID):
        raise ValueError(f"adc_id must be 0..{MAX_ADC_ID}, got {adc_id!r}")
    return int(adc_id)


def encode_config_payload(config: AdcConfig) -> bytes:
    """The 8-byte configuration/heartbeat payload of `config`."""
    _check_adc_id(config.adc_id)
    if not (1 <= config.n_channels <= 15):
        raise ValueError(f"n_channels must be 1..15 on CAN, got {config.n_channels}")
    rate = int(round(config.sample_rate_hz))
    if not (1 <= rate <= 65535):
        raise ValueError(f"sample_rate_hz must be 1..65535 on CAN, got {config.sample_rate_hz}")
    return _CONFIG.pack((PROTOCOL_VERSION << 4) | config.n_channels, config.adc_id, rate,
                        config.scale_mps2_per_count)


def decode_config_payload(data: bytes, rx_s: float = math.nan) -> AdcConfig:
    """Parse a configuration payload; ValueError naming what is wrong."""
    if len(data) != CONFIG_LEN:
        raise ValueError(f"configuration frame must be {CONFIG_LEN} bytes, got {len(data)}")
    b0, adc_id, rate, scale = _CONFIG.unpack(bytes(data))
    version, n_ch = b0 >> 4, b0 & 0x0F
    if version != PROTOCOL_VERSION:
        raise ValueError(f"configuration frame protocol version {version}, expected {PROTOCOL_VERSION}")
    if adc_id > MAX_ADC_ID:
        raise ValueError(f"configuration frame adc id {adc_id} > {MAX_ADC_ID}")
    if n_ch < 1:
        raise ValueError("configuration frame says 0 channels")
    if rate < 1:
        raise ValueError("configuration frame says sample rate 0 Hz")
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"configuration frame scale {scale!r} m/s² per count is not > 0")
    return AdcConfig(adc_id=adc_id, sample_rate_hz=float(rate), n_channels=n_ch,
                     scale_mps2_per_count=float(np.float32(scale)), receive_monotonic_s=rx_s)


class AdcEncoder:
    """The emulated ADC: int16 counts in, CAN sample frames out (streaming).

    Parameters
    ----------
    config : AdcConfig
        adc id, channels, nominal rate and scale the ADC announces.
    fd : bool
        64-byte CAN FD frames (True) or classic 8-byte frames (False).
    first_counter : int
        Sample counter of the first slot fed.

    Slots that do not fill a whole frame are held until the next `feed` (so the
    wire never carries padding as samples).
    """

    def __init__(self, config: AdcConfig, fd: bool = True, first_counter: int = 0) -> None:
        _check_adc_id(config.adc_id)
        self.config = config
        self.fd = bool(fd)
        self.k = slots_per_frame(config.n_channels, self.fd)
        self.counter = int(first_counter)
        self.arbitration_id = (SAMPLE_ID_FD if self.fd else SAMPLE_ID_CLASSIC) + config.adc_id
        self._rest = np.zeros((0, config.n_channels), np.int16)

    def feed_payloads(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Encode counts (n, C) int16 into frame payloads.

        Returns ``(counters, payloads)``: the wire counter of each frame (before
        truncation to 16/32 bits) and a (frames, 8 or 64) uint8 array.
        """
        c = np.asarray(counts)
        if c.ndim == 1:
            c = c[:, None]
        if c.ndim != 2 or c.shape[1] != self.config.n_channels:
            raise ValueError(f"counts must be (n, {self.config.n_channels}), got shape {c.shape}")
        if c.dtype != np.int16:
            raise ValueError(f"counts must be int16, got {c.dtype}")
        c = np.concatenate((self._rest, c), axis=0) if self._rest.size else c
        nfr = c.shape[0] // self.k
        used = nfr * self.k
        self._rest = c[used:].copy()
        dt = _FD_DT if self.fd else _CLASSIC_DT
        rec = np.zeros(nfr, dt)
        counters = self.counter + self.k * np.arange(nfr, dtype=np.int64)
        rec["counter"] = counters % (1 << (32 if self.fd else 16))
        nv = self.k * self.config.n_channels
        rec["v"][:, :nv] = c[:used].reshape(nfr, nv)
        self.counter += used
        return counters, rec.view(np.uint8).reshape(nfr, dt.itemsize)

    def feed(self, counts: np.ndarray):
        """Encode counts into `can.Message`s (one per full frame)."""
        import can
        _, payloads = self.feed_payloads(counts)
        fd = self.fd
        aid = self.arbitration_id
        return [can.Message(arbitration_id=aid, is_extended_id=False, data=p.tobytes(),
                            is_fd=fd, bitrate_switch=fd) for p in payloads]

    @property
    def samples_per_frame(self) -> int:
        """Sample slots per frame (K)."""
        return self.k

    def sample_frames(self, first_counter: int, counts: np.ndarray):
        """Stateless: the frames carrying `counts` (n, C), n a multiple of K,
        starting at sample `first_counter` (for emulators that keep their own counter)."""
        n = np.asarray(counts).shape[0]
        if n % self.k:
            raise ValueError(f"sample_frames needs a multiple of {self.k} slots, got {n}")
        saved_counter, saved_rest = self.counter, self._rest
        self.counter, self._rest = int(first_counter), np.zeros((0, self.config.n_channels), np.int16)
        try:
            return self.feed(counts)
        finally:
            self.counter, self._rest = saved_counter, saved_rest

    def config_message(self):
        """The configuration/heartbeat frame (classic, 8 bytes; valid on FD buses too)."""
        import can
        return can.Message(arbitration_id=CONFIG_ID + self.config.adc_id, is_extended_id=False,
                           data=encode_config_payload(self.config), is_fd=False)


class AdcDecoder:
    """The vehicle's decoder for one ADC's frames.

    Parameters
    ----------
    adc_id : int
        Which ADC (0..15) this decoder listens to; frames of other ids count as
        unknown.
    config : AdcConfig or None
        The expected configuration (from the daemon's config). The ADC's own
        configuration frame overrides it (`counters.config_changes`). Sample frames
        before any configuration is known are held (at most `max_unconfigured_frames`,
        the newest) and decoded when the first configuration frame arrives, so a
        daemon started between two heartbeats loses nothing that arrived; while held,
        and if dropped from the hold or never configured, they count as
        `frames_unconfigured`.
    reorder_window_frames, hold_s, max_gap_slots :
        see `drivers.sequencer.Sequencer`.
    max_unconfigured_frames : int
        Bound of the hold for frames before the first configuration (4096 frames:
        2.9 s of 4 channels at 10 kHz on CAN FD, several 1 s heartbeats).
    """

    def __init__(self, adc_id: int = 0, config: AdcConfig | None = None, *,
                 reorder_window_frames: int = 8, hold_s: float = 0.05,
                 max_gap_slots: int = 20000, max_unconfigured_frames: int = 4096) -> None:
        self.adc_id = _check_adc_id(adc_id)
        if config is not None and config.adc_id != self.adc_id:
            raise ValueError(f"config.adc_id {config.adc_id} != decoder adc_id {adc_id}")
        self.config = config
        self.last_config_frame: AdcConfig | None = None
        self.counters = DriverCounters()
        self._seq = {fd: Sequencer(32 if fd else 16, self.counters, reorder_window_frames=reorder_window_frames,
                                   hold_s=hold_s, max_gap_slots=max_gap_slots) for fd in (False, True)}
        # (is_fd, payload, receive time) of sample frames seen before any configuration
        self._unconfigured: deque[tuple[bool, bytes, float]] = deque(maxlen=int(max_unconfigured_frames))

    def _meta(self) -> dict:
        c = self.config
        assert c is not None  # samples are decoded only once configured
        return dict(scale_mps2_per_count=c.scale_mps2_per_count, sample_rate_hz=c.sample_rate_hz,
                    adc_id=self.adc_id)

    def _flush_all(self) -> list[SampleBlock]:
        if self.config is None:
            return []
        out: list[SampleBlock] = []
        for s in self._seq.values():
            out += s.flush(self.config.n_channels, self._meta())
        return out

    def _set_config(self, cfg: AdcConfig) -> list[SampleBlock]:
        self.last_config_frame = cfg
        old = self.config
        if cfg.same_format(old):
            return []
        out = self._flush_all()
        if old is not None:
            self.counters.config_changes += 1
        self.config = cfg
        if self._unconfigured:
            out += self._decode_held()
        return out

    def _decode_held(self) -> list[SampleBlock]:
        """Decode the frames held before the first configuration (they move from
        `frames_unconfigured` to whatever the sequencer makes of them)."""
        held = list(self._unconfigured)
        self._unconfigured.clear()
        self.counters.frames_unconfigured -= len(held)
        is_fd = np.array([h[0] for h in held], bool)
        return self._samples(~is_fd, is_fd, [h[1] for h in held], np.array([h[2] for h in held], np.float64))

    def decode_messages(self, msgs: Sequence, rx_s: Sequence[float] | np.ndarray | None = None
                        ) -> list[SampleBlock]:
        """Decode a batch of `can.Message`s (arrival order).

        `rx_s`: receive monotonic times (s), one per message; default each
        message's `timestamp`. Error frames count as bus errors (not frames).
        """
        if rx_s is None:
            rx_s = [m.timestamp for m in msgs]
        if any(m.is_error_frame for m in msgs):
            keep = [i for i, m in enumerate(msgs) if not m.is_error_frame]
            self.counters.bus_errors += len(msgs) - len(keep)
            msgs = [msgs[i] for i in keep]
            rx_s = [rx_s[i] for i in keep]
        ids = [-1 if (m.is_extended_id or m.is_remote_frame) else m.arbitration_id for m in msgs]
        return self.decode_frames(np.asarray(ids, np.int64), [m.data for m in msgs],
                                  np.asarray(rx_s, np.float64))

    def decode_frames(self, ids: np.ndarray, datas: Sequence[bytes], rx_s: np.ndarray
                      ) -> list[SampleBlock]:
        """Decode frames given as arrays: 11-bit ids (-1 for extended/remote),
        payloads, receive times. Never raises on what the bus sent."""
        c = self.counters
        n = len(datas)
        c.frames_in += n
        if n == 0:
            return []
        ids = np.asarray(ids, np.int64)
        rx_s = np.asarray(rx_s, np.float64)
        lens = np.array([len(d) for d in datas], np.int64)
        is_cl = ids == SAMPLE_ID_CLASSIC + self.adc_id
        is_fd = ids == SAMPLE_ID_FD + self.adc_id
        is_cfg = ids == CONFIG_ID + self.adc_id
        unknown = ~(is_cl | is_fd | is_cfg)
        c.unknown_id += int(np.count_nonzero(unknown))
        bad_len = (is_cl & (lens != CLASSIC_LEN)) | (is_fd & (lens != FD_LEN)) | (is_cfg & (lens != CONFIG_LEN))
        c.bad_length += int(np.count_nonzero(bad_len))
        is_cl &= ~bad_len
        is_fd &= ~bad_len
        is_cfg &= ~bad_len
        out: list[SampleBlock] = []
        cfg_idx = np.flatnonzero(is_cfg)
        if cfg_idx.size == 0:
            out += self._samples(is_cl, is_fd, datas, rx_s)
            return out
        # Configuration frames split the batch: samples before one use the old config.
        start = 0
        for ci in cfg_idx.tolist():
            sl = np.zeros(n, bool)
            sl[start:ci] = True
            out += self._samples(is_cl & sl, is_fd & sl, datas, rx_s)
            try:
                cfg = decode_config_payload(datas[ci], float(rx_s[ci]))
            except ValueError:
                c.bad_config += 1
            else:
                if cfg.adc_id != self.adc_id:
                    c.bad_config += 1
                else:
                    c.config_frames += 1
                    out += self._set_config(cfg)
            start = ci + 1
        sl = np.zeros(n, bool)
        sl[start:] = True
        out += self._samples(is_cl & sl, is_fd & sl, datas, rx_s)
        return out

    def _samples(self, is_cl, is_fd, datas, rx_s) -> list[SampleBlock]:
        out: list[SampleBlock] = []
        for fd, mask, dt, nv_total in ((False, is_cl, _CLASSIC_DT, CLASSIC_VALUES),
                                       (True, is_fd, _FD_DT, FD_VALUES)):
            idx = np.flatnonzero(mask)
            if idx.size == 0:
                continue
            if self.config is None:
                self.counters.frames_unconfigured += int(idx.size)
                self._unconfigured.extend((fd, bytes(datas[i]), float(rx_s[i])) for i in idx.tolist())
                continue
            nch = self.config.n_channels
            k = nv_total // nch
            if k < 1:
                # the announced channel count does not fit this layout
                self.counters.bad_length += int(idx.size)
                continue
            rec = np.frombuffer(b"".join([datas[i] for i in idx.tolist()]), dt)
            vals = rec["v"][:, :k * nch].reshape(idx.size, k, nch)
            out += self._seq[fd].push(rec["counter"].astype(np.int64), np.full(idx.size, k, np.int64),
                                      vals, rx_s[idx], nch, self._meta())
        return out

    def poll(self, now_s: float) -> list[SampleBlock]:
        """Release frames held for reordering longer than `hold_s`."""
        if self.config is None:
            return []
        out: list[SampleBlock] = []
        for s in self._seq.values():
            out += s.poll(now_s, self.config.n_channels, self._meta())
        return out

    def flush(self) -> list[SampleBlock]:
        """Emit everything held (end of stream)."""
        return self._flush_all()


def concat_blocks(blocks: Iterable[SampleBlock]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Counters, samples and valid mask of `blocks` laid end to end (for tools/tests)."""
    blocks = list(blocks)
    if not blocks:
        return np.empty(0, np.int64), np.empty((0, 0), np.int16), np.empty(0, bool)
    return (np.concatenate([b.counters for b in blocks]),
            np.concatenate([b.samples for b in blocks]),
            np.concatenate([b.valid for b in blocks]))


__all__ = ["SAMPLE_ID_CLASSIC", "SAMPLE_ID_FD", "CONFIG_ID", "AdcEncoder", "AdcDecoder",
           "encode_config_payload", "decode_config_payload", "slots_per_frame", "concat_blocks"]
