"""Reading any python-can bus in a thread of its own, into a bounded buffer.

The bus is configuration, not code (`BusConfig`): ``socketcan`` (``can0`` on the
vehicle), ``slcan`` (serial-line USB-CAN adapters, also on a pseudo-terminal;
give it a small ``sleep_after_open``, python-can's default waits 2 s),
``udp_multicast`` or ``virtual``.

`CanSource` owns the bus: a reader thread calls ``bus.recv`` and appends
``(monotonic receive time, message)`` to a buffer of fixed capacity; when the
consumer stalls and the buffer is full the newest frames are dropped and counted
(`counters.buffer_overflow`), so memory never grows (python-can's
`BufferedReader` is unbounded). The decoder then sees the dropped frames as a
sequence gap and marks it.

Error frames are counted (`bus_errors`); a bus-off error frame (SocketCAN error
class ``CAN_ERR_BUSOFF``), a ``bus.state`` of ERROR, or an exception from the
interface (adapter unplugged, pty closed, socket error) closes the bus and reopens
it with exponential backoff (`reopens`), reporting the reason in `last_error`.

A link that goes away without an exception is caught by its silence: once frames
have come, no frame for longer than `silence_s` (the caller sets it from the
expected frame interval) is counted (`silences`), the state becomes ``silent`` and
the bus is reopened (then again after a doubling wait while the silence lasts). A
SocketCAN interface set down (``ip link set can0 down``: ENETDOWN on the socket, or
its flags in ``/sys/class/net``) is counted (`link_downs`) and reported as ``link
down`` until it is up again. The raw socket stays bound to an interface that is only
set down, and takes the frames sent the moment it is up (a socket opened after that
would miss them: measured in the guest, docs/hil.md "The link-flap fault"), so it is
kept; an interface deleted and made again (a new ifindex) gets a new socket.

Below this, on SocketCAN the kernel's socket receive buffer absorbs stalls of the
whole process: raise ``net.core.rmem_default`` (see docs/protocols/can-adc.md,
python-can issue 657).
"""

from __future__ import annotations

import collections
import errno
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .types import DriverCounters

INTERFACES = ("socketcan", "slcan", "udp_multicast", "virtual")

# SocketCAN error-frame class bit for bus-off (linux/can/error.h CAN_ERR_BUSOFF)
CAN_ERR_BUSOFF = 0x00000040

# One drain of the interface hands its frames to the consumer after at most this
# many frames or this long (CanSource._run).
DRAIN_MAX_FRAMES = 4096
DRAIN_MAX_S = 0.02

# net_device flag "administratively up" (linux/if.h IFF_UP), as /sys/class/net/DEV/flags shows it
IFF_UP = 0x1

#: where a Linux host lists its network interfaces (a SocketCAN interface among them)
SYSFS_NET = Path("/sys/class/net")

#: interfaces where a second bus opened on the channel gets every frame too (a reopen
#: can overlap the old bus: `CanSource._swap_bus`); a serial adapter cannot be shared
OVERLAPPING_INTERFACES = ("socketcan", "udp_multicast", "virtual")

#: the states of a `CanSource` (its `state`; the daemon's status shows it)
STATES = ("new", "open", "silent", "link down", "not open", "stopped")


def _parse_value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


