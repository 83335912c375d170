"""`roughlog aggregate`: averages over passes, per section and band, per day or week."""

from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "Output: JSON Lines, one 'section' record per (period, mode, rail[, direction], section)\n"
        "with the mean-square average band levels over the passes, their number and spread,\n"
        "then one 'rms' record per RMS section (docs/aggregate.md, docs/aggregate.schema.json).\n"
        "Needs DuckDB: pip install 'roughlog[depot]'.\n"
        "exit status: 0 records written, 1 none (every summary left out), 2 bad input, 3 DuckDB missing")
    parser.add_argument("summaries", nargs="+", metavar="SUMMARIES",
                        help="summary JSON Lines files (.jsonl, optionally .gz)")
    parser.add_argument("--by", choices=("day", "week"), default="day",
                        help="average over the passes of each UTC day or ISO week (default: day)")
    parser.add_argument("--out", metavar="FILE", default=None,
                        help="write the aggregate here (default: standard output)")
    parser.add_argument("--rms-section-m", type=float, default=50.0, metavar="M",
                        help="length of the RMS acceleration sections in metres (default: 50)")
    parser.add_argument("--split-direction", action="store_true",
                        help="aggregate the two directions of travel separately")
    parser.add_argument("--include-run-chainage", action="store_true",
                        help="also use records on run chainage (distance since each run's start); "
                             "only meaningful when all runs start at the same place")
    parser.add_argument("--calibration", metavar="FILE", default=None,
                        help="re-compensate every record with the fitted track of its stretch "
                             "(a `roughlog calibrate` file; docs/calibration.md) before averaging")
    parser.add_argument("--no-progress", action="store_true", help="never draw a progress bar")


def run(args: argparse.Namespace) -> int:
    from edge.depot.aggregate import AggregateConfig, AggregateError, aggregate_files, write_jsonl

    try:
        config = AggregateConfig(by=args.by, rms_section_m=args.rms_section_m,
                                 split_direction=args.split_direction,
                                 route_only=not args.include_run_chainage)
        records = aggregate_files(args.summaries, config,
                                  progress=False if args.no_progress else None,
                                  calibration=args.calibration)
    except ImportError as exc:
        print(f"roughlog aggregate: {exc}", file=sys.stderr)
        return 3
    except (AggregateError, ValueError) as exc:
        print(f"roughlog aggregate: {exc}", file=sys.stderr)
        return 2
    if args.out is None:
        write_jsonl(records, sys.stdout)
    else:
        tmp = f"{args.out}.tmp"
        try:
            with open(tmp, "w", encoding="utf-8") as f:
                n = write_jsonl(records, f)
            import os

            os.replace(tmp, args.out)
        except OSError as exc:
            print(f"roughlog aggregate: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        n_sections = sum(1 for r in records if r["kind"] == "section")
        print(f"roughlog aggregate: wrote {n} records ({n_sections} section, {n - n_sections} rms) "
              f"to {args.out}", file=sys.stderr)
    if not records:  # nothing produced is not success
        print("roughlog aggregate: no record written: every summary was left out (see docs/aggregate.md)",
              file=sys.stderr)
        return 1
    return 0
