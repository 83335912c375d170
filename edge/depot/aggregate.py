"""Averages over passes: summaries (JSON Lines) -> per-section, per-period aggregates.

The work is done by two DuckDB SQL queries over a table (or view) `summaries`
holding the summary records (docs/summary.schema.json), so a depot analyst can run
exactly the same queries over a fleet's files wherever they are (local disk, S3,
GCS, HTTP) with nothing but DuckDB; docs/aggregate.md shows how. Python here only
loads the files (one at a time, so a bad file is named and a torn last line does
not cost the rest), sets the query's variables, runs the two queries and writes
the result as JSON Lines (docs/aggregate.schema.json).

Per section and band (`SECTION_SQL`), over the passes of a day or ISO week:

    L̄ = 10 lg( (1/n) Σ_i 10^(L_i/10) )   dB re 1 µm

the mean-square average (the mean of the band mean squares r²_rms,i, back to dB),
over the n passes whose level in that band is valid (not null); the spread is the
sample standard deviation of the L_i in dB (null for one pass), with their minimum
and maximum.

Per RMS section (`RMS_SQL`, default 50 m, as operators have it today): each summary
record's `rms_accel_mps2` is given to the RMS section holding its centre; per pass
(one vehicle, run, channel and direction) the records' mean squares are averaged,
then across passes a_rms = sqrt(mean of the passes' mean squares).

DuckDB is an optional dependency (extra `depot`), imported only when an aggregate
is computed: the vehicle never needs it.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from edge.core.utc import utc_iso
from edge.errors import RoughlogError
from edge.progress import Progress

__all__ = [
    "AggregateConfig",
    "AggregateError",
    "SUMMARY_COLUMNS",
    "SECTION_SQL",
    "RMS_SQL",
    "aggregate_files",
    "write_jsonl",
    "read_aggregate",
    "read_summaries",
    "import_duckdb",
]

SCHEMA_VERSION = 1


class AggregateError(RoughlogError, ValueError):
    """Input that cannot be aggregated (the message names the file and the problem)."""


def import_duckdb():
    """Import duckdb, or raise ImportError saying how to install it."""
    try:
        import duckdb
    except ImportError as exc:
        raise ImportError(
            "roughlog aggregate needs DuckDB, which the vehicle does not install: "
            "pip install 'roughlog[depot]' (or pip install duckdb)") from exc
    return duckdb


@dataclass(frozen=True)
class AggregateConfig:
    """What to aggregate over.

    by : "day" or "week" (UTC calendar day of `time_start_utc`; ISO 8601 week,
        Monday to Sunday, labelled e.g. "2026-W50").
    rms_section_m : length of the RMS acceleration sections, m (operators use 50 m).
    split_direction : aggregate the two directions of travel separately (the
        record's `direction` becomes part of the key) instead of together.
    route_only : use only records with `chainage_ref` = "route". Records on run
        chainage (distance since the start of each run) put the same rail at
        different sections on different runs; averaging them is meaningful only
        when every run starts at the same place (e.g. simulated runs).
    """

    by: str = "day"
    rms_section_m: float = 50.0
    split_direction: bool = False
    route_only: bool = True

    def __post_init__(self) -> None:
        if self.by not in ("day", "week"):
            raise ValueError(f"aggregate: by must be 'day' or 'week', got {self.by!r}")
        if not (isinstance(self.rms_section_m, (int, float)) and math.isfinite(self.rms_section_m)
                and self.rms_section_m > 0):
            raise ValueError(f"aggregate: rms_section_m must be a positive number of metres, "
                             f"got {self.rms_section_m!r}")


# The summary record's keys the queries use, with their DuckDB types. Reading with an
# explicit column list makes the table's shape independent of what the first lines
# of the first file happen to hold (e.g. a band that is null everywhere), and
# ignores the keys not listed (psd, snr_db, segments_discarded, ...).
SUMMARY_COLUMNS: dict[str, str] = {
    "schema_version": "INTEGER",
    "mode": "VARCHAR",
    "vehicle_id": "VARCHAR",
    "sensor_id": "VARCHAR",
    "channel": "INTEGER",
    "rail": "VARCHAR",
    "run_id": "VARCHAR",
    "section": "BIGINT",
    "chainage_start_m": "DOUBLE",
    "chainage_end_m": "DOUBLE",
    "chainage_ref": "VARCHAR",
    "direction": "VARCHAR",
    "time_start_utc": "VARCHAR",
    "time_end_utc": "VARCHAR",
    "lat_deg": "DOUBLE",
    "lon_deg": "DOUBLE",
    "speed_mean_mps": "DOUBLE",
    "segments_used": "INTEGER",
    "bands_m": "DOUBLE[]",
    "levels_db": "DOUBLE[]",
    "limit_db": "DOUBLE[]",
    "rms_accel_mps2": "DOUBLE",
}

# Records the queries use: schema 1 or 2 (2 adds the calibration payload,
# docs/calibration.md), a time, consistent band lists, and (unless
# route_only is false) route chainage. Shared by both queries and by the count of
# records left out.
USABLE_SQL = """
SELECT *,
       CAST(time_start_utc AS TIMESTAMPTZ) AT TIME ZONE 'UTC' AS t_utc
FROM summaries
WHERE schema_version IN (1, 2)
  AND time_start_utc IS NOT NULL
  AND section IS NOT NULL
  AND len(bands_m) = len(levels_db)
  AND (chainage_ref = 'route' OR NOT getvariable('route_only'))
"""

_KEYED_SQL = """
keyed AS (
    SELECT *,
           CASE getvariable('period_by')
                WHEN 'day' THEN strftime(t_utc, '%Y-%m-%d')
                ELSE strftime(t_utc, '%G-W%V') END                       AS period,
           CAST(date_trunc(getvariable('period_by'), t_utc) AS DATE)    AS period_start,
           coalesce(rail, '')                                           AS rail_key,
           CASE WHEN getvariable('split_direction')
                THEN coalesce(direction, '') ELSE '' END                AS direction_key
    FROM usable
)"""

SECTION_SQL = f"""
WITH usable AS ({USABLE_SQL}),
{_KEYED_SQL},
band_rows AS (
    SELECT period, period_start, mode, chainage_ref, rail_key, direction_key,
           section, chainage_start_m, chainage_end_m,
           round(unnest(bands_m), 6) AS band_m,
           unnest(levels_db)         AS level_db,
           unnest(limit_db)          AS limit_db
    FROM keyed
),
per_band AS (
    SELECT period, period_start, mode, chainage_ref, rail_key, direction_key,
           section, chainage_start_m, chainage_end_m, band_m,
           10 * log10(avg(power(10, level_db / 10))) AS level_db,   -- mean square, back to dB
           count(level_db)                           AS n_valid,
           stddev_samp(level_db)                     AS std_db,
           min(level_db)                             AS min_db,
           max(level_db)                             AS max_db,
           max(limit_db)                             AS limit_db
    FROM band_rows
    GROUP BY ALL
),
per_section_bands AS (
    SELECT period, period_start, mode, chainage_ref, rail_key, direction_key,
           section, chainage_start_m, chainage_end_m,
           list(band_m   ORDER BY band_m DESC) AS bands_m,
           list(level_db ORDER BY band_m DESC) AS levels_db,
           list(n_valid  ORDER BY band_m DESC) AS n_valid,
           list(std_db   ORDER BY band_m DESC) AS std_db,
           list(min_db   ORDER BY band_m DESC) AS min_db,
           list(max_db   ORDER BY band_m DESC) AS max_db,
           list(limit_db ORDER BY band_m DESC) AS limit_db,
           list(level_db - limit_db ORDER BY band_m DESC) AS exceedance_db
    FROM per_band
    GROUP BY ALL
),
per_section AS (
    SELECT period, period_start, mode, chainage_ref, rail_key, direction_key,
           section, chainage_start_m, chainage_end_m,
           count(*)                                   AS n_passes,
           count(DISTINCT run_id)                     AS n_runs,
           list(DISTINCT vehicle_id ORDER BY vehicle_id) FILTER (WHERE vehicle_id IS NOT NULL) AS vehicles,
           min(t_utc)                                 AS time_first_utc,
           max(t_utc)                                 AS time_last_utc,
           avg(speed_mean_mps)                        AS speed_mean_mps,
           avg(lat_deg)                               AS lat_deg,
           avg(lon_deg)                               AS lon_deg
    FROM keyed
    GROUP BY ALL
)
SELECT 'section'                                 AS kind,
       getvariable('period_by')                  AS "by",
       period, period_start, mode, chainage_ref,
       nullif(rail_key, '')                      AS rail,
       nullif(direction_key, '')                 AS direction,
       section, chainage_start_m, chainage_end_m,
       n_passes, n_runs, vehicles, time_first_utc, time_last_utc,
       speed_mean_mps, lat_deg, lon_deg,
       bands_m, levels_db, n_valid, std_db, min_db, max_db, limit_db, exceedance_db
FROM per_section JOIN per_section_bands
     USING (period, period_start, mode, chainage_ref, rail_key, direction_key,
            section, chainage_start_m, chainage_end_m)
ORDER BY period_start, chainage_ref, mode, rail, direction, chainage_start_m, section
"""

RMS_SQL = f"""
WITH usable AS ({USABLE_SQL}),
{_KEYED_SQL},
per_pass AS (
    SELECT period, period_start, chainage_ref, rail_key, direction_key,
           CAST(floor((chainage_start_m + chainage_end_m) / 2
                      / getvariable('rms_section_m')) AS BIGINT) AS rms_section,
           coalesce(vehicle_id, '') AS vehicle_key, coalesce(run_id, '') AS run_key,
           channel, coalesce(direction, '') AS pass_direction,
           avg(rms_accel_mps2 * rms_accel_mps2) AS mean_square,
           count(*)                             AS n_records
    FROM keyed
    WHERE rms_accel_mps2 IS NOT NULL AND chainage_start_m IS NOT NULL AND chainage_end_m IS NOT NULL
    GROUP BY ALL
)
SELECT 'rms'                                          AS kind,
       getvariable('period_by')                       AS "by",
       period, period_start, chainage_ref,
       nullif(rail_key, '')                           AS rail,
       nullif(direction_key, '')                      AS direction,
       rms_section,
       getvariable('rms_section_m')                   AS rms_section_m,
       rms_section * getvariable('rms_section_m')       AS chainage_start_m,
       (rms_section + 1) * getvariable('rms_section_m') AS chainage_end_m,
       count(*)                                       AS n_passes,
       sum(n_records)                                 AS n_records,
       sqrt(avg(mean_square))                         AS rms_accel_mps2,
       sqrt(min(mean_square))                         AS rms_min_mps2,
       sqrt(max(mean_square))                         AS rms_max_mps2
FROM per_pass
GROUP BY period, period_start, chainage_ref, rail_key, direction_key, rms_section
ORDER BY period_start, chainage_ref, rail, direction, rms_section
"""


def _set_variables(con, config: AggregateConfig) -> None:
    con.execute("SET TimeZone = 'UTC'")
    con.execute("SET VARIABLE period_by = ?", [config.by])
    con.execute("SET VARIABLE rms_section_m = ?", [float(config.rms_section_m)])
    con.execute("SET VARIABLE split_direction = ?", [bool(config.split_direction)])
    con.execute("SET VARIABLE route_only = ?", [bool(config.route_only)])


def _bad_json_lines(path: Path, limit: int = 5) -> tuple[int, list[str]]:
    """Count lines of `path` that are not a JSON object; describe the first few."""
    bad, where = 0, list[str]()
    opener = open
    if path.suffix == ".gz":
        import gzip

        opener = gzip.open  # type: ignore[assignment]
    with opener(path, "rt", encoding="utf-8", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                ok = isinstance(json.loads(line), dict)
            except json.JSONDecodeError:
                ok = False
            if not ok:
                bad += 1
                if len(where) < limit:
                    where.append(f"line {line_no}")
    return bad, where


def _load(con, paths: Sequence[Path], warn: IO[str], progress: bool | None) -> None:
    duckdb = import_duckdb()
    cols = ", ".join(f'"{k}" {v}' for k, v in SUMMARY_COLUMNS.items())
    con.execute(f"CREATE TABLE summaries ({cols})")
    read = ("INSERT INTO summaries SELECT * FROM read_json(?, format = 'newline_delimited', "
            "columns = ?, ignore_errors = {ignore})")
    with Progress(total=len(paths), label="aggregate: reading", unit="files", enabled=progress) as bar:
        for path in paths:
            if not path.is_file():
                raise AggregateError(f"{path}: no such summaries file")
            try:
                con.execute(read.format(ignore="false"), [str(path), SUMMARY_COLUMNS])
            except duckdb.InvalidInputException:
                # A torn last line (power cut while appending) or a corrupt line must
                # not cost the rest of the file: say where, skip those lines only.
                bad, where = _bad_json_lines(path)
                con.execute(read.format(ignore="true"), [str(path), SUMMARY_COLUMNS])
                con.execute("DELETE FROM summaries WHERE schema_version IS NULL AND section IS NULL "
                            "AND time_start_utc IS NULL")
                warn.write(f"roughlog aggregate: {path}: skipped {bad} line(s) that are not JSON "
                           f"objects ({', '.join(where)}{', ...' if bad > len(where) else ''})\n")
            except duckdb.Error as exc:
                raise AggregateError(f"{path}: cannot read as summary JSON Lines: {exc}") from None
            bar.update(1)


def _jsonable(value: Any) -> Any:
    """DuckDB result values to JSON: dates/timestamps as ISO 8601, NaN as null."""
    import datetime as dt

    if isinstance(value, dt.datetime):
        return utc_iso(value, 3)
    if isinstance(value, dt.date):
        return value.isoformat()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


def _run(con, sql: str) -> list[dict]:
    cur = con.execute(sql)
    names = [d[0] for d in cur.description]
    return [{"schema_version": SCHEMA_VERSION, **{n: _jsonable(v) for n, v in zip(names, row)}}
            for row in cur.fetchall()]


def aggregate_files(paths: Iterable[str | Path], config: AggregateConfig = AggregateConfig(),
                    warn: IO[str] | None = None, progress: bool | None = None,
                    calibration: str | Path | None = None) -> list[dict]:
    """Aggregate summary files over the passes of each day or week.

    Parameters
    ----------
    paths : summary JSON Lines files (optionally .gz).
    config : AggregateConfig.
    warn : where to write warnings (skipped lines, records left out); default stderr.
    progress : None = a progress bar on stderr if it is a terminal; False = never.
    calibration : a calibration file (`roughlog calibrate`, docs/calibration.md): every
        record is first re-compensated with the fitted track of the stretch it lies in
        (edge.depot.calibration.calibrate_records), and each section record says which
        track it used (`track`).

    Returns
    -------
    list of dict: the "section" records (band levels) then the "rms" records, each
    as described by docs/aggregate.schema.json.
    """
    warn = sys.stderr if warn is None else warn
    files = [Path(p) for p in paths]
    if not files:
        raise AggregateError("aggregate: no summaries files given")
    if calibration is not None:
        return _aggregate_calibrated(files, config, warn, progress, Path(calibration))
    duckdb = import_duckdb()
    con = duckdb.connect()
    try:
        _set_variables(con, config)
        _load(con, files, warn, progress)
        total = con.execute("SELECT count(*) FROM summaries").fetchone()[0]
        used = con.execute(f"SELECT count(*) FROM ({USABLE_SQL})").fetchone()[0]
        if used < total:
            reasons = con.execute("""
                SELECT count(*) FILTER (WHERE schema_version IS NULL OR schema_version NOT IN (1, 2)),
                       count(*) FILTER (WHERE schema_version IN (1, 2) AND chainage_ref IS DISTINCT FROM 'route'),
                       count(*) FILTER (WHERE schema_version IN (1, 2) AND (time_start_utc IS NULL OR section IS NULL)),
                       count(*) FILTER (WHERE schema_version IN (1, 2) AND len(bands_m) IS DISTINCT FROM len(levels_db))
                FROM summaries""").fetchone()
            parts = [f"{n} {what}" for n, what in zip(reasons, (
                "not schema_version 1 or 2", "not on route chainage (use --include-run-chainage)",
                "without time_start_utc or section", "with bands_m and levels_db of different lengths"))
                if n and not (what.startswith("not on route") and not config.route_only)]
            warn.write(f"roughlog aggregate: left out {total - used} of {total} records "
                       f"({'; '.join(parts)})\n")
        with Progress(total=2, label="aggregate: querying", unit="queries", enabled=progress) as bar:
            sections = _run(con, SECTION_SQL)
            bar.update(1)
            rms = _run(con, RMS_SQL)
            bar.update(1)
    finally:
        con.close()
    return sections + rms


def pass_group_key(config: AggregateConfig):
    """The key of the passes that the section query (SECTION_SQL) averages into one level:
    (period, mode, chainage_ref, rail, direction if split, section, chainage span). The
    depot's engines (edge.depot.query) group by it too before combine_passes."""
    def group(r: dict) -> tuple:
        t = str(r.get("time_start_utc") or "")
        try:
            d = _dt.datetime.fromisoformat(t.replace("Z", "+00:00")).astimezone(_dt.timezone.utc).date()
            period = d.isoformat() if config.by == "day" else "%d-W%02d" % d.isocalendar()[:2]
        except ValueError:
            period = t
        return (period, r.get("mode"), r.get("chainage_ref"), r.get("rail") or "",
                (r.get("direction") or "") if config.split_direction else "", r.get("section"),
                r.get("chainage_start_m"), r.get("chainage_end_m"))
    return group


def _aggregate_calibrated(paths: list[Path], config: AggregateConfig, warn: IO[str], progress: bool | None,
                          calibration: Path) -> list[dict]:
    """aggregate_files over the records re-compensated with a calibration file."""
    import tempfile

    from edge.depot.calibration import CalibrationError, calibrate_records, combine_passes, read_calibration

    try:
        stretches = read_calibration(calibration)
        # the rail without the wheel is surer averaged over a day's passes than in any one
        records = combine_passes(calibrate_records(read_summaries(paths, warn=warn), stretches),
                                 key=pass_group_key(config))
    except CalibrationError as exc:
        raise AggregateError(str(exc)) from None
    with tempfile.TemporaryDirectory(prefix="roughlog-calibrated-") as tmp:
        cal_path = Path(tmp) / "calibrated.jsonl"
        with open(cal_path, "w", encoding="utf-8") as f:
            write_jsonl(records, f)
        out = aggregate_files([cal_path], config, warn=warn, progress=progress)
    return attach_tracks(out, stretches)


def attach_tracks(records: list[dict], stretches: Sequence[dict]) -> list[dict]:
    """Give each "section" aggregate the fitted track of the stretch holding its middle
    (`track`: stretch_id, method and the VehicleTrack fields; null outside every stretch)."""
    by_id = {s.get("stretch_id"): s for s in stretches if s.get("kind") == "stretch"}
    for rec in records:
        if rec["kind"] != "section":
            continue
        mid = (rec["chainage_start_m"] + rec["chainage_end_m"]) / 2
        hit = [s for s in by_id.values() if s["chainage_start_m"] <= mid < s["chainage_end_m"]
               and s.get("chainage_ref") in (None, rec.get("chainage_ref"))]
        rec["track"] = ({"stretch_id": hit[0]["stretch_id"], "method": hit[0]["method"], **hit[0]["track"]}
                        if hit else None)
    return records


def write_jsonl(records: Iterable[dict], out: IO[str]) -> int:
    """Write records one JSON object a line; returns the number written."""
    n = 0
    for rec in records:
        out.write(json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")
        n += 1
    return n


def read_aggregate(path: str | Path) -> list[dict]:
    """Read an aggregate JSON Lines file (as written by `roughlog aggregate`)."""
    path = Path(path)
    records = []
    try:
        with open(path, encoding="utf-8") as f:
            for line_no, line in enumerate(f, start=1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise AggregateError(f"{path}: line {line_no}: not JSON ({exc.msg})") from None
                if not isinstance(rec, dict) or rec.get("kind") not in ("section", "rms"):
                    raise AggregateError(f"{path}: line {line_no}: not an aggregate record "
                                         "(no kind 'section' or 'rms')")
                records.append(rec)
    except OSError as exc:
        raise AggregateError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return records


def read_summaries(paths: Iterable[str | Path], warn: IO[str] | None = None) -> list[dict]:
    """Read summary JSON Lines files into a list of dicts (no DuckDB needed).

    Lines that are not JSON objects (a torn last line after a power cut) are
    skipped with a warning naming the file and line; a missing file raises
    AggregateError.
    """
    warn = sys.stderr if warn is None else warn
    records: list[dict] = []
    for path in (Path(p) for p in paths):
        bad: list[int] = []  # one warning per file, not one per line (a wrong file has thousands)
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                for line_no, line in enumerate(f, start=1):
                    if not line.strip():
                        continue
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        rec = None
                    if not isinstance(rec, dict):
                        bad.append(line_no)
                        continue
                    records.append(rec)
        except OSError as exc:
            raise AggregateError(f"{path}: cannot read summaries: {exc.strerror or exc}") from None
        if len(bad) == 1:
            warn.write(f"roughlog: {path}: line {bad[0]}: not a JSON object, skipped\n")
        elif bad:
            first = ", ".join(str(n) for n in bad[:3]) + (", ..." if len(bad) > 3 else "")
            warn.write(f"roughlog: {path}: {len(bad)} line(s) not JSON objects, skipped (lines {first})\n")
    return records