@dataclass(frozen=True)
class BusConfig:
    """Which python-can bus to open.

    Attributes
    ----------
    interface : str
        python-can interface name: one of `INTERFACES` (others python-can knows are
        accepted too, but untested here).
    channel : str
        ``can0``, ``/dev/ttyACM0`` / a pty path, a multicast group, a virtual
        channel name.
    options : mapping
        Passed to `can.Bus` (e.g. ``fd``, ``bitrate``, ``data_bitrate``,
        ``sleep_after_open``, ``receive_own_messages``).
    """

    interface: str
    channel: str
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.interface, str) or not self.interface:
            raise ValueError(f"bus interface must be a non-empty string, got {self.interface!r}")
        if not isinstance(self.channel, str) or not self.channel:
            raise ValueError(f"bus channel must be a non-empty string, got {self.channel!r}")
        object.__setattr__(self, "options", dict(self.options))

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any], where: str = "bus") -> "BusConfig":
        """From a TOML table ``{interface, channel, ...options}``; unknown interface
        names are refused with the key's location."""
        if not isinstance(m, Mapping):
            raise ValueError(f"{where}: expected a table, got {type(m).__name__}")
        m = dict(m)
        if "interface" not in m:
            raise ValueError(f"{where}.interface is missing (one of {', '.join(INTERFACES)})")
        if "channel" not in m:
            raise ValueError(f"{where}.channel is missing")
        iface = m.pop("interface")
        chan = m.pop("channel")
        import can
        if iface not in can.interfaces.VALID_INTERFACES:
            raise ValueError(f"{where}.interface: unknown python-can interface {iface!r}")
        return cls(str(iface), str(chan), m)

    @classmethod
    def parse(cls, spec: str) -> "BusConfig":
        """From ``INTERFACE:CHANNEL[,key=value...]``, e.g.
        ``slcan:/dev/ttyACM0,bitrate=1000000,fd=true`` or ``virtual:adc``."""
        head, *opts = spec.split(",")
        if ":" not in head:
            raise ValueError(f"bus {spec!r}: expected INTERFACE:CHANNEL[,key=value...]")
        iface, chan = head.split(":", 1)
        options: dict[str, Any] = {}
        for o in opts:
            if "=" not in o:
                raise ValueError(f"bus {spec!r}: option {o!r} is not key=value")
            k, v = o.split("=", 1)
            options[k.strip()] = _parse_value(v.strip())
        return cls.from_mapping({"interface": iface, "channel": chan, **options}, where=f"bus {spec!r}")

    def open(self):
        """Open the bus (`can.Bus`; slcan through `drivers.slcan_bus.SlcanBus`)."""
        import can
        opts = dict(self.options)
        if self.interface == "slcan":
            from .slcan_bus import open_slcan

            opts.setdefault("sleep_after_open", 0.05)
            return open_slcan(self.channel, **opts)  # python-can's slcan, read in chunks
        return can.Bus(interface=self.interface, channel=self.channel, **opts)

    def link_up(self, sysfs: Path = SYSFS_NET) -> bool | None:
        """Whether the network interface behind the bus is up: True, False (set down, or
        gone), None when the interface cannot tell (not SocketCAN, no sysfs)."""
        if self.interface != "socketcan" or not sysfs.is_dir():
            return None
        try:
            flags = int((sysfs / self.channel / "flags").read_text().strip(), 0)
        except FileNotFoundError:
            return False  # the interface is gone (unregistered)
        except (OSError, ValueError):
            return None
        return bool(flags & IFF_UP)

    def ifindex(self, sysfs: Path = SYSFS_NET) -> int | None:
        """The kernel's index of the SocketCAN interface (a new one when it is deleted and
        made again), None when it cannot tell or the interface is gone."""
        if self.interface != "socketcan":
            return None
        try:
            return int((sysfs / self.channel / "ifindex").read_text().strip())
        except (OSError, ValueError):
            return None

    def describe(self) -> str:
        extra = ",".join(f"{k}={v}" for k, v in self.options.items())
        return f"{self.interface}:{self.channel}" + (f",{extra}" if extra else "")


