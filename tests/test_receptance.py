"""Receptances against closed forms and limit cases (method.md section 1)."""

import numpy as np
import pytest

from edge.params import ParameterError, VehicleTrack
from edge.receptance import rail_receptance, transfer, transfer_magnitude_sq, wheel_receptance


def test_static_rail_receptance_closed_form():
    p = VehicleTrack()
    beta = (p.foundation_stiffness_n_per_m2 / (4 * p.bending_stiffness_nm2)) ** 0.25
    expected = 1 / (8 * p.bending_stiffness_nm2 * beta**3)
    got = rail_receptance(np.array([0.0]), p)[0]
    assert got.real == pytest.approx(expected, rel=1e-12)
    assert abs(got.imag) < 1e-12 * expected
    assert expected == pytest.approx(7.02e-9, rel=1e-3)


def test_undamped_root_choice_matches_lightly_damped_limit():
    # numpy's principal root is the wrong branch at c' = 0; the explicit choice must
    # be the limit of c' -> 0+ both below and above cut-on (~206 Hz for Table 2).
    f = np.array([5.0, 100.0, 150.0, 300.0, 1000.0])
    w = 2 * np.pi * f
    undamped = rail_receptance(w, VehicleTrack(foundation_damping_ns_per_m2=0.0))
    light = rail_receptance(w, VehicleTrack(foundation_damping_ns_per_m2=1e-2))
    np.testing.assert_allclose(undamped, light, rtol=1e-6, atol=1e-18)


def test_high_frequency_limit_is_free_beam():
    # far above cut-on the foundation is negligible: H_r -> -(1+i)/(4 EI k^3), k^4 = m w^2/EI
    p = VehicleTrack()
    w = 2 * np.pi * 1e5
    k = (p.rail_mass_kg_per_m * w**2 / p.bending_stiffness_nm2) ** 0.25
    free = -(1 + 1j) / (4 * p.bending_stiffness_nm2 * k**3)
    np.testing.assert_allclose(rail_receptance(np.array([w]), p)[0], free, rtol=5e-3)


def test_wheel_is_a_mass():
    p = VehicleTrack()
    w = np.array([10.0, 100.0])
    np.testing.assert_allclose(wheel_receptance(w, p), -1 / (p.wheel_mass_kg * w**2))


def test_transfer_peak_at_44_hz():
    f = np.linspace(5, 300, 59001)
    h2 = transfer_magnitude_sq(f)
    assert 43.0 <= f[np.argmax(h2)] <= 45.0


def test_transfer_limits():
    p = VehicleTrack()
    # low frequency: wheel and rail move together on the static track stiffness,
    # H ~ -w^2 (H_r(0) + 1/k_H) ... to first order |H| = w^2 for a roughness the wheel follows
    w = np.array([2 * np.pi * 0.01])
    assert abs(transfer(w, p)[0]) == pytest.approx(w[0] ** 2, rel=1e-3)
    assert transfer(np.array([0.0]), p)[0] == 0
    # high frequency: the contact spring dominates, |H| -> k_H / m_w
    w = np.array([2 * np.pi * 1e6])
    assert abs(transfer(w, p)[0]) == pytest.approx(p.contact_stiffness_n_per_m / p.wheel_mass_kg, rel=1e-2)


def test_damping_ratio_is_half():
    assert VehicleTrack().damping_ratio == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize("name,value", [("wheel_mass_kg", -1.0), ("bending_stiffness_nm2", 0.0),
                                        ("foundation_damping_ns_per_m2", -5.0), ("rail_mass_kg_per_m", float("nan"))])
def test_bad_parameters_named(name, value):
    with pytest.raises(ParameterError, match=name):
        VehicleTrack(**{name: value})


def test_unknown_key_named():
    with pytest.raises(ParameterError, match="vehicle_track.wheel_mass"):
        VehicleTrack.from_mapping({"wheel_mass": 3.0})
