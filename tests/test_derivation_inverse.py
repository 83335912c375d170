"""Inverse mode (issue 9): the acceleration inverted in time, resampled onto distance,
Welch in distance; band validity from the SNR against the sensor's noise.

The accelerating and braking runs come from the time-domain simulator (sim.model, the
moving-element model) through the sensor model (sim.sensor: noise density, 16-bit ADC
quantisation); the actual levels are the same Welch of the profile on the same section.
"""

import numpy as np
import pytest
from scipy import signal

from edge.core.bands import band_mean_squares, exact_centres_cpm, level_db, nominal_wavelengths_m
from edge.core.derivation import DerivationConfig, derive_sections
from sim import model, roughness, scenario, sensor, speed
from sim.freqdomain import profile_record

FS = 5000.0
NOISE = 1e-3  # m/s^2/sqrt(Hz), about 100 ug/sqrt(Hz): a good MEMS accelerometer
BANDS = nominal_wavelengths_m()


def truth(profile, start_m, end_m):
    dx = profile.spacing_m
    i0, i1 = int(round(start_m / dx)), int(round(end_m / dx))
    k, p = signal.welch(profile.roughness_m[i0:i1], fs=1 / dx, window="hann", nperseg=int(round(4 / dx)),
                        noverlap=int(round(2 / dx)))
    return level_db(band_mean_squares(p, k[1] - k[0], exact_centres_cpm(BANDS)))


def measured(profile, spd, end_m, noise=NOISE, wait_s=5.0):
    """Simulated run + sensor; the tram first waits wait_s at the start (filters settle)."""
    r = model.simulate(profile, spd, sample_rate_hz=FS, start_m=0.0, end_m=end_m)
    n0 = int(wait_s * FS)
    a_true = np.r_[np.full(n0, r.accel_mps2[0]), r.accel_mps2]
    pos = np.r_[np.zeros(n0), r.position_m]
    acq = scenario.AcquisitionConfig(sample_rate_hz=FS, noise_density_mps2_per_rthz=noise)
    sm = sensor.SensorModel(acq, seed=3)
    a = sm.process(a_true).counts[:, 0] * sm.scale_mps2_per_count
    return a, pos, sm.scale_mps2_per_count


def config(mode, lsb):
    return DerivationConfig(mode=mode, noise_density_mps2_per_rthz=NOISE, adc_lsb_mps2=lsb)


def section_at(a, pos, start_m, cfg):
    """The section that starts at start_m (the grid shifted by feeding position - start)."""
    secs = derive_sections(a, FS, pos - start_m, cfg)
    return [s for s in secs if s.index == 0][0]


@pytest.fixture(scope="module")
def accelerating():
    prof = roughness.generate_profile(roughness.RoughnessSpec(length_m=36.0), seed=1)
    a, pos, lsb = measured(prof, speed.ConstantAcceleration(0.0, 1.6), 33.0)
    return prof, a, pos, lsb


# the paper's sections: 1.6 m/s^2 from standstill, v^2 = 2 a s
CASES = {"5.5-10": 5.5**2 / 3.2, "3.8-9.2": 3.8**2 / 3.2, "1.0-8.4": 1.0**2 / 3.2}


@pytest.mark.parametrize("case", list(CASES))
def test_accelerating_sections_within_1_db(accelerating, case):
    prof, a, pos, lsb = accelerating
    s0 = CASES[case]
    s = section_at(a, pos, s0, config("inverse", lsb))
    assert s.segments_used == 10, s.segments_discarded
    err = s.levels_db - truth(prof, s0, s0 + 22.0)
    valid = np.isfinite(s.levels_db)
    print(f"inverse {case} m/s: worst {np.nanmax(np.abs(err)):.2f} dB, valid bands {valid.sum()}/18")
    assert np.all(np.abs(err[valid]) <= 1.0)
    # the bands from 20 mm to 0.4 m are reported valid
    assert np.all(valid[BANDS <= 0.4])
    rec = s.record()
    assert rec["mode"] == "inverse" and len(rec["snr_db"]) == 18


