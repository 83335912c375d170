"""CAN ADC protocol and bus source: DBC agreement, gap/duplicate/reorder repair,
property tests on random frames, real python-can buses (virtual, slcan on a pty)."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.can_adc import (CONFIG_ID, SAMPLE_ID_CLASSIC, SAMPLE_ID_FD, AdcDecoder, AdcEncoder,
                             concat_blocks, decode_config_payload, encode_config_payload,
                             slots_per_frame)
from drivers.can_source import BusConfig, CanSource
from drivers.types import AdcConfig, SampleBlock
from tests.conftest import require_module

DBC = Path(__file__).resolve().parents[1] / "docs" / "protocols" / "can-adc.dbc"


def _counts(n, c, seed=0):
    return np.random.default_rng(seed).integers(-32768, 32768, (n, c)).astype(np.int16)


# ---------------------------------------------------------------- the DBC
def test_dbc_loads_and_decodes_encoder_frames_identically():
    """cantools is an independent reader of the layout: it must see what the encoder wrote."""
    require_module("cantools")
    import cantools
    db = cantools.database.load_file(str(DBC))
    fd = db.get_message_by_frame_id(SAMPLE_ID_FD)
    cl = db.get_message_by_frame_id(SAMPLE_ID_CLASSIC)
    cf = db.get_message_by_frame_id(CONFIG_ID)
    assert (fd.length, fd.is_fd, cl.length, cl.is_fd, cf.length) == (64, True, 8, False, 8)
    x = _counts(70, 4, 1)
    enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.00123), fd=True, first_counter=4_294_967_000)
    msgs = enc.feed(x)
    for i, m in enumerate(msgs):
        d = db.decode_message(m.arbitration_id, m.data)
        assert d["Counter"] == (4_294_967_000 + 7 * i) % 2**32
        vals = [d[f"V{j}"] for j in range(30)]
        assert vals[:28] == x[7 * i:7 * i + 7].ravel().tolist() and vals[28:] == [0, 0]
    enc1 = AdcEncoder(AdcConfig(0, 5000.0, 1, 0.01), fd=False, first_counter=65534)
    m = enc1.feed(x[:6, :1])
    d = db.decode_message(m[1].arbitration_id, m[1].data)
    assert d["Counter"] == (65534 + 3) % 65536 and [d["V0"], d["V1"], d["V2"]] == x[3:6, 0].tolist()
    c = db.decode_message(CONFIG_ID, enc.config_message().data)
    assert (c["NChannels"], c["Version"], c["AdcId"], c["SampleRate"]) == (4, 1, 0, 10000)
    assert c["Scale"] == pytest.approx(0.00123, rel=1e-7)


def test_slots_per_frame_and_refusals():
    assert [slots_per_frame(c, True) for c in (1, 2, 3, 4, 8)] == [30, 15, 10, 7, 3]
    assert [slots_per_frame(c, False) for c in (1, 2, 3)] == [3, 1, 1]
    with pytest.raises(ValueError, match="4 channels do not fit a classic CAN"):
        slots_per_frame(4, False)
    with pytest.raises(ValueError, match="adc_id"):
        AdcEncoder(AdcConfig(16, 1e4, 1, 0.1))
    with pytest.raises(ValueError, match="int16"):
        AdcEncoder(AdcConfig(0, 1e4, 2, 0.1)).feed(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="protocol version"):
        decode_config_payload(b"\x24" + bytes(7))
    with pytest.raises(ValueError, match="scale"):
        decode_config_payload(encode_config_payload(AdcConfig(0, 1e4, 2, 0.1))[:4] + b"\0\0\xc0\x7f")


def test_frames_before_the_first_configuration_are_held_and_decoded_when_it_arrives():
    # a daemon (re)started between two heartbeats must not lose what arrived before one
    x = _counts(7 * 50, 4, 3)
    enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.00123), fd=True, first_counter=100)
    msgs = enc.feed(x)
    dec = AdcDecoder(0, None)
    assert dec.decode_messages(msgs[:30], rx_s=np.arange(30) * 7e-4) == []
    assert dec.counters.frames_unconfigured == 30 and dec.counters.consistent()
    blocks = dec.decode_messages([enc.config_message()] + msgs[30:], rx_s=np.arange(51) * 7e-4 + 0.021)
    blocks += dec.flush()
    counters, samples, valid = concat_blocks(blocks)
    assert counters.tolist() == list(range(100, 100 + 350)) and valid.all()
    np.testing.assert_array_equal(samples, x)
    assert dec.counters.frames_unconfigured == 0 and dec.counters.frames_ok == 50 and dec.counters.consistent()
    # the hold is bounded: beyond it the oldest frames stay counted as unconfigured
    dec = AdcDecoder(0, None, max_unconfigured_frames=10)
    dec.decode_messages(msgs[:30], rx_s=np.arange(30) * 7e-4)
    blocks = dec.decode_messages([enc.config_message()], rx_s=[0.03]) + dec.flush()
    counters, _, valid = concat_blocks(blocks)
    assert counters[valid].min() == 100 + 7 * 20 and dec.counters.frames_unconfigured == 20
    assert dec.counters.consistent()


# ---------------------------------------------------------------- the recorded stream
def _damaged_order(nf, rng, lost_frac=0.01, dup_frac=0.005, n_swaps=6):
    frames = list(range(nf))
    lost = set(rng.choice(nf - 1, int(nf * lost_frac), replace=False).tolist())  # the last one arrives
    order = [i for i in frames if i not in lost]
    dups = rng.choice(order, int(nf * dup_frac), replace=False).tolist()
    for d in dups:
        order.insert(order.index(d) + 1 + int(rng.integers(0, 3)), d)
    swapped = 0
    while swapped < n_swaps:
        j = int(rng.integers(0, len(order) - 4))
        if order[j] != order[j + 3]:
            order[j], order[j + 3] = order[j + 3], order[j]
            swapped += 1
    return order, lost, dups


@pytest.mark.parametrize("fd,n_ch,first", [(True, 4, 2**32 - 5000), (False, 1, 65000), (False, 3, 0)])
def test_recorded_stream_every_surviving_sample_at_its_index(fd, n_ch, first):
    rng = np.random.default_rng(7)
    enc = AdcEncoder(AdcConfig(2, 10000.0, n_ch, 0.002), fd=fd, first_counter=first)
    k = enc.k
    n = 60000 // k * k
    x = _counts(n, n_ch, 3)
    msgs = enc.feed(x)
    nf = len(msgs)
    order, lost, dups = _damaged_order(nf, rng)
    stream = [enc.config_message()] + [msgs[i] for i in order]
    rx = np.arange(len(stream)) * 1e-4
    dec = AdcDecoder(2)
    blocks: list[SampleBlock] = []
    for a in range(0, len(stream), 37):          # batches as a bus reader hands them over
        blocks += dec.decode_messages(stream[a:a + 37], rx[a:a + 37])
    blocks += dec.flush()
    cnt, s, v = concat_blocks(blocks)
    assert np.all(np.diff(cnt) == 1) and cnt[0] == first and cnt[-1] == first + n - 1
    expected_valid = np.ones(n, bool)
    for f in lost:
        expected_valid[f * k:(f + 1) * k] = False
    assert np.array_equal(v, expected_valid)
    assert np.array_equal(s[v], x[v])
    assert not s[~v].any()
    c = dec.counters
    assert c.consistent()
    assert (c.frames_ok, c.frames_lost, c.frames_duplicated) == (nf - len(lost), len(lost), len(dups))
    assert c.frames_reordered >= 6 and c.samples_lost == len(lost) * k and c.frames_late == 0


def test_unknown_id_wrong_length_error_frames_are_counted_and_skipped():
    enc = AdcEncoder(AdcConfig(0, 10000.0, 2, 0.01), fd=True)
    good = enc.feed(_counts(45, 2))
    std = dict(is_extended_id=False)
    junk = [can.Message(arbitration_id=0x123, data=bytes(8), **std),
            can.Message(arbitration_id=SAMPLE_ID_FD, data=bytes(12), is_fd=True, **std),
            can.Message(arbitration_id=SAMPLE_ID_FD, is_extended_id=True, data=bytes(64), is_fd=True),
            can.Message(arbitration_id=0x4, is_error_frame=True),
            can.Message(arbitration_id=CONFIG_ID, data=b"\x12\x05" + bytes(6), **std)]   # adc id 5 != 0
    dec = AdcDecoder(0, AdcConfig(0, 10000.0, 2, 0.01))
    blocks = dec.decode_messages(good[:1] + junk + good[1:], [0.0] * 8) + dec.flush()
    c = dec.counters
    assert (c.unknown_id, c.bad_length, c.bus_errors, c.bad_config, c.frames_ok) == (2, 1, 1, 1, 3)
    assert c.consistent() and c.frames_in == 7
    cnt, s, v = concat_blocks(blocks)
    assert v.all() and cnt.size == 45


def test_config_change_flushes_and_unconfigured_frames_are_held_until_configured():
    enc = AdcEncoder(AdcConfig(0, 10000.0, 2, 0.01), fd=True)
    dec = AdcDecoder(0)
    early = enc.feed(_counts(30, 2))
    assert dec.decode_messages(early, [0.0] * 2) == []
    assert dec.counters.frames_unconfigured == 2
    out = dec.decode_messages([enc.config_message()] + enc.feed(_counts(30, 2)), [0.1] * 3)
    out += dec.flush()
    assert sum(b.n_samples for b in out) == 60 and out[0].first_counter == 0
    assert dec.counters.frames_unconfigured == 0
    enc2 = AdcEncoder(AdcConfig(0, 5000.0, 3, 0.02), fd=True, first_counter=100)
    out = dec.decode_messages([enc2.config_message()] + enc2.feed(_counts(20, 3)), [0.2] * 3) + dec.flush()
    assert dec.counters.config_changes == 1 and out[-1].n_channels == 3 and out[-1].sample_rate_hz == 5000.0
    assert dec.counters.consistent()


def test_adc_restart_and_long_gap_do_not_materialise_huge_blocks():
    enc = AdcEncoder(AdcConfig(0, 10000.0, 1, 0.01), fd=True, first_counter=5_000_000)
    dec = AdcDecoder(0, AdcConfig(0, 10000.0, 1, 0.01))
    a = enc.feed(_counts(300, 1))
    enc.counter = 9_000_000                 # 400 s of silence: a new block, no 4e6 invalid rows
    b = enc.feed(_counts(300, 1))
    enc.counter = 0                          # the ADC rebooted
    r = enc.feed(_counts(300, 1))
    blocks = dec.decode_messages(a + b + r, np.arange(30) * 0.01) + dec.flush()
    assert max(bl.n_samples for bl in blocks) <= 300
    starts = [bl.first_counter for bl in blocks]
    assert 5_000_000 in starts and 9_000_000 in starts and 0 in starts
    assert dec.counters.restarts == 1 and dec.counters.samples_lost == 4_000_000 - 300
    assert sum(int(bl.valid.sum()) for bl in blocks) == 900


# ---------------------------------------------------------------- property tests
frame_st = st.builds(
    lambda aid, data, ext, fd: (aid, data, ext, fd),
    st.one_of(st.sampled_from([SAMPLE_ID_FD, SAMPLE_ID_CLASSIC, CONFIG_ID, SAMPLE_ID_FD + 1]),
              st.integers(0, 0x7FF)),
    st.one_of(st.binary(min_size=0, max_size=64), st.binary(min_size=64, max_size=64),
              st.binary(min_size=8, max_size=8)),
    st.booleans(), st.booleans())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frame_st, max_size=60), st.integers(1, 8))
def test_random_frames_never_raise_and_counters_add_up(frames, n_ch):
    dec = AdcDecoder(0, AdcConfig(0, 10000.0, n_ch, 0.01))
    msgs = []
    for aid, data, ext, fd in frames:
        msgs.append(can.Message(arbitration_id=aid, data=data, is_extended_id=ext and aid > 0x7FF,
                                is_fd=fd or len(data) > 8))
    n_valid = n_invalid = 0
    blocks = []
    for a in range(0, len(msgs), 7):
        blocks += dec.decode_messages(msgs[a:a + 7], np.full(len(msgs[a:a + 7]), a * 1e-3))
    blocks += dec.flush()
    for b in blocks:
        assert b.samples.shape == (b.n_samples, b.n_channels) and b.valid.shape == (b.n_samples,)
        n_valid += int(b.valid.sum())
        n_invalid += b.n_lost
    c = dec.counters
    assert c.consistent() and c.frames_in == len(msgs)
    # every sample that came out valid was counted ok, every marked gap counted lost
    # (gaps too long to materialise are counted lost without rows)
    assert n_valid == c.samples_ok and n_invalid <= c.samples_lost


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["keep", "drop", "dup", "swap"]), st.integers(0, 3)),
                min_size=20, max_size=120), st.integers(0, 2**32 - 1))
def test_mutated_streams_keep_every_surviving_sample_in_place(ops, first):
    """Random loss/duplication/local reordering: every sample that arrives is at its counter."""
    enc = AdcEncoder(AdcConfig(0, 10000.0, 2, 0.01), fd=True, first_counter=first)
    x = _counts(15 * len(ops), 2, len(ops))
    msgs = enc.feed(x)
    order: list[int] = []
    for i, (op, arg) in enumerate(ops):
        if op == "drop":
            continue
        order.append(i)
        if op == "dup":
            order.append(i)
        if op == "swap" and len(order) >= 2 and arg:
            order[-1], order[-2] = order[-2], order[-1]
    dec = AdcDecoder(0, AdcConfig(0, 10000.0, 2, 0.01), reorder_window_frames=4)
    blocks = []
    for a in range(0, len(order), 5):
        blocks += dec.decode_messages([msgs[i] for i in order[a:a + 5]], [a * 1e-4] * len(order[a:a + 5]))
    blocks += dec.flush()
    assert dec.counters.consistent()
    arrived = set(order)
    for b in blocks:
        rel = (b.counters - first) % 2**32
        assert np.array_equal(b.samples[b.valid], x[rel[b.valid]])
        assert set((rel[b.valid] // 15).tolist()) <= arrived


# ---------------------------------------------------------------- real buses
def _pump(src, dec, until_samples, timeout_s=5.0):
    blocks, n, t_end = [], 0, time.monotonic() + timeout_s
    while n < until_samples and time.monotonic() < t_end:
        msgs, ts = src.get_batch(timeout_s=0.05)
        new = dec.decode_messages(msgs, ts) if msgs else dec.poll(time.monotonic())
        blocks += new
        n += sum(b.n_samples for b in new)
    return blocks + dec.flush()


def test_virtual_bus_round_trip_through_can_source():
    cfg = BusConfig.parse("virtual:rl-test-v1,receive_own_messages=false")
    with CanSource(cfg) as src:
        t_end = time.monotonic() + 2
        while not src.is_open and time.monotonic() < t_end:
            time.sleep(0.01)
        tx = can.Bus(interface="virtual", channel="rl-test-v1")
        try:
            enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.002), fd=True)
            x = _counts(7000, 4, 5)
            for m in [enc.config_message()] + enc.feed(x):
                tx.send(m)
            blocks = _pump(src, AdcDecoder(0), 7000)
        finally:
            tx.shutdown()
    cnt, s, v = concat_blocks(blocks)
    assert v.all() and np.array_equal(s, x) and cnt[0] == 0
    assert src.counters.buffer_overflow == 0


def test_bounded_buffer_counts_overflow_instead_of_growing():
    cfg = BusConfig.parse("virtual:rl-test-v2")
    src = CanSource(cfg, capacity_frames=50).start()
    try:
        t_end = time.monotonic() + 2
        while not src.is_open and time.monotonic() < t_end:
            time.sleep(0.01)
        tx = can.Bus(interface="virtual", channel="rl-test-v2")
        for i in range(300):
            tx.send(can.Message(arbitration_id=SAMPLE_ID_FD, data=bytes(64), is_fd=True, is_extended_id=False))
        t_end = time.monotonic() + 2
        while src.frames_received < 300 and time.monotonic() < t_end:
            time.sleep(0.01)
        tx.shutdown()
        assert src.buffered == 50 and src.counters.buffer_overflow == 250
        msgs, ts = src.get_batch(max_frames=1000)
        assert len(msgs) == 50 and all(b >= a for a, b in zip(ts, ts[1:]))
    finally:
        src.stop()


def test_bus_config_parsing_and_refusals():
    b = BusConfig.parse("slcan:/dev/ttyACM0,bitrate=1000000,fd=true,sleep_after_open=0.05")
    assert b.interface == "slcan" and b.channel == "/dev/ttyACM0"
    assert b.options == {"bitrate": 1000000, "fd": True, "sleep_after_open": 0.05}
    assert BusConfig.from_mapping({"interface": "socketcan", "channel": "can0", "fd": True}).options == {"fd": True}
    with pytest.raises(ValueError, match="INTERFACE:CHANNEL"):
        BusConfig.parse("can0")
    with pytest.raises(ValueError, match="unknown python-can interface 'socketkan'"):
        BusConfig.parse("socketkan:can0")
    with pytest.raises(ValueError, match="bus.channel is missing"):
        BusConfig.from_mapping({"interface": "virtual"})


def test_slcan_on_a_pty_round_trip_and_reopen_after_the_adapter_vanishes():
    """python-can's real slcan driver on a pseudo-terminal, against engineer H's emulated adapter."""
    from hil.slcan_adapter import SlcanAdapter
    adapter = SlcanAdapter().start()
    cfg = BusConfig("slcan", adapter.slave_path, {"bitrate": 1000000, "fd": True, "sleep_after_open": 0.02})
    src = CanSource(cfg, backoff_s=(0.05, 0.2)).start()
    try:
        assert adapter.opened.wait(5), "the host never opened the adapter"
        enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.002), fd=True)
        x = _counts(1400, 4, 9)
        for m in [enc.config_message()] + enc.feed(x):
            adapter.transmit(m)
        dec = AdcDecoder(0)
        blocks = _pump(src, dec, 1400)
        cnt, s, v = concat_blocks(blocks)
        assert cnt.size == 1400 and v.all() and np.array_equal(s, x)
        # the adapter disappears (USB unplugged): the source reports it and keeps retrying
        adapter.close()
        t_end = time.monotonic() + 5
        while src.counters.bus_errors == 0 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert src.counters.bus_errors >= 1 and src.last_error
        assert src._thread.is_alive()
        # a new adapter: the source opens it again (the reader thread survived)
        adapter2 = SlcanAdapter().start()
        try:
            src.config = BusConfig("slcan", adapter2.slave_path, dict(cfg.options))
            assert adapter2.opened.wait(5)
            t_end = time.monotonic() + 3
            while not src.is_open and time.monotonic() < t_end:
                time.sleep(0.02)
            for m in enc.feed(x[:700]):
                adapter2.transmit(m)
            more = _pump(src, dec, 700)
            assert sum(int(b.valid.sum()) for b in more) == 700
            assert src.counters.reopens >= 1
        finally:
            src.stop()
            adapter2.close()
    finally:
        src.stop()
        adapter.close()


#: The tests of this module that need SocketCAN: where this kernel has none they run in
#: the qemu guest of hil/guest.py, all in one boot (its Python imports cost a minute there)
GUEST_TESTS = ("test_vcan0_socketcan_round_trip", "test_vcan0_set_down_and_up_the_source_says_so_and_resumes")


@pytest.fixture(scope="module")
def guest_socketcan_outcomes(request, tmp_path_factory):
    """`GUEST_TESTS` run by pytest inside the guest (real vcan0 there), one boot:
    (the guest's result, {test name: "passed" or what failed})."""
    import xml.etree.ElementTree as ET

    from hil.guest import run_in_guest

    out = tmp_path_factory.mktemp("guest-junit")
    here = Path(__file__).resolve()
    res = run_in_guest(["python3", "-m", "pytest", "-q", "-p", "no:cacheprovider", "--color=no",
                        f"--junitxml={out / 'junit.xml'}", *[f"{here}::{t}" for t in GUEST_TESTS]],
                       shares=[out], image=request.getfixturevalue("guest_image"), timeout_s=1500)
    outcomes: dict[str, str] = {}
    if (out / "junit.xml").exists():
        for case in ET.parse(out / "junit.xml").getroot().iter("testcase"):
            bad = [c for c in case if c.tag in ("failure", "error", "skipped")]
            outcomes[case.get("name", "")] = ("passed" if not bad else
                                              f"{bad[0].tag}: {(bad[0].get('message') or '')[:2000]}")
    return res, outcomes


def _passed_in_guest(request, name: str) -> None:
    res, outcomes = request.getfixturevalue("guest_socketcan_outcomes")
    assert outcomes.get(name) == "passed", (f"{name} in the guest: {outcomes.get(name, 'not run')}\n"
                                            + res.stdout[-3000:] + res.stderr[-1000:])


@pytest.mark.guest
@pytest.mark.timeout(1500)  # in the guest: software emulation on a loaded host
def test_vcan0_socketcan_round_trip(request):
    """python-can's socketcan interface, CAN FD on a raw socket, through the drivers.
    Where this kernel has no SocketCAN the same test runs in the qemu guest of
    hil/guest.py (real vcan0 there), and passes or fails there."""
    import os

    from hil.netns import vcan_status
    ok, reason = vcan_status("vcan0")
    if not ok:
        if os.environ.get("ROUGHLOG_IN_GUEST"):
            pytest.fail(f"no vcan0 in the guest: {reason}")
        _passed_in_guest(request, "test_vcan0_socketcan_round_trip")
        return
    cfg = BusConfig.parse("socketcan:vcan0,fd=true")
    with CanSource(cfg) as src:
        time.sleep(0.2)
        tx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
        try:
            enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.002), fd=True)
            x = _counts(700, 4)
            for m in [enc.config_message()] + enc.feed(x):
                tx.send(m)
            cnt, s, v = concat_blocks(_pump(src, AdcDecoder(0), 700))
        finally:
            tx.shutdown()
    assert np.array_equal(s, x)


