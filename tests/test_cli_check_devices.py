"""`roughlog check` with real devices present and no daemon: a real subprocess against the HIL emulators.

The ADC is the emulated CAN ADC (`hil.emulators.EmulatedAdc`, the drivers' own
encoder, its own clock) behind an emulated slcan USB-CAN adapter on a pty
(`hil.slcan_adapter`); the GPS is the emulated receiver writing NMEA with the
current UTC on another pty (`hil.emulators.EmulatedGps`). Both run in real time,
since `check` measures the ADC's rate against the wall clock. `check` opens the
devices itself (no status socket answers) and must print a PASS line per check
and exit 0; with the GPS port absent it must print FAIL for it and exit 1.
"""

from __future__ import annotations

import datetime as _dt
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon_helpers import ROOT
from hil.emulators import EmulatedAdc, EmulatedGps
from hil.ptypair import PtyPair
from hil.rigs import SlcanRig
from sim.gps import format_lat, format_lon, format_utc_time, nmea_sentence

# timing-dependent (the ADC's rate against the wall clock, the clock check): also run with
# four CPU hogs (README, Run the tests); this is where the slcan open-time failure showed
pytestmark = pytest.mark.load

RATE_HZ = 10000.0
SCALE_MPS2_PER_COUNT = 0.01
PLAY_S = 30.0  # more than the check needs (its start, 3 s of listening)


def nmea_now(duration_s: float, rate_hz: float = 10.0) -> list[tuple[float, str, int]]:
    """RMC + GGA at `rate_hz` from now on (run time, sentence, epoch): a receiver with a fix
    whose clock is the host's, so the clock check compares like with like."""
    t0 = _dt.datetime.now(_dt.timezone.utc)
    lat, lon = format_lat(52.3791, 5), format_lon(4.9003, 5)
    out = []
    for k in range(int(duration_s * rate_hz)):
        t_s = k / rate_hz
        t = t0 + _dt.timedelta(seconds=t_s)
        hms = format_utc_time(t, 2)
        date = f"{t.day:02d}{t.month:02d}{t.year % 100:02d}"
        out.append((t_s, nmea_sentence(f"GPRMC,{hms},A,{lat[0]},{lat[1]},{lon[0]},{lon[1]},19.4,90.0,{date},,,A"), k))
        out.append((t_s, nmea_sentence(f"GPGGA,{hms},{lat[0]},{lat[1]},{lon[0]},{lon[1]},1,09,0.9,2.0,M,46.0,M,,"),
                    k))
    return out


def write_config(path: Path, tmp: Path, can_table: dict, gps_port: str) -> Path:
    opts = ", ".join(f"{k} = {v!r}" for k, v in can_table["options"].items())
    path.write_text(f"""
[vehicle]
id = "T-check"

[sources.adc]
kind = "can"
sample_rate_hz = {RATE_HZ}
adc_id = 0

[sources.adc.can]
interface = "{can_table['interface']}"
channel = "{can_table['channel']}"
bitrate = {can_table['bitrate']}
fd = {str(can_table['fd']).lower()}
options = {{ {opts} }}

[sources.gps]
port = "{gps_port}"
baud = 115200

[[channels]]
id = 0
axle_box = "1L"
side = "left"

[storage]
data_dir = "{tmp / 'data'}"

[status]
socket = "{tmp / 'status.sock'}"
""")
    return path


@pytest.fixture
def devices():
    """The emulated ADC on an slcan adapter and the emulated GPS, playing in real time."""
    rng = np.random.default_rng(5)
    counts = rng.integers(-2000, 2000, size=(int(PLAY_S * RATE_HZ), 1)).astype(np.int16)
    rig = SlcanRig(fd=True)
    gps_pty = PtyPair()
    adc = EmulatedAdc(rig.adc_bus, counts, RATE_HZ, SCALE_MPS2_PER_COUNT, adc_id=0, fd=True)
    gps = EmulatedGps(gps_pty, nmea_now(PLAY_S))
    adc.start()
    gps.start(adc.start_monotonic_s)
    try:
        yield rig, gps_pty
    finally:
        for e in (adc, gps):
            e.stop()
            e.join(3.0)
        rig.close()
        gps_pty.close()
    assert adc.error is None and gps.error is None, (adc.error, gps.error)


def check(config: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "edge.cli", "check", "--config", str(config), "--duration", "3"],
                          capture_output=True, text=True, timeout=90, cwd=ROOT)


def lines(out: str) -> dict[str, str]:
    """check name -> its line ('PASS adc: ...')."""
    res = {}
    for line in out.splitlines():
        tag, _, rest = line.partition(" ")
        if tag in ("PASS", "FAIL", "SKIP") and ":" in rest:
            res[rest.split(":", 1)[0]] = line
    return res


def test_check_passes_with_the_adc_on_slcan_and_the_gps_on_a_pty(tmp_path, devices):
    rig, gps_pty = devices
    cfg = write_config(tmp_path / "roughlog.toml", tmp_path, rig.daemon_can_table(), gps_pty.slave_path)
    r = check(cfg)
    got = lines(r.stdout)
    assert set(got) == {"config", "disk", "adc", "gps", "clock"}, r.stdout + r.stderr
    for name, line in got.items():
        assert line.startswith("PASS "), f"{name}: {line}\n{r.stdout}{r.stderr}"
    assert "slcan:" in got["adc"] and "measured" in got["adc"], got["adc"]
    rate = float(got["adc"].split("measured ", 1)[1].split(" Hz", 1)[0])
    assert abs(rate - RATE_HZ) <= 0.05 * RATE_HZ, got["adc"]
    assert "satellites 9" in got["gps"], got["gps"]
    assert "from the GPS's" in got["clock"], got["clock"]
    assert r.returncode == 0, r.stdout + r.stderr


def test_check_fails_with_the_gps_absent(tmp_path, devices):
    rig, _ = devices
    absent = tmp_path / "no-such-gps"  # the receiver unplugged: its device node is gone
    cfg = write_config(tmp_path / "roughlog.toml", tmp_path, rig.daemon_can_table(), str(absent))
    r = check(cfg)
    got = lines(r.stdout)
    assert got.get("gps", "").startswith("FAIL "), r.stdout + r.stderr
    assert str(absent) in got["gps"], got["gps"]
    assert got["adc"].startswith("PASS "), r.stdout + r.stderr  # the ADC is still there and at rate
    assert got["config"].startswith("PASS ") and got["disk"].startswith("PASS ")
    assert r.returncode == 1, r.stdout + r.stderr
