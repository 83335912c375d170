"""The transports the HIL harness plays the ADC over, and the daemon process it tests.

A *rig* is one way of connecting the emulated ADC to the daemon in another process:

- ``slcan``: an emulated USB-CAN adapter on a pseudo-terminal (`hil.slcan_adapter`);
  the daemon opens the pty with python-can's ``slcan`` interface.
- ``udp_multicast``: python-can's ``udp_multicast`` in a network namespace of our
  own (`hil.netns`); the daemon runs inside it (``ip netns exec``).
- ``vcan``: SocketCAN ``vcan0`` where the kernel has it (created when allowed).

python-can's ``virtual`` bus only connects buses inside ONE process, so it cannot
reach a daemon in a process of its own: ``--bus virtual`` is refused here with
that reason (``roughlog run --simulate`` is the in-process way).

Every rig gives the emulator a bus (`adc_bus`), the daemon's ``[sources.adc.can]``
table (`daemon_can_table`), wraps the daemon's command line (`wrap`) and reports
its own counters (`counters`).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from edge.errors import RoughlogError
from hil.netns import MULTICAST_GROUP_V4, MULTICAST_PORT, NetNamespace, netns_available, vcan_status

if TYPE_CHECKING:
    import can

# python-can and the slcan adapter are imported by the rigs that use them: the daemon's
# process handling (DaemonProcess, NotifyListener) stays cheap to import, which the HIL
# player in the guest needs (hil/vm.py: it starts the daemon before its own imports)

BUS_NAMES = ("slcan", "udp_multicast", "vcan", "virtual")


class RigUnavailable(RoughlogError, RuntimeError):
    """This machine cannot provide the transport; the message says why."""


def bus_availability() -> dict[str, tuple[bool, str]]:
    """Per bus name: (available, reason if not)."""
    out: dict[str, tuple[bool, str]] = {}
    out["vcan"] = vcan_status()
    out["udp_multicast"] = netns_available()
    out["slcan"] = (True, "")
    out["virtual"] = (False, "python-can's virtual bus does not cross processes; the daemon runs in its own "
                             "(use `roughlog run --simulate` for the in-process simulated tram)")
    return out


def best_bus() -> str:
    """The best transport this machine has: real SocketCAN, else udp_multicast in a
    namespace (highest throughput, needs root), else slcan on a pty."""
    avail = bus_availability()
    for name in ("vcan", "udp_multicast", "slcan"):
        if avail[name][0]:
            return name
    return "slcan"  # pragma: no cover - slcan is always available


class Rig:
    name = "?"
    fd = True

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    adc_bus: can.BusABC

    def daemon_can_table(self) -> dict[str, Any]:  # pragma: no cover - overridden
        raise NotImplementedError

    def wrap(self, argv: Sequence[str]) -> list[str]:
        return list(argv)

    def wait_host_ready(self, timeout_s: float) -> bool:
        """True once the daemon has opened its end (where the rig can tell)."""
        return True

    def host_closed(self) -> None:
        """The daemon went away (killed): forget that it had opened its end."""

    def counters(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass


class SlcanRig(Rig):
    name = "slcan"

    def __init__(self, fd: bool = True) -> None:
        self.fd = fd
        from hil.slcan_adapter import SlcanAdapter

        self.adapter = SlcanAdapter().start()
        self.adc_bus = self.adapter.bus

    def daemon_can_table(self) -> dict[str, Any]:
        # sleep_after_open: python-can waits 2 s by default for a USB device to boot.
        return {"interface": "slcan", "channel": self.adapter.slave_path, "bitrate": 500_000,
                "fd": self.fd, "options": {"sleep_after_open": 0.05}}

    def wait_host_ready(self, timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.adapter.is_open:
                return True
            time.sleep(0.02)
        return self.adapter.is_open

    def host_closed(self) -> None:
        self.adapter.opened.clear()
        # a killed host sends no 'C': the adapter stays open and its frames pile up in
        # the pty until the next host opens it, as with a real USB adapter.

    def counters(self) -> dict[str, Any]:
        return {"adapter": self.adapter.counters.as_dict(), "pty_bytes_overrun": self.adapter.pty.bytes_overrun}

    def close(self) -> None:
        self.adapter.close()


class UdpMulticastRig(Rig):
    name = "udp_multicast"

    def __init__(self, fd: bool = True, port: int = MULTICAST_PORT) -> None:
        ok, why = netns_available()
        if not ok:
            raise RigUnavailable(f"udp_multicast needs a network namespace of our own: {why}")
        self.fd = fd
        self.port = port
        self.ns = NetNamespace().create()
        try:
            self.adc_bus = self.ns.udp_multicast_bus(fd=fd, port=port)
        except Exception:
            self.ns.destroy()
            raise

    def daemon_can_table(self) -> dict[str, Any]:
        return {"interface": "udp_multicast", "channel": MULTICAST_GROUP_V4, "fd": self.fd,
                "options": {"port": self.port}}

    def wrap(self, argv: Sequence[str]) -> list[str]:
        return self.ns.wrap(argv)

    def counters(self) -> dict[str, Any]:
        return {"netns": self.ns.name}

    def close(self) -> None:
        try:
            self.adc_bus.shutdown()
        finally:
            self.ns.destroy()


class VcanRig(Rig):
    name = "vcan"

    def __init__(self, fd: bool = True, channel: str = "vcan0") -> None:
        ok, why = vcan_status(channel)
        if not ok:
            raise RigUnavailable(f"{why} (`roughlog hil --bus vcan --vm` runs it in a qemu guest)")
        self.fd = fd
        self.channel = channel
        self.link_changes: list[dict[str, Any]] = []
        self._flap: Any = None
        import can

        self.adc_bus = can.Bus(interface="socketcan", channel=channel, fd=fd)

    @staticmethod
    def can_table(channel: str = "vcan0", fd: bool = True) -> dict[str, Any]:
        """The daemon's ``[sources.adc.can]`` table for SocketCAN `channel`."""
        return {"interface": "socketcan", "channel": channel, "fd": fd, "options": {}}

    def daemon_can_table(self) -> dict[str, Any]:
        return self.can_table(self.channel, self.fd)

    def flap_link(self, at_s: float, for_s: float, wall_of: Any) -> None:
        """From run time `at_s` for `for_s` seconds, the interface down (``ip link set
        CHANNEL down`` / ``up``: what a SocketCAN driver does when the controller is
        restarted), in a thread; `wall_of(run_time_s)` maps run time to monotonic time."""
        import threading

        def flap() -> None:
            for t_run, state in ((at_s, "down"), (at_s + for_s, "up")):
                delay = wall_of(t_run) - time.monotonic()
                if self._flap_stop.wait(max(0.0, delay)) and state == "down":
                    return
                p = subprocess.run(["ip", "link", "set", self.channel, state], capture_output=True, text=True)
                self.link_changes.append({"state": state, "run_time_s": round(t_run, 3), "rc": p.returncode,
                                          "error": p.stderr.strip()})

        self._flap_stop = threading.Event()
        self._flap = threading.Thread(target=flap, name="hil-link-flap", daemon=True)
        self._flap.start()

    def counters(self) -> dict[str, Any]:
        return {"link_changes": list(self.link_changes)} if self.link_changes else {}

    def close(self) -> None:
        if self._flap is not None:
            self._flap_stop.set()  # an interface set down is always set up again
            self._flap.join(10)
        self.adc_bus.shutdown()


