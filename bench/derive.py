"""Benchmark of the derivation: 4 channels at 10 kHz fed in 100 ms blocks on one core.

Prints samples per second (channel-samples), the real-time factor and the peak of the
derivation's own allocations (tracemalloc, in a separate short pass so the timing is
not slowed by tracing). Run: python bench/derive.py [--seconds S]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc

# `python bench/derive.py` puts bench/ first on the path, where bench/sim.py would
# shadow the sim package: look packages up from the installed tree instead
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import numpy as np

from edge.derivation import DerivationConfig, SectionDeriver


def _blocks(seconds: float, fs: float, n_ch: int, speed_mps: float, block_s: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    n_block = int(round(block_s * fs))
    base = rng.standard_normal((n_block * 8, n_ch))  # reused: the cost is the derivation's, not the generator's
    n_blocks = int(round(seconds / block_s))
    for b in range(n_blocks):
        k = b % 8
        a = base[k * n_block:(k + 1) * n_block]
        pos = (b * n_block + np.arange(n_block)) * (speed_mps / fs)
        yield a, pos


def run(seconds: float, fs: float, n_ch: int, speed_mps: float, config: DerivationConfig, trace: bool):
    if trace:
        tracemalloc.start()
    d = SectionDeriver(fs, config, n_ch)
    if trace:
        tracemalloc.reset_peak()  # the design's temporaries are gone; keep what the deriver holds
    n_sections = 0
    t0 = time.process_time()
    for a, pos in _blocks(seconds, fs, n_ch, speed_mps, 0.1):
        n_sections += len(d.feed(a, pos))
    n_sections += len(d.flush())
    cpu = time.process_time() - t0
    peak = None
    if trace:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return cpu, n_sections, peak


def accuracy() -> None:
    """Round trip per speed and mode: worst |derived - actual| per band over the complete sections.

    The profile is sim.roughness's (300 m, seed 7, ISO 3095 + 0.1 m corrugation), the
    acceleration is synthesised in the frequency domain (sim.freqdomain), the actual
    levels are scipy.signal.welch of the profile on the same sections.
    """
    from scipy import signal

    from edge.bands import band_mean_squares, exact_centres_cpm, level_db, nominal_wavelengths_m
    from edge.derivation import derive_sections
    from sim.freqdomain import profile_record
    from sim.roughness import RoughnessSpec, generate_profile

    prof = generate_profile(RoughnessSpec(length_m=300.0), seed=7)
    dx = prof.spacing_m
    centres = exact_centres_cpm(nominal_wavelengths_m())
    bands = nominal_wavelengths_m()
    print("round trip (frequency-domain synthesis, 10 kHz): worst |derived - actual| per band [dB] "
          "over complete sections")
    print("mode                      v(m/s) sections  " + " ".join(f"{b:>6g}" for b in bands) + "   worst")
    for name, cfg in (("pre-whitened (default)", DerivationConfig()),
                      ("as written (no pre-whit.)", DerivationConfig(prewhiten=False))):
        for v in (5.0, 10.0, 20.0):
            rec = profile_record(prof, v, 10000.0)
            errs = []
            for s in derive_sections(rec.accel_mps2, 10000.0, rec.position_m, cfg):
                if s.segments_used < 10 or s.chainage_end_m > prof.length_m - 0.5:
                    continue
                i0, i1 = int(round(s.chainage_start_m / dx)), int(round(s.chainage_end_m / dx))
                k, p = signal.welch(prof.roughness_m[i0:i1], fs=1 / dx, window="hann",
                                    nperseg=int(round(4 / dx)), noverlap=int(round(2 / dx)))
                errs.append(s.levels_db - level_db(band_mean_squares(p, k[1] - k[0], centres)))
            e = np.max(np.abs(np.array(errs)), axis=0)
            print(f"{name:<26}{v:6g} {len(errs):8d}  " + " ".join(f"{x:6.2f}" for x in e) + f"  {e.max():6.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=120.0, help="simulated run length [s] (default 120)")
    ap.add_argument("--speed", type=float, default=10.0, help="constant speed [m/s] (default 10)")
    ap.add_argument("--accuracy", action="store_true",
                    help="also print the round-trip error per band, speed and mode")
    args = ap.parse_args()
    # one core: the derivation is single-threaded; keep BLAS/FFT threads out of it
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    fs, n_ch = 10000.0, 4
    cpus = {}
    for name, cfg in (("paper, pre-whitened (default)", DerivationConfig()),
                      ("paper, as written (no pre-whitening)", DerivationConfig(prewhiten=False)),
                      ("inverse", DerivationConfig(mode="inverse"))):
        cpu, n_sec, _ = run(args.seconds, fs, n_ch, args.speed, cfg, trace=False)
        cpus[name] = cpu
        samples = args.seconds * fs * n_ch
        print(f"derive [{name}]: {args.seconds:.0f} s of {n_ch} ch x {fs:.0f} Hz at {args.speed:g} m/s in "
              f"{cpu:.2f} s CPU: {samples / cpu:,.0f} samples/s, real-time factor {args.seconds / cpu:,.0f}x, "
              f"{n_sec} section records")
    print(f"derive cost ratio inverse / paper (pre-whitened): "
          f"{cpus['inverse'] / cpus['paper, pre-whitened (default)']:.2f}")
    _, _, peak_short = run(10.0, fs, n_ch, args.speed, DerivationConfig(), trace=True)
    _, _, peak_long = run(60.0, fs, n_ch, args.speed, DerivationConfig(), trace=True)
    print(f"derive peak memory (tracemalloc, own allocations): {peak_short / 1e6:.2f} MB for 10 s, "
          f"{peak_long / 1e6:.2f} MB for 60 s")
    if args.accuracy:
        accuracy()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