def test_adc_command_reports_rate_counters_and_config(capsys):
    from edge.cli import main
    stop = threading.Event()

    def adc():
        bus = can.Bus(interface="virtual", channel="rl-test-cmd")
        enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.002), fd=True)
        t0, n = time.monotonic(), 0
        try:
            while not stop.is_set():
                if n % 2800 == 0:
                    bus.send(enc.config_message())
                x = _counts(700, 4, n) // 4          # well inside the range ...
                x[0, 2] = 32767                      # ... but channel 2 clips once a burst
                for i, m in enumerate(enc.feed(x)):
                    if (n // 700 + i) % 50 != 7:        # 1 frame in 50 lost on the wire
                        bus.send(m)
                n += 700
                time.sleep(max(0.0, t0 + n / 10000 - time.monotonic()))
        finally:
            bus.shutdown()

    th = threading.Thread(target=adc, daemon=True)
    th.start()
    try:
        rc = main(["adc", "--bus", "virtual:rl-test-cmd", "--duration", "1.6", "--interval", "0.8", "--json"])
    finally:
        stop.set()
        th.join(2)
    import json
    reps = [json.loads(l) for l in capsys.readouterr().out.splitlines()]
    final = reps[-1]
    assert rc == 0 and final["final"]
    assert final["config_frame"]["n_channels"] == 4 and final["config_frame"]["sample_rate_hz"] == 10000.0
    assert final["counters"]["frames_lost"] >= 1 and final["clipped"][2] >= 1 and final["clipped"][0] == 0
    assert 5000 < final["rate_hz"] < 15000 and final["below_min_rate"] is False


def test_udp_multicast_in_a_private_namespace_round_trip():
    """python-can's udp_multicast, sockets in a network namespace of this test's own
    (multicast on its loopback only: nothing leaves the machine)."""
    from tests.conftest import require_root, require_tool
    require_root()
    require_tool("ip")
    require_module("msgpack")
    from hil.netns import NetNamespace
    with NetNamespace() as ns:
        rx = ns.udp_multicast_bus(fd=True)
        tx = ns.udp_multicast_bus(fd=True)
        src = CanSource(BusConfig("udp_multicast", "239.74.163.2", {"fd": True}), bus=rx).start()
        try:
            enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.002), fd=True)
            x = _counts(2800, 4, 11)
            for m in [enc.config_message()] + enc.feed(x):
                tx.send(m)
                time.sleep(0.0002)
            cnt, s, v = concat_blocks(_pump(src, AdcDecoder(0), 2800))
        finally:
            src.stop()
            tx.shutdown()
    assert cnt.size == 2800 and v.all() and np.array_equal(s, x)


