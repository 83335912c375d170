"""Raw MCAP recordings, format versions 1 and 2: the one writer and the one reader.

The simulator (`roughlog sim`), the daemon (`roughlog run`) and the replay
(`roughlog replay`) all go through this module, so a simulated run and a run
recorded on the tram are the same kind of file. The format is documented in
docs/formats/raw-mcap.md; the constants below are its source of truth.

Channels (all little-endian, times in integer nanoseconds):

    /roughlog/metadata   JSON   roughlog.RunMetadata   first message of every file
    /roughlog/accel      binary roughlog.AccelBlock    int16 ADC counts + counter
                         (or protobuf roughlog.AccelBlock: format version 2 with
                         accel_encoding "protobuf", edge.formats.accel_proto)
    /roughlog/gps/fix    JSON   foxglove.LocationFix   so Foxglove draws the route
    /roughlog/gps/nmea   JSON   roughlog.NmeaSentence  every line as received
    /roughlog/summary    JSON   roughlog.SectionSummary  the shared summary record
    /roughlog/status     JSON   roughlog.Status        free-form daemon status

Every message's MCAP ``log_time`` is the host's UTC (CLOCK_REALTIME) at
reception in ns; ``publish_time`` is the same unless the producer knows better
(for GPS fixes it is the receiver's own UTC of the fix). Host monotonic receive
times (CLOCK_MONOTONIC ns), which the timeline needs because UTC can jump, are
carried inside the accel block header and the NMEA message.

Power cuts: the writer keeps chunks small (`chunk_size_bytes`), closes the
current chunk every `flush_interval_s` and fsyncs every `fsync_interval_s`, so a
cut loses at most the last interval. The reader streams the file with
`mcap.reader.NonSeekingReader` and stops cleanly at a torn end, reporting it.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
import time
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Callable, Iterator, Mapping, Sequence

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from edge.errors import RoughlogError
from edge.formats import accel_proto

FORMAT_NAME = "roughlog-raw"
FORMAT_VERSION = 1
# version 2 is version 1 with the metadata's `accel_encoding` ("binary" or "protobuf");
# a binary file is still written as version 1, byte for byte what it was
FORMAT_VERSIONS_READ = (1, 2)
ACCEL_ENCODINGS = ("binary", "protobuf")
PROFILE = ""  # no ROS profile: our own channels plus a Foxglove well-known schema
LIBRARY = f"roughlog edge.rawlog format {FORMAT_VERSION}"

TOPIC_METADATA = "/roughlog/metadata"
TOPIC_ACCEL = "/roughlog/accel"
TOPIC_FIX = "/roughlog/gps/fix"
TOPIC_NMEA = "/roughlog/gps/nmea"
TOPIC_SUMMARY = "/roughlog/summary"
TOPIC_STATUS = "/roughlog/status"

ACCEL_ENCODING = "roughlog.accel_block.v1"
ACCEL_SCHEMA_NAME = "roughlog.AccelBlock"
ACCEL_SCHEMA_ENCODING = "roughlog-binary"  # schema data is a text description of the layout

# Accel block header: u16 header_bytes, u16 n_channels, u32 n_samples,
# u64 first_counter, i64 receive_monotonic_ns, f64 sample_rate_hz, then
# n_channels f32 scale (m/s^2 per count); then n_samples*n_channels int16,
# sample-major (interleaved: s0c0 s0c1 ... s1c0 ...).
_ACCEL_FIXED = struct.Struct("<HHIQqd")
ACCEL_HEADER_FIXED_BYTES = _ACCEL_FIXED.size  # 32

ACCEL_SCHEMA_TEXT = (
    "roughlog.AccelBlock v1, little-endian. Header: u16 header_bytes (= 32 + 4*n_channels; "
    "readers skip to this offset), u16 n_channels, u32 n_samples, u64 first_counter (ADC "
    "sample counter of the first sample, unwrapped), i64 receive_monotonic_ns (host "
    "CLOCK_MONOTONIC when the block's last sample was received), f64 sample_rate_hz "
    "(nominal), f32[n_channels] scale_mps2_per_count. Body: int16[n_samples][n_channels] "
    "ADC counts; acceleration_mps2 = count * scale. See docs/formats/raw-mcap.md."
)

LOCATION_FIX_SCHEMA: dict[str, Any] = {
    "title": "foxglove.LocationFix",
    "description": "A navigation satellite fix for any Global Navigation Satellite System",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of the message",
        },
        "frame_id": {"type": "string", "description": "Frame for the sensor."},
        "latitude": {"type": "number", "description": "Latitude in degrees"},
        "longitude": {"type": "number", "description": "Longitude in degrees"},
        "altitude": {"type": "number", "description": "Altitude in meters"},
        "position_covariance": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 9,
            "maxItems": 9,
            "description": "Position covariance (m^2), ENU, row-major",
        },
        "position_covariance_type": {
            "title": "foxglove.PositionCovarianceType",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0},
                {"title": "APPROXIMATED", "const": 1},
                {"title": "DIAGONAL_KNOWN", "const": 2},
                {"title": "KNOWN", "const": 3},
            ],
        },
    },
}

NMEA_SCHEMA: dict[str, Any] = {
    "title": "roughlog.NmeaSentence",
    "description": "One line of NMEA 0183 text exactly as the receiver sent it (without CR LF)",
    "type": "object",
    "properties": {
        "text": {"type": "string"},
        "receive_monotonic_ns": {"type": "integer", "description": "host CLOCK_MONOTONIC at reception"},
        "source": {"type": "string", "description": "port or device the line came from"},
    },
    "required": ["text", "receive_monotonic_ns"],
}

METADATA_SCHEMA: dict[str, Any] = {
    "title": "roughlog.RunMetadata",
    "description": "What a raw recording is: vehicle, sensor, rate, scaling, format version",
    "type": "object",
    "properties": {
        "format": {"const": FORMAT_NAME},
        "format_version": {"type": "integer"},
        "vehicle_id": {"type": ["string", "null"]},
        "sensor_id": {"type": ["string", "null"]},
        "run_id": {"type": ["string", "null"]},
        "source": {"type": "string"},
        "sample_rate_hz": {"type": "number"},
        "n_channels": {"type": "integer"},
        "scale_mps2_per_count": {"type": "array", "items": {"type": "number"}},
        "adc_bits": {"type": "integer"},
        "adc_range_mps2": {"type": "number"},
        "channels": {"type": "array", "items": {"type": "object"}},
        "start_utc": {"type": ["string", "null"]},
        "file_index": {"type": "integer"},
        "extra": {"type": "object"},
        "accel_encoding": {"enum": ["binary", "protobuf"], "description": "format version 2: /roughlog/accel's encoding"},
    },
    "required": ["format", "format_version", "sample_rate_hz", "n_channels", "scale_mps2_per_count"],
}

SUMMARY_SCHEMA_FALLBACK: dict[str, Any] = {
    "title": "roughlog.SectionSummary",
    "description": "One section summary record, schema_version 1 (docs/summary.schema.json)",
    "type": "object",
}

STATUS_SCHEMA: dict[str, Any] = {
    "title": "roughlog.Status",
    "description": "Daemon status snapshot (free-form object, see docs/operations.md)",
    "type": "object",
}


class RawFormatError(RoughlogError, ValueError):
    """A raw recording, or a value written to one, is malformed; the message says what."""


def _json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _json_safe(obj: Any) -> Any:
    """Replace non-finite floats by None so the JSON stays standard (no NaN tokens)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    return obj


