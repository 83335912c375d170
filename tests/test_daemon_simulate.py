"""End to end: `roughlog run --simulate` (a real subprocess: the daemon, the real drivers on
python-can's virtual bus and a real pty GPS) for the default scenario writes summaries whose
bands match the truth within ±1 dB in the constant-speed sections."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from edge.formats import rawlog
from edge.depot.compare import compare_records
from sim.run import read_truth_csv
from sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _env(cache: Path) -> dict:
    env = dict(os.environ)
    env["ROUGHLOG_SIM_CACHE"] = str(cache)
    env.pop("NOTIFY_SOCKET", None)
    return env


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    data = tmp_path_factory.mktemp("rl-default")
    r = subprocess.run([sys.executable, "-m", "edge.cli", "run", "--simulate", "--data-dir", str(data)],
                       capture_output=True, text=True, timeout=500, cwd=ROOT,
                       env=_env(tmp_path_factory.getbasetemp() / "simcache"))
    return data, r


def test_default_simulated_run_exits_0_and_prints_the_table(default_run):
    data, r = default_run
    assert r.returncode == 0, r.stderr[-3000:]
    assert "scenario 'line'" in r.stdout
    assert "ch sect      chainage m" in r.stdout
    assert "section records in" in r.stdout
    assert not list(data.rglob("*.partial")), "every file closed at the end"


def test_summaries_match_the_truth_within_1_db_at_constant_speed(default_run):
    data, r = default_run
    assert r.returncode == 0, r.stderr[-3000:]
    records = [json.loads(line) for p in sorted((data / "summaries").glob("*.jsonl"))
               for line in p.read_text().splitlines()]
    scenario = load_scenario("line")
    cruise = max(v for _, v in scenario.speed.points)
    steady = [rec for rec in records if rec["speed_min_mps"] >= cruise - 0.05 and rec["segments_used"] == 10]
    assert len(steady) >= 35, f"only {len(steady)} constant-speed sections of {len(records)}"
    # The simulated receiver delivers each fix when its first sentence is complete,
    # this long after the fix's instant (sim.gps: latency + serial time); the timeline
    # places the fix at its arrival, so the chainage lags the truth by v * latency.
    from sim.run import ScenarioRun

    lines = ScenarioRun(scenario).gps.lines
    latency_s = min(x.receive_time_s for x in lines if x.fix_index == 0)
    x, rough = read_truth_csv(data / "truth" / "line.csv")
    comps = compare_records(steady, x, rough, offset_m=cruise * latency_s)
    worst = [c.worst_abs_error_db for c in comps if c.comparable]
    assert len(worst) == len(steady)
    print(f"{len(worst)} constant-speed sections, worst band error {max(worst):.2f} dB "
          f"(chainage offset {cruise * latency_s:.3f} m)")
    assert max(worst) <= 1.0


def test_records_follow_the_shared_schema_and_raw_mcap_opens_with_the_standard_reader(default_run):
    data, r = default_run
    assert r.returncode == 0
    records = [json.loads(line) for p in sorted((data / "summaries").glob("*.jsonl"))
               for line in p.read_text().splitlines()]
    keys = {"schema_version", "mode", "vehicle_id", "sensor_id", "channel", "axle_box", "rail", "run_id", "section",
            "chainage_start_m", "chainage_end_m", "time_start_utc", "time_end_utc", "speed_mean_mps",
            "segments_used", "segments_discarded", "bands_m", "levels_db", "quality"}
    for rec in records:
        assert keys <= rec.keys()
        assert rec["vehicle_id"] == "sim-tram" and rec["rail"] == "left" and rec["axle_box"] == "1L"
    schema_path = ROOT / "docs" / "summary.schema.json"
    if schema_path.exists():
        import jsonschema

        schema = json.loads(schema_path.read_text())
        cls = jsonschema.validators.validator_for(schema)
        cls.check_schema(schema)  # once: `jsonschema.validate` checks it again for every record
        validator = cls(schema)
        for rec in records:
            validator.validate(rec)
    topics: dict[str, int] = {}
    for p in (data / "raw").glob("*.mcap"):
        with open(p, "rb") as f:
            reader = make_reader(f)
            for _, channel, _ in reader.iter_messages():
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
    assert topics[rawlog.TOPIC_SUMMARY] == len(records)
    assert topics[rawlog.TOPIC_ACCEL] > 100 and topics[rawlog.TOPIC_NMEA] > 2000 and topics[rawlog.TOPIC_FIX] > 700
    assert topics[rawlog.TOPIC_METADATA] >= 1
