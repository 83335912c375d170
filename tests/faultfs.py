"""A real filesystem that fails on command: a FUSE passthrough that returns EIO (or any errno).

tmpfs gives real ENOSPC but never fails fsync, rename or close (tests/fs_helpers.py). This
filesystem passes every call through to a backing directory and, while a rule says so,
fails the named operation on matching paths with the errno given, as a dying disk or a
failing SD card does: the kernel hands our error to the writer's system call (fsync(2),
rename(2), close(2) through FUSE's flush, write(2), open(2)), so the code under test
sees what it would see on real hardware.

Run as ``python -m tests.faultfs BACKING MOUNTPOINT CONTROL``; the rules are read from
the JSON file CONTROL at each call (a list of {"op", "match", "errno"}: op one of
create, open, write, flush, fsync, fsyncdir, rename, unlink, truncate; match a substring
of the path, or of either path for rename; errno a number). `FaultFS` (a context
manager) mounts it, sets and clears rules, counts the failures it made, and unmounts.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


class _Rules:
    def __init__(self, control: str) -> None:
        self.control = control
        self._mtime: float | None = None
        self.rules: list[dict] = []

    def check(self, op: str, *paths: str) -> None:
        from fuse import FuseOSError

        try:
            st = os.stat(self.control)
        except FileNotFoundError:
            self.rules, self._mtime = [], None
            return
        if st.st_mtime_ns != self._mtime:
            with open(self.control) as f:
                self.rules = json.load(f)
            self._mtime = st.st_mtime_ns
        for r in self.rules:
            if r["op"] == op and any(r["match"] in p for p in paths):
                with open(self.control + ".count", "a") as f:
                    f.write(f"{op} {paths[0]}\n")
                raise FuseOSError(int(r["errno"]))


def _operations(backing: str, control: str) -> Any:
    from fuse import FuseOSError, Operations

    rules = _Rules(control)

    class Passthrough(Operations):
        def _p(self, path: str) -> str:
            return os.path.join(backing, path.lstrip("/"))

        def __call__(self, op: str, *args: Any) -> Any:
            try:
                return super().__call__(op, *args)
            except OSError as exc:
                if isinstance(exc, FuseOSError):
                    raise
                raise FuseOSError(exc.errno or errno.EIO) from None

        def getattr(self, path: str, fh: Any = None) -> dict:
            st = os.lstat(self._p(path))
            return {k: getattr(st, k) for k in ("st_atime", "st_ctime", "st_gid", "st_mode", "st_mtime",
                                                "st_nlink", "st_size", "st_uid", "st_blocks")}

        def readdir(self, path: str, fh: Any) -> list[str]:
            return [".", "..", *os.listdir(self._p(path))]

        def statfs(self, path: str) -> dict:
            sv = os.statvfs(self._p(path))
            return {k: getattr(sv, k) for k in ("f_bavail", "f_bfree", "f_blocks", "f_bsize", "f_favail",
                                                "f_ffree", "f_files", "f_flag", "f_frsize", "f_namemax")}

        def mkdir(self, path: str, mode: int) -> None:
            os.mkdir(self._p(path), mode)

        def rmdir(self, path: str) -> None:
            os.rmdir(self._p(path))

        def chmod(self, path: str, mode: int) -> None:
            os.chmod(self._p(path), mode)

        def utimens(self, path: str, times: Any = None) -> None:
            os.utime(self._p(path), times)

        def create(self, path: str, mode: int, fi: Any = None) -> int:
            rules.check("create", path)
            return os.open(self._p(path), os.O_RDWR | os.O_CREAT | os.O_TRUNC, mode)

        def open(self, path: str, flags: int) -> int:
            rules.check("open", path)
            return os.open(self._p(path), flags)

        def read(self, path: str, size: int, offset: int, fh: int) -> bytes:
            return os.pread(fh, size, offset)

        def write(self, path: str, data: bytes, offset: int, fh: int) -> int:
            rules.check("write", path)
            return os.pwrite(fh, data, offset)

        def truncate(self, path: str, length: int, fh: Any = None) -> None:
            rules.check("truncate", path)
            if fh is not None:
                os.ftruncate(fh, length)
            else:
                os.truncate(self._p(path), length)

        def flush(self, path: str, fh: int) -> None:
            rules.check("flush", path)  # what close(2) returns

        def fsync(self, path: str, datasync: int, fh: int) -> None:
            rules.check("fsync", path)
            os.fsync(fh)

        def fsyncdir(self, path: str, datasync: int, fh: Any) -> None:
            rules.check("fsyncdir", path)

        def release(self, path: str, fh: int) -> None:
            os.close(fh)

        def rename(self, old: str, new: str) -> None:
            rules.check("rename", old, new)
            os.rename(self._p(old), self._p(new))

        def unlink(self, path: str) -> None:
            rules.check("unlink", path)
            os.unlink(self._p(path))

        def link(self, target: str, source: str) -> None:
            os.link(self._p(source), self._p(target))

    return Passthrough()


class FaultFS:
    """Mount the fault filesystem over `backing` at `mountpoint` for a with-block."""

    def __init__(self, backing: Path, mountpoint: Path) -> None:
        self.backing, self.mountpoint = Path(backing), Path(mountpoint)
        self.control = self.backing.parent / (self.backing.name + ".rules.json")
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> "FaultFS":
        self.backing.mkdir(parents=True, exist_ok=True)
        self.mountpoint.mkdir(parents=True, exist_ok=True)
        self.clear()
        root = Path(__file__).resolve().parents[1]
        self._proc = subprocess.Popen([sys.executable, "-m", "tests.faultfs", str(self.backing),
                                       str(self.mountpoint), str(self.control)], cwd=root,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        t_end = time.monotonic() + 30.0
        while not os.path.ismount(self.mountpoint):
            if self._proc.poll() is not None or time.monotonic() > t_end:
                err = self._proc.stderr.read().decode() if self._proc.stderr and self._proc.poll() is not None else ""
                self.__exit__(None, None, None)
                raise AssertionError(f"the fault filesystem did not mount at {self.mountpoint} "
                                     f"(needs /dev/fuse, fusermount and fusepy): {err}")
            time.sleep(0.02)
        return self

    def fail(self, op: str, match: str, err: int = errno.EIO) -> None:
        """From now on, `op` on paths containing `match` fails with `err` (added to the rules)."""
        rules = json.loads(self.control.read_text()) if self.control.exists() else []
        rules.append({"op": op, "match": match, "errno": int(err)})
        self._write(rules)

    def clear(self) -> None:
        self._write([])

    def _write(self, rules: list) -> None:
        tmp = self.control.with_suffix(".tmp")
        tmp.write_text(json.dumps(rules))
        os.replace(tmp, self.control)
        # the filesystem re-reads on a changed mtime: make each change visible at once
        ns = time.time_ns()
        os.utime(self.control, ns=(ns, ns))

    def failures(self) -> list[str]:
        """The calls failed so far, "op path" each."""
        p = Path(str(self.control) + ".count")
        return p.read_text().splitlines() if p.exists() else []

    def __exit__(self, *exc: Any) -> None:
        subprocess.run(["fusermount", "-u", "-z", str(self.mountpoint)], capture_output=True, check=False)
        if self._proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(10)
            if self._proc.poll() is None:
                self._proc.kill()
                self._proc.wait(5)
            if self._proc.stderr:
                self._proc.stderr.close()
            self._proc = None


def main(argv: list[str]) -> int:
    from fuse import FUSE

    backing, mountpoint, control = argv
    # no attribute or entry caching: every call reaches us, so a rule takes effect at once
    FUSE(_operations(os.path.abspath(backing), os.path.abspath(control)), mountpoint, foreground=True,
         nothreads=True, attr_timeout=0, entry_timeout=0, negative_timeout=0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
