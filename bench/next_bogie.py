"""Does the next bogie matter? The measured wheel's response with 2 and with 4 wheels on the rail.

Closed form (edge.core.receptance.coupled_transfer: the wheels coupled through the beam's
cross-receptance, docs/simulator.md section 6), for each built-in kind of track: the
measured wheel's acceleration power per unit roughness, uncorrelated roughness under each
wheel (sum_j |T_0j|^2), 10 Hz - 1 kHz, with (a) the bogie's second axle 1.8 m behind
against one wheel alone, (b) the next bogie's two axles (bogie centres --bogie-m apart)
on top of (a). The simulator carries (a); this says whether it must carry (b).
Run: python bench/next_bogie.py [--bogie-m 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/next_bogie.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.next_bogie", *sys.argv[1:]])

import numpy as np

from edge.core.params import VehicleTrack
from edge.core.receptance import coupled_transfer, transfer
from sim.route_model import BUILTIN_TRACKS


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bogie-m", type=float, default=10.0, help="distance between bogie centres [m]")
    ap.add_argument("--axle-m", type=float, default=1.8, help="axle spacing within a bogie [m]")
    args = ap.parse_args()
    f = np.geomspace(10.0, 1000.0, 400)
    w = 2 * np.pi * f
    a, b = args.axle_m, args.bogie_m
    for kind, vals in BUILTIN_TRACKS.items():
        p = dataclasses.replace(VehicleTrack(), **vals)
        one = np.abs(transfer(w, p)) ** 2
        two = np.sum(np.abs(coupled_transfer(w, [0.0, -a], p)[:, 0, :]) ** 2, axis=1)
        four = np.sum(np.abs(coupled_transfer(w, [0.0, -a, -b, -b - a], p)[:, 0, :]) ** 2, axis=1)
        d2 = 10 * np.log10(two / one)
        d4 = 10 * np.log10(four / two)
        i2, i4 = int(np.argmax(np.abs(d2))), int(np.argmax(np.abs(d4)))
        print(f"{kind:8s} second axle at {a:g} m vs one wheel: max |dL| {abs(d2[i2]):.2f} dB at {f[i2]:.0f} Hz; "
              f"next bogie at {b:g} m on top: max |dL| {abs(d4[i4]):.3f} dB at {f[i4]:.0f} Hz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
