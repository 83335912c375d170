"""READY does not wait for the derivation, and nothing the ADC sends meanwhile is lost (issue 21).

The daemon builds its pipeline in the pipeline thread after READY (docs/performance.md,
start-up). Here the real daemon on the simulated tram (the emulated ADC's CAN FD frames on
python-can's virtual bus, the GPS on a pty) has that build held by the test until the
tram has been driving for 1 s (4 s of run), so that its frames pile up in the ADC queue: the start
must still reach READY (the old start built the pipeline before READY and would wait
forever here), no block may be dropped, and the sections must be those the same run gives
offline (`hil.offline.offline_records`, as `roughlog replay` feeds it) - the frames that
arrived while the pipeline was being built are in them, late but whole.
"""

from __future__ import annotations

import math
import socket
import threading
import time
import tomllib

from tests.daemon_helpers import SHORT_SCENARIO

HOLD_S = 1.0  # wall time the build is held for after the tram starts (4 s of run; the ADC queue holds more)
SPEEDUP = 4.0


def test_ready_before_the_pipeline_is_built_and_nothing_lost(tmp_path, tmp_path_factory):
    from edge.service.daemon import Daemon
    from edge.service.sdnotify import Notifier
    from hil.offline import offline_records
    from hil.tram import SimulatedTram, load_simulated_run, simulated_config
    from sim.scenario import Scenario

    scenario = Scenario.from_mapping(tomllib.loads(SHORT_SCENARIO))
    run = load_simulated_run(scenario, tmp_path_factory.getbasetemp() / "simcache")
    tram = SimulatedTram(run, speedup=SPEEDUP)
    cfg = simulated_config(scenario, run, tmp_path / "data", tram, None)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(60)
    daemon = Daemon(cfg, run_id="startup-test", speedup=SPEEDUP, source_label="sim", stop_when=lambda: tram.finished,
                    notifier=Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify")}))
    seen: dict[str, float] = {}
    real_make = daemon._make_pipeline

    def held_make_pipeline(*args):
        # the test's hold on the real build: until READY is out and the tram has driven HOLD_S
        seen["build_called"] = time.monotonic()
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and not (tram.t0 is not None and time.monotonic() > tram.t0 + HOLD_S):
            time.sleep(0.01)
        seen["queued_blocks"] = len(daemon.adc_q)
        pipe = real_make(*args)
        seen["built"] = time.monotonic()
        return pipe

    daemon._make_pipeline = held_make_pipeline  # type: ignore[method-assign]
    started = threading.Event()
    try:
        starter = threading.Thread(target=lambda: (daemon.start(), started.set()), daemon=True)
        starter.start()
        while not sock.recv(4096).startswith(b"READY=1"):
            pass
        seen["ready"] = time.monotonic()
        assert started.wait(30), "start() did not return after READY"
        assert daemon.pipeline is None and not daemon.pipeline_built.is_set(), "the build is held: not built yet"
        tram.start()
        assert daemon.pipeline_built.wait(60)
        assert daemon.stop_event.wait(120)
        assert daemon.stop()
    finally:
        tram.stop()
        sock.close()
    assert seen["ready"] < seen["built"]
    assert seen["queued_blocks"] > 0, "frames did wait for the pipeline"
    st = daemon.status()
    adc = next(s for s in st["sources"] if s["name"] == "adc")
    assert adc["queue_dropped"] == 0 and adc["frames_lost"] == 0
    assert not st["last_errors"], st["last_errors"]
    live = sorted(daemon.last_records, key=lambda r: (r["section"], r.get("channel", 0)))
    ideal = offline_records(run)
    assert len(ideal) >= 10
    assert [(r["section"], r["segments_used"]) for r in live] == [(r["section"], r["segments_used"]) for r in ideal]
    worst = 0.0
    for a, b in zip(live, ideal):
        for la, lb in zip(a["levels_db"], b["levels_db"]):
            assert (la is None) == (lb is None), a["section"]
            if la is not None and math.isfinite(la) and math.isfinite(lb):
                worst = max(worst, abs(la - lb))
    # live reception jitters (the pty, the bus, a loaded machine: 0.108 dB seen at load 9 at
    # 4x); a lost or mangled block would move a band by dB, or change segments_used above
    assert worst <= 0.25, f"bands moved by up to {worst:.3f} dB against the offline derivation"
