"""The daemon on the serial ADC: the emulated serial ADC (`hil.emulators.EmulatedSerialAdc`, the
drivers' serial encoder) writes a simulated run's counts to a real pty at real time, the emulated GPS its NMEA to another; sections come out, the raw file
has every sample in order."""

from __future__ import annotations

import time
import tomllib

import numpy as np

from edge.formats import rawlog
from tests.daemon_helpers import SHORT_SCENARIO


def test_serial_adc_on_a_pty(tmp_path, tmp_path_factory):
    from hil.tram import load_simulated_run
    from edge.service.config import config_from_mapping
    from edge.service.daemon import Daemon
    from hil.emulators import EmulatedGps, EmulatedSerialAdc
    from hil.ptypair import PtyPair
    from sim.scenario import Scenario

    run = load_simulated_run(Scenario.from_mapping(tomllib.loads(SHORT_SCENARIO)),
                             tmp_path_factory.getbasetemp() / "simcache")
    adc_pty, gps_pty = PtyPair(), PtyPair()
    n_play = int(8.0 * run.sample_rate_hz)  # 8 s of run: 120 m, 5 whole sections
    cfg = config_from_mapping({
        "vehicle": {"id": "serial-tram"},
        "sources": {"adc": {"kind": "serial", "sample_rate_hz": run.sample_rate_hz,
                            "serial": {"port": adc_pty.slave_path, "baud": 921600}},
                    "gps": {"port": gps_pty.slave_path}},
        "channels": [{"id": 0, "axle_box": "1L", "side": "left"}],
        "storage": {"data_dir": str(tmp_path / "data")}, "status": {"socket": str(tmp_path / "s.sock")}})
    # the emulated serial ADC: the drivers' encoder, paced on the ADC's own schedule
    adc = EmulatedSerialAdc(adc_pty, run.counts[:n_play], run.sample_rate_hz, run.scale_mps2_per_count,
                            slots_per_frame=50)
    gps = EmulatedGps.from_run(gps_pty, run)
    daemon = Daemon(cfg, run_id="serial-test")
    try:
        daemon.start()
        t0 = time.monotonic()
        adc.start(t0)
        gps.start(t0)
        assert adc.wait(30) and adc.error is None
        time.sleep(3.0)  # the last fixes and sections come through
        st = daemon.status()
        assert daemon.stop()
    finally:
        adc.stop()
        gps.stop()
        adc_pty.close()
        gps_pty.close()
    assert adc.counters.samples_sent == n_play and adc.counters.send_errors == 0
    src = next(s for s in st["sources"] if s["name"] == "adc")
    assert src["kind"] == "serial" and src["crc_errors"] == 0 and src["samples_lost"] == 0
    assert st["sections_done"] >= 4, st
    firsts, total = [], 0
    for p in sorted((tmp_path / "data" / "raw").glob("*.mcap")):
        for item in rawlog.RawReader(p):
            if isinstance(item, rawlog.AccelBlock):
                firsts.append(item.first_counter)
                assert np.array_equal(item.counts, run.counts[item.first_counter:item.first_counter + item.n_samples])
                total += item.n_samples
    assert firsts[0] == 0 and total == n_play
