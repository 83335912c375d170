"""What today's derivation makes of a service day, per kind of track (docs/results.md).

Reads a day written by ``roughlog sim service-day --out DIR`` from its files alone:
each pass's raw MCAP (the ADC counts and their scale), the pass's speed profile from
day.json (run distance of each sample: ideal positioning, so that the error is the
derivation's and not the GPS's), the rail's truth (rail.csv) and the stretches
(track.json). Each pass is derived with ``edge.derivation.derive_sections`` and the
default ``DerivationConfig()`` (Table 2 everywhere, the default inverse mode); each
section's run-distance span is mapped to route chainage, and its band levels are
compared with the rail truth's over that chainage (``edge.depot.compare.truth_levels_db``,
the derivation's own Welch). A section counts for a kind of track when its chainage
span, widened by 12 m each side (the moving mesh's reach plus the transition), lies
in one stretch. The truth is the rail alone: the measured levels also hold the
wheel's roughness and the second axle's coupling, which today's derivation ignores.

Printed per kind: for each band the mean error (derived - true) [dB], its rms over
the sections, and the number of sections; then the worst |mean| per kind.

Usage: python bench/day_error.py DIR [--passes K]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/day_error.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.day_error", *sys.argv[1:]])

import numpy as np

from edge.formats import rawlog
from edge.depot.compare import truth_levels_db
from edge.core.derivation import DerivationConfig, derive_sections
from sim.run import read_truth_csv
from sim.speed import SpeedTable

MARGIN_M = 12.0


def pass_signal(path: str) -> tuple[np.ndarray, float]:
    """(channel-0 acceleration [m/s^2] in counter order, nominal rate) of a raw file."""
    blocks = []
    fs = None
    for item in rawlog.RawReader(path):
        if isinstance(item, rawlog.AccelBlock):
            blocks.append((item.first_counter, item.acceleration_mps2()[:, 0]))
            fs = item.sample_rate_hz
    blocks.sort(key=lambda b: b[0])
    return np.concatenate([b[1] for b in blocks]), float(fs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--passes", type=int, default=None)
    args = ap.parse_args(argv)
    print("load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    man = json.load(open(os.path.join(args.dir, "day.json")))
    track = json.load(open(os.path.join(args.dir, man["track"])))
    rx, rr = read_truth_csv(os.path.join(args.dir, man["rail"]))
    cfg = DerivationConfig()
    errs: dict[str, list[np.ndarray]] = {}
    bands_m = None
    t0 = time.process_time()
    passes = man["passes"][: args.passes] if args.passes else man["passes"]
    for p in passes:
        acc, fs = pass_signal(os.path.join(args.dir, p["raw"]))
        sp = SpeedTable(points=tuple(tuple(x) for x in p["speed_points"]), against="time")
        s = np.asarray(sp.state(np.arange(len(acc)) / fs)[0], float)
        sections = derive_sections(acc, fs, s, cfg)
        d = p["direction"]
        for sec in sections:
            a = p["start_chainage_m"] + d * sec.chainage_start_m
            b = p["start_chainage_m"] + d * sec.chainage_end_m
            lo, hi = min(a, b), max(a, b)
            kind = None
            for st in track["stretches"]:
                if st["start_m"] <= lo - MARGIN_M and hi + MARGIN_M <= st["end_m"]:
                    kind = st["kind"]
            if kind is None:
                continue
            bands_m = [float(x) for x in sec.bands_m]
            truth, n = truth_levels_db(rx, rr, lo, hi, bands_m, cfg.segment_length_m, cfg.segment_overlap)
            if n == 0:
                continue
            errs.setdefault(kind, []).append(np.asarray(sec.levels_db, float) - truth)
    cpu = time.process_time() - t0
    print(f"{len(passes)} passes derived in {cpu:.1f} s cpu; derivation: DerivationConfig() (Table 2, mode "
          f"{cfg.mode}); truth: the rail alone (rail.csv)")
    print("kind     band_m   mean_dB  rms_dB  sections")
    for kind in ("street", "ballast", "slab"):
        if kind not in errs:
            print(f"{kind:8s} no section inside one stretch")
            continue
        e = np.array(errs[kind])
        worst = 0.0
        for j, b in enumerate(bands_m):
            col = e[:, j][np.isfinite(e[:, j])]
            if not len(col):
                print(f"{kind:8s} {b:7.4f}      -       -     0")
                continue
            m = float(np.mean(col))
            worst = max(worst, abs(m))
            print(f"{kind:8s} {b:7.4f}  {m:+7.2f}  {float(np.sqrt(np.mean(col ** 2))):6.2f}  {len(col):5d}")
        print(f"{kind:8s} worst |mean error| {worst:.2f} dB over {len(e)} sections")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
