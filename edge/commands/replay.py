"""`roughlog replay RAW.mcap... --out DIR`: the derivation offline, as the daemon does it on the tram.

Reads raw MCAP recordings (docs/formats/raw-mcap.md; torn files up to where they
were cut), feeds their accel blocks and raw NMEA lines in reception order through
`edge.pipeline.Pipeline` (timeline -> derivation), so the position comes from the
recorded GPS exactly as on the vehicle, and writes DIR/summaries.jsonl (one
section per channel a line, docs/summary.schema.json).

Files are taken in the order given; consecutive files of one run (same run_id,
rate and channels: a rotated series) continue one pipeline, a new run starts a new one.

Derivation parameters: `--set KEY=VALUE` (any `edge.derivation.DerivationConfig`
key, TOML value, e.g. `--set prewhiten=false --set v_min_mps=3.0`), or
`--config FILE` with a `[derivation]` table. `--section-origin-m X` lays the
section grid from chainage X.

Exit status: 0 done, 1 a file could not be read at all or the output not written, 2 bad options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
from dataclasses import dataclass
from typing import Iterable, Iterator


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "examples:\n"
        "  roughlog replay run1/raw.mcap --out run1\n"
        "  roughlog replay /var/lib/roughlog/raw/*.mcap --out /tmp/replayed --route line4.geojson\n"
        "  roughlog replay run1/raw.mcap --out run1 --set prewhiten=false --section-origin-m 5\n"
        "exit status: 0 done, 1 a file could not be read or the output not written, 2 bad options")
    parser.add_argument("raw", nargs="+", metavar="RAW.mcap", help="raw recordings, in order")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (DIR/summaries.jsonl)")
    parser.add_argument("--config", metavar="FILE", help="TOML file whose [derivation] table sets the derivation")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="a derivation parameter (TOML value), repeatable")
    parser.add_argument("--section-origin-m", type=float, default=0.0, metavar="X",
                        help="chainage where section 0 starts (default 0)")
    parser.add_argument("--route", metavar="FILE", help="route file (GeoJSON/CSV): chainage along it")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def derivation_config(config_file: str | None, settings: Iterable[str]):
    """DerivationConfig from an optional TOML [derivation] table plus KEY=VALUE overrides."""
    from edge.core.derivation import DerivationConfig

    values: dict = {}
    if config_file:
        with open(config_file, "rb") as f:
            doc = tomllib.load(f)
        values.update(doc.get("derivation", {}))
    for item in settings:
        if "=" not in item:
            raise ValueError(f"--set needs KEY=VALUE, got {item!r}")
        key, text = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word: take it as a string
        values[key.strip()] = value
    return DerivationConfig.from_mapping(values, "derivation")


@dataclass
class ReplayReport:
    files: int = 0
    torn_files: int = 0
    malformed_messages: int = 0
    runs: int = 0
    records: int = 0
    blocks: int = 0
    nmea_lines: int = 0


def replay_files(paths: Iterable[str], config=None, route=None, report: ReplayReport | None = None,
                 progress=None) -> Iterator[dict]:
    """Summary records of raw recordings, in order (see the module docstring).

    `config` is an `edge.pipeline.PipelineConfig`; `progress(n_bytes)` is called per file.
    Raises RawFormatError for a file that is not a raw recording at all.
    """
    from edge.formats import rawlog
    from edge.core.pipeline import Pipeline, PipelineConfig, PipelineMeta

    config = config or PipelineConfig()
    report = report if report is not None else ReplayReport()
    pipeline = None
    key = None
    for path in paths:
        reader = rawlog.RawReader(path)
        report.files += 1
        for item in reader:
            if isinstance(item, rawlog.RunMetadata):
                k = (item.run_id, item.sample_rate_hz, item.n_channels)
                if pipeline is None or k != key:
                    if pipeline is not None:
                        yield from _counted(pipeline.flush(), report)
                    pipeline = Pipeline(PipelineMeta.from_run_metadata(item), item.sample_rate_hz, item.n_channels,
                                        config, route=route)
                    key = k
                    report.runs += 1
            elif isinstance(item, rawlog.AccelBlock):
                report.blocks += 1
                yield from _counted(pipeline.push_block(item.to_sample_block()), report)
            elif isinstance(item, rawlog.NmeaMessage):
                report.nmea_lines += 1
                yield from _counted(pipeline.push_nmea(item.text, item.receive_monotonic_ns * 1e-9), report)
        if reader.torn:
            report.torn_files += 1
        report.malformed_messages += reader.malformed
        if progress is not None:
            progress(os.path.getsize(path))
    if pipeline is not None:
        yield from _counted(pipeline.flush(), report)


def _counted(records, report: ReplayReport):
    for r in records:
        report.records += 1
        yield r


def run(args: argparse.Namespace) -> int:
    from edge.core.params import ParameterError
    from edge.core.pipeline import PipelineConfig
    from edge.progress import Progress
    from edge.formats.rawlog import RawFormatError

    try:
        deriv = derivation_config(args.config, args.set)
        config = PipelineConfig(derivation=deriv, section_origin_m=args.section_origin_m)
        route = None
        if args.route:
            from edge.core.route import Route

            route = Route.from_file(args.route)
    except (ValueError, ParameterError, OSError, tomllib.TOMLDecodeError) as exc:
        print(f"roughlog replay: {exc}", file=sys.stderr)
        return 2
    for p in args.raw:
        if not os.path.isfile(p):
            print(f"roughlog replay: {p}: no such file", file=sys.stderr)
            return 1
    out_path = os.path.join(args.out, "summaries.jsonl")
    report = ReplayReport()
    total = sum(os.path.getsize(p) for p in args.raw)
    tmp = out_path + ".part"
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as exc:  # --out under a file, read-only: said, not a traceback
        print(f"roughlog replay: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    try:
        with Progress(total=total, label="replay", unit="B", enabled=False if args.no_progress else None) as bar, \
                open(tmp, "w", encoding="utf-8") as f:
            for rec in replay_files(args.raw, config, route, report, progress=bar.update):
                f.write(json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")
    except RawFormatError as exc:
        print(f"roughlog replay: {exc}", file=sys.stderr)
        os.unlink(tmp)
        return 1
    except ValueError as exc:  # e.g. a sample rate below the method's minimum
        print(f"roughlog replay: {exc}", file=sys.stderr)
        os.unlink(tmp)
        return 2
    os.replace(tmp, out_path)
    torn = f", {report.torn_files} torn (read up to the cut)" if report.torn_files else ""
    print(f"{report.files} file(s){torn}, {report.runs} run(s), {report.blocks} accel blocks, "
          f"{report.nmea_lines} NMEA lines -> {report.records} records in {out_path}")
    return 0