def open_rig(name: str, fd: bool = True) -> Rig:
    """The rig for bus `name`; RigUnavailable (saying why) where this machine lacks it."""
    if name == "slcan":
        return SlcanRig(fd=fd)
    if name == "udp_multicast":
        return UdpMulticastRig(fd=fd)
    if name == "vcan":
        return VcanRig(fd=fd)
    if name == "virtual":
        raise RigUnavailable(bus_availability()["virtual"][1])
    raise ValueError(f"unknown bus {name!r}; choose one of {', '.join(BUS_NAMES)}")


# ---------------------------------------------------------------------------- the daemon


#: nice value of the daemon under test where allowed (root): on the tram it has the
#: computer to itself; on a shared development machine it is given the CPU first.
DAEMON_NICE = -5


def _daemon_priority() -> None:  # runs in the child before exec
    try:
        os.setpriority(os.PRIO_PROCESS, 0, DAEMON_NICE)
    except OSError:
        pass


class NotifyListener:
    """A service manager's end of sd_notify(3): a datagram socket at `path` that the
    daemon finds in ``NOTIFY_SOCKET``; collects READY=1 / STATUS= / STOPPING=1 as systemd would."""

    def __init__(self, path: Path) -> None:
        import socket
        import threading

        self.path = Path(path)
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(str(self.path))
        self._sock.settimeout(0.2)
        self.ready = threading.Event()
        self.stopping = threading.Event()
        self.ready_count = 0
        self.last_status: str | None = None
        self.watchdogs = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="hil-notify", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65536)
            except OSError:
                continue
            for line in data.decode("utf-8", "replace").splitlines():
                key, _, value = line.partition("=")
                if key == "READY" and value == "1":
                    self.ready_count += 1
                    self.ready.set()
                elif key == "STATUS":
                    self.last_status = value
                elif key == "STOPPING":
                    self.stopping.set()
                elif key == "WATCHDOG":
                    self.watchdogs += 1

    def expect_restart(self) -> None:
        self.ready.clear()
        self.stopping.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._sock.close()
        try:
            self.path.unlink()
        except OSError:
            pass