def test_paper_mode_smears_where_inverse_does_not(accelerating):
    # the 1.0 -> 8.4 m/s section with the paper's procedure (speed checks off to see it):
    # the corrugation's 0.1 m peak spreads into its neighbours by several dB
    prof, a, pos, lsb = accelerating
    s0 = CASES["1.0-8.4"]
    cfg = DerivationConfig(mode="paper", noise_density_mps2_per_rthz=NOISE, adc_lsb_mps2=lsb, v_min_mps=0.5,
                           smearing_max_pct=1e6)
    s = section_at(a, pos, s0, cfg)
    err = s.levels_db - truth(prof, s0, s0 + 22.0)
    assert np.nanmax(np.abs(err)) > 3.0


def test_braking_into_a_stop_and_away():
    # 6 m/s, braking at 1.6 m/s^2 to 0.5 m/s, 2 s at 0.5 m/s, accelerating back to 6 m/s
    prof = roughness.generate_profile(roughness.RoughnessSpec(length_m=36.0), seed=2)
    table = ((0.0, 6.0), (1.0, 6.0), (1.0 + 5.5 / 1.6, 0.5), (3.0 + 5.5 / 1.6, 0.5),
             (3.0 + 11.0 / 1.6, 6.0), (12.0, 6.0))
    a, pos, lsb = measured(prof, speed.SpeedTable(table), 32.0)
    s0 = 5.0  # the section [5, 27] m holds the stop (at about 17 m)
    s = section_at(a, pos, s0, config("inverse", lsb))
    assert s.segments_used == 10, s.segments_discarded
    assert s.speed_min_mps < 0.6
    err = s.levels_db - truth(prof, s0, s0 + 22.0)
    valid = np.isfinite(s.levels_db)
    print(f"inverse through a stop at 0.5 m/s: worst {np.nanmax(np.abs(err)):.2f} dB, "
          f"valid bands {valid.sum()}/18: {BANDS[valid]}")
    assert valid.sum() >= 9
    assert np.all(np.abs(err[valid]) <= 1.0)
    # the paper mode discards every segment through the stop (low-speed)
    sp = section_at(a, pos, s0, config("paper", lsb))
    assert sp.segments_discarded.get("low-speed", 0) >= 4


@pytest.mark.parametrize("v", [5.0, 10.0, 20.0])
def test_constant_speed_no_worse_than_paper(v):
    prof = roughness.generate_profile(roughness.RoughnessSpec(length_m=200.0), seed=7)
    rec = profile_record(prof, v, 10000.0)
    worst = {}
    for mode in ("paper", "inverse"):
        secs = derive_sections(rec.accel_mps2, 10000.0, rec.position_m, DerivationConfig(mode=mode))
        e = [s.levels_db - truth(prof, s.chainage_start_m, s.chainage_end_m) for s in secs
             if s.segments_used == 10 and s.chainage_end_m <= prof.length_m - 0.5]
        worst[mode] = float(np.max(np.abs(e)))
    assert worst["inverse"] <= worst["paper"] + 0.05
    assert worst["inverse"] <= 0.5


@pytest.mark.parametrize("mode", ["paper", "inverse"])
def test_noise_measured_at_standstill_matches_the_sensor(mode):
    # 40 s standing (noise only: 6 windows) then 10 m/s; the SNR from the noise measured while standing
    # agrees with the one from the sensor's known density
    fs = 5000.0
    prof = roughness.generate_profile(roughness.RoughnessSpec(length_m=120.0, offset_db=-25.0), seed=4)
    rec = profile_record(prof, 10.0, fs)
    n0 = int(40 * fs)
    rng = np.random.default_rng(5)
    density = 3e-3
    a = np.r_[np.zeros(n0), rec.accel_mps2] + rng.standard_normal(n0 + rec.accel_mps2.size) * density * np.sqrt(fs / 2)
    pos = np.r_[np.zeros(n0), rec.position_m]
    measured_ = derive_sections(a, fs, pos, DerivationConfig(mode=mode, noise_from_standstill=True))
    known = derive_sections(a, fs, pos, DerivationConfig(mode=mode, noise_density_mps2_per_rthz=density,
                                                         noise_from_standstill=False))
    pairs = [(m, k) for m, k in zip(measured_, known) if m.segments_used == 10 and m.chainage_end_m < 100]
    assert pairs
    for m, k in pairs:
        assert "noise-measured" in m.quality
        both = np.isfinite(m.snr_db) & np.isfinite(k.snr_db)
        assert both.sum() >= 12
        np.testing.assert_allclose(m.snr_db[both], k.snr_db[both], atol=1.5)
    # the roughness is 25 dB below ISO 3095: the noise takes some bands away
    assert any(np.isnan(m.levels_db).any() for m, _ in pairs)
