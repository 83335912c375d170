"""`roughlog adc`: is the accelerometer ADC alive, at the right rate, losing frames?

Listens on a CAN bus (``--bus INTERFACE:CHANNEL[,key=value...]``, default
``socketcan:can0,fd=true``) or a serial line (``--serial PORT``) and prints, every
``--interval`` seconds: the ADC's own configuration frame, the rate measured
against this computer's clock (and its offset from nominal in ppm), the effective
per-channel rate (valid samples per second) against the method's minimum, frames
ok / lost / duplicated / reordered / late, unknown ids, wrong lengths, bus errors,
buffer overflows, reopens, and per channel the clipped samples and RMS in m/s².

Exit status: 0 samples arrived at or above the minimum rate, 1 no samples or below
the minimum, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy is imported at first use: the command starts fast
    import numpy as np


def _shown(value, unit: str) -> str:
    """A measured value with its unit for people: "-" when there is none (never "None Hz")."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value}{unit}"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = ("examples:\n"
                     "  roughlog adc                                  # socketcan can0, CAN FD\n"
                     "  roughlog adc --bus slcan:/dev/ttyACM0,bitrate=1000000,fd=true --duration 10\n"
                     "  roughlog adc --serial /dev/ttyUSB1 --baud 921600 --json\n"
                     "exit status: 0 rate ok, 1 no samples or below the minimum, 2 bad arguments")
    parser.add_argument("--bus", default="socketcan:can0,fd=true", metavar="SPEC",
                        help="python-can bus INTERFACE:CHANNEL[,key=value...] (default socketcan:can0,fd=true)")
    parser.add_argument("--serial", metavar="PORT", help="read a serial-line ADC on PORT instead of CAN")
    parser.add_argument("--baud", type=int, default=921600, help="serial baud rate (default 921600)")
    parser.add_argument("--adc-id", type=int, default=0, help="the ADC's id (default 0)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--interval", type=float, default=1.0, metavar="S", help="report every S seconds")
    parser.add_argument("--min-rate", type=float, default=None, metavar="HZ",
                        help="minimum rate (default 2 v_max / lambda_min = 1333.3 Hz)")
    parser.add_argument("--clip-margin", type=int, default=0, metavar="COUNTS",
                        help="count samples within COUNTS of full scale as clipped (default 0)")
    parser.add_argument("--json", action="store_true", help="one JSON object per report")


class _Totals:
    def __init__(self) -> None:
        self.n_ch = 0
        self.clipped: np.ndarray | None = None  # per channel, from the first block
        self.sumsq: np.ndarray | None = None
        self.n_valid = 0
        self.samples = 0

    def add(self, block, margin: int) -> None:
        import numpy as np
        if self.clipped is None or block.n_channels != self.n_ch:
            self.n_ch = block.n_channels
            self.clipped = np.zeros(self.n_ch, np.int64)
            self.sumsq = np.zeros(self.n_ch)
        self.clipped += block.clipped(margin)
        a = block.samples[block.valid].astype(np.float64) * block.scale_mps2_per_count
        self.sumsq += (a * a).sum(axis=0)
        self.n_valid += int(a.shape[0])
        self.samples += block.n_samples


def _f(x, nd=3):
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def run(args: argparse.Namespace) -> int:
    from drivers.adc_source import open_adc_source
    from drivers.can_source import BusConfig
    from edge.core.timeline import ClockFit, min_sample_rate_hz

    min_rate = min_sample_rate_hz() if args.min_rate is None else args.min_rate
    if args.interval <= 0:
        print("roughlog adc: --interval must be > 0", file=sys.stderr)
        return 2
    try:
        if args.serial:
            source = open_adc_source("serial", port=args.serial, baud=args.baud, adc_id=args.adc_id)
        else:
            source = open_adc_source("can", BusConfig.parse(args.bus), adc_id=args.adc_id)
    except ValueError as exc:
        print(f"roughlog adc: {exc}", file=sys.stderr)
        return 2
    describe = source.description
    clock: ClockFit | None = None
    totals = _Totals()
    win = _Totals()
    t0 = time.monotonic()
    t_end = None if args.duration is None else t0 + args.duration
    next_report = t0 + args.interval
    last_effective = math.nan
    source.start()
    out = sys.stdout
    if not args.json:
        out.write(f"listening on {describe} for ADC {args.adc_id} (minimum rate {min_rate:.1f} Hz)\n")
    win_t0 = t0
    first_rx: float | None = None
    last_rx: float | None = None
    valid_after_first = 0
    try:
        while True:
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            for b in source.read(0.05):
                if first_rx is None:
                    first_rx = b.receive_monotonic_s
                else:
                    valid_after_first += int(b.valid.sum())
                last_rx = b.receive_monotonic_s
                if clock is None or clock.nominal_rate_hz != b.sample_rate_hz:
                    clock = ClockFit(b.sample_rate_hz, window_s=30.0, bin_s=0.25)
                clock.add(b.end_counter - 1, b.receive_monotonic_s)
                totals.add(b, args.clip_margin)
                win.add(b, args.clip_margin)
            if now >= next_report:
                dt = now - win_t0
                last_effective = win.n_valid / dt if dt > 0 else math.nan
                _report(out, args, source, clock, totals, last_effective, min_rate, now - t0)
                win = _Totals()
                win_t0 = now
                next_report = now + args.interval
    except KeyboardInterrupt:
        pass
    finally:
        for b in source.close():
            totals.add(b, args.clip_margin)
    # the final figure: valid samples per second over the whole run (from the
    # first block's arrival to the last's), not the last, possibly short, window
    now = time.monotonic()
    if first_rx is not None and last_rx is not None and last_rx > first_rx:
        last_effective = valid_after_first / (last_rx - first_rx)
    _report(out, args, source, clock, totals, last_effective, min_rate, now - t0, final=True)
    if totals.n_valid == 0:
        return 1
    return 0 if (math.isfinite(last_effective) and last_effective >= min_rate) or \
        (clock is not None and clock.rate_hz >= min_rate and not math.isfinite(last_effective)) else 1


