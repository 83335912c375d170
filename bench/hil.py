"""HIL benchmark: what each bus available here sustains at real-time pace.

Two parts, per bus (slcan on a pty, udp_multicast in a namespace of our own, vcan0
where SocketCAN exists):

1. transport sweep: the emulated ADC (hil.emulators.EmulatedAdc, CAN FD, its own
   clock, speedup 1) plays random int16 counts for `--trial-s` seconds to the
   daemon's CAN receive path in a process of its own (hil.receiver: the drivers'
   CanSource + AdcDecoder). A trial passes when every sample sent arrived
   (no sequence gap, no adapter overrun, emulator never more than 0.5 s behind its
   clock). Printed: the highest sample rate passing for 1 and 4 channels, and the
   highest channel count passing at 10 kHz.
2. real-time stretch: the whole HIL (`roughlog hil`: the real daemon, its files,
   the comparison with the truth) on the longest stretch of track the budget
   allows (`--stretch-s` seconds of a constant-speed run) at speedup 1; printed:
   seconds played, samples lost, sections and their worst band error.

With ``--quick``: one trial per bus at the reference loads (1 and 4 channels at
10 kHz): frames/s and the CPU share of the daemon's receive path.

vcan where this kernel has no SocketCAN: the bench itself runs inside the qemu guest
of hil/guest.py (``--quick``, receive path and emulated ADC both in the guest, on its
vcan0) and its lines are marked "emulated (qemu TCG)"; the host's are "native".

Usage: python bench/hil.py [--bus slcan,udp_multicast] [--trial-s 3] [--stretch-s 60] [--skip-stretch] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/hil.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.hil", *sys.argv[1:]])

from hil.emulators import EmulatedAdc
from hil.rigs import RigUnavailable, bus_availability, open_rig


def receiver_spec(rig) -> str:
    t = rig.daemon_can_table()
    opts = dict(t.get("options", {}))
    opts["fd"] = t.get("fd", True)
    if t.get("bitrate"):
        opts["bitrate"] = t["bitrate"]
    return f"{t['interface']}:{t['channel']}" + "".join(f",{k}={v}" for k, v in opts.items())


def trial(bus: str, rate_hz: float, n_channels: int, trial_s: float) -> dict:
    """One real-time trial; returns the figures and `ok`."""
    rng = np.random.default_rng(int(rate_hz) * 31 + n_channels)
    counts = rng.integers(-20000, 20000, (int(rate_hz * trial_s), n_channels)).astype(np.int16)
    with open_rig(bus) as rig:
        recv = subprocess.Popen(rig.wrap([sys.executable, "-m", "hil.receiver", receiver_spec(rig)]),
                                stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
        try:
            line = recv.stdout.readline().strip()
            if line != "ready":
                raise RuntimeError(f"receiver did not open the bus: {line}")
            rig.wait_host_ready(5.0)
            time.sleep(0.1)
            adc = EmulatedAdc(rig.adc_bus, counts, rate_hz, 0.01, speedup=1.0)
            t0 = time.monotonic()
            adc.start()
            adc.wait(trial_s * 3 + 10)
            wall = time.monotonic() - t0
            # let the receiver take what is still buffered (adapter FIFO, socket), then stop it
            adapter = getattr(rig, "adapter", None)
            t_end = time.monotonic() + 30
            while adapter is not None and adapter.buffered_bytes and time.monotonic() < t_end:
                time.sleep(0.1)
            time.sleep(1.0)
            recv.terminate()
            out, _ = recv.communicate(timeout=30)
        finally:
            if recv.poll() is None:
                recv.terminate()
                recv.wait(5)
        res = json.loads(out.strip().splitlines()[-1])
        rig_counters = rig.counters()
    k = adc.encoder.k
    sent = (counts.shape[0] // k) * k
    overrun = rig_counters.get("adapter", {}).get("frames_overrun", 0)
    behind_s = adc.counters.late_s_max
    ok = (adc.error is None and res["samples_ok"] == sent and res["samples_lost"] == 0 and overrun == 0
          and behind_s < 0.5 and res["source"]["buffer_overflow"] == 0)
    return {"bus": bus, "rate_hz": rate_hz, "channels": n_channels, "ok": ok, "sent": sent,
            "received": res["samples_ok"], "lost": res["samples_lost"], "overrun": overrun,
            "behind_s": round(behind_s, 3), "frames_per_s": round(adc.counters.frames_sent / max(wall, 1e-9)),
            "receiver_cpu_pct": round(100 * res["cpu_s"] / max(res["wall_s"], 1e-9), 1)}


def highest(bus: str, values: list[float], make, trial_s: float, log) -> tuple[float | None, dict | None]:
    """The highest of the increasing `values` whose trial passes (stops at the first failure)."""
    best = None
    best_res = None
    for v in values:
        rate, ch = make(v)
        r = trial(bus, rate, ch, trial_s)
        log(f"  trial {bus}: {ch} ch x {rate:.0f} Hz: {'ok' if r['ok'] else 'LOSS'} "
            f"(sent {r['sent']}, received {r['received']}, lost {r['lost']}, overrun {r['overrun']}, "
            f"{r['frames_per_s']} frames/s, receiver {r['receiver_cpu_pct']} % CPU)")
        if not r["ok"]:
            break
        best, best_res = v, r
    return best, best_res


def stretch(bus: str, seconds: float, log) -> str:
    """The whole HIL at real-time pace on `seconds` of constant-speed track."""
    cmd = [sys.executable, "-m", "edge.cli", "hil", "--bus", bus, "--speedup", "1",
           "--duration-s", str(seconds), "--json"]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    wall = time.monotonic() - t0
    try:
        rep = json.loads(p.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return f"hil {bus}: real-time stretch failed to run (exit {p.returncode}): {p.stderr.strip()[-300:]}"
    errs = [abs(e) for s in rep.get("sections", []) if s.get("checked")
            for e in s.get("errors_db", []) if e is not None]
    return (f"hil {bus}: real-time stretch {rep.get('played_s', 0):.1f} s of track at speedup 1 "
            f"(wall {wall:.1f} s): samples sent {rep.get('samples_sent')}, lost unexpectedly "
            f"{rep.get('samples_lost_unexpected')}, sections {len(rep.get('sections', []))} "
            f"({sum(1 for s in rep.get('sections', []) if s.get('checked'))} compared with the truth), "
            f"worst band error there {max(errs) if errs else float('nan'):.2f} dB, verdict "
            f"{'PASS' if rep.get('passed') else 'FAIL'}")


def in_guest(args, log) -> list[str]:
    """This bench (``--bus vcan --quick``) inside the qemu guest; its result lines."""
    from hil.guest import GuestError, guest_status, run_in_guest

    ok, why = guest_status()
    if not ok:
        line = f"hil vcan: not available here, nor in a guest: {why}"
        print(line, flush=True)
        return [line]
    t0 = time.monotonic()
    try:
        res = run_in_guest(["python3", "bench/hil.py", "--bus", "vcan", "--quick", "--quiet", "--trial-s",
                            repr(args.trial_s)], timeout_s=1800, log=log)
    except GuestError as exc:
        line = f"hil vcan [emulated (qemu TCG guest)]: failed: {exc}"
        print(line, flush=True)
        return [line]
    lines = list(dict.fromkeys(ln for ln in res.stdout.splitlines() if ln.startswith("hil vcan")))
    lines.append(f"hil vcan [emulated (qemu TCG guest)]: guest {res.vcpus} vCPU, boot to power-off "
                 f"{time.monotonic() - t0:.1f} s (exit {res.returncode}); host load {os.getloadavg()[0]:.1f}")
    if res.returncode != 0:
        lines.append(f"hil vcan [emulated]: stderr: {res.stderr.strip()[-400:]}")
    for ln in lines:
        print(ln, flush=True)
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bus", default=None, help="comma-separated buses (default: every one available)")
    ap.add_argument("--trial-s", type=float, default=3.0)
    ap.add_argument("--stretch-s", type=float, default=60.0)
    ap.add_argument("--skip-stretch", action="store_true")
    ap.add_argument("--quiet", action="store_true", help="print only the result lines")
    ap.add_argument("--quick", action="store_true", help="one trial per bus at 1 and 4 channels x 10 kHz")
    args = ap.parse_args()
    log = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    avail = bus_availability()
    buses = args.bus.split(",") if args.bus else [b for b in ("vcan", "udp_multicast", "slcan")]
    results = []
    in_vm = bool(os.environ.get("ROUGHLOG_IN_GUEST"))
    where = "emulated (qemu TCG guest)" if in_vm else "native"
    for bus in buses:
        ok, why = avail.get(bus, (False, "unknown bus"))
        if not ok and bus == "vcan" and not os.environ.get("ROUGHLOG_IN_GUEST"):
            results += in_guest(args, log)
            continue
        if not ok:
            results.append(f"hil {bus}: not available here: {why}")
            print(results[-1], flush=True)
            continue
        if args.quick:
            for ch in (1, 4):
                r = trial(bus, 10000.0, ch, args.trial_s)
                results.append(f"hil {bus} [{where}]: {ch} ch x 10000 Hz for {args.trial_s:g} s: "
                               f"{'ok' if r['ok'] else 'LOSS'} (sent {r['sent']}, received {r['received']}, "
                               f"lost {r['lost']}, emulator up to {r['behind_s']:.2f} s behind its clock), "
                               f"{r['frames_per_s']} frames/s, daemon receive path "
                               f"{r['receiver_cpu_pct']} % of a{' guest' if in_vm else ''} CPU; "
                               f"{'guest ' if in_vm else ''}load {os.getloadavg()[0]:.1f}")
                print(results[-1], flush=True)
            continue
        try:
            r1, _ = highest(bus, [5000, 10000, 20000, 40000, 65000], lambda v: (v, 1), args.trial_s, log)
            r4, _ = highest(bus, [2500, 5000, 10000, 20000, 40000], lambda v: (v, 4), args.trial_s, log)
            c10, _ = highest(bus, [1, 2, 4, 8, 15, 30], lambda v: (10000.0, int(v)), args.trial_s, log)
        except RigUnavailable as exc:
            results.append(f"hil {bus}: not available here: {exc}")
            print(results[-1], flush=True)
            continue
        line = (f"hil {bus}: zero loss at real-time pace ({args.trial_s:g} s trials, CAN FD): "
                f"1 channel up to {r1 or 0:.0f} Hz, 4 channels up to {r4 or 0:.0f} Hz, "
                f"at 10 kHz up to {int(c10 or 0)} channels (highest step tried that passed)")
        results.append(line)
        print(line, flush=True)
        if not args.skip_stretch:
            results.append(stretch(bus, args.stretch_s, log))
            print(results[-1], flush=True)
    print("--- summary", flush=True)
    for r in results:
        print(r, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
