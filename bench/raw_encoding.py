"""Raw file size and write/read cost: protobuf accel blocks against the binary ones (issue 17).

The same samples are written both ways in the same run, interleaved: 4 channels x 10 kHz
for --seconds of simulated axle-box acceleration (sim.freqdomain, ISO 3095 roughness at
10 m/s, one seed per channel, the ADC of the service day: 16 bits over +-500 m/s^2, so the
counts are what a real ADC sends), in 100 ms blocks as the daemon writes them, zstd and
no compression. Printed per encoding: the file's size, the write and the read CPU per
second of data (median of --repeat, in process time), and protobuf / binary ratios.
Run: python bench/raw_encoding.py [--seconds 30] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/raw_encoding.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.raw_encoding", *sys.argv[1:]])

import numpy as np

from edge.formats import rawlog
from sim.freqdomain import constant_speed_record, random_profile

FS = 10000.0
BLOCK = 1000
SCALE = 500.0 / 32768  # m/s^2 per count


def counts(seconds: float) -> np.ndarray:
    chans = []
    for seed in range(4):
        x, r = random_profile(10.0 * seconds + 20.0, 0.001, seed=seed)
        rec = constant_speed_record(x, r, 10.0, FS, pad_m=0.0)
        a = rec.accel_mps2[: int(seconds * FS)] + 0.2
        chans.append(np.clip(np.round(a / SCALE), -32768, 32767).astype(np.int16))
    n = min(c.size for c in chans)
    return np.stack([c[:n] for c in chans], axis=1)


def write(path: str, data: np.ndarray, encoding: str, compression: str) -> float:
    meta = rawlog.RunMetadata(sample_rate_hz=FS, scale_mps2_per_count=(SCALE,) * 4, accel_encoding=encoding)
    t0 = time.process_time()
    with rawlog.RawWriter(path, meta, compression=compression, flush_interval_s=None,
                          start_time_ns=1_700_000_000_000_000_000) as w:
        for k in range(0, data.shape[0], BLOCK):
            ns = 1_700_000_000_000_000_000 + int(k / FS * 1e9)
            w.write_accel(k, data[k:k + BLOCK], ns, ns)
    return time.process_time() - t0


def read(path: str) -> float:
    t0 = time.process_time()
    n = sum(item.n_samples for item in rawlog.RawReader(path) if isinstance(item, rawlog.AccelBlock))
    assert n > 0
    return time.process_time() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    data = counts(args.seconds)
    secs = data.shape[0] / FS
    print(f"raw accel encodings: {data.shape[1]} ch x {FS:g} Hz, {secs:g} s in {BLOCK}-sample blocks; "
          f"load {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        for comp in ("zstd", "none"):
            res: dict[str, dict[str, list[float]]] = {}
            sizes: dict[str, int] = {}
            for _ in range(args.repeat):
                for enc in ("binary", "protobuf"):  # interleaved: the machine's drift hits both
                    path = os.path.join(tmp, f"{enc}-{comp}.mcap")
                    if os.path.exists(path):
                        os.unlink(path)
                    w = write(path, data, enc, comp)
                    r = read(path)
                    sizes[enc] = os.path.getsize(path)
                    res.setdefault(enc, {"w": [], "r": []})
                    res[enc]["w"].append(w)
                    res[enc]["r"].append(r)
            for enc in ("binary", "protobuf"):
                w, r = statistics.median(res[enc]["w"]), statistics.median(res[enc]["r"])
                print(f"{comp:5s} {enc:9s}: {sizes[enc] / secs / 1e3:8.1f} kB per s of data "
                      f"({sizes[enc]} bytes); write {w / secs * 1e3:6.2f} ms CPU per s "
                      f"({w / secs * 100:.2f} % of a core), read {r / secs * 1e3:6.2f} ms CPU per s "
                      f"(median of {args.repeat})")
            wb, wp = statistics.median(res["binary"]["w"]), statistics.median(res["protobuf"]["w"])
            rb, rp = statistics.median(res["binary"]["r"]), statistics.median(res["protobuf"]["r"])
            print(f"{comp:5s} protobuf / binary: size {sizes['protobuf'] / sizes['binary']:.3f}, "
                  f"write CPU {wp / wb:.2f}, read CPU {rp / rb:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
