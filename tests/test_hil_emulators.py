"""The emulated ADC and GPS receiver against the drivers' real decoder, real python-can
buses (virtual, slcan on a pty through the emulated adapter) and pynmea2 on a real pty."""

from __future__ import annotations

import time

import can
import numpy as np
import pynmea2
import pytest
import serial

from drivers.can_adc import AdcDecoder, concat_blocks
from hil.emulators import (AdcClock, AdcFaults, EmulatedAdc, EmulatedGps, GpsFaults,
                           corrupt_checksum, resample_for_clock, void_sentence)
from sim.gps import nmea_checksum
from hil.ptypair import PtyPair
from hil.slcan_adapter import SlcanAdapter, open_host_bus

FS_HZ = 10_000.0


def _counts(n: int, c: int = 1, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 3000, (n, c)).astype(np.int16)


def _drain(adc: EmulatedAdc, rx: can.BusABC, decoder: AdcDecoder, timeout_s: float = 30.0):
    """Receive until the emulator is done and the bus is quiet; decode in batches.
    Returns (blocks, receive times of sample frames, their counters)."""
    blocks = []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        msgs = []
        m = rx.recv(0.3)
        while m is not None:
            msgs.append(m)
            if len(msgs) >= 256:
                break
            m = rx.recv(0)
        if msgs:
            now = time.monotonic()
            blocks += decoder.decode_messages(msgs, [now] * len(msgs))
        elif adc.finished.is_set():
            break
    blocks += decoder.flush()
    assert adc.error is None, adc.error
    return blocks


@pytest.fixture
def virtual_pair():
    tx = can.Bus(interface="virtual", channel="hil-emul-test")
    rx = can.Bus(interface="virtual", channel="hil-emul-test")
    yield tx, rx
    tx.shutdown()
    rx.shutdown()


