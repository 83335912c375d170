"""Depot upload: store and forward closed files to the depot server, exactly once.

The vehicle reaches the depot's network only while it stands in the depot. Every
closed summaries file and raw MCAP goes into an on-disk *outbox*; whenever the
depot answers a cheap probe, the uploader sends the outbox's files, summaries
first, each as an HTTP(S) ``PUT {base_url}/{vehicle}/{date}/{name}``, and marks a
file done only after it has read back what the server holds and found the same
size and SHA-256. The protocol, the keys and the depot's nginx are documented in
``docs/upload.md``.

Pieces (thin outer layer: files and sockets; the decisions are small pure functions):

- `UploadConfig`: the ``[upload]`` table of the daemon's TOML (frozen, validated,
  unknown keys refused by name with `UploadConfig.from_mapping`).
- `Outbox(state_dir)`: one JSON state file per queued file under
  ``state_dir/entries/``, each written atomically (temporary file, fsync, rename,
  fsync of the directory), so a power cut at any instant leaves either the old or
  the new state, never a torn one. `Outbox.add(path)` queues a closed file (and
  hashes it, so the depot window is spent on the transfer only),
  `Outbox.uploaded_paths()` tells the daemon's quota which local files are safely on
  the depot (the first to go), `Outbox.forget(path)` is what the quota calls when it
  deletes one. The outbox holds an exclusive lock (``state_dir/lock``, flock) for as
  long as it is open, so two uploaders can never work on one outbox.
- `Uploader(config, outbox, vehicle)`: `probe()`, `run_pass()`, `run(stop, ...)`
  (the daemon's thread body; retries with exponential backoff and jitter),
  `status()` (the dict `roughlog status` shows).

Exactly once: the remote name is a pure function of the file (vehicle, date,
basename), a PUT overwrites, so repeating an upload after any failure (connection
lost, server restarted, uploader killed) leaves one copy under the same name. A file
is deleted locally (``retention = "delete"``) only after its verified state has
been made durable.

Only the standard library speaks HTTP (http.client, ssl): nothing to install on the
vehicle, and a body streamed from a fixed buffer keeps memory flat for any size.
"""

from __future__ import annotations

import base64
import datetime as _dt
import errno
import fcntl
import hashlib
import http.client
import json
import logging
import os
import random
import re
import socket
import ssl
import stat
import threading
import time
import urllib.parse
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterable

from edge.core.params import ParameterError
from edge.core.utc import utc_iso
from edge.errors import RoughlogError
from edge.formats.durable import atomic_write_json, fsync_dir

LOG = logging.getLogger("roughlog.upload")

#: The outbox's directory name under the daemon's data directory.
DEFAULT_OUTBOX_DIRNAME = "outbox"

#: File name endings that are queued, and as what.
SUMMARY_SUFFIXES = (".jsonl", ".jsonl.gz", ".jsonl.zst", ".jsonl.lz4")
RAW_SUFFIXES = (".mcap",)
#: Endings of files that are still being written (never queued by `Outbox.scan`).
OPEN_SUFFIXES = (".tmp", ".part", ".open", ".partial", ".lock")

#: Header carrying the SHA-256 (hex) of the body on the PUT; a server that answers
#: HEAD with it (or with RFC 9530 ``Repr-Digest: sha-256=:b64:``) spares the GET.
SHA256_HEADER = "X-Content-SHA256"

_CHUNK_BYTES = 1024 * 1024  # read/send buffer: the only per-file memory
_VEHICLE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
_DATE_IN_NAME_RE = re.compile(r"(?<!\d)(20\d{2})-?(\d{2})-?(\d{2})(?!\d)")


class UploadError(RoughlogError):
    """An upload attempt failed (the message is safe to log: no credentials)."""


class TransportError(UploadError):
    """The depot is unreachable or failing as a whole (stop the pass, back off)."""


class FileRejected(UploadError):
    """This one file failed (4xx, size or hash mismatch): back it off, go on with the next."""


class HashMismatch(FileRejected):
    """What the server holds has another SHA-256 than the file (sent again later)."""


class CredentialError(ParameterError):
    """The token file is missing, empty, malformed or readable by others."""


class OutboxLocked(RoughlogError, RuntimeError):
    """Another process holds the outbox (the daemon, or a `roughlog upload`)."""


