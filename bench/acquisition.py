"""The acquisition-chain table (docs/results.md): the ADC's anti-alias filter, compensated or not.

For each sample rate (1340, 2048, 5120, 10000 Hz) and constant speed (5, 13.4, 20 m/s)
the paper's roughness (ISO 3095 + 0.1 m corrugation, 30.5 m, seed of sim/) is simulated
twice with the same seed: through the simulated ADC's anti-alias filter (sim/sensor.py:
Butterworth order 4 at 0.4 f_s, digital) and with no filter (anti_alias_order = 0, the
reference). Both are replayed with the real `edge.commands.replay.replay_files`; the
22 m section from 5 m after the lead-in is compared band by band:

  raw:  filtered, not compensated, minus the reference (dB): what the filter does to the bands;
  comp: filtered and compensated (edge.core.acquisition, the filter the recording states)
        minus the reference: the error left, over the bands it reports;
  truth: the compensated levels minus the true profile's (same segments and Welch).

Prints one line per case: the worst |error| over the reported bands and which band, the
bands reported with and without the filter, and the load average.
Run: python bench/acquisition.py [--rates 1340,2048] [--speeds 13.4]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/acquisition.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.acquisition", *sys.argv[1:]])

from edge.commands.replay import replay_files
from edge.core.pipeline import PipelineConfig
from edge.depot.compare import truth_levels_db
from sim.run import read_truth_csv, write_scenario
from sim.scenario import Scenario

LEAD_IN_S = 4.5  # the pre-whitening settles in the silent lead-in


def scenario(fs: float, v: float, order: int) -> Scenario:
    return Scenario.from_mapping({"roughness": {"length_m": 30.5}, "speed": {"profile": "constant", "speed_mps": v},
                                  "acquisition": {"sample_rate_hz": fs, "anti_alias_order": order},
                                  "simulation": {"lead_in_s": LEAD_IN_S}})


def section0(raw: str, origin: float, compensate: bool) -> dict:
    cfg = PipelineConfig(section_origin_m=origin)
    recs = replay_files([raw], cfg) if compensate else _uncompensated(raw, cfg)
    return next(r for r in recs if r["section"] == 0)


def _uncompensated(raw: str, cfg: PipelineConfig) -> list[dict]:
    # the replay's loop with no anti-alias filter known: the derivation as it was before
    from edge.core.pipeline import Pipeline, PipelineMeta
    from edge.formats import rawlog

    out: list[dict] = []
    pipe = None
    for item in rawlog.RawReader(raw):
        if isinstance(item, rawlog.RunMetadata):
            pipe = Pipeline(PipelineMeta.from_run_metadata(item), item.sample_rate_hz, item.n_channels, cfg)
        elif isinstance(item, rawlog.AccelBlock):
            out += pipe.push_block(item.to_sample_block())
        elif isinstance(item, rawlog.NmeaMessage):
            out += pipe.push_nmea(item.text, item.receive_monotonic_ns * 1e-9)
    return out + pipe.flush()


def worst(a: dict, b: dict) -> tuple[float | None, float | None, int]:
    """Worst |a - b| over the bands both report, its band [m], and the bands a reports."""
    best = (None, None)
    n = 0
    for band, x, y in zip(a["bands_m"], a["levels_db"], b["levels_db"]):
        if x is None:
            continue
        n += 1
        if y is None:
            continue
        e = x - y
        if best[0] is None or abs(e) > abs(best[0]):
            best = (e, band)
    return best[0], best[1], n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="1340,2048,5120,10000")
    ap.add_argument("--speeds", default="5,13.4,20")
    args = ap.parse_args()
    rates = [float(x) for x in args.rates.split(",")]
    speeds = [float(x) for x in args.speeds.split(",")]
    print(f"acquisition chain: Butterworth order 4 at 0.4 f_s (digital) vs no filter, same seed; "
          f"22 m section; load {os.getloadavg()[0]:.1f}")
    print(f"{'f_s Hz':>7} {'v m/s':>5}  {'raw worst dB':>15}  {'comp worst dB':>15}  {'vs truth dB':>15}  "
          f"{'bands ref/comp':>14}")
    with tempfile.TemporaryDirectory() as tmp:
        for fs in rates:
            for v in speeds:
                t0 = time.perf_counter()
                runs = {}
                for order in (4, 0):
                    d = os.path.join(tmp, f"{fs:g}-{v:g}-{order}")
                    rep = write_scenario(scenario(fs, v, order), d)
                    runs[order] = (os.path.join(d, "raw.mcap"), rep["lead_in_m"] + 5.0, os.path.join(d, "truth.csv"))
                raw4, origin, truth_csv = runs[4]
                ref = section0(runs[0][0], origin, compensate=False)
                unc = section0(raw4, origin, compensate=False)
                comp = section0(raw4, origin, compensate=True)
                dist, z = read_truth_csv(truth_csv)
                tl, _ = truth_levels_db(dist, z, comp["chainage_start_m"], comp["chainage_end_m"], comp["bands_m"])
                truth = {"levels_db": [float(x) if math.isfinite(x) else None for x in tl]}
                ru, bu, _ = worst(unc, ref)
                rc, bc, nc = worst(comp, ref)
                rt, bt, _ = worst(comp, truth)
                _, _, nref = worst(ref, ref)

                def fmt(e, b):
                    return "-" if e is None else f"{e:+.2f} @{b * 1000:g}mm"

                print(f"{fs:>7g} {v:>5g}  {fmt(ru, bu):>15}  {fmt(rc, bc):>15}  {fmt(rt, bt):>15}  "
                      f"{nref:>6}/{nc:<7} ({time.perf_counter() - t0:.0f} s, load {os.getloadavg()[0]:.1f})",
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
