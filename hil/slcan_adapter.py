"""An emulated USB-CAN adapter speaking slcan (the Lawicel serial-line CAN protocol) on a pty.

The program under test opens ``adapter.slave_path`` with python-can's ``slcan``
interface exactly as it would open ``/dev/ttyACM0`` of a CANable/USBtin/Lawicel
adapter; the emulated ADC sends its frames on ``adapter.bus`` (a python-can bus
object standing for the adapter's CAN side), and the adapter forwards them to the
host as ``t``/``T``/``d``/``D``/``b``/``B``/``r``/``R`` lines, but only while the
channel is open (after the host's ``O`` or ``L``, until its ``C``) — a real
adapter delivers nothing while closed.

Host commands answered (``\\r`` = OK, ``\\a`` = error), as the Lawicel/CANable
firmware does and as python-can's `slcanBus` sends them:
``S0``–``S8`` (bit rate), ``sxxyy`` (BTR), ``Y2``/``Y5`` (FD data rate), empty
command (python-can sends one when there is no data bit rate), ``O`` open, ``L``
listen-only, ``C`` close, ``V`` (``V1013``), ``v`` (``vSTM32``), ``N`` (serial
``NHIL1``), ``F`` status flags (``F00``), ``Z0``/``Z1`` timestamps (appended as 4
hex digits of ms when on), ``M``/``m`` acceptance (ignored), ``X``/``Q`` (auto
poll / startup, accepted). Frames the host transmits (``t…``) are acknowledged
(``z``/``Z``) and offered to the CAN side (`bus.recv`) unless listen-only.

Transfer rate: python-can's slcan reads byte by byte (about 9,700 classic
or ~2,000 FD frames/s flat out). Like a real adapter (its MCU FIFO plus the host
kernel's USB/tty buffers), frames wait in a FIFO of `buffer_bytes` while the host
is slow to read, so the CAN side (the emulated ADC) is never held up; a frame that
does not fit is discarded and counted (`frames_overrun`), the way a real adapter
overruns.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import can
from can.util import len2dlc

from hil.ptypair import PtyPair

_OK = b"\r"
_ERR = b"\a"

_BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000,
             "S5": 250_000, "S6": 500_000, "S7": 750_000, "S8": 1_000_000, "S9": 83_300}


@dataclass
class SlcanCounters:
    """What the adapter saw and did (written by its threads, read as a snapshot)."""

    frames_to_host: int = 0
    frames_while_closed: int = 0
    frames_overrun: int = 0
    frames_from_host: int = 0
    commands: int = 0
    bad_commands: int = 0
    opens: int = 0
    closes: int = 0

    def snapshot(self) -> "SlcanCounters":
        return dataclasses.replace(self)

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


def encode_frame(msg: can.Message, timestamp_ms: int | None = None) -> bytes:
    """One CAN frame as the slcan line an adapter sends to its host (with ``\\r``).

    ``tiiiL<data>`` standard, ``TiiiiiiiiL<data>`` extended, ``r``/``R`` remote,
    ``d``/``D`` CAN FD (DLC code 0-F), ``b``/``B`` CAN FD with bit-rate switch;
    data as upper-case hex; an optional 4-hex-digit timestamp (ms, mod 60000).
    """
    aid = msg.arbitration_id
    ext = msg.is_extended_id
    ident = f"{aid:08X}" if ext else f"{aid:03X}"
    if msg.is_remote_frame:
        s = ("R" if ext else "r") + ident + f"{msg.dlc:d}"
    elif msg.is_fd:
        kind = ("B" if ext else "b") if msg.bitrate_switch else ("D" if ext else "d")
        data = bytes(msg.data)
        code = len2dlc(len(data))
        # an FD length that is not a DLC step is padded, as the controller does
        from can.util import CAN_FD_DLC
        data = data + bytes(CAN_FD_DLC[code] - len(data))
        s = kind + ident + f"{code:X}" + data.hex().upper()
    else:
        data = bytes(msg.data)
        if len(data) > 8:
            raise ValueError(f"classic CAN frame with {len(data)} data bytes (max 8)")
        s = ("T" if ext else "t") + ident + f"{len(data):d}" + data.hex().upper()
    if timestamp_ms is not None:
        s += f"{timestamp_ms % 60000:04X}"
    return s.encode("ascii") + _OK


def decode_host_frame(cmd: str) -> can.Message | None:
    """A frame the host transmits (``t…``/``T…``/``d…``/…) as a Message, None if malformed."""
    try:
        k = cmd[0]
        ext = k in "TRDB"
        n_id = 8 if ext else 3
        aid = int(cmd[1:1 + n_id], 16)
        dl = cmd[1 + n_id]
        rest = cmd[2 + n_id:]
        if k in "rR":
            return can.Message(arbitration_id=aid, is_extended_id=ext, is_remote_frame=True,
                               dlc=int(dl))
        if k in "tT":
            n = int(dl)
            if n > 8:
                return None
            data = bytes.fromhex(rest[:2 * n])
            if len(data) != n:
                return None
            return can.Message(arbitration_id=aid, is_extended_id=ext, data=data)
        if k in "dDbB":
            from can.util import CAN_FD_DLC
            n = CAN_FD_DLC[int(dl, 16)]
            data = bytes.fromhex(rest[:2 * n])
            if len(data) != n:
                return None
            return can.Message(arbitration_id=aid, is_extended_id=ext, data=data, is_fd=True,
                               bitrate_switch=k in "bB")
    except (ValueError, IndexError):
        return None
    return None


class AdapterCanSide(can.BusABC):
    """The adapter's CAN side as a python-can bus: `send` puts a frame on the wire
    towards the host; `recv` returns frames the host transmitted."""

    def __init__(self, adapter: "SlcanAdapter", **kwargs: Any) -> None:
        self._adapter = adapter
        self._from_host: "queue.Queue[can.Message]" = queue.Queue(maxsize=10_000)
        self._can_protocol = can.CanProtocol.CAN_FD
        super().__init__(channel=adapter.slave_path, **kwargs)
        self.channel_info = f"emulated slcan adapter on {adapter.slave_path}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._adapter.transmit(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._from_host.get(timeout=timeout if timeout is not None else None), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        super().shutdown()


class SlcanAdapter:
    """An slcan USB-CAN adapter on a pseudo-terminal.

    Parameters
    ----------
    buffer_bytes : int
        Bytes of slcan text the adapter holds for a host that is slow to read (the
        pty itself holds ~20 kB more); beyond that frames are discarded (overrun).
    overrun_timeout_s : float
        How long one write to the pty may wait for room (replies, and the FIFO's writer).

    Use ``with SlcanAdapter() as a:`` (starts the command thread) and give
    ``a.slave_path`` to the program under test, ``a.bus`` to the emulated ADC.
    """

    def __init__(self, overrun_timeout_s: float = 0.25, buffer_bytes: int = 65536) -> None:
        self.buffer_bytes = int(buffer_bytes)
        self._fifo: "collections.deque[bytes]" = collections.deque()
        self._fifo_bytes = 0
        self._fifo_cond = threading.Condition()
        self.pty = PtyPair()
        self.slave_path = self.pty.slave_path
        self.overrun_timeout_s = float(overrun_timeout_s)
        self.counters = SlcanCounters()
        self._state_lock = threading.Lock()
        self.is_open = False
        self.listen_only = False
        self.bitrate: int | None = None
        self.data_bitrate: int | None = None
        self.timestamps = False
        self.bus_off = False
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="hil-slcan", daemon=True)
        self._writer = threading.Thread(target=self._write_fifo, name="hil-slcan-tx", daemon=True)
        self.bus = AdapterCanSide(self)
        self._started = False
        self.opened = threading.Event()

    # -- lifecycle
    def start(self) -> "SlcanAdapter":
        if not self._started:
            self._started = True
            self._thread.start()
            self._writer.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self._fifo_cond:
            self._fifo_cond.notify_all()
        if self._started:
            self._thread.join(2.0)
            self._writer.join(2.0)
        self.bus.shutdown()
        self.pty.close()

    def __enter__(self) -> "SlcanAdapter":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_bus_off(self, off: bool) -> None:
        """Bus-off (True): the controller stops; frames on the wire are lost until False."""
        self.bus_off = bool(off)

    # -- CAN side → host
    def transmit(self, msg: can.Message) -> None:
        """A frame seen on the CAN wire: forward it to the host if the channel is open."""
        if not self.is_open or self.bus_off:
            self.counters.frames_while_closed += 1
            return
        ts = int((time.monotonic() - self._t0) * 1000) if self.timestamps else None
        line = encode_frame(msg, ts)
        with self._fifo_cond:
            if self._fifo_bytes + len(line) > self.buffer_bytes or not self._started:
                if not self._started:  # no writer thread: write through (tests of the encoding)
                    pass
                else:
                    self.counters.frames_overrun += 1
                    return
            if self._started:
                self._fifo.append(line)
                self._fifo_bytes += len(line)
                self._fifo_cond.notify()
                return
        if self.pty.write(line, timeout_s=self.overrun_timeout_s):
            self.counters.frames_overrun += 1
        else:
            self.counters.frames_to_host += 1

    @property
    def buffered_bytes(self) -> int:
        return self._fifo_bytes

    def _write_fifo(self) -> None:
        """Move frames from the FIFO to the pty as fast as the host reads them."""
        from hil.emulators import boost_thread_priority

        boost_thread_priority(-10)
        while not self._stop.is_set():
            with self._fifo_cond:
                while not self._fifo and not self._stop.is_set():
                    self._fifo_cond.wait(0.1)
                if self._stop.is_set():
                    return
                chunk = []
                n = 0
                while self._fifo and n < 16384:
                    b = self._fifo.popleft()
                    chunk.append(b)
                    n += len(b)
            data = b"".join(chunk)
            # wait as long as it takes: the FIFO (not the write) is where overrun is decided
            while True:
                rest = self.pty.write(data, timeout_s=0.5)
                done = len(data) - rest
                if rest == 0 or self._stop.is_set():
                    break
                self.pty.bytes_overrun -= rest  # not lost: retried
                data = data[done:]
            with self._fifo_cond:
                self._fifo_bytes -= n
            self.counters.frames_to_host += len(chunk)

    # -- host → adapter
    def _serve(self) -> None:
        from hil.emulators import boost_thread_priority

        boost_thread_priority(-10)
        buf = bytearray()
        while not self._stop.is_set():
            data = self.pty.read(timeout_s=0.05)
            if not data:
                continue
            buf.extend(data)
            while True:
                i_cr = buf.find(b"\r")
                if i_cr < 0:
                    # a run of garbage with no terminator: bound the buffer
                    if len(buf) > 4096:
                        del buf[:-64]
                        self.counters.bad_commands += 1
                    break
                cmd = bytes(buf[:i_cr]).decode("ascii", "replace").strip("\n")
                del buf[:i_cr + 1]
                self._answer(cmd)

    def _reply(self, data: bytes) -> None:
        self.pty.write(data, timeout_s=self.overrun_timeout_s)

    def _answer(self, cmd: str) -> None:
        c = self.counters
        c.commands += 1
        if cmd == "":
            self._reply(_OK)
            return
        k = cmd[0]
        if k == "O" or k == "L":
            if self.bitrate is None:
                self.bitrate = 500_000  # adapters keep their last/default rate
            self.is_open = True
            self.listen_only = k == "L"
            c.opens += 1
            self.opened.set()
            self._reply(_OK)
        elif k == "C":
            if self.is_open:
                c.closes += 1
            self.is_open = False
            self._reply(_OK)
        elif k == "S" and cmd in _BITRATES:
            if self.is_open:
                c.bad_commands += 1
                self._reply(_ERR)  # Lawicel: bit rate only while closed
            else:
                self.bitrate = _BITRATES[cmd]
                self._reply(_OK)
        elif k == "s" and len(cmd) == 5:
            try:
                int(cmd[1:], 16)
            except ValueError:
                c.bad_commands += 1
                self._reply(_ERR)
                return
            self._reply(_OK)
        elif k == "Y" and cmd in ("Y2", "Y5"):
            self.data_bitrate = 2_000_000 if cmd == "Y2" else 5_000_000
            self._reply(_OK)
        elif cmd == "V":
            self._reply(b"V1013" + _OK)
        elif cmd == "v":
            self._reply(b"vSTM32" + _OK)
        elif cmd == "N":
            self._reply(b"NHIL1" + _OK)
        elif cmd == "F":
            self._reply((b"F80" if self.bus_off else b"F00") + _OK)
        elif cmd in ("Z0", "Z1"):
            self.timestamps = cmd == "Z1"
            self._reply(_OK)
        elif k in "MmXQW":
            self._reply(_OK)
        elif k in "tTrRdDbB":
            msg = decode_host_frame(cmd)
            if msg is None or not self.is_open or self.listen_only:
                c.bad_commands += 1
                self._reply(_ERR)
                return
            c.frames_from_host += 1
            try:
                self.bus._from_host.put_nowait(msg)
            except queue.Full:
                pass
            self._reply((b"Z" if msg.is_extended_id else b"z") + _OK)
        else:
            c.bad_commands += 1
            self._reply(_ERR)


def open_host_bus(slave_path: str, *, fd: bool = True, bitrate: int | None = 500_000,
                  **kwargs: Any) -> can.BusABC:
    """The host side, as the daemon opens it: python-can ``slcan`` on `slave_path`.

    `sleep_after_open` is small (python-can's default waits 2 s for a USB device).
    """
    return can.Bus(interface="slcan", channel=slave_path, bitrate=bitrate,
                   sleep_after_open=kwargs.pop("sleep_after_open", 0.05), fd=fd, **kwargs)


__all__ = ["SlcanAdapter", "SlcanCounters", "AdapterCanSide", "encode_frame", "decode_host_frame",
           "open_host_bus"]
