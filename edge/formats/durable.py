"""Durable writes: files and renames that survive a power cut (one helper, one error policy).

A rename or a new file is on the disk after a power cut only once the directory
that holds it has been fsynced; a file's bytes only once the file has. The
vehicle loses power without warning (docs/operations.md), so everything the
daemon and the uploader must not lose goes through these functions:

- `fsync_file(path)`, `fsync_dir(path)`;
- `replace_durably(tmp, final)`: fsync `tmp`, rename it over `final`, fsync the
  directory (the old or the new content survives, never a torn one);
- `atomic_write_bytes(path, data)` / `atomic_write_json(path, obj)`: a temporary
  file in the same directory, then `replace_durably`.

Error policy (the same everywhere): a failure raises `OSError` and the caller
decides (the daemon's storage thread counts and logs it, the uploader backs off);
nothing here swallows an error. The one exception is a filesystem that cannot
fsync a directory at all (``EINVAL``/``ENOTSUP``, e.g. some network or FUSE
filesystems): there is nothing more to be done, so `fsync_dir` returns.
"""

from __future__ import annotations

import errno
import json
import os
import threading
from pathlib import Path
from typing import Any

#: errno values of a filesystem that does not support fsync on a directory
_NO_DIR_FSYNC = frozenset({errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP})

PathLike = str | os.PathLike[str]


def fsync_file(path: PathLike) -> None:
    """fsync the file at `path` (its bytes and size reach the disk). Raises OSError."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: PathLike) -> None:
    """fsync the directory `path`, so that a rename, a new or a removed file in it
    survives a power cut. Raises OSError (a missing directory, EIO), except where
    the filesystem does not support fsync on directories."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in _NO_DIR_FSYNC:
            raise
    finally:
        os.close(fd)


def replace_durably(tmp: PathLike, final: PathLike) -> None:
    """fsync `tmp`, rename it over `final` (atomic on POSIX), fsync their directory."""
    fsync_file(tmp)
    os.replace(tmp, final)
    fsync_dir(Path(final).parent)


def atomic_write_bytes(path: PathLike, data: bytes, mode: int = 0o600) -> None:
    """Write `data` to `path` so that a power cut leaves the old or the new file, whole.

    A temporary file beside it (same directory, so the rename stays on one
    filesystem), written and fsynced, renamed over `path`, the directory fsynced.
    The temporary file is removed when a step before the rename fails."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: PathLike, obj: Any) -> None:
    """`atomic_write_bytes` of `obj` as indented, key-sorted JSON and a newline."""
    atomic_write_bytes(path, (json.dumps(obj, sort_keys=True, indent=1) + "\n").encode())


__all__ = ["atomic_write_bytes", "atomic_write_json", "fsync_dir", "fsync_file", "replace_durably"]
