"""The daemon's configuration: one TOML file, every key documented in docs/config.md.

`load_config(path)` reads the file (``/etc/roughlog/roughlog.toml`` by default) and
returns a frozen `DaemonConfig`; `config_from_mapping(mapping)` does the same for an
already-parsed table (the simulator builds its configuration that way). Every key
has a default that works, so an empty file (or no file at the default path) is a
valid configuration.

Validation collects *all* problems before refusing: `ConfigError.problems` holds
one line per problem, each naming the key, the value given and what is allowed, so
that a field engineer fixes the file in one go. Nothing is started from a
configuration that has any problem.

The derivation (`[derivation]`, `edge.derivation.DerivationConfig`), the
vehicle-track parameters (`[vehicle_track]`, `edge.params.VehicleTrack`) and the
upload (`[upload]`, `edge.upload.UploadConfig`) are owned by their modules; this
module only composes them and adds the cross-checks that need more than one table
(the ADC sample rate against the method's minimum f_s >= 2 v_max / lambda_min).
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Set
from typing import Any, Callable, overload

from edge.errors import RoughlogError

DEFAULT_CONFIG_PATH = Path("/etc/roughlog/roughlog.toml")
DEFAULT_DATA_DIR = Path("/var/lib/roughlog")
DEFAULT_SOCKET_PATH = Path("/run/roughlog/status.sock")

MiB = 1024 * 1024
GiB = 1024 * MiB


class ConfigError(RoughlogError, ValueError):
    """The configuration has one or more problems; `.problems` lists them, one line each."""

    def __init__(self, problems: list[str], source: str = "configuration") -> None:
        self.problems = list(problems)
        self.source = source
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{source}: {len(self.problems)} problem(s):\n{lines}")


# ---------------------------------------------------------------------------
# The daemon's own tables (frozen dataclasses, validated by config_from_mapping)


@dataclass(frozen=True)
class CanAdcConfig:
    """The accelerometer ADC on a CAN bus (python-can `can.Bus(interface, channel, ...)`)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = None
    fd: bool = True
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SerialAdcConfig:
    """The accelerometer ADC on a serial line (framing in docs/protocols/)."""

    port: str = "/dev/ttyUSB0"
    baud: int = 921600


@dataclass(frozen=True)
class AdcConfig:
    kind: str = "can"  # "can" | "serial"
    sample_rate_hz: float = 10000.0
    adc_id: int = 0
    can: CanAdcConfig = field(default_factory=CanAdcConfig)
    serial: SerialAdcConfig = field(default_factory=SerialAdcConfig)
    # the ADC's anti-alias filter ([sources.adc.anti_alias], edge.core.acquisition.AntiAliasFilter),
    # compensated by the derivation; None: not known, not compensated
    anti_alias: Any = None


@dataclass(frozen=True)
class GpsConfig:
    port: str = "/dev/ttyACM0"
    baud: int = 115200
    enabled: bool = True


@dataclass(frozen=True)
class ChannelConfig:
    """One accelerometer channel: ADC channel index, where it is mounted, its scale."""

    id: int
    axle_box: str | None = None
    side: str | None = None  # "left" | "right" | None (the record's `rail`)
    # None: the scale the ADC reports in its configuration frame; a number overrides it
    # (a sensor calibrated separately from the ADC).
    scale_mps2_per_count: float | None = None
    sensor_id: str | None = None


@dataclass(frozen=True)
class StorageConfig:
    data_dir: Path = DEFAULT_DATA_DIR
    rotate_interval_s: float = 600.0
    rotate_size_bytes: int = 256 * MiB
    chunk_size_bytes: int = 256 * 1024
    fsync_interval_s: float = 1.0
    quota_bytes: int = 8 * GiB
    reserve_bytes: int = 256 * MiB
    compression: str = "zstd"
    accel_encoding: str = "binary"

    @property
    def raw_dir(self) -> Path:
        return self.data_dir / "raw"

    @property
    def summaries_dir(self) -> Path:
        return self.data_dir / "summaries"


