"""The derivation offline on a simulated run, with the receive times the HIL's live run had or any others.

    records = offline_records(run)                              # the simulator's own receive times
    records = offline_records(run, adc_delay_s=d_adc, gps_delay_s=d_gps)   # with receive jitter

The same samples and the same NMEA sentences as the emulators send (`sim.run.SimRun`:
counts in blocks of `acquisition.block_samples`, the lines of `run.gps`), fed in
order of reception to `edge.pipeline.Pipeline` exactly as `roughlog replay` feeds a
raw recording, with the daemon's configuration (the scenario's vehicle-track
parameters). The HIL report's "offline" figure (`hil.harness`) and the jitter
tests (tests/test_timing.py) use it: positions that do not depend on the host's
timing give the same bands whatever the delays (docs/timing.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sim.run import MONOTONIC_BASE_S

#: A delay function: the ideal receive times (s, run clock) of the blocks or lines → extra delay (s, ≥ 0).
Delay = Callable[[np.ndarray], np.ndarray]


def reception(run: Any, adc_delay_s: Delay | None = None, gps_delay_s: Delay | None = None,
              block_samples: int | None = None) -> list[tuple[float, str, Any]]:
    """The run's blocks and NMEA lines as ``(receive time s, "block" | "nmea", item)``, in
    order of reception. Block k (counters [k n, (k + 1) n)) is received when its last
    sample is taken (the scenario's acquisition latency added), a line when the
    simulator says (`sim.gps`), each plus its delay; a delay never reorders a stream
    (a late item holds back the ones after it, as a stalled reader does)."""
    from drivers.types import SampleBlock

    acq = run.scenario.acquisition
    n = int(block_samples or acq.block_samples)
    fs = float(run.true_sample_rate_hz)
    counts = np.asarray(run.counts)
    k_end = np.arange(n, counts.shape[0] + 1, n)
    t_blk = (k_end - 1) / fs + acq.latency_s
    if adc_delay_s is not None:
        t_blk = np.maximum.accumulate(t_blk + np.asarray(adc_delay_s(t_blk), np.float64))
    lines = list(run.gps.lines)
    t_nmea = np.array([float(x.receive_time_s) for x in lines])
    if gps_delay_s is not None and t_nmea.size:
        t_nmea = np.maximum.accumulate(t_nmea + np.asarray(gps_delay_s(t_nmea), np.float64))
    scale = float(run.scale_mps2_per_count)
    out: list[tuple[float, str, Any]] = []
    for j, k in enumerate(k_end):
        c0 = int(run.first_counter) + int(k) - n
        out.append((float(t_blk[j]), "block", SampleBlock(c0, counts[k - n:k], np.ones(n, bool),
                                                         MONOTONIC_BASE_S + float(t_blk[j]), scale,
                                                         float(run.sample_rate_hz))))
    out += [(float(t), "nmea", line.text) for t, line in zip(t_nmea, lines)]
    # stable: a block and a line received at the same instant keep the simulator's order
    out.sort(key=lambda x: x[0])
    return out


def offline_records(run: Any, adc_delay_s: Delay | None = None, gps_delay_s: Delay | None = None,
                    block_samples: int | None = None) -> list[dict]:
    """Summary records of `run` through `edge.pipeline.Pipeline` (see `reception`)."""
    from dataclasses import replace

    from edge.core.derivation import DerivationConfig
    from edge.core.pipeline import Pipeline, PipelineConfig, PipelineMeta

    sc = run.scenario
    config = PipelineConfig(derivation=replace(DerivationConfig(), vehicle_track=sc.vehicle_track))
    pipe = Pipeline(PipelineMeta(vehicle_id=sc.run.vehicle_id, sensor_id=sc.run.sensor_id, run_id="offline"),
                    float(run.sample_rate_hz), int(np.asarray(run.counts).shape[1]), config)
    records: list[dict] = []
    for t, kind, item in reception(run, adc_delay_s, gps_delay_s, block_samples):
        if kind == "block":
            records += pipe.push_block(item)
        else:
            records += pipe.push_nmea(item, MONOTONIC_BASE_S + t)
    records += pipe.flush()
    return records


__all__ = ["Delay", "offline_records", "reception"]
