"""The drivers' exceptions, and the root of all of roughlog's: `RoughlogError`.

`drivers` is the lowest layer and imports nothing of `edge`, so the one root of
every exception roughlog raises on purpose is defined here and imported by
`edge.errors` (where the whole table of subclasses is, docs/architecture.md).
The drivers' own errors derive from `DriverError`. Each class also derives from
the built-in exception that describes it (`ValueError` for bad configuration,
`RuntimeError` for misuse), so callers that catch those keep working.

- `UnknownSourceError`: an ADC source kind that the registry does not know.
- `SourceStateError`: `read` on an `AdcSource` that is not started, or closed.
"""

from __future__ import annotations


class RoughlogError(Exception):
    """Root of every exception roughlog raises on purpose (`edge.errors` lists them)."""


class DriverError(RoughlogError):
    """Root of the exceptions the drivers raise on purpose."""


class UnknownSourceError(DriverError, ValueError):
    """An ADC source kind that `drivers.adc_source` has no implementation for."""


class SourceStateError(DriverError, RuntimeError):
    """An `AdcSource` used out of order (read before start, or after close)."""


__all__ = ["DriverError", "RoughlogError", "SourceStateError", "UnknownSourceError"]