@dataclass(frozen=True)
class QueueConfig:
    """Bounded queues between the reader threads, the pipeline and storage (items)."""

    adc_blocks: int = 512
    gps_fixes: int = 512
    storage_items: int = 2048


@dataclass(frozen=True)
class StatusConfig:
    socket: Path = DEFAULT_SOCKET_PATH


@dataclass(frozen=True)
class DaemonConfig:
    vehicle_id: str | None
    adc: AdcConfig
    gps: GpsConfig
    channels: tuple[ChannelConfig, ...]
    derivation: Any  # edge.derivation.DerivationConfig (carries the VehicleTrack)
    storage: StorageConfig
    queues: QueueConfig
    status: StatusConfig
    upload: Any | None  # edge.upload.UploadConfig, None when [upload] is absent or disabled
    source: str = "defaults"
    route: Any | None = None  # edge.route.Route from [route] file: chainage along the line, else distance run

    @property
    def min_sample_rate_hz(self) -> float:
        return min_sample_rate_hz(self.derivation)


def min_sample_rate_hz(derivation: Any) -> float:
    """The method's sampling rule f_s >= 2 v_max / lambda_min for `derivation`'s
    v_max and lambda_min, in Hz (`edge.core.params.min_sample_rate_hz`)."""
    from edge.core.params import min_sample_rate_hz as rule

    return rule(float(derivation.v_max_mps), float(derivation.lambda_min_m))


# ---------------------------------------------------------------------------
# Identifiers

#: what an identifier from the configuration or the wire may be before it reaches a
#: file name, an upload path or a log line (the uploader's vehicle rule, edge.upload)
IDENTIFIER_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
IDENTIFIER_RULE = "1-64 letters, digits, '.', '_' or '-', starting with a letter or digit"


def identifier_problem(value: object) -> str | None:
    """Why `value` is not a safe identifier (`IDENTIFIER_RULE`), or None when it is."""
    if not isinstance(value, str):
        return f"must be a string ({IDENTIFIER_RULE})"
    if not IDENTIFIER_RE.fullmatch(value):  # fullmatch: "$" alone would let a trailing newline in
        return (f"must be {IDENTIFIER_RULE} (it becomes part of file names, upload paths and log lines; "
                f"no '/', spaces or control characters)")
    return None


def check_identifier(key: str, value: object) -> str:
    """`value` if it is a safe identifier, else ValueError naming `key`."""
    problem = identifier_problem(value)
    if problem:
        raise ValueError(f"{key} = {value!r}: {problem}")
    return str(value)


# ---------------------------------------------------------------------------
# Validation helpers: each check appends to `problems` and returns a usable value,
# so that one pass reports everything.


