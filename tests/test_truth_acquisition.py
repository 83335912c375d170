"""Issue 17: the acquisition chain. The ADC's anti-alias filter is configuration
(edge.core.acquisition), checked against scipy's own filter responses, compensated within
its pass band, the bands beyond it not reported; at 1340 Hz and 13.4 m/s (the paper's
design point) every reported band within +-0.5 dB of the same run with no filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from edge.commands.replay import replay_files
from edge.core.acquisition import AntiAliasFilter, recording_anti_alias
from edge.core.params import ParameterError
from edge.core.pipeline import PipelineConfig
from edge.service.config import ConfigError, config_from_mapping
from sim.run import write_scenario
from sim.scenario import Scenario


@pytest.mark.parametrize("order", [2, 4, 8])
def test_digital_butterworth_is_scipys(order):
    fs, fc = 1340.0, 536.0
    f = np.linspace(1.0, 0.5 * fs - 1.0, 400)
    sos = signal.butter(order, fc, fs=fs, output="sos")
    h = signal.sosfreqz(sos, worN=f, fs=fs)[1]
    aa = AntiAliasFilter(corner_hz=fc, order=order, response="digital")
    np.testing.assert_allclose(aa.magnitude_sq(f, fs), np.abs(h) ** 2, rtol=1e-6, atol=1e-12)
    edge = aa.pass_band_edge_hz(fs)
    a_edge = np.abs(signal.sosfreqz(sos, worN=[edge], fs=fs)[1][0]) ** 2
    assert 10 * math.log10(a_edge) == pytest.approx(-aa.max_correction_db, abs=1e-6)


def test_analog_butterworth_is_scipys():
    b, a = signal.butter(4, 2 * np.pi * 500.0, analog=True)
    f = np.linspace(1.0, 2000.0, 300)
    h = signal.freqs(b, a, worN=2 * np.pi * f)[1]
    aa = AntiAliasFilter(corner_hz=500.0, order=4)
    np.testing.assert_allclose(aa.magnitude_sq(f, 10000.0), np.abs(h) ** 2, rtol=1e-9)
    assert aa.pass_band_edge_hz(10000.0) == pytest.approx(500.0 * (10 ** 0.6 - 1) ** (1 / 8))


def test_measured_table_and_bad_values_named():
    aa = AntiAliasFilter(table_hz=(0.0, 400.0, 500.0, 600.0), table_db=(0.0, -1.0, -3.0, -9.0))
    assert 10 * np.log10(aa.magnitude_sq([450.0], 2000.0))[0] == pytest.approx(-2.0)
    assert np.isnan(aa.magnitude_sq([700.0], 2000.0))[0]
    assert aa.pass_band_edge_hz(2000.0) == pytest.approx(550.0, abs=0.11)  # -6 dB half way 500..600
    with pytest.raises(ParameterError, match="order must be an integer 1..12"):
        AntiAliasFilter(corner_hz=500.0, order=0)
    with pytest.raises(ConfigError, match=r"sources.adc.anti_alias.corner_hz must be"):
        config_from_mapping({"sources": {"adc": {"anti_alias": {"corner_hz": -1.0}}}})
    with pytest.raises(ConfigError, match=r"unknown key sources.adc.anti_alias.cutoff"):
        config_from_mapping({"sources": {"adc": {"anti_alias": {"cutoff": 1.0}}}})
    cfg = config_from_mapping({"sources": {"adc": {"anti_alias": {"corner_hz": 4000, "order": 4}}}})
    assert cfg.adc.anti_alias == AntiAliasFilter(corner_hz=4000.0, order=4)


def _sim(tmp_path, order):
    # the two runs are compared with each other, not with the truth: the tapered ends may
    # lie inside the section; the lead-in covers the pre-whitening's settling (4.16 s)
    s = Scenario.from_mapping({"roughness": {"length_m": 23.0}, "speed": {"profile": "constant", "speed_mps": 13.4},
                               "acquisition": {"sample_rate_hz": 1340.0, "anti_alias_order": order},
                               "simulation": {"lead_in_s": 4.3}})
    rep = write_scenario(s, tmp_path / f"o{order}")
    return str(tmp_path / f"o{order}" / "raw.mcap"), rep["lead_in_m"] + 0.5


def test_1340_hz_at_13_4_mps_every_reported_band_within_half_a_db(tmp_path):
    filtered, origin = _sim(tmp_path, 4)
    reference, _ = _sim(tmp_path, 0)
    from edge.formats import rawlog

    meta = rawlog.read_metadata(filtered)
    aa, _ = recording_anti_alias(meta.extra, meta.sample_rate_hz)
    assert aa == AntiAliasFilter(corner_hz=536.0, order=4, response="digital")
    cfg = PipelineConfig(section_origin_m=origin)
    got = next(r for r in replay_files([filtered], cfg) if r["section"] == 0)  # the recording's filter
    ref = next(r for r in replay_files([reference], cfg) if r["section"] == 0)  # no filter, same seed
    pairs = [(b, x, y) for b, x, y in zip(got["bands_m"], got["levels_db"], ref["levels_db"]) if x is not None]
    assert len(pairs) >= 16  # 1 m .. 31.5 mm
    for band, x, y in pairs:
        assert abs(x - y) <= 0.5, f"{band} m: {x - y:+.2f} dB"
    # the 25 mm band reaches above the filter's pass band: not reported, and said
    i25 = got["bands_m"].index(0.025)
    assert ref["levels_db"][i25] is not None and got["levels_db"][i25] is None
    assert "bands-limited" in got["quality"]
