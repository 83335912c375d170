"""Run a program with its monotonic clock running N times faster: how the HIL plays faster
than real time without the daemon behaving differently.

    python -m hil.timewarp --speedup 4 -- -m edge.cli run --config FILE

Why: the daemon places every sample and fix on ONE clock, ``time.monotonic()``
(edge.timeline: the ADC clock fit counter -> receive time, GPS UTC -> receive time,
speeds integrated over it). A run played 4x faster would look to it like an ADC
running at 4x its rate and a tram 4x slower than its GPS says. With the clock the
daemon reads scaled by the same factor (``t = t0 + speedup (t_real - t0)``) the
daemon sees the run at the run's own pace: the same rates, the same speeds, the
same positions, the same sections, with its own code unchanged.

Only ``time.monotonic`` and ``time.monotonic_ns`` are scaled (looked up at call
time by the drivers, the timeline, the daemon's loops); UTC (``time.time``) is not
touched, and neither are the real-time waits of sockets, queues and sleeps
(threading binds its own clock at import), so timeouts stay in real seconds.
"""

from __future__ import annotations

import runpy
import sys
import time


def install(speedup: float) -> None:
    """Scale this process's ``time.monotonic`` by `speedup` from now on."""
    if not (speedup > 0):
        raise ValueError(f"speedup must be > 0, got {speedup!r}")
    # Callable objects, not functions: a function stored as a class attribute (pyserial's
    # ``Timeout.TIME = time.monotonic``) would become a bound method and get `self`.
    time.monotonic = _Scaled(time.monotonic, speedup)
    time.monotonic_ns = _Scaled(time.monotonic_ns, speedup, integer=True)


class _Scaled:
    """``t0 + speedup (clock() - t0)``, t0 = the clock when installed."""

    def __init__(self, clock, speedup: float, integer: bool = False) -> None:
        self._clock = clock
        self._speedup = float(speedup)
        self._t0 = clock()
        self._integer = integer

    def __call__(self):
        t = self._t0 + (self._clock() - self._t0) * self._speedup
        return int(t) if self._integer else t


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) < 4 or argv[0] != "--speedup" or argv[2] != "--":
        print("usage: python -m hil.timewarp --speedup N -- -m MODULE [ARGS...] | SCRIPT [ARGS...]",
              file=sys.stderr)
        return 2
    speedup = float(argv[1])
    rest = argv[3:]
    install(speedup)
    if rest[0] == "-m":
        sys.argv = [rest[1], *rest[2:]]
        runpy.run_module(rest[1], run_name="__main__", alter_sys=True)
    else:
        sys.argv = rest
        runpy.run_path(rest[0], run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main())
