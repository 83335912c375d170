"""Simulated runs: chunk stitching, lead-in, the raw file they write, and sim -> replay -> compare end to end."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from edge.formats import rawlog
from edge.depot.compare import truth_levels_db
from edge.commands.replay import replay_files
from edge.core.pipeline import PipelineConfig
from sim.run import read_truth_csv, simulate_scenario, write_scenario
from sim.scenario import Scenario, load_scenario


def _short(**tables) -> Scenario:
    base = {"roughness": {"length_m": 12.0}, "acquisition": {"latency_s": 0.0}, "gps": {"latency_s": 0.0}}
    base.update(tables)
    return Scenario.from_mapping(base)


@pytest.mark.parametrize("speed", [
    {"profile": "constant", "speed_mps": 10.0},
    {"profile": "acceleration", "v0_mps": 3.0, "accel_mps2": 1.6},
])
def test_chunked_simulation_equals_one_piece(speed):
    s = _short(speed=speed, roughness={"length_m": 8.0})
    whole = simulate_scenario(s, chunk_s=100.0)
    parts = simulate_scenario(s, chunk_s=0.3 if speed["profile"] == "constant" else 1.0)
    ref = np.sqrt(np.mean(whole.accel_mps2**2))
    assert whole.accel_mps2.shape == parts.accel_mps2.shape
    # the start transient of each chunk's model has died out within the warm-up
    assert np.max(np.abs(parts.accel_mps2 - whole.accel_mps2)) < 1e-6 * ref
    np.testing.assert_array_equal(parts.counts, whole.counts)
    np.testing.assert_allclose(parts.position_m, whole.position_m, atol=1e-9)


def test_lead_in_is_silent_and_shifts_the_run():
    plain = simulate_scenario(_short())
    lead = simulate_scenario(_short(simulation={"lead_in_s": 0.5}))
    n = 5000
    assert lead.lead_in_m == pytest.approx(5.0)
    assert np.all(lead.counts[:n] == 0) and np.all(lead.accel_mps2[:n] == 0)
    np.testing.assert_allclose(lead.accel_mps2[n:], plain.accel_mps2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lead.position_m[n:], plain.position_m + 5.0, atol=1e-9)
    # the truth is on one uniform grid: zeros over the lead-in, then the same profile 5 m on
    d = lead.truth_distance_m
    assert np.allclose(np.diff(d), d[1] - d[0])
    i = np.searchsorted(d, 5.0 + 3.0)
    j = np.searchsorted(plain.truth_distance_m, 3.0)
    assert lead.truth_roughness_m[i] == plain.truth_roughness_m[j]
    assert lead.gps.fixes[5].true_chainage_m == pytest.approx(5.0)


def test_raw_file_holds_the_run(tmp_path):
    s = _short(acquisition={"block_samples": 300, "clock_error_ppm": 50.0, "counter_start": 70000,
                            "channels": [{"axle_box": "1L", "rail": "left"}, {"axle_box": "1R", "rail": "right"}],
                            "noise_density_mps2_per_rthz": 1e-3})
    report = write_scenario(s, tmp_path)
    run = simulate_scenario(s)
    reader = rawlog.RawReader(tmp_path / "raw.mcap")
    items = list(reader)
    assert not reader.torn
    meta = items[0]
    assert meta.source == "sim" and meta.n_channels == 2 and meta.channels[1].rail == "right"
    assert meta.scale_mps2_per_count[0] == pytest.approx(run.scale_mps2_per_count)
    assert meta.extra["scenario"]["acquisition"]["clock_error_ppm"] == 50.0
    blocks = [x for x in items if isinstance(x, rawlog.AccelBlock)]
    counts = np.concatenate([b.counts for b in blocks])
    np.testing.assert_array_equal(counts, run.counts)
    assert [b.first_counter for b in blocks] == [70000 + 300 * i for i in range(len(blocks))]
    assert report["samples"] == len(run.counts)
    # receive times: the ADC's true rate (50 ppm fast) between blocks
    mono = np.array([b.receive_monotonic_ns for b in blocks[:-1]]) * 1e-9
    rate = 300 / np.mean(np.diff(mono))
    assert rate == pytest.approx(10000.0 * (1 + 50e-6), rel=1e-7)
    nmea = [x for x in items if isinstance(x, rawlog.NmeaMessage)]
    fixes = [x for x in items if isinstance(x, rawlog.FixMessage)]
    assert len(nmea) == 3 * len(fixes) == 3 * report["fixes"]
    # in reception order: a fix's NMEA lines come before the accel blocks received after them
    t = [x.log_time_ns for x in items[1:] if not isinstance(x, rawlog.FixMessage)]
    assert t == sorted(t)
    d, r = read_truth_csv(tmp_path / "truth.csv")
    np.testing.assert_allclose(d, run.truth_distance_m, atol=1e-6)
    np.testing.assert_allclose(r, run.truth_roughness_m, rtol=1e-8, atol=1e-18)


def test_truth_levels_of_a_pure_sine_are_its_closed_form():
    """An independent check of compare's Welch: a sine of amplitude A at a band centre has band level 20 lg(A/sqrt2 / 1 um)."""
    dx = 0.0005
    x = np.arange(0, 30.0, dx)
    amp = 50e-6
    r = amp * np.sin(2 * np.pi * x / 0.1)
    levels, used = truth_levels_db(x, r, 5.0, 27.0, [0.125, 0.1, 0.08])
    assert used == 10
    assert levels[1] == pytest.approx(20 * np.log10(amp / np.sqrt(2) / 1e-6), abs=0.05)  # 30.97 dB
    assert levels[0] < levels[1] - 20 and levels[2] < levels[1] - 20


