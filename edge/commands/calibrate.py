"""`roughlog calibrate`: the track (k', c' per stretch of chainage) fitted to the summaries."""

from __future__ import annotations

import argparse
import os
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "Input: summaries with the calibration payload (derivation key calibration_data = true,\n"
        "schema_version 2). Output: JSON Lines, one 'stretch' record per stretch of constant\n"
        "track found along the chainage, with the fitted parameters, their uncertainty and the\n"
        "goodness of fit (docs/calibration.md, docs/calibration.schema.json).")
    parser.add_argument("summaries", nargs="+", metavar="SUMMARIES", help="summary JSON Lines files")
    parser.add_argument("--out", metavar="FILE", required=True, help="write the calibration here")
    parser.add_argument("--penalty", type=float, default=25.0,
                        help="cost of a stretch boundary (chi^2 units; larger: fewer stretches; default 25)")
    parser.add_argument("--fit-contact", action="store_true", help="also fit the contact stiffness k_H")
    parser.add_argument("--axle-spacing", type=float, default=0.0, metavar="M",
                        help="fit with the coupled H of the bogie's two wheels this far apart on one rail "
                             "(e.g. 1.8; default 0: the single wheel; docs/calibration.md)")


def run(args: argparse.Namespace) -> int:
    from edge.depot.aggregate import AggregateError, read_summaries, write_jsonl
    from edge.depot.calibration import CalibrationError, FitConfig, calibrate

    try:
        records = read_summaries(args.summaries)
        if not (args.axle_spacing >= 0):
            raise CalibrationError(f"--axle-spacing must be >= 0 m, got {args.axle_spacing}")
        config = FitConfig(penalty=args.penalty, fit_contact=args.fit_contact, axle_spacing_m=args.axle_spacing)
        out, skipped = calibrate(records, config=config)
    except (AggregateError, CalibrationError) as exc:
        print(f"roughlog calibrate: {exc}", file=sys.stderr)
        return 2
    tmp = f"{args.out}.tmp"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            write_jsonl(out, f)
        os.replace(tmp, args.out)
    except OSError as exc:
        print(f"roughlog calibrate: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if skipped:
        print(f"roughlog calibrate: {skipped} record(s) without a calibration payload not used", file=sys.stderr)
    for s in out:
        if s["kind"] == "wheel":
            n_ok = sum(v is not None for v in s["levels_db"])
            print(f"wheel {s['vehicle_id']}/{s['sensor_id']}/ch{s['channel']}: C {s['circumference_m']:.3f} m, "
                  f"{s['n_sections']} sections, {n_ok} of {len(s['levels_db'])} bands told from the rail")
            continue
        sig = s["sigma_rel"]
        if s["method"] == "transition":
            print(f"{s['stretch_id']}: {s['chainage_start_m']:.0f}-{s['chainage_end_m']:.0f} m  transition "
                  f"(too short to be a track of its own: not fitted, not calibrated)  passes {s['n_passes']}")
            continue
        print(f"{s['stretch_id']}: {s['chainage_start_m']:.0f}-{s['chainage_end_m']:.0f} m  {s['method']:<11} "
              f"k' {s['track']['foundation_stiffness_n_per_m2'] / 1e6:7.1f} MN/m2 "
              f"(+-{100 * sig.get('foundation_stiffness_n_per_m2', 0):.1f} %)  "
              f"c' {s['track']['foundation_damping_ns_per_m2'] / 1e3:6.1f} kNs/m2 "
              f"(+-{100 * sig.get('foundation_damping_ns_per_m2', 0):.1f} %)  P2 {s['p2_hz']:.1f} Hz  "
              f"passes {s['n_passes']}  rms {s['rms_residual_db']:.2f} dB  {' '.join(s['flags'])}")
    print(f"roughlog calibrate: wrote {len(out)} record(s) to {args.out}", file=sys.stderr)
    return 0
