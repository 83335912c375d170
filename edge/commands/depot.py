"""`roughlog depot`: the depot server's dataset (ingest) and the queries over it (aggregate)."""

from __future__ import annotations

import argparse
import json
import os
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "The dataset's layout and schema, the engines, the timer: docs/depot.md."
    sub = parser.add_subparsers(dest="depot_command", metavar="SUBCOMMAND")
    sub.required = True
    p = sub.add_parser("ingest", help="uploaded summaries ({vehicle}/{date}/{name}) -> the Parquet dataset",
                       description="Ingest the summaries files the uploader put on the depot server into a "
                                   "hive-partitioned Parquet dataset (day=, vehicle=), with a manifest: a file "
                                   "ingested twice lands once, a torn or invalid file is quarantined with its "
                                   "reason, an interrupted ingest resumes. exit status: 0 done, 1 some files "
                                   "quarantined or partial, 2 bad arguments, 3 pyarrow missing, 4 another ingest "
                                   "holds the dataset")
    p.add_argument("upload_root", metavar="UPLOAD_ROOT", help="the upload server's root (e.g. /srv/roughlog)")
    p.add_argument("--dataset", required=True, metavar="DIR", help="the dataset directory")
    p.add_argument("--quiet", action="store_true", help="print only the summary line")
    p.set_defaults(_depot=_ingest)
    a = sub.add_parser("aggregate", help="roughlog aggregate over the dataset, with DuckDB or Spark",
                       description="The aggregations of roughlog aggregate (docs/aggregate.md) over the dataset's "
                                   "days, by DuckDB (default) or Apache Spark. exit status: 0 records written, "
                                   "1 none, 2 bad input, 3 engine missing")
    add_engine_arguments(a)
    a.add_argument("--by", choices=("day", "week"), default="day", help="average over each UTC day or ISO week")
    a.add_argument("--from", dest="first", metavar="DAY", default=None, help="first UTC day (YYYY-MM-DD)")
    a.add_argument("--to", dest="last", metavar="DAY", default=None, help="last UTC day (YYYY-MM-DD)")
    a.add_argument("--rms-section-m", type=float, default=50.0, metavar="M", help="RMS section length (default 50)")
    a.add_argument("--split-direction", action="store_true", help="the two directions of travel separately")
    a.add_argument("--include-run-chainage", action="store_true", help="also records on run chainage")
    a.add_argument("--calibration", metavar="FILE", default=None,
                   help="re-compensate every record with the fitted track of its stretch first "
                        "(a `roughlog calibrate` file; docs/calibration.md)")
    a.add_argument("--out", metavar="FILE", default=None, help="write here (default: standard output)")
    a.set_defaults(_depot=_aggregate)


def add_engine_arguments(p: argparse.ArgumentParser) -> None:
    """--dataset, --engine, --master, --memory-limit (shared with `roughlog report`)."""
    p.add_argument("--dataset", required=True, metavar="DIR", help="the dataset (roughlog depot ingest)")
    p.add_argument("--engine", choices=("duckdb", "spark"), default="duckdb",
                   help="duckdb: embedded, nothing to start (default); spark: Apache Spark (pyspark, Java 17)")
    p.add_argument("--master", default="local[2]", metavar="URL",
                   help="Spark master (default local[2]; spark://HOST:7077 for a cluster)")
    p.add_argument("--memory-limit", default=None, metavar="SIZE", help="DuckDB memory_limit, e.g. 4GB")


def engine_options(args: argparse.Namespace) -> dict:
    if args.engine == "spark":
        return {"master": args.master}
    return {"memory_limit": args.memory_limit}


def run(args: argparse.Namespace) -> int:
    return int(args._depot(args))


def _ingest(args: argparse.Namespace) -> int:
    from edge.depot.dataset import DatasetError, ingest

    def progress(r) -> None:
        if not args.quiet and sys.stderr.isatty():
            print(f"\rroughlog depot ingest: {r.files_seen} files, {r.records} records", end="", file=sys.stderr)

    try:
        result = ingest(args.upload_root, args.dataset, progress=progress)
    except ImportError as exc:
        print(f"roughlog depot ingest: {exc}", file=sys.stderr)
        return 3
    except DatasetError as exc:
        print(f"roughlog depot ingest: {exc}", file=sys.stderr)
        return 4 if "another ingest" in str(exc) else 2
    if not args.quiet and sys.stderr.isatty():
        print(file=sys.stderr)
    if not args.quiet:
        for m in result.messages:
            print(f"roughlog depot ingest: {m}", file=sys.stderr)
    print(json.dumps(result.as_dict()))
    return 1 if (result.files_quarantined or result.files_partial) else 0


def _aggregate(args: argparse.Namespace) -> int:
    from edge.depot.aggregate import AggregateConfig, write_jsonl
    from edge.depot.dataset import DatasetError
    from edge.depot.query import DayRange, EngineError, open_engine

    try:
        config = AggregateConfig(by=args.by, rms_section_m=args.rms_section_m,
                                 split_direction=args.split_direction, route_only=not args.include_run_chainage)
        days = DayRange(args.first, args.last)
    except ValueError as exc:
        print(f"roughlog depot aggregate: {exc}", file=sys.stderr)
        return 2
    try:
        with open_engine(args.engine, **engine_options(args)) as engine:
            records = engine.aggregate(args.dataset, config, days, calibration=args.calibration)
    except ImportError as exc:
        print(f"roughlog depot aggregate: {exc}", file=sys.stderr)
        return 3
    except (DatasetError, EngineError, ValueError) as exc:
        print(f"roughlog depot aggregate: {exc}", file=sys.stderr)
        return 2
    if args.out is None:
        write_jsonl(records, sys.stdout)
    else:
        tmp = f"{args.out}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            n = write_jsonl(records, f)
        os.replace(tmp, args.out)
        print(f"roughlog depot aggregate: wrote {n} records to {args.out} ({args.engine})", file=sys.stderr)
    return 0 if records else 1
