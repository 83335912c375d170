"""python-can's ``slcan`` bus, reading the serial line in chunks and skipping malformed lines.

python-can's `slcanBus` reads its serial port one byte per call (a ``select`` and
a ``read`` each): about 1.4 ms of CPU per 64-byte CAN FD frame on the test
machine, so on a loaded computer the reader falls behind an ADC sending a few
hundred frames a second and the adapter overruns (docs/drivers.md, "slcan").
`SlcanBus` changes only how bytes come off the port: what is waiting is read in
one call, and the lines are cut at the terminators python-can uses (``\\r`` OK,
``\\a`` error), so each line reaches python-can's own parser
(`slcanBus._recv_internal`) exactly as before.

And a line that python-can cannot parse (a host that opens the port in the middle
of a line the adapter was sending, line noise) is counted in `lines_malformed`
and skipped, instead of raising out of `recv`: one bad line from the wire closes
and reopens nothing. The frames it carried are missing from the ADC's sequence,
which the decoder marks as a gap.

Opened by `drivers.can_source.BusConfig.open` for interface ``slcan``.
"""

from __future__ import annotations

from typing import Any

import serial
from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

# The longest slcan line is a CAN FD extended frame with a timestamp (1 + 8 + 1 +
# 128 + 4 + 1 = 143 bytes); text without a terminator beyond this is noise.
MAX_LINE_BYTES = 1024


class SlcanBus(slcanBus):
    """`can.interfaces.slcan.slcanBus` with a chunked reader (same arguments).

    Attributes
    ----------
    lines_malformed : int
        Lines skipped because python-can could not parse them, plus runs of more
        than `MAX_LINE_BYTES` without a terminator (discarded).
    """

    def __init__(self, channel: Any, **kwargs: Any) -> None:
        self.lines_malformed = 0
        super().__init__(channel, **kwargs)

    def _take_line(self) -> str | None:
        buf = self._buffer
        i_ok = buf.find(self._OK)
        i_err = buf.find(self._ERROR)
        if i_ok < 0 and i_err < 0:
            if len(buf) > MAX_LINE_BYTES:
                buf.clear()
                self.lines_malformed += 1
            return None
        i = i_ok if i_err < 0 or (0 <= i_ok < i_err) else i_err
        line = bytes(buf[:i + 1])
        del buf[:i + 1]
        if i > MAX_LINE_BYTES:  # python-can would read a frame from the first characters of noise
            self.lines_malformed += 1
            return ""
        return line.decode("ascii", "replace")

    def _read(self, timeout: float | None) -> str | None:
        """The next line (with its terminator) from the port, None after `timeout` s.

        What the port holds is read at once; ``read(1)`` waits up to the port's own
        timeout (1 ms) when it holds nothing. Same contract as `slcanBus._read`.
        """
        line = self._take_line()
        if line is not None:
            return line
        deadline = serial.Timeout(timeout)
        port = self.serialPortOrig
        with error_check("Could not read from serial device"):
            while True:
                data = port.read(port.in_waiting or 1)
                if data:
                    self._buffer.extend(data)
                    line = self._take_line()
                    if line is not None:
                        return line
                if deadline.expired():
                    return None

    def _recv_internal(self, timeout: float | None) -> tuple[Any, bool]:
        try:
            return super()._recv_internal(timeout)
        except (ValueError, IndexError, KeyError):  # python-can's parser on a malformed line
            self.lines_malformed += 1
            return None, False


def open_slcan(channel: str, **options: Any) -> SlcanBus:
    """`SlcanBus` on `channel`, the options resolved as `can.Bus` resolves them
    (python-can's configuration files and environment, `can.util.load_config`)."""
    from can.util import load_config

    kwargs = load_config(config={**options, "interface": "slcan", "channel": channel})
    kwargs.pop("interface", None)
    return SlcanBus(kwargs.pop("channel", channel), **kwargs)


__all__ = ["SlcanBus", "open_slcan", "MAX_LINE_BYTES"]
