"""The query layer (edge/depot/query.py): DuckDB and Spark (local[2]) give the same
aggregates over a dataset of several vehicles and days (to 1e-9 dB), and both equal
the mean-square averages computed here with numpy from the records as generated, and
`roughlog aggregate` over the uploaded files themselves (docs/depot.md)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from edge.depot.aggregate import AggregateConfig, aggregate_files
from edge.depot.dataset import ingest
from edge.depot.query import DayRange, open_engine
from sim.fleet import FleetSpec, fleet_day_records, write_upload_tree

from conftest import require_module, require_tool

ROOT = Path(__file__).resolve().parents[1]
SPEC = FleetSpec(vehicles=3, days=3, sections=10, passes=2, channels=2, null_fraction=0.05)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    require_module("pyarrow")
    require_module("duckdb")
    tmp = tmp_path_factory.mktemp("fleet")
    files = write_upload_tree(tmp / "up", SPEC)
    ingest(tmp / "up", tmp / "ds")
    return tmp / "ds", files


@pytest.fixture(scope="module")
def spark():
    require_module("pyspark")
    require_tool("java")
    engine = open_engine("spark", master="local[2]", conf={
        # a small dataset: the JVM's start and the first plan cost more than the data, so
        # a quick JIT, no code generation (expressions interpreted: the first query in
        # about half the time), no adaptive re-planning; the results are the same
        "spark.sql.shuffle.partitions": "2", "spark.sql.codegen.wholeStage": "false",
        "spark.sql.codegen.factoryMode": "NO_CODEGEN",
        "spark.sql.adaptive.enabled": "false", "spark.driver.memory": "512m",
        "spark.driver.extraJavaOptions": "-XX:TieredStopAtLevel=1 -XX:+UseSerialGC"})
    yield engine
    engine.close()


def _key(r: dict) -> tuple:
    if r["kind"] == "section":
        return ("section", r["period"], r["mode"], r["rail"], r["direction"], r["section"])
    return ("rms", r["period"], r["rail"], r["direction"], r["rms_section"])


def _assert_same(a: list[dict], b: list[dict], tol: float = 1e-9) -> None:
    """Same records (matched by key), integers and strings equal, numbers to `tol`."""
    ka, kb = {_key(r): r for r in a}, {_key(r): r for r in b}
    assert len(ka) == len(a) and set(ka) == set(kb)

    def same(x, y, where):
        if isinstance(x, list):
            assert isinstance(y, list) and len(x) == len(y), where
            for i, (u, v) in enumerate(zip(x, y)):
                same(u, v, f"{where}[{i}]")
        elif isinstance(x, float) or isinstance(y, float):
            assert x is not None and y is not None, where
            assert abs(x - y) <= tol * max(1.0, abs(x)), (where, x, y)
        else:
            assert x == y, (where, x, y)

    for k, r in ka.items():
        assert set(r) == set(kb[k]), k
        for name in r:
            same(r[name], kb[k][name], (k, name))


def test_duckdb_equals_numpy_and_aggregate(fleet):
    """Per (day, rail, section, band): L = 10 lg(mean 10^(L_i/10)) over the valid passes,
    computed here from the generated records; and `roughlog aggregate` over the files."""
    ds, files = fleet
    with open_engine("duckdb") as duck:
        got = duck.aggregate(ds)
    groups: dict[tuple, list[list]] = defaultdict(list)
    for v in range(SPEC.vehicles):
        for d in range(SPEC.days):
            for rec in fleet_day_records(SPEC, v, d):
                groups[(SPEC.day(d), rec["rail"], rec["section"])].append(rec["levels_db"])
    sections = {(r["period"], r["rail"], r["section"]): r for r in got if r["kind"] == "section"}
    assert set(sections) == set(groups)
    for k, levels in groups.items():
        arr = np.array([[np.nan if x is None else x for x in row] for row in levels])
        for i in range(arr.shape[1]):
            col = arr[:, i][np.isfinite(arr[:, i])]
            want = 10 * math.log10(np.mean(10 ** (col / 10))) if col.size else None
            have = sections[k]["levels_db"][i]
            assert (want is None and have is None) or abs(have - want) < 1e-9, (k, i, have, want)
            assert sections[k]["n_valid"][i] == col.size
    # the same SQL over the same records: equal but for the order of floating-point sums
    _assert_same(got, aggregate_files(files, progress=False), tol=1e-12)


def test_spark_equals_duckdb(fleet, spark):
    """By day over the fleet (3 vehicles x 3 days); the calibrated case (by ISO week, the
    directions apart, 30 m RMS sections) is in test_calibration_over_the_dataset_both_engines."""
    ds, _ = fleet
    with open_engine("duckdb") as duck:
        a = duck.aggregate(ds)
    b = spark.aggregate(ds)
    assert len(a) > 0
    _assert_same(a, b, tol=1e-9)


def test_day_range_reads_only_those_days(fleet):
    ds, _ = fleet
    with open_engine("duckdb") as duck:
        recs = duck.aggregate(ds, days=DayRange(SPEC.day(1), SPEC.day(2)))
        assert {r["period"] for r in recs} == {SPEC.day(1), SPEC.day(2)}
        per_day = SPEC.vehicles * SPEC.passes * SPEC.sections * SPEC.channels
        assert duck.count(ds, DayRange(SPEC.day(2))) == per_day
    with pytest.raises(ValueError, match="after"):
        DayRange(SPEC.day(2), SPEC.day(1))
    with pytest.raises(ValueError, match="YYYY-MM-DD"):
        DayRange("2026-12-7'")


def test_depot_aggregate_command(fleet, tmp_path):
    ds, files = fleet
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "agg.jsonl"
    run = subprocess.run([sys.executable, "-m", "edge.cli", "depot", "aggregate", "--dataset", str(ds),
                          "--by", "week", "--out", str(out)], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    got = [json.loads(line) for line in out.read_text().splitlines()]
    _assert_same(got, aggregate_files(files, AggregateConfig(by="week"), progress=False), tol=1e-12)
    bad = subprocess.run([sys.executable, "-m", "edge.cli", "depot", "aggregate", "--dataset", str(tmp_path)],
                         env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no dataset here" in bad.stderr


def _doc_sql(engine: str, dataset: Path) -> list[str]:
    """The analyst's statements for `engine` in docs/depot.md, on `dataset`."""
    text = (ROOT / "docs" / "depot.md").read_text()
    blocks = [b.split("```", 1)[0] for b in text.split("```sql\n")[1:]]
    block = next(b for b in blocks if b.startswith(f"-- analyst: {engine}\n"))
    block = block.replace("/srv/roughlog-dataset", str(dataset))
    return [s.strip() for s in block.split(";\n") if s.strip()]


