"""The paper's results (docs/derivation.md; Carrigan, Fidler & Talbot 2019), from the simulator through the recording and the derivation.

Constant speed 5, 10, 20 m/s: the derived bands within +-1 dB of the actual ones in the
22 m section from 5 m. Accelerating at 1.6 m/s^2 from standstill: in the sections where
the speed goes 5.5 -> 10 m/s no significant deviation, 3.8 -> 9.2 small deviations either
side of the 0.1 m peak, 1.0 -> 8.4 significant smearing; the peak's height unaffected.
The accelerating sections are analysed as the paper does, with every segment kept
(no speed floor, no smearing limit); with the product's default discards as well.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge.depot.compare import compare_records
from edge.commands.replay import replay_files
from edge.core.derivation import DerivationConfig
from edge.core.pipeline import PipelineConfig
from sim.run import read_truth_csv, write_scenario
from sim.scenario import load_scenario

BANDS = [1.0, 0.8, 0.63, 0.5, 0.4, 0.315, 0.25, 0.2, 0.16, 0.125, 0.1, 0.08, 0.063, 0.05, 0.04, 0.0315, 0.025, 0.02]
PEAK = BANDS.index(0.1)
A = 1.6
KEEP_ALL = dict(v_min_mps=0.1, smearing_max_pct=1e6)


def _section(raw_dir, origin_m: float, **derivation):
    cfg = PipelineConfig(derivation=dataclasses.replace(DerivationConfig(mode="paper"), **derivation), section_origin_m=origin_m)
    records = [r for r in replay_files([str(raw_dir / "raw.mcap")], cfg) if r["section"] == 0]
    assert len(records) == 1
    d, r = read_truth_csv(raw_dir / "truth.csv")
    (c,) = compare_records(records, d, r)
    return records[0], c


@pytest.mark.parametrize("name, speed", [("paper-5", 5.0), ("paper", 10.0), ("paper-20", 20.0)])
def test_constant_speed_within_1_db(tmp_path, name, speed):
    report = write_scenario(load_scenario(name), tmp_path)
    rec, c = _section(tmp_path, report["lead_in_m"] + 5.0)
    assert rec["chainage_start_m"] == pytest.approx(report["lead_in_m"] + 5.0)
    assert rec["chainage_end_m"] - rec["chainage_start_m"] == pytest.approx(22.0)
    assert rec["segments_used"] == 10 and c.comparable and c.bands_m == pytest.approx(BANDS)
    assert rec["speed_mean_mps"] == pytest.approx(speed, rel=1e-3)
    err = np.array(c.error_db, dtype=float)
    assert np.all(np.isfinite(err)), "every band from 1 m to 20 mm is valid at 5-20 m/s and 10 kHz"
    assert np.max(np.abs(err)) <= 1.0, c.error_db
    assert c.actual_db[PEAK] == pytest.approx(30.97, abs=0.1)  # 50 um peak sine: 20 lg(50/sqrt 2)


@pytest.fixture(scope="module")
def accel_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper-accel")
    report = write_scenario(load_scenario("paper-accel"), out)
    assert report["lead_in_m"] == 0.0  # standing during the lead-in
    return out


@pytest.mark.parametrize("v1, v2", [(5.5, 10.0), (3.8, 9.2), (1.0, 8.4)])
def test_accelerating_sections_as_the_paper(accel_run, v1, v2):
    origin = v1 * v1 / (2 * A)  # s = v^2 / (2 a) from standstill
    rec, c = _section(accel_run, origin, **KEEP_ALL)
    assert rec["segments_used"] == 10 and c.comparable
    assert rec["speed_min_mps"] == pytest.approx(v1, abs=0.02)
    assert rec["speed_max_mps"] == pytest.approx(v2, abs=0.06)
    err = np.array(c.error_db, dtype=float)
    beside = [BANDS.index(0.125), BANDS.index(0.08)]
    others = [i for i in range(len(BANDS)) if i not in beside + [PEAK]]
    # the peak's height is unaffected in all three
    assert abs(err[PEAK]) <= 0.5
    if v1 == 5.5:  # no significant deviation
        assert np.nanmax(np.abs(err)) <= 1.0
    elif v1 == 3.8:  # small deviations either side of the peak
        assert 0.5 <= np.nanmax(np.abs(err[beside])) <= 4.0
        assert np.nanmax(np.abs(err[others])) <= 1.0
    else:  # significant smearing around the peak
        assert np.nanmax(np.abs(err[beside])) >= 5.0


def test_accelerating_with_the_default_discards(accel_run):
    """The product's rules (v_min 3.8 m/s, smearing <= 19 %) drop the slow segments, not the peak."""
    rec, c = _section(accel_run, 5.5 * 5.5 / (2 * A))
    assert rec["segments_used"] == 10 and np.nanmax(np.abs(np.array(c.error_db, dtype=float))) <= 1.0
    rec, c = _section(accel_run, 1.0 / (2 * A))
    assert rec["segments_used"] < 10 and sum(rec["segments_discarded"].values()) == 10 - rec["segments_used"]
    assert set(rec["segments_discarded"]) <= {"low-speed", "smearing"}
