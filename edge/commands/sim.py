"""`roughlog sim [SCENARIO] --out DIR`: a simulated run, stored as the vehicle stores its runs.

Writes DIR/raw.mcap (raw MCAP format 1, docs/formats/raw-mcap.md), DIR/truth.csv
(`distance_m,roughness_m`: the roughness under the wheel, distance from the start
of the run) and DIR/route.geojson (the route the GPS fixes lie on). SCENARIO is a
TOML file or a built-in name (docs/scenario.md); none = the paper's scenario.

Exit status: 0 done, 1 the output cannot be written, 2 bad scenario.
"""

from __future__ import annotations

import argparse
import json
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    from sim.day import builtin_day_names
    from sim.scenario import builtin_names

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        f"built-in scenarios: {', '.join(builtin_names())} (default: paper)\n"
        f"built-in service days: {', '.join(builtin_day_names())} (DIR/pass-NN/raw.mcap, rail.csv, wheel.csv, "
        "track.json, day.json)\n"
        "examples:\n"
        "  roughlog sim --out run1                    # the paper's 30.5 m at 10 m/s\n"
        "  roughlog sim paper-accel --out run2\n"
        "  roughlog sim my-scenario.toml --out run3 --json\n"
        "exit status: 0 done, 1 the output cannot be written, 2 bad scenario")
    parser.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO",
                        help="scenario TOML file or built-in name (default: paper)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (created if needed)")
    parser.add_argument("--passes", type=int, default=None, metavar="K",
                        help="a service day (docs/scenario.md): simulate only its first K passes")
    parser.add_argument("--json", action="store_true", help="print the run's report as JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_day(args: argparse.Namespace) -> int:
    """A service day: every pass's raw MCAP and route, and the truth files (docs/scenario.md)."""
    from edge.progress import Progress
    from sim.day import load_day, write_day
    from sim.scenario import ScenarioError

    try:
        day = load_day(args.scenario)
        if args.passes is not None:
            if args.passes < 1:
                raise ScenarioError(f"--passes must be >= 1, got {args.passes}")
            day = day.with_passes(args.passes)
    except ScenarioError as exc:
        print(f"roughlog sim: {exc}", file=sys.stderr)
        return 2
    from sim.day import plan_passes

    total = sum(p.duration_s for p in plan_passes(day))
    enabled = False if args.no_progress else None
    try:
        with Progress(total=total, label=f"sim {day.run.name}", unit="s", enabled=enabled) as bar:
            report = write_day(day, args.out, progress=bar.update, log=None if args.json else print)
    except ScenarioError as exc:
        print(f"roughlog sim: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"roughlog sim: cannot write {args.out}: {exc.strerror or exc}"
              + (f" ({exc.filename})" if exc.filename else ""), file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"scenario": day.run.name, **report}, indent=2))
    else:
        print(f"{day.run.name}: {report['passes']} passes, {report['duration_s']:.1f} s of recording, "
              f"{report['samples']} samples; wrote {report['dir']}/day.json, rail.csv, wheel.csv, track.json, "
              "pass-NN/raw.mcap")
    return 0


def run(args: argparse.Namespace) -> int:
    from sim.day import is_day_file

    if args.scenario is not None and is_day_file(args.scenario):
        return run_day(args)
    if args.passes is not None:
        print("roughlog sim: --passes is for a service-day scenario", file=sys.stderr)
        return 2
    from edge.progress import Progress
    from sim.run import write_scenario
    from sim.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"roughlog sim: {exc}", file=sys.stderr)
        return 2
    enabled = False if args.no_progress else None
    try:
        with Progress(total=scenario.duration_s, label=f"sim {scenario.run.name}", unit="s", enabled=enabled) as bar:
            report = write_scenario(scenario, args.out, progress=bar.update)
    except ScenarioError as exc:
        print(f"roughlog sim: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # --out not writable, disk full: said, not a traceback
        print(f"roughlog sim: cannot write {args.out}: {exc.strerror or exc}"
              + (f" ({exc.filename})" if exc.filename else ""), file=sys.stderr)
        return 1
    report = {"scenario": scenario.run.name, **report}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{scenario.run.name}: {report['length_m']:.2f} m in {report['duration_s']:.3f} s, "
              f"{report['samples']} samples x {scenario.acquisition.n_channels} ch, "
              f"{report['fixes']} GPS fixes, clipped {report['clipped']}")
        if report.get("gps_first_sentence_delay_s"):
            print(f"a fix's first NMEA sentence arrives {report['gps_first_sentence_delay_s']:.6f} s after the fix: "
                  "the GPS chainage lags the truth by the speed times that")
        if report["lead_in_m"]:
            print(f"lead-in {report['lead_in_m']:.3f} m: the roughness starts at run distance {report['lead_in_m']:.3f} m")
        print(f"wrote {report['raw']}, {report['truth']}, {report['route']}")
    return 0
