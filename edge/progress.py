"""A small progress bar on stderr, for commands that run for more than a few seconds.

    with Progress(total=n_blocks, label="replay", unit="blocks") as bar:
        for block in blocks:
            ...
            bar.update(1)

    for path in track(paths, label="aggregate", unit="files"):
        ...

The bar is drawn only when its stream (stderr by default) is a terminal, so logs,
pipes, CI output and files never receive carriage returns or escape sequences; a
command does not need to check anything itself. `enabled=True/False` overrides the
check (e.g. for a `--no-progress` option). Redraws are rate-limited
(`min_interval_s`) so a tight loop calling `update` costs a clock read and a
comparison, not a write. Writing to a stream that has gone away (closed terminal)
switches the bar off instead of raising: a progress bar must never stop the work.

No dependency beyond the standard library.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import IO, TypeVar

T = TypeVar("T")

__all__ = ["Progress", "track", "stream_is_terminal"]


def stream_is_terminal(stream: IO[str] | None) -> bool:
    """True when `stream` is an open terminal (a tty), False otherwise (never raises)."""
    if stream is None:
        return False
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def _format_duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """A one-line progress bar, usable as a context manager.

    Parameters
    ----------
    total : number of units of work, or None when unknown (then a counter and a
        rate are shown, no bar or ETA).
    label : short text in front of the bar (e.g. the command's name).
    unit : name of the unit counted (e.g. "files", "s of data").
    stream : where to draw; default `sys.stderr` at construction time.
    enabled : None (default) = draw only if `stream` is a terminal; True/False force it.
    min_interval_s : minimum time between two redraws (the final one is always drawn).
    width : width of the bar itself in characters.
    clock : monotonic clock in seconds (injectable for tests).
    """

    def __init__(
        self,
        total: float | None = None,
        label: str = "",
        unit: str = "",
        stream: IO[str] | None = None,
        enabled: bool | None = None,
        min_interval_s: float = 0.1,
        width: int = 30,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if total is not None and total < 0:
            raise ValueError(f"Progress total must be >= 0 or None, got {total!r}")
        if width < 1:
            raise ValueError(f"Progress width must be >= 1, got {width!r}")
        self.total = total
        self.label = label
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = stream_is_terminal(self.stream) if enabled is None else bool(enabled)
        self.min_interval_s = float(min_interval_s)
        self.width = int(width)
        self._clock = clock
        self.count: float = 0
        self._start_s = clock()
        self._last_draw_s: float | None = None
        self._closed = False

    # -- public -----------------------------------------------------------------
    def update(self, n: float = 1) -> None:
        """Add `n` units of work done and redraw if `min_interval_s` has passed."""
        self.count += n
        if not self.enabled or self._closed:
            return
        now = self._clock()
        if self._last_draw_s is None or now - self._last_draw_s >= self.min_interval_s:
            self._draw(now)

    def close(self) -> None:
        """Draw the final state and end the line (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.enabled:
            self._draw(self._clock(), final=True)

    def render(self, now_s: float | None = None) -> str:
        """The line as it would be drawn now (without the leading carriage return)."""
        now_s = self._clock() if now_s is None else now_s
        elapsed_s = max(now_s - self._start_s, 0.0)
        rate = self.count / elapsed_s if elapsed_s > 0 else 0.0
        unit = f" {self.unit}" if self.unit else ""
        head = f"{self.label} " if self.label else ""
        count = _format_number(self.count)
        if self.total:
            fraction = min(max(self.count / self.total, 0.0), 1.0)
            filled = int(round(fraction * self.width))
            bar = "#" * filled + "." * (self.width - filled)
            text = (f"{head}[{bar}] {fraction * 100:3.0f}% {count}/{_format_number(self.total)}"
                    f"{unit} {_format_duration(elapsed_s)}")
            if 0 < rate and self.count < self.total:
                text += f" ETA {_format_duration((self.total - self.count) / rate)}"
        else:
            text = f"{head}{count}{unit} {_format_duration(elapsed_s)}"
            if rate > 0:
                text += f" {_format_number(rate)}{unit}/s"
        return text

    # -- context manager ----------------------------------------------------------
    def __enter__(self) -> "Progress":
        if self.enabled:
            self._draw(self._clock())
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------
    def _terminal_columns(self) -> int:
        try:
            columns = os.get_terminal_size(self.stream.fileno()).columns
        except (AttributeError, ValueError, OSError):
            return 80
        # A terminal whose size was never set (fresh pty, serial console) says 0.
        return columns if columns > 0 else 80

    def _draw(self, now_s: float, final: bool = False) -> None:
        self._last_draw_s = now_s
        columns = self._terminal_columns()
        # One column short so the cursor never wraps onto a new line.
        line = self.render(now_s)[: max(columns - 1, 1)]
        try:
            # \r back to column 0, the text, then clear to the end of the line (ESC[K)
            # so a shorter line leaves no remnants of a longer one.
            self.stream.write("\r" + line + "\x1b[K" + ("\n" if final else ""))
            self.stream.flush()
        except (OSError, ValueError):
            # The terminal went away (closed, hung up): keep working, stop drawing.
            self.enabled = False


def _format_number(x: float) -> str:
    if float(x).is_integer():
        return str(int(x))
    return f"{x:.1f}"


def track(
    iterable: Iterable[T],
    total: float | None = None,
    label: str = "",
    unit: str = "",
    stream: IO[str] | None = None,
    enabled: bool | None = None,
) -> Iterator[T]:
    """Iterate over `iterable`, advancing a `Progress` by one per item.

    `total` defaults to `len(iterable)` when it has one.
    """
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    with Progress(total=total, label=label, unit=unit, stream=stream, enabled=enabled) as bar:
        for item in iterable:
            yield item
            bar.update(1)
