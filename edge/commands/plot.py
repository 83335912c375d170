"""`roughlog plot spectrum|track|compare|calibration`: PNG pictures of summaries, aggregates and calibrations."""

from __future__ import annotations

import argparse
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = "Needs matplotlib: pip install 'roughlog[plots]'. See docs/plots.md."
    sub = parser.add_subparsers(dest="plot_kind", metavar="KIND")
    sub.required = True

    sp = sub.add_parser("spectrum", help="one section's band levels against the ISO 3095 limit",
                        description="One section's one-third-octave band levels (dB re 1 um) against "
                                    "the ISO 3095 limit; invalid bands shaded; speed and segments in the title.")
    sp.add_argument("summaries", nargs="+", metavar="SUMMARIES", help="summary JSON Lines file(s)")
    which = sp.add_mutually_exclusive_group(required=True)
    which.add_argument("--section", type=int, metavar="N", help="section index")
    which.add_argument("--chainage", type=float, metavar="X", help="the section holding chainage X (m)")
    sp.add_argument("--psd", action="store_true", help="also draw the narrow-band roughness PSD")
    sp.add_argument("--out", metavar="FILE", help="output file (.png, .svg, .pdf; default spectrum-section-N.png)")

    tp = sub.add_parser("track", help="level along the chainage, one line per day (from an aggregate)",
                        description="Level along the chainage, one line per period, from "
                                    "`roughlog aggregate` output: one band, or the RMS acceleration.")
    tp.add_argument("aggregate", metavar="AGGREGATE", help="aggregate JSON Lines file")
    what = tp.add_mutually_exclusive_group(required=True)
    what.add_argument("--band", type=float, metavar="WAVELENGTH_M", help="band centre wavelength in m, e.g. 0.1")
    what.add_argument("--rms", action="store_true", help="RMS acceleration per RMS section")
    tp.add_argument("--from", dest="from_date", metavar="DATE", help="first period to draw (YYYY-MM-DD)")
    tp.add_argument("--to", dest="to_date", metavar="DATE", help="last period to draw (YYYY-MM-DD)")
    tp.add_argument("--out", metavar="FILE", help="output file (default track-band-W.png or track-rms.png)")

    cp = sub.add_parser("compare", help="derived band levels against the actual ones of the true profile",
                        description="Derived band levels of a simulated run against the actual levels "
                                    "of its true roughness profile (the same computation as `roughlog compare`).")
    cp.add_argument("summaries", metavar="SUMMARIES", help="summary JSON Lines file of the run")
    cp.add_argument("truth", metavar="TRUTH.csv", help="true roughness profile (distance_m, roughness_m)")
    cp.add_argument("--channel", type=int, default=None, help="channel to compare (default: the first present)")
    cp.add_argument("--offset-m", type=float, default=0.0, help="truth distance = chainage + offset (default 0)")
    cp.add_argument("--out", metavar="FILE", help="output file (default compare.png)")

    kp = sub.add_parser("calibration", help="the fitted P2 frequency and k' along the route (from roughlog calibrate)",
                        description="The fitted track per stretch along the chainage, from a `roughlog "
                                    "calibrate` file: P2 frequency and k' with their uncertainty, the "
                                    "per-section fits as markers, transitions shaded.")
    kp.add_argument("calibration", metavar="CALIBRATION", help="calibration JSON Lines file")
    kp.add_argument("--chainage-ref", default=None, help="route or run (default: the first in the file)")
    kp.add_argument("--out", metavar="FILE", help="output file (default calibration.png)")


def run(args: argparse.Namespace) -> int:
    from edge.depot.aggregate import AggregateError, read_aggregate, read_summaries

    try:
        from edge.depot import plots

        if args.plot_kind == "spectrum":
            records = read_summaries(args.summaries)
            out = args.out or (f"spectrum-section-{args.section}.png" if args.section is not None
                               else f"spectrum-chainage-{args.chainage:g}.png")
            result = plots.plot_spectrum(records, out, section=args.section,
                                         chainage_m=args.chainage, psd=args.psd)
        elif args.plot_kind == "track":
            records = read_aggregate(args.aggregate)
            out = args.out or ("track-rms.png" if args.rms else f"track-band-{args.band:g}.png")
            result = plots.plot_track(records, out, band_m=args.band, rms=args.rms,
                                      from_date=args.from_date, to_date=args.to_date)
        elif args.plot_kind == "calibration":
            from edge.depot.calibration import read_calibration

            result = plots.plot_calibration(read_calibration(args.calibration), args.out or "calibration.png",
                                            chainage_ref=args.chainage_ref)
        else:
            records = read_summaries([args.summaries])
            out = args.out or "compare.png"
            recs, actual = plots.compare_records_with_truth(records, args.truth, channel=args.channel,
                                                            offset_m=args.offset_m)
            result = plots.plot_compare(recs, actual, out)
    except ImportError as exc:
        print(f"roughlog plot: {exc}", file=sys.stderr)
        return 3
    except (AggregateError, ValueError, OSError) as exc:
        print(f"roughlog plot: {exc}", file=sys.stderr)
        return 2
    print(f"roughlog plot: wrote {result.path}", file=sys.stderr)
    return 0
