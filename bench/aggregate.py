"""Benchmark `edge.aggregate`: a fleet's summaries for a week through the DuckDB queries.

Writes synthetic summary files (one per vehicle per day; records shaped like the
derivation's, 18 bands and a 200-line PSD each, as the daemon writes them with
psd enabled), then times `aggregate_files` by day and by week, and, as a baseline
in the same run, reading the same files with Python's json module alone (what any
aggregation in Python must at least pay). Prints records/s and the ratio.

    python bench/aggregate.py [--vehicles 2] [--days 7] [--sections 300] [--passes 10]
"""

from __future__ import annotations

import os
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/aggregate.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.aggregate", *sys.argv[1:]])

from edge.depot.aggregate import AggregateConfig, aggregate_files
from edge.core.bands import iso3095_limit_db, nominal_wavelengths_m


def write_fleet(out: Path, vehicles: int, days: int, sections: int, passes: int, seed: int = 1) -> list[Path]:
    rng = np.random.default_rng(seed)
    bands = [float(b) for b in nominal_wavelengths_m(0.02, 1.0)]
    limit = [float(v) for v in iso3095_limit_db(bands)]
    kappa = [0.25 * j for j in range(1, 201)]
    files = []
    for v in range(vehicles):
        for d in range(days):
            path = out / f"T{v:02d}-2026-12-{7 + d:02d}.jsonl"
            with open(path, "w") as f:
                for p in range(passes):
                    direction = "increasing" if p % 2 == 0 else "decreasing"
                    for s in range(sections):
                        levels = (np.array(limit) + rng.normal(0, 2, len(bands))).round(3)
                        rec = {
                            "schema_version": 1, "mode": "paper", "vehicle_id": f"T{v:02d}", "sensor_id": "a",
                            "channel": 0, "axle_box": "1L", "rail": "left", "run_id": f"T{v:02d}-{d}-{p}",
                            "section": s, "chainage_start_m": 20.0 * s, "chainage_end_m": 20.0 * s + 22,
                            "chainage_ref": "route", "direction": direction,
                            "time_start_utc": f"2026-12-{7 + d:02d}T{6 + p:02d}:00:00.000Z",
                            "time_end_utc": f"2026-12-{7 + d:02d}T{6 + p:02d}:00:02.000Z",
                            "lat_deg": 52.2, "lon_deg": 0.12, "speed_min_mps": 9.0, "speed_mean_mps": 10.0,
                            "speed_max_mps": 11.0, "segments_used": 10, "segments_discarded": {},
                            "bands_m": bands, "levels_db": levels.tolist(), "limit_db": limit,
                            "exceedance_db": (levels - np.array(limit)).round(3).tolist(),
                            "rms_accel_mps2": float(rng.uniform(1, 3)), "quality": [],
                            "psd": {"kappa_cpm": kappa, "roughness_m2_per_cpm": [1e-12] * len(kappa)},
                        }
                        f.write(json.dumps(rec) + "\n")
            files.append(path)
    return files


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=2)
    ap.add_argument("--days", type=int, default=7)
    ap.add_argument("--sections", type=int, default=300)
    ap.add_argument("--passes", type=int, default=10)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        files = write_fleet(Path(tmp), args.vehicles, args.days, args.sections, args.passes)
        n_records = args.vehicles * args.days * args.sections * args.passes
        size_mb = sum(p.stat().st_size for p in files) / 1e6
        print(f"input: {len(files)} files, {n_records} summary records, {size_mb:.1f} MB")
        t0 = time.perf_counter()
        for p in files:
            with open(p) as f:
                for line in f:
                    json.loads(line)
        t_json = time.perf_counter() - t0
        print(f"baseline json.loads of every line: {t_json:.2f} s, {n_records / t_json:,.0f} records/s")
        for by in ("day", "week"):
            t0 = time.perf_counter()
            out = aggregate_files(files, AggregateConfig(by=by), progress=False)
            t = time.perf_counter() - t0
            print(f"aggregate --by {by}: {t:.2f} s, {n_records / t:,.0f} records/s, {len(out)} aggregate records, "
                  f"{t / t_json:.2f} x the json.loads baseline")
    return 0


if __name__ == "__main__":
    sys.exit(main())
