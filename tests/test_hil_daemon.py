"""Hardware in the loop: the REAL daemon (`roughlog run --config`, its own process) fed by
the emulated ADC over a real transport and the emulated GPS on a real pty; its files
checked against what was sent and its bands against the truth."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hil.faults import HilFaults, fault_matrix
from hil.harness import HilOptions, check_expectation, format_matrix, run_hil, run_matrix
from hil.netns import vcan_status
from tests.conftest import require_root, require_tool

TOL_DB = 1.0


@pytest.fixture(scope="module")
def paper_run():
    """The paper's constant-speed scenario, simulated once for this module."""
    from sim.run import simulate_scenario
    from sim.scenario import load_scenario

    return simulate_scenario(load_scenario("paper"))


def _assert_end_to_end(rep) -> None:
    text = rep.format_text()
    assert rep.passed, text
    assert rep.daemon_exit_codes == [0], text
    # no frame lost that the harness did not drop: every sample sent is in the daemon's
    # raw files at its counter with its value, and the daemon counts no loss
    assert rep.samples_withheld == 0 and rep.samples_lost_unexpected == 0 and rep.samples_wrong == 0, text
    assert rep.samples_in_raw == rep.samples_sent > 0, text
    adc = next(s for s in rep.daemon_status["sources"] if s["name"] == "adc")
    assert adc["frames_lost"] == 0 and adc["samples_lost"] == 0, text
    gps = next(s for s in rep.daemon_status["sources"] if s["name"] == "gps")
    assert gps["malformed"] == 0 and gps["valid_fixes"] > 0, text
    # bands within ±1 dB of the truth in every section comparable with it
    checked = [s for s in rep.sections if s.checked]
    assert checked, text
    for s in checked:
        errs = [e for e in s.errors_db if e is not None]
        assert errs and max(abs(e) for e in errs) <= TOL_DB, text


@pytest.mark.load  # the HIL of the load step (CI runs it again with four CPU hogs)
def test_hil_paper_over_slcan_on_a_pty(paper_run):
    """The acceptance test: the paper's scenario end to end over an emulated USB-CAN
    adapter (slcan on a pty), at real-time pace (python-can reads slcan byte by byte)."""
    rep = run_hil(HilOptions(scenario="paper", bus="slcan", speedup=1.0, tolerance_db=TOL_DB), run=paper_run)
    _assert_end_to_end(rep)
    assert rep.rig["adapter"]["frames_overrun"] == 0
    assert rep.rig["adapter"]["frames_to_host"] == rep.adc["frames_sent"]


#: The guest's HIL run (docs/hil.md, "vcan0 in a guest"): the paper's scenario with a 2 kHz
#: ADC (one channel, 9.05 s at real time; 10 kHz is more than software emulation holds)
GUEST_SCENARIO = "paper-2k"


@pytest.fixture(scope="module")
def guest_run():
    """`GUEST_SCENARIO`, simulated once for this module (on the host)."""
    from sim.run import simulate_scenario
    from sim.scenario import load_scenario

    return simulate_scenario(load_scenario(GUEST_SCENARIO))


def _vcan_run(request, faults: str | None):
    """A HIL run on vcan0: on this host where its kernel has SocketCAN, else in the
    qemu guest (hil/vm.py: the daemon and the emulated ADC on the guest's vcan0, the
    checks back on the host)."""
    from hil.vm import check_link_flap, run_hil_in_guest

    run = request.getfixturevalue("guest_run")
    opts = HilOptions(scenario=GUEST_SCENARIO, bus="vcan", speedup=1.0, tolerance_db=TOL_DB,
                      faults=HilFaults.parse(faults))
    if vcan_status()[0]:
        rep = run_hil(opts, run=run)
        if faults and "linkdown=" in faults:
            check_link_flap(rep)
            rep.passed = not rep.failures
        return rep
    request.getfixturevalue("guest_image")  # built once per session; skip (fail under CI) if it cannot be
    return run_hil_in_guest(opts, faults_spec=faults, run=run, timeout_s=1200)


@pytest.mark.guest
@pytest.mark.timeout(1500)  # in the guest: software emulation on a loaded host
def test_hil_paper_2k_over_vcan0(request):
    """The paper's scenario (2 kHz ADC) end to end over real SocketCAN vcan0 (in the
    guest where the host kernel has none), at real-time pace: the same checks as on
    every rig."""
    rep = _vcan_run(request, None)
    _assert_end_to_end(rep)


