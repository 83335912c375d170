"""sim.model: the moving-element simulator against independent checks.

Oracles: the receptance transfer H(omega) of edge.receptance (infinite
Euler-Bernoulli beam on a Winkler foundation, closed form; not used by the
simulator), the paper's numbers (44 Hz resonance, corrugation peak at v / 0.1 m),
and self-convergence under mesh and time-step refinement. Runs are kept short
(a few metres or the paper's 30.5 m at f_s = 10 kHz) so the file takes well under
a minute.
"""

import math

import numpy as np
import pytest
import scipy.signal as sg

from edge.core import bands
from edge.core.params import ParameterError, VehicleTrack
from edge.core.receptance import transfer, transfer_magnitude_sq
from sim.model import ModelOptions, simulate
from sim.roughness import RoughnessSpec, generate_profile
from sim.speed import ConstantAcceleration, ConstantSpeed

FS = 10000.0


def sine_profile(wavelength_m, amplitude_m=1e-6, length_m=6.0):
    """A pure sine (the random part pushed 300 dB down), tapered over 0.5 m."""
    spec = RoughnessSpec(length_m=length_m, offset_db=-300.0, corrugations=((wavelength_m, amplitude_m, 0.0),))
    return generate_profile(spec, seed=0)


@pytest.fixture(scope="module")
def paper_profile():
    return generate_profile(RoughnessSpec(), seed=11)


def third_octave_errors(res, v, nperseg=8192):
    """Simulated minus predicted (|H|^2 S_dd) band levels, 10 Hz-1 kHz, bands inside v/lambda range."""
    f, paa = sg.welch(res.accel_mps2, fs=res.sample_rate_hz, nperseg=nperseg)
    _, pdd = sg.welch(res.roughness_m, fs=res.sample_rate_hz, nperseg=nperseg)
    pred = pdd * transfer_magnitude_sq(f)
    centres = 10.0 ** (np.arange(10, 31) / 10.0)  # 10 Hz .. 1 kHz, base-10
    lo, hi = bands.band_edges(centres)
    centres = centres[(lo >= v / 1.0 * 0.999) & (hi <= v / 0.02 * 1.001)]
    sim = bands.band_mean_squares(paa, f[1], centres)
    ref = bands.band_mean_squares(pred, f[1], centres)
    return centres, 10 * np.log10(sim / ref), f, paa, pdd


