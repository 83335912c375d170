"""Data types shared by every ADC driver (CAN, serial) and the timeline.

`SampleBlock` is what a decoder yields: a run of consecutive ADC sample slots,
starting at the ADC's own sample counter, with a mask of the slots whose samples
actually arrived. A lost frame is a run of ``valid == False`` slots at the right
counter values (zeros in `samples`), never a shift of the later samples.

`DriverCounters` is the tally every decoder / reader keeps of what it saw. It is
the one mutable type here (a decoder owns one and increments it); readers of it
from another thread take `snapshot()`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AdcConfig:
    """The ADC's own description of itself (its configuration/heartbeat frame).

    Attributes
    ----------
    adc_id : int
        Identifier of the ADC (0..15 on CAN, 0..255 on serial).
    sample_rate_hz : float
        Nominal sample rate per channel, Hz (the ADC's crystal; the true rate is
        measured by `edge.timeline`).
    n_channels : int
        Channels per sample slot (1..8 on CAN).
    scale_mps2_per_count : float
        Acceleration of one ADC count, m/s² per count.
    counter : int
        The ADC's sample counter when the frame was sent (the counter of the next
        sample it will send), 0 if unknown.
    receive_monotonic_s : float
        `time.monotonic()` when the frame was received, s (nan if not known).
    """

    adc_id: int
    sample_rate_hz: float
    n_channels: int
    scale_mps2_per_count: float
    counter: int = 0
    receive_monotonic_s: float = float("nan")

    def __post_init__(self) -> None:
        if not (self.sample_rate_hz > 0 and np.isfinite(self.sample_rate_hz)):
            raise ValueError(f"AdcConfig.sample_rate_hz must be > 0, got {self.sample_rate_hz!r}")
        if not (1 <= int(self.n_channels) <= 64):
            raise ValueError(f"AdcConfig.n_channels must be 1..64, got {self.n_channels!r}")
        if not (self.scale_mps2_per_count > 0 and np.isfinite(self.scale_mps2_per_count)):
            raise ValueError(
                f"AdcConfig.scale_mps2_per_count must be > 0, got {self.scale_mps2_per_count!r}")

    @property
    def full_scale_mps2(self) -> float:
        """Largest representable acceleration, m/s² (32767 counts)."""
        return 32767.0 * self.scale_mps2_per_count

    def same_format(self, other: "AdcConfig | None") -> bool:
        """Whether `other` describes samples the same way (channels, rate, scale):
        a heartbeat that does not change them does not split the sample stream."""
        return other is not None and (self.n_channels, self.sample_rate_hz, self.scale_mps2_per_count) == (
            other.n_channels, other.sample_rate_hz, other.scale_mps2_per_count)


@dataclass(frozen=True, eq=False)
class SampleBlock:
    """Consecutive ADC sample slots, as decoded from one batch of frames.

    Attributes
    ----------
    first_counter : int
        The ADC's sample counter of row 0 (unwrapped: it never wraps, it is
        extended beyond the wire's 16/32 bits by the decoder).
    samples : ndarray of int16, shape (n, C)
        Raw ADC counts, one row per sample slot, one column per channel. Rows
        where `valid` is False hold zeros.
    valid : ndarray of bool, shape (n,)
        True where the slot's samples arrived, False where they were lost.
    receive_monotonic_s : float
        `time.monotonic()` when the frame holding the LAST row was received, s.
    scale_mps2_per_count : float
        Acceleration per count, m/s² (from the ADC's configuration frame).
    sample_rate_hz : float
        The ADC's nominal sample rate, Hz.
    adc_id : int
        The ADC that sent it.

    Notes
    -----
    Arrays are made read-only so a block can be shared between threads.
    """

    first_counter: int
    samples: np.ndarray
    valid: np.ndarray
    receive_monotonic_s: float
    scale_mps2_per_count: float
    sample_rate_hz: float
    adc_id: int = 0

    def __post_init__(self) -> None:
        s = np.asarray(self.samples)
        if s.ndim == 1:
            s = s[:, None]
        if s.ndim != 2:
            raise ValueError(f"SampleBlock.samples must be (n, C), got shape {s.shape}")
        if s.dtype != np.int16:
            raise ValueError(f"SampleBlock.samples must be int16, got {s.dtype}")
        v = np.asarray(self.valid, dtype=bool)
        if v.shape != (s.shape[0],):
            raise ValueError(
                f"SampleBlock.valid must have shape ({s.shape[0]},), got {v.shape}")
        if not (self.sample_rate_hz > 0):
            raise ValueError(f"SampleBlock.sample_rate_hz must be > 0, got {self.sample_rate_hz!r}")
        if not (self.scale_mps2_per_count > 0):
            raise ValueError(
                f"SampleBlock.scale_mps2_per_count must be > 0, got {self.scale_mps2_per_count!r}")
        if int(self.first_counter) < 0:
            raise ValueError(f"SampleBlock.first_counter must be >= 0, got {self.first_counter!r}")
        # Own copies: the caller's arrays stay writeable and ours cannot change.
        s = np.array(s, dtype=np.int16, copy=True)
        v = np.array(v, copy=True)
        s.flags.writeable = False
        v.flags.writeable = False
        object.__setattr__(self, "samples", s)
        object.__setattr__(self, "valid", v)
        object.__setattr__(self, "first_counter", int(self.first_counter))

    @property
    def n_samples(self) -> int:
        return int(self.samples.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.samples.shape[1])

    @property
    def end_counter(self) -> int:
        """Counter one past the last row."""
        return self.first_counter + self.n_samples

    @property
    def counters(self) -> np.ndarray:
        """The sample counter of every row, int64, shape (n,)."""
        return np.arange(self.first_counter, self.end_counter, dtype=np.int64)

    @property
    def accel_mps2(self) -> np.ndarray:
        """Acceleration in m/s², float64 (n, C); NaN in the rows that were lost."""
        a = self.samples.astype(np.float64) * self.scale_mps2_per_count
        a[~self.valid] = np.nan
        return a

    @property
    def n_lost(self) -> int:
        return int(self.n_samples - np.count_nonzero(self.valid))

    def clipped(self, margin_counts: int = 0) -> np.ndarray:
        """Per-channel count of valid samples at the ADC's range limit, shape (C,)."""
        lim_hi = 32767 - margin_counts
        lim_lo = -32768 + margin_counts
        s = self.samples[self.valid]
        return np.count_nonzero((s >= lim_hi) | (s <= lim_lo), axis=0)


@dataclass
class DriverCounters:
    """What a decoder/reader saw, by kind. Every frame offered to a decoder is
    counted exactly once in `frames_in` and once in exactly one of
    `frames_ok`, `frames_duplicated`, `frames_late`, `unknown_id`,
    `bad_length`, `crc_errors`, `config_frames`, `bad_config`,
    `frames_unconfigured` (sample frames before the ADC's configuration is
    known), so that
    ``frames_in == sum of those`` (checked by `consistent()`).

    frames_lost / samples_lost count frames/samples that never arrived (gaps in
    the sequence), frames_reordered the frames that arrived out of order but
    inside the reorder window and were put back in place.
    """

    frames_in: int = 0
    frames_ok: int = 0
    frames_lost: int = 0
    frames_duplicated: int = 0
    frames_reordered: int = 0
    frames_late: int = 0
    unknown_id: int = 0
    bad_length: int = 0
    crc_errors: int = 0
    config_frames: int = 0
    bad_config: int = 0
    frames_unconfigured: int = 0
    config_changes: int = 0
    samples_ok: int = 0
    samples_lost: int = 0
    resyncs: int = 0
    bytes_in: int = 0
    bytes_discarded: int = 0
    bus_errors: int = 0
    bus_off: int = 0
    reopens: int = 0
    silences: int = 0     # a bus that had frames fell silent longer than expected (drivers.can_source)
    link_downs: int = 0   # the network interface behind the bus was seen down (SocketCAN)
    buffer_overflow: int = 0
    restarts: int = 0

    _DISPOSITIONS = ("frames_ok", "frames_duplicated", "frames_late", "unknown_id",
                     "bad_length", "crc_errors", "config_frames", "bad_config",
                     "frames_unconfigured")

    def consistent(self) -> bool:
        """True when every frame offered is accounted for exactly once."""
        return self.frames_in == sum(getattr(self, k) for k in self._DISPOSITIONS)

    def snapshot(self) -> "DriverCounters":
        return dataclasses.replace(self)

    def as_dict(self) -> dict[str, int]:
        return {f.name: int(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def add(self, other: "DriverCounters") -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


__all__ = ["AdcConfig", "SampleBlock", "DriverCounters"]
