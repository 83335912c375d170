"""A short coverage-guided fuzzing run (atheris) of each wire decoder: bench/fuzz.py's targets,
whose properties are never raise, account for every frame once, and no poisoning of a clean
stream afterwards. The long run is `python bench/fuzz.py --seconds 300`."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("roughlog_bench_fuzz", ROOT / "bench" / "fuzz.py")
assert spec is not None and spec.loader is not None
fuzz = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = fuzz
spec.loader.exec_module(fuzz)


def test_fuzz_targets_short_run_finds_nothing(tmp_path):
    # the four targets in one process ("mixed": the first byte picks), one start-up to pay
    target = "mixed"
    s = fuzz.run_target(target, 8.0, tmp_path)
    tail = "\n".join(s["log"].splitlines()[-25:])
    assert s["returncode"] == 0 and not s["crashes"], f"{target}: {s['crashes']}\n{tail}"
    assert s.get("runs", 0) >= 100, f"{target}: the fuzzer barely ran\n{tail}"
    assert s.get("cov", 0) > 0, f"{target}: no coverage reported (drivers not instrumented?)\n{tail}"