# ---------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True, repr=False)
class UploadConfig:
    """The ``[upload]`` table: where and how closed files go to the depot.

    Attributes:
        enabled: false turns uploading off (the table may stay in the file).
        base_url: ``http(s)://host[:port][/path]`` of the depot's WebDAV/PUT area;
            files go to ``{base_url}/{vehicle}/{date}/{name}``. Required when enabled.
            A ``user:password@`` in it is sent as HTTP Basic and never shown.
        token_file: file holding a bearer token (one line), sent as
            ``Authorization: Bearer``; must not be accessible by group or others
            (mode 0600 or stricter) or the uploader refuses to start. "" = none.
        ca_bundle: PEM file of the CA(s) that sign the depot's certificate;
            "" = the system's CAs.
        verify_tls: check the depot's certificate and host name (default true).
            Setting it false is possible only explicitly and is warned about at
            every start and every pass that reaches the depot.
        send_raw: also send raw MCAP files (summaries are always sent first).
        raw_order: "newest" or "oldest" raw file first.
        bandwidth_bytes_per_s: cap on the average rate of each transfer (both
            directions), 0 = no cap.
        retention: "keep" (a verified file stays until the disk quota needs the
            space; uploaded files are the first to go) or "delete" (removed as
            soon as it is verified).
        backoff_initial_s, backoff_factor, backoff_max_s, backoff_jitter: delay
            after the n-th consecutive failure d = min(max, initial * factor**(n-1)),
            of which the fraction ``jitter`` is random (uniform in
            [d (1 - jitter), d]), so a fleet does not retry in step.
        probe_timeout_s: connect+answer timeout of the reachability probe (one
            HEAD of ``base_url``); unreachable means no upload traffic at all.
        io_timeout_s: socket timeout during a transfer (a stalled link fails the
            attempt after this long without progress).
    """

    enabled: bool = True
    base_url: str = ""
    token_file: str = ""
    ca_bundle: str = ""
    verify_tls: bool = True
    send_raw: bool = True
    raw_order: str = "newest"
    bandwidth_bytes_per_s: int = 0
    retention: str = "keep"
    backoff_initial_s: float = 5.0
    backoff_factor: float = 2.0
    backoff_max_s: float = 300.0
    backoff_jitter: float = 0.5
    probe_timeout_s: float = 3.0
    io_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        problems = _config_problems(self)
        if problems:
            raise ParameterError("; ".join(problems), problems)  # edge.config reports each line

    @classmethod
    def from_mapping(cls, values: dict, where: str = "upload") -> "UploadConfig":
        """Build from a mapping (the ``[upload]`` TOML table); unknown keys refused by name."""
        if not isinstance(values, dict):
            raise ParameterError(f"{where} must be a table, got {values!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(k for k in values if k not in known)
        if unknown:
            problems = [f"unknown key {where}.{k} (known: {', '.join(sorted(known))})" for k in unknown]
            raise ParameterError("; ".join(problems), problems)
        try:
            return cls(**values)
        except ParameterError as exc:
            problems = [f"{where}.{p}" for p in exc.problems]
            raise ParameterError("; ".join(problems), problems) from None

    @property
    def depot(self) -> str:
        """`base_url` with credentials and query removed: what logs and status show."""
        return redact_url(self.base_url)

    def __repr__(self) -> str:
        # A logged configuration must not carry the password of a user:pass@ URL.
        items = ", ".join(f"{f.name}={(self.depot if f.name == 'base_url' else getattr(self, f.name))!r}"
                          for f in fields(self))
        return f"UploadConfig({items})"


def _config_problems(c: UploadConfig) -> list[str]:
    problems: list[str] = []

    def is_bool(name: str) -> None:
        v = getattr(c, name)
        if not isinstance(v, bool):
            problems.append(f"{name} = {v!r}: must be true or false")

    def is_str(name: str) -> None:
        v = getattr(c, name)
        if not isinstance(v, str):
            problems.append(f"{name} = {v!r}: must be a string")

    def is_num(name: str, lo: float, hi: float | None = None, lo_open: bool = False) -> None:
        v = getattr(c, name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and v not in (float("inf"), -float("inf"))
        if ok:
            ok = (v > lo if lo_open else v >= lo) and (hi is None or v <= hi)
        if not ok:
            rng = f"{'>' if lo_open else '>='} {lo:g}" + (f" and <= {hi:g}" if hi is not None else "")
            problems.append(f"{name} = {v!r}: must be a number {rng}")

    for n in ("enabled", "verify_tls", "send_raw"):
        is_bool(n)
    for n in ("base_url", "token_file", "ca_bundle", "raw_order", "retention"):
        is_str(n)
    if isinstance(c.raw_order, str) and c.raw_order not in ("newest", "oldest"):
        problems.append(f"raw_order = {c.raw_order!r}: must be \"newest\" or \"oldest\"")
    if isinstance(c.retention, str) and c.retention not in ("keep", "delete"):
        problems.append(f"retention = {c.retention!r}: must be \"keep\" or \"delete\"")
    v = c.bandwidth_bytes_per_s
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        problems.append(f"bandwidth_bytes_per_s = {v!r}: must be an integer >= 0 (0 = no cap)")
    elif 0 < v < 1024:
        problems.append(f"bandwidth_bytes_per_s = {v!r}: must be 0 (no cap) or >= 1024")
    is_num("backoff_initial_s", 0.0, 3600.0, lo_open=True)
    is_num("backoff_factor", 1.0, 10.0)
    is_num("backoff_max_s", 0.0, 86400.0, lo_open=True)
    is_num("backoff_jitter", 0.0, 1.0)
    is_num("probe_timeout_s", 0.0, 60.0, lo_open=True)
    is_num("io_timeout_s", 0.0, 3600.0, lo_open=True)
    if isinstance(c.base_url, str) and c.base_url:
        problem = _url_problem(c.base_url)
        if problem:
            problems.append(f"base_url = {redact_url(c.base_url)!r}: {problem}")
    elif isinstance(c.base_url, str) and c.enabled is True:
        problems.append("base_url = '': required when upload is enabled (or set enabled = false)")
    return problems


def _url_problem(url: str) -> str | None:
    try:
        parts = urllib.parse.urlsplit(url)
        parts.port
    except ValueError as exc:
        return f"not a valid URL ({exc})"
    if parts.scheme not in ("http", "https"):
        return "must start with http:// or https://"
    if not parts.hostname:
        return "has no host"
    if parts.query or parts.fragment:
        return "must not have a query or fragment (files are put under its path)"
    return None


def redact_url(url: str) -> str:
    """``url`` without user info (credentials) and query (signatures): safe to show."""
    try:
        parts = urllib.parse.urlsplit(url)
        host = parts.hostname or ""
        if ":" in host:
            host = f"[{host}]"
        netloc = host + (f":{parts.port}" if parts.port else "")
    except ValueError:
        return "<invalid URL>"
    return urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, "", ""))


