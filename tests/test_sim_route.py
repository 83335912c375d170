"""sim.route_model: track stretches along the route, several wheels, the fast pass.

Oracles: the receptance formulas of edge.receptance (the infinite beam's point and
cross-receptance, closed form), and the finite-element stepper integrated in time
(an independent discretisation of the same physics) for the fast path.
"""

import numpy as np
import pytest
import scipy.signal as sg

from edge.core import bands
from edge.core.params import ParameterError, VehicleTrack
from edge.core.receptance import coupled_transfer, transfer_magnitude_sq
from sim import route_model as rm
from sim.model import ModelOptions
from sim.roughness import RoughnessSpec, generate_profile

FS = 10000.0
B = rm.BUILTIN_TRACKS


@pytest.mark.parametrize("kind", ["street", "ballast", "slab"])
def test_finite_element_bogie_matches_the_closed_form_coupling(kind):
    # the simulator's moving mesh with two wheels 1.8 m apart, in the frequency domain (v = 0,
    # no time stepping) against m_w T_0j of the infinite beam's cross-receptance
    p = rm.Stretch(kind, 0, 1, **B[kind]).params(VehicleTrack())
    mesh = rm._build_moving_mesh(p, ModelOptions(), (0.0, -1.8))
    f = np.array([10.0, 25.0, 44.0, 80.0, 160.0, 315.0, 630.0, 1000.0])
    w = 2 * np.pi * f
    fe = rm.discrete_transfer(mesh, p, 0.0, w, None)
    cf = coupled_transfer(w, (0.0, -1.8), p)[:, 0, :] * p.wheel_mass_kg
    db = 20 * np.log10(np.abs(fe[:, 0] / cf[:, 0]))
    assert np.max(np.abs(db)) < 0.01, dict(zip(f, db.round(4)))
    # the coupling term itself (the other wheel's roughness into the measured wheel) within 1 %
    rel = np.abs(fe[:, 1] - cf[:, 1]) / np.abs(cf[:, 1])
    assert np.max(rel) < 0.01, dict(zip(f, rel.round(4)))
    # and it is not negligible: at the P2 resonance the other wheel adds more than 1 % (-40 dB)
    assert np.max(np.abs(cf[:, 1] / cf[:, 0])) > 0.01


def test_stepper_and_convolution_agree_on_uniform_track():
    # time-domain finite elements (moving frame, v = 12 m/s) vs the closed-form impulse responses
    p = rm.Stretch("slab", 0, 1, **B["slab"]).params(VehicleTrack())
    layout = rm.TrackLayout.uniform(p)
    model = rm.PassModel(layout, p, ModelOptions(), (0.0, -1.8), sample_rate_hz=FS)
    h = model.impulse(0)
    n = 6000
    for j, tol in ((0, 2e-3), (1, 5e-2)):
        # the cross term (itself -20..-40 dB of the direct one) carries the finite elements' dispersion
        # over 1.8 m up to the 4.2 kHz filter edge
        st = rm.RouteStepper(model.mesh(1), layout, p, ModelOptions(), model.dt, 1, 0.0)
        st.start_static(0.0, 12.0, 0.0)
        d = np.zeros((n, 2))
        d[0, j] = 1.0
        f = st.run(12.0 * model.dt * np.arange(n), np.full(n, 12.0), np.zeros(n), d)
        fl, rl = sg.lfilter(model.fir, 1, f), sg.lfilter(model.fir, 1, h[j, :n])
        assert np.sqrt(np.mean((fl - rl) ** 2) / np.mean(rl**2)) < tol, j