class CanSource:
    """A python-can bus read by its own thread into a bounded buffer.

    Parameters
    ----------
    bus_config : BusConfig
    capacity_frames : int
        Buffer capacity; beyond it new frames are dropped and counted.
    backoff_s : (float, float)
        First and largest wait before reopening a failed bus, s (doubling).
    bus : optional
        An already-open bus to use first (tests, HIL); reopened from the config
        after a failure.
    poll_interval_s : float or None
        After each drain of the interface the reader waits until this long after
        the drain began (frames gather in the kernel socket buffer meanwhile), so
        it wakes about 1 / poll_interval_s times a second instead of once per
        frame; 0 = wake for every frame. Default 10 ms, 0 for slcan (its serial
        buffer is small and python-can's parsing of it is slow). The receive time given with each frame is the interface's own timestamp
        (kernel receive time on SocketCAN) mapped onto the monotonic clock, when it
        is plausible, else the time of the drain.
    silence_s : float or None
        Once frames have come, no frame for this long (host seconds) is a silence:
        counted, `state` ``silent``, the bus reopened (see the module doc). None: never.
    link_poll_s : float
        While a SocketCAN interface is down, how often its flags are read, s.

    Use as a context manager, or `start()` / `stop()`. `get_batch()` returns the
    frames received so far. `state` is one of `STATES`: ``open`` (frames come, or
    none has come yet), ``silent``, ``link down``, ``not open`` (failed, reopening
    with backoff: `last_error` says why).
    """

    def __init__(self, bus_config: BusConfig, capacity_frames: int = 65536,
                 backoff_s: tuple[float, float] = (0.1, 5.0), bus=None,
                 poll_interval_s: float | None = None, silence_s: float | None = None,
                 link_poll_s: float = 0.05) -> None:
        if capacity_frames < 1:
            raise ValueError("capacity_frames must be >= 1")
        if silence_s is not None and not silence_s > 0:
            raise ValueError(f"silence_s must be > 0 or None, got {silence_s!r}")
        self.config = bus_config
        self.capacity = int(capacity_frames)
        self.backoff_s = (float(backoff_s[0]), float(backoff_s[1]))
        if poll_interval_s is None:
            # slcan: python-can parses the serial stream byte by byte and a pty or
            # USB-serial buffer holds only a few frames: never let it fill
            poll_interval_s = 0.0 if bus_config.interface == "slcan" else 0.01
        self.poll_interval_s = float(poll_interval_s)
        self.silence_s = None if silence_s is None else float(silence_s)
        self.link_poll_s = float(link_poll_s)
        self.counters = DriverCounters()
        self.frames_received = 0
        self.last_error: str | None = None
        self.is_open = False
        self.state = "new"
        self.cpu_s = 0.0   # CPU time of the reader thread (time.thread_time), s
        self._bus = bus
        self._buf: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_frame_s: float | None = None   # monotonic time of the last frame, None before the first
        self._silence_wait_s = 0.0                # wait before the next reopen of a silent bus, s
        self._silence_next_gap_s = 0.0            # the silence at which it is reopened next, s
        self._ifindex: int | None = None          # the SocketCAN interface's index when the bus was opened

    # -- lifecycle
    def start(self) -> "CanSource":
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="can-source", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._close()
        self.state = "stopped"
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> "CanSource":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- consumer side
    def get_batch(self, max_frames: int = 4096, timeout_s: float = 0.05,
                  linger_s: float = 0.05) -> tuple[list, list[float]]:
        """Up to `max_frames` received frames and their monotonic receive times.

        Waits up to `timeout_s` for the first frame (empty lists if none), then
        `linger_s` more so that frames arriving one by one (a real ADC sends one
        every 0.7 ms at the reference load) are decoded in batches: the decoder's
        cost is per batch, and 50 ms of latency is nothing next to the GPS's.
        """
        with self._cond:
            if not self._buf and timeout_s > 0:
                self._cond.wait(timeout_s)
            waiting = len(self._buf)
        if waiting and linger_s > 0 and waiting < max_frames:
            time.sleep(linger_s)
        with self._cond:
            n = min(len(self._buf), max_frames)
            items = [self._buf.popleft() for _ in range(n)]
        return [m for _, m in items], [t for t, _ in items]

    def send(self, msg) -> None:
        """Transmit on the bus (used by tools; raises if the bus is not open)."""
        bus = self._bus
        if bus is None:
            raise RuntimeError("the bus is not open")
        bus.send(msg)

    @property
    def buffered(self) -> int:
        return len(self._buf)

    # -- reader thread
    def _close(self) -> None:
        bus, self._bus = self._bus, None
        self.is_open = False
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - a broken bus may fail to close; it is dropped anyway
                pass

    def _fail(self, reason: str, state: str = "not open") -> None:
        self.last_error = reason
        self.state = state
        self._close()

    def _link_lost(self, exc: BaseException | None) -> bool:
        """After an error (or a silence): is the interface down? Counts it once per
        episode and sets the state; False when it is up or cannot tell."""
        code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
        up = self.config.link_up()
        if up is False or (up is None and code in (errno.ENETDOWN, errno.ENODEV)):
            if self.state != "link down":
                self.counters.link_downs += 1
            return True
        return False

    def _on_error(self, reason: str, exc: BaseException) -> None:
        """An exception from the interface: count it, say why; close the bus unless its
        SocketCAN interface was only set down (see `_run`)."""
        self.counters.bus_errors += 1
        if self._link_lost(exc):
            why = f"{reason} (interface {self.config.channel} is down)"
            if self._bus is not None and self._ifindex is not None and self.config.ifindex() == self._ifindex:
                # set down, not gone: the raw socket stays bound to it (the kernel drops the
                # binding only when the interface is unregistered) and takes the frames sent
                # the moment it is up again, which a socket opened after that would miss
                self.last_error = why
                self.state = "link down"
            else:
                self._fail(why, "link down")
        else:
            self._fail(reason)

    def _on_silence(self, now: float) -> bool:
        """No frame for longer than `silence_s` on an open bus: count the episode and
        close the bus (the loop reopens it), again after a doubling wait while the
        silence lasts (a parked, powered-down ADC is not reopened ten times a second).
        True when the bus was closed."""
        assert self._last_frame_s is not None and self.silence_s is not None
        gap = now - self._last_frame_s
        if self.state not in ("silent", "link down"):  # a new episode
            self.counters.silences += 1
            self._silence_wait_s = self.silence_s
            self._silence_next_gap_s = gap
        if gap < self._silence_next_gap_s:
            return False
        self._silence_next_gap_s = gap + self._silence_wait_s
        self._silence_wait_s = min(2 * self._silence_wait_s, max(self.backoff_s[1], self.silence_s))
        if self._link_lost(None):
            self.last_error = f"no frame for {gap:.1f} s: interface {self.config.channel} is down"
            self.state = "link down"  # `_wait_link` keeps the bus or closes it when the link is back
        else:
            self.last_error = f"no frame for {gap:.1f} s (expected within {self.silence_s:.2f} s): bus reopened"
            self.state = "silent"
            if not self._swap_bus():
                self._close()  # the loop opens it again
        return True

    def _wait_link(self) -> bool:
        """While the state is ``link down`` and the interface can tell: wait for it to be
        up again; then a bus kept open goes on if the interface is the same one (else it
        is closed, to be reopened on the new one). False when asked to stop."""
        while self.state == "link down" and self.config.link_up() is False:
            if self._stop.wait(self.link_poll_s):
                return False
        if self.state == "link down":
            if self._last_frame_s is not None:
                # the silence is timed from the link's return: frames come again from now
                self._last_frame_s = time.monotonic()
            if self._bus is not None and self.config.ifindex() == self._ifindex:
                self.state = "open"
            elif self._bus is not None:
                self._close()
        return True

    def _take(self, got: list) -> None:
        """Frames read, ``[(drain time, message)]``: error frames counted, each given its
        receive time, into the buffer (the newest dropped and counted when it is full)."""
        c = self.counters
        # The interface's own receive timestamp (the kernel's for SocketCAN and
        # udp_multicast, the sender's for virtual) is when the frame really
        # arrived; the drain may come up to poll_interval_s later. It is on the
        # wall clock: mapped onto the monotonic clock through their offset now,
        # and used only when plausible (a wall-clock step makes it not).
        wall_minus_mono = time.time() - time.monotonic()
        oldest = time.monotonic() - 2.0
        good = []
        # one pass per frame (error frames out, the receive time chosen): at 1,400
        # frames/s every microsecond here is 0.14 % of a core (docs/performance.md)
        for t_drain, m in got:
            if m.is_error_frame:
                c.bus_errors += 1
                if m.arbitration_id & CAN_ERR_BUSOFF:
                    c.bus_off += 1
                    self._fail("bus-off error frame")
                continue
            ts = m.timestamp
            if ts:
                t_if = ts - wall_minus_mono
                if oldest <= t_if <= t_drain + 1e-3:
                    t_drain = t_if
            good.append((t_drain, m))
        self.frames_received += len(good)
        if good:
            self._last_frame_s = time.monotonic()
            if self.state == "silent":
                self.state = "open"
            with self._cond:
                room = self.capacity - len(self._buf)
                if room < len(good):
                    c.buffer_overflow += len(good) - max(room, 0)
                    good = good[:max(room, 0)]
                self._buf.extend(good)
                self._cond.notify()

    def _swap_bus(self) -> bool:
        """Reopen without a gap (packet interfaces, where every socket gets each frame):
        the new bus opened beside the old, what the old one still holds taken, then it
        is closed. A frame in both is a duplicate, which the decoder drops by its
        counter; none is lost. False when the interface is not such a one, or the new
        bus did not open (the old one is kept)."""
        old = self._bus
        if old is None or self.config.interface not in OVERLAPPING_INTERFACES:
            return False
        try:
            new = self.config.open()
        except Exception as exc:  # noqa: BLE001 - keep the old bus; the next silence tries again
            self.counters.bus_errors += 1
            self.last_error = f"open {self.config.describe()}: {type(exc).__name__}: {exc}"
            return False
        got: list = []
        try:
            while len(got) < self.capacity:
                m = old.recv(timeout=0)
                if m is None:
                    break
                got.append((time.monotonic(), m))
        except Exception:  # noqa: BLE001 - the old bus is being dropped; what it held is taken
            pass
        self._bus = new
        self._ifindex = self.config.ifindex()
        self.counters.reopens += 1
        try:
            old.shutdown()
        except Exception:  # noqa: BLE001 - a broken bus may fail to close; it is dropped anyway
            pass
        self._take(got)
        return True

    def _run(self) -> None:
        import can
        backoff = self.backoff_s[0]
        c = self.counters
        cpu0 = time.thread_time()
        first = True
        next_state_check = 0.0
        while not self._stop.is_set():
            self.cpu_s = time.thread_time() - cpu0
            if self.state == "link down" and not self._wait_link():
                break
            if self._bus is None:
                try:
                    self._bus = self.config.open()
                except Exception as exc:  # noqa: BLE001 - any interface error: retry later
                    self.last_error = f"open {self.config.describe()}: {type(exc).__name__}: {exc}"
                    c.bus_errors += 1
                    if self._link_lost(exc):
                        self.state = "link down"
                    elif self.state != "silent":
                        self.state = "not open"
                    if self._stop.wait(backoff):
                        break
                    backoff = min(backoff * 2, self.backoff_s[1])
                    continue
                self._ifindex = self.config.ifindex()
                if not first:
                    c.reopens += 1
                if self.state != "silent":  # a silent bus stays "silent" until a frame comes
                    self.state = "open"
            elif first:
                self._ifindex = self.config.ifindex()
                self.state = "open"
            first = False
            self.is_open = True
            bus = self._bus
            try:
                msg = bus.recv(timeout=0.1)
            except Exception as exc:  # noqa: BLE001 - adapter gone / pty closed / socket error
                self._on_error(f"recv: {type(exc).__name__}: {exc}", exc)
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2, self.backoff_s[1])
                continue
            now = time.monotonic()
            drain_start = now
            if msg is None:
                if (self.silence_s is not None and self._last_frame_s is not None
                        and now - self._last_frame_s > self.silence_s and self._on_silence(now)):
                    continue
                if now >= next_state_check:
                    next_state_check = now + 1.0
                    try:
                        state = bus.state
                    except Exception:  # noqa: BLE001 - not every interface reports a state
                        state = None
                    if state is can.BusState.ERROR:
                        c.bus_off += 1
                        self._fail("bus state ERROR (bus-off)")
                continue
            backoff = self.backoff_s[0]
            # drain what else is waiting without blocking, then hand it over at once:
            # one lock and one wake-up of the consumer per drain, not per frame. The
            # drain ends when the interface is empty, after DRAIN_MAX_FRAMES, or after
            # DRAIN_MAX_S: a reader that parses no faster than frames arrive (slcan,
            # byte-wise, on a loaded machine) never finds it empty, and must not
            # hold what it has read from the consumer, nor a stop, for 4096 frames.
            got = [(now, msg)]
            drain_end = now + DRAIN_MAX_S
            drain_error: Exception | None = None
            try:
                while len(got) < DRAIN_MAX_FRAMES and not self._stop.is_set():
                    m = bus.recv(timeout=0)
                    if m is None:
                        break
                    t_m = time.monotonic()
                    got.append((t_m, m))
                    if t_m >= drain_end:
                        break
            except Exception as exc:  # noqa: BLE001 - after the frames got so far are handed over
                # the socket reports its error once (SocketCAN's ENETDOWN is cleared by
                # the read that returns it): never swallow it here
                drain_error = exc
            self._take(got)
            if drain_error is not None and self._bus is not None:
                self._on_error(f"recv: {type(drain_error).__name__}: {drain_error}", drain_error)
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2, self.backoff_s[1])
                continue
            if self._bus is not None and self.poll_interval_s > 0:
                # let frames gather in the interface's queue (kernel socket buffer):
                # fewer wake-ups; the drain above takes them all. Only the rest of
                # the interval: a slow drain is never followed by a full wait.
                rest = self.poll_interval_s - (time.monotonic() - drain_start)
                if rest > 0 and self._stop.wait(rest):
                    break
        self.cpu_s = time.thread_time() - cpu0


__all__ = ["BusConfig", "CanSource", "INTERFACES", "CAN_ERR_BUSOFF", "IFF_UP", "STATES"]