class _Table:
    """One TOML table being read: remembers which keys were used to report the rest."""

    def __init__(self, checker: "_Checker", where: str, values: Any) -> None:
        self.checker = checker
        self.where = where
        if values is None:
            values = {}
        if not isinstance(values, dict):
            checker.problem(f"{where} = {values!r}: must be a table")
            values = {}
        self.values = values
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def get(self, name: str, default: Any) -> tuple[bool, Any]:
        self.used.add(name)
        if name in self.values:
            return True, self.values[name]
        return False, default

    # the overloads: a key with a default always gives a value; with None, a value or None
    @overload
    def number(self, name: str, default: float, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, unit: str = "") -> float: ...
    @overload
    def number(self, name: str, default: None, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, unit: str = "") -> float | None: ...
    def number(self, name: str, default: float | None, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, unit: str = "") -> float | None:
        present, value = self.get(name, default)
        if not present:
            return default
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.checker.problem(f"{self.key(name)} = {value!r}: must be a finite number{_range(lo, hi, lo_open, unit)}")
            return default
        if (lo is not None and (value <= lo if lo_open else value < lo)) or (hi is not None and value > hi):
            self.checker.problem(f"{self.key(name)} = {value!r}: out of range, allowed{_range(lo, hi, lo_open, unit)}")
            return default
        return float(value)

    @overload
    def integer(self, name: str, default: int, lo: int | None = None, hi: int | None = None,
                unit: str = "", optional: bool = False) -> int: ...
    @overload
    def integer(self, name: str, default: None, lo: int | None = None, hi: int | None = None,
                unit: str = "", optional: bool = False) -> int | None: ...
    def integer(self, name: str, default: int | None, lo: int | None = None, hi: int | None = None,
                unit: str = "", optional: bool = False) -> int | None:
        present, value = self.get(name, default)
        if not present:
            return default
        if isinstance(value, bool) or not isinstance(value, int):
            self.checker.problem(f"{self.key(name)} = {value!r}: must be an integer{_range(lo, hi, False, unit)}")
            return default
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            self.checker.problem(f"{self.key(name)} = {value!r}: out of range, allowed{_range(lo, hi, False, unit)}")
            return default
        return value

    @overload
    def string(self, name: str, default: str, choices: tuple[str, ...] | None = None,
               nonempty: bool = True) -> str: ...
    @overload
    def string(self, name: str, default: None, choices: tuple[str, ...] | None = None,
               nonempty: bool = True) -> str | None: ...
    def string(self, name: str, default: str | None, choices: tuple[str, ...] | None = None,
               nonempty: bool = True) -> str | None:
        present, value = self.get(name, default)
        if not present:
            return default
        if not isinstance(value, str) or (nonempty and not value.strip()):
            allowed = f"one of {', '.join(repr(c) for c in choices)}" if choices else "a non-empty string"
            self.checker.problem(f"{self.key(name)} = {value!r}: must be {allowed}")
            return default
        if choices is not None and value not in choices:
            self.checker.problem(
                f"{self.key(name)} = {value!r}: not allowed, must be one of {', '.join(repr(c) for c in choices)}")
            return default
        return value

    def identifier(self, name: str, default: str | None) -> str | None:
        """A string that becomes part of file names, upload paths and log lines: `IDENTIFIER_RULE`."""
        value = self.string(name, default)
        if value is not None and value is not default:
            problem = identifier_problem(value)
            if problem:
                self.checker.problem(f"{self.key(name)} = {value!r}: {problem}")
                return default
        return value

    def boolean(self, name: str, default: bool) -> bool:
        present, value = self.get(name, default)
        if present and not isinstance(value, bool):
            self.checker.problem(f"{self.key(name)} = {value!r}: must be true or false")
            return default
        return value

    def table(self, name: str) -> "_Table":
        present, value = self.get(name, {})
        return _Table(self.checker, self.key(name), value)

    def raw(self, name: str, default: Any) -> Any:
        return self.get(name, default)[1]

    def finish(self) -> None:
        for k in self.values:
            if k not in self.used:
                self.checker.problem(f"{self.key(k)}: unknown key (known here: {', '.join(sorted(self.used))})")


def _range(lo: Any, hi: Any, lo_open: bool, unit: str) -> str:
    u = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f" {'>' if lo_open else '>='} {lo}{u} and <= {hi}{u}"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {lo}{u}"
    if hi is not None:
        return f" <= {hi}{u}"
    return ""


class _Checker:
    def __init__(self) -> None:
        self.problems: list[str] = []

    def problem(self, text: str) -> None:
        self.problems.append(text)


# ---------------------------------------------------------------------------


def _dataclass_from_table(checker: _Checker, where: str, values: Any, build: Callable[..., Any],
                          known: set[str], skip: Set[str] = frozenset(), extra: dict | None = None) -> Any:
    """Build another module's frozen dataclass from a table, reporting every bad key.

    The owning module validates its own values (raising ValueError naming the
    field); to report *all* bad keys rather than the first one, each key is tried
    alone on top of the defaults before the whole table is built.
    """
    extra = dict(extra or {})
    if values is None:
        values = {}
    if not isinstance(values, dict):
        checker.problem(f"{where} = {values!r}: must be a table")
        return None
    good: dict = {}
    ok = True
    for key, value in values.items():
        if key not in known or key in skip:
            checker.problem(f"{where}.{key}: unknown key (known here: {', '.join(sorted(known - set(skip)))})")
            ok = False
            continue
        try:
            build(**extra, **{key: value})
        except (ValueError, TypeError) as exc:
            checker.problem(f"{where}.{key} = {value!r}: {exc}")
            ok = False
            continue
        good[key] = value
    # Built from the good keys even when some were bad, so that the cross-checks
    # (sample rate against v_max / lambda_min) still run and report in the same pass.
    try:
        return build(**extra, **good)
    except (ValueError, TypeError) as exc:  # a combination of keys (e.g. min > max)
        if ok:
            checker.problem(f"{where}: {exc}")
        return None