def test_foundation_blends_over_the_transition_and_bad_layouts_are_refused():
    lay = rm.TrackLayout((rm.Stretch("a", 0, 10, 40e6, 1e5), rm.Stretch("b", 10, 20, 300e6, 5e4)), 2.0)
    k, c = lay.foundation(np.array([0.0, 8.99, 9.0, 10.0, 11.0, 15.0, 25.0]))
    np.testing.assert_allclose(k, [40e6, 40e6, 40e6, 170e6, 300e6, 300e6, 300e6])
    np.testing.assert_allclose(c, [1e5, 1e5, 1e5, 7.5e4, 5e4, 5e4, 5e4])
    assert lay.uniform_index(np.array([0.0, 8.0, 12.0]), np.array([8.5, 12.0, 19.0])).tolist() == [0, -1, 1]
    with pytest.raises(ParameterError, match=r"stretches\[1\].start_m"):
        rm.TrackLayout((rm.Stretch("a", 0, 10, 40e6, 1e5), rm.Stretch("b", 11, 20, 300e6, 5e4)))
    with pytest.raises(ParameterError, match="transition_m"):
        rm.TrackLayout((rm.Stretch("a", 0, 10, 40e6, 1e5), rm.Stretch("b", 10, 11, 300e6, 5e4)), 2.0)


@pytest.fixture(scope="module")
def three_stretch_pass():
    """One pass at 16 m/s over street 0-60 m, ballast 60-120 m, slab 120-180 m (one wheel)."""
    layout = rm.TrackLayout((rm.Stretch("street", 0, 60, **B["street"]), rm.Stretch("ballast", 60, 120, **B["ballast"]),
                             rm.Stretch("slab", 120, 180, **B["slab"])), 2.0)
    prof = generate_profile(RoughnessSpec(length_m=180.0), seed=5)
    model = rm.PassModel(layout, VehicleTrack(), ModelOptions(), (0.0,), sample_rate_hz=FS)
    v = 16.0
    t = np.arange(0.0, 179.0 / v, model.dt)
    s = v * t
    pi = rm.PassInput(s, np.full(len(t), v), np.zeros(len(t)), prof.at(s)[:, None], 1)
    n_out = (len(t) - 1) // model.ratio + 1
    acc = model.accel(pi, n_out)
    return layout, model, s[::model.ratio][:n_out], acc, prof.at(s[::model.ratio][:n_out]), v


def test_each_stretch_follows_its_own_receptance_within_half_db(three_stretch_pass):
    layout, model, s, acc, rough, v = three_stretch_pass
    assert model.stats.stepped_samples > 0 and model.stats.convolved_samples > 0
    half = 0.5 * layout.transition_m
    reach = 10.0 + half  # the mesh's half-span plus half the transition
    settle_m = v * max(model.settle_samples(i) for i in range(3)) * model.dt
    for i, st in enumerate(layout.stretches):
        lo = st.start_m + (reach + settle_m if i else 1.0)
        hi = st.end_m - (reach if i < 2 else 1.0)
        sel = (s >= lo) & (s <= hi)
        f, paa = sg.welch(acc[sel], fs=FS, nperseg=8192)
        _, pdd = sg.welch(rough[sel], fs=FS, nperseg=8192)
        pred = pdd * transfer_magnitude_sq(f, st.params(VehicleTrack()))  # the formula, not the simulator
        centres = 10.0 ** (np.arange(10, 31) / 10.0)
        b_lo, b_hi = bands.band_edges(centres)
        centres = centres[(b_lo >= v / 1.0) & (b_hi <= v / 0.02)]
        err = 10 * np.log10(bands.band_mean_squares(paa, f[1], centres) / bands.band_mean_squares(pred, f[1], centres))
        assert len(centres) >= 14
        assert np.max(np.abs(err)) < 0.5, (st.name, dict(zip(centres.round(), err.round(2))))


def test_a_transition_excites_the_wheel_through_the_static_load(three_stretch_pass):
    # smooth rail over street -> ballast: only the change of static deflection under the 50 kN load
    layout, model, s, acc, rough, v = three_stretch_pass
    t = np.arange(0.0, 20.0 / v, model.dt)
    x = 46.0 + v * t
    quiet = rm.PassInput(x, np.full(len(t), v), np.zeros(len(t)), np.zeros((len(t), 1)), 1)
    a = model.accel(quiet, (len(t) - 1) // model.ratio + 1)
    xs = x[::model.ratio][:len(a)]
    near = np.abs(xs - 60.0) < 3.0
    far = xs < 47.0
    assert np.max(np.abs(a[near])) > 1e-3  # a physical bump (m/s^2)
    assert np.max(np.abs(a[far])) < 1e-9  # and nothing on uniform track
