"""`roughlog upload`: send the outbox to the depot by hand (the daemon does it by itself).

Either from the daemon's configuration (``--config``: its ``[upload]`` table,
``[vehicle] id`` and data directory, outbox in ``DATA_DIR/outbox``), or explicitly
(``--url --vehicle --dir [--token-file]``, outbox in ``DIR/.outbox`` unless
``--state-dir``). Explicit options override the file. The closed files found in the
directories are queued, then the outbox runs once (``--once``) or until it is empty
(default; ``--max-time`` bounds it).

Exit status: 0 the outbox is empty, 1 files remain (depot unreachable or failing:
see the last error), 2 bad configuration or credentials, 3 the outbox is in use
(the daemon is running and uploads by itself).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import tomllib
from dataclasses import fields
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "examples:\n"
        "  roughlog upload --config /etc/roughlog/roughlog.toml\n"
        "  roughlog upload --url https://depot.example/roughlog --vehicle tram07 \\\n"
        "      --token-file /etc/roughlog/depot.token --dir /var/lib/roughlog --once\n"
        "  roughlog upload --dir /var/lib/roughlog --url ... --vehicle tram07 --status\n"
        "exit status: 0 outbox empty, 1 files remain, 2 bad configuration, 3 outbox in use")
    parser.add_argument("--config", metavar="FILE", help="the daemon's TOML configuration")
    parser.add_argument("--url", metavar="URL", help="depot base URL (upload.base_url)")
    parser.add_argument("--vehicle", metavar="ID", help="vehicle id, the first path segment on the depot")
    parser.add_argument("--token-file", metavar="FILE", help="bearer token file, mode 0600 (upload.token_file)")
    parser.add_argument("--dir", metavar="DIR", action="append", default=None,
                        help="directory of closed files to queue (repeatable; searched recursively)")
    parser.add_argument("--state-dir", metavar="DIR",
                        help="outbox state directory (default DATA_DIR/outbox with --config, else DIR/.outbox)")
    parser.add_argument("--ca-bundle", metavar="PEM", help="CA certificate(s) of the depot (upload.ca_bundle)")
    parser.add_argument("--insecure", action="store_true",
                        help="do not verify the depot's TLS certificate (warned about every time)")
    raw = parser.add_mutually_exclusive_group()
    raw.add_argument("--raw", dest="send_raw", action="store_const", const=True, default=None,
                     help="also send raw MCAP files")
    raw.add_argument("--no-raw", dest="send_raw", action="store_const", const=False, help="summaries only")
    parser.add_argument("--raw-order", choices=("newest", "oldest"), help="which raw file first")
    parser.add_argument("--bwlimit", metavar="BYTES_PER_S", type=int,
                        help="bandwidth cap in bytes/s (0 = none; upload.bandwidth_bytes_per_s)")
    parser.add_argument("--retention", choices=("keep", "delete"), help="after a verified upload")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="any other upload.KEY (TOML value), e.g. --set backoff_initial_s=1")
    parser.add_argument("--once", action="store_true", help="one pass over the outbox, then exit")
    parser.add_argument("--max-time", metavar="S", type=float, default=None,
                        help="give up after S seconds (default: until the outbox is empty)")
    parser.add_argument("--status", action="store_true", help="print the outbox status (JSON) and exit")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")


def _settings(args: argparse.Namespace) -> tuple[dict, str | None, list[Path], Path | None]:
    """(upload mapping, vehicle, directories to scan, state dir) from --config and options."""
    mapping: dict = {}
    vehicle = None
    dirs: list[Path] = []
    state_dir = None
    if args.config:
        from edge.service.config import load_config

        cfg = load_config(args.config)
        if cfg.upload is not None:
            mapping = {f.name: getattr(cfg.upload, f.name) for f in fields(cfg.upload)}
        vehicle = cfg.vehicle_id
        dirs = [cfg.storage.summaries_dir, cfg.storage.raw_dir]
        from edge.upload import DEFAULT_OUTBOX_DIRNAME

        state_dir = cfg.storage.data_dir / DEFAULT_OUTBOX_DIRNAME
    if args.dir:
        dirs = [Path(d) for d in args.dir]
        if args.state_dir is None and not args.config:
            state_dir = dirs[0] / ".outbox"
    if args.state_dir:
        state_dir = Path(args.state_dir)
    for opt, key in (("url", "base_url"), ("token_file", "token_file"), ("ca_bundle", "ca_bundle"),
                     ("send_raw", "send_raw"), ("raw_order", "raw_order"), ("bwlimit", "bandwidth_bytes_per_s"),
                     ("retention", "retention")):
        value = getattr(args, opt)
        if value is not None:
            mapping[key] = value
    if args.insecure:
        mapping["verify_tls"] = False
    for item in args.set:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            mapping[key.strip()] = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            mapping[key.strip()] = text  # a bare string
    if args.vehicle:
        vehicle = args.vehicle
    mapping.setdefault("enabled", True)
    return mapping, vehicle, dirs, state_dir


def run(args: argparse.Namespace) -> int:
    from edge.upload import CredentialError, Outbox, OutboxLocked, UploadConfig, Uploader, upload_status

    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(message)s")
    try:
        mapping, vehicle, dirs, state_dir = _settings(args)
        config = UploadConfig.from_mapping(mapping)
    except ValueError as exc:
        print(f"roughlog upload: {exc}", file=sys.stderr)
        return 2
    if state_dir is None:
        print("roughlog upload: give --config, or --dir (or --state-dir)", file=sys.stderr)
        return 2
    if not vehicle:
        print("roughlog upload: no vehicle id: give --vehicle or set [vehicle] id in the configuration",
              file=sys.stderr)
        return 2
    try:
        outbox = Outbox(state_dir)
    except OutboxLocked as exc:
        print(f"roughlog upload: {exc}", file=sys.stderr)
        return 3
    with outbox:
        if args.status:
            print(json.dumps(upload_status(outbox, config), indent=1))
            return 0
        try:
            uploader = Uploader(config, outbox, vehicle)
        except (CredentialError, ValueError) as exc:
            print(f"roughlog upload: {exc}", file=sys.stderr)
            return 2
        added = outbox.scan(dirs, send_raw=config.send_raw)
        st = uploader.status()
        logging.info("outbox %s: %d newly queued, %d files (%d bytes) to send to %s", state_dir, added,
                     st["queue_files"], st["queue_bytes"], config.depot)
        stop = threading.Event()
        try:
            if args.once:
                uploader.run_pass(stop)
                empty = not outbox.pending(config.send_raw, config.raw_order)
            else:
                empty = uploader.run(stop, until_empty=True, max_time_s=args.max_time)
        except KeyboardInterrupt:
            stop.set()
            empty = False
        st = uploader.status()
        print(json.dumps(st, indent=1))
        return 0 if empty else 1