@pytest.mark.parametrize("wavelength_m", [0.5, 0.2, 0.1, 0.05, 0.02])
def test_steady_sine_amplitude_matches_receptance(wavelength_m):
    v = 10.0
    res = simulate(sine_profile(wavelength_m), ConstantSpeed(v), sample_rate_hz=FS)
    a = res.accel_mps2[len(res.accel_mps2) // 2: -int(0.1 * FS)]
    amp = math.sqrt(2 * np.mean(a * a))
    expect = abs(transfer(2 * math.pi * v / wavelength_m)) * 1e-6
    assert 20 * math.log10(amp / expect) == pytest.approx(0.0, abs=0.1)


@pytest.mark.parametrize("v", [5.0, 10.0, 20.0])
def test_third_octave_spectrum_matches_frequency_domain_within_half_db(paper_profile, v):
    res = simulate(paper_profile, ConstantSpeed(v), sample_rate_hz=FS)
    centres, err, f, paa, pdd = third_octave_errors(res, v)
    assert len(centres) >= 13
    assert np.max(np.abs(err)) < 0.5, dict(zip(np.round(centres), np.round(err, 2)))
    # the corrugation peak at v / 0.1 m (50, 100, 200 Hz) is the largest line above 30 Hz
    above = f > 30
    assert f[above][np.argmax(paa[above])] == pytest.approx(v / 0.1, abs=2 * f[1])
    # the vehicle-track resonance, estimated from the simulation alone: |a|^2/|delta|^2 peaks at 44 Hz
    band = (f > 20) & (f < 100)
    assert f[band][np.argmax((paa / pdd)[band])] == pytest.approx(44.0, abs=2.0)


def test_halving_element_and_time_step_moves_levels_under_0p1_db(paper_profile):
    v = 10.0
    coarse = simulate(paper_profile, ConstantSpeed(v), sample_rate_hz=FS, end_m=20.0)
    fine = simulate(paper_profile, ConstantSpeed(v), sample_rate_hz=FS, end_m=20.0,
                    options=ModelOptions(element_length_m=0.0625, min_internal_rate_hz=40000.0))
    assert fine.internal_rate_hz == 2 * coarse.internal_rate_hz
    c1, e1, *_ = third_octave_errors(coarse, v)
    c2, e2, *_ = third_octave_errors(fine, v)
    assert np.array_equal(c1, c2)
    assert np.max(np.abs(e1 - e2)) < 0.1


def test_step_and_convolution_paths_agree():
    # 1.2 s: longer than the impulse response (cut where its tail energy < 1e-9 of the total)
    prof = generate_profile(RoughnessSpec(length_m=12.0), seed=3)
    a = simulate(prof, ConstantSpeed(10.0), sample_rate_hz=FS, options=ModelOptions(method="step"))
    b = simulate(prof, ConstantSpeed(10.0), sample_rate_hz=FS, options=ModelOptions(method="convolve"))
    assert a.method == "step" and b.method == "convolve"
    rel = np.sqrt(np.mean((a.accel_mps2 - b.accel_mps2) ** 2) / np.mean(a.accel_mps2 ** 2))
    assert rel < 1e-4


def test_hertz_contact_small_roughness_is_linear_and_large_loses_contact():
    prof = sine_profile(0.1, amplitude_m=1e-6, length_m=3.0)
    lin = simulate(prof, ConstantSpeed(10.0), sample_rate_hz=FS, options=ModelOptions(method="step"))
    her = simulate(prof, ConstantSpeed(10.0), sample_rate_hz=FS, options=ModelOptions(contact="hertz"))
    assert her.method == "step" and her.loss_of_contact == 0
    rel = np.sqrt(np.mean((lin.accel_mps2 - her.accel_mps2) ** 2) / np.mean(lin.accel_mps2 ** 2))
    assert rel < 0.02  # second-order Hertz terms at ~1 um against a 50 kN static compression
    big = sine_profile(0.05, amplitude_m=200e-6, length_m=3.0)
    opt = ModelOptions(contact="hertz", static_load_n=20e3)
    res = simulate(big, ConstantSpeed(10.0), sample_rate_hz=FS, options=opt)
    assert res.loss_of_contact > 0
    # with no contact the dynamic force is exactly minus the static load, never below
    assert res.contact_force_n.min() >= -20e3 - 1e-6
    assert np.isclose(res.contact_force_n.min(), -20e3)
    assert np.all(np.isfinite(res.accel_mps2))


def test_accelerating_run_follows_the_instantaneous_receptance():
    # 0.05 m sine, 5 -> ~7.9 m/s at 1.6 m/s^2: the excitation sweeps 100 -> 158 Hz slowly, so the
    # amplitude tracks |H(2 pi v(t) / lambda)| (quasi-stationary) away from the tapers.
    lam = 0.05
    prof = sine_profile(lam, length_m=12.0)
    speed = ConstantAcceleration(5.0, 1.6)
    res = simulate(prof, speed, sample_rate_hz=FS, end_m=11.0)
    assert res.method == "step" and res.factorisations > 10
    env = np.abs(sg.hilbert(res.accel_mps2))
    expect = np.abs(transfer(2 * np.pi * res.speed_mps / lam)) * 1e-6
    mid = (res.position_m > 2.0) & (res.position_m < 10.0)
    err = 20 * np.log10(env[mid] / expect[mid])
    assert np.max(np.abs(err)) < 0.2
    # the refactorisation tolerance (v drifting up to 0.05 m/s from the factorised S) costs nothing visible
    tight = simulate(prof, speed, sample_rate_hz=FS, end_m=11.0, options=ModelOptions(speed_tolerance_mps=0.005))
    assert tight.factorisations > 5 * res.factorisations
    diff = np.sqrt(np.mean((tight.accel_mps2 - res.accel_mps2) ** 2) / np.mean(res.accel_mps2 ** 2))
    assert diff < 1e-5


def test_output_is_anti_aliased_at_a_low_rate():
    # 667 Hz excitation (20 m/s over 30 mm) recorded at 1 kHz must not alias to 333 Hz;
    # 300 Hz at 1 kHz passes unchanged.
    hi = simulate(sine_profile(0.03, length_m=4.0), ConstantSpeed(20.0), sample_rate_hz=1000.0)
    ref = simulate(sine_profile(0.03, length_m=4.0), ConstantSpeed(20.0), sample_rate_hz=FS)
    assert np.sqrt(np.mean(hi.accel_mps2 ** 2)) < 1e-3 * np.sqrt(np.mean(ref.accel_mps2 ** 2))
    lo = simulate(sine_profile(20.0 / 300.0, length_m=12.0), ConstantSpeed(20.0), sample_rate_hz=1000.0)
    lo_ref = simulate(sine_profile(20.0 / 300.0, length_m=12.0), ConstantSpeed(20.0), sample_rate_hz=FS)
    a = lo.accel_mps2[150:-100]
    b = lo_ref.accel_mps2[::10][150:-100]
    assert np.allclose(a, b, rtol=0, atol=2e-3 * np.max(np.abs(b)))


def test_result_fields_and_grid(paper_profile):
    res = simulate(paper_profile, ConstantSpeed(10.0), sample_rate_hz=2000.0, start_m=5.0, end_m=9.0)
    assert res.time_s[0] == pytest.approx(0.5) and np.allclose(np.diff(res.time_s), 1 / 2000.0)
    assert len(res.time_s) == 801 and res.position_m[-1] == pytest.approx(9.0)
    assert np.allclose(res.roughness_m, paper_profile.at(res.position_m))
    assert np.all(res.speed_mps == 10.0)


@pytest.mark.parametrize("call, word", [
    (lambda p: simulate(p, ConstantSpeed(10.0), sample_rate_hz=0.0), "sample_rate_hz"),
    (lambda p: simulate(p, ConstantSpeed(10.0), start_m=5.0, end_m=2.0), "start_m"),
    (lambda p: simulate(p, ConstantSpeed(10.0), end_m=40.0), "end_m"),
    (lambda p: ModelOptions(element_length_m=-0.1), "element_length_m"),
    (lambda p: ModelOptions(contact="sticky"), "contact"),
    (lambda p: simulate(p, ConstantAcceleration(0.0, 1.6), options=ModelOptions(method="convolve")), "convolve"),
    (lambda p: VehicleTrack(wheel_mass_kg=-1.0), "wheel_mass_kg"),
])
def test_bad_input_refused_by_name(paper_profile, call, word):
    with pytest.raises(ParameterError, match=word):
        call(paper_profile)


@pytest.mark.parametrize("fake_kernel_name", ["missing", "other_signature", "wrong_result"])
def test_private_sparse_kernel_falls_back_to_the_public_product(monkeypatch, fake_kernel_name):
    """The private scipy kernel used in the time loop: a fake one that is gone, takes
    other arguments or computes something else gives way to the public a.dot."""
    import types

    import scipy.sparse as sp

    from sim.model import _csr_matvec_into

    # a fake scipy.sparse._sparsetools as sim.model imports it; scipy's own modules keep the real one
    fake_sparsetools = types.ModuleType("fake_sparsetools")
    if fake_kernel_name == "other_signature":
        def fake_kernel(*args):
            raise TypeError("fake: csr_matvec() takes other arguments")
        fake_sparsetools.csr_matvec = fake_kernel
    elif fake_kernel_name == "wrong_result":
        fake_sparsetools.csr_matvec = lambda nr, nc, ip, ix, d, x, y: y.__iadd__(1.0)
    monkeypatch.setattr(sp, "_sparsetools", fake_sparsetools)
    a = sp.random(30, 40, density=0.2, format="csr", random_state=3)
    x = np.random.default_rng(0).standard_normal(40)
    y = np.full(30, 2.0)
    into = _csr_matvec_into(a)
    into(x, y)
    np.testing.assert_allclose(y, 2.0 + a @ x, rtol=1e-13, atol=1e-13)
    assert into.__name__ == "public"


def test_private_sparse_kernel_is_used_when_it_agrees():
    import scipy.sparse as sp

    from sim.model import _csr_matvec_into

    a = sp.random(30, 40, density=0.2, format="csr", random_state=4)
    x = np.random.default_rng(1).standard_normal(40)
    y = np.zeros(30)
    into = _csr_matvec_into(a)
    into(x, y)
    np.testing.assert_allclose(y, a @ x, rtol=1e-13, atol=1e-13)
    assert into.__name__ == "private"
