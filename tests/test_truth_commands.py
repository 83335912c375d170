"""Issue 17: the commands tell the truth. `check` validates what `run` validates, tests the
running daemon's own data directory and channel count, never creates directories;
`run --simulate` prints its status socket and `status` finds it; `--json` on check."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from edge.cli import main
from tests.daemon_helpers import env_with_cache, roughlog, start_roughlog, stop, wait_for

TINY = """
[run]
name = "tiny"
seed = 5
[roughness]
length_m = 120.0
[speed]
profile = "constant"
speed_mps = 15.0
[simulation]
end_m = 120.0
[acquisition]
sample_rate_hz = 2048.0
[gps]
rate_hz = 10.0
"""


def test_check_refuses_a_can_interface_the_daemon_cannot_open(tmp_path, capsys):
    conf = tmp_path / "r.toml"
    conf.write_text('[sources.adc.can]\ninterface = "socketcann"\n')
    assert main(["check", "--config", str(conf), "--config-only"]) == 1
    out = capsys.readouterr().out
    assert "FAIL config" in out and "sources.adc.can.interface = 'socketcann': not a python-can interface" in out
    # the daemon refuses it the same way (one code path: edge.config)
    assert main(["run", "--config", str(conf)]) == 2
    assert "not a python-can interface" in capsys.readouterr().err


def test_check_without_a_configuration_file_fails(tmp_path, capsys, monkeypatch):
    import edge.config

    monkeypatch.setattr(edge.config, "DEFAULT_CONFIG_PATH", tmp_path / "etc" / "roughlog.toml")
    assert main(["check", "--config-only"]) == 1
    assert "no configuration file at" in capsys.readouterr().out


def test_check_creates_no_directory_and_reports_json(tmp_path, capsys):
    conf = tmp_path / "r.toml"
    conf.write_text(f'[sources.adc]\nkind = "serial"\n[sources.adc.serial]\nport = "{tmp_path}/no-adc"\n'
                    f'[sources.gps]\nport = "{tmp_path}/no-gps"\n[status]\nsocket = "{tmp_path}/none.sock"\n')
    target = tmp_path / "not" / "there"
    code = main(["check", "--config", str(conf), "--data-dir", str(target), "--duration", "0.2", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 1 and doc["exit_status"] == 1
    assert not (tmp_path / "not").exists()
    disk = next(c for c in doc["checks"] if c["check"] == "disk")
    assert disk["result"] == "PASS" and "does not exist" in disk["text"] and str(tmp_path) in disk["text"]
    assert {c["check"]: c["result"] for c in doc["checks"]}["adc"] == "FAIL"


@pytest.fixture(scope="module")
def simulated_daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("simd")
    (tmp / "tiny.toml").write_text(TINY)
    runtime = tmp / "runtime"
    runtime.mkdir()
    env = env_with_cache(tmp / "cache", XDG_RUNTIME_DIR=str(runtime))
    log = tmp / "daemon.log"
    proc = start_roughlog("run", "--simulate", str(tmp / "tiny.toml"), "--data-dir", str(tmp / "data"),
                          "--speedup", "1", "--loop", env=env, log=log)
    try:
        wait_for(lambda: "status socket" in log.read_text() and (runtime / "roughlog-simulated.sock").exists(),
                 120, "the status socket line")
        yield tmp, env, log
    finally:
        stop(proc)


def test_run_simulate_prints_its_socket_and_status_finds_it(simulated_daemon):
    tmp, env, log = simulated_daemon
    text = log.read_text()
    sock = tmp / "data" / "status.sock"
    assert f"status socket {sock}" in text
    first = text.splitlines()[0]
    assert "preparing the simulated tram" in first  # said before the simulation, not 14 s later
    r = roughlog("status", "--json", env=env, timeout=60)  # no --socket: found
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["simulated"] is True


def test_check_against_the_running_daemon_uses_its_directory_and_channels(simulated_daemon):
    tmp, env, _ = simulated_daemon
    r = roughlog("check", "--socket", str(tmp / "data" / "status.sock"), env=env, timeout=60)
    assert f"PASS disk: the running daemon's {tmp / 'data'} writable" in r.stdout, r.stdout
    assert "1 channel," in r.stdout, r.stdout
    assert not Path("/var/lib/roughlog").exists() or "/var/lib/roughlog" not in r.stdout
    assert "PASS config: the running daemon's" in r.stdout
