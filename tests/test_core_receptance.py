"""Receptances against closed forms and limit cases (docs/derivation.md; Carrigan, Fidler & Talbot 2019)."""

import numpy as np
import pytest

from edge.core.params import ParameterError, VehicleTrack
from edge.core.receptance import rail_receptance, transfer, transfer_magnitude_sq, wheel_receptance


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


# --- cross-receptance at a distance and several wheels on one rail (docs/simulator.md section 6)

from edge.core.receptance import _beam_wavenumber, coupled_transfer, rail_cross_receptance  # noqa: E402

_TRACKS = {
    "ballast": VehicleTrack(),
    "street": VehicleTrack(foundation_stiffness_n_per_m2=40e6, foundation_damping_ns_per_m2=250e3),
    "slab": VehicleTrack(foundation_stiffness_n_per_m2=300e6),
}


def _green_by_integration(omega, x, p):
    """(1/pi) int_0^inf cos(xi x) / (EI (xi^4 - k^4)) d xi by adaptive quadrature (no closed form)."""
    from scipy.integrate import quad

    k = _beam_wavenumber(omega, p)
    k4 = (p.rail_mass_kg_per_m * omega**2 - p.foundation_stiffness_n_per_m2
          - 1j * omega * p.foundation_damping_ns_per_m2) / p.bending_stiffness_nm2
    top = 20 * abs(k) + 20
    pts = sorted({abs(k.real), abs(k.imag)})
    val = 0j
    for part, unit in ((np.real, 1.0), (np.imag, 1j)):
        g = lambda xi: part(1.0 / (p.bending_stiffness_nm2 * (xi**4 - k4)))  # noqa: E731
        a = quad(lambda xi: g(xi) * np.cos(xi * x), 0, top, points=pts, limit=2000, epsabs=0, epsrel=1e-10)[0]
        if x > 0:
            b = quad(g, top, np.inf, weight="cos", wvar=x, limit=200)[0]
        else:
            b = quad(g, top, np.inf, limit=200)[0]
        val += unit * (a + b)
    return val / np.pi


@pytest.mark.parametrize("track", sorted(_TRACKS))
def test_cross_receptance_against_numerical_green_function(track):
    p = _TRACKS[track]
    for f in (10.0, 44.0, 200.0, 500.0, 1000.0):
        w = 2 * np.pi * f
        for x in (0.0, 0.5, 1.8, 3.0):
            expected = _green_by_integration(w, x, p)
            got = rail_cross_receptance(w, x, p)
            # relative to the value, or to the point receptance where the wave has decayed
            # to a few per cent (the quadrature's absolute error)
            scale = max(abs(expected), 0.05 * abs(rail_receptance(np.array([w]), p)[0]))
            assert abs(got - expected) <= 1e-5 * scale, (track, f, x, got, expected)


def test_cross_receptance_limits():
    p = VehicleTrack()
    w = 2 * np.pi * np.array([5.0, 44.0, 300.0])
    # x = 0 is the point receptance
    np.testing.assert_allclose(rail_cross_receptance(w, 0.0, p), rail_receptance(w, p), rtol=1e-13)
    # even in x
    np.testing.assert_allclose(rail_cross_receptance(w, -1.8, p), rail_cross_receptance(w, 1.8, p), rtol=1e-13)
    # static: the Winkler beam's deflection line e^{-bx}(cos bx + sin bx) / (8 EI b^3)
    beta = (p.foundation_stiffness_n_per_m2 / (4 * p.bending_stiffness_nm2)) ** 0.25
    x = np.array([0.3, 1.0, 1.8, 4.0])
    static = np.exp(-beta * x) * (np.cos(beta * x) + np.sin(beta * x)) / (8 * p.bending_stiffness_nm2 * beta**3)
    np.testing.assert_allclose(rail_cross_receptance(1e-6, x, p).real, static, rtol=1e-6, atol=1e-15)


def test_coupled_transfer_reduces_to_single_wheel():
    p = VehicleTrack()
    w = 2 * np.pi * np.array([10.0, 44.0, 250.0, 1000.0])
    np.testing.assert_allclose(coupled_transfer(w, [0.0], p)[:, 0, 0], transfer(w, p), rtol=1e-12)
    # two wheels 200 m apart do not see each other
    far = coupled_transfer(w, [0.0, -200.0], p)
    np.testing.assert_allclose(far[:, 0, 0], transfer(w, p), rtol=1e-9)
    assert np.all(np.abs(far[:, 0, 1]) < 1e-9 * np.abs(far[:, 0, 0]))
    # reciprocity: a stationary symmetric system has T_12 = T_21
    t = coupled_transfer(w, [0.0, -1.8], p)
    np.testing.assert_allclose(t[:, 0, 1], t[:, 1, 0], rtol=1e-12)


def test_coupled_transfer_solves_the_two_wheel_equations():
    # independent of the matrix inverse: insert the forces back into the contact equations
    p = VehicleTrack()
    w = 2 * np.pi * 80.0
    t = coupled_transfer(w, [0.0, -1.8], p)
    delta = np.array([1.0, 0.0])
    forces = t @ delta * p.wheel_mass_kg  # F = m_w a
    hw = wheel_receptance(np.array([w]), p)[0]
    h0 = rail_receptance(np.array([w]), p)[0]
    h12 = rail_cross_receptance(w, 1.8, p)
    for i in range(2):
        other = forces[1 - i]
        lhs = (hw + 1.0 / p.contact_stiffness_n_per_m + h0) * forces[i] + h12 * other
        assert abs(lhs - delta[i]) < 1e-10