def test_docs_analyst_queries_run_without_project_code(fleet, spark):
    """docs/depot.md's DuckDB and Spark SQL, as printed there, give the sections over the
    limit at 0.1 m that the query layer gives."""
    import duckdb

    ds, _ = fleet
    duck_rows = duckdb.sql(_doc_sql("duckdb", ds)[-1]).fetchall()
    stmts = _doc_sql("spark", ds)
    for s in stmts[:-1]:
        spark.session.sql(s)
    spark_rows = [tuple(r) for r in spark.session.sql(stmts[-1]).collect()]
    with open_engine("duckdb") as duck:
        layer = duck.sections(ds)
    i01 = layer[0]["bands_m"].index(0.1)
    want = {(r["period"], r["rail"], r["section"]): (r["levels_db"][i01], r["n_valid"][i01]) for r in layer
            if r["levels_db"][i01] is not None and r["levels_db"][i01] > r["limit_db"][i01]}
    assert len(want) > 0
    for rows in (duck_rows, spark_rows):
        got = {(str(day), rail, section): (level, passes) for day, rail, section, _, level, _, passes in rows}
        assert set(got) == set(want)
        for k, (level, passes) in got.items():
            assert abs(level - want[k][0]) < 1e-9 and passes == want[k][1], k


@pytest.fixture(scope="module")
def calibrated_fleet(tmp_path_factory):
    """Schema-2 records (the calibration payload, with the wheel's synchronous average) of
    passes at four speeds over slab track with a wheel 2.136 m round on it (sim.freqdomain
    through the true track's H, the real derivation), uploaded by two trams on two days,
    ingested; and the calibration `roughlog calibrate` fits to them (stretch and wheel)."""
    from edge.core.derivation import DerivationConfig, derive_sections
    from edge.core.params import VehicleTrack
    from edge.depot.calibration import calibrate
    from sim.freqdomain import constant_speed_record, random_profile
    from tests.test_depot_calibration import WHEEL_C_M, _wheel_profile

    require_module("pyarrow")
    tmp = tmp_path_factory.mktemp("calibrated")
    base = VehicleTrack()
    truth = VehicleTrack(**{**base.__dict__, "foundation_stiffness_n_per_m2": 300e6})
    x, r = random_profile(length_m=200.0, dx_m=0.001, seed=3)
    cfg = DerivationConfig(calibration_data=True, wheel_circumference_m=WHEEL_C_M)
    recs = []
    for run, v in enumerate((6.0, 9.0, 12.0, 16.0)):
        w, _, _ = _wheel_profile(x, phase_m=0.37 * run, level=0.5e-6)
        rec = constant_speed_record(x, r + w, v, 4000.0, params=truth, pad_m=5.0, drop_above_nyquist=True)
        for s in derive_sections(rec.accel_mps2, 4000.0, rec.position_m, cfg):
            if s.segments_used == 10 and s.chainage_start_m >= 60.0 and s.chainage_end_m <= 195.0:
                recs.append(json.loads(json.dumps(s.record(run_id=f"run{run}-{v}", sensor_id="A1"))))
    assert recs and all(r["schema_version"] == 3 and r["calibration"].get("wheel") for r in recs)
    files = []
    for vehicle, day in (("T000", "2026-12-07"), ("T001", "2026-12-08")):
        path = tmp / "up" / vehicle / day / "summaries.jsonl"
        path.parent.mkdir(parents=True)
        # the two trams run the line in opposite directions: their wheels meet the rail
        # at other angles (combine_passes: the cross terms of the two are independent)
        path.write_text("".join(json.dumps(dict(r, chainage_ref="route", vehicle_id=vehicle,
                                                direction="up" if vehicle == "T000" else "down",
                                                time_start_utc=f"{day}T08:{n:02d}:00.000Z")) + "\n"
                                for n, r in enumerate(recs)))
        files.append(path)
    ingest(tmp / "up", tmp / "ds")
    stretches, _ = calibrate([dict(r, chainage_ref="route", vehicle_id=vehicle)
                              for vehicle in ("T000", "T001") for r in recs])
    assert {s["kind"] for s in stretches} == {"stretch", "wheel"}
    cal = tmp / "calibration.jsonl"
    cal.write_text("".join(json.dumps(s) + "\n" for s in stretches))
    return tmp / "ds", files, cal


