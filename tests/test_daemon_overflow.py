"""A pipeline that stalls (a fake slowness injected into its input, named so): the ADC reader
is not stalled, the bounded ADC queue overflows, the drops are counted, the sections over them
are flagged queue-overflow, and the watchdog heartbeats stop while the pipeline is stuck."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
import tomllib


from tests.daemon_helpers import SHORT_SCENARIO


def test_stalled_pipeline_overflows_the_queue_flags_sections_and_stops_the_watchdog(tmp_path,
                                                                                     tmp_path_factory):
    from hil.tram import SimulatedTram, load_simulated_run, simulated_config
    from edge.service.daemon import Daemon
    from edge.service.sdnotify import Notifier
    from sim.scenario import Scenario

    scenario = Scenario.from_mapping(tomllib.loads(SHORT_SCENARIO))
    run = load_simulated_run(scenario, tmp_path_factory.getbasetemp() / "simcache")
    tram = SimulatedTram(run, speedup=2.0)
    cfg = simulated_config(scenario, run, tmp_path / "data", tram, None)
    cfg = dataclasses.replace(cfg, queues=dataclasses.replace(cfg.queues, adc_blocks=8))
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(0.1)
    dogs: list[float] = []
    stop_listening = threading.Event()

    def listen():
        while not stop_listening.is_set():
            try:
                if b"WATCHDOG=1" in sock.recv(4096):
                    dogs.append(time.monotonic())
            except socket.timeout:
                pass

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    notifier = Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "400000"})
    daemon = Daemon(cfg, run_id="overflow-test", speedup=2.0, notifier=notifier, source_label="sim",
                    stop_when=lambda: tram.finished)
    stall = {"at": None, "done": False}
    try:
        daemon.start()
        assert daemon.pipeline_built.wait(60)  # built by the pipeline thread after READY
        real_push = daemon.pipeline.push_block

        def fake_stalled_push_block(block):
            # the injected fault: once, 4 s into the run, the pipeline hangs for 2 s
            if not stall["done"] and time.monotonic() - tram.t0 > 4.0:
                stall["done"] = True
                stall["at"] = time.monotonic()
                time.sleep(2.0)
            return real_push(block)

        daemon.pipeline.push_block = fake_stalled_push_block
        tram.start()
        assert daemon.stop_event.wait(60)
        assert daemon.stop()
    finally:
        tram.stop()
        stop_listening.set()
        listener.join(2)
        sock.close()
    st = daemon.status()
    adc = next(s for s in st["sources"] if s["name"] == "adc")
    assert adc["queue_dropped"] > 0 and adc["queue_samples_dropped"] > 0
    assert adc["driver_overflow"] == 0, "the reader itself never stalled"
    assert any("adc queue overflow" in e for e in st["last_errors"])
    flagged = [r for r in daemon.last_records if "queue-overflow" in (r.get("quality") or [])]
    assert flagged and st["sections_overflow"] == len(flagged)
    # a segment over the dropped samples says queue-overflow; those after the gap, while the
    # pre-whitening settles on the new data, say settling (docs/derivation.md, segment checks)
    assert all(r["segments_discarded"].get("queue-overflow", 0) + r["segments_discarded"].get("settling", 0) > 0
               for r in flagged if r["segments_used"] < 10)
    assert len(flagged) < len(daemon.last_records), "only the sections over the gap are flagged"
    # the watchdog went quiet while the pipeline was stuck, and beat at 0.2 s otherwise
    t0 = stall["at"]
    assert not [t for t in dogs if t0 + 0.3 < t < t0 + 1.9]
    assert [t for t in dogs if t > t0 + 2.0]
