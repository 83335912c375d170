"""A pseudo-terminal pair standing in for a serial device (GPS receiver, USB-CAN adapter).

The emulated device owns the master side; the program under test opens the slave
path (``/dev/pts/N``) exactly as it would open ``/dev/ttyUSB0``. The slave is put in
raw mode at once (no echo, no CR/LF translation: slcan ends its lines with ``\\r``)
and the emulator keeps its own slave descriptor open for the pair's lifetime, so
the master never sees EIO while the program under test closes and reopens the port
(a daemon restart), just as a real device stays plugged in.

Writes never block the emulator for long: a real device whose host stops reading
overruns its small buffer and loses data. `write` waits up to `timeout_s` for room
and reports how many bytes it could not deliver, so the harness counts that loss
separately from the faults it injected on purpose.
"""

from __future__ import annotations

import errno
import os
import select
import termios
import threading
import time
import tty


class PtyPair:
    """One pseudo-terminal: the emulator's master end and the slave's path.

    Attributes
    ----------
    slave_path : str
        The path the program under test opens (e.g. ``/dev/pts/7``).
    bytes_written, bytes_overrun : int
        Bytes delivered to the slave side, and bytes discarded because the reader
        of the slave did not keep up within the write timeout.
    """

    def __init__(self) -> None:
        master_fd, slave_fd = os.openpty()
        # Raw mode on the slave: no echo of what the device writes, no ICRNL
        # turning slcan's '\r' into '\n', no signals from control bytes.
        tty.setraw(slave_fd, termios.TCSANOW)
        os.set_blocking(master_fd, False)
        self._master_fd = master_fd
        self._slave_fd = slave_fd
        self.slave_path = os.ttyname(slave_fd)
        self._write_lock = threading.Lock()
        self.bytes_written = 0
        self.bytes_overrun = 0
        self._closed = False

    @property
    def master_fd(self) -> int:
        return self._master_fd

    def write(self, data: bytes, timeout_s: float = 0.2) -> int:
        """Write `data` to the slave's input; return the number of bytes NOT delivered.

        Waits up to `timeout_s` in total for the reader to make room; what is left
        after that is discarded (counted in `bytes_overrun`), as a device's buffer
        would overrun.
        """
        if self._closed:
            self.bytes_overrun += len(data)
            return len(data)
        view = memoryview(data)
        deadline = time.monotonic() + timeout_s
        with self._write_lock:
            while view:
                try:
                    n = os.write(self._master_fd, view)
                    self.bytes_written += n
                    view = view[n:]
                    continue
                except BlockingIOError:
                    pass
                except OSError as exc:  # EIO when closed under us
                    if exc.errno in (errno.EIO, errno.EBADF):
                        break
                    raise
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    select.select([], [self._master_fd], [], min(left, 0.05))
                except (OSError, ValueError):
                    break
            rest = len(view)
            self.bytes_overrun += rest
            return rest

    def read(self, timeout_s: float = 0.1, max_bytes: int = 65536) -> bytes:
        """What the program under test wrote to the slave (b"" on timeout)."""
        if self._closed:
            time.sleep(min(timeout_s, 0.05))
            return b""
        try:
            ready, _, _ = select.select([self._master_fd], [], [], timeout_s)
        except (OSError, ValueError):
            return b""
        if not ready:
            return b""
        try:
            return os.read(self._master_fd, max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EBADF):
                time.sleep(0.01)
                return b""
            raise

    def discard_pending(self) -> None:
        """Drop what the slave side has not read yet (a device being reset)."""
        try:
            termios.tcflush(self._slave_fd, termios.TCIFLUSH)
        except OSError:
            pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self._master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "PtyPair":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["PtyPair"]
