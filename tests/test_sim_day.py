"""sim.day: a service day's passes and files, checked from the files (and the plain mcap reader)."""

import json
import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest
import scipy.signal as sg
from mcap.reader import make_reader

from edge.formats import rawlog
from edge.core.params import VehicleTrack
from sim import route_model as rm
from sim.day import ServiceDay, load_day, plan_passes
from sim.roughness import RoughnessSpec, WheelRoughnessSpec, generate_profile
from sim.run import read_truth_csv
from sim.scenario import ScenarioError

SHORT_DAY = """
[run]
name = "short-day"
seed = 3
[roughness]
length_m = 64.0
corrugations = []
[roughness.wheel]
offset_db = -5.0
[track]
[[track.stretches]]
kind = "slab"
end_m = 64.0
[bogie]
axle_spacing_m = 1.8
[day]
passes = 2
headway_s = 600.0
start_m = 4.0
end_m = 60.0
stops_m = [32.0]
dwell_s = 2.0
cruise_min_mps = 6.0
cruise_max_mps = 9.0
accel_mps2 = 1.5
brake_mps2 = 1.5
traffic_slowdowns = 0.0
"""


@pytest.fixture(scope="module")
def day_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("day")
    path = out / "short-day.toml"
    path.write_text(SHORT_DAY)
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "sim", str(path), "--out", str(out / "files"),
                           "--no-progress"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out / "files", ServiceDay.from_mapping(tomllib.loads(SHORT_DAY))


