"""The daemon's start path imports nothing heavy before it needs it (issue 21; docs/performance.md, start-up).

Checked through `sys.modules` in a fresh interpreter, not by a wall-clock threshold: what
the start path imports is the same on a loaded machine as on a quiet one. Up to the
constructed `Daemon` (configuration with a derivation table, the daemon, the drivers)
nothing of scipy.signal (about 1 s), scipy.stats, scipy.fft, matplotlib, duckdb or pandas
is imported: they wait until a filter is designed (`Daemon.start()` builds the pipeline)
or a plot drawn.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("scipy.signal", "scipy.stats", "scipy.fft", "matplotlib", "duckdb", "pandas")

# the start path of `roughlog run --config FILE`: the CLI, the command module, the
# configuration (a derivation table and a route included), the daemon and its drivers,
# and the Daemon object as constructed before start()
START_PATH = """
import json, sys
import edge.cli, edge.commands.run
from edge.service.config import config_from_mapping
from edge.service.daemon import Daemon
import drivers.can_adc, drivers.can_source, drivers.nmea, drivers.serial_adc
cfg = config_from_mapping({
    "vehicle": {"id": "tram-test"},
    "sources": {"adc": {"kind": "can", "sample_rate_hz": 10000.0,
                        "can": {"interface": "virtual", "channel": "imports-test", "fd": True}},
                "gps": {"enabled": False}},
    "derivation": {"segment_length_m": 4.0, "mode": "inverse"},
    "storage": {"data_dir": sys.argv[1]},
})
Daemon(cfg)
print(json.dumps(sorted(sys.modules)))
# then what Daemon.start() does first: the check below must see scipy.signal now
from edge.core.derivation import SectionDeriver
SectionDeriver(10000.0, cfg.derivation, 4)
print(json.dumps(sorted(sys.modules)))
"""


def _modules_after(code: str, *args: str) -> tuple[set[str], set[str]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code, *args], check=False, capture_output=True, text=True, env=env,
                       timeout=600, cwd=ROOT)  # generous: a loaded machine is slow, not wrong
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    return set(json.loads(lines[-2])), set(json.loads(lines[-1]))


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY))


def test_daemon_start_path_imports_nothing_heavy(tmp_path):
    at_start, after_deriver = _modules_after(START_PATH, str(tmp_path / "data"))
    assert "edge.service.daemon" in at_start and "edge.core.derivation" in at_start  # the path was really walked
    assert _heavy(at_start) == []
    # the same check sees scipy.signal once a deriver is built (what Daemon.start() does):
    # the lazy imports defer it, they do not lose it
    assert "scipy.signal" in after_deriver and "scipy.fft" in after_deriver
