"""Issue 17: replay reads the daemon's configuration, uses the recording's own vehicle-track
by default and says so, every record carries the parameters it was derived with, and a
mismatch between recording and configuration is a named warning."""

from __future__ import annotations

import json

import pytest

from edge.cli import main
from edge.depot.compare import truth_levels_db
from sim.run import read_truth_csv, write_scenario
from sim.scenario import Scenario

SOFT = {"foundation_stiffness_n_per_m2": 30e6, "wheel_mass_kg": 900.0}


@pytest.fixture(scope="module")
def soft_run(tmp_path_factory):
    """A short simulated run on a soft track with a light wheel (not Table 2)."""
    out = tmp_path_factory.mktemp("soft")
    s = Scenario.from_mapping({"roughness": {"length_m": 30.5}, "speed": {"profile": "constant", "speed_mps": 10.0},
                               "vehicle_track": SOFT, "acquisition": {"sample_rate_hz": 4096.0},
                               "simulation": {"lead_in_s": 4.5}})
    rep = write_scenario(s, out)
    return out, rep["lead_in_m"] + 5.0


def _section0(path, truth_csv):
    with open(path) as f:
        r = next(x for x in map(json.loads, f) if x["section"] == 0)
    d, z = read_truth_csv(truth_csv)
    truth, _ = truth_levels_db(d, z, r["chainage_start_m"], r["chainage_end_m"], r["bands_m"])
    # the bands whose statistical uncertainty is within the tolerance (edge.core.quality):
    # the 1 m and 0.8 m bands of a 22 m section hold about one line and are flagged
    flag = next((q for q in r["quality"] if q.startswith("uncertain-bands:")), "uncertain-bands:")
    uncertain = {float(b) for b in flag.split(":", 1)[1].split(",") if b}
    err = [lv - t for b, lv, t in zip(r["bands_m"], r["levels_db"], truth) if lv is not None and b not in uncertain]
    return r, err


def test_replay_uses_the_recordings_vehicle_track_and_says_so(soft_run, tmp_path, capsys):
    raw, origin = soft_run
    code = main(["replay", str(raw / "raw.mcap"), "--out", str(tmp_path), "--section-origin-m", str(origin),
                 "--no-progress"])
    out = capsys.readouterr()
    assert code == 0
    assert "vehicle-track: recording (extra.scenario.vehicle_track)" in out.out
    assert "warning" not in out.err
    r, err = _section0(tmp_path / "summaries.jsonl", raw / "truth.csv")
    assert r["vehicle_track"]["wheel_mass_kg"] == 900.0
    assert r["vehicle_track"]["foundation_stiffness_n_per_m2"] == 30e6
    assert len(err) >= 13 and max(abs(e) for e in err) <= 1.0


def test_daemon_config_vehicle_track_is_used_with_a_named_mismatch_warning(soft_run, tmp_path, capsys):
    raw, origin = soft_run
    conf = tmp_path / "roughlog.toml"
    conf.write_text("[vehicle_track]\nwheel_mass_kg = 1750.0\n[derivation]\nv_min_mps = 3.0\n")
    code = main(["replay", str(raw / "raw.mcap"), "--out", str(tmp_path), "--section-origin-m", str(origin),
                 "--no-progress", "--config", str(conf), "--json"])
    out = capsys.readouterr()
    assert code == 0
    doc = json.loads(out.out)
    assert doc["vehicle_track_sources"] == [f"{conf} [vehicle_track]"]
    assert len(doc["warnings"]) == 1 and "vehicle-track-mismatch" in doc["warnings"][0]
    assert "wheel_mass_kg 1750 (configuration) vs 900 (recording)" in doc["warnings"][0]
    assert "vehicle-track-mismatch" in out.err
    r, err = _section0(tmp_path / "summaries.jsonl", raw / "truth.csv")
    assert r["vehicle_track"]["wheel_mass_kg"] == 1750.0  # what it was derived with, not the recording's
    assert max(abs(e) for e in err) > 3.0  # the wrong track shows in the levels


def test_replay_refuses_what_the_daemon_refuses(soft_run, tmp_path, capsys):
    """One format: the table the daemon rejects ([derivation.vehicle_track]) is rejected by replay, by name."""
    raw, _ = soft_run
    conf = tmp_path / "old.toml"
    conf.write_text("[derivation.vehicle_track]\nwheel_mass_kg = 900.0\n")
    code = main(["replay", str(raw / "raw.mcap"), "--out", str(tmp_path), "--no-progress", "--config", str(conf)])
    err = capsys.readouterr().err
    assert code == 2
    assert "derivation.vehicle_track: unknown key" in err


def test_set_vehicle_track_key(soft_run, tmp_path, capsys):
    raw, origin = soft_run
    code = main(["replay", str(raw / "raw.mcap"), "--out", str(tmp_path), "--section-origin-m", str(origin),
                 "--no-progress", "--set", "vehicle_track.wheel_mass_kg=900.0",
                 "--set", "vehicle_track.foundation_stiffness_n_per_m2=30e6"])
    out = capsys.readouterr()
    assert code == 0 and "warning" not in out.err  # the same values as the recording's: no mismatch
    assert "vehicle-track: --set vehicle_track.*" in out.out


def test_simulated_file_timestamps_are_on_one_clock(soft_run):
    """The metadata message of a simulated file is stamped on the scenario's clock, like its data
    (it was the host's: a year apart)."""
    from mcap.reader import make_reader

    raw, _ = soft_run
    times: dict[str, list[int]] = {}
    with open(raw / "raw.mcap", "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            times.setdefault(channel.topic, []).append(message.log_time)
    meta_t = times["/roughlog/metadata"][0]
    first_data = min(times["/roughlog/accel"][0], times["/roughlog/gps/nmea"][0])
    assert 0 <= first_data - meta_t < 10 * 10**9  # the run's start, seconds before its first data
