"""Scenario files: built-ins load, every key documented, bad input refused naming the key."""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from sim import scenario as sc
from sim.scenario import Scenario, ScenarioError, builtin_names, load_scenario

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scenario.md"


def test_builtins_load_and_are_the_documented_ones():
    names = builtin_names()
    assert {"paper", "paper-5", "paper-20", "paper-accel", "line"} <= set(names)
    paper = load_scenario(None)
    assert paper.run.name == "paper" and paper.speed.speed_mps == 10.0
    assert paper.roughness.length_m == 30.5 and paper.roughness.corrugations[0].wavelength_m == 0.1
    assert paper.roughness.corrugations[0].amplitude_m == 50e-6 and paper.roughness.taper_m == 0.5
    assert paper.vehicle_track.wheel_mass_kg == 1750.0  # Table 2
    assert load_scenario("paper-5").speed.speed_mps == 5.0
    assert load_scenario("paper-20").speed.speed_mps == 20.0
    acc = load_scenario("paper-accel")
    assert (acc.speed.v0_mps, acc.speed.accel_mps2) == (0.0, 1.6)
    # long enough for the 5.5 -> 10 m/s section: it ends where v = 10 m/s
    assert acc.run_length_m >= 10.0**2 / (2 * 1.6)
    line = load_scenario("line")
    assert 900 <= line.run_length_m <= 1100 and line.roughness.length_m >= line.run_length_m
    s, v, _ = line.speed.build().state([0.0, 40.0, 85.0 - 6.0])
    assert v[0] == 0 and 10 <= v[1] <= 20 and v[2] == 0


def test_every_key_is_documented():
    text = DOCS.read_text()
    tables = [sc.RunInfo, sc.RoughnessConfig, sc.Corrugation, sc.WheelConfig, sc.SpeedConfig, sc.SimulationConfig,
              sc.AcquisitionConfig, sc.ChannelConfig, sc.GpsConfig, sc.RouteConfig]
    for cls in tables:
        for f in dataclasses.fields(cls):
            if f.init:
                assert f"`{f.name}`" in text, f"{cls.__name__}.{f.name} is not documented in docs/scenario.md"
    from edge.core.params import VehicleTrack

    for f in dataclasses.fields(VehicleTrack):
        assert f"`{f.name}`" in text


def test_documented_example_parses():
    text = DOCS.read_text()
    example = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    s = Scenario.from_mapping(tomllib.loads(example))
    assert s.acquisition.n_channels == 2 and s.gps.outages == ((15.0, 18.0),)


def test_round_trip_through_mapping():
    for name in builtin_names():
        s = load_scenario(name)
        assert Scenario.from_mapping(s.to_mapping()) == s


@pytest.mark.parametrize(
    "mapping, key",
    [
        ({"gps": {"rat_hz": 1}}, "gps.rat_hz"),
        ({"bogus": {}}, "bogus"),
        ({"run": {"seeed": 1}}, "run.seeed"),
        ({"vehicle_track": {"mass": 1}}, "vehicle_track.mass"),
        ({"roughness": {"corrugations": [{"wavelength": 0.1}]}}, "roughness.corrugations[0].wavelength"),
        ({"roughness": {"wheel": {"radius_m": 0.46}}}, "roughness.wheel.radius_m"),
        ({"acquisition": {"channels": [{"axle": "1L"}]}}, "acquisition.channels[0].axle"),
        ({"route": {"lat": 52.0}}, "route.lat"),
        ({"simulation": {"dt": 1e-4}}, "simulation.dt"),
        ({"speed": {"profile": "constant", "speed_mps": 5, "v0_mps": 1}}, "speed.v0_mps"),
    ],
)
def test_unknown_keys_refused_by_name(mapping, key):
    with pytest.raises(ScenarioError) as exc:
        Scenario.from_mapping(mapping)
    assert key in str(exc.value)


