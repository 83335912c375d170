"""One query layer over the depot dataset, two engines: DuckDB (default) and Apache Spark.

The aggregations are those of `roughlog aggregate` (docs/aggregate.md): per section
and band the mean-square average over the passes of a day or ISO week,

    L̄ = 10 lg( (1/n) Σ_i 10^(L_i/10) )   dB re 1 µm,

with n_valid, the sample standard deviation of the L_i (dB), minimum and maximum;
per RMS section a_rms = sqrt(mean over passes of each pass's mean square). DuckDB
runs exactly `edge.depot.aggregate.SECTION_SQL` and `RMS_SQL` over a view
`summaries` of the Parquet dataset (edge/depot/dataset.py); Spark runs
`SPARK_SECTION_SQL` and `SPARK_RMS_SQL`, the same queries in Spark SQL. Both give
the same records (tests/test_depot_engines.py compares them to 1e-9 dB), as
described by docs/aggregate.schema.json. The engines parallelise; nothing here does.

Engines are looked up by name in `ENGINES` and imported only when opened (the
python-can registry's shape): `open_engine("duckdb")`, `open_engine("spark",
master="local[2]")`. Each is a `QueryEngine`: `aggregate(dataset, config, days)`,
`section_history(...)`, `close()`.
"""

from __future__ import annotations

import abc
import datetime as _dt
import importlib
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edge.core.utc import utc_iso
from edge.depot.aggregate import RMS_SQL, SCHEMA_VERSION, SECTION_SQL, AggregateConfig
from edge.depot.dataset import SUMMARIES_DIR, DatasetError, parquet_glob
from edge.errors import RoughlogError

__all__ = [
    "DayRange",
    "ENGINES",
    "EngineError",
    "QueryEngine",
    "SPARK_RMS_SQL",
    "SPARK_SECTION_SQL",
    "open_engine",
]


class EngineError(RoughlogError, RuntimeError):
    """A query engine that cannot be opened or failed (the message names the engine)."""


@dataclass(frozen=True)
class DayRange:
    """The UTC days to read (inclusive, `YYYY-MM-DD`; None = open end): the `day`
    partitions, so the other days' files are not opened."""

    first: str | None = None
    last: str | None = None

    def __post_init__(self) -> None:
        for name in ("first", "last"):
            v = getattr(self, name)
            if v is not None:
                try:
                    ok = _dt.date.fromisoformat(v).isoformat() == v
                except (TypeError, ValueError):
                    ok = False
                if not ok:
                    raise ValueError(f"day range: {name} {v!r} is not a YYYY-MM-DD day")
        if self.first is not None and self.last is not None and self.first > self.last:
            raise ValueError(f"day range: {self.first} is after {self.last}")

    def where(self) -> str:
        """The SQL condition on the `day` partition (values checked in __post_init__)."""
        conds = []
        if self.first is not None:
            conds.append(f"day >= '{self.first}'")
        if self.last is not None:
            conds.append(f"day <= '{self.last}'")
        return " AND ".join(conds) or "TRUE"


def _jsonable(value: Any) -> Any:
    """Result values to JSON: timestamps as ISO 8601 UTC (naive = UTC), dates as
    YYYY-MM-DD, NaN as null (edge.depot.aggregate does the same)."""
    if isinstance(value, _dt.datetime):
        return utc_iso(value, 3)
    if isinstance(value, _dt.date):
        return value.isoformat()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _records(names: Sequence[str], rows) -> list[dict]:
    out = []
    for row in rows:
        rec = {"schema_version": SCHEMA_VERSION, **{n: _jsonable(v) for n, v in zip(names, row)}}
        if rec.get("vehicles") == []:
            rec["vehicles"] = None  # DuckDB's list() over no vehicle is null; Spark's is []
        out.append(rec)
    return out


def _check_dataset(dataset: str | Path) -> Path:
    root = Path(dataset)
    if not (root / SUMMARIES_DIR).is_dir() or not any((root / SUMMARIES_DIR).glob("*/*/*.parquet")):
        raise DatasetError(f"{root}: no dataset here (no {SUMMARIES_DIR}/day=*/vehicle=*/*.parquet; "
                           "run roughlog depot ingest first)")
    return root


