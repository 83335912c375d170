"""A real small filesystem for disk-full tests: a tmpfs the test mounts (root), filled with dd.

tmpfs gives the kernel's real ENOSPC at write(2) once its ``size=`` blocks are used,
and at open(O_CREAT) once its ``nr_inodes=`` are: the two places a full disk hits a
writer. fsync, rename and close do not fail on tmpfs (docs/operations.md, "faults we test").
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def small_tmpfs(mountpoint: Path, size_bytes: int, nr_inodes: int | None = None) -> Iterator[Path]:
    """Mount a tmpfs of `size_bytes` at `mountpoint` for the duration; unmount (lazily) after."""
    mountpoint.mkdir(parents=True, exist_ok=True)
    opts = f"size={size_bytes}" + (f",nr_inodes={nr_inodes}" if nr_inodes else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(mountpoint)], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise AssertionError(f"cannot mount a tmpfs at {mountpoint} (the disk-full tests need root): {r.stderr}")
    try:
        yield mountpoint
    finally:
        subprocess.run(["umount", "-l", str(mountpoint)], capture_output=True, check=False)


def dd_fill(path: Path) -> int:
    """`dd` zeros into `path` (appending) until the filesystem is full; the bytes it wrote."""
    before = path.stat().st_size if path.exists() else 0
    subprocess.run(["dd", "if=/dev/zero", f"of={path}", "bs=4k", "oflag=append", "conv=notrunc"],
                   capture_output=True, check=False)
    return (path.stat().st_size if path.exists() else 0) - before


class DiskHog:
    """Keeps a filesystem 100 % full while on: re-runs dd whenever space appears (what the daemon's
    quota deletes to make room is taken again, so no room is left at all), until `free()`."""

    def __init__(self, directory: Path) -> None:
        self.path = directory / "hog.fill"
        self._on = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="disk-hog", daemon=True)
        self._thread.start()
        self.fills = 0

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                if self._on.is_set() and os.statvfs(self.path.parent).f_bavail > 0:
                    dd_fill(self.path)
                    self.fills += 1
            self._stop.wait(0.02)

    def fill(self) -> None:
        with self._lock:
            dd_fill(self.path)
            self._on.set()

    def free(self) -> None:
        with self._lock:
            self._on.clear()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def close(self) -> None:
        self.free()
        self._stop.set()
        self._thread.join(5)
