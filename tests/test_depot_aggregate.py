"""edge.aggregate / roughlog aggregate: the DuckDB query against an independent numpy computation."""

from __future__ import annotations

import builtins
import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import require_module

require_module("duckdb")

from edge.depot.aggregate import (RMS_SQL, SECTION_SQL, AggregateConfig, AggregateError,  # noqa: E402
                            aggregate_files, import_duckdb, read_aggregate, write_jsonl)

DOCS = Path(__file__).resolve().parent.parent / "docs"
BANDS = [1.0, 0.8, 0.63, 0.5, 0.4]
LIMITS = [None, None, None, None, 17.1]


def record(day, section, run_id, direction, levels, rms, rail="left", channel=0, hour=8,
           chainage_ref="route", vehicle="T7", mode="paper"):
    lim = [None if lv is None or lm is None else lv - lm for lv, lm in zip(levels, LIMITS)]
    return {
        "schema_version": 1, "mode": mode, "vehicle_id": vehicle, "sensor_id": f"acc{channel}",
        "channel": channel, "axle_box": "1L", "rail": rail, "run_id": run_id, "section": section,
        "chainage_start_m": 20.0 * section, "chainage_end_m": 20.0 * section + 22.0,
        "chainage_ref": chainage_ref, "direction": direction,
        "time_start_utc": f"{day}T{hour:02d}:00:00.000Z", "time_end_utc": f"{day}T{hour:02d}:00:03.000Z",
        "lat_deg": 52.2, "lon_deg": 0.12, "speed_min_mps": 7.0, "speed_mean_mps": 8.0, "speed_max_mps": 9.0,
        "segments_used": 10, "segments_discarded": {"low-speed": 0}, "bands_m": BANDS, "levels_db": levels,
        "limit_db": LIMITS, "exceedance_db": lim, "rms_accel_mps2": rms, "quality": [],
        "psd": {"kappa_cpm": [0.25, 0.5], "roughness_m2_per_cpm": [1e-12, 2e-12]},
    }


