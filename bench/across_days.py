"""Figures of issue 8's three-day run: the drop after grinding, and how well the two directions agree.

The same runs as tests/test_across_days.py (one ~500 m route; days 1 and 2 rough,
day 3 with chainage 200-320 m ground by 15 dB; each day one pass each way, through
the real pipeline with the route), aggregated by `edge.aggregate`. Prints, per day,
how the two directions' levels compare, and per section around the ground stretch
the day-2 minus day-3 level difference over the bands.

    python bench/across_days.py
"""

from __future__ import annotations

import os
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/across_days.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.across_days", *sys.argv[1:]])

from edge.depot.aggregate import AggregateConfig, aggregate_files
from tests.across_days import build_route, make_pass, rail_profiles
from tests.test_across_days import DAYS, PASSES, run_pipeline, utc_s


def main() -> int:
    t0 = time.perf_counter()
    route = build_route()
    x, rough, ground = rail_profiles()
    with tempfile.TemporaryDirectory() as tmp:
        files = []
        for d, day in enumerate(DAYS):
            rail = ground if d == 2 else rough
            for k, (direction, speed, hour) in enumerate(PASSES[day]):
                p = make_pass(route, x, rail, direction, speed, utc_s(day, hour), seed=10 * d + k)
                recs = run_pipeline(route, p, f"{day}-{direction}")
                path = Path(tmp) / f"summaries-{day}-{direction}.jsonl"
                path.write_text("".join(json.dumps(r) + "\n" for r in recs))
                files.append(path)
        t_runs = time.perf_counter() - t0
        split = aggregate_files(files, AggregateConfig(split_direction=True), progress=False)
        both = aggregate_files(files, AggregateConfig(), progress=False)
    print(f"6 passes simulated and derived in {t_runs:.1f} s")
    sec = {(r["period"], r["direction"], r["section"]): r for r in split if r["kind"] == "section"}
    print("directions (increasing - decreasing), sections where both passes have a valid 1 m band:")
    for day in DAYS:
        inc, dec = [], []
        for k in range(24):
            a, b = sec.get((day, "increasing", k)), sec.get((day, "decreasing", k))
            if a and b and a["n_valid"][0] == 1 and b["n_valid"][0] == 1:
                inc.append(np.array(a["levels_db"], float))
                dec.append(np.array(b["levels_db"], float))
        inc, dec = np.array(inc), np.array(dec)
        mean_diff = 10 * np.log10(np.mean(10 ** (inc / 10), axis=0)) - 10 * np.log10(np.mean(10 ** (dec / 10), axis=0))
        per = np.abs(inc - dec)
        print(f"  {day}: {len(inc)} sections; route mean per band: max |diff| {np.nanmax(np.abs(mean_diff)):.2f} dB; "
              f"per section and band: median |diff| {np.nanmedian(per):.2f} dB, 95th percentile "
              f"{np.nanpercentile(per, 95):.2f} dB")
    sec = {(r["period"], r["section"]): r for r in both if r["kind"] == "section"}
    print("day 2 - day 3 (both directions averaged), per section:")
    for k in range(7, 18):
        l2 = np.array(sec[(DAYS[1], k)]["levels_db"], float)
        l3 = np.array(sec[(DAYS[2], k)]["levels_db"], float)
        d = l2 - l3
        print(f"  section {k:2d} ({20 * k:3d}-{20 * k + 22:3d} m): mean {np.nanmean(d):6.2f} dB, "
              f"min {np.nanmin(d):6.2f}, max {np.nanmax(d):6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
