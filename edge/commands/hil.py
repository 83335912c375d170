"""`roughlog hil`: a hardware-in-the-loop run of the real daemon, with a pass/fail report.

    roughlog hil                          # the paper's scenario on the best bus here
    roughlog hil paper --bus slcan --speedup 2
    roughlog hil --faults drop=0.01,outage=3:4
    roughlog hil --faults matrix          # every fault, each with its expected outcome
    roughlog hil service-day --pass 4     # one pass of a service day (docs/hil.md)

Exit code 0 when every check passed, 1 when one failed, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default=None,
                        help="built-in scenario name, scenario TOML file, or a directory written by "
                             "`roughlog sim --out DIR` (its raw.mcap and truth.csv are played) (default: paper)")
    parser.add_argument("--bus", default="auto", choices=("auto", "slcan", "udp_multicast", "vcan", "virtual"),
                        help="how the emulated ADC reaches the daemon (default: the best this machine has: "
                             "vcan0, else udp_multicast in a private network namespace (root), else slcan on a pty)")
    parser.add_argument("--speedup", default="auto",
                        help="playback speed, times real time, or 'auto': as fast as the bus sustains "
                             "with margin (the daemon's monotonic clock is scaled to match; see docs/hil.md)")
    parser.add_argument("--faults", default=None,
                        help="faults to inject: key=value,... (drop, dup, reorder, busoff=AT:FOR, ppm, jitter, "
                             "lowrate, daemonrate, outage=AT:FOR[:silent], badcs, kill=AT), or 'matrix' / "
                             "'matrix-short' for the fault matrix")
    parser.add_argument("--only", default=None, help="with --faults matrix: comma-separated case names")
    parser.add_argument("--length-m", type=float, default=None,
                        help="override the scenario's roughness length (a longer stretch), m")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="a constant-speed stretch of this many seconds (sets --length-m from the speed)")
    parser.add_argument("--tolerance-db", type=float, default=1.0,
                        help="largest accepted |derived - true| band level, dB (default 1)")
    parser.add_argument("--classic", action="store_true", help="classic 8-byte CAN frames instead of CAN FD")
    parser.add_argument("--work-dir", type=Path, default=None,
                        help="keep configuration, daemon data and log here (default: a temporary directory, "
                             "removed when the run passes)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary work directory")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.add_argument("--pass", dest="day_pass", type=int, default=None, metavar="N",
                        help="a service-day scenario (e.g. service-day): play its pass N (default 1)")
    parser.add_argument("--vm", action="store_true",
                        help="--bus vcan where this kernel has no SocketCAN: run the emulated ADC and the daemon "
                             "on vcan0 inside a qemu guest without network (hil/guest.py; the first run builds "
                             "its image, one to six minutes; default scenario paper-2k; see docs/hil.md)")


#: The scenario of ``--vm`` when none is given (the paper's at a 2 kHz ADC; docs/hil.md).
GUEST_DEFAULT_SCENARIO = "paper-2k"

#: FD frames per second each bus carries to the daemon with margin on a loaded 2-core
#: machine. slcan: a quarter of what the whole link (emulated adapter, pty, the daemon's
#: chunked `drivers.slcan_bus.SlcanBus`) sustained at load 7.6, `python bench/slcan.py
#: --only-sustained`: "python-can slcanBus 0 (baseline), SlcanBus 3000" frames/s (the old
#: 400 was for python-can's byte-by-byte reader, which held not even 250 there). Half
#: (4.5x for one channel at 10 kHz) was too much: at load 15-17 `roughlog hil --bus slcan`
#: lost 2610 and 10140 samples to the CAN source's silence reopens; at 2x it lost none at
#: load 18.8. udp_multicast, vcan: bench/hil.py measures the receive path alone.
FRAME_BUDGET = {"slcan": 750.0, "udp_multicast": 1500.0, "vcan": 3000.0}
MAX_AUTO_SPEEDUP = 8.0


def auto_speedup(bus: str, sample_rate_hz: float, n_channels: int, fd: bool) -> float:
    """As fast as the bus sustains with margin, at most 8x, never below 1x."""
    from drivers.can_adc import slots_per_frame

    frames_per_s = sample_rate_hz / slots_per_frame(n_channels, fd)
    budget = FRAME_BUDGET.get(bus, 800.0) * (1.0 if fd else 3.0)
    return max(1.0, min(MAX_AUTO_SPEEDUP, float(int(budget / frames_per_s * 2) / 2)))


def run(args: argparse.Namespace) -> int:
    from hil.faults import HilFaults
    from hil.harness import (HilOptions, format_matrix, load_run_scenario, run_hil, run_matrix)
    from hil.rigs import best_bus

    def log(s: str) -> None:
        print(s, file=sys.stderr, flush=True)
    matrix = args.faults in ("matrix", "matrix-short")
    loaded = None
    if args.vm and args.scenario is None:
        # under software emulation the guest holds a 2 kHz ADC, not the paper's 10 kHz (docs/hil.md)
        args.scenario = GUEST_DEFAULT_SCENARIO
    try:
        faults = HilFaults() if matrix else HilFaults.parse(args.faults)
        from sim.day import is_day_file

        if args.scenario is not None and not Path(args.scenario).is_dir() and is_day_file(args.scenario):
            if matrix or args.length_m is not None or args.duration_s is not None:
                raise ValueError("a service day's pass is played as it is: no --faults matrix, --length-m or "
                                 "--duration-s")
            from hil.harness import load_day_pass

            log(f"simulating pass {args.day_pass or 1} of {args.scenario} ...")
            loaded = load_day_pass(args.scenario, args.day_pass or 1)
            sc = loaded.scenario
        elif args.day_pass is not None:
            raise ValueError("--pass is for a service-day scenario (e.g. service-day)")
        elif args.scenario is not None and Path(args.scenario).is_dir():
            if matrix or args.length_m is not None or args.duration_s is not None:
                raise ValueError("a run directory is played as it is: no --faults matrix, --length-m or --duration-s")
            from hil.harness import load_sim_dir

            loaded = load_sim_dir(args.scenario)
            sc = loaded.scenario
        else:
            sc = load_run_scenario(args.scenario, args.length_m)
        length_m = args.length_m
        if args.duration_s is not None and loaded is None:
            if sc.speed.profile != "constant":
                raise ValueError("--duration-s needs a constant-speed scenario")
            length_m = float(args.duration_s) * float(sc.speed.speed_mps)
            sc = load_run_scenario(args.scenario, length_m)
    except (ValueError, OSError) as exc:
        print(f"roughlog hil: {exc}", file=sys.stderr)
        return 2
    bus = best_bus() if args.bus == "auto" else args.bus
    in_guest = False
    if args.vm:
        from hil.netns import vcan_status

        if args.bus not in ("auto", "vcan") or matrix:
            print("roughlog hil: --vm runs one scenario on vcan0 (no other --bus, no fault matrix)", file=sys.stderr)
            return 2
        bus, in_guest = "vcan", not vcan_status()[0]
        if in_guest and args.speedup == "auto":
            args.speedup = "1"  # software emulation: real time, not the native bus's budget
    if args.speedup == "auto":
        speedup = auto_speedup(bus, sc.acquisition.sample_rate_hz, sc.acquisition.n_channels, not args.classic)
    else:
        try:
            speedup = float(args.speedup)
            if not speedup > 0:
                raise ValueError
        except ValueError:
            print(f"roughlog hil: --speedup must be a number > 0 or 'auto', got {args.speedup!r}", file=sys.stderr)
            return 2
    opts = HilOptions(scenario=args.scenario, length_m=length_m, bus=bus, speedup=speedup, faults=faults,
                      tolerance_db=args.tolerance_db, work_dir=args.work_dir, keep=args.keep,
                      fd=not args.classic)
    if os.environ.get("ROUGHLOG_IN_GUEST"):
        # under software emulation (hil/guest.py) the daemon takes minutes to import
        opts = dataclasses.replace(opts, ready_timeout_s=900.0, drain_s=120.0)
    if matrix:
        only = args.only.split(",") if args.only else None
        rows, reports = run_matrix(opts, short=args.faults == "matrix-short", log=log, only=only)
        if args.json:
            print(json.dumps({"matrix": [r.__dict__ for r in rows]}, default=str))
        else:
            print(format_matrix(rows))
        return 0 if rows and all(r.passed for r in rows) else 1
    if in_guest:
        from hil.vm import run_hil_in_guest

        report = run_hil_in_guest(opts, faults_spec=args.faults, log=log)
    else:
        report = run_hil(opts, run=loaded, log=log)
    if args.json:
        print(json.dumps(report.to_json(), default=str))
    else:
        print(report.format_text())
    return 0 if report.passed else 1