@pytest.mark.parametrize(
    "mapping, key",
    [
        ({"vehicle_track": {"wheel_mass_kg": -1750.0}}, "vehicle_track.wheel_mass_kg"),
        ({"vehicle_track": {"rail_mass_kg_per_m": 0}}, "vehicle_track.rail_mass_kg_per_m"),
        ({"vehicle_track": {"bending_stiffness_nm2": "stiff"}}, "vehicle_track.bending_stiffness_nm2"),
        ({"roughness": {"lambda_min_m": 1.0, "lambda_max_m": 0.5}}, "roughness.lambda_min_m"),
        ({"roughness": {"lambda_min_m": 0.03}}, "roughness.lambda_min_m"),  # not a band centre (S's rule)
        ({"roughness": {"length_m": -3}}, "roughness.length_m"),
        ({"roughness": {"corrugations": [{"amplitude_m": -1e-6}]}}, "roughness.corrugations[0].amplitude_m"),
        ({"speed": {"profile": "constant", "speed_mps": 0.0}}, "speed.speed_mps"),
        ({"speed": {"profile": "acceleration", "v0_mps": 0.0, "accel_mps2": 0.0}}, "speed.accel_mps2"),
        ({"speed": {"profile": "acceleration", "v0_mps": 0.0, "accel_mps2": -1.0}}, "speed.accel_mps2"),
        ({"speed": {"profile": "table", "points": [[0, 0], [5, 0]]}}, "speed.points"),
        ({"speed": {"profile": "table", "points": [[0, 5], [0, 6]]}}, "speed.points"),
        ({"speed": {"profile": "teleport"}}, "speed.profile"),
        # braking to a stop after 10 m: never reaches the end of the 30.5 m roughness
        ({"speed": {"profile": "acceleration", "v0_mps": 10.0, "accel_mps2": -5.0}}, "simulation.end_m"),
        ({"simulation": {"end_m": 40.0}}, "simulation.end_m"),
        ({"simulation": {"start_m": 10.0, "end_m": 5.0}}, "simulation.end_m"),
        ({"simulation": {"lead_in_s": -1.0}}, "simulation.lead_in_s"),
        ({"acquisition": {"sample_rate_hz": -10000.0}}, "acquisition.sample_rate_hz"),
        ({"acquisition": {"adc_bits": 24}}, "acquisition.adc_bits"),
        ({"acquisition": {"adc_bits": 15.5}}, "acquisition.adc_bits"),
        ({"acquisition": {"anti_alias_hz": 6000.0}}, "acquisition.anti_alias_hz"),
        ({"acquisition": {"noise_density_mps2_per_rthz": -1.0}}, "acquisition.noise_density_mps2_per_rthz"),
        ({"acquisition": {"channels": [{"rail": "middle"}]}}, "acquisition.channels[0].rail"),
        ({"gps": {"rate_hz": 100.0}}, "gps.rate_hz"),
        ({"gps": {"outages": [[2.0, 1.0]]}}, "gps.outages[0]"),
        ({"gps": {"outages": [[50.0, 60.0]]}}, "gps.outages[0]"),
        ({"gps": {"sentences": ["GSV"]}}, "gps.sentences[0]"),
        ({"gps": {"talker": "XX"}}, "gps.talker"),
        ({"route": {"start_lat_deg": 95.0}}, "route.start_lat_deg"),
        ({"route": {"polyline": [[52.0, 0.1]]}}, "route.polyline"),
        ({"run": {"start_utc": "yesterday"}}, "run.start_utc"),
        ({"run": {"start_utc": "2026-01-01T08:00:00"}}, "run.start_utc"),  # no time zone
        ({"roughness": "rough"}, "roughness"),
    ],
)
def test_impossible_values_refused_by_name(mapping, key):
    with pytest.raises(ScenarioError) as exc:
        Scenario.from_mapping(mapping)
    assert key in str(exc.value), str(exc.value)


def test_files_and_names(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[speed]\nprofile = "constant"\nspeed_mps = 7.0\n')
    assert load_scenario(p).speed.speed_mps == 7.0
    p.write_text("[speed\n")
    with pytest.raises(ScenarioError, match="TOML"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="built-in"):
        load_scenario("no-such-scenario")
    # `roughlog sim paper --out paper` run twice: the directory "paper" must not hide the built-in
    (tmp_path / "paper").mkdir()
    import os

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert load_scenario("paper").run.name == "paper"
        with pytest.raises(ScenarioError, match="not a file"):
            load_scenario("./paper")
    finally:
        os.chdir(cwd)


def test_short_polyline_refused_naming_it():
    from sim.gps import build_route

    s = Scenario.from_mapping({"route": {"polyline": [[52.0, 0.1], [52.0001, 0.1]]}})  # ~11 m < 30.5 m
    with pytest.raises(ScenarioError, match="route.polyline"):
        build_route(s.route, s.run_length_m)
