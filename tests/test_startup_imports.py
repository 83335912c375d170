"""The daemon's start path imports nothing heavy before it needs it (issue 21; docs/performance.md, start-up).

Checked through `sys.modules` in a fresh interpreter, not by a wall-clock threshold: what
the start path imports is the same on a loaded machine as on a quiet one. Up to the
constructed `Daemon` (configuration with a derivation table, the daemon, the drivers)
nothing of scipy.signal (about 1.3 s), scipy.stats, scipy.fft (0.6 s), matplotlib, duckdb or
pandas is imported; and the daemon's derivation itself (the pipeline `Daemon.start()` builds,
with a route too, fed samples and fixes until it has derived sections) imports none of them
either: edge.core.dsp does what it needed of scipy.signal and scipy.fft (issue 21).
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
# then the derivation the daemon runs: both derivers built and fed until they give sections
import numpy as np
from edge.core.derivation import SectionDeriver
from edge.core.route_sections import RouteSectionDeriver
fs = 2000.0
rng = np.random.default_rng(0)
a = rng.standard_normal((int(30 * fs), 2))
x = np.arange(a.shape[0]) * (10.0 / fs)
sections = []
for make in (SectionDeriver, RouteSectionDeriver):
    d = make(fs, cfg.derivation, 2)
    for i in range(0, a.shape[0], 1000):
        sections += d.feed(a[i:i + 1000], x[i:i + 1000])
    sections += d.flush()
assert len(sections) > 4, len(sections)
if "scipy.signal" in sys.modules or "scipy.fft" in sys.modules:  # say who imported it
    raise SystemExit("heavy import")
print(json.dumps(sorted(sys.modules)))
"""


def _modules_after(code: str, *args: str) -> tuple[set[str], set[str]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code, *args], check=False, capture_output=True, text=True, env=env,
                       timeout=600, cwd=ROOT)  # generous: a loaded machine is slow, not wrong
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    return set(json.loads(lines[-2])), set(json.loads(lines[-1]))


# scipy's compiled second-order-section kernel, loaded from its file alone (edge.core.dsp):
# a 1 ms extension module, not the package around it
KERNEL = "scipy.signal._sosfilt"


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if m != KERNEL and any(m == h or m.startswith(h + ".") for h in HEAVY))


def test_daemon_start_path_imports_nothing_heavy(tmp_path):
    at_start, after_deriver = _modules_after(START_PATH, str(tmp_path / "data"))
    assert "edge.service.daemon" in at_start and "edge.core.derivation" in at_start  # the path was really walked
    assert _heavy(at_start) == []
    # the derivation walked (its modules are there), and still nothing heavy
    assert {"edge.core.inverse", "edge.core.spectra", "edge.core.route_sections", "edge.core.dsp"} <= after_deriver
    assert _heavy(after_deriver) == []
