"""Settling of the pre-whitening after a start or a break: how long, and at what accuracy.

The derivation discards the samples within the pre-whitening's settling time after a
start, a restart or a break in the stream (discard reason "settling"; docs/derivation.md
"Settling"). Two structures are compared, each at its own settling time:

* ``fit 0``: today's until this change, the zero-state output waits for the envelope of
  G_1's impulse response to fall to 1e-4 of its peak (4.16 s at the 0.5 Hz corner);
* ``fit 1 s`` (the default, ``prewhiten_settle_fit_s = 1.0``): G_1's missing state is
  estimated over the first second of output and taken off
  (``edge.core.inverse.settle_initial_state``); the settling time is the FIR's length.

For each, one-segment sections (4 m, hop 2 m, so that every segment is compared alone)
of a frequency-domain record (10 kHz, random roughness, seed 3, a 9.81 m/s^2 offset) are
derived after a cold start at 120 m, and after a 0.5 s break (samples fed as missing) in
a run that started long before, and compared band by band with the same segments of a
run with a long run-in and no break (the steady state: the independent reference). It
prints the time from the start (or from the break's end) to the first kept segment, in
s and in m, and the largest band-level difference over the first ten kept segments.
Run: python bench/settle.py [--speeds 5,10,20]
"""

from __future__ import annotations

import argparse
import os
import sys

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/settle.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.settle", *sys.argv[1:]])

import numpy as np

from edge.core.derivation import DerivationConfig, SectionDeriver
from sim.freqdomain import constant_speed_record, random_profile

FS = 10000.0
START_M = 120.0
BREAK_S = 0.5


def derive(a, pos, cfg, i0=0, valid=None):
    d = SectionDeriver(FS, cfg, 1)
    out = []
    for k in range(i0, a.size, 2000):
        out += d.feed(a[k:k + 2000], pos[k:k + 2000], None if valid is None else valid[k:k + 2000])
    return {s.index: s for s in out + d.flush()}, d


def first_kept(got, ref, t0_m, v):
    rows = [((s.chainage_start_m - t0_m) / v, float(np.nanmax(np.abs(s.levels_db - ref[i].levels_db))))
            for i, s in sorted(got.items()) if i in ref and s.segments_used == 1 and s.chainage_start_m >= t0_m]
    return rows[:10]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", default="5,10,20")
    args = ap.parse_args()
    x, r = random_profile(260.0, 0.001, seed=3)
    print(f"settling of the pre-whitening (corner 0.5 Hz), {FS:g} Hz, one-segment sections; "
          f"load {os.getloadavg()[0]:.1f}")
    for v in (float(s) for s in args.speeds.split(",")):
        rec = constant_speed_record(x, r, v, FS, pad_m=20.0)
        a, pos = rec.accel_mps2 + 9.81, rec.position_m
        i0 = int(np.searchsorted(pos, START_M))
        valid = np.ones(a.size, dtype=bool)
        valid[i0: i0 + int(BREAK_S * FS)] = False
        end_m = float(pos[i0 + int(BREAK_S * FS)])
        for fit in (0.0, 1.0):
            cfg = DerivationConfig(segments_per_section=1, section_hop_m=2.0, prewhiten_settle_fit_s=fit)
            ref, d = derive(a, pos, cfg)
            settle_s = d.prewhitening.settle_samples / FS
            for what, got, t0 in (("start", derive(a, pos, cfg, i0=i0)[0], START_M),
                                  (f"after a {BREAK_S:g} s break", derive(a, pos, cfg, valid=valid)[0], end_m)):
                rows = first_kept(got, ref, t0, v)
                if not rows:
                    print(f"v {v:g} m/s, fit {fit:g} s, {what}: no kept segment")
                    continue
                t_first = rows[0][0]
                print(f"v {v:g} m/s, fit {fit:g} s (settling {settle_s:.2f} s), {what}: first kept segment "
                      f"{t_first:.2f} s ({t_first * v:.1f} m) after it, max |dL| over the first "
                      f"{len(rows)} {max(e for _, e in rows):.3f} dB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
