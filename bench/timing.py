"""The timing error budget (docs/timing.md): what receive jitter, a constant latency and
a position error from block to block cost in dB, at the 0.1 m corrugation's neighbours.

    python bench/timing.py            # the paper's run lengthened to 72.5 m of roughness, 10 m/s

1. The pipeline (`hil.offline`) on the same samples and sentences, with the simulator's
   receive times and with the receive jitter of tests/test_timing.py: the samples' UTC
   (the positions' time base) against the ideal run's, and the band differences.
2. A constant extra GPS latency (not observable from the streams): the band differences.
3. The derivation alone (`edge.derivation.derive_sections`) with the true positions and
   with a random position step at every 50 ms block (what a timeline that refits its
   clock block by block does): the band differences per step size.

Bands are compared in the sections lying wholly on the rough rail. Prints the load
average beside, as the machine is shared.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/timing.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.timing", *sys.argv[1:]])

ROUGH_M = 72.5
NEIGHBOURS_M = (0.125, 0.08, 0.063)


def _rough_sections(records, rough):
    return [r for r in records if rough[0] <= r["chainage_start_m"] and r["chainage_end_m"] <= rough[1]
            and r["levels_db"][0] is not None]


def _diff(a_recs, b_recs, rough):
    """(worst |difference| over all bands, worst per neighbour band), dB."""
    a, b = _rough_sections(a_recs, rough), _rough_sections(b_recs, rough)
    bands = a[0]["bands_m"]
    d = np.array([[abs(x - y) for x, y in zip(ra["levels_db"], rb["levels_db"])] for ra, rb in zip(a, b)])
    per = {lam: float(np.max(d[:, bands.index(lam)])) for lam in NEIGHBOURS_M}
    return float(np.max(d)), per


def _fmt(worst, per):
    return f"worst {worst:.3f} dB; " + ", ".join(f"{lam:g} m {v:.3f} dB" for lam, v in per.items())


def main() -> int:
    from edge.derivation import DerivationConfig, derive_sections
    from hil.harness import load_run_scenario
    from hil.offline import offline_records, reception
    from sim.run import MONOTONIC_BASE_S, simulate_scenario

    t0 = time.monotonic()
    sc = load_run_scenario("paper", ROUGH_M)
    run = simulate_scenario(sc)
    v = float(sc.speed.speed_mps)
    lead_m = sc.simulation.lead_in_s * v
    rough = (lead_m, lead_m + ROUGH_M)
    print(f"paper run, {ROUGH_M:g} m of roughness at {v:g} m/s, sections on it: {rough[0]:g}-{rough[1]:g} m; "
          f"load average {os.getloadavg()[0]:.2f}")
    ideal = offline_records(run)

    # 1. the receive jitter of tests/test_timing.py
    rng = np.random.default_rng(22)
    stall = (8.2, 8.7)

    def held(t, d):
        inside = (t + d >= stall[0]) & (t + d < stall[1])
        return np.where(inside, stall[1] - t + rng.uniform(0, 0.002, t.size), d)

    def adc_delay(t):
        d = 0.0003 + rng.exponential(0.003, t.size)
        d += (rng.random(t.size) < 0.2) * rng.uniform(0.01, 0.05, t.size)
        d += ((t % 1.3) < 0.15) * rng.uniform(0.02, 0.06, t.size)
        return held(t, d)

    def gps_delay(t):
        d = rng.exponential(0.001, t.size) + (rng.random(t.size) < 0.16) * rng.uniform(0.005, 0.03, t.size)
        d[np.searchsorted(t, 10.0)] += 0.2
        return held(t, d)

    from drivers.nmea import NmeaParser
    from edge.timeline import Timeline

    def utc_of(items):
        tl, p, out = Timeline(nominal_rate_hz=float(run.sample_rate_hz)), NmeaParser(), []
        for t, kind, it in items:
            if kind == "block":
                tl.push_block(it)
            else:
                for f in p.push(it.encode(), MONOTONIC_BASE_S + t):
                    tl.push_fix(f)
            out += tl.pop()
        for f in p.flush():
            tl.push_fix(f)
        out += tl.pop(force=True)
        return np.concatenate([o.utc_s for o in out]), tl.status()

    u0, _ = utc_of(reception(run))
    rng = np.random.default_rng(22)
    u1, st = utc_of(reception(run, adc_delay, gps_delay))
    du = (u1 - u0)[int(1.0 * run.sample_rate_hz):]
    print(f"jitter: samples' UTC against the ideal run's after the first second: mean {np.mean(du) * 1e3:+.3f} ms, "
          f"range {np.ptp(du) * 1e3:.3f} ms = {np.ptp(du) * v * 1e3:.2f} mm at {v:g} m/s, largest change from one "
          f"sample to the next {np.max(np.abs(np.diff(du))) * 1e6:.3f} us; status mapping uncertainty "
          f"{st['mapping_uncertainty_ms']:.3f} ms, clock steps {st['clock_steps']}")
    rng = np.random.default_rng(22)
    print("jitter: bands against the ideal run: " + _fmt(*_diff(ideal, offline_records(run, adc_delay, gps_delay), rough)))

    # 2. a constant extra GPS latency: a constant shift of the positions
    for lat_ms in (1.0, 5.0, 10.0):
        recs = offline_records(run, gps_delay_s=lambda t, s=lat_ms * 1e-3: np.full(t.shape, s))
        print(f"constant GPS latency +{lat_ms:g} ms (positions {lat_ms * v / 10:.1f} cm behind): "
              + _fmt(*_diff(ideal, recs, rough)))

    # 3. the derivation alone: a random position step at every 50 ms block
    fs = float(run.sample_rate_hz)
    accel = np.asarray(run.counts, np.float64) * float(run.scale_mps2_per_count)
    pos = v * np.arange(accel.shape[0]) / fs
    cfg = DerivationConfig(vehicle_track=sc.vehicle_track)
    base = [s.record() for s in derive_sections(accel, fs, pos, config=cfg)]
    blk = int(0.05 * fs)
    for step_mm in (0.1, 0.3, 1.0, 3.0):
        steps = np.repeat(np.random.default_rng(5).normal(0, step_mm * 1e-3, accel.shape[0] // blk + 1), blk)
        jumped = [s.record() for s in derive_sections(accel, fs, pos + steps[:pos.size], config=cfg)]
        print(f"position steps of {step_mm:g} mm rms at every 50 ms block ({step_mm / v:.2f} ms at {v:g} m/s): "
              + _fmt(*_diff(base, jumped, rough)))
    print(f"({time.monotonic() - t0:.0f} s; load average {os.getloadavg()[0]:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
