"""The daemon's memory stays flat: malloc tuned at start, fixed-size histories, a flat RSS.

- `edge.memory.tune_malloc` really fixes glibc's mmap threshold (checked in a fresh
  interpreter against the untuned default, which is the behaviour that let the
  daemon's RSS creep up: big numpy temporaries carved from the arenas after the
  first big free);
- the pipeline's histories and the summaries' duplicate keys take their memory
  when built, not while they fill (tracemalloc);
- the pipeline's buffers are resident once built (`edge.service.memory.prefault`): no page
  of them is left for the run to map later, which is what made the RSS creep;
- the real daemon, alone in a process of its own (`hil.looped.LoopedDaemon`), reports
  its memory in its status, with malloc tuned, and its RSS level after warm-up stays
  within the issue's 2 MB over minutes of run.
"""

from __future__ import annotations

import json
import mmap
import os
import subprocess
import sys
import time
import tracemalloc

import numpy as np
import pytest

from daemon_helpers import ROOT, SHORT_SCENARIO
from edge.service import memory
from edge.core.pipeline import FixedRing

GLIBC = memory.mallinfo() is not None

_PROBE = r"""
import json, sys
import numpy as np
from edge.service import memory
tuned = memory.tune_malloc() if sys.argv[1] == "tuned" else None
big = np.ones(8 << 20, dtype=np.uint8)   # mmapped (default threshold 128 KiB) ...
del big                                  # ... and its free raises glibc's dynamic threshold to 8 MiB
m0 = memory.mallinfo().mmapped_bytes
a = np.ones(1 << 20, dtype=np.uint8)     # 1 MiB: mmapped only if the threshold stayed low
m1 = memory.mallinfo().mmapped_bytes
print(json.dumps({"tuned": tuned, "mmapped_delta": m1 - m0}))
"""


