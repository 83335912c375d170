"""Segmenter, discard reasons, kinematics, the fixed grid, bad input (issue 2)."""

import dataclasses
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from edge.core.derivation import (DerivationConfig, SampleRateError, SectionDeriver, check_sample_rate,
                             derive_sections)
from edge.core.params import ParameterError, VehicleTrack
from edge.core.segmenter import exit_speed_mps, segment_kinematics, smearing_pct

FS = 2000.0
SCHEMA = json.loads((Path(__file__).resolve().parents[1] / "docs" / "summary.schema.json").read_text())
NOPW = DerivationConfig(prewhiten=False)  # settle time 0: discard counts are exact


@pytest.mark.parametrize("v1,entry,exit_", [(1.0, 136, 58), (3.8, 19, 16), (5.5, 10, 9)])
def test_table1_smearing(v1, entry, exit_):
    v2 = exit_speed_mps(v1, 1.6, 4.0)
    e, x = smearing_pct(v1, v2)
    assert abs(float(e) - entry) <= 1.0
    assert abs(float(x) - exit_) <= 1.0


def test_table1_standstill_row():
    assert float(exit_speed_mps(0.0, 1.6, 4.0)) == pytest.approx(3.58, abs=0.005)
    e, x = smearing_pct(0.0, float(exit_speed_mps(0.0, 1.6, 4.0)))
    assert math.isinf(float(e)) and float(x) == pytest.approx(100.0)


@pytest.mark.parametrize("v1,acc", [(5.0, 1.6), (10.0, -1.2), (8.0, 0.0)])
def test_kinematics_from_crossing_times(v1, acc):
    # closed form for constant acceleration: s(t) = v1 t + a t^2 / 2
    def t_at(s):
        return s / v1 if acc == 0 else (-v1 + math.sqrt(v1 * v1 + 2 * acc * s)) / acc
    got = segment_kinematics(1.0, 1.0 + t_at(2.0), 1.0 + t_at(4.0), 4.0)
    v2 = math.sqrt(v1 * v1 + 2 * acc * 4.0)
    assert got[0] == pytest.approx(v1, rel=1e-9)
    assert got[2] == pytest.approx(v2, rel=1e-9)
    assert got[1] == pytest.approx(4.0 / t_at(4.0), rel=1e-12)
    assert got[3] == pytest.approx(acc, abs=1e-9)


def noise(n, n_ch=1, seed=0):
    return np.random.default_rng(seed).standard_normal((n, n_ch)) if n_ch > 1 else \
        np.random.default_rng(seed).standard_normal(n)


def by_index(sections):
    return {s.index: s for s in sections if s.channel == 0}


def test_fixed_grid_whatever_the_start():
    # two passes that start at different places fall into the same sections
    for start in (0.0, 13.7, 5.2):
        n = int(100 / 10 * FS)
        pos = start + np.arange(n) * 10 / FS
        secs = derive_sections(noise(n), FS, pos, NOPW)
        for s in secs:
            assert s.chainage_start_m == 20 * s.index
            assert s.chainage_end_m == 20 * s.index + 22
        full = [s.index for s in secs if s.segments_used == 10]
        assert full and all(20 * i >= start for i in full)


def test_low_speed_discarded():
    n = int(60 / 3.0 * FS)
    secs = derive_sections(noise(n), FS, np.arange(n) * 3.0 / FS, NOPW)
    full = [s for s in secs if "incomplete" not in s.quality]
    assert full
    for s in full:
        assert s.segments_used == 0
        assert s.segments_discarded == {"low-speed": 10}
        r = s.record()
        assert all(v is None for v in r["levels_db"])
        assert "no-valid-segments" in r["quality"]
        assert r["speed_mean_mps"] == pytest.approx(3.0, rel=1e-3)


