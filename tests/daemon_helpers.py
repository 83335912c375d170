"""Helpers for the daemon's tests: a short scenario, a running `roughlog run --simulate` process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# 300 m at a constant 15 m/s (20 s of run): 14 sections, quick to simulate.
SHORT_SCENARIO = """
[run]
name = "short"
seed = 3

[roughness]
length_m = 300.0

[[roughness.corrugations]]
wavelength_m = 0.1
amplitude_m = 50e-6

[speed]
profile = "constant"
speed_mps = 15.0

[simulation]
end_m = 300.0

[acquisition]
sample_rate_hz = 10000.0

[gps]
rate_hz = 10.0
"""


def short_scenario(directory: Path) -> Path:
    p = directory / "short.toml"
    p.write_text(SHORT_SCENARIO)
    return p


def env_with_cache(cache: Path, **extra: str) -> dict:
    env = dict(os.environ)
    env["ROUGHLOG_SIM_CACHE"] = str(cache)
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    env.pop("WATCHDOG_PID", None)
    env.update(extra)
    return env


def roughlog(*args: str, env: dict | None = None, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "edge.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env, **kw)


def start_roughlog(*args: str, env: dict | None = None, log: Path | None = None) -> subprocess.Popen:
    out = open(log, "w") if log is not None else subprocess.PIPE
    return subprocess.Popen([sys.executable, "-m", "edge.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                            text=True, cwd=ROOT, env=env)


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.1):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        v = predicate()
        if v:
            return v
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
    return proc.returncode