@pytest.mark.guest
@pytest.mark.timeout(1500)
def test_hil_vcan0_set_down_and_up_while_the_daemon_runs(request):
    """A fault only a SocketCAN interface shows: ``ip link set vcan0 down`` for 1 s of the
    lead-in, then up. The ADC's sends are refused meanwhile; the daemon sees its
    socket fail (ENETDOWN), says 'link down' and counts it, takes the frames again
    when the link is up, counts exactly the samples that never came lost (the refused,
    and those the kernel dropped as the link went down), keeps every other sample and
    exits 0 (hil.vm.check_link_flap)."""
    from hil.vm import LINK_FLAP

    rep = _vcan_run(request, LINK_FLAP)
    text = rep.format_text()
    assert rep.passed, text
    assert rep.samples_withheld > 0 and rep.samples_lost_unexpected == 0 and rep.samples_wrong == 0, text
    assert [c["state"] for c in rep.rig["link_changes"]] == ["down", "up"], text
    adc = next(s for s in rep.daemon_status["sources"] if s["name"] == "adc")
    assert adc["link_downs"] == 1, text
    assert adc["samples_lost"] == rep.samples_withheld + rep.samples_dropped_at_link_down, text


def test_a_link_flap_that_did_not_happen_fails_its_check():
    """check_link_flap can fail: a constructed report (no daemon) of a clean run."""
    from hil.harness import HilReport
    from hil.vm import check_link_flap

    rep = HilReport(scenario="paper", bus="vcan", speedup=1.0, faults="linkdown=2:1")
    rep.daemon_status = {"sources": [{"name": "adc", "frames_lost": 0, "samples_lost": 0, "reopens": 0,
                                      "bus_errors": 0}]}
    rep.adc = {"send_errors": 0}
    rep.samples_sent = rep.samples_in_raw = 1000
    rep.daemon_exit_codes, rep.daemon_starts = [0], 1
    check_link_flap(rep)
    # not down/up, no refused send, nothing withheld, no bus error, no link down counted, no state
    assert len(rep.failures) == 6, rep.failures


def test_frames_dropped_as_the_link_goes_down_are_only_those_just_before_a_refusal():
    """hil.harness.take_link_down_drops: a run of absent slots ending right before a
    refused run is the kernel's (bench/vcan_link_flap.py, docs/hil.md);
    one ending elsewhere, or longer than the bound, stays an unexpected loss."""
    import numpy as np

    from hil.harness import take_link_down_drops

    absent = np.zeros(100, bool)
    absent[37:40] = True   # just before the refusal at 40: the kernel's
    absent[60:62] = True   # before the refusal at 63, with slot 62 delivered: not
    absent[70:90] = True   # 20 before the refusal at 90, over the bound of 10: 10 taken
    assert take_link_down_drops(absent, [40, 63, 90], max_slots=10) == 3 + 10
    assert list(np.flatnonzero(absent)) == [60, 61, *range(70, 80)]
    # a link-flap report with those taken: the daemon must count them lost too
    from hil.harness import HilReport
    from hil.vm import check_link_flap

    rep = HilReport(scenario="paper", bus="vcan", speedup=1.0, faults="linkdown=2:1")
    rep.rig = {"link_changes": [{"state": "down", "rc": 0}, {"state": "up", "rc": 0}]}
    rep.adc = {"send_errors": 3}
    rep.samples_withheld, rep.samples_dropped_at_link_down = 90, 30
    rep.samples_sent, rep.samples_in_raw = 1000, 970
    rep.daemon_exit_codes, rep.daemon_starts = [0], 1
    status = {"name": "adc", "samples_lost": 90, "reopens": 0, "bus_errors": 1, "link_downs": 1, "state": "open"}
    rep.daemon_status = {"sources": [status]}
    check_link_flap(rep)
    assert len(rep.failures) == 1 and "samples lost" in rep.failures[0], rep.failures
    rep.failures, status["samples_lost"] = [], 120
    check_link_flap(rep)
    assert rep.failures == []


def test_hil_paper_over_udp_multicast_in_a_namespace(paper_run):
    require_root()
    require_tool("ip")
    rep = run_hil(HilOptions(scenario="paper", bus="udp_multicast", speedup=3.0, tolerance_db=TOL_DB),
                  run=paper_run)
    _assert_end_to_end(rep)
    ns = rep.rig["netns"]
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert ns not in listed  # the harness removed its namespace


def test_hil_fault_matrix_short(paper_run):
    """Every fault of the matrix with its expected outcome (five daemon runs)."""
    import os

    bus, speedup = ("udp_multicast", 3.0) if os.geteuid() == 0 else ("slcan", 1.0)
    rows, reports = run_matrix(HilOptions(scenario="paper", bus=bus, speedup=speedup, tolerance_db=TOL_DB),
                               short=True, run=paper_run)
    text = format_matrix(rows)
    print(text)
    assert len(rows) == len(fault_matrix(paper_run.scenario.duration_s, short=True)), text
    covered = {e for c in fault_matrix(paper_run.scenario.duration_s, short=True) for e in c.expectations}
    assert covered == {c.name for c in fault_matrix(paper_run.scenario.duration_s)} - {"clean"}
    assert all(r.passed for r in rows), text


