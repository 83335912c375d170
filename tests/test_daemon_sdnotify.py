"""sd_notify protocol against a real AF_UNIX datagram socket (as systemd listens)."""

from __future__ import annotations

import os
import socket

from edge.service.sdnotify import Notifier


def _listen(path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    return s


def test_messages_arrive_as_datagrams(tmp_path):
    path = tmp_path / "notify"
    with _listen(path) as s:
        n = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())})
        assert n.enabled and n.watchdog_interval_s == 2.0
        assert n.ready("sources open")
        assert s.recv(4096) == b"READY=1\nSTATUS=sources open"
        assert n.watchdog()
        assert s.recv(4096) == b"WATCHDOG=1"
        assert n.status("line1\nline2")  # a newline would start a new assignment
        assert s.recv(4096) == b"STATUS=line1 line2"
        assert n.stopping()
        assert s.recv(4096) == b"STOPPING=1\nSTATUS=stopping"
        n.close()


def test_abstract_namespace_socket():
    name = f"roughlog-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    with s:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.watchdog()
        assert s.recv(100) == b"WATCHDOG=1"


def test_no_socket_is_a_no_op_and_a_vanished_manager_is_survived(tmp_path):
    n = Notifier({})
    assert not n.enabled and n.ready("x") is False and n.watchdog_interval_s is None
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    assert n.watchdog() is False and n.errors == 1


def test_watchdog_for_another_pid_is_ignored():
    n = Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert n.watchdog_usec is None
