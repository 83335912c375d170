"""`roughlog report`: the network map, one self-contained HTML file (edge/depot/report.py)."""

from __future__ import annotations

import argparse
import sys

from edge.commands.depot import add_engine_arguments, engine_options


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = ("The route from the sections' coordinates, coloured by the exceedance of the ISO 3095\n"
                     "limit in a band or by the trend since a day; a click on a section shows its spectrum\n"
                     "against the limit and its history (docs/depot.md). Opens with no network.\n"
                     "exit status: 0 written, 2 bad input or nothing on that day, 3 engine missing")
    add_engine_arguments(parser)
    parser.add_argument("--day", required=True, metavar="DAY", help="the UTC day shown (YYYY-MM-DD)")
    parser.add_argument("--out", required=True, metavar="FILE", help="the HTML file to write")
    parser.add_argument("--band", type=float, default=0.1, metavar="M",
                        help="the band shown first, nominal wavelength in m (default 0.1; all are in the page)")
    parser.add_argument("--since", default=None, metavar="DAY",
                        help="the day the trend is taken from (default: the first day of the history)")
    parser.add_argument("--history-days", type=int, default=28, metavar="N",
                        help="days of history before DAY (default 28)")


def run(args: argparse.Namespace) -> int:
    from edge.depot.dataset import DatasetError
    from edge.depot.query import EngineError, open_engine
    from edge.depot.report import ReportError, report_data, write_report

    try:
        with open_engine(args.engine, **engine_options(args)) as engine:
            data = report_data(engine, args.dataset, args.day, band_m=args.band, since=args.since,
                               history_days=args.history_days)
        size = write_report(data, args.out)
    except ImportError as exc:
        print(f"roughlog report: {exc}", file=sys.stderr)
        return 3
    except (DatasetError, EngineError, ReportError, ValueError, OSError) as exc:
        print(f"roughlog report: {exc}", file=sys.stderr)
        return 2
    print(f"roughlog report: {args.out}: {len(data['sections'])} sections on {args.day}, {size} bytes",
          file=sys.stderr)
    return 0
