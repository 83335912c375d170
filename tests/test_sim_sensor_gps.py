"""Sensor/ADC model and GPS synthesis against closed forms and the real parsers (pynmea2, drivers.nmea)."""

from __future__ import annotations

import math

import numpy as np
import pynmea2
import pytest
from scipy import signal

from drivers.nmea import NmeaParser
from edge.core.timeline import haversine_m
from sim.gps import build_route, format_lat, format_lon, nmea_checksum, synthesize_gps
from sim.scenario import AcquisitionConfig, ChannelConfig, GpsConfig, RouteConfig
from sim.sensor import SensorModel, adc_lsb_mps2, white_noise_sigma
from sim.speed import ConstantAcceleration, ConstantSpeed

FS = 10000.0


def _sensor(**kw) -> SensorModel:
    return SensorModel(AcquisitionConfig(sample_rate_hz=FS, **kw), seed=4)


def test_noise_density_is_what_welch_measures():
    n_d = 1e-3
    m = _sensor(noise_density_mps2_per_rthz=n_d, anti_alias_order=0, adc_range_mps2=50.0)
    out = m.process(np.zeros(2**17))
    x = out.counts[:, 0] * m.scale_mps2_per_count
    f, p = signal.welch(x, fs=FS, nperseg=4096)
    band = (f > 10) & (f < 4000)
    assert np.mean(p[band]) == pytest.approx(n_d**2, rel=0.05)  # one-sided density N^2
    assert np.std(x) == pytest.approx(white_noise_sigma(n_d, FS), rel=0.02)
    assert white_noise_sigma(n_d, FS) == pytest.approx(n_d * math.sqrt(FS / 2))


def test_adc_step_quantisation_and_clipping():
    assert adc_lsb_mps2(500.0, 16) == pytest.approx(1000.0 / 65536)
    m = _sensor(adc_bits=12, adc_range_mps2=100.0, anti_alias_order=0)
    q = 200.0 / 4096
    assert m.scale_mps2_per_count == pytest.approx(q)
    x = np.array([0.0, q * 0.49, q * 0.51, -3.3 * q, 99.0, 150.0, -150.0, -100.0])
    out = m.process(x)
    assert out.counts[:, 0].tolist() == [0, 0, 1, -3, round(99.0 / q), 2047, -2048, -2048]
    assert out.clipped.tolist() == [2]  # 150 and -150 beyond the range (-100 is exactly -2048 counts)
    assert out.counts.dtype == np.int16


def test_anti_alias_filter_is_3db_down_at_its_cutoff():
    fc = 2000.0
    m = _sensor(anti_alias_hz=fc, anti_alias_order=6, adc_range_mps2=20.0)
    t = np.arange(20000) / FS
    out = m.process(10.0 * np.sin(2 * np.pi * fc * t))
    y = out.counts[10000:, 0] * m.scale_mps2_per_count  # steady state
    amp = math.sqrt(2) * np.std(y)
    assert amp == pytest.approx(10.0 / math.sqrt(2), rel=0.01)  # Butterworth: |H(f_c)| = 1/sqrt(2), any order
    low = _sensor(anti_alias_hz=fc, anti_alias_order=6, adc_range_mps2=20.0).process(10.0 * np.sin(2 * np.pi * 100 * t))
    assert math.sqrt(2) * np.std(low.counts[10000:, 0] * m.scale_mps2_per_count) == pytest.approx(10.0, rel=0.005)


def test_high_pass_is_3db_down_at_its_corner_and_removes_the_offset():
    m = _sensor(high_pass_hz=2.0, high_pass_order=2, offset_mps2=1.0, drift_mps2_per_s=0.01, adc_range_mps2=20.0)
    t = np.arange(100000) / FS
    y = m.process(5.0 * np.sin(2 * np.pi * 2.0 * t)).counts[:, 0] * m.scale_mps2_per_count
    assert math.sqrt(2) * np.std(y[50000:]) == pytest.approx(5.0 / math.sqrt(2), rel=0.01)
    assert abs(np.mean(y[50000:])) < 0.01  # DC (offset) blocked; the drift leaves only a tiny residue


def test_offset_and_drift_and_chunking():
    m = _sensor(offset_mps2=0.5, drift_mps2_per_s=0.1, adc_range_mps2=20.0)
    out = m.process(np.zeros(30000))
    x = out.counts[:, 0] * m.scale_mps2_per_count
    assert np.mean(x[:100]) == pytest.approx(0.5, abs=0.001)  # no switch-on transient from the offset
    assert np.mean(x[-100:]) == pytest.approx(0.5 + 0.1 * 2.9995, abs=0.002)
    cfg = dict(noise_density_mps2_per_rthz=1e-3, drift_random_walk_mps2_per_rts=1e-3, offset_mps2=0.2,
               channels=(ChannelConfig(), ChannelConfig(axle_box="1R", rail="right")))
    a = np.sin(np.arange(20000) * 0.05)
    whole = SensorModel(AcquisitionConfig(**cfg), seed=9).process(a).counts
    m2 = SensorModel(AcquisitionConfig(**cfg), seed=9)
    parts = np.concatenate([m2.process(a[i:j]).counts for i, j in ((0, 1), (1, 777), (777, 5000), (5000, 20000))])
    np.testing.assert_array_equal(whole, parts)
    assert not np.array_equal(whole[:, 0], whole[:, 1])  # channels have their own noise


