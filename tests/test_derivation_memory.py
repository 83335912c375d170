"""Fixed memory (issue 2): a long run of 4-channel 10 kHz data in 100 ms blocks needs no more
of the derivation's own allocations than a short one (tracemalloc peaks).

The long run is real: 9,000 blocks of 1,000 x 4 samples through the full derivation at
10 m/s (15 minutes, 9 km, 450 sections). It used to be an hour within 1 MB (issue 2's
bound: 550 bytes per section over 1,800 sections, 103 s of the suite); 15 minutes within
100 kB bounds a growth per section 2.5 times tighter in a quarter of the time (the
peaks of 2 and 5 minutes differed by 186 bytes). A first, unmeasured run takes the
one-off allocations (lazy imports, caches) out of the comparison. To keep it quick the
acceleration blocks are drawn once and reused (the derivation's cost and memory do not
depend on the values).
"""

import tracemalloc

import numpy as np

from edge.core.derivation import DerivationConfig, SectionDeriver

FS = 10000.0
BLOCK = 1000  # 100 ms


def peak_bytes(seconds: float, config: DerivationConfig = DerivationConfig(), trace: bool = True) -> tuple[int, int]:
    """The tracemalloc peak of `seconds` of run through a new deriver, and its sections
    (trace=False: the run untraced, peak 0; a warm-up: the lazy imports done untraced
    run many times faster)."""
    rng = np.random.default_rng(0)
    blocks = rng.standard_normal((16, BLOCK, 4)) + 9.81
    speed = 10.0
    n_blocks = int(seconds * FS / BLOCK)
    step = np.arange(BLOCK) * (speed / FS)
    if trace:
        tracemalloc.start()
    d = SectionDeriver(FS, config, 4)
    # the filter design's temporaries are freed again: measure from here (what the deriver
    # keeps plus whatever feeding allocates), so that a growth is not hidden under them
    tracemalloc.reset_peak()
    n_sections = 0
    for b in range(n_blocks):
        # records are consumed (as the daemon writes them out), not kept
        n_sections += len(d.feed(blocks[b % 16], b * BLOCK * speed / FS + step))
    n_sections += len(d.flush())
    if not trace:
        return 0, n_sections
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak, n_sections


def test_fifteen_minutes_need_no_more_memory_than_two():
    peak_bytes(10.0, trace=False)  # warm-up: one-off allocations
    peak_short, n_short = peak_bytes(120.0)
    peak_long, n_long = peak_bytes(900.0)
    assert n_short == 4 * 60 and n_long == 4 * 450
    print(f"tracemalloc peak: {peak_short / 1e6:.3f} MB for 2 minutes, {peak_long / 1e6:.3f} MB for 15")
    assert abs(peak_long - peak_short) < 100_000, (peak_short, peak_long)


def test_inverse_mode_five_minutes_need_no_more_memory_than_one():
    # the inverse mode (distance cells, standstill noise estimator) in the same way, over
    # five minutes (3 km, 150 sections): 100 kB bounds 670 bytes per section
    cfg = DerivationConfig(mode="inverse", noise_density_mps2_per_rthz=1e-3)
    peak_bytes(10.0, cfg, trace=False)  # warm-up
    peak_minute, n_minute = peak_bytes(60.0, cfg)
    peak_five, n_five = peak_bytes(300.0, cfg)
    assert n_minute == 4 * 30 and n_five == 4 * 150
    print(f"inverse mode tracemalloc peak: {peak_minute / 1e6:.3f} MB for a minute, {peak_five / 1e6:.3f} MB for five")
    assert abs(peak_five - peak_minute) < 100_000, (peak_minute, peak_five)
