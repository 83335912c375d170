"""`roughlog depot ingest` (edge/depot/dataset.py): the uploaded files become the
Parquet dataset once, bad files go to the quarantine with their reason, an ingest
killed with SIGKILL resumes with nothing lost or doubled (docs/depot.md)."""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from edge.depot.dataset import MANIFEST_NAME, check_record, ingest, read_manifest, record_from_row
from sim.fleet import FleetSpec, fleet_day_records, write_upload_tree

from conftest import require_module

ROOT = Path(__file__).resolve().parents[1]
SPEC = FleetSpec(vehicles=2, days=2, sections=8, passes=2, channels=2)


def _rows(dataset: Path) -> list[tuple]:
    """(source_sha256, source_line, day, vehicle, section, time) of every row, read
    back with DuckDB (not through our query layer)."""
    import duckdb

    return sorted(duckdb.sql(
        f"SELECT source_sha256, source_line, CAST(day AS VARCHAR), vehicle, section, time_start_utc FROM read_parquet("
        f"'{dataset}/summaries/*/*/*.parquet', hive_partitioning = true)").fetchall())


def _tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(autouse=True)
def _deps():
    require_module("pyarrow")
    require_module("duckdb")


def test_ingest_once_and_idempotent(tmp_path):
    up, ds = tmp_path / "up", tmp_path / "ds"
    files = write_upload_tree(up, SPEC)
    n_records = sum(1 for f in files for line in f.read_text().splitlines() if line)
    before = _tree_hashes(up)
    r = ingest(up, ds)
    assert (r.files_ingested, r.records, r.records_rejected) == (len(files), n_records, 0)
    rows = _rows(ds)
    assert len(rows) == n_records and len(set(rows)) == n_records
    # partitions: day of the record's time, vehicle of the upload path
    assert {(day, veh) for _, _, day, veh, _, t in rows} == {
        (SPEC.day(d), SPEC.vehicle(v)) for v in range(SPEC.vehicles) for d in range(SPEC.days)}
    assert all(t.startswith(day) for _, _, day, _, _, t in rows)

    again = ingest(up, ds)  # nothing new
    assert (again.files_unchanged, again.records, again.bytes_read) == (len(files), 0, 0)
    os.utime(files[0], ns=(time.time_ns(), time.time_ns() + 10**9))  # touched: same bytes
    touched = ingest(up, ds)
    assert (touched.files_unchanged, touched.records) == (len(files), 0)
    dup = up / SPEC.vehicle(0) / SPEC.day(0) / "copy-of-first.jsonl"
    shutil.copyfile(files[0], dup)  # the same bytes under another name
    r2 = ingest(up, ds)
    assert (r2.files_duplicate, r2.records) == (1, 0)
    assert _rows(ds) == rows
    assert _tree_hashes(up) == {**before, str(dup.relative_to(up)): before[str(files[0].relative_to(up))]}

    # the same name with other bytes replaces that file's records
    lines = files[1].read_text().splitlines(keepends=True)
    files[1].write_text("".join(lines[:5]))
    r3 = ingest(up, ds)
    assert (r3.files_replaced, r3.records) == (1, 5)
    assert len(_rows(ds)) == n_records - len(lines) + 5
    entries = read_manifest(ds)
    assert entries[-1]["source_file"] == str(files[1].relative_to(up)) and entries[-1]["records"] == 5


def test_schema_1_and_2_ingest_and_read_back(tmp_path):
    up, ds = tmp_path / "up", tmp_path / "ds"
    v1 = list(fleet_day_records(SPEC, 0, 0))[:10]
    v2 = [dict(r, schema_version=2, calibration={
        "track": {"foundation_stiffness_n_per_m2": 1.2e8}, "segment_speeds_mps": [9.5, 10.1],
        "line0": 3, "dkappa_cpm": 0.25, "roughness_m2_per_cpm": [1e-12, None, 2e-12]})
        for r in fleet_day_records(SPEC, 1, 0)][:10]
    for vid, recs in (("T000", v1), ("T001", v2)):
        p = up / vid / SPEC.day(0) / "s.jsonl"
        p.parent.mkdir(parents=True)
        p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    r = ingest(up, ds)
    assert (r.files_ingested, r.records) == (2, 20)
    import pyarrow.dataset as pads

    table = pads.dataset(ds / "summaries", format="parquet", partitioning="hive").to_table()
    back = {(row["vehicle_id"], row["source_line"]): record_from_row(row) for row in table.to_pylist()}
    for vid, recs in (("T000", v1), ("T001", v2)):
        for i, rec in enumerate(recs, start=1):
            got = back[(vid, i)]
            for k, v in rec.items():
                assert got[k] == v, (vid, i, k)


