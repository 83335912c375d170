"""The `roughlog` command line.

Each sub-command lives in its own module, which defines

    def configure(parser: argparse.ArgumentParser) -> None   # add its arguments
    def run(args: argparse.Namespace) -> int                  # do it, return the exit code

and is listed once in COMMANDS below (name -> (module, one-line help)). Modules are
imported only when their command runs, so `roughlog --help` stays fast and a
command's optional dependencies (plots) are needed only by that command.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "adc": ("edge.commands.adc", "live ADC check: rate vs the method's minimum, lost/duplicated frames, clipping, its config frame"),
    "nmea": ("edge.commands.nmea", "parse a GPS capture or live port: the fixes and a tally of malformed sentences by reason"),
    "aggregate": ("edge.commands.aggregate", "average summaries over the passes of a day or week, per section and band"),
    "depot": ("edge.commands.depot", "the depot's dataset: ingest uploaded summaries into Parquet; aggregate it with DuckDB or Spark"),
    "report": ("edge.commands.report", "the network map: one HTML file, sections coloured by ISO 3095 exceedance or trend, click for spectrum"),
    "calibrate": ("edge.commands.calibrate", "fit the track (k', c' per stretch of chainage) to summaries from passes at several speeds"),
    "compare": ("edge.commands.compare", "derived band levels beside the true roughness's (same sections, segments, Welch): error per band"),
    "plot": ("edge.commands.plot", "PNG plots: a section's spectrum, levels along the line per day, derived vs actual"),
    "replay": ("edge.commands.replay", "derive summaries from raw MCAP recordings offline, as the daemon does: DIR/summaries.jsonl"),
    "convert": ("edge.commands.convert", "copy a raw recording with its accel blocks as protobuf (any MCAP tool decodes them) or binary"),
    "hil": ("edge.commands.hil", "hardware in the loop: play a simulated run over CAN + a GPS pty to the real daemon, check it, report"),
    "sim": ("edge.commands.sim", "simulate a run from a scenario: DIR/raw.mcap (as the daemon writes) + DIR/truth.csv"),
    "upload": ("edge.commands.upload", "send closed summaries/raw files to the depot server (verified, exactly once)"),
    "run": ("edge.commands.run", "the daemon (the systemd service); --simulate: the same daemon on the simulated tram"),
    "status": ("edge.commands.status", "the running daemon's live state: sources, rate, GPS, sections, disk, upload, errors"),
    "derive-demo": ("edge.commands.derive_demo", "derive section spectra from a built-in synthetic tram signal (ISO 3095 + 0.1 m corrugation, 10 m/s) and print them"),
    "check": ("edge.commands.check", "self-test before leaving the vehicle: config, sources at rate, GPS fix, clock, disk"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with `only`, just that command's module is imported
    (so one command's import problem or optional dependency never breaks another)."""
    parser = argparse.ArgumentParser(
        prog="roughlog",
        description="Rail roughness spectra (EN 15610 one-third octaves, dB re 1 um) from axle-box vibration.",
    )
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        if only is None or only == name:
            importlib.import_module(module_name).configure(p)
    return parser


class _VersionAction(argparse.Action):
    """`--version`: the version looked up when asked for, not at every start (importlib.metadata
    costs 30-60 ms: the daemon's start-up, docs/performance.md)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show program's version number and exit"):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"roughlog {version()}")
        parser.exit()


def version() -> str:
    """The installed distribution's version (pyproject.toml), or "unknown" when run from a bare tree."""
    from importlib import metadata

    try:
        return metadata.version("roughlog")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def _command_in(argv: list[str]) -> str | None:
    for token in argv:
        if token in COMMANDS:
            return token
        if not token.startswith("-"):
            return None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = _command_in(argv)
    parser = build_parser(only=command if command is not None else "")
    args = parser.parse_args(argv)
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