def test_smearing_discarded_then_used_as_speed_rises():
    # 5 m/s^2 from 4 m/s: early segments smear more than 19 %, later ones less
    v0, acc = 4.0, 5.0
    t = np.arange(int(8.0 * FS)) / FS
    pos = v0 * t + acc * t * t / 2
    secs = derive_sections(noise(t.size), FS, pos, dataclasses.replace(NOPW, mode="paper"))
    first = secs[0]
    # closed form per segment g (start 2g m): v1 = sqrt(v0^2 + 2 a 2g), v2 = sqrt(v1^2 + 2 a 4)
    expected = 0
    for g in range(10):
        v1 = math.sqrt(v0 * v0 + 2 * acc * 2 * g)
        v2 = math.sqrt(v1 * v1 + 2 * acc * 4)
        va = (v1 + v2) / 2
        expected += max(va / v1, v2 / va) - 1 > 0.19
    assert expected == 2
    assert first.segments_discarded == {"smearing": expected}
    later = [s for s in secs if s.index >= 6 and "incomplete" not in s.quality]
    assert later and all(s.segments_used == 10 for s in later)


def test_missing_samples_discard_exactly_the_segments_that_hold_them():
    n = int(100 / 10 * FS)
    pos = np.arange(n) * 10 / FS
    valid = np.ones(n, dtype=bool)
    k = int(51.0 / 10 * FS)  # 51 m: inside segments starting at 48 and 50 m (section 2)
    valid[k:k + 5] = False
    a = noise(n)
    a[k:k + 5] = np.nan  # values of samples that did not arrive are ignored
    secs = by_index(derive_sections(a, FS, pos, NOPW, valid=valid))
    assert secs[2].segments_discarded == {"missing-samples": 2}
    assert secs[2].segments_used == 8
    assert secs[1].segments_used == 10 and secs[3].segments_used == 10


def test_missing_samples_with_prewhitening_discard_the_settling_after_a_long_gap():
    # a gap longer than 50 ms: every segment overlapping [gap, gap end + settling] goes;
    # a short gap: only the segments that hold it
    n = int(200 / 10 * FS)
    pos = np.arange(n) * 10 / FS
    for gap_s, long_gap in ((0.0025, False), (0.2, True)):
        valid = np.ones(n, dtype=bool)
        k = int(101.0 / 10 * FS)
        m = int(gap_s * FS)
        valid[k:k + m] = False
        d = SectionDeriver(FS, DerivationConfig(), 1)
        secs = by_index(d.feed(noise(n), pos, valid=valid) + d.flush())
        settle_m = d.prewhitening.settle_samples / FS * 10 if long_gap else 0.0
        end_m = 101 + gap_s * 10
        # the gap itself is "missing-samples", the settling after it "settling"
        n_missing = sum(s.segments_discarded.get("missing-samples", 0) + s.segments_discarded.get("settling", 0)
                        for s in secs.values() if s.index >= 4)
        expected = len([g for g in range(40, 100) if 2 * g < end_m + settle_m + 0.01 and 2 * g + 4 > 101])
        assert n_missing == expected, (gap_s, n_missing, expected)


def test_short_gap_leaves_the_following_sections_unchanged():
    # the measurement behind the 50 ms rule: a 10 ms gap, filled by holding the last
    # value, changes no band of the sections after it by more than 0.01 dB
    from sim.freqdomain import constant_speed_record, random_profile
    fs = 10000.0
    x, r = random_profile(160.0, 0.001, seed=3)
    rec = constant_speed_record(x, r, 10.0, fs, pad_m=20.0)
    a = rec.accel_mps2 + 9.81
    ref = by_index(derive_sections(a, fs, rec.position_m))
    valid = np.ones(a.size, dtype=bool)
    k = int(81.0 / 10 * fs)
    valid[k:k + 100] = False
    got = by_index(derive_sections(a, fs, rec.position_m, valid=valid))
    assert got[4].segments_discarded == {"missing-samples": 1} and got[3].segments_discarded == {"missing-samples": 1}
    for i in (5, 6):
        assert got[i].segments_used == 10
        np.testing.assert_allclose(got[i].levels_db, ref[i].levels_db, atol=0.01)