class DaemonProcess:
    """The real `roughlog run --config FILE` in a process of its own.

    stdout/stderr go to `log_path` (appended across restarts). `wrap` prefixes the
    command (``ip netns exec NAME``). With `speedup` != 1 the daemon runs under
    `hil.timewarp` (its monotonic clock scaled to the playback's pace).
    """

    def __init__(self, config_path: Path, log_path: Path, wrap=lambda argv: list(argv),
                 extra_args: Sequence[str] = (), speedup: float = 1.0,
                 notify_socket: Path | None = None) -> None:
        self.speedup = float(speedup)
        self.notify_socket = notify_socket
        self.config_path = Path(config_path)
        self.log_path = Path(log_path)
        self.wrap = wrap
        self.extra_args = list(extra_args)
        self.proc: subprocess.Popen | None = None
        self.starts = 0
        self.exit_codes: list[int] = []

    @property
    def argv(self) -> list[str]:
        warp = [] if self.speedup == 1.0 else ["-m", "hil.timewarp", "--speedup", repr(self.speedup), "--"]
        return self.wrap([sys.executable, *warp, "-m", "edge.cli", "run", "--config", str(self.config_path),
                          *self.extra_args])

    def start(self) -> None:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        if self.notify_socket is not None:
            env["NOTIFY_SOCKET"] = str(self.notify_socket)
        log = open(self.log_path, "ab")
        try:
            self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                         stdin=subprocess.DEVNULL, start_new_session=True,
                                         preexec_fn=_daemon_priority)
        finally:
            log.close()
        self.starts += 1

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def terminate(self, timeout_s: float = 30.0) -> int:
        """SIGTERM and wait; SIGKILL after `timeout_s` (then the code is recorded as such)."""
        p = self.proc
        if p is None:
            return 0
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.exit_codes.append(p.returncode)
        self.proc = None
        return p.returncode

    def kill(self) -> int:
        """SIGKILL (a power cut of the daemon) and reap."""
        p = self.proc
        if p is None:
            return 0
        if p.poll() is None:
            p.kill()
        p.wait(10)
        self.exit_codes.append(p.returncode)
        self.proc = None
        return p.returncode

    def log_tail(self, n_lines: int = 40) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n_lines:])


__all__ = ["BUS_NAMES", "Rig", "SlcanRig", "UdpMulticastRig", "VcanRig", "RigUnavailable", "open_rig",
           "best_bus", "bus_availability", "DaemonProcess", "NotifyListener"]
