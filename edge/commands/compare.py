"""`roughlog compare SUMMARIES TRUTH.csv [--json]`: derived band levels beside the actual roughness's.

Argument parsing and printing only; the comparison (the truth profile through the
derivation's segments, Welch and EN 15610 bands, the error per band, which sections
are comparable) is `edge.depot.compare`. The worst error is taken over comparable
sections. `--offset-m` adds to the records' chainage to get the truth's distance
(a GPS latency shifts the chainage by v × latency).

Exit status: 0 done, 1 nothing comparable, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

# the library part lives in edge.depot.compare; its names stay importable from here
from edge.depot.compare import SectionComparison, compare_records, read_records, truth_levels_db

__all__ = ["SectionComparison", "compare_records", "configure", "read_records", "run", "truth_levels_db"]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "examples:\n"
        "  roughlog sim --out run1 && roughlog replay run1/raw.mcap --out run1 --set prewhiten=false \\\n"
        "      --section-origin-m 5 && roughlog compare run1/summaries.jsonl run1/truth.csv\n"
        "exit status: 0 done, 1 nothing comparable, 2 bad input")
    parser.add_argument("summaries", metavar="SUMMARIES", help="summary records (JSON Lines)")
    parser.add_argument("truth", metavar="TRUTH.csv", help="truth profile (distance_m,roughness_m)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--markdown", action="store_true", help="print Markdown tables (for docs)")
    parser.add_argument("--segment-length-m", type=float, default=4.0, help="derivation segment length (4)")
    parser.add_argument("--overlap", type=float, default=0.5, help="segment overlap (0.5)")
    parser.add_argument("--offset-m", type=float, default=0.0, help="truth distance = chainage + offset (0)")
    parser.add_argument("--channel", type=int, default=None, help="only this channel")
    parser.add_argument("--section", type=int, default=None, help="only this section index")
    parser.add_argument("--min-segments", type=int, default=1, metavar="K",
                        help="only sections whose derivation used at least K segments (default 1)")


def _fmt(x) -> str:
    return "   -  " if x is None else f"{x:6.2f}"


def run(args: argparse.Namespace) -> int:
    from sim.run import read_truth_csv

    try:
        records = read_records(args.summaries)
        dist, rough = read_truth_csv(args.truth)
        if not (args.segment_length_m > 0 and 0 <= args.overlap < 1):
            raise ValueError("--segment-length-m must be > 0 and --overlap in [0, 1)")
    except (OSError, ValueError) as exc:
        print(f"roughlog compare: {exc}", file=sys.stderr)
        return 2
    if args.channel is not None:
        records = [r for r in records if int(r.get("channel", 0)) == args.channel]
    if args.section is not None:
        records = [r for r in records if int(r["section"]) == args.section]
    records = [r for r in records if int(r["segments_used"]) >= args.min_segments]
    comps = compare_records(records, dist, rough, args.segment_length_m, args.overlap, args.offset_m)
    ok = [c for c in comps if c.comparable and c.worst_abs_error_db is not None]
    worst = max(ok, key=lambda c: float(c.worst_abs_error_db or 0.0)) if ok else None
    if args.json:
        print(json.dumps({
            "sections": [asdict(c) for c in comps],
            "comparable_sections": len(ok),
            "worst_abs_error_db": worst.worst_abs_error_db if worst else None,
            "worst_section": worst.section if worst else None,
            "worst_channel": worst.channel if worst else None,
            "worst_band_m": worst.worst_band_m if worst else None,
        }, indent=1))
    elif args.markdown:
        for c in comps:
            sp = ""
            if c.speed_min_mps is not None and c.speed_max_mps is not None:
                sp = f", {c.speed_min_mps:.2f}→{c.speed_max_mps:.2f} m/s"
            state = "" if c.comparable else f" — not comparable (derived used {c.segments_used}, truth has {c.truth_segments} segments)"
            print(f"Section {c.section} (channel {c.channel}): {c.chainage_start_m:.2f}–{c.chainage_end_m:.2f} m{sp}, "
                  f"{c.segments_used} segments{state}\n")
            print("| band (m) | derived (dB) | actual (dB) | error (dB) |")
            print("|---|---|---|---|")
            for b, d, a, e in zip(c.bands_m, c.derived_db, c.actual_db, c.error_db):
                print(f"| {b:g} | {_fmt(d).strip()} | {_fmt(a).strip()} | {_fmt(e).strip()} |")
            if c.worst_abs_error_db is not None:
                print(f"\nworst \\|error\\| {c.worst_abs_error_db:.2f} dB at {c.worst_band_m:g} m\n")
        if worst:
            print(f"worst \\|error\\| over {len(ok)} comparable section(s): {worst.worst_abs_error_db:.2f} dB "
                  f"(section {worst.section}, channel {worst.channel}, {worst.worst_band_m:g} m)")
    else:
        for c in comps:
            sp = ""
            if c.speed_min_mps is not None and c.speed_max_mps is not None:
                sp = f", {c.speed_min_mps:.2f}-{c.speed_max_mps:.2f} m/s"
            state = "" if c.comparable else f"  NOT COMPARABLE (derived used {c.segments_used}, truth has {c.truth_segments} segments)"
            print(f"section {c.section} channel {c.channel}: {c.chainage_start_m:.2f}-{c.chainage_end_m:.2f} m{sp}, "
                  f"{c.segments_used} segments{state}")
            print("  band_m   derived  actual   error")
            for b, d, a, e in zip(c.bands_m, c.derived_db, c.actual_db, c.error_db):
                print(f"  {b:<7g} {_fmt(d)}  {_fmt(a)}  {_fmt(e)}")
            if c.worst_abs_error_db is not None:
                print(f"  worst |error| {c.worst_abs_error_db:.2f} dB at {c.worst_band_m:g} m")
        if worst:
            print(f"worst |error| over {len(ok)} comparable section(s): {worst.worst_abs_error_db:.2f} dB "
                  f"(section {worst.section}, channel {worst.channel}, {worst.worst_band_m:g} m)")
    if not ok:
        print("roughlog compare: no comparable section with valid bands", file=sys.stderr)
        return 1
    return 0
