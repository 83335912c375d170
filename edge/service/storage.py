"""The daemon's storage: rotated raw MCAP, the summaries store, recovery, disk quota.

Layout under the data directory::

    raw/<run_id>-<index>.mcap            closed raw recordings (valid MCAP, offered to upload)
    raw/<run_id>-<index>.mcap.partial    the recording being written
    summaries/<run_id>-<index>.jsonl     closed summaries files (offered to upload)
    summaries/<run_id>-<index>.jsonl.partial  the summaries file being appended to
    summaries/torn/                      torn last lines set aside at start (never deleted)

Power cuts. A ``.partial`` raw file at start was cut: everything of its complete
chunks is read back through `edge.rawlog.RawReader` (the torn-file path of the
mcap reader) and written again with `edge.rawlog.RawWriter` into a valid MCAP
(``<name>.mcap``, its metadata's ``extra.recovered`` saying from what), which is
fsynced and renamed into place *before* the ``.partial`` is removed; a cut during
the recovery leaves the ``.partial`` in place to be recovered at the next start.
A ``.partial`` summaries file is checked line by line: a torn last line (no
newline, or not JSON) is written to ``summaries/torn/`` and reported, the file is
truncated to its complete lines, fsynced and closed.

Summaries are appended one line per record and fsynced at once (a record is the
product of 22 m of track: it is never left in a page cache). A record whose key
(run_id, vehicle_id, channel, section, time_start_utc) is already stored is not
written again, across restarts too: the keys of the most recent records are read
back at start (a bounded window, so memory stays fixed).

Quota. The data directory may hold at most ``quota_bytes``; raw recordings may
use at most ``quota_bytes - reserve_bytes`` of it, and the filesystem must keep
``reserve_bytes`` free, so the reserve is what summaries can always still use.
Over the limit, closed raw files are deleted oldest first, those already uploaded
before the rest. Summaries are never deleted here (the uploader deletes them
after a confirmed upload, per its retention). When no raw file is left to delete,
raw recording pauses (``raw_recording`` False, reported in the status and the log)
while derivation and summaries go on; it resumes when space is back.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from edge.formats import rawlog
from edge.core.utc import utc_now_iso
from edge.formats.durable import fsync_dir, replace_durably
from edge.service.config import StorageConfig, check_identifier

RAW_SUFFIX = ".mcap"
SUMMARY_SUFFIX = ".jsonl"
PARTIAL = ".partial"
RECOVERING = ".recovering"
DEDUP_WINDOW = 4096  # record keys remembered for the no-duplicates rule (hours of sections at 4 channels)

_NAME_RE = re.compile(r"^(?P<run>.+)-(?P<index>\d{5})$")


def record_key(record: dict) -> int:
    """The identity of a summary record, (run_id, vehicle_id, channel, section, time_start_utc), as a
    64-bit digest: a fixed few bytes per remembered record whatever the ids' lengths."""
    text = json.dumps([record.get("run_id"), record.get("vehicle_id"), record.get("channel"), record.get("section"),
                       record.get("time_start_utc")], separators=(",", ":"))
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little")


# ---------------------------------------------------------------------------
# Recovery at start


@dataclass(frozen=True)
class RecoveryReport:
    """What start-up recovery did with one file left unfinished."""

    path: str
    kind: str  # "raw" | "summaries"
    result: str  # "recovered" | "empty" | "closed" | "failed"
    messages: int = 0
    lines: int = 0
    torn: bool = False
    detail: str = ""
    output: str | None = None

    def describe(self) -> str:
        if self.kind == "raw":
            what = f"{self.messages} messages kept" + (f", torn end: {self.detail}" if self.torn or self.detail else "")
        else:
            what = f"{self.lines} records kept" + (f", torn last line set aside in {self.detail}" if self.torn else "")
        return f"recovery: {self.kind} file {self.path}: {self.result} ({what})" + (
            f" -> {self.output}" if self.output else "")


