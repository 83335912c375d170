"""The systemd unit: `systemd-analyze verify` without a word on stderr, exposure <= 2.5."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

from tests.conftest import require_tool

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "roughlog.service"
INSTALLED_EXEC = "/opt/roughlog/bin/roughlog"


def _unit_for_this_machine(tmp_path: Path) -> Path:
    """The unit as install.sh installs it; where /opt/roughlog does not exist (a development
    machine), ExecStart points at this machine's roughlog instead, the only line changed."""
    text = UNIT.read_text()
    assert f"ExecStart={INSTALLED_EXEC} run --config /etc/roughlog/roughlog.toml" in text
    if not Path(INSTALLED_EXEC).exists():
        here = shutil.which("roughlog")
        assert here, "roughlog is not installed (pip install -e .)"
        text = text.replace(INSTALLED_EXEC, here)
    out = tmp_path / "roughlog.service"
    out.write_text(text)
    return out


def test_verify_prints_no_warning(tmp_path):
    analyze = require_tool("systemd-analyze")
    unit = _unit_for_this_machine(tmp_path)
    r = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 even for unknown keys or bad values: the verdict is its stderr
    assert r.returncode == 0 and r.stderr.strip() == "" and r.stdout.strip() == "", r.stderr + r.stdout


def test_security_exposure_at_most_2_5(tmp_path):
    analyze = require_tool("systemd-analyze")
    unit = _unit_for_this_machine(tmp_path)
    r = subprocess.run([analyze, "security", "--offline=true", str(unit)], capture_output=True, text=True,
                       timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout)
    assert m, r.stdout[-2000:] + r.stderr
    print(f"exposure {m.group(1)}")
    assert float(m.group(1)) <= 2.5


def test_unit_has_what_the_daemon_relies_on():
    text = UNIT.read_text()
    for line in ("Type=notify", "NotifyAccess=main", "Restart=on-failure", "StateDirectory=roughlog",
                 "RuntimeDirectory=roughlog", "User=roughlog", "DevicePolicy=closed", "WatchdogSec=",
                 "TimeoutStopSec=", "ProtectSystem=strict"):
        assert line in text, line
    # the daemon's defaults are where the unit gives it access
    from edge.service.config import DEFAULT_DATA_DIR, DEFAULT_SOCKET_PATH

    assert str(DEFAULT_DATA_DIR) == "/var/lib/roughlog" and str(DEFAULT_SOCKET_PATH).startswith("/run/roughlog/")
    assert (ROOT / "systemd" / "install.sh").stat().st_mode & 0o111
