"""Round trip without the time-domain simulator (issue 2): a known profile, acceleration
synthesised in the frequency domain through H(omega) (sim.freqdomain), derived back.

Truth: the same Welch (scipy.signal.welch, Hann, 4 m segments at 50 %, the same 22 m
sections in distance) applied to the profile itself on its own grid, then the same
EN 15610 bands.
"""

import numpy as np
import pytest
from scipy import signal

from edge.core.bands import band_mean_squares, exact_centres_cpm, level_db, nominal_wavelengths_m
from edge.core.derivation import DerivationConfig, derive_sections
from sim import roughness
from sim.freqdomain import profile_record

FS = 10000.0


@pytest.fixture(scope="module")
def profile():
    return roughness.generate_profile(roughness.RoughnessSpec(length_m=300.0), seed=7)


def truth_levels(profile, start_m, end_m, segment_m=4.0):
    dx = profile.spacing_m
    i0, i1 = int(round(start_m / dx)), int(round(end_m / dx))
    nper = int(round(segment_m / dx))
    k, p = signal.welch(profile.roughness_m[i0:i1], fs=1 / dx, window="hann", nperseg=nper,
                        noverlap=nper // 2)
    centres = exact_centres_cpm(nominal_wavelengths_m())
    return level_db(band_mean_squares(p, k[1] - k[0], centres))


def errors(profile, speed, config=None):
    rec = profile_record(profile, speed, FS)
    sections = derive_sections(rec.accel_mps2, FS, rec.position_m, config)
    errs = []
    for s in sections:
        if s.segments_used < 10 or s.chainage_end_m > profile.length_m - 0.5:
            continue
        errs.append(s.levels_db - truth_levels(profile, s.chainage_start_m, s.chainage_end_m))
    return np.array(errs)


@pytest.mark.parametrize("speed", [5.0, 10.0, 20.0])
def test_round_trip_within_half_db_every_band_valid(profile, speed):
    e = errors(profile, speed)
    assert e.shape[0] >= 8, "too few complete sections to judge"
    assert e.shape[1] == 18
    assert not np.any(np.isnan(e)), "every band from 20 mm to 1 m must be valid at this speed"
    worst = np.max(np.abs(e))
    print(f"round trip {speed:g} m/s: {e.shape[0]} sections, worst band error {worst:.3f} dB")
    assert worst <= 0.5


def test_paper_procedure_as_written_misses_long_wavelengths(profile):
    # the measurement that motivates the pre-whitening: no pre-whitening, window leakage
    # of the omega^2-rising acceleration spectrum biases the long-wavelength bands
    e = errors(profile, 20.0, DerivationConfig(mode="paper", prewhiten=False))
    worst_band = int(np.argmax(np.max(np.abs(e), axis=0)))
    assert np.max(np.abs(e)) > 1.0
    assert nominal_wavelengths_m()[worst_band] >= 0.25


@pytest.mark.parametrize("mode", ["inverse", "paper"])
def test_nyquist_limits_bands_at_low_sample_rate(profile, mode):
    # 1400 Hz at 20 m/s: Nyquist wavenumber 35 cycles/m, so bands whose upper edge is
    # above it (31.5 mm, 25 mm, 20 mm) are not valid, the rest are, in both modes (the
    # inverse mode needs G H ~ 1 up to 28 cycles/m = 560 Hz = 0.4 f_s there)
    fs = 1400.0
    rec = profile_record(profile, 20.0, fs, drop_above_nyquist=True)
    sections = [s for s in derive_sections(rec.accel_mps2, fs, rec.position_m, DerivationConfig(mode=mode))
                if s.segments_used == 10]
    assert sections
    bands = nominal_wavelengths_m()
    hi_edge = exact_centres_cpm(bands) * 10 ** 0.05
    for s in sections:
        assert np.all(np.isnan(s.levels_db[hi_edge > 35.0]))
        assert np.all(np.isfinite(s.levels_db[hi_edge <= 35.0]))
        rec_ = s.record()
        assert rec_["levels_db"][-1] is None and rec_["exceedance_db"][-1] is None
