"""One interface for every ADC source, and the registry that opens one by configuration.

python-can's shape (`can.BusABC` and its lazy table of interfaces): the daemon
and ``roughlog adc`` talk to an `AdcSource` and never ask which transport is
behind it. A source is a transport (a python-can bus, a serial line) read by a
thread of its own into a bounded buffer, plus the decoder of the ADC's framing
(docs/protocols/can-adc.md, docs/protocols/serial-adc.md)::

    src = open_adc_source("serial", port="/dev/ttyUSB1", baud=921600, adc_id=0)
    with src:                       # start() ... close()
        blocks = src.read(0.05)     # [SampleBlock], waits at most 0.05 s for the first
    src.totals()                    # DriverCounters: decoder and transport together

Each implementation overrides the five `_`-methods (`_start`, `_read`, `_stop`,
`_flush`, `_transport_counters`) and the state properties; the public methods
here keep the order (start, read, close) and the error policy the same for all.

The registry `BACKENDS` maps a kind (the daemon's ``[sources.adc] kind``) to the
module and class that implement it; the module is imported only when that kind
is opened, so the serial source never imports python-can and vice versa.
`register_adc_source` adds a kind.

Times: every `SampleBlock.receive_monotonic_s` (and the reorder deadlines the
decoders keep) is on the consumer's time base, ``time_map(time.monotonic())``;
`time_map` is the identity unless the consumer's clock is scaled (the simulated
tram's ``--speedup``).
"""

from __future__ import annotations

import abc
import importlib
import time
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np

from .errors import SourceStateError, UnknownSourceError
from .types import AdcConfig, DriverCounters, SampleBlock

#: host monotonic times, s -> the consumer's times, s (elementwise, any shape)
TimeMap = Callable[[np.ndarray], np.ndarray]

#: kind -> (module, class): imported when the kind is first opened
BACKENDS: dict[str, tuple[str, str]] = {
    "can": ("drivers.can_adc_source", "CanAdcSource"),
    "serial": ("drivers.serial_adc_source", "SerialAdcSource"),
}


def _identity(t: np.ndarray) -> np.ndarray:
    return t


