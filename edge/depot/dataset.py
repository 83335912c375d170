"""The depot's dataset: uploaded summary files -> a hive-partitioned Parquet dataset.

docs/depot.md describes the layout, the schema and the guarantees. In short:

    DATASET/summaries/day=YYYY-MM-DD/vehicle=V/part-<sha256 of the source>.parquet
    DATASET/_manifest.jsonl          one line per source file handled (append-only)
    DATASET/_quarantine/V/D/NAME     a copy of every file that was torn or invalid,
                                     with NAME.reason.json saying why
    DATASET/_staging/                parts being written (removed at the next start)

`day` is the UTC day of the record's `time_start_utc` (so a file that runs over
midnight gives two parts), `vehicle` the `{vehicle}` of the upload path
(`{vehicle}/{date}/{name}`, docs/upload.md). A part is named by the SHA-256 of its
source file and put in place by an atomic rename after its bytes reached the disk;
the manifest line follows. So:

- a file ingested twice (same bytes, under any name) lands once;
- an ingest killed at any instant leaves whole parts only, and the next run redoes
  the file whose manifest line is missing, writing the same part names again;
- a file whose bytes changed under the same name replaces its old parts.

Records (docs/summary.schema.json, schema_version 1, 2 and 3) are checked line by line
(`check_record`); a line that is not a usable record is left out with its reason, a
file with such lines is ingested for the rest and also copied to the quarantine
("partial"); a file with none usable, or that cannot be read (a torn compressed
file, not UTF-8), is quarantined whole. The upload root is never modified.

pyarrow writes the Parquet (extra `depot`).
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import gzip
import hashlib
import io
import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from edge.core.utc import utc_iso
from edge.errors import RoughlogError
from edge.formats.durable import fsync_dir, replace_durably

__all__ = [
    "DatasetError",
    "IngestResult",
    "PARTITION_KEYS",
    "RECORD_COLUMNS",
    "check_record",
    "ingest",
    "parquet_glob",
    "read_manifest",
    "summary_files",
]

SUMMARIES_DIR = "summaries"
MANIFEST_NAME = "_manifest.jsonl"
QUARANTINE_DIR = "_quarantine"
STAGING_DIR = "_staging"
LOCK_NAME = ".ingest.lock"

# Hive partition keys, in directory order; both strings (docs/depot.md).
PARTITION_KEYS = ("day", "vehicle")

# Summary names the uploader sends (docs/upload.md, Order); raw MCAP is not ingested.
_SUMMARY_SUFFIXES = (".jsonl", ".jsonl.gz", ".jsonl.zst", ".jsonl.lz4")
_PARTIAL_SUFFIXES = (".tmp", ".part", ".open", ".partial", ".lock")
_UTC_RE = re.compile(r"^[0-9]{4}-[0-9]{2}-[0-9]{2}T[0-9]{2}:[0-9]{2}:[0-9]{2}(\.[0-9]+)?Z$")
_NAME_RE = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


class DatasetError(RoughlogError, ValueError):
    """A dataset or upload root that cannot be used (the message names the path)."""


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ImportError("the depot dataset needs pyarrow: pip install 'roughlog[depot]'") from exc
    return pa, pq


# The columns of a part, in order: the summary record's keys (docs/summary.schema.json)
# with their Arrow types, the nested objects as JSON text, and where the row came from.
# Type names: "int32", "int64", "double", "string", "list<double>", "list<string>".
RECORD_COLUMNS: dict[str, str] = {
    "schema_version": "int32",
    "mode": "string",
    "vehicle_id": "string",
    "sensor_id": "string",
    "channel": "int32",
    "axle_box": "string",
    "rail": "string",
    "run_id": "string",
    "section": "int64",
    "chainage_start_m": "double",
    "chainage_end_m": "double",
    "chainage_ref": "string",
    "direction": "string",
    "time_start_utc": "string",
    "time_end_utc": "string",
    "lat_deg": "double",
    "lon_deg": "double",
    "speed_min_mps": "double",
    "speed_mean_mps": "double",
    "speed_max_mps": "double",
    "segments_used": "int32",
    "segments_discarded_json": "string",
    "bands_m": "list<double>",
    "levels_db": "list<double>",
    "limit_db": "list<double>",
    "exceedance_db": "list<double>",
    "rms_accel_mps2": "double",
    "quality": "list<string>",
    "snr_db": "list<double>",
    "vehicle_track_json": "string",
    "calibration_json": "string",
    "psd_kappa_cpm": "list<double>",
    "psd_roughness_m2_per_cpm": "list<double>",
    "source_file": "string",
    "source_sha256": "string",
    "source_line": "int32",
}

_JSON_COLUMNS = {"segments_discarded_json": "segments_discarded", "vehicle_track_json": "vehicle_track",
                 "calibration_json": "calibration"}


def arrow_schema(partitions: bool = False):
    """The Arrow schema of a part (RECORD_COLUMNS); with `partitions`, and the partition
    keys as strings (a table of the whole dataset)."""
    pa, _ = _pa()
    types = {"int32": pa.int32(), "int64": pa.int64(), "double": pa.float64(), "string": pa.string(),
             "list<double>": pa.list_(pa.float64()), "list<string>": pa.list_(pa.string())}
    return pa.schema([(k, types[v]) for k, v in RECORD_COLUMNS.items()]
                     + ([(k, pa.string()) for k in PARTITION_KEYS] if partitions else []))


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _num_or_none(v: Any, key: str) -> float | None:
    if v is None:
        return None
    if not _is_num(v):
        raise ValueError(f"{key} is not a number")
    return float(v)


def _str_or_none(v: Any, key: str) -> str | None:
    if v is None or isinstance(v, str):
        return v
    raise ValueError(f"{key} is not a string")


def _int(v: Any, key: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{key} is not an integer")
    return v


_NONE = type(None)


def _num_list(v: Any, key: str, allow_null: bool = True) -> list[float | None] | None:
    # by the set of element types, not element by element: this is the ingest's inner loop
    if v is None:
        return None
    if type(v) is not list:
        raise ValueError(f"{key} is not an array")
    allowed = {float, int, _NONE} if allow_null else {float, int}
    kinds = set(map(type, v))
    if not kinds <= allowed:
        bad = next(x for x in v if type(x) not in allowed)
        raise ValueError(f"{key} holds {bad!r}, not a number{' or null' if allow_null else ''}")
    if float in kinds and not all(map(math.isfinite, (x for x in v if x is not None) if _NONE in kinds else v)):
        raise ValueError(f"{key} holds a value that is not finite")
    return v


def day_of(time_utc: str) -> str:
    """The UTC day `YYYY-MM-DD` of an ISO 8601 UTC time ending in Z (the partition key)."""
    return time_utc[:10]


def check_record(rec: Any) -> dict:
    """A summary record as a row of a part (RECORD_COLUMNS without the source columns).

    Raises ValueError naming the first key that makes the record unusable: not an
    object, schema_version not 1, 2 or 3, no `time_start_utc` (ISO 8601 UTC with Z), no
    integer `section`, chainages not numbers, `bands_m` and `levels_db` not arrays of
    the same length, or a value of the wrong type. These are the records the
    aggregations can use (docs/aggregate.md, What is averaged); nothing else is
    asked of them, and unknown keys are ignored (a later schema adds keys).
    """
    if not isinstance(rec, dict):
        raise ValueError("not a JSON object")
    if rec.get("schema_version") not in (1, 2, 3) or isinstance(rec.get("schema_version"), bool):
        raise ValueError(f"schema_version {rec.get('schema_version')!r} is not 1, 2 or 3")
    t = rec.get("time_start_utc")
    if not isinstance(t, str) or not _UTC_RE.match(t):
        raise ValueError(f"time_start_utc {t!r} is not an ISO 8601 UTC time ending in Z")
    try:
        _dt.date.fromisoformat(t[:10])
    except ValueError:
        raise ValueError(f"time_start_utc {t!r} is not a calendar date") from None
    t_end = _str_or_none(rec.get("time_end_utc"), "time_end_utc")
    bands = _num_list(rec.get("bands_m"), "bands_m", allow_null=False)
    levels = _num_list(rec.get("levels_db"), "levels_db")
    if not bands or levels is None or len(bands) != len(levels):
        raise ValueError("bands_m and levels_db are not arrays of the same length")
    if any(b is None or b <= 0 for b in bands):
        raise ValueError("bands_m holds a wavelength that is not positive")
    start = _num_or_none(rec.get("chainage_start_m"), "chainage_start_m")
    end = _num_or_none(rec.get("chainage_end_m"), "chainage_end_m")
    if start is None or end is None:
        raise ValueError("chainage_start_m and chainage_end_m must be numbers")
    quality = rec.get("quality")
    if quality is not None and not (isinstance(quality, list) and all(isinstance(q, str) for q in quality)):
        raise ValueError("quality is not an array of strings")
    psd = rec.get("psd")
    if psd is not None and not isinstance(psd, dict):
        raise ValueError("psd is not an object")
    row: dict[str, Any] = {
        "schema_version": rec["schema_version"],
        "mode": _str_or_none(rec.get("mode"), "mode"),
        "vehicle_id": _str_or_none(rec.get("vehicle_id"), "vehicle_id"),
        "sensor_id": _str_or_none(rec.get("sensor_id"), "sensor_id"),
        "channel": None if rec.get("channel") is None else _int(rec.get("channel"), "channel"),
        "axle_box": _str_or_none(rec.get("axle_box"), "axle_box"),
        "rail": _str_or_none(rec.get("rail"), "rail"),
        "run_id": _str_or_none(rec.get("run_id"), "run_id"),
        "section": _int(rec.get("section"), "section"),
        "chainage_start_m": start,
        "chainage_end_m": end,
        "chainage_ref": _str_or_none(rec.get("chainage_ref"), "chainage_ref"),
        "direction": _str_or_none(rec.get("direction"), "direction"),
        "time_start_utc": t,
        "time_end_utc": t_end,
        "lat_deg": _num_or_none(rec.get("lat_deg"), "lat_deg"),
        "lon_deg": _num_or_none(rec.get("lon_deg"), "lon_deg"),
        "speed_min_mps": _num_or_none(rec.get("speed_min_mps"), "speed_min_mps"),
        "speed_mean_mps": _num_or_none(rec.get("speed_mean_mps"), "speed_mean_mps"),
        "speed_max_mps": _num_or_none(rec.get("speed_max_mps"), "speed_max_mps"),
        "segments_used": None if rec.get("segments_used") is None else _int(rec["segments_used"], "segments_used"),
        "bands_m": bands,
        "levels_db": levels,
        "limit_db": _num_list(rec.get("limit_db"), "limit_db"),
        "exceedance_db": _num_list(rec.get("exceedance_db"), "exceedance_db"),
        "rms_accel_mps2": _num_or_none(rec.get("rms_accel_mps2"), "rms_accel_mps2"),
        "quality": quality,
        "snr_db": _num_list(rec.get("snr_db"), "snr_db"),
        "psd_kappa_cpm": _num_list((psd or {}).get("kappa_cpm"), "psd.kappa_cpm"),
        "psd_roughness_m2_per_cpm": _num_list((psd or {}).get("roughness_m2_per_cpm"), "psd.roughness_m2_per_cpm"),
    }
    for col, key in _JSON_COLUMNS.items():
        v = rec.get(key)
        if v is not None and not isinstance(v, dict):
            raise ValueError(f"{key} is not an object")
        row[col] = None if v is None else json.dumps(v, separators=(",", ":"), allow_nan=False)
    return row


def record_from_row(row: dict) -> dict:
    """A dataset row back as a summary record (the inverse of check_record; the keys
    that were null in the record are null, the source columns and partitions dropped)."""
    rec = {k: v for k, v in row.items()
           if k in RECORD_COLUMNS and k not in _JSON_COLUMNS and not k.startswith(("psd_", "source_"))}
    for col, key in _JSON_COLUMNS.items():
        if row.get(col) is not None:
            rec[key] = json.loads(row[col])
    if row.get("psd_kappa_cpm") is not None:
        rec["psd"] = {"kappa_cpm": row["psd_kappa_cpm"], "roughness_m2_per_cpm": row["psd_roughness_m2_per_cpm"]}
    return rec


def calibrated_row(row: dict, rec: dict) -> dict:
    """A calibrated record as a dataset row: checked again, the row's source and partition
    columns kept."""
    new = check_record(rec)
    for k in ("source_file", "source_sha256", "source_line", *PARTITION_KEYS):
        if k in row:
            new[k] = row[k]
    return new


def pass_key(r: dict) -> tuple:
    """The rows of one pass of one sensor channel: the coherent wheel removal
    (edge.depot.coherent) needs them together (an engine that hands calibrate_records one
    section's passes at a time calibrates by pass first, then combines by section)."""
    return (r.get("run_id"), r.get("vehicle_id"), r.get("sensor_id"), r.get("channel"))


def calibrated_rows(rows: Iterable[dict], stretches: Sequence[dict], key) -> Iterator[dict]:
    """Dataset rows re-compensated with a calibration (edge.depot.calibration.calibrate_records,
    docs/calibration.md), calibrated together (the coherent wheel removal needs a pass's
    sections together), the rail without the wheel published where the average over a
    group's passes is sure enough (combine_passes, grouped by `key`:
    edge.depot.aggregate.pass_group_key), as `roughlog aggregate --calibration` does;
    each checked again as a row (calibrated_row), the source and partition columns kept.
    """
    from edge.depot.calibration import calibrate_records, combine_passes

    rows = list(rows)
    recs = combine_passes(calibrate_records([record_from_row(r) for r in rows], stretches), key=key)
    for row, rec in zip(rows, recs):
        yield calibrated_row(row, rec)


# --- the upload root ---------------------------------------------------------------

@dataclass(frozen=True)
class SourceFile:
    """A summaries file on the depot server: UPLOAD_ROOT/{vehicle}/{date}/{name}."""

    path: Path
    rel: str
    vehicle: str
    date: str
    name: str


def summary_files(upload_root: str | Path) -> Iterator[SourceFile | tuple[Path, str]]:
    """The summaries files under `upload_root` in a stable order (vehicle, date, name).

    Yields SourceFile for each `{vehicle}/{date}/{name}` summaries file, and
    (path, reason) for a summaries file elsewhere (to be quarantined). Raw MCAP,
    names of files still being written (docs/upload.md) and anything else are passed by.
    """
    root = Path(upload_root)
    if not root.is_dir():
        raise DatasetError(f"{root}: upload root is not a directory")
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for fname in sorted(filenames):
            if fname.startswith(".") or fname.endswith(_PARTIAL_SUFFIXES) or not fname.endswith(_SUMMARY_SUFFIXES):
                continue
            path = Path(dirpath) / fname
            rel_parts = path.relative_to(root).parts
            if not path.is_file():
                continue
            if len(rel_parts) != 3:
                yield path, "not at {vehicle}/{date}/{name} under the upload root"
                continue
            vehicle, date, name = rel_parts
            try:
                ok_date = _dt.date.fromisoformat(date).isoformat() == date
            except ValueError:
                ok_date = False
            if not _NAME_RE.match(vehicle) or not ok_date:
                yield path, f"{vehicle}/{date}: not a vehicle id and a YYYY-MM-DD date (docs/upload.md)"
                continue
            yield SourceFile(path, "/".join(rel_parts), vehicle, date, name)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _open_text(path: Path) -> IO[str]:
    """The file's text, decompressed by its suffix (the uploader's .gz/.zst/.lz4)."""
    raw: Any
    if path.name.endswith(".gz"):
        raw = gzip.open(path, "rb")
    elif path.name.endswith(".zst"):
        import zstandard

        raw = zstandard.ZstdDecompressor().stream_reader(open(path, "rb"), closefd=True)
    elif path.name.endswith(".lz4"):
        import lz4.frame

        raw = lz4.frame.open(path, "rb")
    else:
        raw = open(path, "rb")
    return io.TextIOWrapper(raw, encoding="utf-8", errors="strict")


def read_source(path: Path) -> tuple[list[tuple[int, dict]], list[tuple[int, str]]]:
    """The usable records of a summaries file with their line numbers, and the lines
    left out with their reasons. Raises DatasetError if the file cannot be read at all
    (a torn compressed stream, bytes that are not UTF-8)."""
    rows: list[tuple[int, dict]] = []
    rejected: list[tuple[int, str]] = []
    try:
        with _open_text(path) as f:
            for line_no, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError as exc:
                    torn = "" if line.endswith("\n") else " (torn: no end of line)"
                    rejected.append((line_no, f"not JSON ({exc.msg}){torn}"))
                    continue
                try:
                    rows.append((line_no, check_record(rec)))
                except ValueError as exc:
                    rejected.append((line_no, str(exc)))
    except (OSError, EOFError, UnicodeDecodeError, ValueError) as exc:
        # gzip: BadGzipFile (OSError) / EOFError for a torn stream; zstd/lz4 raise
        # their own errors derived from these or RuntimeError (caught by the caller).
        raise DatasetError(f"cannot be read: {type(exc).__name__}: {exc}") from None
    except RuntimeError as exc:
        raise DatasetError(f"cannot be read: {type(exc).__name__}: {exc}") from None
    return rows, rejected


# --- the manifest ------------------------------------------------------------------

def read_manifest(dataset: str | Path) -> list[dict]:
    """The manifest's entries, oldest first. A torn last line (a power cut while it was
    appended) is ignored: that file is simply handled again by the next ingest."""
    path = Path(dataset) / MANIFEST_NAME
    if not path.exists():
        return []
    out = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(entry, dict) and "source_file" in entry:
                out.append(entry)
    return out


def _append_manifest(dataset: Path, entry: dict) -> None:
    path = dataset / MANIFEST_NAME
    line = json.dumps(entry, separators=(",", ":"), allow_nan=False) + "\n"
    with open(path, "a", encoding="utf-8") as f:
        if f.tell() > 0:
            # a torn line left by a power cut must not glue onto this one
            with open(path, "rb") as r:
                r.seek(-1, os.SEEK_END)
                if r.read(1) != b"\n":
                    f.write("\n")
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


# --- ingest ------------------------------------------------------------------------

@dataclass
class IngestResult:
    """What one ingest did (counts of files and records)."""

    files_seen: int = 0
    files_ingested: int = 0
    files_partial: int = 0
    files_quarantined: int = 0
    files_unchanged: int = 0
    files_duplicate: int = 0
    files_replaced: int = 0
    records: int = 0
    records_rejected: int = 0
    bytes_read: int = 0
    parts_written: int = 0
    messages: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "messages"}


