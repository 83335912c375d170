"""`roughlog derive-demo`: the derivation on a built-in synthetic tram signal.

A random ISO 3095 roughness (20 mm - 1 m, the 40 cm - 1 m extension continuing the
40-20 cm slope) with a 0.1 m, 50 um corrugation, run over at constant speed; the
axle-box acceleration is synthesised in the frequency domain through H(omega) with the
Table 2 vehicle-track parameters (sim.freqdomain), then derived back section by section
(edge.derivation) and printed as a table of band levels (dB re 1 um), with the levels
of the profile itself ("actual": the same Welch on the same sections) for comparison.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--speed", type=float, default=10.0, help="constant speed in m/s (default 10)")
    parser.add_argument("--length", type=float, default=200.0, help="length of track in m (default 200)")
    parser.add_argument("--sample-rate", type=float, default=10000.0, help="accelerometer sample rate in Hz (default 10000)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the random roughness (default 1)")
    parser.add_argument("--no-prewhiten", action="store_true",
                        help="the paper's procedure exactly as written (no pre-whitening; biased long bands)")
    parser.add_argument("--jsonl", action="store_true", help="print the summary records as JSON Lines instead of a table")


def _profile(length_m: float, seed: int):
    try:
        from sim.roughness import RoughnessSpec, generate_profile
    except ImportError:  # the simulator's profile generator is optional here
        from sim.freqdomain import random_profile
        return random_profile(length_m, 0.0005, seed=seed)
    p = generate_profile(RoughnessSpec(length_m=length_m), seed=seed)
    return p.distance_m, p.roughness_m


def _actual_levels(x, r, start, end):
    from scipy import signal

    from edge.core.bands import band_mean_squares, exact_centres_cpm, level_db, nominal_wavelengths_m
    dx = x[1] - x[0]
    i0, i1 = int(round(start / dx)), int(round(end / dx))
    nper = int(round(4.0 / dx))
    k, p = signal.welch(r[i0:i1], fs=1 / dx, window="hann", nperseg=nper, noverlap=nper // 2)
    return level_db(band_mean_squares(p, k[1] - k[0], exact_centres_cpm(nominal_wavelengths_m())))


def run(args: argparse.Namespace) -> int:
    from edge.core.derivation import DerivationConfig, derive_sections
    from sim.freqdomain import constant_speed_record

    if not (args.length >= 30):
        print("derive-demo: --length must be at least 30 m", file=sys.stderr)
        return 2
    try:
        x, r = _profile(args.length, args.seed)
        rec = constant_speed_record(x, r, args.speed, args.sample_rate, pad_m=20.0, drop_above_nyquist=True)
        cfg = DerivationConfig(prewhiten=not args.no_prewhiten)
        sections = derive_sections(rec.accel_mps2, args.sample_rate, rec.position_m, cfg)
    except ValueError as exc:
        print(f"derive-demo: {exc}", file=sys.stderr)
        return 2
    sections = [s for s in sections if s.chainage_end_m <= x[-1]]
    if args.jsonl:
        for s in sections:
            print(json.dumps(s.record(run_id="derive-demo"), allow_nan=False))
        return 0
    full = [s for s in sections if s.segments_used > 0]
    print(f"roughlog derive-demo: {args.length:g} m of ISO 3095 roughness + 0.1 m corrugation at "
          f"{args.speed:g} m/s, {args.sample_rate:g} Hz, {'no ' if args.no_prewhiten else ''}pre-whitening")
    print(f"{len(sections)} sections of 22 m every 20 m; levels in dB re 1 um (-- = not valid); "
          f"'act' = the profile's own level in the last section shown")
    if not full:
        print("no section had a usable segment")
        return 0
    show = full[:8]
    head = "band (m) " + "".join(f"{'s' + str(s.index):>7}" for s in show) + f"{'act':>7}{'ISO3095':>8}"
    print(head)
    actual = _actual_levels(x, r, show[-1].chainage_start_m, show[-1].chainage_end_m)
    for b, lam in enumerate(show[0].bands_m):
        cells = "".join(f"{s.levels_db[b]:7.1f}" if np.isfinite(s.levels_db[b]) else f"{'--':>7}" for s in show)
        print(f"{lam:<9g}{cells}{actual[b]:7.1f}{show[0].limit_db[b]:8.1f}")
    print("used    " + "".join(f"{s.segments_used:>7d}" for s in show))
    print("v (m/s) " + "".join(f"{s.speed_mean_mps:7.2f}" if s.speed_mean_mps else f"{'--':>7}" for s in show))
    disc: dict[str, int] = {}
    for s in sections:
        for k, v in s.segments_discarded.items():
            disc[k] = disc.get(k, 0) + v
    if disc:
        print("discarded segments: " + ", ".join(f"{k} {v}" for k, v in sorted(disc.items()))
              + " (missing-samples at the start: the pre-whitening settling)")
    err = show[-1].levels_db - actual
    print(f"last section: largest |derived - actual| {np.nanmax(np.abs(err)):.2f} dB")
    return 0