def _probe(mode: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    r = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, timeout=60,
                       cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.skipif(not GLIBC, reason="glibc malloc (mallopt, mallinfo2) not available on this system")
def test_tune_malloc_keeps_big_temporaries_mmapped_after_a_big_free():
    untuned = _probe("untuned")
    tuned = _probe("tuned")
    # glibc's default: after an 8 MiB block is freed, a 1 MiB block comes from the arena
    # (where its pages stay when freed: the RSS creep)
    assert untuned["mmapped_delta"] < (1 << 20), untuned
    # tuned: the threshold is fixed, the block is mapped (and unmapped when freed)
    assert tuned["tuned"] is True
    assert tuned["mmapped_delta"] >= (1 << 20), tuned


def test_memory_calls_fail_soft():
    # whatever the C library, these return values, never raise
    assert isinstance(memory.trim(), bool)
    info = memory.process_memory()
    assert set(info) >= {"rss_bytes", "rss_anon_bytes", "malloc_in_use_bytes"}
    if sys.platform.startswith("linux"):
        assert info["rss_bytes"] > 0 and info["rss_anon_bytes"] > 0


def test_fixed_ring_keeps_the_newest_rows_oldest_first():
    r = FixedRing(4, 2)
    assert len(r) == 0 and r.array().shape == (0, 2)
    for i in range(3):
        r.append(i, 10 * i)
    np.testing.assert_array_equal(r.array()[:, 0], [0, 1, 2])
    for i in range(3, 10):
        r.append(i, 10 * i)
    a = r.array()
    np.testing.assert_array_equal(a, [[6, 60], [7, 70], [8, 80], [9, 90]])
    with pytest.raises(ValueError):
        FixedRing(0, 2)


def _rss_anon_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssAnon:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no RssAnon in /proc/self/status")


class _Holder:
    """An object of this project's package (prefault walks those) holding arrays."""

    __module__ = "edge.test_holder"

    def __init__(self) -> None:
        # fresh anonymous mappings, as np.zeros gets from calloc for a buffer this big in a
        # new process: in this long-lived test process malloc may hand np.zeros memory it
        # already holds (resident), which would leave prefault nothing to map
        self.buf = _fresh(4 * (1 << 18)).reshape(4, 1 << 18)   # 8 MiB, mapped on first write
        self.nested = {"a": [_fresh(1 << 18)]}                  # 2 MiB, two levels down
        self.buf[0, :8] = np.arange(8)


def _fresh(n: int) -> np.ndarray:
    """n float64 zeros in pages of their own that no one has written yet."""
    return np.frombuffer(mmap.mmap(-1, n * 8, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS), dtype=np.float64)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RSS from /proc")
def test_prefault_makes_the_buffers_resident_and_keeps_their_contents():
    h = _Holder()
    before = _rss_anon_mib()
    touched = memory.prefault(h)
    grown = _rss_anon_mib() - before
    assert touched == 10 << 20
    assert 9.0 < grown < 11.5, grown                # np.zeros had left ~10 MiB unmapped
    np.testing.assert_array_equal(h.buf[0, :8], np.arange(8))
    assert not h.buf[1:].any() and not h.nested["a"][0].any()
    again = _rss_anon_mib()
    memory.prefault(h)
    assert _rss_anon_mib() - again < 0.5             # nothing left to map


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RSS from /proc")
def test_the_daemons_pipeline_has_no_page_left_to_map_after_prefault():
    """The reference load's pipeline (4 channels at 10 kHz) as the daemon builds it: after
    `prefault`, writing a byte into every page of every array it holds maps nothing more
    (before, ~18 MiB of its buffers were unmapped: the RSS creep)."""
    from edge.service.config import config_from_mapping
    from edge.service.daemon import Daemon

    cfg = config_from_mapping({"vehicle": {"id": "mem"}, "sources": {"adc": {"sample_rate_hz": 10000.0}}},
                              source="test")
    d = Daemon(cfg, run_id="mem")
    pipeline = d._make_pipeline(10000.0, 4)
    arrays = []
    seen: set[int] = set()

    def collect(o, depth=0):
        if depth > 6 or id(o) in seen:
            return
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            arrays.append(o)
        elif isinstance(o, (list, tuple)):
            for x in o:
                collect(x, depth + 1)
        elif isinstance(o, dict):
            for x in o.values():
                collect(x, depth + 1)
        elif type(o).__module__.startswith("edge") and hasattr(o, "__dict__"):
            for x in vars(o).values():
                collect(x, depth + 1)

    assert memory.prefault(pipeline) > 16 << 20
    collect(pipeline)
    before = _rss_anon_mib()
    for a in arrays:
        if a.flags.c_contiguous and a.flags.writeable and a.nbytes >= 4096:
            b = a.reshape(-1).view(np.uint8)
            b[::4096] = b[::4096].copy()
    assert _rss_anon_mib() - before < 0.5


def test_histories_and_dedup_keys_take_no_memory_while_they_fill(tmp_path):
    from edge.service.storage import DEDUP_WINDOW, SummaryStore

    ring = FixedRing(6000, 3)
    store = SummaryStore(tmp_path, "run-a")
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        for i in range(12000):
            ring.append(float(i), 1.0, 2.0)
        for i in range(DEDUP_WINDOW + 100):
            store._remember(i * 7919)
        grown, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # a deque of 6000 3-float tuples is ~0.8 MB, a set + deque of 4096 keys ~0.3 MB
    assert grown - base < 20_000, grown - base
    assert store._known(7919 * (DEDUP_WINDOW + 99)) and not store._known(0)


# the short scenario (300 m at 15 m/s) with the reference load's 4 channels
FOUR_CHANNELS = SHORT_SCENARIO.replace('name = "short"', 'name = "short-4ch"') + "".join(
    f'\n[[acquisition.channels]]\naxle_box = "{box}"\nrail = "{rail}"\n'
    for box, rail in (("1L", "left"), ("1R", "right"), ("2L", "left"), ("2R", "right")))


def growth_over_window(samples: list[tuple[float, int]], t0: float, t1: float) -> tuple[float, int]:
    """RSS growth across run time [t0, t1] from the trend of all the samples in it, bytes:
    the Theil-Sen slope (the median of the pairwise slopes, `scipy.stats.theilslopes`)
    times the window's length, and the number of samples. A buffer that grows with the
    run grows the RSS steadily, which the slope measures over every sample; two medians
    at the ends (the test before) also moved with a single late step of the allocator."""
    from scipy.stats import theilslopes

    window = [(t, r) for t, r in samples if t0 <= t <= t1]
    assert len(window) >= 20, f"only {len(window)} RSS samples between {t0} and {t1} s of run"
    stride = max(1, len(window) // 300)  # theilslopes is O(n^2) in memory
    t, r = np.array(window[::stride], dtype=float).T
    slope_bps = float(theilslopes(r, t)[0])
    return slope_bps * (t1 - t0), len(window)


def run_and_sample_rss(tmp_path, wall_s: float = 42.0, speedup: float = 10.0):
    """The real daemon in a process of its own (`hil.looped.LoopedDaemon`: `roughlog run --config`,
    the short 4-channel scenario looping on a serial pty ADC and a pty GPS): [(run time s, RSS
    bytes)] of the daemon's process sampled from /proc every 0.2 s wall, its last status and its
    exit code on SIGTERM."""
    import tomllib

    from hil.tram import load_simulated_run
    from hil.looped import LoopedDaemon, rss_and_cpu
    from sim.scenario import Scenario

    run = load_simulated_run(Scenario.from_mapping(tomllib.loads(FOUR_CHANNELS)), tmp_path / "cache")
    looped = LoopedDaemon(run, tmp_path / "work", speedup=speedup)
    samples: list[tuple[float, int]] = []
    try:
        looped.start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < wall_s:
            assert not looped.problems(), (looped.problems(), looped.log_file.read_text()[-3000:])
            samples.append((looped.played_s, rss_and_cpu(looped.pid)[0]))
            time.sleep(0.2)
        last = looped.status()
    finally:
        rc = looped.stop()
    assert rc == 0, looped.log_file.read_text()[-3000:]
    return samples, last


# Found (issue 16): the growth was the pipeline's buffers becoming resident as the run first
# reached into them (np.zeros: pages mapped on first write; the derivation's sample buffer is
# sized for a segment at the slowest speed), +2.16 MB over this window before the daemon
# prefaulted them (edge.service.memory.prefault), +0.50 MB after, in the same conditions.
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RSS from /proc")
def test_daemon_rss_is_flat_after_warm_up(tmp_path):
    """The real daemon alone in its process, fed the short 4-channel scenario lap after lap at
    10x for 7 min of run: from minute 2 on, the trend of its RSS over every sample (0.2 s
    apart) projects less than the issue's 2 MB over the window."""
    samples, status = run_and_sample_rss(tmp_path)
    if GLIBC:
        assert status["memory"]["malloc_tuned"] is True
    assert status["memory"]["rss_bytes"] > 0 and status["sections_done"] > 0
    t_end = samples[-1][0]
    assert t_end >= 240.0, f"the tram played only {t_end:.0f} s of run"
    growth, n = growth_over_window(samples, 120.0, t_end)
    first = np.median([r for t, r in samples if 120.0 <= t <= 180.0])
    last = np.median([r for t, r in samples if t_end - 60.0 <= t <= t_end])
    assert growth < 2e6, (f"RSS trend {growth / 1e6:+.2f} MB from minute 2 to {t_end / 60:.1f} over {n} samples "
                          f"(level {first / 2**20:.1f} -> {last / 2**20:.1f} MiB); queues {status['queues']}")


def test_the_trend_sees_steady_growth_and_not_a_flat_noisy_level():
    """`growth_over_window` can fail: 3 MB of steady growth over the window is measured as
    such under noise and an outlier; a flat level with the same noise is not growth."""
    rng = np.random.default_rng(3)
    t = np.arange(120.0, 420.0, 2.0)
    noise = rng.normal(0.0, 150e3, t.size)
    noise[40] += 4e6  # one sample during a burst
    flat = [(float(a), int(100e6 + b)) for a, b in zip(t, noise)]
    steady = [(float(a), int(100e6 + 3e6 * (a - 120.0) / 300.0 + b)) for a, b in zip(t, noise)]
    g_flat, _ = growth_over_window(flat, 120.0, 420.0)
    g_steady, _ = growth_over_window(steady, 120.0, 420.0)
    assert abs(g_flat) < 0.3e6, g_flat
    assert 2.5e6 < g_steady < 3.5e6, g_steady
