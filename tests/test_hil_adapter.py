"""The emulated slcan adapter against python-can's real slcan interface on a real pty,
and the HIL network namespace against python-can's real udp_multicast bus."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import can

from hil.netns import MULTICAST_GROUP_V4, MULTICAST_PORT, NetNamespace, vcan_status
from hil.slcan_adapter import SlcanAdapter, encode_frame, open_host_bus
from tests.conftest import require_root, require_tool


def _recv_n(bus: can.BusABC, n: int, timeout_s: float = 5.0) -> list[can.Message]:
    out: list[can.Message] = []
    t_end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        m = bus.recv(0.1)
        if m is not None:
            out.append(m)
    return out


def _wait(pred, timeout_s: float = 2.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


FRAMES = [
    can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes([1, 2, 3])),
    can.Message(arbitration_id=0x1ABCDE0F, is_extended_id=True, data=bytes(range(8))),
    can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
    can.Message(arbitration_id=0x321, is_extended_id=False, is_fd=True, data=bytes(range(64))),
    can.Message(arbitration_id=0x10203, is_extended_id=True, is_fd=True, data=bytes(range(12))),
    can.Message(arbitration_id=0x055, is_extended_id=False, is_fd=True, bitrate_switch=True,
                data=bytes(range(100, 132))),
    can.Message(arbitration_id=0x0AA, is_extended_id=False, is_remote_frame=True, dlc=4),
]


def test_python_can_slcan_host_receives_every_frame_kind():
    with SlcanAdapter() as adapter:
        host = open_host_bus(adapter.slave_path)
        try:
            assert adapter.opened.wait(2.0), "the host never sent O"
            assert _wait(lambda: adapter.is_open)
            assert adapter.bitrate == 500_000  # python-can sent S6 before O
            for m in FRAMES:
                adapter.bus.send(m)
            got = _recv_n(host, len(FRAMES))
            assert len(got) == len(FRAMES)
            for sent, rx in zip(FRAMES, got):
                assert rx.arbitration_id == sent.arbitration_id
                assert rx.is_extended_id == sent.is_extended_id
                assert rx.is_fd == sent.is_fd
                assert rx.bitrate_switch == sent.bitrate_switch
                assert rx.is_remote_frame == sent.is_remote_frame
                if not sent.is_remote_frame:
                    assert bytes(rx.data) == bytes(sent.data)
            # the adapter's writer counts a frame once its write returned, which can be after the host read it
            assert _wait(lambda: adapter.counters.frames_to_host == len(FRAMES)), adapter.counters
            # the adapter answers the identification commands python-can offers
            assert host.get_version(1.0) == (10, 13)
            assert host.get_serial_number(1.0) == "HIL1"
            # host → CAN side
            host.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x09\x08"))
            m = adapter.bus.recv(2.0)
            assert m is not None and m.arbitration_id == 0x42 and bytes(m.data) == b"\x09\x08"
        finally:
            host.shutdown()
        assert _wait(lambda: not adapter.is_open)
        assert adapter.counters.closes == 1


def test_frames_before_open_and_after_close_are_not_delivered_and_are_counted():
    with SlcanAdapter() as adapter:
        adapter.bus.send(FRAMES[0])
        assert adapter.counters.frames_while_closed == 1
        host = open_host_bus(adapter.slave_path)
        try:
            assert _wait(lambda: adapter.is_open)
            adapter.set_bus_off(True)
            adapter.bus.send(FRAMES[1])
            adapter.set_bus_off(False)
            adapter.bus.send(FRAMES[2])
            got = _recv_n(host, 2, timeout_s=1.0)
            assert [m.arbitration_id for m in got] == [FRAMES[2].arbitration_id]
            assert adapter.counters.frames_while_closed == 2
        finally:
            host.shutdown()


def test_adapter_overruns_when_the_host_stops_reading_and_counts_it():
    with SlcanAdapter(buffer_bytes=32768) as adapter:
        host = open_host_bus(adapter.slave_path)
        try:
            assert _wait(lambda: adapter.is_open)
            fd64 = FRAMES[3]
            for _ in range(2000):  # ~270 kB: far more than the adapter and the pty buffer
                adapter.bus.send(fd64)
            c = adapter.counters
            # the FIFO (32 kB) and the pty (~20 kB) hold a few hundred frames, no more
            assert 2000 - 450 < c.frames_overrun < 2000 - 200
            got = len(_recv_n(host, 2000, timeout_s=3.0))
            assert got == c.frames_to_host == 2000 - c.frames_overrun
        finally:
            host.shutdown()


def test_bad_commands_get_the_error_byte():
    with SlcanAdapter() as adapter:
        os.write(os.open(adapter.slave_path, os.O_RDWR | os.O_NOCTTY), b"Qxyz\rK\rS6\r")
        assert _wait(lambda: adapter.counters.commands >= 3)
        assert adapter.counters.bad_commands == 1  # 'K' is no slcan command


def test_encode_frame_matches_the_lawicel_text():
    assert encode_frame(FRAMES[0]) == b"t1233010203\r"
    assert encode_frame(FRAMES[1]) == b"T1ABCDE0F80001020304050607\r"
    assert encode_frame(FRAMES[6]) == b"r0AA4\r"
    # FD: DLC code F = 64 bytes; 12 bytes is code 9
    assert encode_frame(FRAMES[3]).startswith(b"d321F000102")
    assert encode_frame(FRAMES[4]).startswith(b"D000102039000102")
    assert encode_frame(FRAMES[0], timestamp_ms=61234) == b"t1233010203" + b"04D2" + b"\r"


# ---------------------------------------------------------------- network namespace

def test_netns_has_only_loopback_and_carries_udp_multicast_to_a_process_inside():
    require_root()
    require_tool("ip")
    with NetNamespace() as ns:
        assert ns.interfaces() == ["lo"]
        tx = ns.udp_multicast_bus()
        child = ns.popen(
            [sys.executable, "-c",
             "import can, sys\n"
             f"b = can.Bus(interface='udp_multicast', channel='{MULTICAST_GROUP_V4}', port={MULTICAST_PORT}, fd=True)\n"
             "print('ready', flush=True)\n"
             "n = 0\n"
             "while True:\n"
             "    m = b.recv(1.5)\n"
             "    if m is None: break\n"
             "    n += 1\n"
             "print(n, flush=True)\n"
             "b.shutdown()\n"],
            stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            for i in range(300):
                tx.send(can.Message(arbitration_id=i, is_extended_id=False, is_fd=True, data=bytes(64)))
                if i % 50 == 49:
                    time.sleep(0.01)
            out, _ = child.communicate(timeout=15)
            assert int(out.strip()) == 300
        finally:
            if child.poll() is None:
                child.kill()
            tx.shutdown()
        name = ns.name
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert name not in listed


def test_vcan_status_says_why_when_there_is_no_socketcan():
    ok, why = vcan_status()
    if ok:
        assert why == ""
    else:
        assert why and ("SocketCAN" in why or "vcan" in why or "AF_CAN" in why)
