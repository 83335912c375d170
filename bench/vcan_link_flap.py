"""What the kernel does to frames sent while a SocketCAN interface is set down.

Inside the qemu guest of hil/guest.py (real vcan0, CAN FD), three processes: a sender
writing numbered 64-byte FD frames on a raw CAN socket as fast as it can (recording
which send() calls succeeded and which were refused), a receiver on another raw socket,
and this one setting vcan0 down and up with `ip link` FLAPS times (50 ms down, 100 ms
up). Printed: the sends accepted, refused, received, and the frames whose send() was
accepted but that never arrived, as runs, with where each run lies (just before a
refused run = the down edge; just after one = the up edge). This is the measurement
behind hil.harness.take_link_down_drops (docs/hil.md, "The link flap").

Usage: python bench/vcan_link_flap.py [--flaps 40]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import struct
import subprocess
import sys
import time

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/vcan_link_flap.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.vcan_link_flap", *sys.argv[1:]])

FRAME = "=IB3x64s"  # struct canfd_frame: can_id, len, flags + reserved, data


def _sock() -> socket.socket:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
    s.bind(("vcan0",))
    return s


def _receiver(out: mp.Queue, stop) -> None:
    s = _sock()
    s.settimeout(0.2)
    got: set[int] = set()
    errors = 0
    while True:
        try:
            got.add(struct.unpack_from("=I", s.recv(72), 8)[0])
        except socket.timeout:
            if stop.is_set():
                break
        except OSError:  # ENETDOWN, once per down
            errors += 1
    out.put((got, errors))


def _sender(out: mp.Queue, stop) -> None:
    s = _sock()
    ok: list[int] = []
    refused: list[int] = []
    seq = 0
    while not stop.is_set():
        seq += 1
        try:
            s.send(struct.pack(FRAME, 0x123, 64, struct.pack("=I", seq).ljust(64, b"\0")))
            ok.append(seq)
        except OSError:
            refused.append(seq)
        if seq % 20 == 0:
            time.sleep(0.002)  # leave the receiver its share of the guest's CPUs
    out.put((ok, refused))


def in_guest(flaps: int) -> None:
    stop_s, stop_r = mp.Event(), mp.Event()
    q_s: mp.Queue = mp.Queue()
    q_r: mp.Queue = mp.Queue()
    rx = mp.Process(target=_receiver, args=(q_r, stop_r))
    rx.start()
    time.sleep(0.5)
    tx = mp.Process(target=_sender, args=(q_s, stop_s))
    tx.start()
    time.sleep(0.5)
    for _ in range(flaps):
        subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
        time.sleep(0.05)
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
        time.sleep(0.1)
    stop_s.set()
    ok, refused = q_s.get()
    tx.join()
    time.sleep(0.5)
    stop_r.set()
    got, errors = q_r.get()
    rx.join()
    runs: list[list[int]] = []
    for m in sorted(set(ok) - got):
        if runs and m == runs[-1][1] + 1:
            runs[-1][1] = m
        else:
            runs.append([m, m])
    ref = set(refused)
    before = sum(1 for a, b in runs if b + 1 in ref)
    after = sum(1 for a, b in runs if a - 1 in ref)
    print(f"link flap: {flaps} flaps of vcan0 (50 ms down): sends accepted {len(ok)}, refused {len(refused)}, "
          f"received {len(got)}, receiver errors {errors}")
    print(f"link flap: accepted but never received {sum(b - a + 1 for a, b in runs)} frames in {len(runs)} runs "
          f"(lengths {min((b - a + 1 for a, b in runs), default=0)}-{max((b - a + 1 for a, b in runs), default=0)}); "
          f"runs ending just before a refused send (the down edge) {before}, starting just after one "
          f"(the up edge) {after}, elsewhere {len(runs) - before - after}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flaps", type=int, default=40)
    ap.add_argument("--in-guest", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.in_guest:
        in_guest(args.flaps)
        return 0
    from hil.guest import run_in_guest

    # in the guest from the project tree (run_in_guest's default cwd), as the module
    res = run_in_guest(["python3", "-m", "bench.vcan_link_flap", "--in-guest", "--flaps", str(args.flaps)],
                       timeout_s=900)
    sys.stdout.write(res.stdout)
    sys.stderr.write(res.stderr)
    print(f"guest: qemu TCG, {res.vcpus} vCPU, boot to power-off {res.wall_s:.1f} s; "
          f"host load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return res.returncode


if __name__ == "__main__":
    sys.exit(main())
