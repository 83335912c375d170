"""The `AdcSource` interface and its registry (drivers/adc_source.py), with real transports:
a python-can virtual bus for the CAN source, a real pseudo-terminal for the serial one."""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import can
import numpy as np
import pytest

from drivers.adc_source import BACKENDS, AdcSource, open_adc_source, register_adc_source, source_class
from drivers.can_adc import AdcEncoder, concat_blocks
from drivers.can_adc_source import CanAdcSource
from drivers.errors import DriverError, SourceStateError, UnknownSourceError
from drivers.serial_adc import SerialAdcEncoder
from drivers.serial_adc_source import SerialAdcSource
from drivers.types import AdcConfig
from hil.ptypair import PtyPair

OFFSET_S = 1000.0  # a time map that is not the identity, to see it applied


def _counts(n: int, c: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(-32768, 32768, (n, c)).astype(np.int16)


def _read_until(src: AdcSource, n_samples: int, timeout_s: float = 5.0) -> list:
    blocks: list = []
    t_end = time.monotonic() + timeout_s
    while sum(int(b.valid.sum()) for b in blocks) < n_samples and time.monotonic() < t_end:
        blocks += src.read(0.05)
    return blocks


def test_registry_opens_by_kind_and_imports_lazily():
    assert source_class("can") is CanAdcSource and source_class("serial") is SerialAdcSource
    with pytest.raises(UnknownSourceError, match=r"'spi'.*known: can, serial"):
        open_adc_source("spi", port="/dev/null")
    assert issubclass(UnknownSourceError, DriverError) and issubclass(UnknownSourceError, ValueError)
    with pytest.raises(TypeError):
        AdcSource()  # abstract: the five _-methods and the state properties
    register_adc_source("not-a-source", "drivers.types", "AdcConfig")
    try:
        with pytest.raises(UnknownSourceError, match="is not an AdcSource"):
            source_class("not-a-source")
    finally:
        del BACKENDS["not-a-source"]
    # the serial kind never imports python-can, nor the CAN source (python-can's lazy table)
    code = ("import sys; from drivers.adc_source import source_class; source_class('serial'); "
            "assert 'can' not in sys.modules and 'drivers.can_adc_source' not in sys.modules, "
            "sorted(m for m in sys.modules if m.startswith(('can', 'drivers')))")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_can_source_on_a_virtual_bus():
    channel = f"rl-src-{uuid.uuid4().hex[:8]}"
    cfg = AdcConfig(0, 10000.0, 4, 0.002)
    src = open_adc_source("can", interface="virtual", channel=channel, bus_options={"receive_own_messages": False},
                          adc_id=0, time_map=lambda t: t + OFFSET_S)
    assert src.kind == "can" and src.description.startswith(f"virtual:{channel}") and src.state == "new"
    with pytest.raises(SourceStateError, match="start"):
        src.read(0.0)
    tx = can.Bus(interface="virtual", channel=channel)
    try:
        with src:
            t_open = time.monotonic() + 2
            while not src.is_open and time.monotonic() < t_open:
                time.sleep(0.01)
            assert src.is_open and src.last_error is None
            t0 = time.monotonic()
            assert src.read(0.1) == [] and time.monotonic() - t0 >= 0.09  # waited, nothing came
            with pytest.raises(ValueError, match="timeout_s"):
                src.read(-1.0)
            enc = AdcEncoder(cfg, fd=True, first_counter=70)
            x = _counts(1400, 4, 1)
            sent_at = time.monotonic()
            for m in [enc.config_message()] + enc.feed(x):
                tx.send(m)
            blocks = _read_until(src, 1400)
            blocks += src.close()  # what the decoder held
        assert src.state == "closed" and src.close() == []
    finally:
        tx.shutdown()
    cnt, s, v = concat_blocks(blocks)
    assert cnt[0] == 70 and cnt.size == 1400 and v.all() and np.array_equal(s, x)
    rx = np.array([b.receive_monotonic_s for b in blocks])
    assert np.all(rx > sent_at + OFFSET_S - 1.0) and np.all(rx < time.monotonic() + OFFSET_S)
    assert src.last_config_frame is not None and src.config.n_channels == 4
    t = src.totals()
    assert t.frames_ok == t.frames_in - t.config_frames and t.samples_ok == 1400 and t.consistent()
    with pytest.raises(SourceStateError, match="closed"):
        src.read(0.0)
    with pytest.raises(SourceStateError):
        src.start()


def test_can_source_reports_a_bus_that_does_not_open():
    src = open_adc_source("can", interface="slcan", channel="/dev/roughlog-no-such-adapter",
                          bus_options={"sleep_after_open": 0.0}, adc_id=0).start()
    try:
        t_end = time.monotonic() + 3
        while src.totals().bus_errors == 0 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert not src.is_open and src.totals().bus_errors >= 1
        assert "no-such-adapter" in (src.last_error or ""), src.last_error
        assert src.read(0.0) == []
    finally:
        src.close()


def test_serial_source_on_a_pty():
    cfg = AdcConfig(3, 10000.0, 2, 0.002)
    pty = PtyPair()
    src = open_adc_source("serial", port=pty.slave_path, baud=921600, adc_id=3, time_map=lambda t: t + OFFSET_S)
    assert isinstance(src, SerialAdcSource) and src.description == f"serial:{pty.slave_path}@921600"
    try:
        src.start()
        t_open = time.monotonic() + 2
        while not src.is_open and time.monotonic() < t_open:
            time.sleep(0.01)
        assert src.is_open
        enc = SerialAdcEncoder(cfg, slots_per_frame=50, first_counter=5)
        x = _counts(3000, 2, 2)
        sent_at = time.monotonic()
        data = enc.config_frame() + b"garbage" + enc.feed(x)
        for a in range(0, len(data), 1024):
            assert pty.write(data[a:a + 1024], timeout_s=2.0) == 0
        blocks = _read_until(src, 3000 - 50)
        blocks += src.close()
    finally:
        src.close()
        pty.close()
    cnt, s, v = concat_blocks(blocks)
    assert cnt[0] == 5 and cnt.size == 3000 and v.all() and np.array_equal(s, x)
    assert min(b.receive_monotonic_s for b in blocks) > sent_at + OFFSET_S - 1.0
    t = src.totals()
    assert t.bytes_discarded == len(b"garbage") and t.consistent() and t.bus_errors == 0
    assert src.last_config_frame is not None and src.last_config_frame.same_format(src.config)


def test_serial_source_reports_a_missing_port():
    src = SerialAdcSource("/dev/roughlog-no-such-tty", 115200).start()
    try:
        t_end = time.monotonic() + 3
        while src.totals().bus_errors == 0 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert not src.is_open and "roughlog-no-such-tty" in (src.last_error or "")
        t0 = time.monotonic()
        assert src.read(0.05) == [] and time.monotonic() - t0 >= 0.04
    finally:
        assert src.close() == []