def test_every_sample_arrives_at_its_index_over_virtual(virtual_pair):
    tx, rx = virtual_pair
    counts = _counts(int(FS_HZ * 1.5), 2)
    adc = EmulatedAdc(tx, counts, FS_HZ, 0.01, speedup=3.0)
    dec = AdcDecoder(0)
    adc.start()
    blocks = _drain(adc, rx, dec)
    ctr, s, v = concat_blocks(blocks)
    assert v.all() and ctr[0] == 0
    n_whole = (counts.shape[0] // adc.encoder.k) * adc.encoder.k
    np.testing.assert_array_equal(s, counts[:n_whole])
    assert dec.last_config_frame.sample_rate_hz == FS_HZ
    assert dec.last_config_frame.n_channels == 2
    assert adc.counters.frames_withheld == 0 and adc.counters.send_errors == 0


def test_injected_loss_duplication_reordering_are_exactly_what_the_decoder_sees(virtual_pair):
    tx, rx = virtual_pair
    counts = _counts(int(FS_HZ * 2))
    faults = AdcFaults(drop_prob=0.02, duplicate_prob=0.02, reorder_prob=0.01, drop_frames=(5, 6),
                       seed=3)
    adc = EmulatedAdc(tx, counts, FS_HZ, 0.01, faults=faults, speedup=4.0)
    dec = AdcDecoder(0)
    adc.start()
    ctr, s, v = concat_blocks(_drain(adc, rx, dec))
    c = adc.counters
    assert c.frames_dropped >= 2 and c.frames_duplicated > 0 and c.frames_reordered > 0
    d = dec.counters
    assert d.frames_lost == c.frames_dropped
    assert d.frames_duplicated == c.frames_duplicated
    assert d.frames_reordered == c.frames_reordered
    # every surviving sample at its own index; the lost ones exactly the withheld runs
    np.testing.assert_array_equal(s[v], counts[ctr[v]])
    withheld = np.zeros(len(ctr), bool)
    for first, n in c.samples_withheld:
        withheld[(ctr >= first) & (ctr < first + n)] = True
    np.testing.assert_array_equal(~v, withheld)


def test_bus_off_withholds_a_contiguous_stretch(virtual_pair):
    tx, rx = virtual_pair
    counts = _counts(int(FS_HZ * 2))
    adc = EmulatedAdc(tx, counts, FS_HZ, 0.01, faults=AdcFaults(bus_off_at_s=0.5, bus_off_s=0.4),
                      speedup=4.0)
    dec = AdcDecoder(0)
    adc.start()
    ctr, s, v = concat_blocks(_drain(adc, rx, dec))
    assert len(adc.counters.samples_withheld) == 1
    first, n = adc.counters.samples_withheld[0]
    assert abs(first - 0.5 * FS_HZ) <= 30 and abs(n - 0.4 * FS_HZ) <= 30
    assert dec.counters.samples_lost == n


def _drifted_slope(tx, rx, counts) -> tuple[float, float]:
    """One 4 s play at 2000 ppm: the counter-against-receive-time slope (Hz) from the lower
    envelope, and how late the emulator itself sent at worst (s)."""
    adc = EmulatedAdc(tx, counts, FS_HZ, 0.01, clock=AdcClock(drift_ppm=2000.0), speedup=1.0)
    assert adc.true_rate_hz == pytest.approx(FS_HZ * 1.002)
    assert adc.counts.shape[0] == int((counts.shape[0] - 1) * 1.002) + 1
    times, ctrs = [], []
    adc.start()
    t_end = time.monotonic() + 10
    while time.monotonic() < t_end:
        m = rx.recv(0.3)
        if m is None:
            if adc.finished.is_set():
                break
            continue
        if m.arbitration_id == 0x120:
            times.append(time.monotonic())
            ctrs.append(int.from_bytes(bytes(m.data[:4]), "little"))
    adc.join(5.0)
    # delays are one-sided (a loaded machine only makes frames late): fit the lower
    # envelope, the least-delayed frame of every 0.25 s, as the daemon's timeline does
    t = np.array(times) - times[0]
    c = np.array(ctrs, float)
    lag = t - c / FS_HZ
    bins = (t / 0.25).astype(int)
    pick = [np.flatnonzero(bins == b)[np.argmin(lag[bins == b])] for b in np.unique(bins)]
    return float(np.polyfit(t[pick], c[pick], 1)[0]), float(adc.counters.late_s_max)


def test_drifting_clock_is_seen_in_the_receive_times(virtual_pair):
    """2000 ppm fast over 4 s at speedup 1: a fit of counter against receive time gives
    the drifted rate (the send pacing follows the ADC's clock, not the nominal one).

    The fit can only see the ADC's clock where the emulator kept it: a play whose slope is
    off while the emulator itself sent late by more than a tenth of the bins' 0.25 s (a
    loaded machine starving its thread; it counts that, `late_s_max`) says nothing about
    the pacing and is played again, up to 4 times; an off slope from a play that kept
    its clock fails at once."""
    tx, rx = virtual_pair
    counts = _counts(int(FS_HZ * 4))
    plays = []
    for _ in range(4):
        slope, late_s = _drifted_slope(tx, rx, counts)
        plays.append((round(slope, 1), round(late_s, 3)))
        # 2000 ppm = 20 Hz above nominal
        if abs(slope - FS_HZ * 1.002) <= 6.0 or late_s <= 0.025:
            break
    assert slope == pytest.approx(FS_HZ * 1.002, abs=6.0), f"(slope Hz, emulator late s) per play: {plays}"


def test_resample_for_clock_is_linear_interpolation_at_drifted_instants():
    x = np.arange(1001, dtype=np.int16)[:, None] * 10  # a ramp: interpolation is exact
    y = resample_for_clock(x, 1000.0)
    assert y.shape[0] == int(1000 * 1.001) + 1
    k = np.arange(y.shape[0])
    np.testing.assert_array_equal(y[:, 0], np.rint(10 * k / 1.001).astype(np.int16))


def test_rate_divisor_announces_the_low_rate(virtual_pair):
    tx, rx = virtual_pair
    counts = _counts(int(FS_HZ * 1))
    adc = EmulatedAdc(tx, counts, FS_HZ, 0.01, faults=AdcFaults(rate_divisor=10), speedup=4.0)
    dec = AdcDecoder(0)
    adc.start()
    ctr, s, v = concat_blocks(_drain(adc, rx, dec))
    assert dec.last_config_frame.sample_rate_hz == 1000.0
    np.testing.assert_array_equal(s, counts[::10][:len(s)])


def test_adc_over_the_emulated_slcan_adapter_loses_nothing():
    counts = _counts(int(FS_HZ * 1.5))
    with SlcanAdapter() as adapter:
        host = open_host_bus(adapter.slave_path)
        try:
            assert adapter.opened.wait(2.0)
            time.sleep(0.05)
            adc = EmulatedAdc(adapter.bus, counts, FS_HZ, 0.01, speedup=2.0)
            dec = AdcDecoder(0)
            adc.start()
            ctr, s, v = concat_blocks(_drain(adc, host, dec))
        finally:
            host.shutdown()
    assert v.all() and len(s) == (counts.shape[0] // 30) * 30
    np.testing.assert_array_equal(s, counts[:len(s)])
    assert adapter.counters.frames_overrun == 0
    assert adapter.counters.frames_to_host == adc.counters.frames_sent


def test_stop_ends_the_thread_promptly(virtual_pair):
    tx, _ = virtual_pair
    adc = EmulatedAdc(tx, _counts(int(FS_HZ * 60)), FS_HZ, 0.01, speedup=1.0)
    adc.start()
    time.sleep(0.2)
    t0 = time.monotonic()
    adc.stop()
    adc.join(2.0)
    assert adc.finished.is_set() and time.monotonic() - t0 < 1.0


# ------------------------------------------------------------------- GPS

def _sentences(n_epochs: int, rate_hz: float = 10.0) -> list[tuple[float, str]]:
    out = []
    for i in range(n_epochs):
        t = i / rate_hz
        hhmmss = f"1200{int(t):02d}.{int(round((t % 1) * 100)):02d}"
        for body in (f"GPRMC,{hhmmss},A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W,A",
                     f"GPGGA,{hhmmss},4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,",
                     "GPVTG,084.4,T,,M,022.4,N,041.5,K,A"):
            out.append((t, f"${body}*{nmea_checksum(body)}"))
    return out


def _read_all(port: serial.Serial, gps: EmulatedGps) -> list[str]:
    buf = b""
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and (not gps.finished.is_set() or port.in_waiting):
        buf += port.read(4096)
    return [x.decode() for x in buf.split(b"\r\n") if x]


def test_gps_writes_at_pace_with_outage_and_bad_checksums():
    sent = _sentences(30)
    with PtyPair() as pty:
        gps = EmulatedGps(pty, sent, speedup=3.0,
                          faults=GpsFaults(outage_at_s=1.0, outage_s=0.5, bad_checksum_every=10))
        port = serial.Serial(pty.slave_path, 115200, timeout=0.1)
        try:
            t0 = time.monotonic()
            gps.start(t0)
            lines = _read_all(port, gps)
        finally:
            port.close()
    assert gps.error is None
    assert time.monotonic() - t0 >= 2.9 / 3.0  # paced, not dumped
    assert len(lines) == len(sent)
    ok, bad, void = 0, 0, 0
    for line in lines:
        try:
            m = pynmea2.parse(line, check=True)
        except pynmea2.ChecksumError:
            bad += 1
            continue
        ok += 1
        if isinstance(m, pynmea2.types.talker.RMC) and m.status == "V":
            void += 1
    assert bad == gps.counters.bad_checksums == len(sent) // 10
    assert void > 0 and gps.counters.sentences_void == 15  # 5 epochs x 3 sentences


def test_silent_outage_and_rate_divisor():
    sent = _sentences(20)
    with PtyPair() as pty:
        gps = EmulatedGps(pty, sent, speedup=5.0, rate_divisor=2,
                          faults=GpsFaults(outage_at_s=0.6, outage_s=0.4, outage_mode="silent"))
        port = serial.Serial(pty.slave_path, 115200, timeout=0.1)
        try:
            gps.start()
            lines = _read_all(port, gps)
        finally:
            port.close()
    # 10 epochs kept (t = 0, 0.2, ...), those at 0.6 and 0.8 silenced
    assert len(lines) == 8 * 3
    assert gps.counters.sentences_silenced == 6


def test_void_and_corrupt_sentences_parse_as_a_receiver_without_fix_would_send():
    rmc = _sentences(1)[0][1]
    v = pynmea2.parse(void_sentence(rmc), check=True)
    assert v.status == "V" and v.lat == "" and v.spd_over_grnd is None
    gga = pynmea2.parse(void_sentence(_sentences(1)[1][1]), check=True)
    assert gga.gps_qual == 0
    with pytest.raises(pynmea2.ChecksumError):
        pynmea2.parse(corrupt_checksum(rmc), check=True)
