"""Input from the wire never raises and never poisons later input (issue 16).

Hypothesis state machines drive the shared `Sequencer`, the CAN `AdcDecoder`, the
`SerialAdcDecoder` and the NMEA parser with arbitrary frame orders, counters, field
values and bytes. After every step: nothing raised, the counters account for every
frame/sentence once. At the end (teardown): a clean stream sent after the chaos comes
out complete and exact, i.e. no earlier input poisoned the state.
"""

from __future__ import annotations

import functools
import math
import operator
import os

import numpy as np
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from drivers.can_adc import (
    CONFIG_ID,
    SAMPLE_ID_CLASSIC,
    SAMPLE_ID_FD,
    AdcDecoder,
    AdcEncoder,
    encode_config_payload,
)
from drivers.nmea import NmeaDecoder
from drivers.sequencer import Sequencer
from drivers.serial_adc import SerialAdcDecoder, SerialAdcEncoder, encode_sample_frame
from drivers.types import AdcConfig, DriverCounters, SampleBlock

# short in the suite (the fuzzers in bench/fuzz.py run long); no shrinking phase for
# hours: a failure prints its steps, reproducible (derandomize) with the seed printed
SETTINGS = settings(max_examples=int(os.environ.get("ROUGHLOG_PROPERTY_EXAMPLES", "12")), stateful_step_count=15, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck), derandomize=True,
                    phases=[Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink, Phase.explain])
META = {"scale_mps2_per_count": 0.01, "sample_rate_hz": 10000.0, "adc_id": 0}


