"""The daemon's slcan transport (`drivers.slcan_bus.SlcanBus` read by `drivers.can_source.CanSource`)
against the emulated USB-CAN adapter on a real pty.

The open-time link failure (CHANGELOG, "Known open defects"): the reader thread's
drain of the interface ended only when the interface was empty or after 4096
frames. python-can's slcan parses byte by byte (~1.4 ms of CPU per FD frame), so on a
loaded machine the reader never found it empty, and `check` got nothing for 4096
frames (~12 s at 340 frames/s) while the adapter overran; a stop then waited out its
join and shut the port under the reader ("Could not read from serial device").
"""

from __future__ import annotations

import threading
import time

import can
import pytest

from drivers.can_source import DRAIN_MAX_FRAMES, BusConfig, CanSource
from drivers.slcan_bus import MAX_LINE_BYTES, SlcanBus, open_slcan
from hil.slcan_adapter import SlcanAdapter, open_host_bus

FRAMES = [
    can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes([1, 2, 3])),
    can.Message(arbitration_id=0x1ABCDE0F, is_extended_id=True, data=bytes(range(8))),
    can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""),
    can.Message(arbitration_id=0x321, is_extended_id=False, is_fd=True, data=bytes(range(64))),
    can.Message(arbitration_id=0x10203, is_extended_id=True, is_fd=True, data=bytes(range(12))),
    can.Message(arbitration_id=0x055, is_extended_id=False, is_fd=True, bitrate_switch=True,
                data=bytes(range(100, 132))),
    can.Message(arbitration_id=0x1000055, is_extended_id=True, is_fd=True, bitrate_switch=True,
                data=bytes(range(48))),
    can.Message(arbitration_id=0x0AA, is_extended_id=False, is_remote_frame=True, dlc=4),
    can.Message(arbitration_id=0x0AB, is_extended_id=True, is_remote_frame=True, dlc=2),
]


