"""The daemon's TOML configuration: defaults that work, every problem reported at once."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from edge.service.config import ConfigError, config_from_mapping, load_config, min_sample_rate_hz

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_a_valid_configuration():
    cfg = config_from_mapping({})
    assert cfg.adc.sample_rate_hz >= cfg.min_sample_rate_hz
    assert cfg.storage.fsync_interval_s <= 2.0
    assert [c.id for c in cfg.channels] == [0, 1, 2, 3]
    assert cfg.upload is None
    assert cfg.derivation.vehicle_track.wheel_mass_kg == 1750.0


def test_minimum_rate_is_the_methods_sampling_rule():
    cfg = config_from_mapping({})
    # docs/derivation.md; Carrigan, Fidler & Talbot 2019: 2 * 20 m/s / 0.03 m = 1333 Hz for the tram's defaults
    assert min_sample_rate_hz(cfg.derivation) == pytest.approx(2 * cfg.derivation.v_max_mps / cfg.derivation.lambda_min_m)
    assert cfg.min_sample_rate_hz == pytest.approx(1333.33, abs=0.01)


def test_the_example_file_in_docs_loads():
    cfg = load_config(ROOT / "docs" / "roughlog.example.toml")
    assert cfg.vehicle_id


def test_nested_tables_are_composed():
    cfg = config_from_mapping({
        "vehicle": {"id": "tram-7"},
        "sources": {"adc": {"kind": "serial", "sample_rate_hz": 5000, "serial": {"port": "/dev/ttyS3", "baud": 460800}},
                    "gps": {"port": "/dev/ttyS4", "baud": 9600}},
        "channels": [{"id": 2, "axle_box": "3", "side": "right", "scale_mps2_per_count": 0.002, "sensor_id": "A-1"}],
        "derivation": {"segments_per_section": 12},
        "vehicle_track": {"wheel_mass_kg": 600.0},
        "storage": {"data_dir": "/tmp/x", "fsync_interval_s": 0.5, "quota_bytes": 2 ** 30, "reserve_bytes": 2 ** 20},
    })
    assert cfg.vehicle_id == "tram-7" and cfg.adc.kind == "serial" and cfg.adc.serial.baud == 460800
    assert cfg.channels[0].side == "right" and cfg.channels[0].scale_mps2_per_count == 0.002
    assert cfg.derivation.segments_per_section == 12
    assert cfg.derivation.vehicle_track.wheel_mass_kg == 600.0
    assert str(cfg.storage.data_dir) == "/tmp/x"


def test_every_problem_is_reported_with_key_value_and_range():
    bad = {
        "vehicle": {"id": ""},
        "sources": {"adc": {"kind": "usb", "sample_rate_hz": 1000}, "gps": {"baud": 12}},
        "channels": [{"id": 0, "side": "middle"}, {"id": 0}, {"axle_box": "2"}],
        "derivation": {"v_min_mps": -1, "bogus": 1},
        "vehicle_track": {"wheel_mass_kg": 0},
        "storage": {"fsync_interval_s": 0, "quota_bytes": "big"},
        "nonsense": 3,
    }
    with pytest.raises(ConfigError) as ei:
        config_from_mapping(bad, source="test.toml")
    problems = ei.value.problems
    text = str(ei.value)
    expect = [
        "vehicle.id = ''",
        "sources.adc.kind = 'usb'",
        "sources.gps.baud = 12",
        "channels[0].side = 'middle'",
        "channels[1].id = 0: used twice",
        "channels[2].id: missing",
        "derivation.v_min_mps = -1",
        "derivation.bogus: unknown key",
        "vehicle_track.wheel_mass_kg = 0",
        "storage.fsync_interval_s = 0",
        "storage.quota_bytes = 'big'",
        "nonsense: unknown key",
        "sources.adc.sample_rate_hz = 1000: below the method's minimum, allowed >= 1333.33 Hz",
    ]
    for e in expect:
        assert any(p.startswith(e) for p in problems), (e, problems)
    assert len(problems) == len(expect), problems
    assert "fsync_interval_s = 0: out of range, allowed > 0.0 s and <= 60.0 s" in text


def test_upload_table_is_validated_by_the_upload_module():
    with pytest.raises(ConfigError) as ei:
        config_from_mapping({"upload": {"base_url": "ftp://depot", "nope": 1}})
    assert any(p.startswith("upload.nope") or "upload.nope" in p for p in ei.value.problems)
    assert config_from_mapping({"upload": {"enabled": False}}).upload is None


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[storage\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)


def test_bad_configuration_stops_the_daemon_before_it_starts(tmp_path):
    """`roughlog run --config BAD` exits non-zero, one line per problem, creating nothing."""
    data = tmp_path / "data"
    p = tmp_path / "bad.toml"
    p.write_text(f'[storage]\ndata_dir = "{data}"\nfsync_interval_s = -1\n'
                 '[sources.adc]\nsample_rate_hz = 500\n[derivation]\nv_max_mps = 0\n')
    r = subprocess.run([sys.executable, "-m", "edge.cli", "run", "--config", str(p)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "storage.fsync_interval_s = -1" in r.stderr
    assert "derivation.v_max_mps = 0" in r.stderr
    assert not data.exists()


def test_route_file_gives_the_pipeline_route_chainage(tmp_path):
    from edge.core.pipeline import Pipeline, PipelineMeta

    route_csv = tmp_path / "line.csv"
    route_csv.write_text("latitude,longitude\n52.2000,0.1200\n52.2000,0.1300\n52.2050,0.1400\n")
    cfg = config_from_mapping({"route": {"file": str(route_csv), "off_route_m": 15.0}})
    assert cfg.route is not None
    assert cfg.route.length_m == pytest.approx(682.0 + 872.0, rel=0.05)  # ~682 m east, then ~872 m NE
    assert config_from_mapping({}).route is None
    # the daemon hands it to the pipeline, whose records then say chainage_ref "route"
    pipe = Pipeline(PipelineMeta(), 10000.0, 1, route=cfg.route)
    assert pipe._chainage is not None and pipe._chainage.route is cfg.route


def test_bad_route_file_is_a_named_problem(tmp_path):
    with pytest.raises(ConfigError) as exc:
        config_from_mapping({"route": {"file": str(tmp_path / "missing.geojson"), "off_route_m": -1}})
    text = "\n".join(exc.value.problems)
    assert "route.file" in text and "missing.geojson" in text
    assert "route.off_route_m" in text