def part_path(dataset: Path, day: str, vehicle: str, sha256: str) -> Path:
    """Where the part of a source file (by its SHA-256) for one day lies."""
    return dataset / SUMMARIES_DIR / f"day={day}" / f"vehicle={vehicle}" / f"part-{sha256}.parquet"


def parquet_glob(dataset: str | Path) -> str:
    """The glob of every part of the dataset (for DuckDB's read_parquet)."""
    return str(Path(dataset) / SUMMARIES_DIR / "*" / "*" / "*.parquet")


def _quarantine(dataset: Path, src_path: Path, rel: str, reason: dict) -> str:
    dest = dataset / QUARANTINE_DIR / rel
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex}.tmp")
    shutil.copyfile(src_path, tmp)
    replace_durably(tmp, dest)
    why = dest.with_name(dest.name + ".reason.json")
    tmp = why.with_name(f".{why.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(reason, indent=1) + "\n", encoding="utf-8")
    replace_durably(tmp, why)
    return str(dest.relative_to(dataset))


def _write_part(dataset: Path, rows: list[dict], dest: Path) -> None:
    pa, pq = _pa()
    table = pa.Table.from_pylist(rows, schema=arrow_schema())
    staging = dataset / STAGING_DIR
    tmp = staging / f"{uuid.uuid4().hex}.parquet"
    pq.write_table(table, tmp, compression="zstd")
    dest.parent.mkdir(parents=True, exist_ok=True)
    replace_durably(tmp, dest)


def _remove_parts(dataset: Path, parts: list[str]) -> None:
    for rel in parts:
        p = dataset / rel
        try:
            p.unlink()
        except FileNotFoundError:
            continue
        fsync_dir(p.parent)


def ingest(upload_root: str | Path, dataset: str | Path, now: Callable[[], float] | None = None,
           progress: Callable[[IngestResult], None] | None = None) -> IngestResult:
    """Ingest every summaries file under `upload_root` into the dataset `dataset`.

    Files already in the manifest with the same size and modification time are not
    read again; a file whose SHA-256 is already ingested (under any name) is recorded
    as a duplicate and adds nothing; a file whose bytes changed under a name already
    ingested replaces that name's parts. Every other file is read (`read_source`),
    its usable records written as one part per UTC day, and its manifest line
    appended, in that order, one file at a time (so an interrupted ingest resumes
    where it stopped, with nothing doubled). A torn or invalid file goes to the
    quarantine with its reason. One ingest at a time per dataset (a lock file);
    a second raises DatasetError.

    Returns the counts (IngestResult); `progress` is called after each file.
    """
    import time

    now = time.time if now is None else now
    dataset = Path(dataset)
    dataset.mkdir(parents=True, exist_ok=True)
    lock = open(dataset / LOCK_NAME, "a")  # held for the whole ingest
    try:
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetError(f"{dataset}: another ingest is running (lock {LOCK_NAME})") from None
        staging = dataset / STAGING_DIR
        if staging.exists():
            shutil.rmtree(staging)  # parts of an interrupted ingest that were never put in place
        staging.mkdir()
        return _ingest_locked(Path(upload_root), dataset, now, progress)
    finally:
        lock.close()


def _ingest_locked(root: Path, dataset: Path, now: Callable[[], float],
                   progress: Callable[[IngestResult], None] | None) -> IngestResult:
    result = IngestResult()
    by_file: dict[str, dict] = {}
    by_sha: dict[str, dict] = {}
    for entry in read_manifest(dataset):
        by_file[entry["source_file"]] = entry
        if entry.get("status") in ("ingested", "partial"):
            by_sha[entry["sha256"]] = entry
    for item in summary_files(root):
        result.files_seen += 1
        if isinstance(item, tuple):
            path, why = item
            rel = str(path.relative_to(root))
            st = path.stat()
            if (old := by_file.get(rel)) and (old["size"], old["mtime_ns"]) == (st.st_size, st.st_mtime_ns):
                result.files_unchanged += 1
                continue
            entry = {"source_file": rel, "sha256": _sha256(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                     "status": "quarantined", "reason": why, "records": 0, "parts": [],
                     "ingested_utc": utc_iso(now(), 3)}
            entry["quarantine"] = _quarantine(dataset, path, rel, {"source_file": rel, "reason": why})
            _append_manifest(dataset, entry)
            by_file[rel] = entry
            result.files_quarantined += 1
            result.messages.append(f"{rel}: quarantined: {why}")
            continue
        _ingest_one(item, dataset, by_file, by_sha, now, result)
        if progress is not None:
            progress(result)
    return result


def _ingest_one(src: SourceFile, dataset: Path, by_file: dict[str, dict], by_sha: dict[str, dict],
                now: Callable[[], float], result: IngestResult) -> None:
    st = src.path.stat()
    old = by_file.get(src.rel)
    if old is not None and (old["size"], old["mtime_ns"]) == (st.st_size, st.st_mtime_ns):
        result.files_unchanged += 1
        return
    sha = _sha256(src.path)
    result.bytes_read += st.st_size
    entry: dict[str, Any] = {"source_file": src.rel, "vehicle": src.vehicle, "date": src.date, "sha256": sha,
                             "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if old is not None and old["sha256"] == sha:
        # touched, same bytes: remember the new mtime, nothing else to do
        entry.update({k: old[k] for k in ("status", "records", "parts") if k in old}, touched=True)
        entry["ingested_utc"] = utc_iso(now(), 3)
        _append_manifest(dataset, entry)
        by_file[src.rel] = entry
        result.files_unchanged += 1
        return
    first = by_sha.get(sha)
    if first is not None and first["source_file"] != src.rel:
        entry.update(status="duplicate", duplicate_of=first["source_file"], records=0, parts=[],
                     ingested_utc=utc_iso(now(), 3))
        _append_manifest(dataset, entry)
        by_file[src.rel] = entry
        result.files_duplicate += 1
        return
    try:
        rows, rejected = read_source(src.path)
        reason = None if rows else "no usable summary record" + (
            f" (line {rejected[0][0]}: {rejected[0][1]})" if rejected else " (empty file)")
    except DatasetError as exc:
        rows, rejected, reason = [], [], str(exc)
    if old is not None and old.get("parts"):
        # the same name with other bytes: the new file replaces the old one's records
        _remove_parts(dataset, old["parts"])
        by_sha.pop(old["sha256"], None)
        result.files_replaced += 1
        entry["replaces_sha256"] = old["sha256"]
    parts: list[str] = []
    by_day: dict[str, list[dict]] = {}
    for line_no, row in rows:
        row.update(source_file=src.rel, source_sha256=sha, source_line=line_no)
        by_day.setdefault(day_of(row["time_start_utc"]), []).append(row)
    for day, day_rows in sorted(by_day.items()):
        dest = part_path(dataset, day, src.vehicle, sha)
        _write_part(dataset, day_rows, dest)
        parts.append(str(dest.relative_to(dataset)))
        result.parts_written += 1
    entry.update(records=len(rows), rejected=len(rejected),
                 rejected_lines=[[n, why] for n, why in rejected[:20]], parts=parts)
    if reason is not None or rejected:
        entry["status"] = "quarantined" if reason is not None else "partial"
        entry["reason"] = reason if reason is not None else (
            f"{len(rejected)} line(s) not usable records, the other {len(rows)} ingested; first: "
            f"line {rejected[0][0]}: {rejected[0][1]}")
        entry["quarantine"] = _quarantine(dataset, src.path, src.rel, {
            "source_file": src.rel, "sha256": sha, "status": entry["status"], "reason": entry["reason"],
            "records_ingested": len(rows), "rejected_lines": [[n, why] for n, why in rejected[:1000]]})
        result.messages.append(f"{src.rel}: {entry['status']}: {entry['reason']}")
    else:
        entry["status"] = "ingested"
    entry["ingested_utc"] = utc_iso(now(), 3)
    _append_manifest(dataset, entry)
    by_file[src.rel] = entry
    if parts:
        by_sha[sha] = entry
    result.records += len(rows)
    result.records_rejected += len(rejected)
    if entry["status"] == "ingested":
        result.files_ingested += 1
    elif entry["status"] == "partial":
        result.files_partial += 1
    else:
        result.files_quarantined += 1