def recover_raw_file(partial: Path, compression: str = "zstd", chunk_size_bytes: int = 256 * 1024) -> RecoveryReport:
    """Rewrite a torn raw recording into a valid MCAP next to it, then remove the original.

    Everything `RawReader` yields (all complete chunks) is kept, in file order.
    """
    final = partial.with_name(partial.name[: -len(PARTIAL)])
    tmp = partial.with_name(final.name + RECOVERING)
    reader = rawlog.RawReader(partial)
    items = iter(reader)
    try:
        first = next(items)
    except (rawlog.RawFormatError, StopIteration) as exc:
        # Torn before its metadata record was flushed: nothing measured is in it.
        size = partial.stat().st_size
        partial.unlink()
        fsync_dir(partial.parent)
        return RecoveryReport(str(partial), "raw", "empty", detail=f"{size} bytes, no complete chunk ({exc})")
    meta = reader.metadata if reader.metadata is not None else first
    meta = dataclasses.replace(meta, extra={**dict(meta.extra), "recovered": {
        "from": partial.name, "recovered_utc": utc_now_iso()}})
    n = 0
    writer = rawlog.RawWriter(tmp, meta, chunk_size_bytes=chunk_size_bytes, flush_interval_s=None,
                              fsync_interval_s=None, compression=compression)
    try:
        for item in items:
            writer.write_item(item)
            n += 1
    finally:
        writer.close()
    replace_durably(tmp, final)
    partial.unlink()
    fsync_dir(partial.parent)
    return RecoveryReport(str(partial), "raw", "recovered", messages=n, torn=reader.torn, detail=reader.error or "",
                          output=str(final))


def recover_summaries_file(partial: Path, torn_dir: Path) -> RecoveryReport:
    """Close a summaries file left open by a cut: keep its complete lines, set a torn last line aside.

    A line is complete when it ends in a newline and parses as JSON; anything else
    (the tail a cut left without its newline, in practice) is written to
    `torn_dir` and reported, never silently dropped.
    """
    final = partial.with_name(partial.name[: -len(PARTIAL)])
    data = partial.read_bytes()
    pieces = data.split(b"\n")
    complete, tail = pieces[:-1], pieces[-1]  # `tail` is what follows the last newline
    kept: list[bytes] = []
    torn: list[bytes] = [tail] if tail.strip() else []
    for line in complete:
        if not line.strip():
            continue
        (kept if _is_json(line) else torn).append(line)
    torn_path = None
    if torn:
        torn_dir.mkdir(parents=True, exist_ok=True)
        torn_path = torn_dir / f"{final.name}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.torn"
        _write_synced(torn_path, b"\n".join(torn) + b"\n")
        fsync_dir(torn_dir)
        tmp = partial.with_name(final.name + RECOVERING)
        _write_synced(tmp, b"".join(line + b"\n" for line in kept))
        os.replace(tmp, partial)
    if not kept:
        partial.unlink()
        fsync_dir(partial.parent)
        return RecoveryReport(str(partial), "summaries", "empty", torn=bool(torn),
                              detail=str(torn_path) if torn_path else "")
    os.replace(partial, final)
    fsync_dir(final.parent)
    return RecoveryReport(str(partial), "summaries", "closed", lines=len(kept), torn=bool(torn),
                          detail=str(torn_path) if torn_path else "", output=str(final))


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _is_json(line: bytes) -> bool:
    try:
        json.loads(line)
        return True
    except ValueError:
        return False


def recover_data_dir(config: StorageConfig) -> list[RecoveryReport]:
    """Recover every file a power cut left unfinished under the data directory."""
    reports: list[RecoveryReport] = []
    raw_dir, sum_dir = config.raw_dir, config.summaries_dir
    for d in (raw_dir, sum_dir):
        for tmp in sorted(d.glob(f"*{RECOVERING}")):
            # a recovery cut short: its source .partial is still there, redo it
            tmp.unlink()
    for partial in sorted(raw_dir.glob(f"*{RAW_SUFFIX}{PARTIAL}")):
        try:
            reports.append(recover_raw_file(partial, config.compression, config.chunk_size_bytes))
        except (OSError, rawlog.RawFormatError) as exc:
            reports.append(RecoveryReport(str(partial), "raw", "failed", detail=str(exc)))
    for partial in sorted(sum_dir.glob(f"*{SUMMARY_SUFFIX}{PARTIAL}")):
        try:
            reports.append(recover_summaries_file(partial, sum_dir / "torn"))
        except OSError as exc:
            reports.append(RecoveryReport(str(partial), "summaries", "failed", detail=str(exc)))
    return reports


# ---------------------------------------------------------------------------
# Summaries