def _clean_counts(n: int, n_ch: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(-30000, 30000, size=(n, n_ch)).astype(np.int16)


def _assert_exact(blocks: list[SampleBlock], first: int, counts: np.ndarray) -> None:
    """Every slot first..first+n is in `blocks`, valid, with exactly its value."""
    got = {}
    for b in blocks:
        for c, row, v in zip(b.counters.tolist(), b.samples, b.valid):
            if first <= c < first + counts.shape[0] and v:
                got[c] = row
    missing = [c for c in range(first, first + counts.shape[0]) if c not in got]
    assert not missing, f"{len(missing)} clean slots missing after the chaos, first {missing[:3]}"
    assert np.array_equal(np.array([got[c] for c in range(first, first + counts.shape[0])]), counts)


def _check_blocks(blocks: list[SampleBlock], n_ch: int) -> None:
    for b in blocks:
        assert b.first_counter >= 0 and b.samples.shape == (b.n_samples, n_ch)
        assert b.valid.shape == (b.n_samples,)


# ---------------------------------------------------------------------------
# Sequencer


class SequencerMachine(RuleBasedStateMachine):
    N_CH = 2

    @initialize(bits=st.sampled_from([16, 32]), window=st.integers(0, 8))
    def setup(self, bits: int, window: int) -> None:
        self.counters = DriverCounters()
        self.seq = Sequencer(bits, self.counters, reorder_window_frames=window, max_gap_slots=200, history=64)
        self.pushed = 0
        self.t = 0.0
        self.last_end: int | None = None

    def _take(self, blocks: list[SampleBlock], restarts_before: int) -> None:
        _check_blocks(blocks, self.N_CH)
        if self.counters.restarts != restarts_before:
            self.last_end = None  # a counted ADC restart in this call: the stream may start lower
        for b in blocks:
            # otherwise the stream never moves backwards
            if self.last_end is not None and self.counters.restarts == restarts_before:
                assert b.first_counter >= self.last_end, (b.first_counter, self.last_end)
            self.last_end = b.end_counter

    @rule(frames=st.lists(st.tuples(st.integers(0, 70000), st.integers(1, 12)), min_size=1, max_size=12),
          dt=st.floats(0, 0.2))
    def push(self, frames, dt) -> None:
        self.t += dt
        mod = self.seq.modulus
        wire = np.array([w % mod for w, _ in frames], np.int64)
        ln = np.array([k for _, k in frames], np.int64)
        vals = [np.full((k, self.N_CH), 7, np.int16) for k in ln.tolist()]
        self.pushed += len(frames)
        r = self.counters.restarts
        self._take(self.seq.push(wire, ln, vals, np.full(len(frames), self.t), self.N_CH, META), r)

    @rule(near=st.lists(st.tuples(st.integers(-30, 30), st.integers(1, 12)), min_size=1, max_size=12))
    def push_near(self, near) -> None:
        # overlapping, repeated and reordered counters around the current position
        base = self.seq.next_counter or 0
        frames = [(max(0, base + d), k) for d, k in near]
        self.push(frames, 0.0)

    @rule(dt=st.floats(0, 1))
    def poll(self, dt) -> None:
        self.t += dt
        self._take(self.seq.poll(self.t, self.N_CH, META), self.counters.restarts)

    @rule()
    def flush(self) -> None:
        self._take(self.seq.flush(self.N_CH, META), self.counters.restarts)

    @invariant()
    def every_frame_accounted_once(self) -> None:
        if hasattr(self, "counters"):
            c = self.counters
            assert c.frames_ok + c.frames_duplicated + c.frames_late == self.pushed

    def teardown(self) -> None:
        if not hasattr(self, "seq"):
            return
        self._take(self.seq.flush(self.N_CH, META), self.counters.restarts)
        # a clean stream well past everything seen: all of it, exactly
        first = max(self.seq._max_seen, self.seq.next_counter or 0) + self.seq.max_gap_slots + 1000
        counts = _clean_counts(400, self.N_CH, 1)
        out = []
        for i in range(0, 400, 10):
            out += self.seq.push(np.array([(first + i) % self.seq.modulus]), np.array([10]),
                                 [counts[i:i + 10]], np.array([self.t + 1 + i * 1e-4]), self.N_CH, META)
        out += self.seq.flush(self.N_CH, META)
        _check_blocks(out, self.N_CH)
        _assert_exact(out, first, counts)


TestSequencer = SequencerMachine.TestCase
TestSequencer.settings = SETTINGS


def test_overlapping_sample_counters_do_not_raise_and_keep_the_first_value():
    # the fuzzer's find (issue 16): [0, 3) then [1, 2) raised in flush ("negative dimensions")
    c = DriverCounters()
    s = Sequencer(16, c)
    out = s.push(np.array([0, 1]), np.array([3, 1]), [np.full((3, 1), 1, np.int16), np.full((1, 1), 2, np.int16)],
                 np.zeros(2), 1, META)
    out += s.flush(1, META)
    rows = np.concatenate([b.samples[:, 0] for b in out])
    assert rows.tolist() == [1, 1, 1] and c.frames_duplicated == 1 and c.frames_ok == 1
    # and a partly overlapping one gives only its new slots
    c = DriverCounters()
    s = Sequencer(32, c)
    out = s.push(np.array([0, 2]), np.array([3, 3]), [np.full((3, 1), 1, np.int16), np.full((3, 1), 2, np.int16)],
                 np.zeros(2), 1, META) + s.flush(1, META)
    assert np.concatenate([b.samples[:, 0] for b in out]).tolist() == [1, 1, 1, 2, 2]


# ---------------------------------------------------------------------------
# CAN decoder


class CanDecoderMachine(RuleBasedStateMachine):
    CFG = AdcConfig(adc_id=0, sample_rate_hz=10000.0, n_channels=4, scale_mps2_per_count=0.01)

    def __init__(self) -> None:
        super().__init__()
        self.dec = AdcDecoder(0, self.CFG, max_gap_slots=500)
        self.t = 0.0

    def _frames(self, ids, datas) -> None:
        self.t += 0.001
        _check_blocks(self.dec.decode_frames(np.array(ids, np.int64), datas, np.full(len(ids), self.t)),
                      self.dec.config.n_channels if self.dec.config else 0)

    @rule(fd=st.booleans(), counter=st.integers(0, 2**32 - 1), payload=st.binary(min_size=62, max_size=62))
    def sample(self, fd, counter, payload) -> None:
        if fd:
            self._frames([SAMPLE_ID_FD], [counter.to_bytes(4, "little") + payload[:60]])
        else:
            self._frames([SAMPLE_ID_CLASSIC], [(counter & 0xFFFF).to_bytes(2, "little") + payload[:6]])

    @rule(ident=st.integers(-1, 0x7FF), data=st.binary(max_size=64))
    def any_frame(self, ident, data) -> None:
        self._frames([ident], [data])

    @rule(version=st.integers(0, 255), n_ch=st.integers(0, 255), rate=st.integers(0, 0xFFFF),
          scale=st.floats(width=32))
    def config(self, version, n_ch, rate, scale) -> None:
        import struct
        self._frames([CONFIG_ID], [struct.pack("<BBHf", version, n_ch, rate, scale)])

    @rule(dt=st.floats(0, 1))
    def poll(self, dt) -> None:
        self.t += dt
        self.dec.poll(self.t)

    @invariant()
    def every_frame_accounted_once(self) -> None:
        assert self.dec.counters.consistent(), self.dec.counters.as_dict()

    def teardown(self) -> None:
        self.dec.flush()
        enc = AdcEncoder(self.CFG, fd=True)
        self._frames([CONFIG_ID], [encode_config_payload(self.CFG)])
        seq = self.dec._seq[True]
        first = max(seq._max_seen, seq.next_counter or 0) + 500 + 1000
        counts = _clean_counts(enc.k * 40, 4, 2)
        msgs = enc.sample_frames(first, counts)
        out = self.dec.decode_messages(msgs, np.arange(len(msgs)) * 1e-4 + self.t + 1) + self.dec.flush()
        _assert_exact(out, first, counts)


TestCanDecoder = CanDecoderMachine.TestCase
TestCanDecoder.settings = SETTINGS


# ---------------------------------------------------------------------------
# Serial decoder


class SerialDecoderMachine(RuleBasedStateMachine):
    CFG = AdcConfig(adc_id=0, sample_rate_hz=10000.0, n_channels=2, scale_mps2_per_count=0.01)

    def __init__(self) -> None:
        super().__init__()
        self.dec = SerialAdcDecoder(0, self.CFG, max_gap_slots=500)
        self.t = 0.0

    def _feed(self, data: bytes) -> None:
        self.t += 0.001
        _check_blocks(self.dec.feed(data, self.t), self.dec.config.n_channels)

    @rule(data=st.binary(max_size=200))
    def noise(self, data) -> None:
        self._feed(data)

    @rule(counter=st.integers(0, 2**32 - 1), k=st.integers(1, 20), n_ch=st.integers(1, 4),
          cut=st.integers(0, 200))
    def frame(self, counter, k, n_ch, cut) -> None:
        f = encode_sample_frame(0, counter, np.ones((k, n_ch), np.int16))
        self._feed(f[:cut] if cut < len(f) else f)  # sometimes torn

    @rule(delta=st.integers(-40, 40), k=st.integers(1, 20))
    def frame_near(self, delta, k) -> None:
        # overlapping and repeated counters around the current position
        base = self.dec._seq.next_counter or 0
        self._feed(encode_sample_frame(0, max(0, base + delta), np.ones((k, 2), np.int16)))

    @rule(dt=st.floats(0, 1))
    def poll(self, dt) -> None:
        self.t += dt
        self.dec.poll(self.t)

    @invariant()
    def every_frame_accounted_once(self) -> None:
        assert self.dec.counters.consistent(), self.dec.counters.as_dict()

    def teardown(self) -> None:
        self.dec.feed(b"\x00" * 16, self.t)  # end whatever torn frame is in the buffer
        self.dec.flush()
        seq = self.dec._seq
        first = max(seq._max_seen, seq.next_counter or 0) + 500 + 1000
        enc = SerialAdcEncoder(self.CFG, slots_per_frame=20, first_counter=first)
        counts = _clean_counts(400, 2, 3)
        out = self.dec.feed(enc.config_frame() + enc.feed(counts), self.t + 1) + self.dec.flush()
        _assert_exact(out, first, counts)


TestSerialDecoder = SerialDecoderMachine.TestCase
TestSerialDecoder.settings = SETTINGS


# ---------------------------------------------------------------------------
# NMEA


def _sentence(body: str) -> bytes:
    return f"${body}*{functools.reduce(operator.xor, body.encode(), 0):02X}\r\n".encode()


_field = st.text(alphabet="0123456789.-ANSEWVM", max_size=12)


class NmeaMachine(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        self.dec = NmeaDecoder()
        self.t = 0.0

    def _feed(self, data: bytes) -> None:
        self.t += 0.05
        for f in self.dec.feed(data, self.t):
            assert math.isnan(f.utc_s) or 3.1e8 < f.utc_s < 7.3e9  # 1980..2200

    @rule(time=_field, status=_field, date=st.one_of(_field, st.integers(0, 999999).map(lambda d: f"{d:06d}")),
          lat=_field, lon=_field, talker=st.sampled_from(["GP", "GN", "XX"]))
    def rmc(self, time, status, date, lat, lon, talker) -> None:
        self._feed(_sentence(f"{talker}RMC,{time},{status[:1]},{lat},N,{lon},E,1.0,2.0,{date},,,A"))

    @rule(time=_field, q=_field, fields=st.lists(_field, max_size=12))
    def gga(self, time, q, fields) -> None:
        self._feed(_sentence(f"GPGGA,{time},4807.038,N,01131.000,E,{q}," + ",".join(fields)))

    @rule(y=st.integers(-5, 99999), m=st.integers(-2, 20), d=st.integers(-2, 40), time=_field)
    def zda(self, y, m, d, time) -> None:
        self._feed(_sentence(f"GPZDA,{time},{d},{m},{y},00,00"))

    @rule(data=st.binary(max_size=120))
    def noise(self, data) -> None:
        self._feed(data)

    @rule(body=st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=90))
    def any_checksummed(self, body) -> None:
        self._feed(_sentence(body))

    @invariant()
    def every_sentence_accounted_once(self) -> None:
        assert self.dec.stats.consistent(), self.dec.stats.as_dict()

    def teardown(self) -> None:
        self._feed(b"\r\n")
        self.dec.flush(self.t)
        # clean epochs after the chaos: each comes out valid, with its own date and time
        # (but one at the time of day just emitted is a late repeat, by design)
        late = self.dec.parser._emitted_tod
        fixes = []
        for i in range(4):
            hhmmss = f"2359{10 + i:02d}"
            fixes += self.dec.feed(_sentence(f"GPRMC,{hhmmss}.00,A,4807.038,N,01131.000,E,10.0,84.4,160126,,,A")
                                   + _sentence(f"GPGGA,{hhmmss}.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
                                   self.t + 10 + i)
        fixes += self.dec.flush(self.t + 20)
        clean = [f for f in fixes if f.time_of_day_s >= 86350]
        assert [round(f.utc_s - 1768521600) for f in clean] == [
            x for x in (86350, 86351, 86352, 86353) if late is None or round(late) != x]
        assert all(f.valid for f in clean)


TestNmea = NmeaMachine.TestCase
TestNmea.settings = SETTINGS


def test_rmc_with_an_impossible_date_is_refused_alone():
    dec = NmeaDecoder()
    fixes = dec.feed(_sentence("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,310299,003.1,W"), 1.0)
    for i in range(4):
        fixes += dec.feed(_sentence(f"GPRMC,12352{i},A,4807.038,N,01131.000,E,022.4,084.4,160126,003.1,W"), 2.0 + i)
    fixes += dec.flush(9.0)
    assert [f.time_of_day_s for f in fixes] == [45320, 45321, 45322, 45323]
    assert dec.stats.malformed == {"bad-date": 1}
