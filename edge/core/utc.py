"""UTC timestamps as text: the one formatter of the records, the status and the outbox.

Summary records, the status socket, the raw file's metadata and the outbox all
write instants as ISO 8601 in UTC with a ``Z`` (docs/formats/, docs/operations.md)::

    utc_iso(1767254400.1239)        -> "2026-01-01T08:00:00.123Z"
    utc_iso(1767254400.1239, 0)     -> "2026-01-01T08:00:00Z"

Fractions are truncated, not rounded (an instant never moves into the next
second); a missing or non-finite time is None (null in JSON).
"""

from __future__ import annotations

import datetime as _dt
import math


def utc_iso(t: float | _dt.datetime | None, decimals: int = 3) -> str | None:
    """``YYYY-MM-DDTHH:MM:SS[.f...]Z`` of `t`.

    Parameters
    ----------
    t : float, datetime or None
        Seconds since 1970-01-01T00:00:00Z (POSIX time, s), or a datetime (naive:
        taken as UTC; aware: converted to UTC).
    decimals : int
        Digits of the second's fraction, 0..6 (truncated).

    Returns
    -------
    str or None
        None when `t` is None or not finite.
    """
    if not 0 <= decimals <= 6:
        raise ValueError(f"decimals must be 0..6, got {decimals!r}")
    if t is None:
        return None
    if isinstance(t, _dt.datetime):
        d = t.astimezone(_dt.timezone.utc) if t.tzinfo is not None else t
    else:
        if not math.isfinite(t):
            return None
        d = _dt.datetime.fromtimestamp(t, _dt.timezone.utc)
    text = d.strftime("%Y-%m-%dT%H:%M:%S")
    if decimals:
        text += "." + f"{d.microsecond:06d}"[:decimals]
    return text + "Z"


def utc_now_iso(decimals: int = 0) -> str:
    """`utc_iso` of the host's clock now."""
    import time

    text = utc_iso(time.time(), decimals)
    assert text is not None  # time.time() is finite
    return text


__all__ = ["utc_iso", "utc_now_iso"]