class QueryEngine(abc.ABC):
    """The aggregations over a depot dataset. Subclasses: DuckDBEngine, SparkEngine.

    A subclass defines `summaries` (the dataset's days as a view), `_run` (one of the
    two aggregations over it), `_calibrate` (the view replaced by its rows
    re-compensated and the passes of each group combined, edge.depot.dataset.calibrated_rows
    with edge.depot.aggregate.pass_group_key) and `_count`.
    """

    name = "abstract"

    @abc.abstractmethod
    def _view(self, dataset: Path, days: DayRange) -> None:
        """Define the view `summaries`: the dataset's rows of the days `days`."""

    @abc.abstractmethod
    def _run(self, config: AggregateConfig, which: str) -> list[dict]:
        """The "section" or "rms" aggregation over `summaries` (docs/aggregate.schema.json)."""

    @abc.abstractmethod
    def _calibrate(self, stretches: list[dict], config: AggregateConfig) -> None:
        """Replace `summaries` by its rows re-compensated with the calibration `stretches`,
        the passes that `config`'s section query averages combined (combine_passes)."""

    @abc.abstractmethod
    def _count(self) -> int:
        """The number of rows of `summaries`."""

    def aggregate(self, dataset: str | Path, config: AggregateConfig = AggregateConfig(),
                  days: DayRange = DayRange(), calibration: str | Path | None = None) -> list[dict]:
        """The "section" records then the "rms" records of the dataset's days `days`,
        as `roughlog aggregate` writes them (docs/aggregate.md). With `calibration` (a
        `roughlog calibrate` file) every record is first re-compensated with the track
        of its stretch and each section record names it (`track`), as
        `roughlog aggregate --calibration` does."""
        self._view(_check_dataset(dataset), days)
        stretches = None
        if calibration is not None:
            from edge.depot.calibration import CalibrationError, read_calibration

            try:
                stretches = read_calibration(calibration)
            except CalibrationError as exc:
                raise DatasetError(str(exc)) from None
            self._calibrate(stretches, config)
        out = self._run(config, "section") + self._run(config, "rms")
        if stretches is not None:
            from edge.depot.aggregate import attach_tracks

            attach_tracks(out, stretches)
        return out

    def sections(self, dataset: str | Path, config: AggregateConfig = AggregateConfig(),
                 days: DayRange = DayRange()) -> list[dict]:
        """The "section" records only."""
        self._view(_check_dataset(dataset), days)
        return self._run(config, "section")

    def count(self, dataset: str | Path, days: DayRange = DayRange()) -> int:
        """The number of summary records in the days `days`."""
        self._view(_check_dataset(dataset), days)
        return self._count()

    def close(self) -> None:
        """Release the engine (the Spark session; DuckDB's connection)."""

    def __enter__(self) -> QueryEngine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DuckDBEngine(QueryEngine):
    """DuckDB, embedded: nothing to start. Runs edge.depot.aggregate's own SQL.

    memory_limit : DuckDB's memory_limit (e.g. "2GB"); None = DuckDB's default (80 %
        of the RAM). threads : None = one per core.
    """

    name = "duckdb"

    def __init__(self, memory_limit: str | None = None, threads: int | None = None) -> None:
        from edge.depot.aggregate import import_duckdb

        self._duckdb = import_duckdb()
        self._con = self._duckdb.connect()
        self._con.execute("SET enable_progress_bar = false")  # it would write to our stdout
        if memory_limit is not None:
            self._con.execute(f"SET memory_limit = '{_plain(memory_limit)}'")
        if threads is not None:
            self._con.execute(f"SET threads = {int(threads)}")

    def _view(self, dataset: Path, days: DayRange) -> None:
        self._con.execute(
            "CREATE OR REPLACE TEMP VIEW summaries AS SELECT * FROM read_parquet("
            f"'{_plain(parquet_glob(dataset))}', hive_partitioning = true, "
            "hive_types = {'day': VARCHAR, 'vehicle': VARCHAR}) "
            f"WHERE {days.where()}")

    def _count(self) -> int:
        return int(self._con.execute("SELECT count(*) FROM summaries").fetchone()[0])

    def _calibrate(self, stretches: list[dict], config: AggregateConfig) -> None:
        import pyarrow as pa

        from edge.depot.aggregate import pass_group_key
        from edge.depot.dataset import arrow_schema, calibrated_rows

        rows = self._con.sql("SELECT * FROM summaries").to_arrow_table().to_pylist()
        self._calibrated = pa.Table.from_pylist(list(calibrated_rows(rows, stretches, key=pass_group_key(config))),
                                                schema=arrow_schema(partitions=True))
        self._con.register("summaries_calibrated", self._calibrated)
        self._con.execute("CREATE OR REPLACE TEMP VIEW summaries AS SELECT * FROM summaries_calibrated")

    def _run(self, config: AggregateConfig, which: str) -> list[dict]:
        from edge.depot.aggregate import _set_variables

        _set_variables(self._con, config)
        try:
            cur = self._con.execute(SECTION_SQL if which == "section" else RMS_SQL)
            return _records([d[0] for d in cur.description], cur.fetchall())
        except self._duckdb.Error as exc:
            raise EngineError(f"duckdb: {exc}") from None

    def close(self) -> None:
        self._con.close()


