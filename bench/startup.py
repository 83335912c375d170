"""Start-up benchmark: exec of `roughlog run` to the daemon's READY=1, over a real sd_notify socket.

The daemon runs as systemd starts it (`python -m edge.cli run --config FILE`, NOTIFY_SOCKET
set to an AF_UNIX datagram socket of ours), its ADC on python-can's `virtual` interface
(opens at once, no traffic needed), GPS disabled, data in a temporary directory. Measured:
wall time from exec to the READY=1 datagram, `--repeat` times, interleaved with two
baselines in the same run: the bare interpreter (`python -c pass`) and the interpreter
importing numpy and python-can (what any daemon of ours must import). Printed: median and
spread (min-max) of each, the per-round ratio to the numpy + python-can baseline, the load
average, and the slowest imports of the start path (`python -X importtime`, cumulative, one run).

Bytecode: an installed roughlog has its modules compiled at install (pip writes the .pyc
files), as numpy and python-can have theirs. This machine's shell sets
PYTHONDONTWRITEBYTECODE=1 and runs the tree from source, which would make every start
compile ours again; so every child here runs with a bytecode cache of its own
(PYTHONPYCACHEPREFIX in the bench's temporary directory, filled by the warm-up exec), and
`--source-too` adds the same figure without it (compiled at every start) for comparison.

Run: python bench/startup.py [--repeat 7]
"""

from __future__ import annotations

import argparse
import os
import resource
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

START_PATH = ("edge.cli", "edge.commands.run", "edge.service.config", "edge.service.daemon", "drivers.can_adc",
              "drivers.can_source", "drivers.nmea", "can")


_PYCACHE: list[str] = []  # the bench's bytecode cache directory, once made
_PROC_CPU: list[float] = []  # CPU of the whole daemon process (all its threads) at each READY


def _env(bytecode: bool = True) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if bytecode and _PYCACHE:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = _PYCACHE[0]
    elif not bytecode:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        env.pop("PYTHONPYCACHEPREFIX", None)
    return env


def _cpu_s(pid: int, tid: int | None = None) -> float:
    """utime + stime of a process (or one of its threads) from /proc, s (clock-tick resolution)."""
    path = f"/proc/{pid}/task/{tid}/stat" if tid is not None else f"/proc/{pid}/stat"
    with open(path) as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def time_to_ready(workdir: Path, timeout_s: float = 60.0, bytecode: bool = True) -> tuple[float, float]:
    """(wall s from exec of the daemon to its READY=1, CPU s of its main thread by then).

    The main thread's CPU time is the start path's own work (the derivation's filter design
    included), which a loaded machine inflates less than the wall time. The daemon is then
    stopped with SIGTERM."""
    sock_path = workdir / "notify"
    if sock_path.exists():
        sock_path.unlink()
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.bind(str(sock_path))
        s.settimeout(timeout_s)
        env = _env(bytecode)
        env["NOTIFY_SOCKET"] = str(sock_path)
        with open(workdir / "daemon.log", "ab") as log:
            t0 = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--config", str(workdir / "cfg.toml")],
                                    env=env, stdout=log, stderr=log, cwd=workdir)
            try:
                while True:
                    if s.recv(4096).startswith(b"READY=1"):
                        wall = time.perf_counter() - t0
                        _PROC_CPU.append(_cpu_s(proc.pid))
                        return wall, _cpu_s(proc.pid, proc.pid)
            finally:
                # SIGTERM right after READY (a loaded machine may take its time to stop)
                proc.terminate()
                proc.wait(300)


def time_exec(code: str) -> tuple[float, float]:
    """(wall s, CPU s) of `python -c code` (the CPU from the children's rusage)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True, env=_env())
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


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
    ap.add_argument("--source-too", action="store_true",
                    help="also measure exec to READY with no bytecode cache (every module compiled at start)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="roughlog-startup-") as d:
        work = Path(d)
        _PYCACHE.append(str(work / "pycache"))
        (work / "cfg.toml").write_text(CONFIG.format(dir=d, pid=os.getpid()))
        load0 = os.getloadavg()
        warm = time_to_ready(work)[0]  # first exec: compiles into the bytecode cache, cold page cache
        ready, cpu, bare, libs, libs_cpu, src, ratio, proc_cpu = [], [], [], [], [], [], [], []
        for _ in range(args.repeat):
            bare.append(time_exec("pass")[0])
            w, c = time_exec("import numpy, can")
            libs.append(w)
            libs_cpu.append(c)
            w, c = time_to_ready(work)
            ready.append(w)
            cpu.append(c)
            proc_cpu.append(_PROC_CPU[-1])
            ratio.append(w / libs[-1])
            if args.source_too:
                src.append(time_to_ready(work, bytecode=False)[0])
        load = os.getloadavg()
        print(f"startup: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (at the start {load0[0]:.2f}), "
              f"first (warm-up, compiling) exec to READY {warm:.3f} s, excluded")
        print(f"startup: exec to READY=1 (roughlog run, CAN virtual, GPS off, bytecode compiled as installed): "
              f"{_fmt(ready)}; goal <= {GOAL_S} s: {'meets' if statistics.median(ready) <= GOAL_S else 'MISSES'}")
        print(f"startup: ratio exec to READY / baseline numpy + python-can, per round: median "
              f"{statistics.median(ratio):.2f} (min {min(ratio):.2f}, max {max(ratio):.2f})")
        if src:
            print(f"startup: exec to READY=1 without a bytecode cache (PYTHONDONTWRITEBYTECODE=1: ours compiled "
                  f"at every start): {_fmt(src)}")
        print(f"startup: CPU of the daemon's main thread at READY=1 (its own start path, load-independent): "
              f"{_fmt(cpu)}")
        print(f"startup: CPU of the whole daemon process at READY=1 (all threads; the pipeline thread builds the "
              f"derivation meanwhile): {_fmt(proc_cpu)}")
        print(f"startup: baseline bare interpreter (python -c pass): {_fmt(bare)}")
        print(f"startup: baseline interpreter + import numpy, can: {_fmt(libs)}; its CPU {_fmt(libs_cpu)}")
        print(f"startup: ours beyond numpy + python-can: {statistics.median(ready) - statistics.median(libs):.3f} s "
              f"(difference of medians)")
        print("startup: slowest top-level imports of the start path (python -X importtime, cumulative, one run):")
        for us, name in slowest_imports():
            print(f"startup:   {us / 1000:8.1f} ms  {name.strip()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
