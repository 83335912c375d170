"""`CanAdcSource`: the ADC's CAN (FD) frames on any python-can bus, as an `AdcSource`.

The transport is `drivers.can_source.CanSource` (a reader thread, a bounded
buffer, reopening with backoff); the decoder `drivers.can_adc.AdcDecoder`
(docs/protocols/can-adc.md). Opened by the registry as kind ``"can"``.
"""

from __future__ import annotations

from typing import Any, Mapping

from .adc_source import AdcSource, TimeMap
from .can_adc import AdcDecoder
from .can_source import BusConfig, CanSource
from .types import AdcConfig, DriverCounters, SampleBlock


class CanAdcSource(AdcSource):
    """An ADC on a python-can bus.

    Parameters
    ----------
    bus_config : BusConfig or None
        The bus to open; or give `interface`, `channel` and `bus_options`.
    interface, channel : str
    bus_options : mapping
        python-can options (``fd``, ``bitrate``, ``sleep_after_open``, ...).
    bus : optional
        An already-open bus to read first (the simulated tram's in-process bus);
        reopened from the configuration after a failure.
    capacity_frames : int
        The transport's buffer; beyond it frames are dropped and counted.
    max_batch_frames : int
        Largest number of frames decoded per `read`.
    adc_id, config, time_map : see `AdcSource`.
    """

    kind = "can"

    def __init__(self, bus_config: BusConfig | None = None, *, interface: str | None = None,
                 channel: str | None = None, bus_options: Mapping[str, Any] | None = None, bus: Any = None,
                 capacity_frames: int = 65536, max_batch_frames: int = 8192, adc_id: int = 0,
                 config: AdcConfig | None = None, time_map: TimeMap | None = None) -> None:
        super().__init__(adc_id, config, time_map)
        if bus_config is None:
            if interface is None or channel is None:
                raise ValueError("a CAN ADC source needs bus_config, or interface and channel")
            bus_config = BusConfig(interface, channel, dict(bus_options or {}))
        elif interface is not None or channel is not None or bus_options:
            raise ValueError("give either bus_config or interface/channel/bus_options, not both")
        self.bus_config = bus_config
        self.description = bus_config.describe()
        self.decoder = AdcDecoder(self.adc_id, config)
        self.counters = self.decoder.counters
        self.transport = CanSource(bus_config, capacity_frames=capacity_frames, bus=bus)
        self.max_batch_frames = int(max_batch_frames)

    def _start(self) -> None:
        self.transport.start()

    def _read(self, timeout_s: float) -> list[SampleBlock]:
        msgs, rx = self.transport.get_batch(self.max_batch_frames, timeout_s)
        blocks = self.decoder.decode_messages(msgs, self._map_times(rx)) if msgs else []
        return blocks + self.decoder.poll(self.now())

    def _stop(self) -> None:
        self.transport.stop()

    def _flush(self) -> list[SampleBlock]:
        # frames still in the transport's buffer (its thread has stopped), then what the decoder held
        msgs, rx = self.transport.get_batch(self.transport.capacity, timeout_s=0.0, linger_s=0.0)
        blocks = self.decoder.decode_messages(msgs, self._map_times(rx)) if msgs else []
        return blocks + self.decoder.flush()

    def _transport_counters(self) -> DriverCounters:
        return self.transport.counters.snapshot()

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


__all__ = ["CanAdcSource"]
