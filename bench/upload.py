"""Benchmark of the depot uploader against `curl -T`, to the same local nginx.

    python bench/upload.py [--size-mb 100] [--repeat 5]

Prints
- the PUT throughput of the uploader and of `curl -T` for a SIZE MB file (best of
  ``--repeat`` each, alternating), and their ratio (goal >= 0.8). curl's time is its
  own ``%{time_total}`` (connect + transfer, no process start); the uploader's is the
  PUT of `Uploader.upload_entry` (connect + transfer + response). The uploader then
  reads the file back to verify its SHA-256 (nginx's dav module does not hash); the
  full cycle (PUT + read-back) is printed too, as its own ratio against curl's PUT.
  The machine is shared, so wall times move with its load (printed): the order
  alternates, the best of each is kept, all samples are printed, and the CPU
  seconds per PUT (curl's process, the uploader's thread) are given as a figure
  that load does not inflate.
- the uploader's peak RSS (ru_maxrss of a fresh process that queues, hashes, PUTs and
  verifies one file) for 10 MB and for SIZE MB (goal: independent of size).

nginx runs on 127.0.0.1 in a temporary directory and is stopped at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/upload.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.upload", *sys.argv[1:]])

from tests.upload_helpers import Nginx  # the nginx helper the upload tests use

_CHILD = r"""
import json, os, resource, sys, time
from edge.upload import Outbox, UploadConfig, Uploader
path, state, url = sys.argv[1:4]
with Outbox(state) as ob:
    t0 = time.monotonic()
    e = ob.add(path, "raw", "2026-12-11")
    hash_s = time.monotonic() - t0
    up = Uploader(UploadConfig(base_url=url), ob, "bench")
    os.sync()  # start from no dirty pages, as curl does
    up.upload_entry(e)
    ob.mark_uploaded(e, "keep")
print(json.dumps({"hash_s": hash_s, **up.last_transfer,
                  "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def _make_file(path: Path, size_mb: int) -> None:
    with open(path, "wb") as f:
        for _ in range(size_mb):
            f.write(os.urandom(1 << 20))


def _uploader(path: Path, work: Path, url: str, run: int) -> dict:
    state = work / f"state-{run}"
    shutil.rmtree(state, ignore_errors=True)
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path), str(state), url], capture_output=True,
                         text=True, check=True, cwd=REPO)
    return json.loads(out.stdout)


def _curl(path: Path, url: str) -> tuple[float, float]:
    """(curl's own time_total, CPU seconds of the curl process)."""
    os.sync()  # the previous 100 MB written by nginx must not throttle this one's writes
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(["curl", "-sS", "-o", "/dev/null", "-w", "%{http_code} %{time_total}", "-T", str(path),
                          url], capture_output=True, text=True, check=True)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    code, t = out.stdout.split()
    if code not in ("200", "201", "204"):
        raise RuntimeError(f"curl PUT answered {code}")
    return float(t), (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size-mb", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    for tool in ("nginx", "curl"):
        if shutil.which(tool) is None:
            print(f"bench/upload.py: {tool} is not installed", file=sys.stderr)
            return 2
    with tempfile.TemporaryDirectory(prefix="rl-bench-upload-") as tmp:
        work = Path(tmp)
        big, small = work / "big.mcap", work / "small.mcap"
        _make_file(big, args.size_mb)
        _make_file(small, 10)  # MiB
        size = big.stat().st_size
        with Nginx(work / "nginx") as ng:
            curl_s, curl_cpu, put_s, put_cpu, cycle_s, hash_s = [], [], [], [], [], []
            for i in range(args.repeat):
                # Alternate who goes first: the machine's load changes from second to second.
                if i % 2:
                    r = _uploader(big, work, ng.url, i)
                c = _curl(big, f"{ng.url}/curl/big.mcap")
                if not i % 2:
                    r = _uploader(big, work, ng.url, i)
                curl_s.append(c[0])
                curl_cpu.append(c[1])
                put_s.append(r["put_s"])
                put_cpu.append(r["put_cpu_s"])
                cycle_s.append(r["put_s"] + r["verify_s"])
                hash_s.append(r["hash_s"])
                rss_big = r["maxrss_kb"]
            rss_small = _uploader(small, work, ng.url, 99)["maxrss_kb"]
        mb = size / 1e6
        c, p, y, h = min(curl_s), min(put_s), min(cycle_s), min(hash_s)
        load = " ".join(f"{x:.1f}" for x in os.getloadavg())
        print(f"file {args.size_mb} MiB ({mb:.1f} MB) to nginx on 127.0.0.1, best of {args.repeat}; "
              f"load average {load} on {os.cpu_count()} CPUs")
        print(f"curl -T PUT:              {mb / c:8.1f} MB/s ({c:.3f} s)")
        print(f"uploader PUT:             {mb / p:8.1f} MB/s ({p:.3f} s)")
        print(f"throughput ratio uploader/curl (PUT): {c / p:.2f} (goal >= 0.8)")
        print(f"uploader PUT + SHA-256 read-back: {mb / y:8.1f} MB/s ({y:.3f} s), ratio to curl PUT {c / y:.2f}")
        print(f"CPU per PUT (load-independent): curl {min(curl_cpu):.3f} s, uploader {min(put_cpu):.3f} s, "
              f"ratio curl/uploader {min(curl_cpu) / min(put_cpu):.2f}")
        print("samples (s): curl " + " ".join(f"{x:.3f}" for x in curl_s) + " | uploader PUT "
              + " ".join(f"{x:.3f}" for x in put_s))
        print(f"uploader hashing at queue time (not in the depot window): {mb / h:.1f} MB/s ({h:.3f} s)")
        print(f"uploader peak RSS: 10 MiB file {rss_small / 1024:.1f} MiB, {args.size_mb} MiB file "
              f"{rss_big / 1024:.1f} MiB "
              f"(difference {(rss_big - rss_small) / 1024:+.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