def _plain(s: str) -> str:
    """A value put into SQL text: refused if it could end the literal."""
    if "'" in s or "\\" in s or "\n" in s:
        raise ValueError(f"{s!r}: quotes, backslashes and newlines are not allowed here")
    return s


# --- Spark SQL: the same queries ------------------------------------------------------
#
# Spark SQL has no getvariable(): the four settings are put into the text as
# literals ({period_by} etc., checked by AggregateConfig). `list(x ORDER BY band_m
# DESC)` becomes a sort of collected structs; `unnest` of three lists becomes
# `inline(arrays_zip(...))` (both pad the shorter lists with null); the ISO week is
# yearofweek/weekofyear (ISO 8601 in both engines).

SPARK_USABLE_SQL = """
SELECT *, to_timestamp(time_start_utc) AS t_utc
FROM summaries
WHERE schema_version IN (1, 2)
  AND time_start_utc IS NOT NULL
  AND section IS NOT NULL
  AND size(bands_m) = size(levels_db)
  AND (chainage_ref = 'route' OR NOT {route_only})
"""

_SPARK_KEYED_SQL = """
keyed AS (
    SELECT *,
           CASE '{period_by}'
                WHEN 'day' THEN date_format(t_utc, 'yyyy-MM-dd')
                ELSE concat(CAST(extract(YEAROFWEEK FROM t_utc) AS STRING), '-W',
                            lpad(CAST(weekofyear(t_utc) AS STRING), 2, '0')) END AS period,
           CAST(date_trunc('{period_by}', t_utc) AS DATE)                        AS period_start,
           coalesce(rail, '')                                                    AS rail_key,
           CASE WHEN {split_direction} THEN coalesce(direction, '') ELSE '' END  AS direction_key
    FROM usable
)"""

_SPARK_KEYS = ("period, period_start, mode, chainage_ref, rail_key, direction_key, "
               "section, chainage_start_m, chainage_end_m")

SPARK_SECTION_SQL = f"""
WITH usable AS ({SPARK_USABLE_SQL}),
{_SPARK_KEYED_SQL},
band_rows AS (
    SELECT {_SPARK_KEYS},
           round(z.b, 6) AS band_m, z.l AS level_db, z.m AS limit_db
    FROM keyed
    LATERAL VIEW inline(arrays_zip(bands_m, levels_db, limit_db)) z AS b, l, m
),
per_band AS (
    SELECT {_SPARK_KEYS}, band_m,
           10 * log10(avg(power(10, level_db / 10))) AS level_db,   -- mean square, back to dB
           count(level_db)                           AS n_valid,
           stddev_samp(level_db)                     AS std_db,
           min(level_db)                             AS min_db,
           max(level_db)                             AS max_db,
           max(limit_db)                             AS limit_db
    FROM band_rows
    GROUP BY {_SPARK_KEYS}, band_m
),
per_section_bands AS (
    SELECT {_SPARK_KEYS},
           sort_array(collect_list(named_struct('band_m', band_m, 'level_db', level_db, 'n_valid', n_valid,
                                                'std_db', std_db, 'min_db', min_db, 'max_db', max_db,
                                                'limit_db', limit_db)), false) AS b
    FROM per_band
    GROUP BY {_SPARK_KEYS}
),
per_section AS (
    SELECT {_SPARK_KEYS},
           count(*)                                   AS n_passes,
           count(DISTINCT run_id)                     AS n_runs,
           array_sort(collect_set(vehicle_id))        AS vehicles,
           CAST(min(t_utc) AS TIMESTAMP_NTZ)          AS time_first_utc,
           CAST(max(t_utc) AS TIMESTAMP_NTZ)          AS time_last_utc,
           avg(speed_mean_mps)                        AS speed_mean_mps,
           avg(lat_deg)                               AS lat_deg,
           avg(lon_deg)                               AS lon_deg
    FROM keyed
    GROUP BY {_SPARK_KEYS}
)
SELECT 'section'                                 AS kind,
       '{{period_by}}'                           AS `by`,
       period, period_start, mode, chainage_ref,
       nullif(rail_key, '')                      AS rail,
       nullif(direction_key, '')                 AS direction,
       section, chainage_start_m, chainage_end_m,
       n_passes, n_runs, vehicles, time_first_utc, time_last_utc,
       speed_mean_mps, lat_deg, lon_deg,
       transform(b, x -> x.band_m)               AS bands_m,
       transform(b, x -> x.level_db)             AS levels_db,
       transform(b, x -> x.n_valid)              AS n_valid,
       transform(b, x -> x.std_db)               AS std_db,
       transform(b, x -> x.min_db)               AS min_db,
       transform(b, x -> x.max_db)               AS max_db,
       transform(b, x -> x.limit_db)             AS limit_db,
       transform(b, x -> x.level_db - x.limit_db) AS exceedance_db
FROM per_section JOIN per_section_bands
     USING (period, period_start, mode, chainage_ref, rail_key, direction_key,
            section, chainage_start_m, chainage_end_m)
ORDER BY period_start, chainage_ref, mode, rail, direction, chainage_start_m, section
"""

