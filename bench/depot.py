"""Benchmark the depot: ingest rate, DuckDB and Spark local[2] over 1, 10 and 30 days of a fleet.

The fleet is synthetic (sim/fleet.py), generated here: `--vehicles` trams (100) with
`--channels` axle boxes (4) each, every day `--passes` passes over a route of
`--sections` sections. A real tram writes some 15,000 sections a day per channel;
this machine (2 cores shared with three other engineers, a 15-minute budget, Spark
local[2] at about 2 ms a record under that load) cannot hold 30 days of that, so the
route is shortened (default 10 sections x 2 passes = 20 section records a channel a
day, 1/750 of the real count; 8,000 records a fleet-day) and the figures are
extrapolated linearly in records from the slope between 10 and 30 days, which the
table shows.

1. Day 1 is written as the uploader leaves it on the depot server
   ({vehicle}/{date}/{name}.jsonl, one file per tram) and ingested by
   `edge.depot.dataset.ingest`: the ingest rate. As a baseline in the same run,
   `roughlog aggregate` (edge.depot.aggregate.aggregate_files) over those JSON files
   against the DuckDB engine over the ingested day.
2. Days 2..30 are the day-1 parts copied with their dates moved (pyarrow, no JSON):
   the same records on other days, which is all the queries' cost depends on.
3. The aggregation (per section and band + RMS per 50 m, by day) over the first 1, 10
   and 30 days: DuckDB (a fresh process per size, its peak RSS) and Spark local[2]
   (one session; its start timed apart, and a first query on one day to warm it).

    nice -n 10 python bench/depot.py [--vehicles 100] [--channels 4] [--sections 60] [--passes 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/depot.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.depot", *sys.argv[1:]])

from edge.depot.aggregate import aggregate_files
from edge.depot.dataset import ingest, part_path
from edge.depot.query import DayRange, open_engine
from sim.fleet import FleetSpec, write_upload_tree

REAL_SECTIONS_PER_CHANNEL_DAY = 15_000  # issue 19: ~300 km a day, a section every 20 m

_DUCK_CHILD = r"""
import json, resource, sys, time
from edge.depot.query import DayRange, open_engine
t = time.perf_counter()
with open_engine("duckdb", memory_limit=sys.argv[3]) as e:
    n = len(e.aggregate(sys.argv[1], days=DayRange(None, sys.argv[2])))
