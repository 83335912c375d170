"""Private network namespaces for python-can ``udp_multicast``, and vcan0 where SocketCAN exists.

`NetNamespace` creates a namespace holding only ``lo``, with multicast enabled on
that loopback and ``224.0.0.0/4`` routed to it (docs/hil.md: the only setup under
which IPv4 multicast works in a bare namespace; IPv6 on lo delivers nothing). No
real interface is ever touched, so no frame can leave the machine. Programs run in
it with ``ip netns exec`` (`wrap`, `popen`); sockets of THIS process are created in
it with `entered()` (``setns(2)`` on the calling thread only: a socket keeps the
namespace it was created in after the thread switches back).

`vcan_status()` tries to create ``vcan0`` and says why it cannot (these
development kernels have no SocketCAN at all).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import shutil
import socket
import subprocess
import threading
from typing import Any, Iterator, Sequence

from edge.errors import RoughlogError

CLONE_NEWNET = 0x40000000

#: The IPv4 multicast group and port the HIL uses for python-can udp_multicast
#: (python-can's own IPv4 default group; the namespace keeps it off any real network).
MULTICAST_GROUP_V4 = "239.74.163.2"
MULTICAST_PORT = 43113


class NetnsError(RoughlogError, RuntimeError):
    """A namespace could not be created or used; the message says which command failed."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    ip = shutil.which("ip")
    if ip is None:
        raise NetnsError("the program 'ip' (iproute2) is not installed")
    p = subprocess.run([ip, *args], capture_output=True, text=True)
    if check and p.returncode != 0:
        raise NetnsError(f"'ip {' '.join(args)}' failed: {p.stderr.strip() or p.returncode}")
    return p


def netns_available() -> tuple[bool, str]:
    """(True, "") when this process may create network namespaces, else (False, why)."""
    if shutil.which("ip") is None:
        return False, "the program 'ip' (iproute2) is not installed"
    if os.geteuid() != 0:
        return False, "creating a network namespace needs root"
    return True, ""


class NetNamespace:
    """A network namespace of our own with only a multicast-capable loopback.

    Parameters
    ----------
    name : str, optional
        Namespace name (default ``roughlog-hil-<pid>-<n>``).

    Use as a context manager; `destroy()` removes it (and so kills nothing of
    ours: processes started in it are the caller's to stop first).
    """

    _count = 0
    _count_lock = threading.Lock()

    def __init__(self, name: str | None = None) -> None:
        if name is None:
            with NetNamespace._count_lock:
                NetNamespace._count += 1
                name = f"roughlog-hil-{os.getpid()}-{NetNamespace._count}"
        self.name = name
        self.created = False

    @property
    def path(self) -> str:
        return f"/var/run/netns/{self.name}"

    def create(self) -> "NetNamespace":
        ok, why = netns_available()
        if not ok:
            raise NetnsError(why)
        _ip("netns", "add", self.name)
        self.created = True
        try:
            _ip("-n", self.name, "link", "set", "lo", "up")
            _ip("-n", self.name, "link", "set", "lo", "multicast", "on")
            _ip("-n", self.name, "route", "add", "224.0.0.0/4", "dev", "lo")
        except NetnsError:
            self.destroy()
            raise
        return self

    def destroy(self) -> None:
        if self.created:
            _ip("netns", "del", self.name, check=False)
            self.created = False

    def __enter__(self) -> "NetNamespace":
        return self.create()

    def __exit__(self, *exc: object) -> None:
        self.destroy()

    def wrap(self, argv: Sequence[str]) -> list[str]:
        """`argv` prefixed to run inside the namespace (``ip netns exec NAME ...``)."""
        return [shutil.which("ip") or "ip", "netns", "exec", self.name, *argv]

    def popen(self, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen:
        return subprocess.Popen(self.wrap(argv), **kwargs)

    def run(self, argv: Sequence[str], **kwargs: Any) -> subprocess.CompletedProcess:
        return subprocess.run(self.wrap(argv), **kwargs)

    @contextlib.contextmanager
    def entered(self) -> Iterator[None]:
        """Run the body with the CALLING THREAD in this namespace (sockets made here stay in it)."""
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        target = os.open(self.path, os.O_RDONLY)
        try:
            if libc.setns(target, CLONE_NEWNET) != 0:
                e = ctypes.get_errno()
                raise NetnsError(f"setns({self.path}) failed: {os.strerror(e)}")
            try:
                yield
            finally:
                if libc.setns(own, CLONE_NEWNET) != 0:  # pragma: no cover - cannot happen as root
                    e = ctypes.get_errno()
                    raise NetnsError(f"setns back to the original namespace failed: {os.strerror(e)}")
        finally:
            os.close(target)
            os.close(own)

    def udp_multicast_bus(self, *, fd: bool = True, group: str = MULTICAST_GROUP_V4,
                          port: int = MULTICAST_PORT, **kwargs: Any):
        """A python-can ``udp_multicast`` bus whose socket lives in this namespace."""
        import can

        with self.entered():
            return can.Bus(interface="udp_multicast", channel=group, port=port, fd=fd, **kwargs)

    def interfaces(self) -> list[str]:
        p = _ip("-n", self.name, "-o", "link", "show")
        return [line.split(":")[1].strip().split("@")[0] for line in p.stdout.splitlines() if ":" in line]


def vcan_status(name: str = "vcan0") -> tuple[bool, str]:
    """Whether SocketCAN interface `name` exists or could be created; the reason if not.

    Tries, in order: an existing interface; ``ip link add dev NAME type vcan`` (and
    set up), as root. Returns (True, "") or (False, a one-line reason).
    """
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
    except OSError as exc:
        return False, f"the kernel has no SocketCAN (socket(AF_CAN, SOCK_RAW, CAN_RAW): {exc.strerror})"
    if shutil.which("ip") is None:
        return False, "the program 'ip' (iproute2) is not installed"
    if _ip("link", "show", name, check=False).returncode == 0:
        _ip("link", "set", name, "up", check=False)
        return True, ""
    if os.geteuid() != 0:
        return False, f"{name} does not exist and creating it needs root"
    p = _ip("link", "add", "dev", name, "type", "vcan", check=False)
    if p.returncode != 0:
        return False, f"cannot create {name}: 'ip link add dev {name} type vcan': {p.stderr.strip()}"
    _ip("link", "set", name, "up", check=False)
    return True, ""


__all__ = ["NetNamespace", "NetnsError", "netns_available", "vcan_status",
           "MULTICAST_GROUP_V4", "MULTICAST_PORT"]