SPARK_RMS_SQL = f"""
WITH usable AS ({SPARK_USABLE_SQL}),
{_SPARK_KEYED_SQL},
per_pass AS (
    SELECT period, period_start, chainage_ref, rail_key, direction_key,
           CAST(floor((chainage_start_m + chainage_end_m) / 2 / {{rms_section_m}}) AS BIGINT) AS rms_section,
           coalesce(vehicle_id, '') AS vehicle_key, coalesce(run_id, '') AS run_key,
           channel, coalesce(direction, '') AS pass_direction,
           avg(rms_accel_mps2 * rms_accel_mps2) AS mean_square,
           count(*)                             AS n_records
    FROM keyed
    WHERE rms_accel_mps2 IS NOT NULL AND chainage_start_m IS NOT NULL AND chainage_end_m IS NOT NULL
    GROUP BY period, period_start, chainage_ref, rail_key, direction_key,
             CAST(floor((chainage_start_m + chainage_end_m) / 2 / {{rms_section_m}}) AS BIGINT),
             coalesce(vehicle_id, ''), coalesce(run_id, ''), channel, coalesce(direction, '')
)
SELECT 'rms'                                          AS kind,
       '{{period_by}}'                                AS `by`,
       period, period_start, chainage_ref,
       nullif(rail_key, '')                           AS rail,
       nullif(direction_key, '')                      AS direction,
       rms_section,
       {{rms_section_m}}                              AS rms_section_m,
       rms_section * {{rms_section_m}}                AS chainage_start_m,
       (rms_section + 1) * {{rms_section_m}}          AS chainage_end_m,
       count(*)                                       AS n_passes,
       sum(n_records)                                 AS n_records,
       sqrt(avg(mean_square))                         AS rms_accel_mps2,
       sqrt(min(mean_square))                         AS rms_min_mps2,
       sqrt(max(mean_square))                         AS rms_max_mps2
FROM per_pass
GROUP BY period, period_start, chainage_ref, rail_key, direction_key, rms_section
ORDER BY period_start, chainage_ref, rail, direction, rms_section
"""


def spark_sql(which: str, config: AggregateConfig) -> str:
    """The Spark SQL text of the "section" or "rms" aggregation with `config` filled in."""
    sql = SPARK_SECTION_SQL if which == "section" else SPARK_RMS_SQL
    values = {"period_by": config.by, "rms_section_m": repr(float(config.rms_section_m)) + "D",
              "split_direction": "true" if config.split_direction else "false",
              "route_only": "true" if config.route_only else "false"}
    for k, v in values.items():
        sql = sql.replace("{" + k + "}", v)
    return sql


def _spark_schema():
    """The dataset's Spark schema: RECORD_COLUMNS and the two partition keys (strings), so
    that no file's footer has to be read to learn it."""
    from pyspark.sql import types as T

    from edge.depot.dataset import PARTITION_KEYS, RECORD_COLUMNS

    kinds = {"int32": T.IntegerType(), "int64": T.LongType(), "double": T.DoubleType(), "string": T.StringType(),
             "list<double>": T.ArrayType(T.DoubleType()), "list<string>": T.ArrayType(T.StringType())}
    return T.StructType([T.StructField(k, kinds[v]) for k, v in RECORD_COLUMNS.items()]
                        + [T.StructField(k, T.StringType()) for k in PARTITION_KEYS])


