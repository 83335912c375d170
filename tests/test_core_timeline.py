"""edge.timeline against closed forms: constant-acceleration kinematics, a known
ADC clock error with jitter, great-circle distances, gaps, bounded memory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.nmea import Fix
from drivers.types import SampleBlock
from edge.core.timeline import (ClockFit, SampleRateError, Timeline, TimelineConfig, check_sample_rate,
                           haversine_m, min_sample_rate_hz)

R_M = 6371008.8
LAT0, LON0 = 50.0, 10.0


def test_minimum_rate_closed_form_and_refusal():
    assert min_sample_rate_hz(20.0, 0.03) == pytest.approx(1333.333333)
    assert min_sample_rate_hz(10.0, 0.02) == pytest.approx(1000.0)
    check_sample_rate(1340.0)
    with pytest.raises(SampleRateError, match="1000 Hz is below the method's minimum 1333.3 Hz"):
        check_sample_rate(1000.0)
    with pytest.raises(SampleRateError):
        Timeline(nominal_rate_hz=1200.0)
    with pytest.raises(ValueError, match="max_fix_gap_s"):
        TimelineConfig(max_fix_gap_s=0)


def test_haversine_against_arcs():
    assert haversine_m(0.0, 0.0, 1.0, 0.0) == pytest.approx(R_M * math.pi / 180, rel=1e-12)
    assert haversine_m(0.0, 0.0, 0.0, 90.0) == pytest.approx(R_M * math.pi / 2, rel=1e-12)
    # a parallel at 60 deg: chord of the small circle ~ arc for 0.01 deg
    assert haversine_m(60.0, 0.0, 60.0, 0.01) == pytest.approx(R_M * math.radians(0.01) * 0.5, rel=1e-6)


def _run(*, fs_true=10000 * (1 + 200e-6), duration_s=40.0, v0=4.0, acc=0.15, gps_hz=10.0,
         tunnel=None, config=None, chainage_fn=None, speed_factor=1.0, seed=0, block=280,
         gga_only=False, lost_blocks=0.01, gps_latency_s=0.06):
    """A tram accelerating north from (LAT0, LON0): the ADC's blocks arrive with
    jitter and stalls, fixes at gps_hz with latency. Returns the timeline and the
    popped blocks with the true sample times."""
    rng = np.random.default_rng(seed)
    t_mono0 = 5000.0
    utc0 = 1.8e9
    def s_true(t):
        return v0 * t + 0.5 * acc * t * t
    fixes = []
    for k in range(int(duration_s * gps_hz) + 1):
        tf = k / gps_hz
        if tunnel and tunnel[0] <= tf < tunnel[1]:
            continue
        lat = LAT0 + math.degrees(s_true(tf) / R_M)
        v = (v0 + acc * tf) * speed_factor
        fixes.append(Fix(receive_monotonic_s=t_mono0 + tf + gps_latency_s + rng.exponential(0.02),
                         utc_s=math.nan if gga_only else utc0 + tf, lat_deg=lat, lon_deg=LON0,
                         speed_mps=math.nan if gga_only else v, course_deg=0.0, valid=True,
                         quality=1, hdop=0.8, sats=9, talker="GN", time_of_day_s=tf))
    tl = Timeline(config or TimelineConfig(gps_latency_s=gps_latency_s), chainage_fn=chainage_fn)
    n = int(duration_s * fs_true)
    out, fi = [], 0
    for c0 in range(0, n - block, block):
        t_emit = t_mono0 + (c0 + block - 1) / fs_true
        rx = t_emit + 0.0005 + rng.exponential(0.002) + (0.05 if rng.random() < 0.01 else 0.0)
        while fi < len(fixes) and fixes[fi].receive_monotonic_s <= rx:
            tl.push_fix(fixes[fi])
            fi += 1
        if rng.random() < lost_blocks:
            continue
        tl.push_block(SampleBlock(c0, np.zeros((block, 1), np.int16), np.ones(block, bool), rx, 0.01, 10000.0))
        out += tl.pop()
    out += tl.pop(force=True)
    c = np.concatenate([o.block.counters for o in out])
    return dict(tl=tl, out=out, counters=c, t_true=t_mono0 + c / fs_true,
                tau=c / fs_true, s_true=s_true, t_mono0=t_mono0, utc0=utc0)


def test_clock_fit_finds_200ppm_under_jitter_and_stalls():
    r = _run(duration_s=30.0)
    tl = r["tl"]
    fs_true = 10000 * (1 + 200e-6)
    assert abs(tl.rate_hz / fs_true - 1) * 1e6 < 2.0
    assert tl.status()["rate_offset_ppm"] == pytest.approx(200.0, abs=2.0)
    t = np.concatenate([o.time_s for o in r["out"]])
    late = r["tau"] > 5.0       # after the first seconds of fitting
    err = t[late] - r["t_true"][late]
    # the fit sits on the least-delayed arrivals: 0.5 ms constant latency, no more than 1 ms off
    assert np.all(np.abs(err - 0.0005) < 1e-3)
    # the samples' UTC (the positions' time base) never steps: between consecutive samples
    # it moves as the ADC's clock does, give or take the slew (<= 1000 ppm) and the
    # estimate's slope error
    utc = np.concatenate([o.utc_s for o in r["out"]])
    step = np.diff(utc) - np.diff(r["t_true"])
    assert np.max(np.abs(step[np.diff(r["counters"]) == 1])) < 3e-3 / fs_true
    assert tl.status()["clock_steps"] == 0


@pytest.mark.parametrize("ppm", [-200.0, 0.0, 150.0])
def test_clock_fit_alone_recovers_rate(ppm):
    rng = np.random.default_rng(3)
    fs = 2000.0 * (1 + ppm * 1e-6)
    fit = ClockFit(2000.0, window_s=60.0, bin_s=0.25)
    for c in range(0, 2000 * 90, 40):
        fit.add(c, 10.0 + c / fs + rng.exponential(0.003))
    assert (fit.rate_hz / 2000.0 - 1) * 1e6 == pytest.approx(ppm, abs=3.0)


def test_positions_follow_constant_acceleration():
    r = _run()
    pos = np.concatenate([o.position_m for o in r["out"]])
    spd = np.concatenate([o.speed_mps for o in r["out"]])
    utc = np.concatenate([o.utc_s for o in r["out"]])
    ok = np.isfinite(pos)
    tau = r["tau"]
    # positioned from the first fix to the last one (the first sample is taken with the
    # first fix, and placed 0.5 ms late: the ADC's latency)
    assert ok[(tau > 0.001) & (tau < 39.5)].all()
    err = pos[ok] - r["s_true"](tau[ok])
    # the origin is the first fix, placed with that fix's own extra latency (exp, 20 ms
    # mean) at 4 m/s: a constant offset of a few cm; around it the fixes' least latency
    # (minimum of 64) and the ADC's 0.5 ms leave < 1 cm at <= 10 m/s
    late = tau[ok] > 5
    assert abs(np.mean(err[late])) < 4.0 * 0.1
    assert np.ptp(err[late]) < 0.01
    assert np.max(np.abs(spd[ok] - (4.0 + 0.15 * tau[ok]))) < 0.01
    assert np.max(np.abs(utc[ok] - (r["utc0"] + tau[ok]))[tau[ok] > 5]) < 0.01
    st = r["tl"].status()
    assert st.get("distance_mismatches", 0) == 0 and st["below_min_rate"] is False
    assert all(o.flags == () for o in r["out"])


def test_tunnel_longer_than_the_gap_limit_leaves_samples_unpositioned():
    r = _run(tunnel=(12.0, 17.0), config=TimelineConfig(max_fix_gap_s=3.0, gps_latency_s=0.06))
    pos = np.concatenate([o.position_m for o in r["out"]])
    tau = r["tau"]
    # the last fix before the tunnel is at 11.9 s, the first after it at 17.0 s
    # (sample times carry the ADC's 0.5 ms latency, fix times up to ~10 ms of theirs)
    inside = (tau > 11.95) & (tau < 16.99)
    assert np.isnan(pos[inside]).all()
    before, after = (tau > 1) & (tau < 11.85), (tau > 17.2) & (tau < 39.5)
    assert np.isfinite(pos[before]).all() and np.isfinite(pos[after]).all()
    # across the gap the position continued by the great-circle distance: still on the truth
    assert np.max(np.abs(pos[after] - r["s_true"](tau[after]))) < 0.1
    assert r["tl"].status()["fix_gaps"] == 1


def test_short_gap_is_bridged():
    r = _run(tunnel=(12.0, 13.5), config=TimelineConfig(max_fix_gap_s=3.0, gps_latency_s=0.06))
    pos = np.concatenate([o.position_m for o in r["out"]])
    tau = r["tau"]
    sel = (tau > 1) & (tau < 39)
    assert np.isfinite(pos[sel]).all()
    assert np.max(np.abs(pos[sel] - r["s_true"](tau[sel]))) < 0.1


def test_gga_only_receiver_uses_geodesic_distance_linearly():
    r = _run(gga_only=True, gps_hz=1.0, duration_s=30.0, acc=0.0, v0=8.0, config=TimelineConfig())
    pos = np.concatenate([o.position_m for o in r["out"]])
    tau = r["tau"]
    ok = np.isfinite(pos)
    assert ok[(tau > 1.2) & (tau < 29)].all()
    # receive times carry the fixes' 60-100 ms latency: the position lags by v x latency
    lag = r["s_true"](tau[ok]) - pos[ok]
    assert np.all((lag > 8.0 * 0.055) & (lag < 8.0 * 0.25))


def test_speed_that_disagrees_with_the_distance_is_counted():
    r = _run(speed_factor=1.6, duration_s=31.0)
    assert r["tl"].status()["distance_mismatches"] == 6     # every 5 s check


def test_chainage_from_a_route_function():
    # a route running south: chainage 1000 m at the start, decreasing northwards
    def fn(lat, lon):
        return 1000.0 - math.radians(lat - LAT0) * R_M
    r = _run(chainage_fn=fn, duration_s=15.0)
    pos = np.concatenate([o.position_m for o in r["out"]])
    tau = r["tau"]
    ok = np.isfinite(pos) & (tau > 3)
    assert np.max(np.abs(pos[ok] - (1000.0 - r["s_true"](tau[ok])))) < 0.05
    def off(lat, lon):  # off route everywhere
        return math.nan
    r = _run(chainage_fn=off, duration_s=5.0)
    assert all(np.isnan(o.position_m).all() for o in r["out"])


def test_no_gps_at_all_memory_stays_bounded_and_samples_come_out_unpositioned():
    cfg = TimelineConfig(max_fix_gap_s=1.0, fix_wait_s=1.0, max_pending_s=5.0)
    tl = Timeline(cfg)
    n_out, max_pending = 0, 0
    # 2 minutes of 30 ms blocks at 2 kHz: 60 times the 2 s (gap + wait) after which a block is
    # released, so a pending list that grew with the run would be 60 times over its bound
    n_blocks = 4000
    for i in range(n_blocks):
        c0 = i * 60
        tl.push_block(SampleBlock(c0, np.zeros((60, 2), np.int16), np.ones(60, bool), 100 + c0 / 2000.0,
                                  0.01, 2000.0))
        for o in tl.pop():
            n_out += o.block.n_samples
            assert np.isnan(o.position_m).all()
        max_pending = max(max_pending, tl.status()["pending_blocks"])
    assert max_pending <= 2.0 / 0.03 + 2       # released after gap + wait, not kept
    assert n_out >= n_blocks * 60 - 3 * 2000


def test_effective_rate_below_minimum_is_flagged():
    tl = Timeline()
    out = []
    for i in range(400):
        c0 = i * 25
        # a 1 kHz ADC (not configured, so not refused): flagged
        tl.push_block(SampleBlock(c0, np.zeros((25, 1), np.int16), np.ones(25, bool), 10 + c0 / 1000.0,
                                  0.01, 1000.0))
        out += tl.pop()
    out += tl.pop(force=True)
    st = tl.status()
    assert st["below_min_rate"] and st["effective_rate_hz"] == pytest.approx(1000.0, rel=0.01)
    assert out[-1].flags == ("below-min-rate",)


def test_adc_restart_resets_the_clock():
    tl = Timeline()
    for i in range(200):
        tl.push_block(SampleBlock(10_000 + i * 50, np.zeros((50, 1), np.int16), np.ones(50, bool),
                                  1.0 + i * 0.005, 0.01, 10000.0))
    tl.pop(force=True)
    for i in range(200):
        tl.push_block(SampleBlock(i * 50, np.zeros((50, 1), np.int16), np.ones(50, bool),
                                  3.0 + i * 0.005, 0.01, 10000.0))
    out = tl.pop(force=True)
    assert tl.status()["adc_restarts"] == 1
    t = np.concatenate([o.time_s for o in out])
    assert t[0] == pytest.approx(3.0 - 49 / 10000.0, abs=1e-4)   # block 0's last sample arrived at 3.0
    assert tl.rate_hz == pytest.approx(10000.0, rel=1e-6)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_event = st.one_of(
    st.tuples(st.just("block"), st.integers(-5, 3000), st.integers(1, 400), st.floats(-1, 3)),
    st.tuples(st.just("fix"), st.floats(-1, 3), st.booleans(),
              st.one_of(st.floats(-0.01, 0.01), st.just(math.nan)),
              st.one_of(st.floats(0, 40), st.just(math.nan)), st.one_of(st.floats(-5, 5), st.just(math.nan))))


@settings(max_examples=150, deadline=None)
@given(st.lists(_event, max_size=60))
def test_random_blocks_and_fixes_never_raise_and_every_sample_comes_out_once(events):
    tl = Timeline(TimelineConfig(max_fix_gap_s=1.0, fix_wait_s=0.5, max_pending_s=2.0))
    t_rx, counter, pushed, out = 100.0, 0, 0, 0
    for ev in events:
        if ev[0] == "block":
            _, jump, n, dt = ev
            counter = max(0, counter + jump)          # gaps, and restarts (counter going back)
            t_rx += dt
            tl.push_block(SampleBlock(counter, np.zeros((n, 1), np.int16), np.ones(n, bool), t_rx,
                                      0.01, 2000.0))
            counter += n
            pushed += n
        else:
            _, dt, valid, dlat, v, dutc = ev
            t_rx += dt
            tl.push_fix(Fix(t_rx, 1.8e9 + t_rx + dutc, LAT0 + dlat, LON0, v, 0.0, valid, 1, 1.0, 8, "GP",
                            0.0))
        for o in tl.pop():
            out += o.block.n_samples
            assert o.position_m.shape == o.time_s.shape == (o.block.n_samples,)
    for o in tl.pop(force=True):
        out += o.block.n_samples
    assert out == pushed
    st_ = tl.status()
    assert st_["pending_blocks"] == 0 and st_["fixes_held"] <= Timeline._MAX_FIXES


def test_reversing_after_a_stop_makes_the_position_decrease():
    """North at 6 m/s, braking at 1 m/s^2 to a stop at 6 s, 2 s standing, south
    accelerating at 0.5 m/s^2 (course 180): s(t) is the signed closed form."""
    def truth(t):
        t = np.asarray(t, float)
        s = np.where(t < 6, 6 * t - 0.5 * t * t, 18.0)
        tr = np.clip(t - 8.0, 0, None)
        return s - 0.25 * tr * tr
    def speed(t):
        return 6 - t if t < 6 else (0.0 if t < 8 else 0.5 * (t - 8))
    tl = Timeline(TimelineConfig(gps_latency_s=0.0))
    rng = np.random.default_rng(5)
    out, fs, n_blk = [], 10000.0, 500
    fixes = []
    for k in range(0, 161):
        tf = k / 10
        course = 0.0 if tf < 7 else 180.0
        course += rng.normal(0, 2)
        lat = LAT0 + math.degrees(float(truth(tf)) / R_M)
        fixes.append(Fix(100.0 + tf + rng.exponential(0.005), 1.8e9 + tf, lat, LON0, speed(tf), course % 360,
                         True, 1, 1.0, 8, "GP", 0.0))
    fi = 0
    for c0 in range(0, int(16 * fs) - n_blk, n_blk):
        rx = 100.0 + (c0 + n_blk - 1) / fs + 0.0005
        while fi < len(fixes) and fixes[fi].receive_monotonic_s <= rx:
            tl.push_fix(fixes[fi])
            fi += 1
        tl.push_block(SampleBlock(c0, np.zeros((n_blk, 1), np.int16), np.ones(n_blk, bool), rx, 0.01, fs))
        out += tl.pop()
    out += tl.pop(force=True)
    tau = np.concatenate([o.block.counters for o in out]) / fs
    pos = np.concatenate([o.position_m for o in out])
    spd = np.concatenate([o.speed_mps for o in out])
    ok = np.isfinite(pos) & (tau > 0.5) & (tau < 15.5)
    err = pos[ok] - truth(tau[ok])
    assert np.ptp(err) < 0.05
    assert tl.status()["reversals"] == 1
    assert np.all(spd[ok] >= 0)
    late = ok & (tau > 10)
    assert np.all(np.diff(pos[late]) < 0)      # going back