def test_files_read_by_the_plain_mcap_reader_with_the_passes_own_times(day_dir):
    files, day = day_dir
    manifest = json.loads((files / "day.json").read_text())
    assert [p["pass"] for p in manifest["passes"]] == [1, 2]
    assert [p["direction"] for p in manifest["passes"]] == [1, -1]
    for p in manifest["passes"]:
        topics = {}
        first_utc = last_utc = None
        with open(files / p["raw"], "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
                if channel.topic == "/roughlog/accel":
                    first_utc = message.log_time if first_utc is None else first_utc
                    last_utc = message.log_time
        assert topics["/roughlog/accel"] > 0 and topics["/roughlog/gps/nmea"] > 0 and topics["/roughlog/metadata"] == 1
        # each block is logged at its reception (UTC), inside the pass's recording
        start = p["recording_start_utc_ns"]
        assert start < first_utc < start + 0.2e9
        assert abs(last_utc - (start + p["duration_s"] * 1e9)) < 0.2e9
        meta = rawlog.read_metadata(files / p["raw"])
        assert abs(rawlog_start_ns(meta) - start) < 1000
        assert meta.extra["service_day"]["direction"] == p["direction"]
    # the two passes are a headway apart
    d = manifest["passes"][1]["departure_utc_ns"] - manifest["passes"][0]["departure_utc_ns"]
    assert d == 600e9


def rawlog_start_ns(meta):
    from sim.scenario import RunInfo

    return RunInfo(start_utc=meta.start_utc).start_utc_ns


def test_truth_files_describe_the_track_the_rail_and_the_wheel(day_dir):
    files, day = day_dir
    track = json.loads((files / "track.json").read_text())
    assert track["axle_spacing_m"] == 1.8
    assert track["stretches"][0]["kind"] == "slab"
    assert track["stretches"][0]["foundation_stiffness_n_per_m2"] == 300e6
    x, r = read_truth_csv(files / "rail.csv")
    assert x[0] == 0.0 and x[-1] == pytest.approx(64.0) and np.all(np.abs(r) < 1e-3)
    w = np.loadtxt(files / "wheel.csv", delimiter=",", skiprows=1)
    assert w[-1, 0] == pytest.approx(math.pi * 0.92, rel=1e-6)


def test_passes_share_the_rail_at_the_same_chainage_and_the_wheel_angle_runs_on():
    from sim.day import DaySimulator

    day = ServiceDay.from_mapping(tomllib.loads(SHORT_DAY))
    sim = DaySimulator(day)
    p1, p2 = sim.plans
    i1, rolled1 = sim.pass_input(p1)
    i2, rolled2 = sim.pass_input(p2)
    # the wheel starts pass 2 where it ended pass 1
    assert rolled2[0] == pytest.approx(rolled1[-1], abs=1e-9)
    assert p2.wheel_start_m == pytest.approx(p1.wheel_start_m + (p1.end_chainage_m - p1.start_chainage_m))
    # the rail under the other axle (rail only) at the same chainage is the same both ways, and is rail.csv's
    c = np.linspace(10.0, 50.0, 400)
    rail1 = np.interp(c, i1.chainage_m - 1.8, i1.delta_m[:, 1])
    order = np.argsort(i2.chainage_m)
    rail2 = np.interp(c, (i2.chainage_m - 1.8)[order], i2.delta_m[order, 1])
    truth = sim.profile.at(c)
    np.testing.assert_allclose(rail1, truth, atol=2e-8)  # linear interpolation between 0.6 mm samples
    np.testing.assert_allclose(rail2, truth, atol=2e-8)


def test_the_wheel_shows_at_the_harmonics_of_its_circumference():
    # rail roughness 30 dB down; the wheel's own roughness (periodic in C) dominates: lines at n v / C
    prof = generate_profile(RoughnessSpec(length_m=50.0, offset_db=-30.0, corrugations=(),
                                          wheel=WheelRoughnessSpec()), seed=2)
    p = VehicleTrack()
    model = rm.PassModel(rm.TrackLayout.uniform(p), p, wheel_positions_m=(0.0,))
    v = 10.0
    t = np.arange(0.0, 45.0 / v, model.dt)
    s = 2.0 + v * t
    pi = rm.PassInput(s, np.full(len(t), v), np.zeros(len(t)), prof.contact_at(s)[:, None], 1)
    n_out = (len(t) - 1) // model.ratio + 1
    a = model.accel(pi, n_out)
    f, paa = sg.periodogram(a[5000:], fs=10000.0, window="hann")
    c = math.pi * 0.92
    harmonics = np.arange(5, 120) * v / c  # wavelengths C/5 .. C/120 (0.58 m .. 24 mm)
    on = np.array([paa[np.argmin(np.abs(f - h))] for h in harmonics])
    off = np.array([paa[np.argmin(np.abs(f - h - 0.5 * v / c))] for h in harmonics])
    assert np.median(10 * np.log10(on / off)) > 10.0


def test_builtin_service_day_is_what_the_issue_asks():
    day = load_day("service-day")
    plans = plan_passes(day)
    assert len(plans) >= 12 and 1900 <= day.end_m - day.day.start_m <= 2100
    kinds = {s.kind for s in day.track.stretches}
    assert kinds == {"street", "ballast", "slab"}
    cruise = [v for p in plans for v in p.cruise_mps]
    assert min(cruise) <= 6.5 and max(cruise) >= 15.5
    assert {p.direction for p in plans} == {1, -1} and day.day.stops_m == (1000.0,)
    assert day.roughness.wheel is not None


def test_bad_day_is_refused_by_key():
    bad = tomllib.loads(SHORT_DAY)
    bad["day"]["stops_m"] = [5.0]
    with pytest.raises(ScenarioError, match=r"day.stops_m\[0\]"):
        ServiceDay.from_mapping(bad)
    bad = tomllib.loads(SHORT_DAY)
    bad["track"]["stretches"][0]["kind"] = "gravel"
    with pytest.raises(ScenarioError, match=r"track.stretches\[0\].kind"):
        ServiceDay.from_mapping(bad)
    bad = tomllib.loads(SHORT_DAY)
    bad["bogie"]["axle_spacing_m"] = 9.0
    with pytest.raises(ScenarioError, match="bogie.axle_spacing_m"):
        ServiceDay.from_mapping(bad)
