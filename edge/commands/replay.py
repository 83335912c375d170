"""`roughlog replay RAW.mcap... --out DIR`: the derivation offline, as the daemon does it on the tram.

Reads raw MCAP recordings (docs/formats/raw-mcap.md; torn files up to where they
were cut), feeds their accel blocks and raw NMEA lines in reception order through
`edge.core.pipeline.Pipeline` (timeline -> derivation), so the position comes from the
recorded GPS exactly as on the vehicle, and writes DIR/summaries.jsonl (one
section per channel a line, docs/summary.schema.json).

Files are taken in the order given; consecutive files of one run (same run_id,
rate and channels: a rotated series) continue one pipeline, a new run starts a new one.

Configuration: `--config FILE` is the daemon's own TOML (docs/config.md; its
`[derivation]` and `[vehicle_track]` tables are used, the file is validated as the
daemon validates it), `--set KEY=VALUE` overrides one key (a
`edge.core.derivation.DerivationConfig` key, TOML value, e.g. `--set prewhiten=false`;
`--set vehicle_track.wheel_mass_kg=900` for the vehicle-track). `--section-origin-m
X` lays the section grid from chainage X.

Vehicle-track: the recording's own (the run metadata states it,
edge.core.provenance) unless the configuration sets `[vehicle_track]`; then that one,
and a `vehicle-track-mismatch` warning names every parameter that differs from the
recording's. The summary says which was used; every record carries it.

Exit status: 0 done, 1 a file could not be read at all, the output not written or no record derived,
2 bad options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
import dataclasses
from dataclasses import dataclass, field
from typing import Iterable, Iterator


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "examples:\n"
        "  roughlog replay run1/raw.mcap --out run1\n"
        "  roughlog replay /var/lib/roughlog/raw/*.mcap --out /tmp/replayed --route line4.geojson\n"
        "  roughlog replay run1/raw.mcap --out run1 --set prewhiten=false --section-origin-m 5\n"
        "exit status: 0 done, 1 a file could not be read, the output not written or no record derived, "
        "2 bad options")
    parser.add_argument("raw", nargs="+", metavar="RAW.mcap", help="raw recordings, in order")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (DIR/summaries.jsonl)")
    parser.add_argument("--config", metavar="FILE",
                        help="the daemon's TOML (docs/config.md): its [derivation] and [vehicle_track] are used")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="a derivation parameter (TOML value), or vehicle_track.NAME=VALUE; repeatable")
    parser.add_argument("--section-origin-m", type=float, default=0.0, metavar="X",
                        help="chainage where section 0 starts (default 0)")
    parser.add_argument("--route", metavar="FILE", help="route file (GeoJSON/CSV): chainage along it")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")


def replay_mapping(config_file: str | None, settings: Iterable[str]) -> dict:
    """The daemon-format mapping: the TOML file (if any) with the KEY=VALUE overrides applied."""
    mapping: dict = {}
    if config_file:
        with open(config_file, "rb") as f:
            mapping = tomllib.load(f)
    for item in settings:
        if "=" not in item:
            raise ValueError(f"--set needs KEY=VALUE, got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word: take it as a string
        if key.startswith("vehicle_track."):
            mapping.setdefault("vehicle_track", {})[key.split(".", 1)[1]] = value
        else:
            mapping.setdefault("derivation", {})[key] = value
    return mapping


def derivation_config(config_file: str | None, settings: Iterable[str]):
    """(DerivationConfig, configured VehicleTrack or None, configured AntiAliasFilter or None)
    from the daemon's TOML plus overrides.

    Validated by `edge.service.config.config_from_mapping`, the daemon's own code: a file the
    daemon refuses is refused here with the same problems (edge.service.config.ConfigError).
    """
    from edge.service.config import config_from_mapping

    mapping = replay_mapping(config_file, settings)
    cfg = config_from_mapping(mapping, source=config_file or "--set")
    explicit = cfg.derivation.vehicle_track if "vehicle_track" in mapping else None
    return cfg.derivation, explicit, cfg.adc.anti_alias


@dataclass
class ReplayReport:
    files: int = 0
    torn_files: int = 0
    malformed_messages: int = 0
    runs: int = 0
    records: int = 0
    blocks: int = 0
    nmea_lines: int = 0
    vehicle_track_sources: list = field(default_factory=list)  # per run: where its vehicle-track came from
    anti_alias_sources: list = field(default_factory=list)  # per run: the ADC filter compensated, where from
    warnings: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def replay_files(paths: Iterable[str], config=None, route=None, report: ReplayReport | None = None,
                 progress=None, vehicle_track=None, vehicle_track_source: str = "the configuration") -> Iterator[dict]:
    """Summary records of raw recordings, in order (see the module docstring).

    `config` is an `edge.core.pipeline.PipelineConfig`; `progress(n_bytes)` is called per file.
    `vehicle_track`: None, each run's own (its metadata's), else `config.derivation`'s;
    an `edge.core.params.VehicleTrack`: that one, with a `vehicle-track-mismatch` warning in
    `report.warnings` where it differs from the recording's.
    Raises RawFormatError for a file that is not a raw recording at all.
    """
    from edge.formats import rawlog
    from edge.core.acquisition import recording_anti_alias
    from edge.core.provenance import choose_vehicle_track, recording_vehicle_track
    from edge.core.params import ParameterError
    from edge.core.pipeline import Pipeline, PipelineConfig, PipelineMeta

    config = config or PipelineConfig()
    report = report if report is not None else ReplayReport()
    pipeline: Pipeline | None = None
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
                    try:
                        recorded, where = recording_vehicle_track(item.extra)
                    except ParameterError as exc:
                        report.warnings.append(f"{path}: {exc}; not used")
                        recorded, where = None, None
                    if vehicle_track is None and recorded is None:
                        chosen_vt, source, warning = config.derivation.vehicle_track, vehicle_track_source, None
                    else:
                        choice = choose_vehicle_track(recorded, where, vehicle_track, vehicle_track_source)
                        chosen_vt, source, warning = choice.vehicle_track, choice.source, choice.warning
                    report.vehicle_track_sources.append(source)
                    if warning:
                        report.warnings.append(f"{path}: {warning}")
                    aa = config.anti_alias
                    if aa is None:  # the ADC's filter the recording states (edge.core.acquisition)
                        try:
                            aa, aa_where = recording_anti_alias(item.extra, item.sample_rate_hz)
                        except ParameterError as exc:
                            report.warnings.append(f"{path}: {exc}; not compensated")
                            aa, aa_where = None, None
                        report.anti_alias_sources.append(aa_where or "none known (not compensated)")
                    else:
                        report.anti_alias_sources.append("the configuration ([sources.adc.anti_alias])")
                    run_config = dataclasses.replace(
                        config, derivation=dataclasses.replace(config.derivation, vehicle_track=chosen_vt),
                        anti_alias=aa)
                    pipeline = Pipeline(PipelineMeta.from_run_metadata(item), item.sample_rate_hz, item.n_channels,
                                        run_config, route=route)
                    key = k
                    report.runs += 1
            elif isinstance(item, rawlog.AccelBlock):
                assert pipeline is not None  # a raw file's run metadata comes before its blocks (rawlog)
                report.blocks += 1
                yield from _counted(pipeline.push_block(item.to_sample_block()), report)
            elif isinstance(item, rawlog.NmeaMessage):
                assert pipeline is not None  # as for the blocks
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
    from edge.service.config import ConfigError
    from edge.core.params import ParameterError
    from edge.core.pipeline import PipelineConfig
    from edge.progress import Progress
    from edge.formats.rawlog import RawFormatError

    try:
        deriv, explicit_vt, anti_alias = derivation_config(args.config, args.set)
        config = PipelineConfig(derivation=deriv, section_origin_m=args.section_origin_m, anti_alias=anti_alias)
        route = None
        if args.route:
            from edge.core.route import Route

            route = Route.from_file(args.route)
    except ConfigError as exc:
        print(f"roughlog replay: {exc}", file=sys.stderr)
        return 2
    except (ValueError, ParameterError, OSError, tomllib.TOMLDecodeError) as exc:
        print(f"roughlog replay: {exc}", file=sys.stderr)
        return 2
    for p in args.raw:
        if not os.path.isfile(p):
            print(f"roughlog replay: {p}: no such file", file=sys.stderr)
            return 1
    vt_where = (f"{args.config} [vehicle_track]" if args.config else "--set vehicle_track.*")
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
            for rec in replay_files(args.raw, config, route, report, progress=bar.update,
                                    vehicle_track=explicit_vt, vehicle_track_source=vt_where):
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
    for w in report.warnings:
        print(f"roughlog replay: warning: {w}", file=sys.stderr)
    code = 0 if report.records else 1  # nothing produced is not success
    if args.json:
        print(json.dumps({**report.as_dict(), "output": out_path, "exit_status": code}))
        return code
    torn = f", {report.torn_files} torn (read up to the cut)" if report.torn_files else ""
    print(f"{report.files} file(s){torn}, {report.runs} run(s), {report.blocks} accel blocks, "
          f"{report.nmea_lines} NMEA lines -> {report.records} records in {out_path}")
    for src in dict.fromkeys(report.vehicle_track_sources):
        print(f"vehicle-track: {src}")
    for src in dict.fromkeys(report.anti_alias_sources):
        print(f"anti-alias filter: {src}")
    if not report.records:
        print("roughlog replay: no section was derived (too short, or every segment discarded)", file=sys.stderr)
    return code