def test_check_record_names_what_is_wrong():
    rec = next(fleet_day_records(SPEC, 0, 0))
    check_record(rec)
    for change, words in [({"schema_version": 4}, "schema_version 4"),
                          ({"time_start_utc": "2026-12-07 05:00:00"}, "time_start_utc"),
                          ({"levels_db": [1.0]}, "same length"),
                          ({"section": 1.5}, "section"),
                          ({"lat_deg": "52.2"}, "lat_deg"),
                          ({"levels_db": ["x"] * 18}, "levels_db")]:
        with pytest.raises(ValueError, match=words):
            check_record({**rec, **change})


def test_quarantine_with_reasons(tmp_path):
    up, ds = tmp_path / "up", tmp_path / "ds"
    day = SPEC.day(0)
    good = [json.dumps(r) + "\n" for r in fleet_day_records(SPEC, 0, 0)][:6]
    (up / "T000" / day).mkdir(parents=True)
    # a torn last line (power cut while appending): the rest is ingested, the file quarantined as partial
    (up / "T000" / day / "torn.jsonl").write_text("".join(good[:5]) + good[5][:40])
    # a torn compressed file (the upload was cut and someone copied the part by hand)
    gz = gzip.compress("".join(good).encode())
    (up / "T000" / day / "cut.jsonl.gz").write_bytes(gz[: len(gz) // 2])
    # not summaries at all, and records of a schema we do not know
    (up / "T000" / day / "notes.jsonl").write_text("hello\nworld\n")
    (up / "T000" / day / "future.jsonl").write_text(
        "".join(json.dumps({**json.loads(g), "schema_version": 4}) + "\n" for g in good))
    # not at {vehicle}/{date}/{name}
    (up / "stray.jsonl").write_text(good[0])
    (up / "T000" / day / "raw-1.mcap").write_bytes(b"\x89MCAP0\r\n")  # raw: not ingested, not quarantined
    before = _tree_hashes(up)
    r = ingest(up, ds)
    assert (r.files_partial, r.files_quarantined, r.records, r.files_ingested) == (1, 4, 5, 0)
    by_file = {e["source_file"]: e for e in read_manifest(ds)}
    assert set(by_file) == {f"T000/{day}/{n}" for n in ("torn.jsonl", "cut.jsonl.gz", "notes.jsonl",
                                                         "future.jsonl")} | {"stray.jsonl"}
    torn = by_file[f"T000/{day}/torn.jsonl"]
    assert torn["status"] == "partial" and torn["records"] == 5
    assert torn["rejected_lines"][0][0] == 6 and "torn" in torn["rejected_lines"][0][1]
    assert "cannot be read" in by_file[f"T000/{day}/cut.jsonl.gz"]["reason"]
    assert "not JSON" in by_file[f"T000/{day}/notes.jsonl"]["reason"]
    assert "schema_version 4 is not 1, 2 or 3" in by_file[f"T000/{day}/future.jsonl"]["reason"]
    assert "{vehicle}/{date}/{name}" in by_file["stray.jsonl"]["reason"]
    for rel, e in by_file.items():
        q = ds / e["quarantine"]
        assert q.read_bytes() == (up / rel).read_bytes()
        why = json.loads(q.with_name(q.name + ".reason.json").read_text())
        assert why["reason"] == e["reason"]
    assert len(_rows(ds)) == 5
    assert _tree_hashes(up) == before  # the upload root is never modified
    again = ingest(up, ds)
    assert (again.files_unchanged, again.records, again.files_quarantined) == (5, 0, 0)


def test_killed_ingest_resumes(tmp_path):
    """SIGKILL in the middle of an ingest (the real command, killed as soon as its manifest
    holds two files), then the ingest again: the dataset equals an uninterrupted ingest's."""
    up = tmp_path / "up"
    spec = FleetSpec(vehicles=4, days=3, sections=30, passes=3, channels=2)
    files = write_upload_tree(up, spec)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    ds = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-m", "edge.cli", "depot", "ingest", str(up), "--dataset", str(ds),
                             "--quiet"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    manifest = ds / MANIFEST_NAME
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if manifest.exists() and manifest.read_bytes().count(b"\n") >= 2:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the ingest ended before it could be killed"
    done_before = len(read_manifest(ds))
    assert 2 <= done_before < len(files)
    out = subprocess.run([sys.executable, "-m", "edge.cli", "depot", "ingest", str(up), "--dataset", str(ds)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["files_unchanged"] == done_before
    assert result["files_ingested"] == len(files) - done_before
    clean = tmp_path / "clean"
    ingest(up, clean)
    assert _rows(ds) == _rows(clean)
    assert not any((ds / "_staging").iterdir())
    assert sorted(e["source_file"] for e in read_manifest(ds)) == sorted(str(f.relative_to(up)) for f in files)


def test_one_ingest_at_a_time(tmp_path):
    import fcntl

    from edge.depot.dataset import DatasetError

    up, ds = tmp_path / "up", tmp_path / "ds"
    write_upload_tree(up, FleetSpec(vehicles=1, days=1, sections=2, passes=1, channels=1))
    ds.mkdir()
    with open(ds / ".ingest.lock", "a") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        with pytest.raises(DatasetError, match="another ingest is running"):
            ingest(up, ds)
    assert ingest(up, ds).files_ingested == 1