def test_nmea_checksum_of_the_textbook_sentence():
    # the classic NMEA 0183 GGA example (e.g. gpsd's and NMEA references): checksum 47
    assert nmea_checksum("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == "47"
    assert format_lat(52.999999999, 5) == ("5300.00000", "N")  # rounding carries into the degrees
    assert format_lon(-0.5, 4) == ("00030.0000", "W")


def _gps(config: GpsConfig, speed, duration_s: float, length_m: float):
    route = build_route(RouteConfig(), length_m)
    return route, synthesize_gps(config, route, speed, duration_s, 1_767_254_400_000_000_000, seed=3)


def test_sentences_parse_and_positions_are_on_the_route():
    route, track = _gps(GpsConfig(rate_hz=10.0), ConstantAcceleration(2.0, 1.0), 10.0, 80.0)
    assert len(track.fixes) == 101
    parser = NmeaParser()
    fixes = []
    for line in track.lines:
        msg = pynmea2.parse(line.text, check=True)  # raises on a bad checksum
        assert msg.sentence_type in ("RMC", "GGA", "VTG")
        fixes += parser.push(line.text.encode(), line.receive_time_s)
    fixes += parser.flush()
    assert parser.stats.malformed == {} and len(fixes) == 101 and all(f.valid for f in fixes)
    truth = track.fixes
    # reported position = the route point at the travelled distance, to the quantisation (1e-5 minute)
    lat_t, lon_t = route.point_at([f.true_chainage_m for f in truth])
    q_deg = 1e-5 / 60
    assert np.max(np.abs([f.lat_deg for f in fixes] - lat_t)) <= q_deg
    assert np.max(np.abs([f.lon_deg for f in fixes] - lon_t)) <= q_deg
    # independent distance check: haversine between first and last fix vs s(10 s) = 2*10 + 10^2/2 = 70 m
    assert float(haversine_m(fixes[0].lat_deg, fixes[0].lon_deg, fixes[-1].lat_deg, fixes[-1].lon_deg)) \
        == pytest.approx(70.0, rel=0.005)
    speeds = np.array([f.speed_mps for f in fixes])
    np.testing.assert_allclose(speeds, 2.0 + np.arange(101) * 0.1, atol=0.001)  # 3 decimals of a knot
    assert all(abs(f.course_deg - 90.0) < 0.05 for f in fixes)
    assert [round(f.utc_s - fixes[0].utc_s, 6) for f in fixes[:3]] == [0.0, 0.1, 0.2]
    # sentence timing: latency, then bytes at the baud rate, in order
    first = track.lines[0]
    assert first.receive_time_s == pytest.approx(0.05 + (len(first.text) + 2) * 10 / 115200)
    assert all(b.receive_time_s > a.receive_time_s for a, b in zip(track.lines, track.lines[1:]))


def test_outages_and_noise():
    cfg = GpsConfig(rate_hz=5.0, outages=((2.0, 3.0),))
    _, track = _gps(cfg, ConstantSpeed(10.0), 6.0, 70.0)
    parser = NmeaParser()
    fixes = [f for line in track.lines for f in parser.push(line.text.encode(), line.receive_time_s)] + parser.flush()
    valid = [round(f.time_of_day_s % 60, 1) for f in fixes if f.valid]
    invalid = [round(f.time_of_day_s % 60, 1) for f in fixes if not f.valid]
    assert invalid == [2.0, 2.2, 2.4, 2.6, 2.8] and len(valid) == 31 - 5
    _, silent = _gps(GpsConfig(rate_hz=5.0, outages=((2.0, 3.0),), outage_output="silent"), ConstantSpeed(10.0), 6.0, 70.0)
    assert len(silent.lines) == 3 * (31 - 5)
    # position noise: sigma per axis as configured (north-south residual of a run due east)
    route, noisy = _gps(GpsConfig(rate_hz=10.0, noise_m=2.0, minute_decimals=7), ConstantSpeed(1.0), 300.0, 310.0)
    lat_t, _ = route.point_at([f.true_chainage_m for f in noisy.fixes])
    # WGS84 meridian radius of curvature at 52.2 deg: a (1 - e^2) / (1 - e^2 sin^2 phi)^1.5 = 6.3753e6 m
    north_m = (np.array([f.lat_deg for f in noisy.fixes]) - lat_t) * (math.pi / 180) * 6.3753e6
    assert np.std(north_m) == pytest.approx(2.0, rel=0.08)
