"""Issue 17: the commands tell the truth. `check` validates what `run` validates, tests the
running daemon's own data directory and channel count, never creates directories;
`run --simulate` prints its status socket and `status` finds it; `--json` on check."""

from __future__ import annotations

import json

import pytest

from edge.cli import main
from tests.daemon_helpers import env_with_cache, start_roughlog, stop, wait_for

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
    # the daemon refuses it the same way (one code path: edge.service.config)
    assert main(["run", "--config", str(conf)]) == 2
    assert "not a python-can interface" in capsys.readouterr().err


def test_check_without_a_configuration_file_fails(tmp_path, capsys, monkeypatch):
    import edge.service.config

    monkeypatch.setattr(edge.service.config, "DEFAULT_CONFIG_PATH", tmp_path / "etc" / "roughlog.toml")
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


def test_run_simulate_prints_its_socket_and_status_finds_it(simulated_daemon, monkeypatch, capsys):
    tmp, env, log = simulated_daemon
    text = log.read_text()
    sock = tmp / "data" / "status.sock"
    assert f"status socket {sock}" in text
    first = text.splitlines()[0]
    assert "preparing the simulated tram" in first  # said before the simulation, not 14 s later
    monkeypatch.setenv("XDG_RUNTIME_DIR", env["XDG_RUNTIME_DIR"])
    assert main(["status", "--json"]) == 0  # no --socket: found
    assert json.loads(capsys.readouterr().out)["simulated"] is True


def test_check_against_the_running_daemon_uses_its_directory_and_channels(simulated_daemon, capsys):
    tmp, _, _ = simulated_daemon
    main(["check", "--socket", str(tmp / "data" / "status.sock")])
    out = capsys.readouterr().out
    assert f"PASS disk: the running daemon's {tmp / 'data'} writable" in out, out
    assert "1 channel," in out, out
    assert "/var/lib/roughlog" not in out
    assert "PASS config: the running daemon's" in out


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("roughlog ") and "unknown" not in out


def _records(n=3):
    import numpy as np

    from edge.core.derivation import DerivationConfig, derive_sections

    fs = 2000.0
    m = int(80 / 10 * fs)
    a = np.random.default_rng(2).standard_normal(m)
    secs = derive_sections(a, fs, np.arange(m) * 10 / fs, DerivationConfig(prewhiten=False, mode="paper"))
    return [s.record(time_start_utc="2026-01-01T10:00:00Z", time_end_utc="2026-01-01T10:00:02Z") for s in secs][:n]


def test_aggregate_with_nothing_produced_exits_non_zero(tmp_path, capsys):
    path = tmp_path / "s.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in _records()))  # run chainage: left out by default
    code = main(["aggregate", str(path), "--out", str(tmp_path / "agg.jsonl"), "--no-progress"])
    assert code == 1 and "no record written" in capsys.readouterr().err


def test_plot_one_warning_for_a_wrong_file_psd_names_its_setting_iso_limit_not_drawn_above_40_cm(tmp_path, capsys):
    from edge import plots
    from edge.depot.aggregate import read_summaries

    wrong = tmp_path / "wrong.txt"
    wrong.write_text("not json\n" * 5000)
    good = tmp_path / "s.jsonl"
    good.write_text("".join(json.dumps(r) + "\n" for r in _records()))
    recs = read_summaries([wrong, good])
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "5000 line(s)" in err and len(recs) == 3
    assert main(["plot", "spectrum", str(good), "--section", "0", "--psd", "--out", str(tmp_path / "p.png")]) == 2
    assert "include_psd = true" in capsys.readouterr().err
    res = plots.plot_spectrum(recs, tmp_path / "s.png", section=0)
    import numpy as np

    iso = res.series["ISO 3095 limit"]
    assert max(iso["x"][np.isfinite(iso["y"])]) <= 0.4 + 1e-9  # ISO 3095 defines nothing above 40 cm
    assert "extension above 40 cm (not ISO 3095)" in res.series


def test_adc_report_shows_no_python_reprs(capsys):
    code = main(["adc", "--bus", "virtual:truth-empty-bus", "--duration", "0.3", "--interval", "1"])
    out = capsys.readouterr().out
    assert code == 1 and "rate: measured - " in out
    assert "None" not in out and "nan" not in out.lower().replace("nanos", "")