def write(path: Path, records, tail: str = "") -> Path:
    with open(path, "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
        f.write(tail)
    return path


@pytest.fixture
def random_records():
    rng = np.random.default_rng(7)
    recs = []
    for day in ("2026-12-09", "2026-12-10"):
        for p, direction in enumerate(("increasing", "decreasing", "increasing")):
            for rail, channel in (("left", 0), ("right", 1)):
                for s in range(6):
                    levels = [None if rng.random() < 0.2 else float(rng.normal(5, 4)) for _ in BANDS]
                    recs.append(record(day, s, f"{day}-run{p}", direction, levels,
                                       float(rng.uniform(0.5, 3.0)), rail, channel, hour=6 + p))
    return recs


def expected_sections(recs, split_direction):
    groups = defaultdict(list)
    for r in recs:
        key = (r["time_start_utc"][:10], r["rail"], r["direction"] if split_direction else None, r["section"])
        groups[key].append(r)
    out = {}
    for key, rs in groups.items():
        lv = np.array([[np.nan if v is None else v for v in r["levels_db"]] for r in rs])
        per_band = []
        for b in range(lv.shape[1]):
            x = lv[:, b][np.isfinite(lv[:, b])]
            if x.size == 0:
                per_band.append((None, 0, None, None, None))
                continue
            mean_db = 10 * math.log10(np.mean(10 ** (x / 10)))
            std = float(np.std(x, ddof=1)) if x.size > 1 else None
            per_band.append((mean_db, x.size, std, float(x.min()), float(x.max())))
        out[key] = (len(rs), per_band)
    return out


def approx_list(actual, expected, tol=1e-9):
    assert len(actual) == len(expected)
    for a, e in zip(actual, expected):
        if e is None:
            assert a is None
        else:
            assert a == pytest.approx(e, abs=tol)


@pytest.mark.parametrize("split_direction", [False, True])
def test_band_averages_match_an_independent_computation(tmp_path, random_records, split_direction):
    path = write(tmp_path / "s.jsonl", random_records)
    out = aggregate_files([path], AggregateConfig(split_direction=split_direction), progress=False)
    sections = [r for r in out if r["kind"] == "section"]
    expected = expected_sections(random_records, split_direction)
    assert len(sections) == len(expected)
    for r in sections:
        n, per_band = expected[(r["period"], r["rail"], r["direction"], r["section"])]
        assert r["n_passes"] == n
        assert r["bands_m"] == BANDS
        approx_list(r["levels_db"], [b[0] for b in per_band])
        assert r["n_valid"] == [b[1] for b in per_band]
        approx_list(r["std_db"], [b[2] for b in per_band])
        approx_list(r["min_db"], [b[3] for b in per_band])
        approx_list(r["max_db"], [b[4] for b in per_band])
        approx_list(r["exceedance_db"], [None if m is None or lm is None else m - lm
                                         for m, lm in zip(r["levels_db"], LIMITS)])
        assert r["chainage_start_m"] == 20.0 * r["section"]
        assert r["vehicles"] == ["T7"]


def test_mean_square_average_closed_form(tmp_path):
    # 0 dB and 10 dB: mean square (1 + 10)/2 = 5.5 -> 7.4036 dB, not the 5 dB of a dB mean.
    recs = [record("2026-12-10", 0, "a", "increasing", [0.0, None, 3.0, 3.0, 3.0], 1.0),
            record("2026-12-10", 0, "b", "decreasing", [10.0, None, 3.0, 3.0, 3.0], 2.0)]
    out = aggregate_files([write(tmp_path / "s.jsonl", recs)], progress=False)
    sec = out[0]
    assert sec["levels_db"][0] == pytest.approx(10 * math.log10(5.5))
    assert sec["levels_db"][1] is None and sec["n_valid"][1] == 0
    assert sec["std_db"][0] == pytest.approx(math.sqrt(50.0))
    assert sec["levels_db"][2] == pytest.approx(3.0)


def test_rms_sections_match_an_independent_computation(tmp_path, random_records):
    path = write(tmp_path / "s.jsonl", random_records)
    for length_m in (50.0, 30.0):
        out = aggregate_files([path], AggregateConfig(rms_section_m=length_m), progress=False)
        rms = [r for r in out if r["kind"] == "rms"]
        passes = defaultdict(list)
        for r in random_records:
            centre = 0.5 * (r["chainage_start_m"] + r["chainage_end_m"])
            key = (r["time_start_utc"][:10], r["rail"], int(centre // length_m))
            passes[key + (r["run_id"], r["channel"], r["direction"])].append(r["rms_accel_mps2"] ** 2)
        groups = defaultdict(list)
        for key, ms in passes.items():
            groups[key[:3]].append(np.mean(ms))
        assert len(rms) == len(groups)
        for r in rms:
            ms = groups[(r["period"], r["rail"], r["rms_section"])]
            assert r["n_passes"] == len(ms)
            assert r["rms_accel_mps2"] == pytest.approx(math.sqrt(np.mean(ms)))
            assert r["rms_min_mps2"] == pytest.approx(math.sqrt(min(ms)))
            assert r["rms_max_mps2"] == pytest.approx(math.sqrt(max(ms)))
            assert r["chainage_start_m"] == pytest.approx(r["rms_section"] * length_m)
            assert r["chainage_end_m"] - r["chainage_start_m"] == pytest.approx(length_m)


def test_days_and_iso_weeks_are_utc(tmp_path):
    lv = [1.0] * 5
    recs = [record("2026-12-13", 0, "sun", "increasing", lv, 1.0, hour=23),   # Sunday, ISO week 50
            record("2026-12-14", 0, "mon", "increasing", lv, 1.0, hour=0),    # Monday, ISO week 51
            record("2026-12-10", 0, "thu", "increasing", lv, 1.0, hour=12)]   # Thursday, week 50
    path = write(tmp_path / "s.jsonl", recs)
    days = [r for r in aggregate_files([path], progress=False) if r["kind"] == "section"]
    assert [r["period"] for r in days] == ["2026-12-10", "2026-12-13", "2026-12-14"]
    weeks = [r for r in aggregate_files([path], AggregateConfig(by="week"), progress=False)
             if r["kind"] == "section"]
    assert [(r["period"], r["period_start"], r["n_passes"]) for r in weeks] == [
        ("2026-W50", "2026-12-07", 2), ("2026-W51", "2026-12-14", 1)]


def test_output_validates_against_the_schema(tmp_path, random_records):
    require_module("jsonschema")
    import jsonschema

    schema = json.loads((DOCS / "aggregate.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    out = aggregate_files([write(tmp_path / "s.jsonl", random_records)],
                          AggregateConfig(by="week", split_direction=True), progress=False)
    assert {r["kind"] for r in out} == {"section", "rms"}
    for r in out:
        validator.validate(json.loads(json.dumps(r)))
    bad = dict(out[0], unexpected=1)
    assert not validator.is_valid(bad)


def test_torn_last_line_is_skipped_with_its_line_number(tmp_path, random_records):
    path = write(tmp_path / "s.jsonl", random_records[:4], tail='{"schema_version": 1, "sect')
    warnings = tmp_path / "warn.txt"
    with open(warnings, "w") as w:
        out = aggregate_files([path], warn=w, progress=False)
    assert sum(r["n_passes"] for r in out if r["kind"] == "section") == 4
    assert "skipped 1 line(s)" in warnings.read_text() and "line 5" in warnings.read_text()


def test_run_chainage_and_other_schema_versions_are_left_out_unless_asked(tmp_path):
    lv = [1.0] * 5
    recs = [record("2026-12-10", 0, "a", "increasing", lv, 1.0),
            record("2026-12-10", 0, "b", "increasing", [3.0] * 5, 1.0, chainage_ref="run"),
            dict(record("2026-12-10", 0, "c", "increasing", lv, 1.0), schema_version=99)]
    path = write(tmp_path / "s.jsonl", recs)
    warnings = tmp_path / "warn.txt"
    with open(warnings, "w") as w:
        out = aggregate_files([path], warn=w, progress=False)
    assert [r["n_passes"] for r in out if r["kind"] == "section"] == [1]
    text = warnings.read_text()
    assert "left out 2 of 3" in text and "not on route chainage" in text and "schema_version" in text
    out = aggregate_files([path], AggregateConfig(route_only=False), warn=open(warnings, "w"), progress=False)
    assert sorted(r["chainage_ref"] for r in out if r["kind"] == "section") == ["route", "run"]


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(AggregateError, match="no such summaries file"):
        aggregate_files([tmp_path / "missing.jsonl"], progress=False)
    with pytest.raises(AggregateError, match="no summaries"):
        aggregate_files([], progress=False)
    with pytest.raises(ValueError, match="by must be"):
        AggregateConfig(by="month")
    with pytest.raises(ValueError, match="rms_section_m"):
        AggregateConfig(rms_section_m=0)
    bad = tmp_path / "agg.jsonl"
    bad.write_text('{"kind": "section"}\n{"x": 1}\n')
    with pytest.raises(AggregateError, match="line 2"):
        read_aggregate(bad)


def test_missing_duckdb_gives_install_hint(monkeypatch):
    real_import = builtins.__import__

    def import_without_duckdb(name, *args, **kwargs):  # fake: duckdb not installed
        if name == "duckdb":
            raise ImportError("No module named 'duckdb'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", import_without_duckdb)
    with pytest.raises(ImportError, match=r"roughlog\[depot\]"):
        import_duckdb()
    from edge.cli import main

    assert main(["aggregate", "whatever.jsonl"]) == 3


def test_cli_writes_jsonl_to_file_and_stdout(tmp_path, random_records):
    path = write(tmp_path / "s.jsonl", random_records)
    out = tmp_path / "agg.jsonl"
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "aggregate", str(path), "--by", "week",
                           "--rms-section-m", "40", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # not a terminal: no progress bar, nothing on stdout
    assert "\r" not in proc.stderr and "wrote" in proc.stderr
    recs = read_aggregate(out)
    assert {r["rms_section_m"] for r in recs if r["kind"] == "rms"} == {40.0}
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "aggregate", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(x) for x in proc.stdout.splitlines()]
    assert lines and all(r["by"] == "day" for r in lines)
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "aggregate", str(tmp_path / "nope.jsonl")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "nope.jsonl" in proc.stderr


def test_write_jsonl_refuses_nan():
    import io

    with pytest.raises(ValueError):
        write_jsonl([{"x": float("nan")}], io.StringIO())


def test_docs_show_the_queries_the_code_runs():
    text = (DOCS / "aggregate.md").read_text()
    assert SECTION_SQL.strip() in text
    assert RMS_SQL.strip() in text


def test_the_documented_analyst_script_runs_in_duckdb_and_agrees(tmp_path, random_records):
    """The SQL blocks of docs/aggregate.md, run as an analyst would, give the command's rows."""
    import re

    duckdb = import_duckdb()
    path = write(tmp_path / "s.jsonl", random_records, tail='{"torn')
    blocks = re.findall(r"```sql\n(.*?)```", (DOCS / "aggregate.md").read_text(), flags=re.S)
    setup = next(b for b in blocks if "CREATE OR REPLACE VIEW summaries" in b)
    setup = setup.replace("s3://depot-bucket/fleet/*/summaries/*.jsonl", str(path))
    copies = [b for b in blocks if b.lstrip().startswith("COPY")]
    assert len(copies) == 2
    con = duckdb.connect()
    con.execute(setup)
    for block, name in zip(copies, ("sections.jsonl", "rms.jsonl")):
        con.execute(block.replace(f"'{name}'", f"'{tmp_path / name}'"))
    con.close()
    ours = aggregate_files([path], progress=False, warn=open(tmp_path / "w.txt", "w"))
    theirs = [json.loads(x) for name in ("sections.jsonl", "rms.jsonl")
              for x in (tmp_path / name).read_text().splitlines()]
    assert len(theirs) == len(ours)
    for a, b in zip(ours, theirs):
        for key in ("kind", "period", "rail", "section", "rms_section", "n_passes"):
            assert a.get(key) == b.get(key)
        if a["kind"] == "section":
            approx_list(b["levels_db"], a["levels_db"])
        else:
            assert b["rms_accel_mps2"] == pytest.approx(a["rms_accel_mps2"])


def test_gzipped_summaries_are_read(tmp_path, random_records):
    import gzip

    plain = write(tmp_path / "s.jsonl", random_records)
    gz = tmp_path / "s.jsonl.gz"
    with gzip.open(gz, "wt") as f:
        f.write(plain.read_text())
    a = aggregate_files([plain], progress=False)
    b = aggregate_files([gz], progress=False)
    # both empty would be equal too: the plain file must aggregate to sections and RMS rows
    assert {r["kind"] for r in a} == {"section", "rms"}
    assert a == b
