"""Serial ADC framing: CRC against an independent CRC-32, resync after garbage /
torn frames / bad CRC, property tests on random bytes, a real pty end to end."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can_adc import concat_blocks
from drivers.serial_adc import (SYNC, SerialAdcDecoder, SerialAdcEncoder, SerialAdcReader,
                                encode_sample_frame, min_baudrate)
from drivers.types import AdcConfig

CFG = AdcConfig(3, 10000.0, 4, 0.002)


def _crc32_bitwise(data: bytes) -> int:
    """CRC-32/ISO-HDLC written out bit by bit (reflected poly 0xEDB88320), independent of zlib."""
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _counts(n, c=4, seed=0):
    return np.random.default_rng(seed).integers(-32768, 32768, (n, c)).astype(np.int16)


def test_frame_layout_and_crc_match_the_document():
    assert _crc32_bitwise(b"123456789") == 0xCBF43926      # the CRC-32 check value
    x = np.array([[1, -2], [300, -32768]], np.int16)
    f = encode_sample_frame(7, 0x01020304, x)
    assert f[:2] == SYNC == b"\xa5\x5a"
    ln = int.from_bytes(f[2:4], "little")
    assert ln == 8 + 2 * 4 == len(f) - 8
    assert f[4:8] == bytes([1, 7, 2, 0]) and f[8:12] == bytes([4, 3, 2, 1])
    assert np.frombuffer(f[12:-4], "<i2").tolist() == [1, -2, 300, -32768]
    assert int.from_bytes(f[-4:], "little") == _crc32_bitwise(f[2:-4])


def test_clean_stream_round_trip_in_any_chunking():
    enc = SerialAdcEncoder(CFG, slots_per_frame=50, first_counter=2**32 - 120)
    x = _counts(1000)
    data = enc.config_frame() + enc.feed(x)
    rng = np.random.default_rng(1)
    dec = SerialAdcDecoder(3)
    blocks, pos = [], 0
    while pos < len(data):
        n = int(rng.integers(1, 300))
        blocks += dec.feed(data[pos:pos + n], pos * 1e-6)
        pos += n
    blocks += dec.flush()
    cnt, s, v = concat_blocks(blocks)
    assert v.all() and np.array_equal(s, x) and cnt[0] == 2**32 - 120
    assert dec.counters.consistent() and dec.counters.bytes_discarded == 0


def test_frames_before_the_first_configuration_are_held_and_decoded_when_it_arrives():
    # a reader started between two configuration frames must not lose what arrived first
    enc = SerialAdcEncoder(CFG, slots_per_frame=50, first_counter=500)
    x = _counts(1000)
    stream = enc.feed(x)  # 20 frames of equal length: the first half of the bytes is 10 whole frames
    half = len(stream) // 2
    dec = SerialAdcDecoder(3)
    assert dec.feed(stream[:half], 0.0) == []
    assert dec.counters.frames_unconfigured == 10 and dec.counters.consistent()
    blocks = dec.feed(enc.config_frame() + stream[half:], 0.1) + dec.flush()
    cnt, s, v = concat_blocks(blocks)
    assert v.all() and np.array_equal(s, x) and cnt[0] == 500
    assert dec.counters.frames_unconfigured == 0 and dec.counters.consistent()


def test_garbage_torn_and_corrupt_frames_resync_and_mark_gaps():
    rng = np.random.default_rng(2)
    enc = SerialAdcEncoder(CFG, slots_per_frame=50)
    x = _counts(50 * 400, seed=3)
    frames = [enc.config_frame()] + enc.frames(x)
    stream, bad, kinds = bytearray(), set(), {"garbage": 0, "torn": 0, "crc": 0, "fake-sync": 0}
    for i, f in enumerate(frames):
        r = rng.random() if i else 1.0
        if r < 0.03:
            g = bytearray(rng.bytes(int(rng.integers(1, 80))))
            stream += g.replace(SYNC, b"\0\0")
            kinds["garbage"] += 1
        elif r < 0.06:
            stream += f[:int(rng.integers(1, len(f)))]
            bad.add(i)
            kinds["torn"] += 1
            continue
        elif r < 0.09:
            g = bytearray(f)
            g[int(rng.integers(4, len(g)))] ^= 1 << int(rng.integers(0, 8))
            stream += g
            bad.add(i)
            kinds["crc"] += 1
            continue
        elif r < 0.1:
            stream += SYNC + b"\xff\xff"          # a sync word in noise with an impossible length
            kinds["fake-sync"] += 1
        stream += f
    dec = SerialAdcDecoder(3)
    blocks = []
    for a in range(0, len(stream), 997):
        blocks += dec.feed(bytes(stream[a:a + 997]), a * 1e-6)
    blocks += dec.flush()
    cnt, s, v = concat_blocks(blocks)
    expected = np.ones(x.shape[0], bool)
    for i in bad:
        expected[(i - 1) * 50:i * 50] = False
    assert np.array_equal(v, expected[cnt]) and np.array_equal(s[v], x[cnt[v]])
    c = dec.counters
    assert c.consistent() and c.frames_ok == len(frames) - 1 - len(bad)
    assert c.crc_errors >= kinds["crc"] and c.bad_length >= kinds["fake-sync"]
    assert min(kinds.values()) > 0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=200), st.just(b"GOOD"), st.just(SYNC)), max_size=40),
       st.integers(1, 64))
def test_random_bytes_never_raise_counters_add_up(parts, chunk):
    enc = SerialAdcEncoder(AdcConfig(0, 1000.0, 2, 0.01), slots_per_frame=3)
    good = iter(enc.frames(_counts(300, 2)))
    data = b"".join(next(good) if p == b"GOOD" else p for p in parts)
    dec = SerialAdcDecoder(0, AdcConfig(0, 1000.0, 2, 0.01))
    n_good = parts.count(b"GOOD")
    total_valid = 0
    for a in range(0, len(data), chunk):
        for b in dec.feed(data[a:a + chunk], float(a)):
            total_valid += int(b.valid.sum())
    for b in dec.flush():
        total_valid += int(b.valid.sum())
    c = dec.counters
    assert c.consistent()
    assert c.bytes_in == len(data)
    assert c.frames_ok == n_good        # random bytes around them never hide a good frame
    assert total_valid == 3 * c.frames_ok
    assert len(dec._buf) <= 4 + 8 + 2 * 2048 + 4


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=12))
def test_bit_flips_are_caught_or_harmless(flips):
    """Any flipped bytes: samples that come out are exactly the encoded ones at their counters."""
    enc = SerialAdcEncoder(AdcConfig(0, 1000.0, 2, 0.01), slots_per_frame=20)
    x = _counts(400, 2, 4)
    data = bytearray(enc.feed(x))
    for pos, val in flips:
        data[pos % len(data)] ^= val
    dec = SerialAdcDecoder(0, AdcConfig(0, 1000.0, 2, 0.01))
    blocks = dec.feed(bytes(data), 0.0) + dec.flush()
    assert dec.counters.consistent()
    for b in blocks:
        assert np.array_equal(b.samples[b.valid], x[b.counters[b.valid]])


def test_baud_rate_arithmetic():
    # 4 ch x 10 kHz x 2 B + 16 B per 50-slot frame, 10 bits a byte
    assert min_baudrate(10000, 4, 50) == pytest.approx(10 * (80000 + 16 * 200))


def test_serial_reader_on_a_real_pty():
    master, slave = os.openpty()
    import termios
    import tty
    tty.setraw(slave, termios.TCSANOW)
    path = os.ttyname(slave)
    enc = SerialAdcEncoder(CFG, slots_per_frame=50)
    x = _counts(5000, seed=8)
    data = enc.config_frame() + b"noise\x00\xa5" + enc.feed(x)
    reader = SerialAdcReader(path, 921600, adc_id=3).start()
    try:
        time.sleep(0.1)
        for a in range(0, len(data), 512):        # paced: ~2 MB/s, as a fast USB-serial line
            os.write(master, data[a:a + 512])
            time.sleep(0.0002)
        blocks, t_end = [], time.monotonic() + 5
        while sum(int(b.valid.sum()) for b in blocks) < 5000 - 50 and time.monotonic() < t_end:
            time.sleep(0.05)
            blocks += reader.get_blocks()
    finally:
        reader.stop()
        os.close(master)
        os.close(slave)
    blocks += reader.decoder.flush()
    cnt, s, v = concat_blocks(blocks)
    assert cnt.size == 5000 and v.all() and np.array_equal(s, x)
    assert reader.counters.bytes_discarded == 7 and reader.counters.consistent()


def test_adc_command_on_a_serial_pty(capsys):
    import json
    import threading

    from edge.cli import main
    master, slave = os.openpty()
    import termios
    import tty
    tty.setraw(slave, termios.TCSANOW)
    path = os.ttyname(slave)
    stop = threading.Event()

    def adc():
        enc = SerialAdcEncoder(AdcConfig(0, 2000.0, 2, 0.01), slots_per_frame=20)
        t0, n = time.monotonic(), 0
        while not stop.is_set():
            data = enc.config_frame() + enc.feed(_counts(200, 2, n) // 8)
            os.write(master, data)
            n += 200
            time.sleep(max(0.0, t0 + n / 2000.0 - time.monotonic()))

    th = threading.Thread(target=adc, daemon=True)
    th.start()
    try:
        rc = main(["adc", "--serial", path, "--baud", "460800", "--duration", "1.5", "--interval", "0.7",
                   "--json"])
    finally:
        stop.set()
        th.join(2)
        os.close(master)
        os.close(slave)
    final = [json.loads(l) for l in capsys.readouterr().out.splitlines()][-1]
    assert rc == 0 and final["config_frame"]["n_channels"] == 2, final
    assert final["samples_valid"] > 1000 and final["effective_rate_hz"] > 1333.3
    assert final["counters"]["frames_ok"] > 50
