"""`CanAdcSource`: the ADC's CAN (FD) frames on any python-can bus, as an `AdcSource`.

The transport is `drivers.can_source.CanSource` (a reader thread, a bounded
buffer, reopening with backoff); the decoder `drivers.can_adc.AdcDecoder`
(docs/protocols/can-adc.md). Opened by the registry as kind ``"can"``.
"""

from __future__ import annotations

from typing import Any, Mapping

from .adc_source import AdcSource, TimeMap
from .can_adc import CLASSIC_VALUES, AdcDecoder, slots_per_frame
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
    silence_s : float, "auto" or None
        No frame for this long (s of the consumer's clock) after frames have come is a
        silence: counted, reported (state ``silent``) and the bus reopened
        (`drivers.can_source.CanSource`). "auto": `silence_after_s` of the ADC's
        configuration; None: never.
    adc_id, config, time_map : see `AdcSource`.
    """

    kind = "can"

    def __init__(self, bus_config: BusConfig | None = None, *, interface: str | None = None,
                 channel: str | None = None, bus_options: Mapping[str, Any] | None = None, bus: Any = None,
                 capacity_frames: int = 65536, max_batch_frames: int = 8192, adc_id: int = 0,
                 config: AdcConfig | None = None, time_map: TimeMap | None = None,
                 silence_s: float | str | None = "auto") -> None:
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
        if silence_s is not None and silence_s != "auto" and not (isinstance(silence_s, (int, float))
                                                                 and silence_s > 0):
            raise ValueError(f"silence_s must be > 0, 'auto' or None, got {silence_s!r}")
        self._silence = silence_s
        self._fd = bool(bus_config.options.get("fd", False))
        self.transport = CanSource(bus_config, capacity_frames=capacity_frames, bus=bus,
                                   silence_s=self._silence_host_s(config))
        self.max_batch_frames = int(max_batch_frames)
        self._silence_config: AdcConfig | None = config

    def _silence_host_s(self, config: AdcConfig | None) -> float | None:
        """The transport's silence threshold in host seconds (the consumer's clock may run
        `speedup` times faster: the simulated tram's)."""
        if self._silence is None:
            return None
        per_s = float(self._map_times(1.0) - self._map_times(0.0)) or 1.0
        if self._silence == "auto":
            return silence_after_s(config, self._fd) / per_s
        return float(self._silence) / per_s

    def _start(self) -> None:
        self.transport.start()

    def _read(self, timeout_s: float) -> list[SampleBlock]:
        msgs, rx = self.transport.get_batch(self.max_batch_frames, timeout_s)
        blocks = self.decoder.decode_messages(msgs, self._map_times(rx)) if msgs else []
        if msgs and self._silence == "auto" and self.decoder.config is not self._silence_config:
            # the ADC's own configuration frame came (or changed): its frame interval
            self._silence_config = self.decoder.config
            self.transport.silence_s = self._silence_host_s(self.decoder.config)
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
    def transport_state(self) -> str:
        return self.transport.state

    @property
    def config(self) -> AdcConfig | None:
        return self.decoder.config

    @property
    def last_config_frame(self) -> AdcConfig | None:
        return self.decoder.last_config_frame


#: Shortest silence taken for a lost link, s: far above the scheduling stalls of a loaded
#: vehicle computer (or a guest under emulation), far below a section's length in time.
SILENCE_MIN_S = 0.5

#: The ADC's heartbeat (configuration frame) interval at most, s (docs/protocols/can-adc.md).
HEARTBEAT_S = 1.0


def silence_after_s(config: AdcConfig | None, fd: bool) -> float:
    """How long without a frame means the link is lost, s: 10 sample-frame intervals
    (``slots_per_frame / sample_rate_hz``, docs/protocols/can-adc.md), at least
    `SILENCE_MIN_S`; before the ADC's configuration is known, two heartbeat intervals."""
    if config is None:
        return 2 * HEARTBEAT_S
    # an ADC with more channels than a classic frame holds sends FD frames, whatever the bus option says
    use_fd = fd or config.n_channels > CLASSIC_VALUES
    frame_s = slots_per_frame(config.n_channels, use_fd) / float(config.sample_rate_hz)
    return min(max(SILENCE_MIN_S, 10 * frame_s), 2 * HEARTBEAT_S)


__all__ = ["CanAdcSource", "HEARTBEAT_S", "SILENCE_MIN_S", "silence_after_s"]
