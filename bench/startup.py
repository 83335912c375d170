"""Start-up benchmark: exec of `roughlog run` to the daemon's READY=1, over a real sd_notify socket.

The daemon runs as systemd starts it (`python -m edge.cli run --config FILE`, NOTIFY_SOCKET
set to an AF_UNIX datagram socket of ours), its ADC on python-can's `virtual` interface
(opens at once, no traffic needed), GPS disabled, data in a temporary directory. Measured:
wall time from exec to the READY=1 datagram, `--repeat` times, interleaved with two
baselines in the same run: the bare interpreter (`python -c pass`) and the interpreter
importing numpy and python-can (what any daemon of ours must import). Printed: median and
spread (min-max) of each, the load average, and the slowest imports of the start path
(`python -X importtime`, cumulative, one run).

Run: python bench/startup.py [--repeat 7]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOAL_S = 0.5  # issue 21: ready to receive within 0.5 s of exec

CONFIG = """\
[vehicle]
id = "tram-bench"
[sources.adc]
kind = "can"
sample_rate_hz = 10000.0
adc_id = 0
[sources.adc.can]
interface = "virtual"
channel = "startup-bench-{pid}"
fd = true
[sources.gps]
enabled = false
[storage]
data_dir = "{dir}/data"
[status]
socket = "{dir}/status.sock"
"""

START_PATH = ("edge.cli", "edge.commands.run", "edge.config", "edge.daemon", "drivers.can_adc",
              "drivers.can_source", "drivers.nmea", "can")


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def time_to_ready(workdir: Path, timeout_s: float = 60.0) -> float:
    """Seconds from exec of the daemon to its READY=1 (the daemon is then stopped with SIGTERM)."""
    sock_path = workdir / "notify"
    if sock_path.exists():
        sock_path.unlink()
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(str(sock_path))
        s.settimeout(timeout_s)
        env = _env()
        env["NOTIFY_SOCKET"] = str(sock_path)
        with open(workdir / "daemon.log", "ab") as log:
            t0 = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--config", str(workdir / "cfg.toml")],
                                    env=env, stdout=log, stderr=log, cwd=workdir)
            try:
                while True:
                    if s.recv(4096).startswith(b"READY=1"):
                        return time.perf_counter() - t0
            finally:
                proc.terminate()
                proc.wait(30)


def time_exec(code: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, env=_env())
    return time.perf_counter() - t0


def _fmt(xs: list[float]) -> str:
    return f"median {statistics.median(xs):.3f} s (min {min(xs):.3f}, max {max(xs):.3f}, n={len(xs)})"


def slowest_imports(n: int = 8) -> list[tuple[int, str]]:
    r = subprocess.run([sys.executable, "-X", "importtime", "-c", "import " + ", ".join(START_PATH)],
                       capture_output=True, text=True, env=_env(), check=True)
    rows = []
    for line in r.stderr.splitlines():
        parts = line.split("|")
        if len(parts) == 3 and parts[1].strip().isdigit():
            rows.append((int(parts[1]), parts[2].rstrip()))
    top = [(us, name) for us, name in rows if not name.startswith("   ")]  # top-level imports only
    return sorted(top, reverse=True)[:n]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="roughlog-startup-") as d:
        work = Path(d)
        (work / "cfg.toml").write_text(CONFIG.format(dir=d, pid=os.getpid()))
        warm = time_to_ready(work)  # first exec: cold page cache for .pyc files
        ready, bare, libs = [], [], []
        for _ in range(args.repeat):
            bare.append(time_exec("pass"))
            libs.append(time_exec("import numpy, can"))
            ready.append(time_to_ready(work))
        load = os.getloadavg()
        print(f"startup: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, first (warm-up) exec to READY "
              f"{warm:.3f} s, excluded")
        print(f"startup: exec to READY=1 (roughlog run, CAN virtual, GPS off): {_fmt(ready)}; goal <= {GOAL_S} s: "
              f"{'meets' if statistics.median(ready) <= GOAL_S else 'MISSES'}")
        print(f"startup: baseline bare interpreter (python -c pass): {_fmt(bare)}")
        print(f"startup: baseline interpreter + import numpy, can: {_fmt(libs)}")
        print(f"startup: ours beyond numpy + python-can: {statistics.median(ready) - statistics.median(libs):.3f} s "
              f"(difference of medians)")
        print("startup: slowest top-level imports of the start path (python -X importtime, cumulative, one run):")
        for us, name in slowest_imports():
            print(f"startup:   {us / 1000:8.1f} ms  {name.strip()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