def test_sim_replay_compare_end_to_end_with_the_real_commands(tmp_path):
    """The console script, as a user runs it: the paper's scenario, the 22 m section from 5 m, within +-1 dB."""
    out = tmp_path / "run"
    roughlog = [sys.executable, "-c", "import sys; from edge.cli import main; sys.exit(main())"]
    subprocess.run(roughlog + ["sim", "--out", str(out)], check=True, capture_output=True, text=True)
    meta = rawlog.read_metadata(out / "raw.mcap")
    origin = meta.extra["lead_in_m"] + 5.0
    subprocess.run(roughlog + ["replay", str(out / "raw.mcap"), "--out", str(out), "--section-origin-m", str(origin)],
                   check=True, capture_output=True, text=True)
    res = subprocess.run(roughlog + ["compare", str(out / "summaries.jsonl"), str(out / "truth.csv"), "--json",
                                     "--min-segments", "10"], check=True, capture_output=True, text=True)
    doc = json.loads(res.stdout)
    sec = [s for s in doc["sections"] if s["section"] == 0]
    assert len(sec) == 1 and sec[0]["chainage_start_m"] == pytest.approx(origin) and sec[0]["comparable"]
    assert sec[0]["segments_used"] == 10
    errors = [e for e in sec[0]["error_db"] if e is not None]
    assert len(errors) == 18  # every band 1 m .. 20 mm valid at 10 m/s and 10 kHz
    assert max(abs(e) for e in errors) <= 1.0
    rec = [json.loads(line) for line in open(out / "summaries.jsonl")]
    r0 = [r for r in rec if r["section"] == 0][0]
    assert r0["vehicle_id"] == "sim-tram" and r0["rail"] == "left" and r0["time_start_utc"].endswith("Z")
    assert r0["lat_deg"] == pytest.approx(52.2053, abs=1e-3) and r0["speed_mean_mps"] == pytest.approx(10.0, rel=1e-3)


def test_replay_of_a_torn_recording(tmp_path):
    write_scenario(load_scenario("paper"), tmp_path)
    raw = (tmp_path / "raw.mcap").read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(raw[: int(len(raw) * 0.8)])
    full = list(replay_files([str(tmp_path / "raw.mcap")], PipelineConfig()))
    from edge.commands.replay import ReplayReport

    report = ReplayReport()
    cut = list(replay_files([str(torn)], PipelineConfig(), report=report))
    assert report.torn_files == 1 and 0 < report.blocks
    # what the torn file still holds gives the same sections, up to where it was cut
    assert 0 < len(cut) <= len(full)
    done = {r["section"]: r for r in full}
    same = [r for r in cut if r["segments_used"] == done[r["section"]]["segments_used"]]
    assert same
    for r in same:
        a = np.array([np.nan if v is None else v for v in r["levels_db"]])
        b = np.array([np.nan if v is None else v for v in done[r["section"]]["levels_db"]])
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def test_replay_continues_a_rotated_series(tmp_path):
    """A run split over two files (as edge.storage rotates them) replays to the same records as one file."""
    import dataclasses

    write_scenario(load_scenario("paper"), tmp_path)
    items = list(rawlog.RawReader(tmp_path / "raw.mcap"))
    meta, body = items[0], items[1:]
    half = len(body) // 2
    paths = []
    for i, part in enumerate((body[:half], body[half:])):
        p = tmp_path / f"part{i}.mcap"
        with rawlog.RawWriter(p, dataclasses.replace(meta, file_index=i)) as w:
            for x in part:
                if isinstance(x, rawlog.AccelBlock):
                    w.write_accel(x.first_counter, x.counts, x.receive_monotonic_ns, x.log_time_ns)
                elif isinstance(x, rawlog.NmeaMessage):
                    w.write_nmea(x.text, x.receive_monotonic_ns, x.log_time_ns)
        paths.append(str(p))
    one = list(replay_files([str(tmp_path / "raw.mcap")]))
    two = list(replay_files(paths))
    assert [r["section"] for r in two] == [r["section"] for r in one] and len(one) >= 3
    for a, b in zip(one, two):
        assert a["segments_used"] == b["segments_used"]
        np.testing.assert_allclose(np.array(a["levels_db"], dtype=float), np.array(b["levels_db"], dtype=float),
                                   rtol=0, atol=1e-9)


def test_sim_to_an_unwritable_place_is_said_not_a_traceback(tmp_path, capsys):
    from edge.cli import main

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory\n")
    assert main(["sim", "--out", str(blocker / "run"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("roughlog sim: cannot write") and "a-file" in err and "Traceback" not in err


def test_replay_to_an_unwritable_place_is_said_not_a_traceback(tmp_path, capsys):
    from edge.cli import main

    write_scenario(load_scenario("paper"), tmp_path / "run")
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory\n")
    assert main(["replay", str(tmp_path / "run" / "raw.mcap"), "--out", str(blocker / "out"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("roughlog replay: cannot write") and "Traceback" not in err
