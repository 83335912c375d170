"""The depot's ingest unit and timer: `systemd-analyze verify` silent, exposure <= 2.5, and
the unit's command line is one `roughlog` parses (docs/depot.md)."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

from edge.cli import build_parser
from tests.conftest import require_tool

ROOT = Path(__file__).resolve().parents[1]
SERVICE = ROOT / "systemd" / "roughlog-depot-ingest.service"
TIMER = ROOT / "systemd" / "roughlog-depot-ingest.timer"
INSTALLED_EXEC = "/opt/roughlog/bin/roughlog"


def _units(tmp_path: Path) -> tuple[Path, Path]:
    """The units as installed; where /opt/roughlog does not exist, ExecStart points at this
    machine's roughlog instead (the only line changed)."""
    text = SERVICE.read_text()
    if not Path(INSTALLED_EXEC).exists():
        here = shutil.which("roughlog")
        assert here, "roughlog is not installed (pip install -e .)"
        text = text.replace(INSTALLED_EXEC, here)
    (tmp_path / SERVICE.name).write_text(text)
    shutil.copyfile(TIMER, tmp_path / TIMER.name)
    return tmp_path / SERVICE.name, tmp_path / TIMER.name


def test_units_verify_silently_and_are_confined(tmp_path):
    analyze = require_tool("systemd-analyze")
    service, timer = _units(tmp_path)
    r = subprocess.run([analyze, "verify", str(service), str(timer)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr.strip() == "" and r.stdout.strip() == "", r.stderr + r.stdout
    r = subprocess.run([analyze, "security", "--offline=true", str(service)], capture_output=True, text=True,
                       timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout)
    assert m and float(m.group(1)) <= 2.5, r.stdout[-2000:]


def test_exec_start_is_the_ingest_command():
    line = next(x for x in SERVICE.read_text().splitlines() if x.startswith("ExecStart="))
    argv = shlex.split(line.removeprefix("ExecStart="))
    assert argv[0] == INSTALLED_EXEC
    args = build_parser(only="depot").parse_args(argv[1:])
    assert (args.depot_command, args.upload_root, args.dataset) == ("ingest", "/srv/roughlog", "/srv/roughlog-dataset")
    text = SERVICE.read_text()
    assert "ReadOnlyPaths=/srv/roughlog\n" in text and "ReadWritePaths=/srv/roughlog-dataset\n" in text
    assert "Persistent=true" in TIMER.read_text()
