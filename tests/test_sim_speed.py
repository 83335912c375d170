"""sim.speed: closed forms of the kinematics and refusal of impossible profiles."""

import math

import numpy as np
import pytest

from sim.speed import ConstantAcceleration, ConstantSpeed, SpeedTable


def test_constant_speed_state_and_inverse():
    p = ConstantSpeed(10.0)
    s, v, a = p.state(np.array([0.0, 0.5, 3.05]))
    assert np.allclose(s, [0.0, 5.0, 30.5]) and np.all(v == 10.0) and np.all(a == 0.0)
    assert np.allclose(p.time_to_distance([0.0, 30.5]), [0.0, 3.05])


def test_paper_acceleration_from_standstill_table1():
    # Carrigan, Fidler & Talbot 2019, Table 1: a 4 m segment entered at v1 under 1.6 m/s^2 is left at sqrt(v1^2 + 2 a l).
    p = ConstantAcceleration(0.0, 1.6)
    for v1, v2 in ((1.0, 3.71), (3.8, 5.22), (5.5, 6.56)):
        s1 = v1 * v1 / (2 * 1.6)
        t2 = p.time_to_distance(s1 + 4.0)
        assert p.state(t2)[1] == pytest.approx(v2, abs=0.005)
    # 0 -> 3.58 m/s over the first 4 m
    assert p.state(p.time_to_distance(4.0))[1] == pytest.approx(3.58, abs=0.005)
    t = np.linspace(0, 6, 13)
    s, v, a = p.state(t)
    assert np.allclose(p.time_to_distance(s), t)
    assert np.allclose(v, 1.6 * t) and np.all(a == 1.6)


def test_braking_stops_and_refuses_distance_beyond_stop():
    p = ConstantAcceleration(10.0, -1.0)
    s, v, a = p.state(np.array([5.0, 10.0, 20.0]))
    assert np.allclose(s, [37.5, 50.0, 50.0]) and np.allclose(v, [5.0, 0.0, 0.0]) and np.allclose(a, [-1, 0, 0])
    with pytest.raises(ValueError, match="stopping distance"):
        p.time_to_distance(60.0)


def test_time_table_integrates_speed_exactly():
    p = SpeedTable(((0.0, 0.0), (5.0, 8.0), (10.0, 8.0)), against="time")
    # s(5) = 0.5 * 8 * 5 = 20 m, then 8 m/s
    assert p.state(5.0)[0] == pytest.approx(20.0)
    assert p.state(12.0)[0] == pytest.approx(20.0 + 7 * 8.0)
    assert p.time_to_distance(60.0) == pytest.approx(10.0)
    assert p.state(2.0)[2] == pytest.approx(1.6)


def test_distance_table_closed_form():
    # v linear in s: ds/dt = v0 + g s  =>  t = ln(v/v0) / g
    p = SpeedTable(((0.0, 2.0), (10.0, 8.0)), against="distance")
    g = 6.0 / 10.0
    assert p.time_to_distance(10.0) == pytest.approx(math.log(4.0) / g)
    t = np.linspace(0, 3, 7)
    s, v, a = p.state(t)
    assert np.allclose(p.time_to_distance(s), t)
    s_in = s < 10
    assert np.allclose(v[s_in], 2.0 + g * s[s_in])
    assert np.allclose(a[s_in], g * v[s_in])


@pytest.mark.parametrize("make, word", [
    (lambda: ConstantSpeed(0.0), "speed_mps"),
    (lambda: ConstantSpeed(-3.0), "speed_mps"),
    (lambda: ConstantSpeed(float("nan")), "speed_mps"),
    (lambda: ConstantAcceleration(0.0, 0.0), "accel_mps2"),
    (lambda: ConstantAcceleration(-1.0, 1.0), "v0_mps"),
    (lambda: SpeedTable(((0, 0), (5, 0)), "time"), "never moves"),
    (lambda: SpeedTable(((0, 1), (5, -1)), "time"), "speed_mps"),
    (lambda: SpeedTable(((0, 0), (5, 3)), "distance"), "speed_mps"),
    (lambda: SpeedTable(((0, 1), (0, 3)), "time"), "increasing"),
    (lambda: SpeedTable(((1, 1), (2, 3)), "time"), "first"),
    (lambda: SpeedTable(((0, 1),), "sideways"), "against"),
])
def test_impossible_profiles_refused_naming_the_parameter(make, word):
    with pytest.raises(ValueError, match=word):
        make()


def test_time_table_ending_at_standstill_refuses_unreached_distance():
    p = SpeedTable(((0.0, 4.0), (2.0, 0.0)), against="time")
    with pytest.raises(ValueError, match="never reached"):
        p.time_to_distance(5.0)
