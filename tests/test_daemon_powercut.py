"""Power cuts: the real daemon (`roughlog run --config`, its own process) SIGKILLed at random
moments of a simulated run and restarted each time, while the emulated tram drives on (ADC on
an emulated slcan USB-CAN adapter on a pty, GPS on a pty, both in this process, real time).

Afterwards: every MCAP file opens with the standard `mcap` reader, the summaries parse line
by line, no record is duplicated (by key, nor two records over the same time), and the only
sections missing are those in flight at a kill (every hole in the record times contains a kill).

8 cuts of the 1 km `line` scenario (85 s of run at real time) in the suite, the issue's 20
under the `soak` marker, and 2 cuts of a 25 s run in the `load` step (CI runs it again with
four CPU hogs).
"""

from __future__ import annotations

import datetime as _dt
import json
import random
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.daemon_helpers import SHORT_SCENARIO


#: the pre-whitening settles for 4.16 s after a start at the default configuration (docs/derivation.md)
SETTLE_S = 4.2


def _utc(text: str) -> float:
    return _dt.datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def powercut_run(tmp_path: Path, scenario_text: str | None, n_kills: int, seed: int, cache: Path) -> None:
    from hil.tram import load_simulated_run
    from hil.emulators import EmulatedAdc, EmulatedGps
    from hil.ptypair import PtyPair
    from hil.rigs import DaemonProcess, NotifyListener, SlcanRig
    from sim.scenario import Scenario, load_scenario
    import tomllib

    scenario = Scenario.from_mapping(tomllib.loads(scenario_text)) if scenario_text else load_scenario("line")
    sim = load_simulated_run(scenario, cache)
    data = tmp_path / "data"
    rig = SlcanRig(fd=True)
    gps_pty = PtyPair()
    can = rig.daemon_can_table()
    cfg = tmp_path / "roughlog.toml"
    opts = "".join(f"{k} = {json.dumps(v)}\n" for k, v in can.pop("options", {}).items())
    cfg.write_text(
        '[vehicle]\nid = "cut-tram"\n'
        f'[sources.adc]\nkind = "can"\nsample_rate_hz = {sim.sample_rate_hz}\n'
        "[sources.adc.can]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in can.items())
        + "[sources.adc.can.options]\n" + opts
        + f'[sources.gps]\nport = "{gps_pty.slave_path}"\nbaud = 115200\n'
        f'[[channels]]\nid = 0\naxle_box = "1L"\nside = "left"\n'
        f'[storage]\ndata_dir = "{data}"\nfsync_interval_s = 0.5\nrotate_interval_s = 5.0\nchunk_size_bytes = 65536\n'
        f'[status]\nsocket = "{tmp_path}/status.sock"\n')
    notify = NotifyListener(tmp_path / "notify")
    daemon = DaemonProcess(cfg, tmp_path / "daemon.log", notify_socket=notify.path)
    adc = EmulatedAdc.from_run(rig.adc_bus, sim, fd=True)
    gps = EmulatedGps.from_run(gps_pty, sim)
    duration_s = sim.counts.shape[0] / sim.true_sample_rate_hz
    rng = random.Random(seed)
    kills_run_s: list[float] = []  # when each cut really happened, in run time
    try:
        started = time.monotonic()
        daemon.start()
        assert notify.ready.wait(60), daemon.log_tail()
        # Adapt to this machine's pace: a life must outlast the daemon's start-up, and two
        # lives in the cruise outlast start-up + the pre-whitening's settling + a few
        # sections, so that records from two lives are there to check (on a loaded machine
        # the start-up alone took 6 s, and random 4 s lives then derived nothing at all).
        ready_s = time.monotonic() - started
        # the lives after the first two cuts (in the cruise) are long; the other cuts follow
        # at random moments, never before the life they end has started
        long_after = {0, 1}
        first_cut_s = 10.0
        rest_from_s = first_cut_s + 2 * (ready_s + SETTLE_S + 4.0)
        spacing = max(ready_s + 0.5, (duration_s - 3.0 - rest_from_s) / max(1, n_kills - 2))
        planned = [first_cut_s, first_cut_s + ready_s + SETTLE_S + 4.0]
        planned += [rest_from_s + i * spacing + rng.uniform(0.25, 0.75) * spacing for i in range(n_kills - 2)]
        assert rig.wait_host_ready(10)
        t0 = time.monotonic()
        adc.start(t0)
        gps.start(t0)
        life_ready_s = 0.0
        for i, k_s in enumerate(planned):
            k_s = max(k_s, life_ready_s + 0.5)
            if i - 1 in long_after:
                k_s = max(k_s, life_ready_s + SETTLE_S + 4.0)
            while time.monotonic() - t0 < k_s:
                time.sleep(0.01)
            assert daemon.alive(), daemon.log_tail()
            kills_run_s.append(time.monotonic() - t0)
            daemon.kill()  # the power cut
            rig.host_closed()
            notify.expect_restart()
            daemon.start()
            assert notify.ready.wait(60), daemon.log_tail()
            life_ready_s = time.monotonic() - t0
        assert adc.wait(duration_s + 30) and gps.wait(30)
        time.sleep(4.0)  # the last fixes and sections come through
        assert daemon.terminate(30) == 0, daemon.log_tail()
    finally:
        adc.stop()
        gps.stop()
        if daemon.alive():
            daemon.kill()
        notify.close()
        rig.close()
        gps_pty.close()
    assert adc.error is None and gps.error is None
    log = (tmp_path / "daemon.log").read_text()
    assert daemon.exit_codes[:-1] == [-9] * n_kills and daemon.exit_codes[-1] == 0
    assert log.count("recovery: raw file") >= 1, "the cut raw files were recovered at the restarts"

    # 1. every raw file is a valid MCAP, for the standard reader
    assert not list(data.rglob("*.partial")) and not list(data.rglob("*.recovering"))
    raw_files = sorted((data / "raw").glob("*.mcap"))
    assert len(raw_files) >= 2
    for p in raw_files:
        with open(p, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None, p
            n = sum(1 for _ in reader.iter_messages())
            assert n > 0
    # 2. the summaries parse line by line (a torn line would be set aside in summaries/torn/)
    records = []
    for p in sorted((data / "summaries").glob("*.jsonl")):
        for line in p.read_text().splitlines():
            records.append(json.loads(line))
    torn = list((data / "summaries" / "torn").glob("*")) if (data / "summaries" / "torn").exists() else []
    for t in torn:  # what was set aside is only ever the tail a cut left unfinished
        assert len(t.read_text().splitlines()) == 1
    # 3. nothing duplicated: by key, and no stretch of time reported twice for a channel
    # every daemon life that derived a section kept its raw data too (a life cut within a
    # second or two of its start may have neither: nothing measured was in it yet)
    raw_runs = {p.name.rsplit("-", 1)[0] for p in raw_files}
    assert {r["run_id"] for r in records} <= raw_runs
    keys = [(r["run_id"], r["vehicle_id"], r["channel"], r["section"], r["time_start_utc"]) for r in records]
    assert len(keys) == len(set(keys))
    assert len({r["run_id"] for r in records}) >= 2
    spans = sorted((_utc(r["time_start_utc"]), _utc(r["time_end_utc"])) for r in records if r["time_start_utc"])
    v_max = max(1.0, max(r["speed_mean_mps"] or 0 for r in records))
    hop_s = 20.0 / v_max
    # within a run each section index is there once (the keys above); across runs (a restart)
    # no two records may cover the same time beyond the sections' designed 2 m overlap
    lives = {}
    for r in records:
        if r["time_start_utc"]:
            a0, a1 = _utc(r["time_start_utc"]), _utc(r["time_end_utc"])
            lives[r["run_id"]] = (min(a0, lives.get(r["run_id"], (a0, a1))[0]), max(a1, lives.get(r["run_id"], (a0, a1))[1]))
    ordered = sorted(lives.values())
    for (a0, a1), (b0, b1) in zip(ordered, ordered[1:]):
        assert b0 >= a1 - 2.0 / v_max - 0.05, f"two daemon lives reported the same stretch: {(a0, a1)} and {(b0, b1)}"
    # 4. nothing missing but what was in flight at a kill: every hole contains a kill
    start_utc = sim.start_utc_ns / 1e9
    kills_utc = [start_utc + k for k in kills_run_s]
    # a hole: a stretch of time that no section covers (the sections overlap by design);
    # not a gap between two starts, which a slow section (braking at the end of the line)
    # makes long with nothing missing
    holes = []
    covered_to = spans[0][1]
    for b0, b1 in spans[1:]:
        if b0 - covered_to > 1.5 * hop_s:
            holes.append((covered_to, b0))
        covered_to = max(covered_to, b1)
    for h0, h1 in holes:
        assert any(h0 - 3.0 <= k <= h1 + 0.5 for k in kills_utc), (
            f"sections missing between {h0 - start_utc:.1f} s and {h1 - start_utc:.1f} s of the run, "
            f"no kill there (kills at {kills_run_s})")
    print(f"{n_kills} power cuts: {len(raw_files)} raw files, {len(records)} records, {len(holes)} holes, "
          f"{len(torn)} torn lines set aside")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.getbasetemp() / "simcache"


def test_sigkill_8_times_during_the_line_run(tmp_path, cache):
    """8 SIGKILLs at random moments of the 1 km `line` run (85 s of run): the suite's version
    of the issue's 20, the same checks (two long lives in the cruise, the others at random)."""
    powercut_run(tmp_path, None, n_kills=8, seed=11, cache=cache)


#: 375 m at a constant 15 m/s: 25 s of run, three daemon lives
SHORT_LINE = SHORT_SCENARIO.replace("length_m = 300.0", "length_m = 375.0").replace("end_m = 300.0", "end_m = 375.0")


# Only in the load step (``-m load`` replaces the default ``-m 'not soak'``): in the main
# run the 8 cuts above check the same, and 35-58 s more there would be over the suite's budget.
@pytest.mark.load
@pytest.mark.soak
def test_sigkill_twice_during_a_short_run(tmp_path, cache):
    """The power cut of the load step (four CPU hogs in CI): 2 SIGKILLs in 25 s of run, the
    first two lives long enough to derive (the plan adapts to the measured start-up), the same
    checks as the 8 and the 20 cuts."""
    assert "length_m = 375.0" in SHORT_LINE and "end_m = 375.0" in SHORT_LINE
    powercut_run(tmp_path, SHORT_LINE, n_kills=2, seed=5, cache=cache)


# The 20 cuts: each restart costs a Python start-up (3-6 s on a loaded machine), so
# 20 of them took 265 s of the suite's 900; the 8 cuts above run the same checks.
@pytest.mark.soak
def test_sigkill_20_times_during_the_line_run(tmp_path, cache):
    """The issue's test: 20 SIGKILLs at random moments of the 1 km `line` run (about 2 min)."""
    powercut_run(tmp_path, None, n_kills=20, seed=11, cache=cache)