def test_unmet_expectations_fail_the_case_on_a_constructed_report():
    """The expectations can fail: a report (constructed here, not from a daemon) of a
    clean run does not show the effects of the faults."""
    from hil.harness import HilReport, SectionReport

    rep = HilReport(scenario="paper", bus="slcan", speedup=1.0, faults="none")
    rep.daemon_status = {"sources": [{"name": "adc", "frames_lost": 0}, {"name": "gps", "malformed": 0}],
                         "pipeline": {"timeline": {"rate_offset_ppm": 3.0, "below_min_rate": False}}}
    rep.adc = {"frames_dropped": 0, "frames_bus_off": 0}
    rep.gps = {"bad_checksums": 0}
    rep.sections = [SectionReport(3, 0, 60.0, 82.0, [0.1], [16.0], [16.1], [-0.1], 10, {}, [], True, -0.1)]
    for case in ("frames-lost", "gps-outage", "bus-off", "clock-200ppm", "bad-nmea-checksums",
                 "adc-below-min-rate", "daemon-killed-restarted"):
        rep.failures.clear()
        check_expectation(case, rep)
        assert any(f.startswith(f"[{case}]") for f in rep.failures), case
    rep.failures.clear()
    check_expectation("clean", rep)
    assert rep.failures == []


def test_roughlog_hil_cli_refuses_bad_faults_and_buses():
    p = subprocess.run([sys.executable, "-m", "edge.cli", "hil", "--faults", "drop=2"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "drop=2" in p.stderr
    p = subprocess.run([sys.executable, "-m", "edge.cli", "hil", "--faults", "frobnicate=1"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "frobnicate" in p.stderr
    p = subprocess.run([sys.executable, "-m", "edge.cli", "hil", "--bus", "virtual", "--json"],
                       capture_output=True, text=True)
    assert p.returncode == 1 and "does not cross processes" in p.stdout


def test_fault_spec_parsing():
    f = HilFaults.parse("drop=0.01,dup=0.02,reorder=0.005,busoff=2:0.5,ppm=200,jitter=0.001,lowrate=8,"
                        "outage=3:4:silent,badcs=0.05,kill=4:7,daemonrate=1000,linkdown=2:1")
    assert f.link_down == (2.0, 1.0) and "CAN interface set down 1 s" in f.describe()
    assert f.adc.drop_prob == 0.01 and f.adc.duplicate_prob == 0.02 and f.adc.reorder_prob == 0.005
    assert (f.adc.bus_off_at_s, f.adc.bus_off_s) == (2.0, 0.5) and f.adc.rate_divisor == 8
    assert f.clock.drift_ppm == 200 and f.clock.jitter_s == 0.001
    assert (f.gps.outage_at_s, f.gps.outage_s, f.gps.outage_mode) == (3.0, 4.0, "silent")
    assert f.gps.bad_checksum_prob == 0.05 and f.kill_at_s == (4.0, 7.0) and f.daemon_rate_hz == 1000
    assert HilFaults.parse(None).none and HilFaults.parse("none").none
    for bad in ("drop", "busoff=2", "outage=-1:3", "badcs=1.5", "x=1"):
        with pytest.raises(ValueError):
            HilFaults.parse(bad)


def test_a_run_written_by_roughlog_sim_loads_back_as_simulated(tmp_path, paper_run):
    """`roughlog hil DIR` plays what `roughlog sim --out DIR` wrote: the same counts and
    NMEA lines (with their times) as the simulation in memory."""
    import numpy as np

    from hil.harness import load_sim_dir
    from sim.run import write_scenario

    write_scenario(paper_run.scenario, tmp_path)
    loaded = load_sim_dir(tmp_path)
    np.testing.assert_array_equal(loaded.counts, paper_run.counts)
    assert loaded.first_counter == paper_run.first_counter
    assert loaded.scale_mps2_per_count == pytest.approx(paper_run.scale_mps2_per_count)
    assert loaded.sample_rate_hz == paper_run.sample_rate_hz
    sim_lines = [(round(x.receive_time_s, 6), x.text, x.fix_index) for x in paper_run.gps.lines]
    got = [(round(x.receive_time_s, 6), x.text, x.fix_index) for x in loaded.gps.lines]
    assert got == sim_lines
    np.testing.assert_allclose(loaded.truth_distance_m, paper_run.truth_distance_m, atol=1e-6)
    np.testing.assert_allclose(loaded.truth_roughness_m, paper_run.truth_roughness_m, rtol=1e-6, atol=1e-15)
    with pytest.raises(ValueError, match="raw.mcap"):
        load_sim_dir(tmp_path / "nowhere")


def test_the_guest_player_refuses_to_run_outside_the_guest(tmp_path):
    """`python -m hil.vm --play DIR` is the guest's entry (hil/vm.py): without a
    directory it prints its usage, and on the host (no ROUGHLOG_IN_GUEST) it refuses."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "ROUGHLOG_IN_GUEST"}
    p = subprocess.run([sys.executable, "-m", "hil.vm"], capture_output=True, text=True, env=env)
    assert p.returncode == 2 and "usage" in p.stderr
    p = subprocess.run([sys.executable, "-m", "hil.vm", "--play", str(tmp_path)], capture_output=True, text=True,
                       env=env)
    assert p.returncode == 2 and "inside the guest" in p.stderr
    assert not (tmp_path / "played.json").exists()