# ---------------------------------------------------------------- a lost link: silence, link down
def _wait_for(cond, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


def test_a_bus_that_falls_silent_is_reported_reopened_and_resumes():
    """A real python-can virtual bus: frames, then none for longer than `silence_s`:
    the source says ``silent`` (not ``open``), counts the episode once, reopens the bus
    (then waits doubling times, not every 0.1 s), and takes the frames sent after the
    reopen, state ``open`` again."""
    cfg = BusConfig.parse("virtual:rl-test-silence,receive_own_messages=false")
    src = CanSource(cfg, silence_s=0.3)
    tx = can.Bus(interface="virtual", channel="rl-test-silence")
    try:
        src.start()
        assert _wait_for(lambda: src.is_open, 5.0)
        assert src.state == "open"
        enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.002), fd=True)
        dec = AdcDecoder(0)
        x = _counts(1400, 4, 11)
        for m in [enc.config_message()] + enc.feed(x[:700]):
            tx.send(m)
        got = _pump(src, dec, 700)
        assert sum(b.n_samples for b in got) == 700
        assert src.state == "open"  # frames came: no silence yet
        # the sender falls silent
        assert _wait_for(lambda: src.state == "silent", 5.0), (src.state, src.last_error)
        assert src.counters.silences == 1 and "no frame for" in (src.last_error or "")
        time.sleep(1.5)  # the silence lasts: reopened after 0.3 s, then after 0.3, 0.6 s ... more
        assert src.counters.silences == 1
        assert 1 <= src.counters.reopens <= 4, src.counters
        assert _wait_for(lambda: src.is_open, 5.0)
        for m in enc.feed(x[700:]):
            tx.send(m)
        got = _pump(src, dec, 700)
        _, s, _ = concat_blocks(got)
        np.testing.assert_array_equal(s, x[700:])
        assert src.state == "open" and dec.counters.frames_lost == 0
    finally:
        src.stop()
        tx.shutdown()


