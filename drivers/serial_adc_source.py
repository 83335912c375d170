"""`SerialAdcSource`: the serial-line ADC (docs/protocols/serial-adc.md) as an `AdcSource`.

The transport is `drivers.serial_io.SerialReader` (pyserial in a thread of its
own, reopening with backoff; a pseudo-terminal works too); the decoder
`drivers.serial_adc.SerialAdcDecoder`. Decoded blocks wait in a bounded queue:
when the consumer stalls and it is full, new blocks are dropped and counted
(`buffer_overflow`) and show up as a counter jump. Opened by the registry as kind
``"serial"``.
"""

from __future__ import annotations

import collections
import threading

from .adc_source import AdcSource, TimeMap
from .serial_adc import SerialAdcDecoder
from .serial_io import SerialReader
from .types import AdcConfig, DriverCounters, SampleBlock


class SerialAdcSource(AdcSource):
    """An ADC on a serial line.

    Parameters
    ----------
    port : str
        Device path (``/dev/ttyUSB1``, a pty slave path) or a pyserial URL.
    baud : int
        Line rate, baud (8N1).
    capacity_blocks : int
        Bound of the queue of decoded blocks.
    adc_id, config, time_map : see `AdcSource`.
    """

    kind = "serial"

    def __init__(self, port: str, baud: int = 921600, *, capacity_blocks: int = 4096, adc_id: int = 0,
                 config: AdcConfig | None = None, time_map: TimeMap | None = None) -> None:
        super().__init__(adc_id, config, time_map)
        if capacity_blocks < 1:
            raise ValueError(f"capacity_blocks must be >= 1, got {capacity_blocks!r}")
        self.port = port
        self.baud = int(baud)
        self.description = f"serial:{port}@{self.baud}"
        self.decoder = SerialAdcDecoder(self.adc_id, config)
        self.counters = self.decoder.counters
        self.capacity_blocks = int(capacity_blocks)
        self._q: collections.deque[SampleBlock] = collections.deque()
        self._cond = threading.Condition()
        self.transport = SerialReader(port, self.baud, self._on_bytes, name="serial-adc")

    def _put(self, blocks: list[SampleBlock]) -> None:
        for b in blocks:
            if len(self._q) >= self.capacity_blocks:
                self.counters.buffer_overflow += 1
            else:
                self._q.append(b)

    def _on_bytes(self, data: bytes, rx_s: float) -> None:
        # the reader thread; the decoder is touched only under the lock
        with self._cond:
            self._put(self.decoder.feed(data, float(self._map_times(rx_s))))
            if self._q:
                self._cond.notify()

    def _start(self) -> None:
        self.transport.start()

    def _read(self, timeout_s: float) -> list[SampleBlock]:
        with self._cond:
            if not self._q and timeout_s > 0:
                self._cond.wait(timeout_s)
            # frames held past their reorder time when the line has gone quiet
            self._put(self.decoder.poll(self.now()))
            out = list(self._q)
            self._q.clear()
        return out

    def _stop(self) -> None:
        self.transport.stop()

    def _flush(self) -> list[SampleBlock]:
        # blocks not read yet, then what the decoder held (the reader thread has stopped)
        with self._cond:
            out = list(self._q)
            self._q.clear()
        return out + self.decoder.flush()

    def _transport_counters(self) -> DriverCounters:
        return DriverCounters(bus_errors=self.transport.errors, reopens=max(0, self.transport.opens - 1))

    @property
    def is_open(self) -> bool:
        return bool(self.transport.is_open)

    @property
    def transport_error(self) -> str | None:
        return self.transport.last_error

    @property
    def config(self) -> AdcConfig | None:
        return self.decoder.config

    @property
    def last_config_frame(self) -> AdcConfig | None:
        return self.decoder.last_config_frame


__all__ = ["SerialAdcSource"]
