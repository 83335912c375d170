"""Benchmark of the derivation: 4 channels at 10 kHz fed in 100 ms blocks on one core.

Prints samples per second (channel-samples), the real-time factor and the peak of the
derivation's own allocations (tracemalloc, in a separate short pass so the timing is
not slowed by tracing). Run: python bench/derive.py [--seconds S]
"""

from __future__ import annotations

import argparse
import os
import time
import tracemalloc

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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=120.0, help="simulated run length [s] (default 120)")
    ap.add_argument("--speed", type=float, default=10.0, help="constant speed [m/s] (default 10)")
    args = ap.parse_args()
    # one core: the derivation is single-threaded; keep BLAS/FFT threads out of it
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    fs, n_ch = 10000.0, 4
    for name, cfg in (("paper, pre-whitened (default)", DerivationConfig()),
                      ("paper, as written (no pre-whitening)", DerivationConfig(prewhiten=False))):
        cpu, n_sec, _ = run(args.seconds, fs, n_ch, args.speed, cfg, trace=False)
        samples = args.seconds * fs * n_ch
        print(f"derive [{name}]: {args.seconds:.0f} s of {n_ch} ch x {fs:.0f} Hz at {args.speed:g} m/s in "
              f"{cpu:.2f} s CPU: {samples / cpu:,.0f} samples/s, real-time factor {args.seconds / cpu:,.0f}x, "
              f"{n_sec} section records")
    _, _, peak_short = run(10.0, fs, n_ch, args.speed, DerivationConfig(), trace=True)
    _, _, peak_long = run(60.0, fs, n_ch, args.speed, DerivationConfig(), trace=True)
    print(f"derive peak memory (tracemalloc, own allocations): {peak_short / 1e6:.2f} MB for 10 s, "
          f"{peak_long / 1e6:.2f} MB for 60 s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
