"""Benchmark of `roughlog replay`: raw MCAP -> summary records, CPU time against the run's length.

For each raw file given (default: the `line` scenario simulated once into --work with
`roughlog sim line`, 85 s, 1 channel), `--repeat` interleaved rounds of:

* replay: `edge.commands.replay.replay_files` over the file (the code the command runs,
  without printing), every record consumed;
* baseline, reading only: `edge.formats.rawlog.RawReader` over the file, every item decoded
  (`AccelBlock.to_sample_block()`), nothing derived;
* baseline, derivation only: `SectionDeriver` fed the same samples with a position
  growing at 10 m/s (no NMEA, no timeline).

Printed: the real-time factor (run seconds / CPU seconds, median and spread), per
channel (x the channel count), against the goal (>= 200x per channel: 4 ch x 10 kHz
>= 50x), the warm-up round apart, the load average, and with --profile the top entries
of a cProfile of one replay (internal time). Threads pinned to one before numpy.

Run: python bench/replay.py [RAW.mcap ...] [--repeat 5] [--profile]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/replay.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.replay", *sys.argv[1:]])

import numpy as np

from edge.formats import rawlog
from edge.commands.replay import replay_files
from edge.core.derivation import SectionDeriver

GOAL_PER_CHANNEL = 200.0  # issue 21


def run_info(path: Path) -> tuple[float, float, int]:
    """(run seconds from the sample count, sample rate, channels)."""
    n, fs, ch = 0, None, None
    for item in rawlog.RawReader(path):
        if isinstance(item, rawlog.RunMetadata) and fs is None:
            fs, ch = float(item.sample_rate_hz), int(item.n_channels)
        elif isinstance(item, rawlog.AccelBlock):
            n += item.to_sample_block().n_samples
    return n / fs, fs, ch


def cpu_replay(path: Path) -> tuple[float, int]:
    t0 = time.process_time()
    n = sum(1 for _ in replay_files([str(path)]))
    return time.process_time() - t0, n


def cpu_read(path: Path) -> float:
    t0 = time.process_time()
    for item in rawlog.RawReader(path):
        if isinstance(item, rawlog.AccelBlock):
            item.to_sample_block()
    return time.process_time() - t0


def load_samples(path: Path) -> tuple[list, float, int]:
    blocks, fs, ch = [], None, None
    for item in rawlog.RawReader(path):
        if isinstance(item, rawlog.RunMetadata) and fs is None:
            fs, ch = float(item.sample_rate_hz), int(item.n_channels)
        elif isinstance(item, rawlog.AccelBlock):
            b = item.to_sample_block()
            blocks.append(b.samples.astype(float) * b.scale_mps2_per_count)
    return blocks, fs, ch


def cpu_derive(blocks: list, fs: float, ch: int) -> float:
    t0 = time.process_time()
    d = SectionDeriver(fs, None, ch)
    i = 0
    for a in blocks:
        n = a.shape[0]
        d.feed(a, (i + np.arange(n)) * (10.0 / fs))
        i += n
    d.flush()
    return time.process_time() - t0


def _fmt(run_s: float, cpus: list[float]) -> str:
    med = statistics.median(cpus)
    return (f"{med:.3f} s CPU (median of {len(cpus)}; min {min(cpus):.3f}, max {max(cpus):.3f}): "
            f"{run_s / med:,.0f}x real time ({run_s / max(cpus):,.0f}-{run_s / min(cpus):,.0f}x)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("raw", nargs="*", help="raw MCAP files (default: roughlog sim line into --work)")
    ap.add_argument("--work", default="/tmp/roughlog-bench-replay", help="where the default run is simulated")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--profile", action="store_true", help="also print a cProfile of one replay (top 15)")
    args = ap.parse_args()
    paths = [Path(p) for p in args.raw]
    if not paths:
        raw = Path(args.work) / "raw.mcap"
        if not raw.exists():
            print(f"replay: simulating the line scenario into {args.work} (once)", flush=True)
            env = dict(os.environ, PYTHONPATH=str(ROOT))
            subprocess.run([sys.executable, "-m", "edge.cli", "sim", "line", "--out", args.work], check=True, env=env)
        paths = [raw]
    for path in paths:
        run_s, fs, ch = run_info(path)
        blocks, _, _ = load_samples(path)
        warm = cpu_replay(path)[0]
        rep, rd, der = [], [], []
        n_rec = 0
        for _ in range(args.repeat):
            rd.append(cpu_read(path))
            der.append(cpu_derive(blocks, fs, ch))
            c, n_rec = cpu_replay(path)
            rep.append(c)
        load = os.getloadavg()
        med = statistics.median(rep)
        per_ch = run_s / med * ch
        goal = GOAL_PER_CHANNEL / ch
        print(f"replay {path.name}: {run_s:.1f} s of {ch} ch x {fs:.0f} Hz, {path.stat().st_size / 1e6:.1f} MB; "
              f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; warm-up replay (excluded) {warm:.3f} s CPU")
        print(f"replay [whole: replay_files, {n_rec} records]: {_fmt(run_s, rep)}; per channel {per_ch:,.0f}x; "
              f"goal >= {GOAL_PER_CHANNEL:.0f}x per channel ({goal:.0f}x for {ch} ch): "
              f"{'meets' if per_ch >= GOAL_PER_CHANNEL else 'MISSES'}")
        print(f"replay baseline [reading only: RawReader + to_sample_block]: {_fmt(run_s, rd)}")
        print(f"replay baseline [derivation only: SectionDeriver, same samples, 10 m/s]: {_fmt(run_s, der)}")
        rest = [r - a - b for r, a, b in zip(rep, rd, der)]
        print(f"replay rest [NMEA, timeline, pipeline = whole - reading - derivation, per round]: median "
              f"{statistics.median(rest):.3f} s CPU ({statistics.median(rest) / med * 100:.0f} % of the whole)")
        if args.profile:
            import cProfile
            import io
            import pstats

            pr = cProfile.Profile()
            pr.enable()
            sum(1 for _ in replay_files([str(path)]))
            pr.disable()
            s = io.StringIO()
            pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(15)
            print(f"replay profile {path.name} (cProfile, internal time, top 15):")
            for line in s.getvalue().splitlines():
                if line.strip():
                    print("    " + line.replace(str(ROOT) + "/", ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
