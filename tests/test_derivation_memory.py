"""Fixed memory (issue 2): one hour of 4-channel 10 kHz data in 100 ms blocks needs no more
of the derivation's own allocations than one minute (tracemalloc peak within 1 MB).

The hour is real: 36,000 blocks of 1,000 x 4 samples through the full derivation at
10 m/s (36 km, 1,800 sections; about 20 s of CPU with tracing on). To keep it quick the
acceleration blocks are drawn once and reused (the derivation's cost and memory do not
depend on the values).
"""

import tracemalloc

import numpy as np

from edge.core.derivation import DerivationConfig, SectionDeriver

FS = 10000.0
BLOCK = 1000  # 100 ms


def peak_bytes(seconds: float, config: DerivationConfig = DerivationConfig()) -> tuple[int, int]:
    rng = np.random.default_rng(0)
    blocks = rng.standard_normal((16, BLOCK, 4)) + 9.81
    speed = 10.0
    n_blocks = int(seconds * FS / BLOCK)
    step = np.arange(BLOCK) * (speed / FS)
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
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak, n_sections


def test_an_hour_needs_no_more_memory_than_a_minute():
    peak_minute, n_minute = peak_bytes(60.0)
    peak_hour, n_hour = peak_bytes(3600.0)
    assert n_minute == 4 * 30 and n_hour == 4 * 1800
    print(f"tracemalloc peak: {peak_minute / 1e6:.2f} MB for a minute, {peak_hour / 1e6:.2f} MB for an hour")
    assert abs(peak_hour - peak_minute) < 1_000_000, (peak_minute, peak_hour)


def test_inverse_mode_ten_minutes_need_no_more_memory_than_one():
    # the inverse mode (distance cells, standstill noise estimator) in the same way, over
    # ten minutes (6 km, 300 sections) to keep the suite quick
    cfg = DerivationConfig(mode="inverse", noise_density_mps2_per_rthz=1e-3)
    peak_minute, n_minute = peak_bytes(60.0, cfg)
    peak_ten, n_ten = peak_bytes(600.0, cfg)
    assert n_minute == 4 * 30 and n_ten == 4 * 300
    print(f"inverse mode tracemalloc peak: {peak_minute / 1e6:.2f} MB for a minute, {peak_ten / 1e6:.2f} MB for ten")
    assert abs(peak_ten - peak_minute) < 1_000_000, (peak_minute, peak_ten)