dt = time.perf_counter() - t
print(json.dumps({"s": dt, "out": n, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def du_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*.parquet")) / 1e6


def copy_days(ds: Path, spec: FleetSpec, days: int) -> None:
    """Days 2..`days`: every day-1 part again with the day moved (dates in the time strings too)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    day0 = spec.day(0)
    parts = sorted((ds / "summaries" / f"day={day0}").glob("vehicle=*/part-*.parquet"))
    for path in parts:
        table = pq.read_table(path)
        vehicle = path.parent.name.split("=", 1)[1]
        for d in range(1, days):
            day = spec.day(d)
            t = table
            for col in ("time_start_utc", "time_end_utc", "run_id"):
                i = t.schema.get_field_index(col)
                t = t.set_column(i, col, pc.replace_substring(t[col], day0, day))
            fake_sha = f"{d:04d}" + path.stem.split("-", 1)[1][4:]
            i = t.schema.get_field_index("source_sha256")
            t = t.set_column(i, "source_sha256", pa.array([fake_sha] * t.num_rows))
            dest = part_path(ds, day, vehicle, fake_sha)
            dest.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(t, dest, compression="zstd")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--channels", type=int, default=4)
    ap.add_argument("--sections", type=int, default=10)
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--days", default="1,10,30", help="the sizes measured, days (the largest is generated)")
    ap.add_argument("--duckdb-memory", default="2GB", help="DuckDB memory_limit (default 2GB)")
    ap.add_argument("--no-spark", action="store_true")
    ap.add_argument("--keep", default=None, help="keep the dataset in this directory")
    args = ap.parse_args()
    sizes = [int(x) for x in args.days.split(",")]
    spec = FleetSpec(vehicles=args.vehicles, days=1, sections=args.sections, passes=args.passes,
                     channels=args.channels, null_fraction=0.02)
    per_day = spec.vehicles * spec.channels * spec.sections * spec.passes
    scale = REAL_SECTIONS_PER_CHANNEL_DAY / (spec.sections * spec.passes)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="roughlog-bench-depot-"))
    up, ds = work / "upload", work / "dataset"
    print(f"fleet: {spec.vehicles} trams x {spec.channels} channels, {spec.sections} sections x {spec.passes} "
          f"passes a day = {per_day:,} records a day ({scale:.0f}x fewer than the real "
          f"{spec.vehicles * spec.channels * REAL_SECTIONS_PER_CHANNEL_DAY:,}); load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs", flush=True)
    try:
        t = time.perf_counter()
        files = write_upload_tree(up, spec)
        gen_s = time.perf_counter() - t
        json_mb = sum(f.stat().st_size for f in files) / 1e6
        t, c = time.perf_counter(), time.process_time()
        r = ingest(up, ds)
        ingest_s, ingest_cpu_s = time.perf_counter() - t, time.process_time() - c
        print(f"day 1 as uploaded: {len(files)} files, {json_mb:.1f} MB JSON (written in {gen_s:.1f} s)")
        print(f"ingest: {ingest_s:.2f} s, {r.records / ingest_s:,.0f} records/s, {json_mb / ingest_s:.1f} MB/s "
              f"of JSON, {r.parts_written} parts, {du_mb(ds):.1f} MB Parquet "
              f"({du_mb(ds) * 1e6 / r.records:.0f} bytes/record); CPU {ingest_cpu_s:.2f} s = "
              f"{r.records / ingest_cpu_s:,.0f} records per CPU second (load-independent)", flush=True)
        t = time.perf_counter()
        base = aggregate_files(files, progress=False)
        base_s = time.perf_counter() - t
        with open_engine("duckdb") as e:
            t = time.perf_counter()
            dset = e.aggregate(ds)
            dset_s = time.perf_counter() - t
        assert len(dset) == len(base)
        print(f"baseline roughlog aggregate over the JSON files, day 1: {base_s:.2f} s; DuckDB over the dataset: "
              f"{dset_s:.2f} s ({dset_s / base_s:.2f} x the baseline)", flush=True)
        t = time.perf_counter()
        copy_days(ds, spec, max(sizes))
        print(f"days 2..{max(sizes)} copied from day 1 in {time.perf_counter() - t:.1f} s; dataset "
              f"{du_mb(ds):.0f} MB", flush=True)

        rows = []
        for n in sizes:
            # the child imports what this process does: -c puts the current directory first,
            # and PYTHONPATH passes on
            out = subprocess.run([sys.executable, "-c", _DUCK_CHILD, str(ds), spec.day(n - 1), args.duckdb_memory],
                                 capture_output=True, text=True, check=True)
            rows.append({"days": n, "records": n * per_day, **{f"duck_{k}": v for k, v in
                                                               json.loads(out.stdout.splitlines()[-1]).items()}})
            print(f"  duckdb {n:2d} days: {rows[-1]['duck_s']:.2f} s, peak RSS {rows[-1]['duck_rss_mb']:.0f} MB",
                  flush=True)
        if not args.no_spark:
            t = time.perf_counter()
            spark = open_engine("spark", master="local[2]", conf={"spark.driver.memory": "1g"})
            start_s = time.perf_counter() - t
            t = time.perf_counter()
            spark.aggregate(ds, days=DayRange(None, spec.day(0)))
            warm_s = time.perf_counter() - t
            print(f"spark local[2]: session start {start_s:.1f} s, first query (1 day, cold) {warm_s:.1f} s",
                  flush=True)
            for row in rows:
                t = time.perf_counter()
                spark.aggregate(ds, days=DayRange(None, spec.day(row["days"] - 1)))
                row["spark_s"] = time.perf_counter() - t
                print(f"  spark  {row['days']:2d} days: {row['spark_s']:.2f} s", flush=True)
            spark.close()

        print(f"\nload average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
        print("| days | records | Parquet MB | DuckDB s | DuckDB records/s | DuckDB peak RSS MB | Spark local[2] s "
              "| Spark/DuckDB |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|")
        mb_per_record = du_mb(ds) / (max(sizes) * per_day)
        for row in rows:
            sp = row.get("spark_s")
            print(f"| {row['days']} | {row['records']:,} | {row['records'] * mb_per_record:.0f} | "
                  f"{row['duck_s']:.2f} | {row['records'] / row['duck_s']:,.0f} | {row['duck_rss_mb']:.0f} | "
                  + (f"{sp:.2f} | {sp / row['duck_s']:.1f} |" if sp else "- | - |"))
        a, b = rows[-2], rows[-1]
        duck_slope = (b["duck_s"] - a["duck_s"]) / (b["records"] - a["records"])  # s per record
        rss_slope = (b["duck_rss_mb"] - a["duck_rss_mb"]) / (b["records"] - a["records"])
        real_day = spec.vehicles * spec.channels * REAL_SECTIONS_PER_CHANNEL_DAY
        print(f"\nmarginal cost between {a['days']} and {b['days']} days: DuckDB {duck_slope * 1e6:.2f} s per "
              f"million records, peak RSS {rss_slope * 1e6:+.1f} MB per million records; Parquet "
              f"{mb_per_record * 1e6:.0f} MB per million records")
        if "spark_s" in b:
            spark_slope = (b["spark_s"] - a["spark_s"]) / (b["records"] - a["records"])
            print(f"  Spark local[2] {spark_slope * 1e6:.2f} s per million records")
        ingest_rate = r.records / ingest_s
        print(f"the real fleet ({real_day:,} records a day): ingest of a day {real_day / ingest_rate / 60:.0f} min "
              f"at the measured wall rate, {real_day * ingest_cpu_s / r.records / 60:.0f} CPU min (one process); a day's aggregation by DuckDB {real_day * duck_slope:.0f} s, "
              f"30 days {30 * real_day * duck_slope / 60:.0f} min, a year {365 * real_day * duck_slope / 3600:.1f} h; "
              f"a year of Parquet {365 * real_day * mb_per_record / 1e6:.2f} TB")
        ram_mb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e6
        if rss_slope > 0:
            fit = b["records"] + (0.8 * ram_mb - b["duck_rss_mb"]) / rss_slope
            print(f"one machine: DuckDB's peak RSS reaches 80 % of this machine's {ram_mb / 1e3:.0f} GB at about "
                  f"{fit / 1e6:.0f} million records = {fit / real_day:.1f} days of the real fleet; beyond that it "
                  f"must spill to disk (--memory-limit) and a year ({365 * real_day / 1e9:.1f} billion records) "
                  f"is {365 * real_day / fit:.0f} x that")
        if "spark_s" in b and duck_slope > 0:
            ratio = spark_slope / duck_slope
            print(f"Spark local[2] costs {ratio:.1f} x DuckDB per record on the same 2 cores: a cluster pays only "
                  f"beyond one machine's memory or time, and then needs about {ratio:.0f} such 2-core executors "
                  f"to match one DuckDB process per 2 cores; a year's re-aggregation in 1 h needs "
                  f"{365 * real_day * spark_slope / 3600:.0f} local[2]-sized executors")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