def test_gps_gap_and_jump():
    n = int(120 / 10 * FS)
    pos = np.arange(n) * 10 / FS
    pos[int(61 / 10 * FS):int(67 / 10 * FS)] = np.nan  # 6 m without a position
    secs = by_index(derive_sections(noise(n), FS, pos, NOPW))
    gap = secs[3].segments_discarded.get("gps-gap", 0) + secs[2].segments_discarded.get("gps-gap", 0)
    assert gap >= 4
    assert secs[1].segments_used == 10 and secs[4].segments_used == 10
    # a position jump (a GPS correction) discards the segments around it
    pos2 = np.arange(n) * 10 / FS
    pos2[int(70 / 10 * FS):] += 0.5
    secs2 = by_index(derive_sections(noise(n), FS, pos2, NOPW))
    assert secs2[3].segments_discarded.get("gps-gap", 0) >= 1


def test_reversing_counted_by_the_stream_refused_by_whole_record():
    t = np.arange(int(30 * FS)) / FS
    # forward 10 m/s to 100 m, back 10 m, forward again
    pos = np.where(t < 10, 10 * t, np.where(t < 11, 100 - 10 * (t - 10), 90 + 10 * (t - 11)))
    d = SectionDeriver(FS, NOPW, 1)
    secs = by_index(d.feed(noise(t.size), pos) + d.flush())
    assert sum(s.segments_discarded.get("reversing", 0) for s in secs.values()) >= 1
    assert secs[2].segments_used == 10 and secs[6].segments_used == 10
    with pytest.raises(ValueError, match="backwards by 10"):
        derive_sections(noise(t.size), FS, pos, NOPW)


def test_standing_still_does_not_grow_memory_and_is_low_speed():
    # 10 m/s to 50 m, stand 60 s, go on
    t = np.arange(int(75 * FS)) / FS
    pos = np.where(t < 5, 10 * t, np.where(t < 65, 50.0, 50 + 10 * (t - 65)))
    d = SectionDeriver(FS, NOPW, 1)
    secs = []
    for i in range(0, t.size, 200):
        secs += d.feed(noise(200, seed=i), pos[i:i + 200])
        assert d._n <= d._cap
    secs = by_index(secs + d.flush())
    assert secs[2].segments_discarded.get("low-speed", 0) >= 1
    assert secs[4].segments_used == 10


def test_multichannel_one_record_per_channel():
    n = int(60 / 10 * FS)
    a = noise(n, 3)
    a[:, 1] *= 2.0
    secs = derive_sections(a, FS, np.arange(n) * 10 / FS, NOPW)
    full = [s for s in secs if s.segments_used == 10]
    idx = sorted({s.index for s in full})
    assert idx
    for i in idx:
        chans = [s for s in full if s.index == i]
        assert [s.channel for s in chans] == [0, 1, 2]
        assert not np.allclose(chans[0].levels_db, chans[2].levels_db)  # independent columns
    s0 = [s for s in full if s.channel == 0][0]
    s1 = [s for s in full if s.channel == 1 and s.index == s0.index][0]
    # channel 1 scaled by 2: +6.02 dB in every band, twice the RMS, other channels unchanged
    b = a.copy()
    b[:, 1] /= 2.0
    t1 = [s for s in derive_sections(b, FS, np.arange(n) * 10 / FS, NOPW)
          if s.channel == 1 and s.index == s0.index][0]
    np.testing.assert_allclose(s1.levels_db - t1.levels_db, 20 * np.log10(2), atol=1e-9)
    assert s1.rms_accel_mps2 == pytest.approx(2 * t1.rms_accel_mps2, rel=1e-12)


def test_record_keys_and_schema():
    n = int(60 / 10 * FS)
    utc = 1.7e9 + np.arange(n) / FS
    cfg = DerivationConfig(prewhiten=False, include_psd=True)
    secs = derive_sections(noise(n), FS, np.arange(n) * 10 / FS, cfg, utc_s=utc)
    for s in secs:
        r = s.record(vehicle_id="T1", sensor_id="S1", axle_box="1L", rail="left", run_id="r1",
                     lat_deg=52.2, lon_deg=0.12, direction="increasing", extra_discarded={"queue-overflow": 1})
        jsonschema.validate(r, SCHEMA)
        assert r["segments_discarded"]["queue-overflow"] == 1
        assert len(r["bands_m"]) == len(r["levels_db"]) == len(r["limit_db"]) == 18
        assert r["bands_m"][0] == 1.0 and r["bands_m"][-1] == 0.02
        assert r["time_start_utc"].endswith("Z")
        json.dumps(r, allow_nan=False)
    full = [s.record() for s in secs if s.segments_used == 10]
    assert full and all(x is not None for x in full[0]["levels_db"])
    assert full[0]["exceedance_db"][5] == pytest.approx(full[0]["levels_db"][5] - full[0]["limit_db"][5])
    bad = dict(full[0], rail="middle")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, SCHEMA)
    with pytest.raises(ValueError, match="colour"):
        secs[0].record(colour="red")
    with pytest.raises(ValueError, match="teleport"):
        secs[0].record(extra_discarded={"teleport": 1})