class SparkEngine(QueryEngine):
    """Apache Spark (pyspark): `master` "local[2]" on one machine, "spark://host:7077"
    (or yarn, k8s://...) for a cluster that can read the dataset's path.

    The session binds to 127.0.0.1 when the master is local. `conf` adds Spark settings
    (e.g. {"spark.driver.memory": "2g"}).
    """

    name = "spark"

    def __init__(self, master: str = "local[2]", conf: dict[str, str] | None = None) -> None:
        try:
            from pyspark.sql import SparkSession
        except ImportError as exc:
            raise ImportError("--engine spark needs pyspark (and Java 17): pip install 'roughlog[spark]'") from exc
        local = master.startswith("local")
        if local:
            os.environ.setdefault("SPARK_LOCAL_IP", "127.0.0.1")
        settings = {
            "spark.sql.session.timeZone": "UTC",
            "spark.ui.enabled": "false",
            "spark.ui.showConsoleProgress": "false",
            # small partitions for one machine's cores; a cluster sets its own
            "spark.sql.shuffle.partitions": "8",
            # day=... and vehicle=... stay strings (a vehicle "007" is not the number 7)
            "spark.sql.sources.partitionColumnTypeInference.enabled": "false",
            "spark.driver.memory": "1g",
        }
        if local:
            settings.update({"spark.driver.host": "127.0.0.1", "spark.driver.bindAddress": "127.0.0.1"})
        settings.update(conf or {})
        builder = SparkSession.builder.master(master).appName("roughlog-depot")
        for k, v in settings.items():
            builder = builder.config(k, v)
        try:
            self._spark = builder.getOrCreate()
        except Exception as exc:  # noqa: BLE001 - py4j/Java start-up errors have no common base
            raise EngineError(f"spark: cannot start a session on {master}: {exc}") from None
        self._spark.sparkContext.setLogLevel("ERROR")

    @property
    def session(self):
        return self._spark

    def _view(self, dataset: Path, days: DayRange) -> None:
        root = str((dataset / SUMMARIES_DIR).resolve())
        df = self._spark.read.option("basePath", root).schema(_spark_schema()).parquet(root)
        df.createOrReplaceTempView("summaries_all")
        self._spark.sql(f"SELECT * FROM summaries_all WHERE {days.where()}").createOrReplaceTempView("summaries")

    def _count(self) -> int:
        return int(self._spark.sql("SELECT count(*) FROM summaries").collect()[0][0])

    def _calibrate(self, stretches: list[dict], config: AggregateConfig) -> None:
        # the re-compensation runs in Spark's Python workers, one group of passes at a time
        # (the section query's key: combine_passes needs a group's passes together; on a
        # cluster, roughlog[depot] must be installed on the executors)
        from edge.depot.aggregate import pass_group_key

        schema = _spark_schema()
        names = schema.fieldNames()
        key = pass_group_key(config)

        def calibrate_group(group):
            from edge.depot.dataset import calibrated_rows

            for new in calibrated_rows(list(group[1]), stretches, key=key):
                yield tuple(new.get(n) for n in names)

        rdd = (self._spark.table("summaries").rdd.map(lambda r: r.asDict())
               .groupBy(key).flatMap(calibrate_group))
        self._spark.createDataFrame(rdd, schema).createOrReplaceTempView("summaries")

    def _run(self, config: AggregateConfig, which: str) -> list[dict]:
        df = self._spark.sql(spark_sql(which, config))
        names = df.columns
        return _records(names, (tuple(r) for r in df.collect()))

    def close(self) -> None:
        self._spark.stop()


# name -> (module, class): imported only when opened
ENGINES: dict[str, tuple[str, str]] = {
    "duckdb": ("edge.depot.query", "DuckDBEngine"),
    "spark": ("edge.depot.query", "SparkEngine"),
}


def open_engine(name: str = "duckdb", **options: Any) -> QueryEngine:
    """The engine `name` ("duckdb" or "spark") with its options (DuckDBEngine: memory_limit,
    threads; SparkEngine: master, conf). Raises ValueError for an unknown name,
    ImportError when the engine's package is not installed."""
    try:
        module, cls = ENGINES[name]
    except KeyError:
        raise ValueError(f"unknown query engine {name!r}; known: {', '.join(ENGINES)}") from None
    engine = getattr(importlib.import_module(module), cls)(**options)
    assert isinstance(engine, QueryEngine)
    return engine