def test_a_source_that_never_had_a_frame_is_not_silent():
    """Before the first frame (the daemon's start, the ADC not yet on) there is no silence."""
    src = CanSource(BusConfig.parse("virtual:rl-test-quiet"), silence_s=0.1)
    try:
        src.start()
        time.sleep(0.6)
        assert src.state == "open" and src.counters.silences == 0 and src.counters.reopens == 0
    finally:
        src.stop()
    with pytest.raises(ValueError, match="silence_s"):
        CanSource(BusConfig.parse("virtual:x"), silence_s=0.0)


def test_silence_threshold_follows_the_adc_frame_interval():
    from drivers.can_adc_source import HEARTBEAT_S, SILENCE_MIN_S, CanAdcSource, silence_after_s

    # 4 channels at 10 kHz on FD: 7 slots a frame, 0.7 ms: the floor
    assert silence_after_s(AdcConfig(0, 10000.0, 4, 0.002), True) == SILENCE_MIN_S
    # 1 channel at 100 Hz classic: 3 slots, 30 ms a frame, 10 frames 0.3 s -> the floor
    assert silence_after_s(AdcConfig(0, 100.0, 1, 0.002), False) == SILENCE_MIN_S
    # 1 channel at 10 Hz classic: 0.3 s a frame, 10 frames 3 s -> two heartbeats at most
    assert silence_after_s(AdcConfig(0, 10.0, 1, 0.002), False) == 2 * HEARTBEAT_S
    assert silence_after_s(None, True) == 2 * HEARTBEAT_S
    # on a scaled clock (the simulated tram's speedup 4) the host waits a quarter as long
    src = CanAdcSource(interface="virtual", channel="rl-test-scaled", config=AdcConfig(0, 10000.0, 4, 0.002),
                       bus_options={"fd": True}, time_map=lambda t: 4.0 * t)
    assert src.transport.silence_s == pytest.approx(SILENCE_MIN_S / 4)
    assert src.transport_state == "new"
    assert CanAdcSource(interface="virtual", channel="x", silence_s=None).transport.silence_s is None
    with pytest.raises(ValueError, match="silence_s"):
        CanAdcSource(interface="virtual", channel="x", silence_s=-1)


