"""Issue 8's test: three days over one route, rough, rough, then ground; two passes a day both ways.

Each pass goes through the real chain: frequency-domain synthesis of the axle-box
acceleration (sim.freqdomain) -> int16 ADC blocks, GPS fixes with noise as NMEA text
(sim.gps) parsed by drivers.nmea -> edge.pipeline.Pipeline with the route
(edge.timeline + edge.route.RouteChainage + edge.route_sections + the derivation)
-> summary records -> `roughlog aggregate` (DuckDB) -> plots.

Set ROUGHLOG_EXAMPLES_DIR=docs/img to write the docs' example pictures from these runs.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import require_module

require_module("duckdb")
require_module("matplotlib")

from edge.depot.aggregate import AggregateConfig, aggregate_files, read_aggregate  # noqa: E402
from edge.core.derivation import DerivationConfig  # noqa: E402
from edge.core.pipeline import ChannelMeta, Pipeline, PipelineConfig, PipelineMeta  # noqa: E402
from edge.depot.plots import compare_records_with_truth, plot_compare, plot_spectrum, plot_track  # noqa: E402
from sim.run import write_truth_csv  # noqa: E402
from tests.across_days import (GROUND_DROP_DB, GROUND_FROM_M, GROUND_TO_M, SAMPLE_RATE_HZ,  # noqa: E402
                               build_route, make_pass, rail_profiles)

DAYS = ("2026-12-08", "2026-12-09", "2026-12-10")
# (direction, speed, hour UTC) of each day's two passes; speeds differ so that the
# receptance compensation and the wavelength translation are exercised.
PASSES = {"2026-12-08": (("increasing", 10.0, 8), ("decreasing", 12.5, 9)),
          "2026-12-09": (("increasing", 12.5, 8), ("decreasing", 10.0, 9)),
          "2026-12-10": (("increasing", 10.0, 8), ("decreasing", 12.5, 9))}


def utc_s(day: str, hour: int) -> float:
    return dt.datetime.fromisoformat(f"{day}T{hour:02d}:00:00+00:00").timestamp()


def run_pipeline(route, p, run_id: str) -> list[dict]:
    meta = PipelineMeta("T7", "acc-1", run_id, (ChannelMeta(0, "1L", "left"),))
    config = PipelineConfig(derivation=DerivationConfig(include_psd=True))
    pipeline = Pipeline(meta, SAMPLE_RATE_HZ, 1, config=config, route=route)
    items = sorted([(b.receive_monotonic_s, 0, b) for b in p.blocks]
                   + [(f.receive_monotonic_s, 1, f) for f in p.fixes], key=lambda t: (t[0], t[1]))
    records = []
    for _, kind, item in items:
        records += pipeline.push_block(item) if kind == 0 else pipeline.push_fix(item)
    return records + pipeline.flush()


@pytest.fixture(scope="module")
def days(tmp_path_factory):
    out = tmp_path_factory.mktemp("days")
    route = build_route()
    route_file = out / "route.geojson"
    route_file.write_text(json.dumps(route.to_geojson()))
    x, rough, ground = rail_profiles()
    files, records = [], {}
    for d, day in enumerate(DAYS):
        rail = ground if d == 2 else rough
        for k, (direction, speed, hour) in enumerate(PASSES[day]):
            p = make_pass(route, x, rail, direction, speed, utc_s(day, hour), seed=10 * d + k)
            run_id = f"{day}-{direction}"
            recs = run_pipeline(route, p, run_id)
            path = out / f"summaries-{run_id}.jsonl"
            path.write_text("".join(json.dumps(r) + "\n" for r in recs))
            files.append(path)
            records[(day, direction)] = recs
    truth_ground = out / "truth-ground.csv"
    write_truth_csv(truth_ground, x, ground)
    return {"dir": out, "files": files, "records": records, "route_file": route_file,
            "truth_ground": truth_ground, "x": x, "rough": rough, "ground": ground}


def full(rec) -> bool:
    return rec["segments_used"] == 10


def by_section(agg, kind="section"):
    out = {}
    for r in agg:
        if r["kind"] == kind:
            out[(r["period"], r["direction"], r["section"] if kind == "section" else r["rms_section"])] = r
    return out


def test_records_are_on_route_chainage_with_direction(days):
    require_module("jsonschema")
    import jsonschema

    schema = json.loads((Path(__file__).resolve().parent.parent / "docs" / "summary.schema.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    for (day, direction), recs in days["records"].items():
        for r in recs:
            validator.validate(r)
        assert recs, (day, direction)
        assert {r["chainage_ref"] for r in recs} == {"route"}
        assert {r["direction"] for r in recs} == {direction}
        assert all(r["chainage_start_m"] == 20.0 * r["section"] for r in recs)
        assert all(r["rail"] == "left" and r["time_start_utc"].startswith(day) for r in recs)
        # the same 24-section grid in both directions, most sections with all 10 segments
        assert {r["section"] for r in recs} == set(range(24))
        assert sum(full(r) for r in recs) >= 18, [r["segments_used"] for r in recs]


def test_aggregate_shows_the_drop_on_day_three_in_the_ground_sections(days):
    agg = aggregate_files(days["files"], AggregateConfig(by="day"), progress=False)
    sec = by_section(agg)
    inside = [k for k in range(24) if 20 * k >= GROUND_FROM_M and 20 * k + 22 <= GROUND_TO_M]
    outside = [k for k in range(24) if 20 * k + 22 <= GROUND_FROM_M - 1 or 20 * k >= GROUND_TO_M + 1]
    assert inside == [10, 11, 12, 13, 14]
    checked_inside = checked_outside = 0
    for k in range(24):
        d2, d3 = sec[(DAYS[1], None, k)], sec[(DAYS[2], None, k)]
        assert d2["n_passes"] == d3["n_passes"] == 2
        l2, l3 = (np.array(r["levels_db"], float) for r in (d2, d3))
        ok = np.isfinite(l2) & np.isfinite(l3) & (np.array(d2["n_valid"]) == 2) & (np.array(d3["n_valid"]) == 2)
        if k in inside and ok.sum() >= 15:
            drop = l2[ok] - l3[ok]
            # every band drops; on average by the grinding's 15 dB
            assert drop.min() > GROUND_DROP_DB - 5, (k, drop.round(1))
            assert abs(drop.mean() - GROUND_DROP_DB) < 1.5, (k, drop.round(1))
            checked_inside += 1
        if k in outside and ok.sum() >= 15:
            assert np.abs(l2[ok] - l3[ok]).max() < 1.5, (k, (l2 - l3).round(2))
            checked_outside += 1
    # outside: the sections where both passes of both days used all their segments
    assert checked_inside == 5 and checked_outside >= 10
    # the RMS acceleration per 50 m shows it too
    rms = by_section(agg, "rms")
    for b in (4, 5):  # 200-250 m and 250-300 m: ground
        assert rms[(DAYS[2], None, b)]["rms_accel_mps2"] < 0.35 * rms[(DAYS[1], None, b)]["rms_accel_mps2"]
    for b in (1, 2, 7, 8):
        ratio = rms[(DAYS[2], None, b)]["rms_accel_mps2"] / rms[(DAYS[1], None, b)]["rms_accel_mps2"]
        assert 0.9 < ratio < 1.1, (b, ratio)


def test_the_two_directions_agree_on_each_day(days):
    agg = aggregate_files(days["files"], AggregateConfig(by="day", split_direction=True), progress=False)
    sec = by_section(agg)
    for day in DAYS:
        inc, dec = [], []
        for k in range(24):
            a, b = sec.get((day, "increasing", k)), sec.get((day, "decreasing", k))
            if a is None or b is None or a["n_passes"] != 1:
                continue
            if not (a["n_valid"][0] == b["n_valid"][0] == 1):
                continue
            inc.append(np.array(a["levels_db"], float))
            dec.append(np.array(b["levels_db"], float))
        inc, dec = np.array(inc), np.array(dec)
        assert len(inc) >= 16
        both = np.isfinite(inc) & np.isfinite(dec)
        assert both.all(axis=0).sum() >= 15  # bands valid in both directions everywhere

        def ms(levels):
            return 10 * np.log10(np.nanmean(np.where(both, 10 ** (levels / 10), np.nan), axis=0))

        diff = ms(inc) - ms(dec)
        good = both.all(axis=0)
        assert np.abs(diff[good]).max() < 1.0, (day, diff.round(2))
        # section by section the two passes see the same rail: typically a few tenths of a dB
        per_section = np.abs(inc - dec)[both]
        assert np.median(per_section) < 0.5, np.median(per_section)


def test_plots_from_the_runs(days, tmp_path):
    out_dir = Path(os.environ.get("ROUGHLOG_EXAMPLES_DIR") or tmp_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    agg_path = tmp_path / "aggregate.jsonl"
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "aggregate", *map(str, days["files"]),
                           "--by", "day", "--out", str(agg_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    agg = read_aggregate(agg_path)
    # spectrum of one section of the first day's increasing pass (with its PSD)
    recs = days["records"][(DAYS[0], "increasing")]
    res = plot_spectrum(recs, out_dir / "spectrum-example.png", section=6, psd=True)
    rec6 = next(r for r in recs if r["section"] == 6)
    np.testing.assert_array_equal(res.series["levels"]["y"],
                                  [np.nan if v is None else v for v in rec6["levels_db"]])
    # the 0.1 m band (the corrugation) and the RMS along the line, one line per day
    res = plot_track(agg, out_dir / "track-band-0.1-example.png", band_m=0.1)
    assert [k for k in res.series if k.startswith("2026")] == list(DAYS)
    y2, y3 = res.series[DAYS[1]]["y"], res.series[DAYS[2]]["y"]
    x = res.series[DAYS[2]]["x"]
    zone = (x > GROUND_FROM_M + 12) & (x < GROUND_TO_M - 12)
    assert np.all(y2[zone] - y3[zone] > 10)
    res = plot_track(agg, out_dir / "track-rms-example.png", rms=True)
    assert len([k for k in res.series if k.startswith("2026")]) == 3
    # derived vs actual for the third day (ground rail), through roughlog compare's logic
    recs3 = days["records"][(DAYS[2], "increasing")]
    cmp_recs, actual = compare_records_with_truth(recs3, days["truth_ground"])
    res = plot_compare(cmp_recs, actual, out_dir / "compare-example.png")
    d = np.array([[np.nan if v is None else v for v in r["levels_db"]] for r in cmp_recs])
    a = np.array([[np.nan if v is None else v for v in row] for row in actual])
    np.testing.assert_allclose(res.series[f"difference section {cmp_recs[0]['section']}"]["y"], d[0] - a[0])
    for name in ("spectrum-example.png", "track-band-0.1-example.png", "track-rms-example.png",
                 "compare-example.png"):
        assert (out_dir / name).stat().st_size > 20_000
    # and the same through the CLI
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "plot", "compare",
                           str(days["files"][4]), str(days["truth_ground"]), "--out", str(tmp_path / "c.png")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "c.png").stat().st_size > 20_000


def test_replay_with_a_route_then_aggregate_and_plot_from_the_command_line(tmp_path):
    """The files way: raw MCAP -> roughlog replay --route -> roughlog aggregate -> roughlog plot."""
    from edge.formats.rawlog import ChannelInfo, RawWriter, RunMetadata
    from tests.across_days import SCALE_MPS2_PER_COUNT

    route = build_route()
    route_file = tmp_path / "route.geojson"
    route_file.write_text(json.dumps(route.to_geojson()))
    x, rough, _ = rail_profiles()
    summaries = []
    for k, (direction, speed) in enumerate((("increasing", 12.5), ("decreasing", 10.0))):
        p = make_pass(route, x, rough, direction, speed, utc_s(DAYS[0], 8 + k), seed=k)
        run_id = f"run-{direction}"
        meta = RunMetadata(SAMPLE_RATE_HZ, (SCALE_MPS2_PER_COUNT,), vehicle_id="T7", sensor_id="acc-1",
                           run_id=run_id, source="sim", channels=(ChannelInfo(0, "1L", "left"),))
        raw = tmp_path / f"{run_id}.mcap"
        items = sorted([(b.receive_monotonic_s, 0, b) for b in p.blocks]
                       + [(rx, 1, text) for rx, text in p.nmea_lines], key=lambda t: (t[0], t[1]))
        with RawWriter(raw, meta) as w:
            for rx, kind, item in items:
                t_ns = int(round(rx * 1e9))
                if kind == 0:
                    w.write_sample_block(item, t_ns)
                else:
                    w.write_nmea(item, t_ns, t_ns)
        out = tmp_path / run_id
        proc = subprocess.run([sys.executable, "-m", "edge.cli", "replay", str(raw), "--out", str(out),
                               "--route", str(route_file), "--no-progress"],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        recs = [json.loads(line) for line in (out / "summaries.jsonl").read_text().splitlines()]
        assert {r["chainage_ref"] for r in recs} == {"route"} and {r["direction"] for r in recs} == {direction}
        assert sum(r["segments_used"] == 10 for r in recs) >= 18
        summaries.append(out / "summaries.jsonl")
    agg = tmp_path / "agg.jsonl"
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "aggregate", *map(str, summaries),
                           "--split-direction", "--out", str(agg)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    recs = [r for r in read_aggregate(agg) if r["kind"] == "section"]
    assert {r["direction"] for r in recs} == {"increasing", "decreasing"}
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "plot", "track", str(agg), "--band", "0.1",
                           "--out", str(tmp_path / "t.png")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "t.png").stat().st_size > 20_000


def test_section_centres_are_on_the_route(days):
    from edge.core.route import Route

    route = Route.from_file(days["route_file"])
    for recs in days["records"].values():
        for r in recs:
            c, off = route.project(r["lat_deg"], r["lon_deg"])
            assert abs(float(c) - 0.5 * (r["chainage_start_m"] + r["chainage_end_m"])) < 0.01
            assert abs(float(off)) < 0.01