def test_calibration_over_the_dataset_both_engines(calibrated_fleet, spark):
    """--calibration over the dataset: DuckDB equals `roughlog aggregate --calibration` over
    the uploaded files, Spark equals DuckDB to 1e-9 dB (by ISO week, both directions
    together, 30 m RMS sections), the levels did change, and they include the rail
    published only from the combination of a group's passes (combine_passes)."""
    ds, files, cal = calibrated_fleet
    config = AggregateConfig(by="week", split_direction=False, rms_section_m=30.0)
    with open_engine("duckdb") as duck:
        plain = duck.aggregate(ds, config)
        got = duck.aggregate(ds, config, calibration=cal)
    _assert_same(got, aggregate_files(files, config, progress=False, calibration=cal), tol=1e-12)
    _assert_same(got, spark.aggregate(ds, config, calibration=cal), tol=1e-9)
    secs = [r for r in got if r["kind"] == "section"]
    assert secs and all(r["track"] and r["track"]["foundation_stiffness_n_per_m2"] > 200e6 for r in secs)
    assert {r["period"] for r in got} == {"2026-W50"}
    before = {(r["direction"], r["section"]): r["levels_db"] for r in plain if r["kind"] == "section"}
    moved = [abs(a - b) for r in secs for a, b in zip(r["levels_db"], before[(r["direction"], r["section"])])
             if a is not None and b is not None]
    assert max(moved) > 3.0  # the default track's levels were off by several dB on slab track
    # the equalities above include combine_passes (the rail without the wheel published
    # where a group's passes make it sure enough): here it publishes bands that no single
    # pass could, so an engine that skipped it would differ
    from edge.depot.aggregate import pass_group_key, read_summaries
    from edge.depot.calibration import calibrate_records, combine_passes, read_calibration

    each = calibrate_records(read_summaries(files), read_calibration(cal))
    combined = combine_passes(each, key=pass_group_key(config))
    rescued = sum(a is None and b is not None for r, c in zip(each, combined)
                  for a, b in zip(r["levels_db"], c["levels_db"]))
    assert rescued > 0