LINK_UP_SCRIPT = """
import subprocess, sys
from drivers.can_source import BusConfig
lo = BusConfig("socketcan", "lo")
before = lo.link_up()
subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
print(before, lo.link_up(), BusConfig("socketcan", "rl-none0").link_up(), BusConfig("virtual", "lo").link_up())
"""


def test_link_up_reads_the_interface_flags_in_a_namespace_of_our_own():
    """`BusConfig.link_up` on a real interface: the loopback of a fresh network
    namespace is down until set up; an interface that does not exist is down (gone);
    a bus that is not SocketCAN cannot tell."""
    import subprocess
    import sys

    from tests.conftest import require_root, require_tool

    require_root()
    require_tool("ip")
    name = f"rl-linkup-{os.getpid()}"
    subprocess.run(["ip", "netns", "add", name], check=True)
    try:
        p = subprocess.run(["ip", "netns", "exec", name, sys.executable, "-c", LINK_UP_SCRIPT], capture_output=True,
                           text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(Path(__file__).parents[1])))
    finally:
        subprocess.run(["ip", "netns", "del", name], check=False)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["False", "True", "False", "None"], p.stdout


@pytest.mark.guest
@pytest.mark.timeout(1500)  # in the guest: software emulation on a loaded host
def test_vcan0_set_down_and_up_the_source_says_so_and_resumes(request):
    """Real SocketCAN (vcan0; in the qemu guest where this kernel has none).
    ``ip link set vcan0 down`` while the source reads: the socket's ENETDOWN is seen,
    the state is ``link down`` (not ``open``), counted once; ``up``: the frames sent
    at once are all taken (the socket, still bound, is kept), state ``open``. The
    interface deleted and made again (a new ifindex): the bus is reopened on it."""
    import subprocess

    from hil.netns import vcan_status
    ok, reason = vcan_status("vcan0")
    if not ok:
        if os.environ.get("ROUGHLOG_IN_GUEST"):
            pytest.fail(f"no vcan0 in the guest: {reason}")
        _passed_in_guest(request, "test_vcan0_set_down_and_up_the_source_says_so_and_resumes")
        return

    def ip(*args: str) -> None:
        subprocess.run(["ip", "link", *args], check=True)

    cfg = BusConfig.parse("socketcan:vcan0,fd=true")
    enc = AdcEncoder(AdcConfig(0, 10000.0, 4, 0.002), fd=True)
    dec = AdcDecoder(0)
    x = _counts(2100, 4, 12)
    # the silence timer far beyond this test's pauses (its path is the virtual-bus test's)
    src = CanSource(cfg, silence_s=30.0)
    tx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    try:
        src.start()
        assert _wait_for(lambda: src.is_open, 30.0)
        for m in [enc.config_message()] + enc.feed(x[:700]):
            tx.send(m)
        assert sum(b.n_samples for b in _pump(src, dec, 700, timeout_s=60.0)) == 700
        ip("set", "vcan0", "down")
        assert _wait_for(lambda: src.state == "link down", 30.0), (src.state, src.last_error)
        assert src.counters.link_downs == 1 and "down" in (src.last_error or "")
        with pytest.raises(can.CanError):
            tx.send(enc.config_message())
        time.sleep(0.5)
        assert src.state == "link down" and src.counters.link_downs == 1  # waits for the link: no churn
        ip("set", "vcan0", "up")
        for m in enc.feed(x[700:1400]):  # at once: none may be missed
            tx.send(m)
        _, s, _ = concat_blocks(_pump(src, dec, 700, timeout_s=60.0))
        np.testing.assert_array_equal(s, x[700:1400])
        assert src.state == "open" and src.counters.reopens == 0 and dec.counters.frames_lost == 0
        # deleted and made again: the old socket is bound to nothing; a new one is opened
        tx.shutdown()
        ip("del", "vcan0")
        ip("add", "dev", "vcan0", "type", "vcan")
        ip("set", "vcan0", "mtu", "72")
        ip("set", "vcan0", "up")
        assert _wait_for(lambda: src.counters.reopens == 1 and src.state == "open", 30.0), (src.state, src.last_error)
        assert src.counters.link_downs == 2
        tx = can.Bus(interface="socketcan", channel="vcan0", fd=True)
        for m in enc.feed(x[1400:]):
            tx.send(m)
        _, s, _ = concat_blocks(_pump(src, dec, 700, timeout_s=60.0))
        np.testing.assert_array_equal(s, x[1400:])
        assert dec.counters.frames_lost == 0 and src.state == "open"
    finally:
        src.stop()
        tx.shutdown()
