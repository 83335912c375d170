"""`roughlog nmea FILE_OR_PORT`: parse a GPS capture or a live port, print the fixes
and a tally of what was malformed and why.

A regular file is streamed (lines starting with ``#`` are capture comments, as in
gpsd's test logs, and skipped unless ``--keep-comments``); anything else (a serial
device, a pseudo-terminal) is opened with pyserial at ``--baud`` and read for
``--duration`` seconds or ``--count`` fixes (default: until Ctrl-C).

Exit status: 0 at least one valid fix, 1 none, 2 the file/port cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
import sys
import time
from collections.abc import Iterator


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = ("examples:\n"
                     "  roughlog nmea capture.log\n"
                     "  roughlog nmea /dev/ttyUSB0 --baud 115200 --duration 10 --json\n"
                     "exit status: 0 at least one valid fix, 1 none, 2 cannot open")
    parser.add_argument("source", metavar="FILE_OR_PORT", help="NMEA capture file or serial port")
    parser.add_argument("--json", action="store_true",
                        help="one JSON object per fix, then one {\"summary\": ...} line")
    parser.add_argument("--baud", type=int, default=9600, help="serial baud rate (default 9600)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="read a port for S seconds (default: until Ctrl-C)")
    parser.add_argument("--count", type=int, default=None, metavar="N", help="stop after N fixes")
    parser.add_argument("--valid-only", action="store_true", help="print valid fixes only")
    parser.add_argument("--keep-comments", action="store_true",
                        help="do not skip '#' comment lines of a capture file")


def _iso(utc_s: float) -> str | None:
    from edge.core.utc import utc_iso

    return utc_iso(utc_s, 3)


def _num(x: float, nd: int):
    return None if not math.isfinite(x) else round(x, nd)


def _fix_dict(f) -> dict:
    return {"utc": _iso(f.utc_s), "time_of_day_s": _num(f.time_of_day_s, 3),
            "lat_deg": _num(f.lat_deg, 7), "lon_deg": _num(f.lon_deg, 7),
            "speed_mps": _num(f.speed_mps, 3), "course_deg": _num(f.course_deg, 2),
            "valid": f.valid, "quality": f.quality, "hdop": _num(f.hdop, 2),
            "sats": f.sats, "talker": f.talker}


def _fix_line(f) -> str:
    d = _fix_dict(f)
    when = d["utc"] or f"T+{d['time_of_day_s']}s (no date)"
    def fmt(v, spec):
        return "-" if v is None else format(v, spec)
    return (f"{when:26s} {fmt(d['lat_deg'], '11.6f')} {fmt(d['lon_deg'], '12.6f')} "
            f"{fmt(d['speed_mps'], '7.2f')} m/s {fmt(d['course_deg'], '6.1f')} deg "
            f"{'VALID' if f.valid else 'void '} q={f.quality:d} hdop={fmt(d['hdop'], '.1f')} "
            f"sats={f.sats:d} {f.talker}")


#: longest piece of a line handed to the decoder at once (a capture without newlines is cut here)
_READ_BYTES = 4096


def _lines(fh, keep_comments: bool) -> Iterator[bytes]:
    """A binary file's lines (ends kept) in pieces of at most `_READ_BYTES`, without the
    ``#`` comment lines (all their pieces) unless `keep_comments`."""
    at_line_start, comment = True, False
    while piece := fh.readline(_READ_BYTES):
        if at_line_start:
            comment = piece.startswith(b"#") and not keep_comments
        at_line_start = piece.endswith(b"\n")
        if not comment:
            yield piece


def run(args: argparse.Namespace) -> int:
    from drivers.nmea import NmeaDecoder

    dec = NmeaDecoder()
    out = sys.stdout
    n_fix = 0
    n_valid = 0

    def emit(fixes) -> bool:
        """Print fixes up to --count in all; False once it is reached (so the
        end-of-stream flush after a live source's loop prints no more)."""
        nonlocal n_fix, n_valid
        for f in fixes:
            if args.count is not None and n_fix >= args.count:
                return False
            n_fix += 1
            n_valid += int(f.valid)
            if not (args.valid_only and not f.valid):
                out.write((json.dumps(_fix_dict(f)) if args.json else _fix_line(f)) + "\n")
        return args.count is None or n_fix < args.count

    src = args.source
    try:
        is_file = stat.S_ISREG(os.stat(src).st_mode)
    except OSError as exc:
        if "://" not in src:
            print(f"roughlog nmea: cannot open {src}: {exc.strerror}", file=sys.stderr)
            return 2
        is_file = False
    if is_file:
        # streamed line by line: memory bounded by the longest line kept (the splitter
        # cuts sentences at its max length), whatever the capture's size
        t = time.monotonic()
        go = True
        try:
            with open(src, "rb") as fh:
                for line in _lines(fh, args.keep_comments):
                    if not (go := emit(dec.feed(line, t))):
                        break
        except OSError as exc:
            print(f"roughlog nmea: cannot read {src}: {exc.strerror}", file=sys.stderr)
            return 2
        if go:
            emit(dec.flush(t))
    else:
        import serial
        try:
            ser = serial.serial_for_url(src, baudrate=args.baud, timeout=0.2)
        except (serial.SerialException, ValueError, OSError) as exc:
            print(f"roughlog nmea: cannot open {src}: {exc}", file=sys.stderr)
            return 2
        t_end = None if args.duration is None else time.monotonic() + args.duration
        try:
            while t_end is None or time.monotonic() < t_end:
                try:
                    data = ser.read(max(1, min(ser.in_waiting, 4096)))
                except (serial.SerialException, OSError) as exc:
                    print(f"roughlog nmea: read error on {src}: {exc}; reopening", file=sys.stderr)
                    time.sleep(0.5)
                    try:
                        ser.close()
                        ser = serial.serial_for_url(src, baudrate=args.baud, timeout=0.2)
                    except (serial.SerialException, OSError):
                        pass
                    continue
                now = time.monotonic()
                fixes = dec.feed(data, now) if data else dec.parser.poll(now)
                if not emit(fixes):
                    break
                out.flush()
        except KeyboardInterrupt:
            pass
        finally:
            ser.close()
        emit(dec.flush(time.monotonic()))
    s = dec.stats
    summary = s.as_dict()
    if args.json:
        out.write(json.dumps({"summary": summary}) + "\n")
    else:
        out.write(f"\n{n_fix} fixes ({n_valid} valid) from {s.sentences} sentences; "
                  f"{s.parsed} parsed, {sum(s.ignored.values())} ignored, "
                  f"{sum(s.malformed.values())} malformed; {s.noise_bytes} noise bytes, "
                  f"{s.escape_codes} escape codes removed\n")
        if s.malformed:
            out.write("malformed: " + ", ".join(f"{k} {v}" for k, v in s.malformed.most_common()) + "\n")
        if s.ignored:
            out.write("ignored:   " + ", ".join(f"{k} {v}" for k, v in s.ignored.most_common()) + "\n")
    return 0 if n_valid else 1
