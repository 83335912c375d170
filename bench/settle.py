"""Settling of the pre-whitening after a start (or a break): how long, and at what cost.

The derivation discards the samples within the pre-whitening's settling time after a
start, a restart or a break in the stream (discard reason "settling"; docs/derivation.md).
The settling time follows the corner f_c of the leaky double integrator G_1
(`prewhiten_corner_hz`, default 0.5 Hz): the envelope of its impulse response must fall
to 1e-4 of its peak. For each corner this prints the settling time (s, and m at 20 m/s),
the largest band-level difference of the first complete sections of a cold start from
the same sections derived with a long run-in (a frequency-domain record, 10 kHz, 10 m/s,
seed 3), and the lowest speed at which the 1 m band is still valid in inverse mode (its
lower edge 0.891 cycles/m must be where |G H|^2 >= inverse_min_response = 0.7): the
price of a higher corner.
Run: python bench/settle.py [--corners 0.5,2.0]
"""

from __future__ import annotations

import argparse
import os
import sys

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import numpy as np

from edge.core.derivation import DerivationConfig, SectionDeriver
from sim.freqdomain import constant_speed_record, random_profile

FS, V = 10000.0, 10.0


def derive(a, pos, i0, cfg):
    d = SectionDeriver(FS, cfg, 1)
    out = []
    for k in range(i0, a.size, 2000):
        out += d.feed(a[k:k + 2000], pos[k:k + 2000])
    return {s.index: s for s in out + d.flush()}, d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corners", default="0.5,1.0,2.0,2.25")
    args = ap.parse_args()
    x, r = random_profile(260.0, 0.001, seed=3)
    rec = constant_speed_record(x, r, V, FS, pad_m=20.0)
    a, pos = rec.accel_mps2 + 9.81, rec.position_m
    x0 = 120.0
    i0 = int(np.searchsorted(pos, x0))
    print(f"settling after a cold start at {x0:g} m, {FS:g} Hz, {V:g} m/s; load {os.getloadavg()[0]:.1f}")
    for fc in (float(c) for c in args.corners.split(",")):
        cfg = DerivationConfig(prewhiten_corner_hz=fc)
        ref, d = derive(a, pos, 0, cfg)
        got, _ = derive(a, pos, i0, cfg)
        settle_s = d.prewhitening.settle_samples / FS
        first = [(s.chainage_start_m, float(np.nanmax(np.abs(s.levels_db - ref[i].levels_db))))
                 for i, s in sorted(got.items()) if s.segments_used == 10 and i in ref][:3]
        f = np.linspace(0.5, 40.0, 4000)
        ok = d.prewhitening.gh_magnitude_sq(f) >= cfg.inverse_min_response
        f_low = float(f[np.argmax(ok)])
        v_1m = f_low / (1.0 * 10 ** -0.05)
        worst = max(e for _, e in first)
        print(f"corner {fc:g} Hz: settling {settle_s:.2f} s ({settle_s * 20:.0f} m at 20 m/s); first complete "
              f"sections at {', '.join(f'{(c - x0) / V:.1f} s' for c, _ in first)} after the start, "
              f"max |dL| {worst:.3f} dB; 1 m band valid from {v_1m:.1f} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