class AdcSource(abc.ABC):
    """An ADC behind one transport: `start()`, `read(timeout_s)`, `close()`, counters, last error.

    Parameters
    ----------
    adc_id : int
        The ADC's id on the wire (frames of other ids are counted, not decoded).
    config : AdcConfig or None
        What the ADC is known to be; None: the decoder waits for the ADC's own
        configuration frame and holds sample frames until it arrives.
    time_map : callable or None
        Host monotonic seconds -> the consumer's seconds (see the module docstring).

    Attributes
    ----------
    kind : str
        The registry's name for the implementation ("can", "serial").
    description : str
        The transport, for logs and status (``slcan:/dev/ttyACM0,...``, ``serial:/dev/ttyUSB1@921600``).
    counters : DriverCounters
        The decoder's tally (frames, samples, losses); `totals()` adds the transport's.
    """

    kind: ClassVar[str] = ""

    def __init__(self, adc_id: int = 0, config: AdcConfig | None = None, time_map: TimeMap | None = None) -> None:
        self.adc_id = int(adc_id)
        self.time_map: TimeMap = time_map or _identity
        self.description = self.kind
        self.counters = DriverCounters()
        self._state = "new"
        self._flush_error: str | None = None

    # -- what every implementation provides
    @abc.abstractmethod
    def _start(self) -> None:
        """Start the transport's reader thread (opening the device is its job: it retries)."""

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> list[SampleBlock]:
        """The blocks decoded since the last call; wait at most `timeout_s` for the first."""

    @abc.abstractmethod
    def _stop(self) -> None:
        """Stop the reader thread and close the device."""

    @abc.abstractmethod
    def _flush(self) -> list[SampleBlock]:
        """End of stream: what the decoder still holds (reorder window, a torn last frame)."""

    def _transport_counters(self) -> DriverCounters:
        """The transport's own tally (bus errors, reopens, buffer overflow); none by default."""
        return DriverCounters()

    @property
    @abc.abstractmethod
    def is_open(self) -> bool:
        """Whether the device is open now (the reader reopens a failed one by itself)."""

    @property
    @abc.abstractmethod
    def transport_error(self) -> str | None:
        """The transport's last error (open, read, bus-off), None if there was none."""

    @property
    def transport_state(self) -> str:
        """What the transport is doing, for the status: ``open``, ``not open``, or an
        implementation's own (the CAN source's ``silent``, ``link down``)."""
        return "open" if self.is_open else "not open"

    @property
    @abc.abstractmethod
    def config(self) -> AdcConfig | None:
        """The configuration the decoder works with (given, or the ADC's own), None before one is known."""

    @property
    @abc.abstractmethod
    def last_config_frame(self) -> AdcConfig | None:
        """The ADC's last configuration (heartbeat) frame, None if none arrived."""

    # -- the interface
    @property
    def state(self) -> str:
        """``new``, ``running`` or ``closed``."""
        return self._state

    @property
    def last_error(self) -> str | None:
        """The last error of the transport, or of the decoder when the source was closed."""
        return self.transport_error or self._flush_error

    def start(self) -> "AdcSource":
        """Start reading (idempotent). A closed source does not start again."""
        if self._state == "closed":
            raise SourceStateError(f"{self.description}: start() after close()")
        if self._state == "new":
            self._start()
            self._state = "running"
        return self

    def read(self, timeout_s: float) -> list[SampleBlock]:
        """The sample blocks decoded so far, in counter order; waits at most `timeout_s` s
        for the first one (0: do not wait). An empty list when nothing arrived."""
        if self._state != "running":
            raise SourceStateError(f"{self.description}: read() on a source that is {self._state}"
                                   + (" (call start() first)" if self._state == "new" else ""))
        if not timeout_s >= 0:
            raise ValueError(f"timeout_s must be >= 0, got {timeout_s!r}")
        return self._read(float(timeout_s))

    def close(self) -> list[SampleBlock]:
        """Stop the transport; return the blocks its decoder still held (idempotent).

        A decoder that fails on its last bytes does not stop the close: its error is
        kept in `last_error` and nothing more is returned."""
        if self._state == "closed":
            return []
        was_running = self._state == "running"
        self._state = "closed"
        if not was_running:
            return []
        self._stop()
        try:
            return list(self._flush())
        except Exception as exc:  # noqa: BLE001 - whatever the wire left must not block the stop
            self._flush_error = f"flush: {type(exc).__name__}: {exc}"
            return []

    def totals(self) -> DriverCounters:
        """A snapshot of the decoder's counters plus the transport's."""
        out = self.counters.snapshot()
        out.add(self._transport_counters())
        return out

    def now(self) -> float:
        """The consumer's time now, s (``time_map(time.monotonic())``)."""
        return float(self.time_map(np.asarray(time.monotonic(), dtype=np.float64)))

    def _map_times(self, t_s: float | Sequence[float] | np.ndarray) -> np.ndarray:
        return np.asarray(self.time_map(np.asarray(t_s, dtype=np.float64)), dtype=np.float64)

    def __enter__(self) -> "AdcSource":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.description} adc {self.adc_id} {self._state}>"


def register_adc_source(kind: str, module: str, class_name: str) -> None:
    """Add (or replace) the implementation of `kind`: ``module.class_name``, imported when opened."""
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"an ADC source kind must be a non-empty string, got {kind!r}")
    BACKENDS[kind] = (module, class_name)


def source_class(kind: str) -> type[AdcSource]:
    """The `AdcSource` subclass registered for `kind` (its module imported now)."""
    try:
        module_name, class_name = BACKENDS[kind]
    except (KeyError, TypeError):
        raise UnknownSourceError(f"unknown ADC source kind {kind!r}; known: {', '.join(sorted(BACKENDS))}") from None
    cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, AdcSource)):
        raise UnknownSourceError(f"ADC source kind {kind!r}: {module_name}.{class_name} is not an AdcSource")
    return cls


def open_adc_source(kind: str, *args: Any, **options: Any) -> AdcSource:
    """A new (not yet started) source of `kind`; `args` and `options` go to its
    constructor (the transport's own, and ``adc_id``, ``config``, ``time_map``)."""
    return source_class(kind)(*args, **options)


__all__ = ["AdcSource", "BACKENDS", "TimeMap", "open_adc_source", "register_adc_source", "source_class"]