def _report(out, args, source, clock, totals, effective_hz, min_rate, elapsed_s,
            final: bool = False) -> None:
    import numpy as np
    cfg = source.last_config_frame
    rate = clock.rate_hz if clock is not None and clock.ready else math.nan
    nom = clock.nominal_rate_hz if clock is not None else math.nan
    rms = (np.sqrt(totals.sumsq / totals.n_valid).tolist() if totals.n_valid else [])
    c = source.totals().as_dict()
    rep = {
        "elapsed_s": _f(elapsed_s, 1), "final": final,
        "config_frame": None if cfg is None else {
            "adc_id": cfg.adc_id, "n_channels": cfg.n_channels, "sample_rate_hz": cfg.sample_rate_hz,
            "scale_mps2_per_count": cfg.scale_mps2_per_count, "full_scale_mps2": _f(cfg.full_scale_mps2, 3)},
        "rate_hz": _f(rate, 2), "rate_offset_ppm": _f((rate / nom - 1) * 1e6 if math.isfinite(rate) else math.nan, 1),
        "effective_rate_hz": _f(effective_hz, 1), "min_rate_hz": round(min_rate, 1),
        "below_min_rate": bool(math.isfinite(effective_hz) and effective_hz < min_rate),
        "samples": totals.samples, "samples_valid": totals.n_valid,
        "clipped": [] if totals.clipped is None else totals.clipped.tolist(),
        "rms_mps2": [round(x, 4) for x in rms],
        "counters": {k: v for k, v in c.items() if v},
        "bus_open": source.is_open,
        "last_error": source.last_error,
    }
    if args.json:
        out.write(json.dumps(rep) + "\n")
        out.flush()
        return
    lines = [f"--- {'final' if final else 't=' + format(elapsed_s, '.1f') + ' s'}"]
    if cfg is None:
        lines.append("config frame: none seen yet")
    else:
        lines.append(f"config frame: ADC {cfg.adc_id}, {cfg.n_channels} ch, {cfg.sample_rate_hz:g} Hz nominal, "
                     f"{cfg.scale_mps2_per_count:.6g} m/s2/count (full scale {cfg.full_scale_mps2:.1f} m/s2)")
    verdict = ("no samples" if not math.isfinite(effective_hz) else
               ("BELOW MINIMUM" if effective_hz < min_rate else "ok"))
    lines.append(f"rate: measured {_shown(rep['rate_hz'], ' Hz')} ({_shown(rep['rate_offset_ppm'], ' ppm')}), "
                 f"effective per channel {_shown(rep['effective_rate_hz'], ' Hz')} vs minimum {min_rate:.1f} Hz: "
                 f"{verdict}")
    k = rep["counters"]
    lines.append("frames: " + ", ".join(f"{n} {k.get(n, 0)}" for n in (
        "frames_ok", "frames_lost", "frames_duplicated", "frames_reordered", "frames_late", "unknown_id",
        "bad_length", "crc_errors", "frames_unconfigured", "bus_errors", "buffer_overflow", "reopens")))
    if rep["clipped"]:
        lines.append("channels: " + "; ".join(
            f"ch{i} clipped {cl} rms {r:.3f} m/s2" for i, (cl, r) in enumerate(zip(rep["clipped"], rep["rms_mps2"] or [math.nan] * len(rep["clipped"])))))
    if rep["last_error"]:
        lines.append(f"last bus error: {rep['last_error']}")
    out.write("\n".join(lines) + "\n")
    out.flush()