def test_sampling_rate_rule_refused_with_numbers():
    with pytest.raises(SampleRateError, match=r"1000 Hz .*2 x 20 m/s / 0.03 m = 1333.3 Hz"):
        SectionDeriver(1000.0)
    with pytest.raises(SampleRateError, match="1333.3"):
        DerivationConfig(sample_rate_hz=1200.0)
    check_sample_rate(1340.0, DerivationConfig())  # the paper's 1.34 kHz is enough
    with pytest.raises(SampleRateError):
        derive_sections(np.zeros(5000), 800.0, np.arange(5000) * 0.01)


@pytest.mark.parametrize("kwargs,match", [
    (dict(v_min_mps=-1.0), "v_min_mps"),
    (dict(segment_length_m=2.0), "segment_length_m"),
    (dict(section_hop_m=21.0), "section_hop_m"),
    (dict(segments_per_section=0), "segments_per_section"),
    (dict(mode="magic"), "mode"),
    (dict(smearing_max_pct=float("nan")), "smearing_max_pct"),
    (dict(v_max_mps=3.0), "v_min_mps"),
    (dict(iso3095_extension="wavy"), "iso3095_extension"),
    (dict(band_lambda_min_m=0.033), "band range"),
])
def test_bad_parameters_named(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        DerivationConfig(**kwargs)


def test_config_from_mapping():
    cfg = DerivationConfig.from_mapping({"v_min_mps": 4.0, "vehicle_track": {"wheel_mass_kg": 900.0}})
    assert cfg.v_min_mps == 4.0 and cfg.vehicle_track == VehicleTrack(wheel_mass_kg=900.0)
    with pytest.raises(ParameterError, match="derivation.vmin"):
        DerivationConfig.from_mapping({"vmin": 4.0})


@pytest.mark.parametrize("call,match", [
    (lambda: derive_sections(np.r_[np.zeros(10), np.nan, np.zeros(5000)], FS, np.arange(5011) * 0.005),
     "not finite .* sample 10"),
    (lambda: derive_sections(np.zeros(100), FS, np.arange(99) * 0.005), "one value per sample"),
    (lambda: derive_sections(np.zeros(100), -5.0, np.arange(100) * 0.005), "sample_rate"),
    (lambda: derive_sections(np.zeros(100), 0.0, np.arange(100) * 0.005), "sample_rate"),
    (lambda: derive_sections(np.zeros(100), FS, np.r_[np.arange(50) * 0.1, np.arange(50) * 0.1]), "backwards"),
    (lambda: derive_sections(np.zeros(3), FS, [0.0, np.inf, 1.0]), "infinite"),
    (lambda: SectionDeriver(FS, n_channels=2).feed(np.zeros((10, 3)), np.zeros(10)), "shape"),
    (lambda: SectionDeriver(FS).feed(np.zeros(10), np.zeros(10), valid=np.ones(9, bool)), "valid"),
    (lambda: SectionDeriver(FS, n_channels=0), "n_channels"),
])
def test_bad_input_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("seed", [0, 1])
def test_stream_survives_a_messy_run(seed):
    # random speeds (standing, crawling, fast), reversing, GPS gaps and jumps, lost samples,
    # random block sizes: the deriver never raises, never outgrows its buffer, and every
    # record it emits is valid against the schema
    rng = np.random.default_rng(seed)
    fs = 1500.0
    n = int(150 * fs)
    t = np.arange(n) / fs
    knots = np.cumsum(rng.uniform(2, 15, 40))
    v = np.interp(t, knots, rng.choice([0.0, 0.5, 2.0, 5.0, 12.0, 22.0, -1.0], size=40))
    pos = np.cumsum(v) / fs
    pos[rng.integers(0, n, 20)] = np.nan
    for k in rng.integers(0, n - 3000, 4):
        pos[k:k + rng.integers(10, 3000)] = np.nan
    pos[n // 2:] += 7.5  # a GPS correction
    valid = rng.random(n) > 0.001
    a = rng.standard_normal((n, 2))
    d = SectionDeriver(fs, DerivationConfig(), 2)
    out = []
    i = 0
    while i < n:
        b = int(rng.integers(1, 5000))
        out += d.feed(a[i:i + b], pos[i:i + b], valid=valid[i:i + b])
        assert d._n <= d._cap
        i += b
    out += d.flush()
    assert out
    for s in out:
        jsonschema.validate(s.record(), SCHEMA)
    idx = [s.index for s in out if s.channel == 0]
    assert idx == sorted(idx) and len(set(idx)) == len(idx)


@pytest.mark.parametrize("mode", ["paper", "inverse"])
def test_antialias_cutoff_limits_bands(mode):
    # lines above max_frequency_hz (an anti-alias filter's pass band) are not valid: at
    # 10 m/s and 300 Hz that is 30 cycles/m, so bands with an upper edge above it are null
    fs = 5000.0
    n = int(12 * fs)
    secs = derive_sections(noise(n), fs, np.arange(n) * 10 / fs,
                           DerivationConfig(mode=mode, max_frequency_hz=300.0))
    full = [s for s in secs if s.segments_used == 10]
    assert full
    from edge.core.bands import exact_centres_cpm
    hi = exact_centres_cpm(full[0].bands_m) * 10 ** 0.05
    for s in full:
        assert np.all(np.isnan(s.levels_db[hi > 30.0]))
        assert np.all(np.isfinite(s.levels_db[hi <= 30.0]))


@pytest.mark.parametrize("mode", ["paper", "inverse"])
def test_a_gap_in_the_stream_discards_the_settling_after_it(mode):
    # 20 s at 10 m/s, 1 s of samples lost at 10 s (100-110 m), the rest fed as it came:
    # with mark_gap() the segments within the pre-whitening's settling time after the gap
    # (one FIR length: its state is estimated again after the gap, docs/derivation.md
    # "Settling") are "settling", and the sections after it match the same sections of
    # the run with nothing lost (the steady state)
    fs, v = 2000.0, 10.0
    t = np.arange(int(20 * fs)) / fs
    a, pos = noise(t.size), v * t
    lost = (t >= 10.0) & (t < 11.0)
    i_gap = int(np.argmax(lost))
    a_after, pos_after = a[~lost][i_gap:], pos[~lost][i_gap:]

    def derive(mark, whole=False):
        d = SectionDeriver(fs, DerivationConfig(mode=mode), 1)
        if whole:
            out = d.feed(a, pos)
        else:
            out = d.feed(a[:i_gap], pos[:i_gap])
            if mark:
                out += d.mark_gap()
            out += d.feed(a_after, pos_after)
        return d, {s.index: s for s in out + d.flush()}

    d, marked = derive(True)
    _, whole = derive(False, whole=True)
    settled_m = 110.0 + d.prewhitening.settle_samples / fs * v  # 111.0 m
    assert settled_m <= 111.01
    straddling = [s for s in marked.values() if s.chainage_start_m < settled_m < s.chainage_end_m]
    assert straddling and all(s.segments_discarded.get("settling", 0) >= 1 for s in straddling)
    after = [i for i, s in marked.items() if s.chainage_start_m >= settled_m and s.chainage_end_m <= 180.0]
    assert after
    for i in after:
        assert marked[i].segments_used == 10
        assert np.nanmax(np.abs(marked[i].levels_db - whole[i].levels_db)) <= 0.05
    before = [i for i, s in marked.items() if 45.0 <= s.chainage_start_m and s.chainage_end_m <= 100.0]
    assert before and all(marked[i].segments_used == 10 for i in before)