@dataclass(frozen=True)
class ChannelInfo:
    """One accelerometer channel: where it is mounted."""

    channel: int
    axle_box: str | None = None
    rail: str | None = None  # "left" | "right" | None
    name: str | None = None


@dataclass(frozen=True)
class RunMetadata:
    """The metadata record written first in every raw file.

    Attributes:
        sample_rate_hz: nominal ADC sample rate [Hz].
        scale_mps2_per_count: per channel, acceleration [m/s^2] = count * scale.
        adc_bits, adc_range_mps2: ADC resolution and full-scale (± range) [m/s^2].
        source: "sim", "daemon", "hil", ...
        file_index: position of this file in a rotated series (0 first).
        extra: free-form JSON object (e.g. the scenario for simulated runs).
        accel_encoding: "binary" (format version 1, the default) or "protobuf" (format
            version 2: /roughlog/accel decodes with any MCAP protobuf decoder).
    """

    sample_rate_hz: float
    scale_mps2_per_count: tuple[float, ...]
    vehicle_id: str | None = None
    sensor_id: str | None = None
    run_id: str | None = None
    source: str = "daemon"
    adc_bits: int = 16
    adc_range_mps2: float | None = None
    channels: tuple[ChannelInfo, ...] = ()
    start_utc: str | None = None
    file_index: int = 0
    extra: Mapping[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    accel_encoding: str = "binary"

    def __post_init__(self) -> None:
        if self.accel_encoding not in ACCEL_ENCODINGS:
            raise RawFormatError(f"metadata accel_encoding must be one of {ACCEL_ENCODINGS}, "
                                 f"got {self.accel_encoding!r}")
        if self.accel_encoding != "binary" and self.format_version < 2:
            object.__setattr__(self, "format_version", 2)  # what says so to an old reader
        if not (np.isfinite(self.sample_rate_hz) and self.sample_rate_hz > 0):
            raise RawFormatError(f"metadata sample_rate_hz must be > 0, got {self.sample_rate_hz!r}")
        if len(self.scale_mps2_per_count) == 0:
            raise RawFormatError("metadata scale_mps2_per_count must list one scale per channel")
        for s in self.scale_mps2_per_count:
            if not (np.isfinite(s) and s > 0):
                raise RawFormatError(f"metadata scale_mps2_per_count must be > 0, got {s!r}")
        if self.channels and len(self.channels) != len(self.scale_mps2_per_count):
            raise RawFormatError(
                f"metadata lists {len(self.channels)} channels but {len(self.scale_mps2_per_count)} scales"
            )

    @property
    def n_channels(self) -> int:
        return len(self.scale_mps2_per_count)

    def channel_info(self, index: int) -> ChannelInfo:
        for c in self.channels:
            if c.channel == index:
                return c
        return ChannelInfo(channel=index)

    def to_json(self) -> dict[str, Any]:
        return _json_safe(
            {
                "format": FORMAT_NAME,
                "format_version": self.format_version,
                "vehicle_id": self.vehicle_id,
                "sensor_id": self.sensor_id,
                "run_id": self.run_id,
                "source": self.source,
                "sample_rate_hz": float(self.sample_rate_hz),
                "n_channels": self.n_channels,
                "scale_mps2_per_count": [float(s) for s in self.scale_mps2_per_count],
                "adc_bits": int(self.adc_bits),
                "adc_range_mps2": None if self.adc_range_mps2 is None else float(self.adc_range_mps2),
                "channels": [
                    {"channel": c.channel, "axle_box": c.axle_box, "rail": c.rail, "name": c.name}
                    for c in self.channels
                ],
                "start_utc": self.start_utc,
                "file_index": int(self.file_index),
                "extra": dict(self.extra),
                # version 1 has no such key: a binary file's metadata stays what it was
                **({"accel_encoding": self.accel_encoding} if self.format_version >= 2 else {}),
            }
        )

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> "RunMetadata":
        if obj.get("format") != FORMAT_NAME:
            raise RawFormatError(f"metadata format is {obj.get('format')!r}, expected {FORMAT_NAME!r}")
        version = obj.get("format_version")
        if version not in FORMAT_VERSIONS_READ:
            raise RawFormatError(f"raw format_version {version!r} is not supported (this reader: "
                                 f"{', '.join(map(str, FORMAT_VERSIONS_READ))})")
        encoding = obj.get("accel_encoding", "binary") if version >= 2 else "binary"
        if encoding not in ACCEL_ENCODINGS:
            raise RawFormatError(f"metadata accel_encoding {encoding!r} is not known (this reader: {ACCEL_ENCODINGS})")
        try:
            channels = tuple(
                ChannelInfo(int(c["channel"]), c.get("axle_box"), c.get("rail"), c.get("name"))
                for c in obj.get("channels") or ()
            )
            return cls(
                sample_rate_hz=float(obj["sample_rate_hz"]),
                scale_mps2_per_count=tuple(float(s) for s in obj["scale_mps2_per_count"]),
                vehicle_id=obj.get("vehicle_id"),
                sensor_id=obj.get("sensor_id"),
                run_id=obj.get("run_id"),
                source=str(obj.get("source", "daemon")),
                adc_bits=int(obj.get("adc_bits", 16)),
                adc_range_mps2=obj.get("adc_range_mps2"),
                channels=channels,
                start_utc=obj.get("start_utc"),
                file_index=int(obj.get("file_index", 0)),
                extra=dict(obj.get("extra") or {}),
                format_version=int(version),
                accel_encoding=str(encoding),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, RawFormatError):
                raise
            raise RawFormatError(f"malformed metadata record: {exc!r}") from exc


@dataclass(frozen=True)
class AccelBlock:
    """A block of ADC samples as stored on /roughlog/accel.

    Attributes:
        first_counter: the ADC's sample counter of row 0 (unwrapped, 64-bit);
            row i has counter first_counter + i. A jump between blocks = lost samples.
        counts: (n_samples, n_channels) int16 ADC counts.
        scale_mps2_per_count: (n_channels,) acceleration [m/s^2] = counts * scale.
        sample_rate_hz: nominal rate [Hz].
        receive_monotonic_ns: host CLOCK_MONOTONIC when the last sample arrived.
        log_time_ns: host UTC at reception (the MCAP log_time).
    """

    first_counter: int
    counts: np.ndarray
    scale_mps2_per_count: np.ndarray
    sample_rate_hz: float
    receive_monotonic_ns: int
    log_time_ns: int

    @property
    def n_samples(self) -> int:
        return int(self.counts.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.counts.shape[1])

    def acceleration_mps2(self) -> np.ndarray:
        """(n_samples, n_channels) float64 acceleration [m/s^2]."""
        return self.counts.astype(np.float64) * self.scale_mps2_per_count[None, :]

    def to_sample_block(self, adc_id: int = 0):
        """This block as a `drivers.types.SampleBlock` (every row valid), as a driver would yield it.

        Raises RawFormatError if the channels have different scales (SampleBlock has one).
        """
        from drivers.types import SampleBlock  # the drivers' type; imported here to keep this module light

        scale = self.scale_mps2_per_count
        # np.allclose(scale, scale[0], rtol=1e-6, atol=0) on a few floats, without its
        # per-call overhead (about 10 % of a replay: docs/performance.md)
        s0 = float(scale[0])
        if not all(abs(x - s0) <= 1e-6 * abs(s0) for x in scale.tolist()):
            raise RawFormatError(f"channels have different scales {scale.tolist()}: no single SampleBlock scale")
        return SampleBlock(
            first_counter=self.first_counter,
            samples=self.counts,
            valid=np.ones(self.n_samples, dtype=bool),
            receive_monotonic_s=self.receive_monotonic_ns * 1e-9,
            scale_mps2_per_count=float(scale[0]),
            sample_rate_hz=self.sample_rate_hz,
            adc_id=adc_id,
        )


@dataclass(frozen=True)
class NmeaMessage:
    """One NMEA line as received."""

    text: str
    receive_monotonic_ns: int
    log_time_ns: int
    source: str | None = None


@dataclass(frozen=True)
class FixMessage:
    """A foxglove.LocationFix as stored (fix_time_ns = the receiver's UTC of the fix)."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    fix_time_ns: int
    log_time_ns: int
    horizontal_variance_m2: float | None = None


@dataclass(frozen=True)
class JsonMessage:
    """A summary record (/roughlog/summary) or status (/roughlog/status)."""

    topic: str
    record: dict
    log_time_ns: int


def encode_accel_block(
    first_counter: int,
    counts: np.ndarray,
    scale_mps2_per_count: Sequence[float],
    sample_rate_hz: float,
    receive_monotonic_ns: int,
    encoding: str = "binary",
) -> bytes:
    """Encode one accel block: "binary" (layout in ACCEL_SCHEMA_TEXT) or "protobuf"
    (edge.formats.accel_proto). Raises RawFormatError on bad input."""
    counts = np.asarray(counts)
    if counts.ndim == 1:
        counts = counts[:, None]
    if counts.ndim != 2 or counts.shape[1] < 1 or counts.shape[1] > 0xFFFF:
        raise RawFormatError(f"accel counts must be (n_samples, n_channels), got shape {counts.shape}")
    if counts.dtype != np.int16:
        if not np.issubdtype(counts.dtype, np.integer):
            raise RawFormatError(f"accel counts must be integer ADC counts, got dtype {counts.dtype}")
        if counts.size and (counts.min() < -32768 or counts.max() > 32767):
            raise RawFormatError("accel counts outside the int16 range")
    n, c = counts.shape
    scale = np.asarray(scale_mps2_per_count, dtype=np.float32).reshape(-1)
    if scale.shape != (c,):
        raise RawFormatError(f"{scale.size} scales for {c} channels")
    if first_counter < 0 or first_counter >= 2**64:
        raise RawFormatError(f"first_counter {first_counter} outside 0..2^64-1")
    if encoding == "protobuf":
        return accel_proto.encode(first_counter, counts, scale, sample_rate_hz, receive_monotonic_ns)
    if encoding != "binary":
        raise RawFormatError(f"accel encoding must be one of {ACCEL_ENCODINGS}, got {encoding!r}")
    header = _ACCEL_FIXED.pack(
        ACCEL_HEADER_FIXED_BYTES + 4 * c, c, n, int(first_counter), int(receive_monotonic_ns), float(sample_rate_hz)
    )
    return header + scale.astype("<f4").tobytes() + np.ascontiguousarray(counts, dtype="<i2").tobytes()


def decode_accel_block(data: bytes, log_time_ns: int = 0, encoding: str = "binary") -> AccelBlock:
    """Decode one accel block ("binary" or "protobuf"); RawFormatError if it does not add up."""
    if encoding == "protobuf":
        try:
            first, counts, scale, rate, mono = accel_proto.decode(data)
        except ValueError as exc:
            raise RawFormatError(str(exc)) from exc
        return AccelBlock(first, counts, scale, rate, mono, int(log_time_ns))
    if len(data) < ACCEL_HEADER_FIXED_BYTES:
        raise RawFormatError(f"accel block of {len(data)} bytes is shorter than its header")
    header_bytes, c, n, first, mono, rate = _ACCEL_FIXED.unpack_from(data, 0)
    if c < 1 or header_bytes < ACCEL_HEADER_FIXED_BYTES + 4 * c:
        raise RawFormatError(f"accel block header_bytes {header_bytes} too small for {c} channels")
    if len(data) != header_bytes + 2 * n * c:
        raise RawFormatError(
            f"accel block is {len(data)} bytes, header says {header_bytes} + {n}x{c} int16 = {header_bytes + 2 * n * c}"
        )
    scale = np.frombuffer(data, dtype="<f4", count=c, offset=ACCEL_HEADER_FIXED_BYTES).astype(np.float64)
    counts = np.frombuffer(data, dtype="<i2", count=n * c, offset=header_bytes).reshape(n, c).astype(np.int16)
    return AccelBlock(int(first), counts, scale, float(rate), int(mono), int(log_time_ns))


class RawWriter:
    """Write a raw MCAP file: format version 1, or 2 when metadata.accel_encoding is
    "protobuf" (the accel blocks then decode with any MCAP protobuf decoder).

    Parameters:
        path_or_stream: file path (opened "wb") or a binary stream we do not own.
        metadata: RunMetadata; written as the first message and as an MCAP
            Metadata record "roughlog", and flushed at once so that even a file
            torn a second later says what it is.
        chunk_size_bytes: uncompressed chunk size at which a chunk is closed.
        flush_interval_s: close the current chunk (write it out) at least this often
            (host monotonic time), None = only by size.
        fsync_interval_s: os.fsync the file at least this often, None = never
            (a file path is required for fsync).
        clock: monotonic clock [s] used for the intervals (injectable for tests).
        compression: "zstd" (default), "lz4" or "none".
        start_time_ns: log time [UTC ns] of the metadata message; None = the host's now
            (a simulated run gives its own start, so every timestamp is on one clock).
    """

    def __init__(
        self,
        path_or_stream: str | os.PathLike | BinaryIO,
        metadata: RunMetadata,
        *,
        chunk_size_bytes: int = 64 * 1024,
        flush_interval_s: float | None = 1.0,
        fsync_interval_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        compression: str = "zstd",
        summary_schema: Mapping[str, Any] | None = None,
        start_time_ns: int | None = None,
    ) -> None:
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise RawFormatError(f"compression must be one of {sorted(comp)}, got {compression!r}")
        if chunk_size_bytes < 1024:
            raise RawFormatError(f"chunk_size_bytes must be >= 1024, got {chunk_size_bytes}")
        if isinstance(path_or_stream, (str, os.PathLike)):
            self._file: BinaryIO = open(path_or_stream, "wb")
            self._owns = True
        else:
            self._file = path_or_stream
            self._owns = False
        self.metadata = metadata
        self._clock = clock
        self._flush_interval_s = flush_interval_s
        self._fsync_interval_s = fsync_interval_s
        self._last_flush = clock()
        self._last_fsync = self._last_flush
        self._dirty = False
        self._closed = False
        self._seq: dict[int, int] = {}
        self._n_channels = metadata.n_channels
        self.messages_written = 0
        self._w = Writer(self._file, chunk_size=chunk_size_bytes, compression=comp[compression])
        self._w.start(profile=PROFILE, library=LIBRARY)
        js = "jsonschema"
        self._ch_meta = self._channel(TOPIC_METADATA, "roughlog.RunMetadata", js, _json_bytes(METADATA_SCHEMA), "json")
        self._proto = metadata.accel_encoding == "protobuf"
        if self._proto:
            self._ch_accel = self._channel(TOPIC_ACCEL, accel_proto.SCHEMA_NAME, accel_proto.SCHEMA_ENCODING,
                                           accel_proto.schema_data(), accel_proto.MESSAGE_ENCODING)
        else:
            self._ch_accel = self._channel(
                TOPIC_ACCEL, ACCEL_SCHEMA_NAME, ACCEL_SCHEMA_ENCODING, ACCEL_SCHEMA_TEXT.encode(), ACCEL_ENCODING
            )
        self._ch_fix = self._channel(TOPIC_FIX, "foxglove.LocationFix", js, _json_bytes(LOCATION_FIX_SCHEMA), "json")
        self._ch_nmea = self._channel(TOPIC_NMEA, "roughlog.NmeaSentence", js, _json_bytes(NMEA_SCHEMA), "json")
        self._ch_summary = self._channel(
            TOPIC_SUMMARY, "roughlog.SectionSummary", js, _json_bytes(summary_schema or SUMMARY_SCHEMA_FALLBACK), "json"
        )
        self._ch_status = self._channel(TOPIC_STATUS, "roughlog.Status", js, _json_bytes(STATUS_SCHEMA), "json")
        # the metadata's log time: the host's now, or (a simulated run) the same clock its data use
        now_ns = time.time_ns() if start_time_ns is None else int(start_time_ns)
        self._add(self._ch_meta, _json_bytes(metadata.to_json()), now_ns, now_ns)
        self._w.add_metadata("roughlog", {"format": FORMAT_NAME, "format_version": str(metadata.format_version),
                                          "metadata_json": json.dumps(metadata.to_json())})
        self.flush(fsync=fsync_interval_s is not None)

    def _channel(self, topic: str, schema_name: str, schema_enc: str, schema: bytes, msg_enc: str) -> int:
        sid = self._w.register_schema(name=schema_name, encoding=schema_enc, data=schema)
        return self._w.register_channel(topic=topic, message_encoding=msg_enc, schema_id=sid)

    def _add(self, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        if self._closed:
            raise RawFormatError("write to a closed RawWriter")
        seq = self._seq.get(channel_id, 0)
        self._seq[channel_id] = seq + 1
        self._w.add_message(channel_id=channel_id, log_time=int(log_time_ns), data=data,
                            publish_time=int(publish_time_ns), sequence=seq & 0xFFFFFFFF)
        self.messages_written += 1
        self._dirty = True
        self._maybe_sync()

    def _maybe_sync(self) -> None:
        now = self._clock()
        if self._flush_interval_s is not None and now - self._last_flush >= self._flush_interval_s:
            self.flush(fsync=False)
        if self._fsync_interval_s is not None and now - self._last_fsync >= self._fsync_interval_s:
            self.flush(fsync=True)

    def flush(self, fsync: bool = False) -> None:
        """Close the chunk in progress and write it out; with fsync=True also fsync the file."""
        self._w.flush()
        self._last_flush = self._clock()
        if fsync:
            try:
                fd = self._file.fileno()
            except (AttributeError, io.UnsupportedOperation, OSError):
                fd = None  # a stream without a file descriptor (BytesIO) cannot be fsynced
            if fd is not None:
                os.fsync(fd)  # EIO/ENOSPC here is the caller's to handle (edge.storage), never hidden
            self._last_fsync = self._last_flush
        self._dirty = False

    @property
    def bytes_written(self) -> int:
        """Bytes in the file so far (flushed chunks only: the open chunk is buffered)."""
        return self._file.tell()

    def write_accel(
        self,
        first_counter: int,
        counts: np.ndarray,
        receive_monotonic_ns: int,
        log_time_ns: int,
        scale_mps2_per_count: Sequence[float] | None = None,
        sample_rate_hz: float | None = None,
    ) -> None:
        """Append one block of (n_samples, n_channels) int16 counts (scale/rate default to the metadata)."""
        counts = np.asarray(counts)
        if counts.ndim == 1:
            counts = counts[:, None]
        if counts.ndim != 2 or counts.shape[1] != self._n_channels:
            raise RawFormatError(f"accel block has shape {counts.shape}, metadata says {self._n_channels} channels")
        data = encode_accel_block(
            first_counter,
            counts,
            self.metadata.scale_mps2_per_count if scale_mps2_per_count is None else scale_mps2_per_count,
            self.metadata.sample_rate_hz if sample_rate_hz is None else sample_rate_hz,
            receive_monotonic_ns,
            encoding=self.metadata.accel_encoding,
        )
        self._add(self._ch_accel, data, log_time_ns, log_time_ns)

    def write_item(self, item: Any) -> None:
        """Append an item as RawReader yields it (a repeated RunMetadata is skipped: the
        file's own is already its header). Copies a recording message for message."""
        if isinstance(item, AccelBlock):
            self.write_accel(item.first_counter, item.counts, item.receive_monotonic_ns, item.log_time_ns,
                             scale_mps2_per_count=item.scale_mps2_per_count.tolist(),
                             sample_rate_hz=item.sample_rate_hz)
        elif isinstance(item, NmeaMessage):
            self.write_nmea(item.text, item.receive_monotonic_ns, item.log_time_ns, source=item.source)
        elif isinstance(item, FixMessage):
            self.write_fix(item.latitude_deg, item.longitude_deg, item.fix_time_ns, item.log_time_ns,
                           altitude_m=item.altitude_m, horizontal_variance_m2=item.horizontal_variance_m2)
        elif isinstance(item, JsonMessage):
            if item.topic == TOPIC_SUMMARY:
                self.write_summary(item.record, item.log_time_ns)
            else:
                self.write_status(item.record, item.log_time_ns)

    def write_sample_block(self, block: Any, log_time_ns: int) -> int:
        """Append a `drivers.types.SampleBlock`: each run of valid rows becomes one accel block.

        Lost rows (valid False) are not stored: the jump in first_counter between
        blocks records them. The block's receive time is given to every run (the
        driver knows only when the last row arrived). Returns the blocks written.
        """
        valid = np.asarray(block.valid, dtype=bool)
        samples = np.asarray(block.samples)
        mono_ns = int(round(float(block.receive_monotonic_s) * 1e9)) if np.isfinite(block.receive_monotonic_s) else 0
        scale = [float(block.scale_mps2_per_count)] * samples.shape[1]
        if valid.all():
            runs = [(0, valid.size)]
        else:
            edges = np.flatnonzero(np.diff(np.concatenate(([0], valid.view(np.int8), [0]))))
            runs = list(zip(edges[0::2].tolist(), edges[1::2].tolist()))
        for start, stop in runs:
            self.write_accel(block.first_counter + start, samples[start:stop], mono_ns, log_time_ns,
                             scale_mps2_per_count=scale, sample_rate_hz=block.sample_rate_hz)
        return len(runs)

    def write_nmea(self, text: str, receive_monotonic_ns: int, log_time_ns: int, source: str | None = None) -> None:
        """Append one NMEA line as received (CR/LF stripped; any other bytes kept as text)."""
        msg: dict[str, Any] = {"text": text.rstrip("\r\n"), "receive_monotonic_ns": int(receive_monotonic_ns)}
        if source is not None:
            msg["source"] = source
        self._add(self._ch_nmea, _json_bytes(msg), log_time_ns, log_time_ns)

    def write_fix(
        self,
        latitude_deg: float,
        longitude_deg: float,
        fix_time_ns: int,
        log_time_ns: int,
        altitude_m: float = 0.0,
        horizontal_variance_m2: float | None = None,
        frame_id: str = "gps",
    ) -> None:
        """Append a foxglove.LocationFix (timestamp = the receiver's UTC of the fix)."""
        if not (np.isfinite(latitude_deg) and np.isfinite(longitude_deg)):
            raise RawFormatError(f"fix position must be finite, got {latitude_deg!r}, {longitude_deg!r}")
        sec, nsec = divmod(int(fix_time_ns), 1_000_000_000)
        cov = [0.0] * 9
        cov_type = 0
        if horizontal_variance_m2 is not None and np.isfinite(horizontal_variance_m2):
            cov[0] = cov[4] = float(horizontal_variance_m2)
            cov[8] = 4.0 * float(horizontal_variance_m2)  # vertical is typically ~2x worse in sigma
            cov_type = 1
        msg = {
            "timestamp": {"sec": sec, "nsec": nsec},
            "frame_id": frame_id,
            "latitude": float(latitude_deg),
            "longitude": float(longitude_deg),
            "altitude": float(altitude_m) if np.isfinite(altitude_m) else 0.0,
            "position_covariance": cov,
            "position_covariance_type": cov_type,
        }
        self._add(self._ch_fix, _json_bytes(msg), log_time_ns, fix_time_ns)

    def write_summary(self, record: Mapping[str, Any], log_time_ns: int) -> None:
        """Append one section summary record (the shared schema_version 1 record)."""
        self._add(self._ch_summary, _json_bytes(_json_safe(dict(record))), log_time_ns, log_time_ns)

    def write_status(self, status: Mapping[str, Any], log_time_ns: int) -> None:
        """Append one status snapshot (any JSON object)."""
        self._add(self._ch_status, _json_bytes(_json_safe(dict(status))), log_time_ns, log_time_ns)

    def close(self) -> None:
        """Finish the file (summary, footer), fsync if configured, close it if we opened it."""
        if self._closed:
            return
        self._w.finish()
        self._closed = True
        if self._fsync_interval_s is not None:
            self._file.flush()  # ENOSPC/EIO: the file is not complete on disk; the caller must know
            try:
                fd = self._file.fileno()
            except (AttributeError, io.UnsupportedOperation, OSError):
                fd = None
            if fd is not None:
                os.fsync(fd)
        if self._owns:
            self._file.close()

    def __enter__(self) -> "RawWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# Everything a torn or damaged file can make the streaming reader raise.
_TORN_ERRORS: tuple[type[BaseException], ...] = (McapError, EOFError, struct.error, ValueError, KeyError, IndexError)
try:  # zstd/lz4 decompression errors of a chunk cut short
    import zstandard as _zstd

    _TORN_ERRORS += (_zstd.ZstdError,)
except ImportError:  # pragma: no cover - zstandard is a dependency
    pass
try:
    import lz4.frame  # noqa: F401

    _TORN_ERRORS += (RuntimeError,)
except ImportError:  # pragma: no cover
    pass


class RawReader:
    """Stream a raw MCAP v1 file in file order, complete or torn.

    Iterating yields RunMetadata (first), AccelBlock, NmeaMessage, FixMessage and
    JsonMessage objects. A file cut short by a power cut yields everything in its
    complete chunks, then iteration ends and ``torn`` is True with ``error`` set.
    Memory is bounded by one chunk.

    Parameters:
        path: the file.
        strict: raise RawFormatError for a malformed message instead of counting it
            in ``malformed`` and going on.
    """

    def __init__(self, path: str | os.PathLike, strict: bool = False) -> None:
        self.path = os.fspath(path)
        self.strict = strict
        self.metadata: RunMetadata | None = None
        self.torn = False
        self.error: str | None = None
        self.malformed = 0
        self.messages_read = 0

    def __iter__(self) -> Iterator[Any]:
        self.torn = False
        self.error = None
        self.malformed = 0
        self.messages_read = 0
        with open(self.path, "rb") as f:
            try:
                reader = NonSeekingReader(f, validate_crcs=True)
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    item = self._decode(channel.topic, message, channel.message_encoding)
                    if item is not None:
                        self.messages_read += 1
                        yield item
            except RawFormatError:
                raise
            except _TORN_ERRORS as exc:
                self.torn = True
                self.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        if self.metadata is None:
            raise RawFormatError(f"{self.path}: no {TOPIC_METADATA} record: not a roughlog raw file (or torn before it)")

    def _decode(self, topic: str, message: Any, message_encoding: str = ACCEL_ENCODING) -> Any:
        try:
            if topic == TOPIC_ACCEL:
                if message_encoding == accel_proto.MESSAGE_ENCODING:
                    return decode_accel_block(message.data, message.log_time, encoding="protobuf")
                if message_encoding != ACCEL_ENCODING:
                    raise RawFormatError(f"{TOPIC_ACCEL} message encoding {message_encoding!r} is not known "
                                         f"(this reader: {ACCEL_ENCODING!r}, {accel_proto.MESSAGE_ENCODING!r})")
                return decode_accel_block(message.data, message.log_time)
            if topic == TOPIC_METADATA:
                meta = RunMetadata.from_json(json.loads(message.data))
                if self.metadata is None:
                    self.metadata = meta
                return meta
            obj = json.loads(message.data)
            if topic == TOPIC_NMEA:
                return NmeaMessage(str(obj["text"]), int(obj["receive_monotonic_ns"]), message.log_time, obj.get("source"))
            if topic == TOPIC_FIX:
                ts = obj["timestamp"]
                var = None
                if obj.get("position_covariance_type", 0):
                    var = float(obj["position_covariance"][0])
                return FixMessage(float(obj["latitude"]), float(obj["longitude"]), float(obj.get("altitude", 0.0)),
                                  int(ts["sec"]) * 1_000_000_000 + int(ts["nsec"]), message.log_time, var)
            if topic in (TOPIC_SUMMARY, TOPIC_STATUS):
                return JsonMessage(topic, obj, message.log_time)
            return None  # a channel a later format adds: skip it
        except RawFormatError as exc:
            if self.strict or topic == TOPIC_METADATA:
                raise RawFormatError(f"{self.path}: {exc}") from exc
            self.malformed += 1
            return None
        except (ValueError, KeyError, TypeError, IndexError) as exc:
            if self.strict:
                raise RawFormatError(f"{self.path}: malformed {topic} message: {exc!r}") from exc
            self.malformed += 1
            return None


def convert(src: str | os.PathLike, dst: str | os.PathLike, accel_encoding: str, compression: str = "zstd") -> int:
    """Copy the recording `src` to `dst` with its accel blocks in `accel_encoding`
    ("binary": format version 1; "protobuf": version 2). Every message is kept, with its
    times; a torn `src` gives what its complete chunks hold and raises RawFormatError
    after writing it (so that nothing is lost silently). Returns the messages written."""
    if accel_encoding not in ACCEL_ENCODINGS:
        raise RawFormatError(f"accel encoding must be one of {ACCEL_ENCODINGS}, got {accel_encoding!r}")
    reader = RawReader(src)
    items = iter(reader)
    meta = next(items)
    out = dataclasses.replace(meta, accel_encoding=accel_encoding,
                              format_version=2 if accel_encoding != "binary" else FORMAT_VERSION)
    first = next(items, None)
    # the metadata's log time: the first message's, so that every time stays on the source's clock
    start_ns = getattr(first, "log_time_ns", None)
    with RawWriter(dst, out, flush_interval_s=None, compression=compression, start_time_ns=start_ns) as w:
        if first is not None:
            w.write_item(first)
        for item in items:
            w.write_item(item)
        n = w.messages_written
    if reader.torn:
        raise RawFormatError(f"{src} is torn ({reader.error}): {dst} holds its {n} complete messages")
    return n


def read_metadata(path: str | os.PathLike) -> RunMetadata:
    """The metadata record of a raw file (reads only up to it)."""
    reader = RawReader(path)
    for item in reader:
        if isinstance(item, RunMetadata):
            return item
    raise RawFormatError(f"{path}: no metadata record")  # pragma: no cover - RawReader raises first
