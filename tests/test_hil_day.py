"""`roughlog hil` plays a service day's pass (issue 14): the real daemon, the day's own track.

A short day (200 m: ballast, the configured Table 2, then slab) is played pass by pass
to the real daemon. Its sections are checked against the truth only where the track
under the whole mesh is the one the daemon derives with (hil.harness.load_day_pass);
the slab sections are reported and not judged (uncalibrated, they are off by design:
docs/calibration.md).
"""

from __future__ import annotations

import json
import subprocess
import sys

from hil.harness import DAY_TRACK_MARGIN_M, PACE_LATE_S, load_day_pass
from tests.conftest import require_root, require_tool

DAY = """
[run]
name = "short-day"
seed = 5
[roughness]
length_m = 200.0
lambda_min_m = 0.02
lambda_max_m = 1.0
envelope = "iso3095"
extension = "slope"
taper_m = 0.5
corrugations = []
[roughness.wheel]
circumference_m = 2.890265
offset_db = -10.0
[track]
transition_m = 2.0
[[track.stretches]]
kind = "ballast"
end_m = 100.0
[[track.stretches]]
kind = "slab"
end_m = 200.0
[bogie]
axle_spacing_m = 1.8
[day]
passes = 2
first_departure_utc = "2026-03-02T06:00:00Z"
headway_s = 120.0
start_m = 10.0
end_m = 190.0
stops_m = []
dwell_s = 10.0
cruise_min_mps = 9.0
cruise_max_mps = 11.0
accel_mps2 = 1.0
brake_mps2 = 1.0
traffic_slowdowns = 0.0
[acquisition]
sample_rate_hz = 5000.0
adc_bits = 16
adc_range_mps2 = 500.0
noise_density_mps2_per_rthz = 0.001
offset_mps2 = 0.2
[[acquisition.channels]]
axle_box = "1L"
rail = "left"
[gps]
rate_hz = 10.0
[route]
start_lat_deg = 52.2053
start_lon_deg = 0.1218
heading_deg = 90.0
"""


def test_a_day_pass_is_checked_only_on_the_configured_track(tmp_path):
    path = tmp_path / "short-day.toml"
    path.write_text(DAY)
    for number, direction in ((1, +1), (2, -1)):
        run = load_day_pass(path, number)
        assert "pass %d of 2" % number in run.day_note
        # ballast (0-100 m of chainage) in run distance, the margin inside each end
        (lo, hi), = run.checked_spans_m
        start = 10.0 if direction > 0 else 190.0
        x = sorted(((0.0 - start) * direction, (100.0 - start) * direction))
        assert abs(lo - (max(x[0], 0.0) + DAY_TRACK_MARGIN_M)) < 1e-9
        assert abs(hi - (min(x[1], 180.0) - DAY_TRACK_MARGIN_M)) < 1e-9


def test_roughlog_hil_plays_a_pass_of_a_service_day(tmp_path):
    require_root()
    require_tool("ip")
    path = tmp_path / "short-day.toml"
    path.write_text(DAY)
    out = subprocess.run([sys.executable, "-m", "edge.cli", "hil", str(path), "--pass", "1", "--bus", "udp_multicast", "--speedup", "2",
                          "--json"], capture_output=True, text=True, timeout=600)
    rep = json.loads(out.stdout)
    fails = list(rep["failures"])
    late = max(float(rep["adc"].get("late_s_max") or 0.0), float(rep["gps"].get("late_s_max") or 0.0))
    if late > PACE_LATE_S:
        # the harness itself fell behind (a loaded machine: its report says so); what it
        # could not deliver in time is not the daemon's failure
        fails = [f for f in fails if "samples that the harness did not withhold are missing" not in f]
    assert not fails, (fails, out.stderr[-2000:])
    secs = rep["sections"]
    checked = [s for s in secs if s["checked"]]
    assert checked, "no section checked on the ballast"
    # only ballast sections are judged (chainage 10-100 m is run distance 0-90 m on pass 1)
    assert all(s["chainage_end_m"] <= 90.0 - DAY_TRACK_MARGIN_M for s in checked)
    assert any(not s["checked"] and s["chainage_start_m"] >= 90.0 for s in secs)
    assert any("service day" in n for n in rep["notes"])