def config_from_mapping(mapping: dict, source: str = "configuration") -> DaemonConfig:
    """Validate a parsed TOML mapping into a `DaemonConfig`; raise `ConfigError` listing every problem."""
    from edge.core.derivation import DerivationConfig
    from edge.core.params import VehicleTrack

    checker = _Checker()
    top = _Table(checker, "", mapping)

    # [vehicle]
    vehicle = top.table("vehicle")
    vehicle_id = vehicle.identifier("id", None)
    vehicle.finish()

    # [sources.adc], [sources.adc.can], [sources.adc.serial], [sources.gps]
    sources = top.table("sources")
    adc_t = sources.table("adc")
    kind = adc_t.string("kind", "can", choices=("can", "serial"))
    sample_rate_hz = adc_t.number("sample_rate_hz", AdcConfig.sample_rate_hz, lo=1.0, hi=65535.0, unit="Hz")
    adc_id = adc_t.integer("adc_id", AdcConfig.adc_id, lo=0, hi=15 if kind == "can" else 255)
    can_t = adc_t.table("can")
    can_options = can_t.raw("options", {})
    if not isinstance(can_options, dict):
        checker.problem(f"sources.adc.can.options = {can_options!r}: must be a table of python-can Bus keyword arguments")
        can_options = {}
    can = CanAdcConfig(
        interface=can_t.string("interface", CanAdcConfig.interface),
        channel=can_t.string("channel", CanAdcConfig.channel),
        bitrate=can_t.integer("bitrate", None, lo=10_000, hi=8_000_000, unit="bit/s"),
        fd=can_t.boolean("fd", CanAdcConfig.fd),
        options=dict(can_options),
    )
    can_t.finish()
    if can.interface is not None and kind == "can":
        # the daemon opens can.Bus(interface=...): a name python-can does not know fails
        # there, so it is refused here, where `roughlog check` sees it too
        from can.interfaces import VALID_INTERFACES

        if can.interface not in VALID_INTERFACES:
            checker.problem(f"sources.adc.can.interface = {can.interface!r}: not a python-can interface, "
                            f"must be one of {', '.join(sorted(VALID_INTERFACES))}")
    ser_t = adc_t.table("serial")
    serial = SerialAdcConfig(
        port=ser_t.string("port", SerialAdcConfig.port),
        baud=ser_t.integer("baud", SerialAdcConfig.baud, lo=1200, hi=20_000_000, unit="baud"),
    )
    ser_t.finish()
    aa_raw = adc_t.raw("anti_alias", None)
    anti_alias = None
    if aa_raw is not None:
        from edge.core.acquisition import AntiAliasFilter
        from edge.core.params import ParameterError

        if not isinstance(aa_raw, dict):
            checker.problem(f"sources.adc.anti_alias = {aa_raw!r}: must be a table")
        else:
            try:
                anti_alias = AntiAliasFilter.from_mapping(aa_raw, "sources.adc.anti_alias")
            except (ParameterError, TypeError, ValueError) as exc:
                checker.problem(str(exc))
    adc_t.finish()
    adc = AdcConfig(kind=kind, sample_rate_hz=sample_rate_hz, adc_id=adc_id, can=can, serial=serial,
                    anti_alias=anti_alias)

    gps_t = sources.table("gps")
    gps = GpsConfig(
        port=gps_t.string("port", GpsConfig.port),
        baud=gps_t.integer("baud", GpsConfig.baud, lo=1200, hi=4_000_000, unit="baud"),
        enabled=gps_t.boolean("enabled", GpsConfig.enabled),
    )
    gps_t.finish()
    sources.finish()

    # [[channels]]
    channels_raw = top.raw("channels", None)
    channels: list[ChannelConfig] = []
    if channels_raw is None:
        channels = [ChannelConfig(id=i, axle_box=box, side=side)
                    for i, (box, side) in enumerate((("1", "left"), ("1", "right"), ("2", "left"), ("2", "right")))]
    elif not isinstance(channels_raw, list) or not channels_raw:
        checker.problem(f"channels = {channels_raw!r}: must be a non-empty array of tables ([[channels]])")
    else:
        seen: set[int] = set()
        for i, item in enumerate(channels_raw):
            ch = _Table(checker, f"channels[{i}]", item)
            present, cid = ch.get("id", None)
            if not present:
                checker.problem(f"channels[{i}].id: missing (the ADC channel index, an integer >= 0 and <= 255)")
                cid = None
            else:
                cid = ch.integer("id", None, lo=0, hi=255)
            if cid is not None:
                if cid in seen:
                    checker.problem(f"channels[{i}].id = {cid}: used twice (channel ids must be unique)")
                seen.add(cid)
            side = ch.string("side", None, choices=("left", "right"))
            scale = ch.number("scale_mps2_per_count", None, lo=0.0, lo_open=True, hi=1.0e3,
                              unit="m/s^2 per count")
            channels.append(ChannelConfig(id=cid if cid is not None else i, axle_box=ch.identifier("axle_box", None),
                                          side=side, scale_mps2_per_count=scale,
                                          sensor_id=ch.identifier("sensor_id", None)))
            ch.finish()

    scales = {c.scale_mps2_per_count for c in channels}
    if len(scales) > 1:
        # the drivers carry one scale per sample block (drivers.types.SampleBlock)
        checker.problem(f"channels[].scale_mps2_per_count = {sorted(scales, key=str)}: must be the same for "
                        f"every channel, or left out on all (then the ADC's own scale is used)")

    # [vehicle_track] then [derivation] (which carries the VehicleTrack)
    vt_known = {f.name for f in dataclasses.fields(VehicleTrack)}
    vehicle_track = _dataclass_from_table(checker, "vehicle_track", top.raw("vehicle_track", {}), VehicleTrack,
                                          vt_known)
    d_known = {f.name for f in dataclasses.fields(DerivationConfig)}
    derivation = _dataclass_from_table(checker, "derivation", top.raw("derivation", {}), DerivationConfig, d_known,
                                       skip={"vehicle_track", "sample_rate_hz"},
                                       extra={"vehicle_track": vehicle_track or VehicleTrack()})

    # [storage]
    st = top.table("storage")
    data_dir = st.string("data_dir", str(DEFAULT_DATA_DIR))
    storage = StorageConfig(
        data_dir=Path(data_dir),
        rotate_interval_s=st.number("rotate_interval_s", StorageConfig.rotate_interval_s, lo=1.0, hi=86400.0,
                                    unit="s"),
        rotate_size_bytes=st.integer("rotate_size_bytes", StorageConfig.rotate_size_bytes, lo=1 * MiB,
                                     hi=64 * GiB, unit="bytes"),
        chunk_size_bytes=st.integer("chunk_size_bytes", StorageConfig.chunk_size_bytes, lo=4096, hi=64 * MiB,
                                    unit="bytes"),
        fsync_interval_s=st.number("fsync_interval_s", StorageConfig.fsync_interval_s, lo=0.0, lo_open=True,
                                   hi=60.0, unit="s"),
        quota_bytes=st.integer("quota_bytes", StorageConfig.quota_bytes, lo=1 * MiB, unit="bytes"),
        reserve_bytes=st.integer("reserve_bytes", StorageConfig.reserve_bytes, lo=0, unit="bytes"),
        compression=st.string("compression", StorageConfig.compression, choices=("zstd", "lz4", "none")),
        accel_encoding=st.string("accel_encoding", StorageConfig.accel_encoding, choices=("binary", "protobuf")),
    )
    st.finish()

    # [queues]
    q = top.table("queues")
    queues = QueueConfig(
        adc_blocks=q.integer("adc_blocks", QueueConfig.adc_blocks, lo=4, hi=1_000_000),
        gps_fixes=q.integer("gps_fixes", QueueConfig.gps_fixes, lo=4, hi=1_000_000),
        storage_items=q.integer("storage_items", QueueConfig.storage_items, lo=4, hi=1_000_000),
    )
    q.finish()

    # [status]
    s = top.table("status")
    socket_path = s.string("socket", str(DEFAULT_SOCKET_PATH))
    if socket_path is not None and len(socket_path.encode()) > 107:
        checker.problem(f"status.socket = {socket_path!r}: path too long for a Unix socket (at most 107 bytes)")
        socket_path = str(DEFAULT_SOCKET_PATH)
    status = StatusConfig(socket=Path(socket_path))
    s.finish()

    # [route]: the line's chainage (docs/route.md); read now so a bad file stops the start
    rt = top.table("route")
    route_file = rt.string("file", None)
    off_route_m = rt.number("off_route_m", 20.0, lo=0.0, lo_open=True, hi=10_000.0, unit="m")
    rt.finish()
    route = None
    if route_file:
        from edge.core.route import Route

        try:
            route = Route.from_file(route_file, off_route_m=off_route_m)
        except (OSError, ValueError) as exc:
            checker.problem(f"route.file = {route_file!r}: {exc}")

    # [upload] (owned by edge.upload; absent or enabled = false: no upload)
    upload = None
    upload_raw = top.raw("upload", None)
    if upload_raw is not None:
        if not isinstance(upload_raw, dict):
            checker.problem(f"upload = {upload_raw!r}: must be a table")
        else:
            try:
                from edge.upload import UploadConfig

                upload = UploadConfig.from_mapping(upload_raw)
            except ValueError as exc:
                for line in getattr(exc, "problems", None) or [str(exc)]:
                    checker.problem(line if str(line).startswith("upload") else f"upload: {line}")
            if upload is not None and getattr(upload, "enabled", True) is False:
                upload = None

    top.finish()

    # Cross-checks that need more than one table.
    if derivation is not None:
        need_hz = min_sample_rate_hz(derivation)
        if sample_rate_hz < need_hz:
            checker.problem(
                f"sources.adc.sample_rate_hz = {sample_rate_hz:g}: below the method's minimum, allowed >= "
                f"{need_hz:g} Hz (2 x derivation.v_max_mps {derivation.v_max_mps:g} m/s / "
                f"derivation.lambda_min_m {derivation.lambda_min_m:g} m)")
    if storage.reserve_bytes >= storage.quota_bytes:
        checker.problem(f"storage.reserve_bytes = {storage.reserve_bytes}: must be < storage.quota_bytes "
                        f"({storage.quota_bytes})")
    if storage.chunk_size_bytes > storage.rotate_size_bytes:
        checker.problem(f"storage.chunk_size_bytes = {storage.chunk_size_bytes}: must be <= "
                        f"storage.rotate_size_bytes ({storage.rotate_size_bytes})")

    if checker.problems:
        raise ConfigError(checker.problems, source)
    return DaemonConfig(vehicle_id=vehicle_id, adc=adc, gps=gps, channels=tuple(channels), derivation=derivation,
                        storage=storage, queues=queues, status=status, upload=upload, source=source,
                        route=route)


def load_config(path: str | Path | None = None) -> DaemonConfig:
    """Read and validate the daemon's TOML configuration.

    ``path=None`` means the default ``/etc/roughlog/roughlog.toml``; when that file
    does not exist every default applies. An explicitly given file must exist.
    """
    if path is None:
        if not DEFAULT_CONFIG_PATH.exists():
            return config_from_mapping({}, source="defaults (no /etc/roughlog/roughlog.toml)")
        path = DEFAULT_CONFIG_PATH
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"cannot read {path}: {exc.strerror or exc}"], str(path)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{path} is not UTF-8 text: {exc}"], str(path)) from None
    try:
        mapping = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"not valid TOML: {exc}"], str(path)) from None
    return config_from_mapping(mapping, source=str(path))
