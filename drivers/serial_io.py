"""A serial port read by a thread of its own (pyserial; works on a pseudo-terminal).

`SerialReader` opens the port, reads whatever bytes arrived, hands them with their
`time.monotonic()` receive time to a callback, and on any error (device unplugged,
pty closed) closes and reopens the port with exponential backoff. The callback
must not raise (the readers built on this catch their own decoder errors; an
exception from it is counted in `callback_errors` and the thread goes on).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable


class SerialReader:
    """Read `port` at `baudrate` in a thread; call ``on_bytes(data, rx_monotonic_s)``.

    Parameters
    ----------
    port : str
        Device path (``/dev/ttyUSB0``, a pty slave path) or a pyserial URL.
    baudrate : int
    on_bytes : callable
    read_size : int
        Largest read, bytes.
    backoff_s : (float, float)
        First and largest wait before reopening, s.
    """

    def __init__(self, port: str, baudrate: int, on_bytes: Callable[[bytes, float], None], *,
                 read_size: int = 4096, backoff_s: tuple[float, float] = (0.1, 5.0),
                 name: str = "serial-reader") -> None:
        if int(baudrate) <= 0:
            raise ValueError(f"baudrate must be > 0, got {baudrate!r}")
        self.port = port
        self.baudrate = int(baudrate)
        self.on_bytes = on_bytes
        self.read_size = int(read_size)
        self.backoff_s = backoff_s
        self.bytes_in = 0
        self.opens = 0
        self.errors = 0
        self.callback_errors = 0
        self.last_error: str | None = None
        self.cpu_s = 0.0
        self.is_open = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._ser: Any = None  # a serial.Serial once open (pyserial has no type information)

    def start(self) -> "SerialReader":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)
        self._close()

    def __enter__(self) -> "SerialReader":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _close(self) -> None:
        ser, self._ser = self._ser, None
        self.is_open = False
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - closing a vanished device may fail; it is dropped anyway
                pass

    def _run(self) -> None:
        import serial
        cpu0 = time.thread_time()
        backoff = self.backoff_s[0]
        while not self._stop.is_set():
            self.cpu_s = time.thread_time() - cpu0
            if self._ser is None:
                try:
                    self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=0.1)
                    self.opens += 1
                    self.is_open = True
                except Exception as exc:  # noqa: BLE001 - missing device: retry later
                    self.errors += 1
                    self.last_error = f"open {self.port}: {type(exc).__name__}: {exc}"
                    if self._stop.wait(backoff):
                        break
                    backoff = min(backoff * 2, self.backoff_s[1])
                    continue
            try:
                ser = self._ser
                n = ser.in_waiting
                data = ser.read(min(max(n, 1), self.read_size))
            except Exception as exc:  # noqa: BLE001 - device gone / pty closed
                self.errors += 1
                self.last_error = f"read {self.port}: {type(exc).__name__}: {exc}"
                self._close()
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2, self.backoff_s[1])
                continue
            if not data:
                continue
            backoff = self.backoff_s[0]
            now = time.monotonic()
            self.bytes_in += len(data)
            try:
                self.on_bytes(data, now)
            except Exception as exc:  # noqa: BLE001 - never let a handler bug stop the reader
                self.callback_errors += 1
                self.last_error = f"handler: {type(exc).__name__}: {exc}"
        self.cpu_s = time.thread_time() - cpu0
        self._close()


__all__ = ["SerialReader"]