class SummaryStore:
    """Append-only JSON Lines of section records, fsynced per record, deduplicated by key."""

    def __init__(self, directory: Path, run_id: str, on_closed: Callable[[Path], None] | None = None) -> None:
        self.run_id = check_identifier("run_id", run_id)  # it becomes the file names
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.on_closed = on_closed
        # the newest DEDUP_WINDOW keys in a ring allocated once (fixed memory from the
        # start; a set and a deque would grow for hours until the window is full)
        self._keys = np.zeros(DEDUP_WINDOW, dtype=np.uint64)
        self._keys.fill(0)  # resident now, not page by page as it fills
        self._n_keys = 0
        self._next_key = 0
        self._load_recent_keys()
        self._index = _next_index(self.directory, run_id, (SUMMARY_SUFFIX, SUMMARY_SUFFIX + PARTIAL))
        self._fd: int | None = None
        self._path: Path | None = None
        self._size = 0  # bytes of complete, fsynced lines in the open file
        self._damaged: list[Path] = []
        self._unrenamed: list[Path] = []
        self.damaged_files = 0
        self.written = 0
        self.duplicates = 0
        self.bytes_written = 0

    def _remember(self, key: int) -> None:
        self._keys[self._next_key] = key
        self._next_key = (self._next_key + 1) % DEDUP_WINDOW
        self._n_keys = min(self._n_keys + 1, DEDUP_WINDOW)

    def _known(self, key: int) -> bool:
        return bool(np.any(self._keys[:self._n_keys] == np.uint64(key)))

    def _load_recent_keys(self) -> None:
        files = sorted(self.directory.glob(f"*{SUMMARY_SUFFIX}"), key=lambda p: p.stat().st_mtime)
        recent: collections.deque = collections.deque(maxlen=DEDUP_WINDOW)
        for path in files[-50:]:  # the newest files hold the newest keys; older ones cannot recur
            try:
                with open(path, "rb") as f:
                    for line in f:
                        try:
                            recent.append(record_key(json.loads(line)))
                        except (ValueError, AttributeError):
                            continue
            except OSError:
                continue
        for key in recent:
            self._remember(key)

    @property
    def path(self) -> Path | None:
        return self._path

    @property
    def damaged(self) -> list[Path]:
        """Files set aside because a failed write could not be undone (repaired when the disk lets us)."""
        return list(self._damaged)

    def _open(self) -> None:
        name = f"{self.run_id}-{self._index:05d}{SUMMARY_SUFFIX}{PARTIAL}"
        path = self.directory / name
        # unbuffered: a failed write leaves nothing in a Python buffer to be written again later
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644)
        self._fd, self._path = fd, path
        self._size = os.fstat(fd).st_size
        fsync_dir(self.directory)

    def append(self, record: dict) -> bool:
        """Append one record (fsynced before returning); False if its key was already stored.

        All or nothing: an `OSError` (ENOSPC, EIO at open, write or fsync) is raised
        only after the file is cut back to its last complete line, so the caller may
        retry the same record later without a duplicate or a torn line. If even the
        cut fails, the file is set aside (`damaged`: closed by `recover_summaries_file`
        once the disk allows, never offered while torn) and the next append opens a
        new file.
        """
        key = record_key(record)
        if self._known(key):
            self.duplicates += 1
            return False
        line = (json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n").encode()
        if self._fd is None:
            self._index_in_use()
            self._open()
        assert self._fd is not None
        try:
            view = memoryview(line)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError:
            self._undo()
            raise
        self._size += len(line)
        self._remember(key)
        self.written += 1
        self.bytes_written += len(line)
        if self._damaged or self._unrenamed:
            self.repair()
        return True

    def _index_in_use(self) -> None:
        # a file set aside keeps its name; never append to it again
        while any(p.name.startswith(f"{self.run_id}-{self._index:05d}{SUMMARY_SUFFIX}")
                  for p in (*self._damaged, *self._unrenamed)):
            self._index += 1

    def _undo(self) -> None:
        """Cut the open file back to its last complete line after a failed append."""
        fd = self._fd
        assert fd is not None and self._path is not None
        try:
            os.ftruncate(fd, self._size)
            os.fsync(fd)
            return
        except OSError:
            pass
        self.damaged_files += 1
        self._damaged.append(self._path)
        self._fd, self._path = None, None
        self._index += 1
        try:
            os.close(fd)
        except OSError:
            pass

    def repair(self) -> list[RecoveryReport]:
        """Close the files set aside by failed writes or renames, if the disk now lets us."""
        reports = []
        for path in list(self._damaged):
            try:
                report = recover_summaries_file(path, self.directory / "torn")
            except OSError:
                continue
            self._damaged.remove(path)
            reports.append(report)
            if report.output and self.on_closed is not None:
                self.on_closed(Path(report.output))
        for path in list(self._unrenamed):
            final = path.with_name(path.name[: -len(PARTIAL)])
            try:
                os.replace(path, final)
                fsync_dir(self.directory)
            except OSError:
                continue
            self._unrenamed.remove(path)
            if self.on_closed is not None:
                self.on_closed(final)
        return reports

    def rotate(self) -> Path | None:
        """Close the current file (rename to .jsonl) and hand it to `on_closed`; the next append opens a new one.

        Every line in it is complete and fsynced (`append`); a failed rename keeps the
        ``.partial`` aside and retries at the next `repair` (never appended to again).
        """
        if self._damaged or self._unrenamed:
            self.repair()
        if self._fd is None:
            return None
        fd, path = self._fd, self._path
        assert path is not None
        self._fd, self._path = None, None
        self._index += 1
        try:
            os.close(fd)
        except OSError:
            pass  # Linux frees the descriptor whatever close says; the data was fsynced line by line
        final = path.with_name(path.name[: -len(PARTIAL)])
        try:
            os.replace(path, final)
            fsync_dir(self.directory)
        except OSError:
            self._unrenamed.append(path)
            raise
        if self.on_closed is not None:
            self.on_closed(final)
        return final

    def close(self) -> Path | None:
        return self.rotate()


def _next_index(directory: Path, run_id: str, suffixes: Iterable[str]) -> int:
    highest = -1
    for p in directory.iterdir():
        for suffix in suffixes:
            if p.name.endswith(suffix):
                m = _NAME_RE.match(p.name[: -len(suffix)])
                if m and m.group("run") == run_id:
                    highest = max(highest, int(m.group("index")))
    return highest + 1


# ---------------------------------------------------------------------------
# Raw recordings


class RawStore:
    """Raw MCAP recordings rotated by time and size; the open file is ``.partial`` until closed."""

    def __init__(self, config: StorageConfig, run_id: str, metadata: rawlog.RunMetadata,
                 on_closed: Callable[[Path], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.run_id = check_identifier("run_id", run_id)  # it becomes the file names
        self.config = config
        self.directory = config.raw_dir
        self.directory.mkdir(parents=True, exist_ok=True)
        self.metadata = metadata
        self.on_closed = on_closed
        self._clock = clock
        self._index = _next_index(self.directory, run_id, (RAW_SUFFIX, RAW_SUFFIX + PARTIAL))
        self._writer: rawlog.RawWriter | None = None
        self._path: Path | None = None
        self._opened_s = 0.0
        self._broken: list[Path] = []
        self.files_closed = 0
        self.files_abandoned = 0
        self._abandoned_messages: dict[Path, int] = {}
        self.messages_lost = 0  # raw messages written to a file given up and not in its salvaged copy
        self._accepted_done = 0  # messages the writers of closed and given-up files took

    @property
    def messages_accepted(self) -> int:
        """Messages (less the metadata) handed to a writer so far, in every file of the run: a
        message taken before a write error is the given-up file's to account for (its
        salvaged copy, or `messages_lost`), not the caller's to count as skipped."""
        current = max(0, self._writer.messages_written - 1) if self._writer is not None else 0
        return self._accepted_done + current

    @property
    def path(self) -> Path | None:
        return self._path

    @property
    def current_bytes(self) -> int:
        return self._writer.bytes_written if self._writer is not None else 0

    def writer(self) -> rawlog.RawWriter:
        """The open writer, rotating first when the current file is old or big enough."""
        if self._writer is not None:
            age_s = self._clock() - self._opened_s
            if age_s >= self.config.rotate_interval_s or self._writer.bytes_written >= self.config.rotate_size_bytes:
                self.rotate()
        if self._writer is None:
            name = f"{self.run_id}-{self._index:05d}{RAW_SUFFIX}{PARTIAL}"
            self._path = self.directory / name
            meta = dataclasses.replace(self.metadata, file_index=self._index,
                                       start_utc=utc_now_iso())
            try:
                self._writer = rawlog.RawWriter(self._path, meta, chunk_size_bytes=self.config.chunk_size_bytes,
                                                flush_interval_s=self.config.fsync_interval_s,
                                                fsync_interval_s=self.config.fsync_interval_s,
                                                compression=self.config.compression, clock=self._clock)
            except OSError:
                # ENOSPC/EIO at open or writing the header: nothing measured is in it yet
                path, self._path = self._path, None
                try:
                    path.unlink()
                except OSError:
                    pass
                raise
            fsync_dir(self.directory)
            self._opened_s = self._clock()
        return self._writer

    def sync(self) -> None:
        """Flush and fsync the open file if its interval is due (the writer checks on each write too)."""
        if self._writer is not None:
            self._writer._maybe_sync()

    def rotate(self) -> Path | None:
        """Close the open file into a valid MCAP (footer written, renamed to ``.mcap``) and offer it.

        If closing fails (ENOSPC/EIO writing the last chunk or the footer) the file
        is not renamed: a torn file is never offered as closed. It is set aside
        (`abandon`) and rewritten by `salvage` when the disk lets us.
        """
        if self._writer is None:
            return None
        writer, path = self._writer, self._path
        assert path is not None
        try:
            writer.close()
        except (OSError, rawlog.RawFormatError):
            self.abandon()
            raise
        self._accepted_done += max(0, writer.messages_written - 1)
        self._writer = None
        self._path = None
        self._index += 1
        final = path.with_name(path.name[: -len(PARTIAL)])
        try:
            os.replace(path, final)
            fsync_dir(self.directory)
        except OSError:
            self._broken.append(path)  # complete but unrenamed: salvage rewrites it
            raise
        self.files_closed += 1
        if self.on_closed is not None:
            self.on_closed(final)
        return final

    def close(self) -> Path | None:
        return self.rotate()

    @property
    def broken(self) -> list[Path]:
        """``.partial`` files given up after a failed write, waiting for `salvage`."""
        return list(self._broken)

    def abandon(self) -> Path | None:
        """Give up the open file after a failed write: drop its writer (its buffered chunk is lost
        with it) and keep the ``.partial`` for `salvage`; the next `writer()` opens a new file.

        The writer's state after a failed write is unknown (the mcap writer may have
        written part of a record), so it is never written to again.
        """
        writer, path = self._writer, self._path
        if writer is None or path is None:
            return None
        self._writer, self._path = None, None
        self._index += 1
        self.files_abandoned += 1
        raw_file = getattr(writer, "_file", None)
        if raw_file is not None:
            # close the descriptor under Python's buffer first: what is still buffered never
            # reached the disk and must not land there later (the accounting says it is lost)
            for closer in (getattr(getattr(raw_file, "raw", None), "close", None), raw_file.close):
                if closer is not None:
                    try:
                        closer()
                    except (OSError, ValueError):
                        pass
        self._broken.append(path)
        self._abandoned_messages[path] = max(0, writer.messages_written - 1)  # less its metadata message
        self._accepted_done += self._abandoned_messages[path]
        return path

    def salvage(self) -> list[RecoveryReport]:
        """Rewrite the abandoned files into valid MCAP (`recover_raw_file`) and offer them.

        A file that cannot be rewritten yet (the disk is still full) stays for the next call.
        """
        reports = []
        for path in list(self._broken):
            final = path.with_name(path.name[: -len(PARTIAL)])
            if not path.exists():
                self._broken.remove(path)
                continue
            try:
                report = recover_raw_file(path, self.config.compression, self.config.chunk_size_bytes)
            except (OSError, rawlog.RawFormatError) as exc:
                tmp = path.with_name(final.name + RECOVERING)
                try:
                    tmp.unlink()
                except OSError:
                    pass
                reports.append(RecoveryReport(str(path), "raw", "failed", detail=str(exc)))
                continue
            self._broken.remove(path)
            reports.append(report)
            written = self._abandoned_messages.pop(path, None)
            if written is not None:
                # the chunk the writer still held when the write failed is gone: say how much
                self.messages_lost += max(0, written - report.messages)
            if report.output:
                self.files_closed += 1
                if self.on_closed is not None:
                    self.on_closed(Path(report.output))
        return reports


# ---------------------------------------------------------------------------
# Quota


@dataclass
class DiskState:
    used_bytes: int = 0
    raw_bytes: int = 0
    summaries_bytes: int = 0
    fs_free_bytes: int = 0
    raw_recording: bool = True
    raw_deleted: int = 0
    raw_deleted_bytes: int = 0
    full_events: int = 0


class Quota:
    """Keeps the data directory within its quota and the filesystem above its reserve.

    Parameters:
        config: the storage configuration (quota_bytes, reserve_bytes).
        is_uploaded: tells whether a closed raw file has been uploaded (the outbox
            knows); uploaded files are deleted first.
        log: where to say what was deleted and when recording pauses/resumes.
    """

    def __init__(self, config: StorageConfig, is_uploaded: Callable[[Path], bool] = lambda p: False,
                 log: Callable[[str], None] = print, on_deleted: Callable[[Path], None] | None = None) -> None:
        self.config = config
        self.is_uploaded = is_uploaded
        self.log = log
        self.on_deleted = on_deleted
        self.state = DiskState()

    @staticmethod
    def _size(paths: Iterable[Path]) -> int:
        total = 0
        for p in paths:
            try:
                total += p.stat().st_size
            except OSError:
                pass
        return total

    def measure(self, open_raw: Path | None = None, open_raw_pending: int = 0) -> DiskState:
        raw_files = list(self.config.raw_dir.glob("*")) if self.config.raw_dir.exists() else []
        raw = self._size(p for p in raw_files if p.is_file()) + open_raw_pending
        summaries = self._size(p for p in self.config.summaries_dir.rglob("*") if p.is_file()) \
            if self.config.summaries_dir.exists() else 0
        self.state.raw_bytes = raw
        self.state.summaries_bytes = summaries
        self.state.used_bytes = raw + summaries
        try:
            self.state.fs_free_bytes = shutil.disk_usage(self.config.data_dir).free
        except OSError:
            self.state.fs_free_bytes = 0
        return self.state

    def _over(self, margin_bytes: int) -> bool:
        s, c = self.state, self.config
        return (s.used_bytes + margin_bytes > c.quota_bytes - c.reserve_bytes
                or s.fs_free_bytes - margin_bytes < c.reserve_bytes)

    def enforce(self, open_raw: Path | None = None, margin_bytes: int = 0) -> bool:
        """Delete closed raw files until within limits; return whether raw recording may go on.

        `margin_bytes` is room wanted for what is about to be written (the next
        chunk); `open_raw` the file being written (never deleted).
        """
        self.measure()
        if not self._over(margin_bytes):
            self._set_recording(True)
            return True
        candidates = [p for p in self.config.raw_dir.glob(f"*{RAW_SUFFIX}") if p != open_raw]
        # uploaded first, then oldest first (names carry run id and index; mtime orders runs)
        candidates.sort(key=lambda p: (not self._uploaded(p), _mtime(p), p.name))
        for p in candidates:
            if not self._over(margin_bytes):
                break
            try:
                size = p.stat().st_size
                p.unlink()
            except OSError:
                continue
            self.state.raw_deleted += 1
            self.state.raw_deleted_bytes += size
            self.state.used_bytes -= size
            self.state.raw_bytes -= size
            self.state.fs_free_bytes += size
            self.log(f"storage: disk quota: deleted raw file {p.name} ({size} bytes"
                     f"{', uploaded' if self._uploaded(p) else ', NOT uploaded'})")
            if self.on_deleted is not None:
                self.on_deleted(p)
        ok = not self._over(margin_bytes)
        self._set_recording(ok)
        return ok

    def _uploaded(self, p: Path) -> bool:
        try:
            return bool(self.is_uploaded(p))
        except Exception:  # noqa: BLE001 - the outbox failing to answer must not stop the quota
            return False

    def _set_recording(self, ok: bool) -> None:
        if ok == self.state.raw_recording:
            return
        self.state.raw_recording = ok
        if ok:
            self.log("storage: space is back: raw recording resumes")
        else:
            self.state.full_events += 1
            self.log(f"storage: DISK FULL (quota {self.config.quota_bytes} bytes, reserve {self.config.reserve_bytes}"
                     f" bytes, used {self.state.used_bytes}, filesystem free {self.state.fs_free_bytes}): raw recording"
                     f" paused; derivation and summaries go on")


def _mtime(p: Path) -> float:
    try:
        return p.stat().st_mtime
    except OSError:
        return 0.0