def read_token(path: str | os.PathLike) -> str:
    """The bearer token in ``path``; refuse a file that group or others can access.

    Raises:
        CredentialError: missing, not a regular file, mode allows group/other
            access (fix: ``chmod 600``), empty, or not a single printable line.
    """
    path = os.fspath(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as exc:
        raise CredentialError(f"upload.token_file {path!r}: cannot open ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CredentialError(f"upload.token_file {path!r}: not a regular file")
        if st.st_mode & 0o077:
            raise CredentialError(
                f"upload.token_file {path!r}: mode {stat.S_IMODE(st.st_mode):04o} lets group/others access the "
                f"token; refusing to use it (run: chmod 600 {path})")
        data = os.read(fd, 64 * 1024)
    finally:
        os.close(fd)
    try:
        token = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise CredentialError(f"upload.token_file {path!r}: the token must be ASCII") from None
    if not token:
        raise CredentialError(f"upload.token_file {path!r}: empty")
    if any(ord(ch) < 0x21 or ord(ch) > 0x7E for ch in token):
        # A CR/LF would let the file inject headers; spaces are not valid in a bearer token.
        raise CredentialError(f"upload.token_file {path!r}: the token must be one line of printable characters")
    return token


def backoff_delay_s(failures: int, config: UploadConfig, rng: random.Random) -> float:
    """Delay before the next attempt after ``failures`` consecutive failures (>= 1).

    d = min(backoff_max_s, backoff_initial_s * backoff_factor**(failures-1)),
    returned as d * (1 - backoff_jitter * u), u uniform in [0, 1).
    """
    n = max(1, int(failures))
    exp = min(n - 1, 64)  # bound the power: past the cap it no longer matters
    d = min(config.backoff_max_s, config.backoff_initial_s * config.backoff_factor ** exp)
    return d * (1.0 - config.backoff_jitter * rng.random())


# ---------------------------------------------------------------------------
# Durable small files


# the one durable-write helper (edge.formats.durable): temporary file, fsync, rename
# over, fsync of the directory; errors raise
_fsync_dir = fsync_dir


def _utc_iso(t: float | None) -> str | None:
    return utc_iso(t, 0)


def _sha256_stream(readinto: Callable[[bytearray], int | None], chunk_bytes: int,
                   account: Callable[[int], None] | None = None) -> tuple[str, int]:
    """(hex SHA-256, bytes read) of a stream read through one fixed buffer of
    `chunk_bytes` (fixed memory whatever the size); `account(n)` after each read."""
    h = hashlib.sha256()
    buf = bytearray(chunk_bytes)
    view = memoryview(buf)
    size = 0
    while True:
        n = readinto(buf)
        if not n:
            break
        h.update(view[:n])
        size += n
        if account is not None:
            account(n)
    return h.hexdigest(), size


def file_sha256(path: str | os.PathLike, chunk_bytes: int = _CHUNK_BYTES) -> tuple[str, int]:
    """(hex SHA-256, size in bytes) of a file, read through one fixed buffer."""
    with open(path, "rb", buffering=0) as f:
        return _sha256_stream(f.readinto, chunk_bytes)


def file_kind(name: str) -> str | None:
    """"summary", "raw" or None (not an upload candidate), from the file name."""
    if name.startswith(".") or name.endswith(OPEN_SUFFIXES):
        return None
    if name.endswith(SUMMARY_SUFFIXES):
        return "summary"
    if name.endswith(RAW_SUFFIXES):
        return "raw"
    return None


def date_for(name: str, mtime_s: float) -> str:
    """The ``{date}`` of a file's remote path: a YYYY-MM-DD / YYYYMMDD date in its name
    (the daemon names files by their UTC start), else the UTC date of its mtime."""
    m = _DATE_IN_NAME_RE.search(name)
    if m:
        try:
            return _dt.date(int(m.group(1)), int(m.group(2)), int(m.group(3))).isoformat()
        except ValueError:
            pass
    return _dt.datetime.fromtimestamp(mtime_s, _dt.timezone.utc).date().isoformat()


# ---------------------------------------------------------------------------
# The outbox


@dataclass
class Entry:
    """One queued file (the outbox's state record; JSON on disk)."""

    path: str  # absolute local path
    kind: str  # "summary" | "raw"
    date: str  # YYYY-MM-DD, the {date} of the remote path
    name: str  # basename, the {name} of the remote path
    size: int
    mtime_ns: int
    sha256: str
    added_utc: str
    state: str = "queued"  # "queued" | "uploaded"
    attempts: int = 0
    last_error: str | None = None
    uploaded_utc: str | None = None

    @property
    def key(self) -> str:
        """Remote path below ``{base_url}/{vehicle}/``: ``{date}/{name}``."""
        return f"{self.date}/{self.name}"

    @property
    def entry_id(self) -> str:
        return hashlib.sha256(self.key.encode()).hexdigest()[:32]

    def to_json(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_json(cls, d: dict) -> "Entry":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


class Outbox:
    """The on-disk queue of closed files waiting for (or done with) the depot.

    Args:
        state_dir: directory of the state (created, mode 0700); the queued files
            themselves stay where they are.

    The outbox is locked (flock on ``state_dir/lock``) from construction to
    `close()` or process death; a second opener gets `OutboxLocked`.
    Thread-safe: the daemon's storage thread adds while the upload thread sends.
    """

    def __init__(self, state_dir: str | os.PathLike) -> None:
        self.state_dir = Path(state_dir).absolute()
        self.entries_dir = self.state_dir / "entries"
        self.entries_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        self._lock = threading.RLock()
        self.changed = threading.Event()  # set by add(): wakes the uploader
        self._lock_fd = os.open(self.state_dir / "lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(self._lock_fd)
            self._lock_fd = -1
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise OutboxLocked(f"outbox {self.state_dir} is in use by another process "
                                   f"(the daemon or another `roughlog upload`)") from None
            raise
        os.ftruncate(self._lock_fd, 0)
        os.write(self._lock_fd, f"{os.getpid()}\n".encode())
        self._entries: dict[str, Entry] = {}
        self._status_path = self.state_dir / "status.json"
        self._load()

    # -- lifecycle --------------------------------------------------------
    def close(self) -> None:
        if self._lock_fd >= 0:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = -1

    def __enter__(self) -> "Outbox":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _load(self) -> None:
        for p in sorted(self.entries_dir.iterdir()):
            if p.name.endswith(".tmp"):
                p.unlink(missing_ok=True)  # a write cut short: its rename never happened
                continue
            if not p.name.endswith(".json"):
                continue
            try:
                e = Entry.from_json(json.loads(p.read_text()))
                self._entries[e.entry_id] = e
            except (ValueError, TypeError, KeyError) as exc:
                # Should not happen (atomic writes); keep the evidence, the file itself is
                # untouched and the next scan of its directory queues it again.
                LOG.warning("outbox: unreadable state %s (%s), moved aside", p.name, exc)
                p.rename(p.with_name(p.name + ".corrupt"))
        self.refresh()

    def _write(self, e: Entry) -> None:
        atomic_write_json(self.entries_dir / f"{e.entry_id}.json", e.to_json())

    def _remove(self, e: Entry) -> None:
        self._entries.pop(e.entry_id, None)
        try:
            (self.entries_dir / f"{e.entry_id}.json").unlink()
        except FileNotFoundError:
            pass
        _fsync_dir(self.entries_dir)

    # -- queueing ---------------------------------------------------------
    def add(self, path: str | os.PathLike, kind: str | None = None, date: str | None = None) -> Entry:
        """Queue a closed file (idempotent: the same file again is a no-op).

        Args:
            path: the file; it must not change any more.
            kind: "summary" or "raw"; default from the name (`file_kind`).
            date: YYYY-MM-DD of its remote path; default `date_for` (date in the
                name, else the mtime's UTC date).

        Reads the file once to hash it (constant memory), so the depot window is
        spent on transfers only.

        Raises:
            ValueError: not a regular file, unknown kind, bad date, or another file
                already queued under the same remote name.
        """
        p = Path(path).absolute()
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"outbox: {p} is not a regular file")
        kind = kind or file_kind(p.name)
        if kind not in ("summary", "raw"):
            raise ValueError(f"outbox: {p.name}: kind must be 'summary' or 'raw' (not inferred from the name)")
        if date is None:
            date = date_for(p.name, st.st_mtime)
        else:
            try:
                _dt.date.fromisoformat(date)
            except (TypeError, ValueError):
                raise ValueError(f"outbox: date {date!r} for {p.name}: must be YYYY-MM-DD") from None
        with self._lock:
            probe = Entry(str(p), kind, date, p.name, 0, 0, "", "")
            old = self._entries.get(probe.entry_id)
            if old is not None:
                if old.path != str(p):
                    raise ValueError(f"outbox: {p} has the same remote name {old.key} as the queued {old.path}")
                if old.size == st.st_size and old.mtime_ns == st.st_mtime_ns:
                    return old
        sha, size = file_sha256(p)
        st2 = p.stat()
        if st2.st_size != size or st2.st_mtime_ns != st.st_mtime_ns:
            raise ValueError(f"outbox: {p} changed while it was hashed: only closed files can be queued")
        e = Entry(path=str(p), kind=kind, date=date, name=p.name, size=size, mtime_ns=st.st_mtime_ns,
                  sha256=sha, added_utc=_utc_iso(time.time()) or "")  # now is finite: never ""
        with self._lock:
            self._write(e)
            self._entries[e.entry_id] = e
        self.changed.set()
        return e

    def scan(self, directories: Iterable[str | os.PathLike], send_raw: bool = True) -> int:
        """Queue every closed candidate file under ``directories`` (recursive).

        Skips names starting with "." or ending in `OPEN_SUFFIXES`, the outbox's own
        directory, files already queued unchanged, and raw files when ``send_raw``
        is false. Returns how many files were newly queued.
        """
        added = 0
        with self._lock:
            known = {e.path for e in self._entries.values()}
        for d in directories:
            d = Path(d).absolute()
            if not d.is_dir():
                continue
            for root, dirs, files in os.walk(d):
                rootp = Path(root)
                dirs[:] = sorted(x for x in dirs if not x.startswith(".") and rootp / x != self.state_dir)
                for name in sorted(files):
                    kind = file_kind(name)
                    if kind is None or (kind == "raw" and not send_raw):
                        continue
                    p = rootp / name
                    if str(p) in known:
                        continue
                    try:
                        self.add(p, kind)
                    except (OSError, ValueError) as exc:
                        LOG.warning("outbox: not queued: %s", exc)
                        continue
                    known.add(str(p))
                    added += 1
        return added

    def refresh(self) -> None:
        """Reconcile the state with the disk: drop entries whose file is gone, and
        finish the deletion of files verified under ``retention = "delete"``."""
        with self._lock:
            for e in list(self._entries.values()):
                if not os.path.exists(e.path):
                    if e.state == "queued":
                        LOG.warning("outbox: %s vanished before it was uploaded", e.path)
                    self._remove(e)

    def forget(self, path: str | os.PathLike) -> bool:
        """Drop the entry of ``path`` (the quota deleted the file). True if there was one."""
        p = str(Path(path).absolute())
        with self._lock:
            for e in list(self._entries.values()):
                if e.path == p:
                    self._remove(e)
                    return True
        return False

    # -- queries ----------------------------------------------------------
    def entries(self) -> list[Entry]:
        with self._lock:
            return [Entry(**e.to_json()) for e in self._entries.values()]

    def pending(self, send_raw: bool = True, raw_order: str = "newest") -> list[Entry]:
        """Files still to send, in sending order: summaries oldest first, then raw
        (if ``send_raw``) newest or oldest first."""
        return order_pending(self.entries(), send_raw, raw_order)

    def uploaded_paths(self) -> list[str]:
        """Local paths confirmed on the depot and still on disk, oldest upload first:
        what the daemon's quota deletes first."""
        with self._lock:
            done = [e for e in self._entries.values() if e.state == "uploaded" and os.path.exists(e.path)]
        done.sort(key=lambda e: (e.uploaded_utc or "", e.path))
        return [e.path for e in done]

    def is_uploaded(self, path: str | os.PathLike) -> bool:
        p = str(Path(path).absolute())
        with self._lock:
            return any(e.path == p and e.state == "uploaded" for e in self._entries.values())

    # -- state changes by the uploader -----------------------------------
    def _current(self, e: Entry) -> Entry | None:
        cur = self._entries.get(e.entry_id)
        return cur if cur is not None and cur.path == e.path else None

    def mark_failed(self, e: Entry, message: str) -> None:
        with self._lock:
            cur = self._current(e)
            if cur is None:
                return
            cur.attempts += 1
            cur.last_error = message
            self._write(cur)

    def mark_uploaded(self, e: Entry, retention: str) -> None:
        """Record ``e`` as verified on the depot (durably), then apply the retention."""
        with self._lock:
            cur = self._current(e)
            if cur is None:
                return  # forgotten meanwhile (quota)
            cur.state = "uploaded"
            cur.attempts += 1
            cur.last_error = None
            cur.uploaded_utc = _utc_iso(time.time())
            self._write(cur)  # durable *before* anything is deleted
            if retention == "delete":
                try:
                    os.unlink(cur.path)
                    _fsync_dir(Path(cur.path).parent)
                except FileNotFoundError:
                    pass
                self._remove(cur)

    def rehash(self, e: Entry) -> Entry:
        """Hash ``e``'s file again (it changed after it was queued) and store that."""
        sha, size = file_sha256(e.path)
        st = os.stat(e.path)
        with self._lock:
            cur = self._current(e) or e
            cur.sha256, cur.size, cur.mtime_ns = sha, size, st.st_mtime_ns
            self._write(cur)
            return Entry(**cur.to_json())

    # -- the uploader's persistent status ---------------------------------
    def read_status(self) -> dict:
        try:
            return json.loads(self._status_path.read_text())
        except (OSError, ValueError):
            return {}

    def write_status(self, **changes: Any) -> None:
        with self._lock:
            s = self.read_status()
            s.update(changes)
            atomic_write_json(self._status_path, s)


def order_pending(entries: Iterable[Entry], send_raw: bool, raw_order: str) -> list[Entry]:
    """Queued entries in sending order (pure): summaries by (mtime, name), then raw
    newest- or oldest-first by mtime; raw left out when ``send_raw`` is false."""
    queued = [e for e in entries if e.state == "queued"]
    summaries = sorted((e for e in queued if e.kind == "summary"), key=lambda e: (e.mtime_ns, e.name))
    raw = [e for e in queued if e.kind == "raw"] if send_raw else []
    raw.sort(key=lambda e: (e.mtime_ns, e.name), reverse=(raw_order == "newest"))
    return summaries + raw


# ---------------------------------------------------------------------------
# HTTP


class _Stopped(RoughlogError):
    pass


class _Throttle:
    """Average-rate cap: after ``n`` bytes, sleep until bytes/elapsed <= rate."""

    def __init__(self, rate_bytes_per_s: int, stop: threading.Event | None) -> None:
        self.rate = rate_bytes_per_s
        self.stop = stop
        self.t0 = time.monotonic()
        self.done = 0

    def account(self, n: int) -> None:
        if self.stop is not None and self.stop.is_set():
            raise _Stopped()
        if not self.rate:
            return
        self.done += n
        ahead_s = self.done / self.rate - (time.monotonic() - self.t0)
        if ahead_s > 0:
            if self.stop is not None:
                if self.stop.wait(ahead_s):
                    raise _Stopped()
            else:
                time.sleep(ahead_s)


def _chunk_for(rate: int) -> int:
    # At a cap, send pieces of ~1/20 s so the rate is smooth and a stop is prompt.
    return _CHUNK_BYTES if not rate else max(4096, min(_CHUNK_BYTES, rate // 20))


@dataclass
class PassResult:
    """What one pass over the outbox did."""

    reachable: bool
    uploaded: int = 0
    failed: int = 0  # files that failed (any reason) in this pass
    transport_error: bool = False
    remaining: int = 0  # files still to send (incl. those backing off)
    errors: list[str] = field(default_factory=list)


class Uploader:
    """Sends the outbox to the depot.

    Args:
        config: the `UploadConfig` (must be enabled with a base_url).
        outbox: the `Outbox`.
        vehicle: the vehicle id, the first path segment on the depot
            (letters, digits, ``._-``).
        rng: random source of the backoff jitter.

    Raises:
        CredentialError: the token file is unsafe or unreadable (refuses to start).
        ParameterError: bad vehicle id or CA bundle.
    """

    def __init__(self, config: UploadConfig, outbox: Outbox, vehicle: str, *,
                 rng: random.Random | None = None, warn: bool = True) -> None:
        if not config.enabled or not config.base_url:
            raise ParameterError("upload is not enabled (upload.enabled = false or no upload.base_url)")
        if not isinstance(vehicle, str) or not _VEHICLE_RE.fullmatch(vehicle) or vehicle in (".", ".."):
            raise ParameterError(f"vehicle id {vehicle!r}: must be 1-64 letters, digits, '.', '_' or '-' "
                                 f"(it is a path segment on the depot)")
        self.config = config
        self.outbox = outbox
        self.vehicle = vehicle
        self.rng = rng or random.Random()
        parts = urllib.parse.urlsplit(config.base_url)
        self._https = parts.scheme == "https"
        self._host = parts.hostname or ""  # UploadConfig refuses a base_url without a host
        self._port = parts.port or (443 if self._https else 80)
        self._base_path = parts.path.rstrip("/")
        self._auth: str | None = None
        if config.token_file:
            self._auth = "Bearer " + read_token(config.token_file)
        elif parts.username is not None:
            user = urllib.parse.unquote(parts.username)
            pw = urllib.parse.unquote(parts.password or "")
            self._auth = "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()
        self._ssl: ssl.SSLContext | None = None
        if self._https:
            try:
                self._ssl = ssl.create_default_context(cafile=config.ca_bundle or None)
            except (OSError, ssl.SSLError) as exc:
                raise ParameterError(f"upload.ca_bundle {config.ca_bundle!r}: cannot load ({exc})") from None
            if not config.verify_tls:
                self._ssl.check_hostname = False
                self._ssl.verify_mode = ssl.CERT_NONE
        self._backoff: dict[str, tuple[int, float]] = {}  # entry id -> (failures, not before, monotonic)
        self._failures = 0
        self._reachable: bool | None = None
        self._next_try_monotonic = 0.0
        self._state = "idle"
        self.last_transfer: dict[str, float] = {}  # timings of the last verified file
        if warn:
            self._warn_security()

    @classmethod
    def preflight(cls, config: UploadConfig, vehicle: str) -> None:
        """The checks the constructor makes (vehicle id, token file, CA bundle), creating
        nothing: `roughlog check --config-only` and the daemon before it makes any directory.

        Raises:
            ParameterError, CredentialError: as the constructor.
        """
        cls(config, None, vehicle, warn=False)  # type: ignore[arg-type]  # the outbox is only kept, not used

    # -- helpers ------------------------------------------------------------
    def _warn_security(self) -> None:
        if self._https and not self.config.verify_tls:
            LOG.warning("upload: TLS certificate verification is OFF (upload.verify_tls = false): "
                        "anyone on the depot network can impersonate %s", self.config.depot)
        if not self._https and self._auth:
            LOG.warning("upload: credentials are sent to %s over plain http", self.config.depot)

    def remote_path(self, e: Entry) -> str:
        """The URL path of ``e`` on the depot (percent-encoded)."""
        q = urllib.parse.quote
        return f"{self._base_path}/{q(self.vehicle)}/{q(e.date)}/{q(e.name)}"

    def _where(self, e: Entry) -> str:
        return f"{self.config.depot.rstrip('/')}/{self.vehicle}/{e.key}"

    def _connect(self, timeout_s: float) -> http.client.HTTPConnection:
        if self._https:
            conn: http.client.HTTPConnection = http.client.HTTPSConnection(
                self._host, self._port, timeout=timeout_s, context=self._ssl)
        else:
            conn = http.client.HTTPConnection(self._host, self._port, timeout=timeout_s)
        conn.connect()
        if conn.sock is not None:
            conn.sock.settimeout(self.config.io_timeout_s)
        return conn

    def _headers(self) -> dict[str, str]:
        h = {"User-Agent": "roughlog-upload/1", "Accept-Encoding": "identity"}
        if self._auth:
            h["Authorization"] = self._auth
        return h

    # -- probe ----------------------------------------------------------------
    def probe(self) -> bool:
        """Is the depot there? One HEAD of ``base_url/`` with `probe_timeout_s`.

        Any HTTP answer counts (even 401/404): the depot speaks. A connect that
        fails or times out sends nothing else. TLS verification failures count as
        unreachable (and are recorded as the last error).
        """
        conn = None
        try:
            conn = http.client.HTTPSConnection(self._host, self._port, timeout=self.config.probe_timeout_s,
                                               context=self._ssl) if self._https else \
                http.client.HTTPConnection(self._host, self._port, timeout=self.config.probe_timeout_s)
            conn.request("HEAD", (self._base_path or "") + "/", headers=self._headers())
            resp = conn.getresponse()
            resp.read()
            ok = True
        except ssl.SSLCertVerificationError as exc:
            self._note_error(f"probe {self.config.depot}: TLS certificate verification failed: "
                             f"{exc.verify_message or exc.reason}")
            ok = False
        except (OSError, http.client.HTTPException, ssl.SSLError) as exc:
            # unreachable is normal away from the depot, but the status must say why (a
            # depot that accepts the connection and then never answers is a fault to see)
            what = (f"timed out after {self.config.probe_timeout_s:g} s"
                    if isinstance(exc, (socket.timeout, TimeoutError)) else _describe(exc))
            self._note_error(f"probe {self.config.depot}: {what}", quiet_repeat=True)
            ok = False
        finally:
            if conn is not None:
                conn.close()
        self._reachable = ok
        return ok

    # -- one file ---------------------------------------------------------------
    def upload_entry(self, e: Entry, stop: threading.Event | None = None) -> None:
        """PUT ``e`` and verify it; raise `TransportError` / `FileRejected` on failure."""
        # Local problems (gone, unreadable) are this file's, not the depot's.
        try:
            st = os.stat(e.path)
            if st.st_size != e.size or st.st_mtime_ns != e.mtime_ns:
                LOG.warning("upload: %s changed after it was queued; hashing it again", e.path)
                e = self.outbox.rehash(e)
            source = open(e.path, "rb", buffering=0)
        except OSError as exc:
            raise FileRejected(f"{e.path}: cannot read ({_describe(exc)})") from None
        path = self.remote_path(e)
        where = self._where(e)
        t0 = time.monotonic()
        c0 = time.thread_time()
        conn = None
        try:
            try:
                with source:
                    conn = self._connect(self.config.io_timeout_s)
                    status, reason = self._put(conn, path, e, source, stop)
            except (OSError, http.client.HTTPException) as exc:
                raise TransportError(f"PUT {where}: {_describe(exc)}") from None
            if status not in (200, 201, 204):
                _raise_for_status("PUT", where, status, reason)
            t1 = time.monotonic()
            c1 = time.thread_time()
            try:
                self._verify(conn, path, e, where, stop)
            except (OSError, http.client.HTTPException) as exc:
                raise TransportError(f"verify {where}: {_describe(exc)}") from None
            except HashMismatch as exc:
                # The server's copy differs from the recorded hash. If the local bytes no
                # longer match it either (changed in place, or rotted on disk), the
                # recorded hash is what is wrong: take the bytes as they are, say so.
                try:
                    local_sha, _ = file_sha256(e.path)
                except OSError:
                    raise exc from None
                if local_sha != e.sha256:
                    self.outbox.rehash(e)
                    raise FileRejected(f"{exc}; the local file's content changed since it was queued "
                                       f"(same size and mtime): hashed again") from None
                raise
        finally:
            if conn is not None:
                conn.close()
        t2 = time.monotonic()
        # Wall and CPU (this thread) seconds of the last verified file: for bench/upload.py.
        self.last_transfer = {"bytes": float(e.size), "put_s": t1 - t0, "verify_s": t2 - t1,
                              "put_cpu_s": c1 - c0, "verify_cpu_s": time.thread_time() - c1}

    def _put(self, conn: http.client.HTTPConnection, path: str, e: Entry, f: Any,
             stop: threading.Event | None) -> tuple[int, str]:
        digest_b64 = base64.b64encode(bytes.fromhex(e.sha256)).decode()
        conn.putrequest("PUT", path, skip_accept_encoding=True)
        for k, v in self._headers().items():
            conn.putheader(k, v)
        conn.putheader("Content-Length", str(e.size))
        conn.putheader("Content-Type", "application/octet-stream")
        conn.putheader(SHA256_HEADER, e.sha256)
        conn.putheader("Repr-Digest", f"sha-256=:{digest_b64}:")
        conn.endheaders()
        throttle = _Throttle(self.config.bandwidth_bytes_per_s, stop)
        buf = bytearray(_chunk_for(self.config.bandwidth_bytes_per_s))
        view = memoryview(buf)
        sent = 0
        try:
            while sent < e.size:
                n = f.readinto(buf)
                if not n:
                    break
                n = min(n, e.size - sent)  # never send more than announced
                conn.sock.sendall(view[:n])
                sent += n
                throttle.account(n)
        except (BrokenPipeError, ConnectionResetError):
            # The server may have answered early (e.g. 507, 413) and closed: report that.
            try:
                resp = conn.getresponse()
                resp.read()
                return resp.status, resp.reason
            except (OSError, http.client.HTTPException):
                raise
        if sent != e.size:
            raise FileRejected(f"{e.path}: shorter ({sent} bytes) than queued ({e.size}); it changed")
        resp = conn.getresponse()
        resp.read(64 * 1024)
        return resp.status, resp.reason

    def _verify(self, conn: http.client.HTTPConnection, path: str, e: Entry, where: str,
                stop: threading.Event | None) -> None:
        conn.request("HEAD", path, headers=self._headers())
        resp = conn.getresponse()
        resp.read()
        if resp.status != 200:
            _raise_for_status("HEAD (verify)", where, resp.status, resp.reason)
        length = resp.getheader("Content-Length")
        if length is None or not length.isdigit() or int(length) != e.size:
            raise FileRejected(f"verify {where}: server holds {length} bytes, sent {e.size}")
        server_hash = _hash_from_headers(resp)
        if server_hash is None:
            # nginx's dav module does not hash: read the file back and hash it.
            conn.request("GET", path, headers=self._headers())
            resp = conn.getresponse()
            if resp.status != 200:
                resp.read()
                _raise_for_status("GET (verify)", where, resp.status, resp.reason)
            throttle = _Throttle(self.config.bandwidth_bytes_per_s, stop)
            server_hash, got = _sha256_stream(resp.readinto, _chunk_for(self.config.bandwidth_bytes_per_s),
                                              throttle.account)
            if got != e.size:
                raise FileRejected(f"verify {where}: read back {got} bytes, sent {e.size}")
        if server_hash != e.sha256:
            raise HashMismatch(f"verify {where}: SHA-256 on the server {server_hash[:16]}... differs from "
                               f"the file's {e.sha256[:16]}...; will send it again")

    # -- passes -----------------------------------------------------------------
    def _note_error(self, message: str, quiet_repeat: bool = False) -> None:
        """Record `message` as the last error (the status shows it); with `quiet_repeat`
        the same message again is recorded but not logged again (a probe every poll)."""
        if not (quiet_repeat and message == getattr(self, "_last_noted", None)):
            LOG.warning("upload: %s", message)
        self._last_noted = message
        try:
            self.outbox.write_status(last_error=message, last_error_utc=_utc_iso(time.time()))
        except OSError as exc:  # a full disk must not turn a network error into a crash of the pass
            LOG.warning("upload: could not record the last error: %s", _describe(exc))

    def run_pass(self, stop: threading.Event | None = None) -> PassResult:
        """Probe; if the depot answers, send every due file in order.

        A transport failure (no connection, timeout, 5xx, 507) ends the pass; a
        file's own failure (4xx, size/hash mismatch) backs that file off and the
        pass goes on. Nothing is deleted before it is verified.
        """
        self.outbox.refresh()
        cfg = self.config
        pending = self.outbox.pending(cfg.send_raw, cfg.raw_order)
        if not pending:
            self._state = "idle"
            return PassResult(reachable=bool(self._reachable), remaining=0)
        self._state = "probing"
        if not self.probe():
            self._state = "unreachable"
            return PassResult(reachable=False, remaining=len(pending))
        self._warn_security()
        result = PassResult(reachable=True)
        tried: set[str] = set()
        while stop is None or not stop.is_set():
            # Re-read the queue after every file: a summary closed during a long raw
            # transfer goes next, not after the remaining raw files.
            now = time.monotonic()
            due = [x for x in self.outbox.pending(cfg.send_raw, cfg.raw_order)
                   if x.entry_id not in tried and self._backoff.get(x.entry_id, (0, 0.0))[1] <= now]
            if not due:
                break
            e = due[0]
            tried.add(e.entry_id)
            fails = self._backoff.get(e.entry_id, (0, 0.0))[0]
            self._state = "sending"
            try:
                self.upload_entry(e, stop)
            except _Stopped:
                break
            except (TransportError, FileRejected) as exc:
                msg = str(exc)
                result.failed += 1
                result.errors.append(msg)
                self.outbox.mark_failed(e, msg)
                self._note_error(msg)
                if isinstance(exc, TransportError):
                    result.transport_error = True
                    break
                self._backoff[e.entry_id] = (fails + 1, time.monotonic() + backoff_delay_s(fails + 1, cfg, self.rng))
                continue
            self.outbox.mark_uploaded(e, cfg.retention)
            self._backoff.pop(e.entry_id, None)
            result.uploaded += 1
            self.outbox.write_status(last_success_utc=_utc_iso(time.time()),
                                     last_success_name=f"{self.vehicle}/{e.key}")
            LOG.info("upload: %s verified (%d bytes)", self._where(e), e.size)
        result.remaining = len(self.outbox.pending(cfg.send_raw, cfg.raw_order))
        self._state = "idle" if result.remaining == 0 else "waiting"
        return result

    def run(self, stop: threading.Event | None = None, until_empty: bool = False,
            max_time_s: float | None = None, idle_poll_s: float = 60.0) -> bool:
        """Upload until stopped (the daemon), or until the outbox is empty.

        Between passes it waits: after a failure (unreachable, transport error)
        `backoff_delay_s` of the consecutive failures; while files back off, until
        the first is due; when the queue is empty, until `Outbox.add` (or
        ``idle_poll_s``). Returns True if the queue is empty at the end.
        """
        stop = stop or threading.Event()
        deadline = None if max_time_s is None else time.monotonic() + max_time_s
        while not stop.is_set():
            self.outbox.changed.clear()
            try:
                r = self.run_pass(stop)
            except Exception as exc:
                LOG.exception("upload: pass failed: %s", exc)
                r = PassResult(reachable=False, transport_error=True, remaining=1)
            if r.remaining == 0 and until_empty:
                return True
            if r.remaining == 0:
                self._failures = 0
                wait_s = idle_poll_s
            elif not r.reachable or r.transport_error:
                self._failures += 1
                wait_s = backoff_delay_s(self._failures, self.config, self.rng)
            else:
                self._failures = 0
                due = [nb for _, nb in self._backoff.values()]
                wait_s = max(0.0, min(due) - time.monotonic()) if due and r.uploaded == 0 else 0.0
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                wait_s = min(wait_s, left)
            self._next_try_monotonic = time.monotonic() + wait_s
            # Wait in short steps: a stop ends it, and when the queue was empty a newly
            # queued file (Outbox.add sets `changed`) starts the next pass at once.
            end = time.monotonic() + wait_s
            while not stop.is_set():
                left = end - time.monotonic()
                if left <= 0:
                    break
                if r.remaining == 0:
                    if self.outbox.changed.wait(min(0.5, left)):
                        break
                else:
                    stop.wait(min(0.5, left))
        return not self.outbox.pending(self.config.send_raw, self.config.raw_order)

    # -- status -----------------------------------------------------------------
    def status(self) -> dict:
        """The uploader's state for `roughlog status` (no credentials in it)."""
        return upload_status(self.outbox, self.config, state=self._state, reachable=self._reachable,
                             next_try_in_s=max(0.0, self._next_try_monotonic - time.monotonic()))


def upload_status(outbox: Outbox, config: UploadConfig, state: str = "idle",
                  reachable: bool | None = None, next_try_in_s: float | None = None) -> dict:
    """Queue and outcome summary: files, bytes, oldest, last success, last error."""
    ents = outbox.entries()
    pending = order_pending(ents, config.send_raw, config.raw_order)
    held = [e for e in ents if e.state == "queued" and e.kind == "raw" and not config.send_raw]
    oldest = min((e.mtime_ns for e in pending), default=None)
    s = outbox.read_status()
    return {
        "state": state,
        "depot": config.depot,
        "tls_verify": bool(config.verify_tls) if config.base_url.startswith("https") else None,
        "reachable": reachable,
        "queue_files": len(pending),
        "queue_bytes": sum(e.size for e in pending),
        "queue_summary_files": sum(e.kind == "summary" for e in pending),
        "oldest": _utc_iso(oldest / 1e9) if oldest is not None else None,
        "raw_not_sent_files": len(held),
        "uploaded_kept_files": sum(e.state == "uploaded" for e in ents),
        "last_success": s.get("last_success_utc"),
        "last_success_name": s.get("last_success_name"),
        "last_error": s.get("last_error"),
        "last_error_utc": s.get("last_error_utc"),
        "next_try_in_s": None if next_try_in_s is None else round(next_try_in_s, 1),
    }


def _hash_from_headers(resp: http.client.HTTPResponse) -> str | None:
    v = resp.getheader(SHA256_HEADER)
    if v and re.fullmatch(r"[0-9a-fA-F]{64}", v.strip()):
        return v.strip().lower()
    rd = resp.getheader("Repr-Digest")
    if rd:
        m = re.search(r"sha-256=:([A-Za-z0-9+/=]+):", rd)
        if m:
            try:
                return base64.b64decode(m.group(1)).hex()
            except ValueError:
                return None
    return None


def _raise_for_status(what: str, where: str, status: int, reason: str) -> None:
    msg = f"{what} {where}: HTTP {status} {reason}".rstrip()
    if status >= 500 or status in (408, 429):
        # 5xx (incl. 507 Insufficient Storage), timeouts, rate limits: the depot as a whole.
        raise TransportError(msg)
    raise FileRejected(msg)


def _describe(exc: BaseException) -> str:
    if isinstance(exc, ssl.SSLCertVerificationError):
        return f"TLS certificate verification failed: {exc.verify_message or exc.reason}"
    if isinstance(exc, socket.timeout):
        return "timed out"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
