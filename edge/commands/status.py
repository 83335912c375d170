"""`roughlog status [--json]`: the running daemon's live state, from its local Unix socket."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = "exit status: 0 the daemon answered, 1 no daemon answers on the socket, 2 bad configuration"
    parser.add_argument("--config", metavar="FILE", help="the daemon's TOML (for the socket path; default "
                                                         "/etc/roughlog/roughlog.toml)")
    parser.add_argument("--socket", metavar="PATH", help="the status socket (overrides the configuration's)")
    parser.add_argument("--json", action="store_true", help="print the status object as JSON")


def socket_path(args: argparse.Namespace) -> Path:
    if args.socket:
        return Path(args.socket)
    from edge.service.config import load_config

    return load_config(args.config).status.socket


def run(args: argparse.Namespace) -> int:
    from edge.service.config import ConfigError
    from edge.service.status import format_status, query_status

    try:
        path = socket_path(args)
    except ConfigError as exc:
        print(f"roughlog status: {exc}", file=sys.stderr)
        return 2
    status: dict | None
    try:
        status = query_status(path)
    except (OSError, ValueError) as exc:
        status = None
        tried = f"no daemon answers on {path}: {exc}"
        if not args.socket and not args.config:
            # no socket named: a simulated daemon (roughlog run --simulate) says where its socket is
            from edge.commands.run import simulated_socket_pointer

            pointer = simulated_socket_pointer()
            if pointer.is_symlink():
                try:
                    status = query_status(pointer)
                except (OSError, ValueError) as exc2:
                    tried += f"; nor on the simulated daemon's {os.readlink(pointer)}: {exc2}"
        if status is None:
            print(f"roughlog status: {tried}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(status, indent=1))
    else:
        print(format_status(status))
    return 0
