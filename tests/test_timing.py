"""Live equals offline: positions from the ADC's counter and the GPS's UTC, whatever the
host's receive timing (docs/timing.md, issue 22)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.nmea import Fix
from drivers.types import SampleBlock
from edge.timeline import LowerEnvelope, SlewedMapping, Timeline, envelope_line


def test_envelope_line_is_the_linear_programme_solved_by_scipy():
    """envelope_line against scipy's LP solver (HiGHS) on one-sided delays: the line
    below every point that is highest at the mean x, and at another x."""
    from scipy.optimize import linprog

    rng = np.random.default_rng(4)
    for trial in range(10):
        n = int(rng.integers(5, 200))
        x = np.sort(rng.uniform(0, 100, n))
        if np.any(np.diff(x) <= 0):
            continue
        r = 0.3 + 2e-4 * x + rng.exponential(0.01, n) + (rng.random(n) < 0.05) * 0.5
        m = 1e-3
        for at in (None, float(rng.uniform(x[1], x[-2]))):
            a, b = envelope_line(x, r, m, at=at)
            c = float(np.mean(x)) if at is None else at
            # maximise alpha + beta c  s.t.  alpha + beta x_i <= r_i, |beta| <= m
            res = linprog([-1.0, -c], A_ub=np.column_stack((np.ones(n), x)), b_ub=r,
                          bounds=[(None, None), (-m, m)], method="highs")
            assert res.success
            # the bisection stops at 1e-6 of max_slope: 1e-9 x a span of 100 in the value
            assert a + b * c == pytest.approx(-res.fun, abs=1e-7)
            assert np.all(r - (a + b * x) >= -1e-12)   # below every point


def test_lower_envelope_ignores_stalls_and_finds_the_rate():
    """A 10 kHz ADC 150 ppm fast, frames delayed 0.5-5 ms, a 0.5 s stall every 20 s: the
    envelope is the emission line plus the least delay, the mean would be ms off."""
    rng = np.random.default_rng(1)
    fs = 10000 * (1 + 150e-6)
    env = LowerEnvelope(1e-4, 120.0, 0.25, 1e-3)
    rx_all = []
    for c in range(0, int(fs * 100), 300):
        t = 7.0 + c / fs
        d = 0.0005 + rng.exponential(0.001)
        if (t % 20.0) < 0.5:
            d += 0.5 - (t % 20.0)              # held until the stall ends
        env.add(c, t + d)
        rx_all.append(t + d - (7.0 + c / fs))
    assert (1.0 / env.slope / 10000.0 - 1) * 1e6 == pytest.approx(150.0, abs=1.0)
    c_now = int(fs * 99)
    err = float(env.at(c_now)) - (7.0 + c_now / fs)
    assert 0.0004 < err < 0.0007                     # the least delay, 0.5 ms
    assert np.mean(rx_all) > 0.002                   # where a fit through the mean would sit


def test_slewed_mapping_never_steps_and_converges():
    """The estimate moves by 5 ms at once: the mapping continues without a step, slews at
    most max_slew (1000 ppm) until it is within slew_time_s x max_slew = 1 ms, about 4 s,
    then takes the rest out with the 1 s time constant."""
    fs = 10000.0
    m = SlewedMapping(slew_time_s=1.0, max_slew=1e-3, step_s=0.1)

    def est(offset: float) -> tuple[float, float, float]:
        return 0.0, 1000.0 + offset, 1.0 / fs      # (c_ref, u_ref, slope)

    n, u_all, c_all = 500, [], []
    for k in range(200):                         # 10 s of 50 ms blocks
        c = np.arange(k * n, (k + 1) * n)
        off = 0.0 if k < 20 else 0.005
        u_all.append(m.commit(c, est(off)))
        c_all.append(c)
    u, c = np.concatenate(u_all), np.concatenate(c_all)
    rate = np.diff(u) * fs                       # dimensionless: 1 = the estimate's own rate
    assert np.max(np.abs(rate - 1)) <= 1e-3 + 1e-8   # (float rounding of 1000 s)
    target = 1000.0 + np.where(c >= 20 * n, 0.005, 0.0) + c / fs
    err = np.abs(u - target)
    assert err[c == int(5 * fs)] == pytest.approx(0.001, abs=0.0002)
    assert np.max(err[c > 8 * fs]) < 1e-4 and err[-1] < 1e-5
    assert m.steps == 0
    m.commit(np.arange(200 * n, 201 * n), est(1.0))            # a 1 s jump: stepped, counted
    assert m.steps == 1


LAT0, LON0 = 52.2, 0.12
R_M = 6371008.8


def _fix(rx, utc, tod, s, v=10.0):
    return Fix(receive_monotonic_s=rx, utc_s=utc, lat_deg=LAT0 + math.degrees(s / R_M), lon_deg=LON0,
               speed_mps=v, course_deg=0.0, valid=True, quality=1, hdop=1.0, sats=9, talker="GN",
               time_of_day_s=tod)


def test_gga_only_receiver_is_placed_by_its_time_of_day_and_a_new_date_is_a_time_step():
    """Fixes without a date use their time of day (not their receive time: the 200 ms late
    sentence does not move its fix); when the date appears the time base changes: counted,
    the fixes start again, the distance carries on."""
    tl = Timeline()
    fs, out = 10000.0, []
    for k in range(100):                                      # 10 s at 10 m/s, 10 Hz
        t = k / 10
        late = 0.2 if k == 40 else 0.0
        date = k >= 60
        tl.push_fix(_fix(100.0 + t + 0.01 + late, 1.8e9 + t if date else math.nan, 3600.0 + t, 10.0 * t))
        c0 = int(t * fs)
        tl.push_block(SampleBlock(c0, np.zeros((1000, 1), np.int16), np.ones(1000, bool),
                                  100.0 + (c0 + 999) / fs + 0.001, 0.01, fs))
        out += tl.pop()
    out += tl.pop(force=True)
    st = tl.status()
    assert st["gps_time_steps"] == 1 and st["gps_time_base"] == "utc"
    c = np.concatenate([o.block.counters for o in out])
    pos = np.concatenate([o.position_m for o in out])
    sel = (c > 1.0 * fs) & (c < 5.5 * fs)                    # time of day, the late one inside
    err = pos[sel] - 10.0 * c[sel] / fs
    # 10 ms constant GPS latency less 1 ms of the ADC's: 9 cm behind, within 1 cm everywhere
    assert np.all(np.abs(err + 0.09) < 0.01)
    after = (c > 6.5 * fs) & (c < 9.5 * fs)
    assert np.all(np.abs(pos[after] - 10.0 * c[after] / fs + 0.09) < 0.05)   # carried on


ROUGH_M = 72.5     # the paper's roughness, lengthened: three sections lie wholly on it


@pytest.fixture(scope="module")
def paper_run():
    from hil.harness import load_run_scenario
    from sim.run import simulate_scenario

    return simulate_scenario(load_run_scenario("paper", ROUGH_M))


def test_receive_jitter_does_not_move_the_bands(paper_run):
    """The paper's run (10 m/s, a 0.1 m corrugation) through the pipeline twice: with the
    simulator's receive times, and with realistic receive jitter — blocks delayed by ms,
    often tens of ms, in bursts of 20-60 ms, a host stall of 0.5 s holding back both
    streams, one GPS sentence 200 ms late and others up to 30 ms — the same bands, within 0.1 dB (issue 22),
    in every section lying wholly on the rough rail (the sections over the lead-in's end
    hold the start of the roughness, where a millimetre of shift moves its edge in or out
    of a segment: not a measure of jitter). Before this timeline (the ADC clock refitted
    block by block by least squares, fixes placed through the least-delayed UTC offset so
    far) the same jitter moved the bands next to the corrugation."""
    from hil.offline import offline_records

    rng = np.random.default_rng(22)
    stall = (8.2, 8.7)                      # run time of the host stall, s

    def held(t, d):
        # a stalled host reads nothing until the stall ends
        t_rx = t + d
        inside = (t_rx >= stall[0]) & (t_rx < stall[1])
        return np.where(inside, stall[1] - t + rng.uniform(0, 0.002, t.size), d)

    # the delays as the HIL's daemon saw them (docs/timing.md): blocks 0.3 ms + 3 ms
    # (exponential), one in five 10-50 ms late, and every 1.3 s a 150 ms burst 20-60 ms late
    def adc_delay(t):
        d = 0.0003 + rng.exponential(0.003, t.size)
        d += (rng.random(t.size) < 0.2) * rng.uniform(0.01, 0.05, t.size)
        d += ((t % 1.3) < 0.15) * rng.uniform(0.02, 0.06, t.size)
        return held(t, d)

    # sentences 1 ms (exponential), one in six 5-30 ms late, one 200 ms late (those after wait)
    def gps_delay(t):
        d = rng.exponential(0.001, t.size) + (rng.random(t.size) < 0.16) * rng.uniform(0.005, 0.03, t.size)
        d[np.searchsorted(t, 10.0)] += 0.2
        return held(t, d)

    sc = paper_run.scenario
    rough = (sc.simulation.lead_in_s * sc.speed.speed_mps, sc.simulation.lead_in_s * sc.speed.speed_mps + ROUGH_M)
    ideal = offline_records(paper_run)
    jittered = offline_records(paper_run, adc_delay_s=adc_delay, gps_delay_s=gps_delay)
    assert [(r["section"], r["segments_used"]) for r in ideal] == \
        [(r["section"], r["segments_used"]) for r in jittered]
    compared, worst = 0, 0.0
    for a, b in zip(ideal, jittered):
        if not (rough[0] <= a["chainage_start_m"] and a["chainage_end_m"] <= rough[1]):
            continue
        for la, lb in zip(a["levels_db"], b["levels_db"]):
            assert (la is None) == (lb is None), a["section"]
            if la is not None:
                worst = max(worst, abs(la - lb))
                compared += 1
    print(f"worst band difference {worst:.3f} dB over {compared} bands")
    assert compared >= 3 * 18               # three sections, every band
    assert worst <= 0.1, f"bands moved by up to {worst:.3f} dB"