def _wait(pred, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def _recv_n(bus: can.BusABC, n: int, timeout_s: float) -> list[can.Message]:
    out: list[can.Message] = []
    t_end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        m = bus.recv(0.1)
        if m is not None:
            out.append(m)
    return out


def _key(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_fd, m.bitrate_switch, m.dlc,
            bytes(m.data))


@pytest.mark.parametrize("timestamps", [False, True])
def test_chunked_reader_gives_what_python_cans_own_slcan_gives(timestamps):
    """Peer check: the same frames through the adapter, read once by python-can's `slcanBus`
    and once by `SlcanBus`, give the same messages (every frame kind, with and without
    the adapter's timestamps), and the replies to commands still come through."""
    got = {}
    for name, opener in (("python-can", open_host_bus), ("roughlog", lambda p: open_slcan(p, bitrate=500_000,
                                                                                         sleep_after_open=0.05))):
        with SlcanAdapter() as adapter:
            host = opener(adapter.slave_path)
            try:
                assert _wait(lambda: adapter.is_open, 5.0), "the host never sent O"
                adapter.timestamps = timestamps
                for _ in range(20):
                    for m in FRAMES:
                        adapter.bus.send(m)
                got[name] = [_key(m) for m in _recv_n(host, 20 * len(FRAMES), 20.0)]
                assert host.get_version(5.0) == (10, 13)  # 'V' -> 'V1013': a reply read by _read
            finally:
                host.shutdown()
    assert len(got["python-can"]) == 20 * len(FRAMES)
    assert got["roughlog"] == got["python-can"]
    assert got["roughlog"][:len(FRAMES)] == [_key(m) for m in FRAMES]


def test_a_malformed_line_is_skipped_and_counted_and_the_link_stays_up():
    """A host that opens in the middle of a line, or line noise: the bad line is counted
    and skipped; the frames after it arrive; the bus is not reopened."""
    with SlcanAdapter() as adapter:
        src = CanSource(BusConfig("slcan", adapter.slave_path, {"bitrate": 500_000, "fd": True})).start()
        try:
            assert _wait(lambda: adapter.is_open, 5.0)
            adapter.bus.send(FRAMES[0])
            got: list = []
            t_end = time.monotonic() + 20.0
            while not got and time.monotonic() < t_end:
                got += src.get_batch(100, 0.1)[0]
            # the end of a line (its start lost), a bad hex digit, a cut line, a run with no terminator
            adapter.pty.write(b"CDEF0102\r" + b"t123ZZ\r" + b"T1234\r" + b"d3210" + b"0" * (MAX_LINE_BYTES + 10))
            adapter.pty.write(b"\r")
            for m in FRAMES[1:4]:
                adapter.bus.send(m)
            while len(got) < 4 and time.monotonic() < t_end:
                got += src.get_batch(100, 0.1)[0]
            assert [_key(m) for m in got] == [_key(m) for m in FRAMES[:4]]
            assert src.counters.reopens == 0 and src.last_error is None, src.last_error
            bus = src._bus
            assert isinstance(bus, SlcanBus)
            assert bus.lines_malformed >= 3, bus.lines_malformed
        finally:
            src.stop()


def test_a_reader_behind_the_adapter_hands_frames_over_and_stops_promptly():
    """The regression test of the open-time failure: a reader slower than the frames arrive
    (python-can's own byte-wise slcan reader, ~700 FD frames/s at most, against a burst
    into a large adapter FIFO) never finds the interface empty; the consumer must still
    get frames long before the reader has parsed DRAIN_MAX_FRAMES of them, in order,
    and a stop in the middle of the backlog must return at once and leave no read error."""
    n = DRAIN_MAX_FRAMES + 512
    with SlcanAdapter(buffer_bytes=n * 200) as adapter:
        slow = open_host_bus(adapter.slave_path, fd=True)  # python-can's slcanBus
        src = CanSource(BusConfig("slcan", adapter.slave_path, {"bitrate": 500_000, "fd": True}), bus=slow)
        src.start()
        sender = threading.Thread(daemon=True, target=lambda: [
            adapter.bus.send(can.Message(arbitration_id=0x120, is_fd=True, data=k.to_bytes(4, "big") + bytes(60)))
            for k in range(n)])
        try:
            assert _wait(lambda: adapter.is_open, 5.0)
            sender.start()
            first: list = []
            t_end = time.monotonic() + 60.0
            while not first and time.monotonic() < t_end:
                first = src.get_batch(n, 0.05, linger_s=0.0)[0]
            assert first, "nothing handed over"
            # handed over while the reader is still parsing the backlog, not after 4096 frames
            assert len(first) < DRAIN_MAX_FRAMES // 2, len(first)
            got = list(first)
            while len(got) < 2 * len(first) + 10 and time.monotonic() < t_end:
                got += src.get_batch(n, 0.1, linger_s=0.0)[0]
            assert [int.from_bytes(m.data[:4], "big") for m in got] == list(range(len(got)))
            assert src.frames_received < n  # the backlog is still there
            # stop mid-backlog: prompt, and no error from a port closed under the reader
            t0 = time.monotonic()
            src.stop(timeout_s=10.0)
            stop_s = time.monotonic() - t0
            assert src._thread is not None and not src._thread.is_alive()
            assert stop_s < 2.0, stop_s
            assert src.last_error is None, src.last_error
        finally:
            src.stop()
            sender.join(10.0)


def test_an_adapter_that_is_not_there_at_open_is_retried_and_recovers(tmp_path):
    """A link that fails at open (the USB adapter plugged in after the daemon started: its
    device node appears later) is retried with backoff, and frames flow once it is there."""
    node = tmp_path / "ttyACM0"
    with SlcanAdapter() as adapter:
        src = CanSource(BusConfig("slcan", str(node), {"bitrate": 500_000, "fd": True}),
                        backoff_s=(0.05, 0.2)).start()
        try:
            assert _wait(lambda: src.counters.bus_errors >= 2, 10.0), src.counters
            assert not src.is_open and src.last_error and str(node) in src.last_error, src.last_error
            node.symlink_to(adapter.slave_path)  # plugged in
            assert _wait(lambda: adapter.is_open, 10.0), src.last_error
            for m in FRAMES[:3]:
                adapter.bus.send(m)
            got: list = []
            t_end = time.monotonic() + 20.0
            while len(got) < 3 and time.monotonic() < t_end:
                got += src.get_batch(100, 0.1)[0]
            assert [_key(m) for m in got] == [_key(m) for m in FRAMES[:3]]
            assert src.is_open
        finally:
            src.stop()
