"""sim.roughness: the synthesised profile's own third-octave levels against its envelope.

Checked with scipy.signal.periodogram over the full length (an estimator the
generator does not use) and edge.bands.band_mean_squares.
"""

import math

import numpy as np
import pytest
import scipy.signal as sg

from edge.core import bands
from sim.roughness import RoughnessSpec, WheelRoughnessSpec, envelope_levels_db, generate_profile


def levels_full_length(x_grid, r):
    f, p = sg.periodogram(r[:-1], fs=1.0 / (x_grid[1] - x_grid[0]), window="boxcar")
    return f, p


def band_levels(profile, wavelengths):
    f, p = levels_full_length(profile.distance_m, profile.roughness_m)
    return bands.level_db(bands.band_mean_squares(p, f[1], bands.exact_centres_cpm(wavelengths)))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("extension", ["slope", "flat"])
def test_levels_follow_iso3095_envelope_within_1db(seed, extension):
    spec = RoughnessSpec(corrugations=(), extension=extension)
    prof = generate_profile(spec, seed=seed)
    lam, target = spec.target_levels_db()
    assert len(lam) == 18 and lam[0] == 1.0 and lam[-1] == 0.02
    # ISO 3095 at 10 cm is 4.9 dB; the 1 m band 25.2 dB (slope) or 17.1 dB (flat)
    assert target[list(lam).index(0.1)] == pytest.approx(4.9)
    assert target[0] == pytest.approx(25.2 if extension == "slope" else 17.1, abs=0.05)
    err = band_levels(prof, lam) - target
    assert np.max(np.abs(err)) < 1.0, err


def test_corrugation_adds_its_mean_square_in_its_band():
    spec = RoughnessSpec()  # 0.1 m, 50 um peak
    prof = generate_profile(spec, seed=4)
    lam, target = spec.target_levels_db()
    lev = band_levels(prof, lam)
    i = list(lam).index(0.1)
    expect = 10 * math.log10(10 ** (target[i] / 10) + (50e-6) ** 2 / 2 / 1e-12)  # 31.0 dB
    assert lev[i] == pytest.approx(expect, abs=0.5)
    others = np.abs(np.delete(lev - target, [i, i - 1, i + 1]))
    assert np.max(others) < 1.0


def test_no_energy_outside_the_band_range_and_tapers():
    spec = RoughnessSpec(corrugations=(), lambda_min_m=0.04, lambda_max_m=0.5, length_m=12.0)
    prof = generate_profile(spec, seed=5)
    f, p = levels_full_length(prof.distance_m, prof.roughness_m)
    ms = bands.band_mean_squares(p, f[1], bands.exact_centres_cpm([1.0, 0.5, 0.04, 0.025, 0.02]))
    # beyond the short end nothing at all; beyond the long end only the tapers' leakage (< -20 dB)
    assert np.all(ms[3:] < 1e-6 * ms[2])
    assert ms[0] < 1e-2 * ms[1]
    assert prof.roughness_m[0] == 0.0 and abs(prof.roughness_m[-1]) < 1e-15
    assert prof.at(0.25) != 0.0
    # half-cosine: at a quarter of the taper the weight is (1 - cos(pi/4)) / 2 of the untapered value
    plain = generate_profile(RoughnessSpec(corrugations=(), lambda_min_m=0.04, lambda_max_m=0.5,
                                           length_m=12.0, taper_m=0.0), seed=5)
    x = np.array([0.125, 0.25, 11.875])
    w = np.array([(1 - math.cos(math.pi / 4)) / 2, 0.5, (1 - math.cos(math.pi / 4)) / 2])
    assert np.allclose(prof.at(x), w * plain.at(x), rtol=1e-6, atol=1e-12)


def test_seed_reproducible_and_distinct():
    a = generate_profile(RoughnessSpec(length_m=5.0), seed=7)
    b = generate_profile(RoughnessSpec(length_m=5.0), seed=7)
    c = generate_profile(RoughnessSpec(length_m=5.0), seed=8)
    assert np.array_equal(a.roughness_m, b.roughness_m)
    assert not np.allclose(a.roughness_m, c.roughness_m)


def test_table_envelope_interpolated_in_log_wavelength():
    table = ((1.0, 20.0), (0.1, 0.0), (0.02, -10.0))
    lev = envelope_levels_db(table, [1.0, 0.5, 0.1, 0.0315])
    # 0.5 m: lg-interpolation between 1 m and 0.1 m: 20 - 20 * lg(2) = 13.98
    assert lev[1] == pytest.approx(20 - 20 * math.log10(2), abs=0.1)
    assert lev[0] == 20.0 and lev[2] == 0.0
    spec = RoughnessSpec(envelope=table, corrugations=(), offset_db=3.0)
    prof = generate_profile(spec, seed=1)
    lam, target = spec.target_levels_db()
    assert target[0] == pytest.approx(23.0)
    assert np.max(np.abs(band_levels(prof, lam) - target)) < 1.0
    with pytest.raises(ValueError, match="does not cover"):
        envelope_levels_db(((0.5, 1.0), (0.1, 0.0)), [1.0])


def test_wheel_roughness_periodic_with_circumference():
    wheel = WheelRoughnessSpec(circumference_m=2.5, lambda_max_m=0.5, corrugations=((0.05, 5e-6),))
    prof = generate_profile(RoughnessSpec(wheel=wheel), seed=2)
    x = np.linspace(1.0, 3.0, 101)
    assert np.allclose(prof.wheel_at(x), prof.wheel_at(x + 2.5), atol=1e-12)
    mid = np.linspace(1.0, 29.0, 1001)
    assert np.allclose(prof.contact_at(mid), prof.at(mid) + prof.wheel_at(mid))
    # one revolution's own spectrum follows the wheel envelope (ISO 3095 - 5 dB)
    f, p = levels_full_length(prof.wheel_distance_m, prof.wheel_roughness_m)
    lam = bands.nominal_wavelengths_m(0.02, 0.5)
    lev = bands.level_db(bands.band_mean_squares(p, f[1], bands.exact_centres_cpm(lam)))
    target = envelope_levels_db("iso3095", lam) - 5.0
    i = list(lam).index(0.05)
    target[i] = 10 * math.log10(10 ** (target[i] / 10) + (5e-6) ** 2 / 2 / 1e-12)
    assert np.max(np.abs(lev - target)) < 1.0


@pytest.mark.parametrize("kwargs, word", [
    (dict(lambda_min_m=0.5, lambda_max_m=0.2), "lambda_min_m"),
    (dict(length_m=-1.0), "length_m"),
    (dict(lambda_max_m=0.7), "lambda_max_m"),
    (dict(taper_m=20.0), "taper_m"),
    (dict(corrugations=((0.1, -1e-6),)), "amplitude_m"),
    (dict(corrugations=((0.0, 1e-6),)), "wavelength_m"),
    (dict(envelope="pink"), "envelope"),
    (dict(extension="curved"), "extension"),
    (dict(spacing_m=0.01), "spacing_m"),
])
def test_bad_specs_refused_by_name(kwargs, word):
    with pytest.raises(ValueError, match=word):
        RoughnessSpec(**kwargs)


def test_out_of_range_position_refused():
    prof = generate_profile(RoughnessSpec(length_m=3.0, corrugations=()), seed=0)
    with pytest.raises(ValueError, match="x_m"):
        prof.at(3.5)
