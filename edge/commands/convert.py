"""`roughlog convert IN OUT --accel-encoding protobuf`: copy a raw recording with its
accel blocks in another encoding (docs/formats/raw-mcap.md "Protobuf accel blocks").

"protobuf" makes a format-version-2 file whose samples any MCAP protobuf decoder
(Foxglove, `mcap-protobuf-support`) reads with no roughlog code; "binary" writes the
version-1 file that every roughlog reader reads. Every message and time is kept.

Exit status: 0 written, 1 the input is torn (OUT holds its complete messages), 2 the
input cannot be read or OUT exists.
"""

from __future__ import annotations

import argparse
import os
import sys


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="IN", help="raw MCAP recording")
    parser.add_argument("dest", metavar="OUT", help="the copy to write (must not exist)")
    parser.add_argument("--accel-encoding", choices=("binary", "protobuf"), required=True,
                        help="encoding of /roughlog/accel in OUT")
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd",
                        help="chunk compression of OUT (default zstd)")


def run(args: argparse.Namespace) -> int:
    from edge.formats import rawlog

    if os.path.exists(args.dest):
        print(f"roughlog convert: {args.dest} exists; not overwritten", file=sys.stderr)
        return 2
    try:
        n = rawlog.convert(args.source, args.dest, args.accel_encoding, compression=args.compression)
    except FileNotFoundError as exc:
        print(f"roughlog convert: {exc}", file=sys.stderr)
        return 2
    except rawlog.RawFormatError as exc:
        print(f"roughlog convert: {exc}", file=sys.stderr)
        return 1 if os.path.exists(args.dest) else 2
    src_b, dst_b = os.path.getsize(args.source), os.path.getsize(args.dest)
    print(f"{args.dest}: {n} messages, accel {args.accel_encoding}, {dst_b} bytes ({dst_b / max(src_b, 1):.3f} of {src_b})")
    return 0
