"""The track and the wheel from the data on a service day (issue 15, docs/calibration.md).

``python bench/calibration.py DIR`` reads a day written by ``roughlog sim service-day
--out DIR`` from its files alone (as bench/day_error.py: each pass's raw MCAP, its
speed profile as ideal positions, rail.csv, wheel.csv, track.json), derives every pass
with Table 2 everywhere and the calibration payload on (``DerivationConfig(
calibration_data=True, wheel_circumference_m=C)``), calibrates (``edge.depot.
calibration.calibrate``: stretches, fitted track, the wheel), re-compensates
(``calibrate_records``) and prints:

* per stretch found: its span, method, fitted k' and P2 against the truth of the
  stretch that holds most of it;
* per kind of track, per band: the error of the calibrated rail level (per section, the
  mean square over the passes, as `roughlog aggregate` makes it) against the rail's
  truth, the share of sections reporting the band, and today's error beside it;
* the wheel's band levels against its truth (wheel.csv) where the truth is within 10 dB
  of the rail's;
* the depot's fit cost per 1,000 passes.

``--passes K`` uses the first K passes; ``--only-pass N`` one pass (the one-speed case).
``python bench/calibration.py --vehicle`` measures the vehicle-side cost: 4 ch x 10 kHz,
120 s at 10 m/s, CPU of the derivation with and without the payload (interleaved
rounds, best and median), its CPU share of one core and the ratio.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/calibration.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.calibration", *sys.argv[1:]])

import numpy as np

MARGIN_M = 12.0


def _kind_of(lo: float, hi: float, track: dict) -> str | None:
    for st in track["stretches"]:
        if st["start_m"] <= lo - MARGIN_M and hi + MARGIN_M <= st["end_m"]:
            return st["kind"]
    return None


def _wheel_truth_levels(path: str, bands_m) -> np.ndarray:
    """Band levels [dB re 1 um] of one wheel revolution from wheel.csv: harmonic mean squares summed per band."""
    from edge.core.bands import band_edges, exact_centres_cpm, level_db

    d = np.loadtxt(path, delimiter=",", skiprows=1)
    x, w = d[:, 0], d[:, 1]
    if x.size > 1 and abs(w[-1] - w[0]) < 1e-15 and abs(x[-1] - x[0] - round(x[-1] - x[0], 6)) < 1e-9:
        w = w[:-1]
    circ = float(x[-1] - x[0] + (x[1] - x[0])) if w.size < x.size else float(x[-1] - x[0])
    c = np.fft.rfft(w - w.mean()) / w.size
    n = np.arange(c.size)
    ms = 2 * np.abs(c) ** 2
    kh = n / circ
    lo, hi = band_edges(exact_centres_cpm(np.asarray(bands_m, float)))
    return level_db(np.array([ms[(kh >= a) & (kh < b)].sum() for a, b in zip(lo, hi)]))


def pass_signal(path: str) -> tuple[np.ndarray, float]:
    """(channel-0 acceleration [m/s^2] in counter order, nominal rate) of a raw file (as bench/day_error.py)."""
    from edge.formats import rawlog

    blocks = []
    fs = None
    for item in rawlog.RawReader(path):
        if isinstance(item, rawlog.AccelBlock):
            blocks.append((item.first_counter, item.acceleration_mps2()[:, 0]))
            fs = item.sample_rate_hz
    blocks.sort(key=lambda b: b[0])
    return np.concatenate([b[1] for b in blocks]), float(fs)


def day(args) -> int:
    from edge.core.derivation import DerivationConfig, derive_sections
    from edge.core.params import VehicleTrack
    from edge.depot.calibration import FitConfig, calibrate, calibrate_records, combine_passes, p2_frequency_hz
    from edge.depot.compare import truth_levels_db
    from sim.run import read_truth_csv
    from sim.speed import SpeedTable

    print("load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    with open(os.path.join(args.dir, "day.json"), encoding="utf-8") as f:
        man = json.load(f)
    with open(os.path.join(args.dir, man["track"]), encoding="utf-8") as f:
        track = json.load(f)
    rx, rr = read_truth_csv(os.path.join(args.dir, man["rail"]))
    circ = float(man["wheel_circumference_m"])
    passes = man["passes"]
    if args.only_pass is not None:
        passes = [p for p in passes if p["pass"] == args.only_pass]
    elif args.passes:
        passes = passes[: args.passes]
    spacing = float(args.axle_spacing) if args.axle_spacing is not None else 0.0
    cfg = DerivationConfig(calibration_data=True, wheel_circumference_m=circ,
                           axle_spacing_m=spacing if (spacing and args.derive_coupled) else None)
    recs = []
    t0 = time.process_time()
    cache = None
    if args.records:
        cache = args.records
        if os.path.exists(cache):
            with open(cache, encoding="utf-8") as f:
                allr = [json.loads(line) for line in f if line.strip()]
            want = {f"pass-{p['pass']:02d}" for p in passes}
            recs = [r for r in allr if r["run_id"] in want]
            passes_done = {r["run_id"] for r in recs}
            passes = [p for p in passes if f"pass-{p['pass']:02d}" in passes_done] + \
                [p for p in passes if f"pass-{p['pass']:02d}" not in passes_done]
    done = {r["run_id"] for r in recs}
    for p in passes:
        if f"pass-{p['pass']:02d}" in done:
            continue
        acc, fs = pass_signal(os.path.join(args.dir, p["raw"]))
        sp = SpeedTable(points=tuple(tuple(x) for x in p["speed_points"]), against="time")
        s = np.asarray(sp.state(np.arange(len(acc)) / fs)[0], float)
        d = p["direction"]
        for sec in derive_sections(acc, fs, s, cfg):
            a = p["start_chainage_m"] + d * sec.chainage_start_m
            b = p["start_chainage_m"] + d * sec.chainage_end_m
            lo, hi = min(a, b), max(a, b)
            rec = sec.record(run_id=f"pass-{p['pass']:02d}", sensor_id="1L", chainage_ref="route",
                             direction="increasing" if d > 0 else "decreasing")
            # the section's span on the route (the grid is per pass: out and back differ by 2 m)
            rec.update(chainage_start_m=lo, chainage_end_m=hi, section=round(lo * 10))
            recs.append(rec)
    t_derive = time.process_time() - t0
    if cache is not None and len(done) < len(passes):   # passes derived here: add them
        with open(cache, "w", encoding="utf-8") as f:
            for r in recs:
                f.write(json.dumps(r) + "\n")
    if args.today_only:
        return today(recs, rx, rr, track, cfg)
    t1 = time.process_time()
    out, _ = calibrate(recs, config=FitConfig(axle_spacing_m=spacing))
    t_fit = time.process_time() - t1
    # as roughlog aggregate: the rail without the wheel published where the average over
    # the section's passes is sure enough (combine_passes, by the span as below)
    cal = combine_passes(calibrate_records(recs, out))
    t_all = time.process_time() - t1
    if args.dump:
        with open(args.dump, "w", encoding="utf-8") as f:
            for r in out + cal:
                f.write(json.dumps(r) + "\n")
    print(f"{len(passes)} passes, {len(recs)} section records derived in {t_derive:.1f} s cpu "
          f"(DerivationConfig(calibration_data=True, wheel_circumference_m={circ:.4f}"
          f"{f', axle_spacing_m={spacing}' if cfg.axle_spacing_m else ''}), Table 2 everywhere); "
          f"fit: {'coupled H, axle spacing %.2f m' % spacing if spacing else 'single-wheel H'}")
    print(f"depot: calibrate {t_fit:.1f} s cpu, + re-compensation {t_all - t_fit:.1f} s: "
          f"{1000 * t_all / max(len(passes), 1):.0f} s cpu per 1,000 passes of this length "
          f"({sum(abs(p['end_chainage_m'] - p['start_chainage_m']) for p in passes) / max(len(passes), 1):.0f} m each)")
    print("stretch                     method       k' fit   k' true   err    P2 fit  P2 true   err   passes flags")
    for st in (o for o in out if o["kind"] == "stretch"):
        mid = 0.5 * (st["chainage_start_m"] + st["chainage_end_m"])
        best = max(track["stretches"], key=lambda t: min(t["end_m"], st["chainage_end_m"])
                   - max(t["start_m"], st["chainage_start_m"]))
        tt = VehicleTrack(foundation_stiffness_n_per_m2=best["foundation_stiffness_n_per_m2"],
                          foundation_damping_ns_per_m2=best["foundation_damping_ns_per_m2"])
        p2t = p2_frequency_hz(tt)
        kf = st["track"]["foundation_stiffness_n_per_m2"]
        print(f"{st['chainage_start_m']:6.0f}-{st['chainage_end_m']:6.0f} m ({best['kind']:7s}) {st['method']:11s} "
              f"{kf / 1e6:7.1f} {tt.foundation_stiffness_n_per_m2 / 1e6:8.1f} {100 * (kf / tt.foundation_stiffness_n_per_m2 - 1):+6.1f}% "
              f"{st['p2_hz']:7.1f} {p2t:7.1f} {100 * (st['p2_hz'] / p2t - 1):+6.1f}%  {st['n_passes']:4d}  "
              f"{' '.join(st['flags'])} (mid {mid:.0f} m, sigma k' {100 * st['sigma_rel'].get('foundation_stiffness_n_per_m2', 0):.1f} %)")
    # per section span: mean square over the passes
    spans: dict[tuple, list[dict]] = {}
    for c in cal:
        spans.setdefault((round(c["chainage_start_m"], 3), round(c["chainage_end_m"], 3)), []).append(c)
    bands = np.array(cal[0]["bands_m"])

    def msavg(rows, key):
        lv = np.array([[np.nan if v is None else v for v in r[key]] for r in rows], float)
        with np.errstate(all="ignore"):
            return 10 * np.log10(np.nanmean(10 ** (lv / 10), axis=0))

    per_kind: dict[str, dict[str, list]] = {}
    rail_truth_all = []
    for (lo, hi), rows in sorted(spans.items()):
        kind = _kind_of(lo, hi, track)
        if kind is None:
            continue
        truth, n = truth_levels_db(rx, rr, lo, hi, bands, cfg.segment_length_m, cfg.segment_overlap)
        if n == 0:
            continue
        rail_truth_all.append(truth)
        k = per_kind.setdefault(kind, {"cal": [], "today": []})
        k["cal"].append(msavg(rows, "levels_db") - truth)
        k["today"].append(msavg(rows, "levels_uncalibrated_db") - truth)
    print("per kind and band: calibrated rail (wheel removed) - rail truth, per section the mean square "
          "over its passes; share of sections reporting; today's error (Table 2, nothing removed) beside")
    print("kind     band_m  cal_mean  cal_rms  cal_max  reported  today_mean  today_max")
    for kind in ("street", "ballast", "slab"):
        if kind not in per_kind:
            print(f"{kind:8s} no section inside one stretch")
            continue
        ec = np.array(per_kind[kind]["cal"])
        et = np.array(per_kind[kind]["today"])
        n_rep = 0
        worst = 0.0
        for j, b in enumerate(bands):
            col = ec[:, j][np.isfinite(ec[:, j])]
            tcol = et[:, j][np.isfinite(et[:, j])]
            share = col.size / ec.shape[0]
            n_rep += col.size
            cm = f"{np.mean(col):+7.2f}  {np.sqrt(np.mean(col ** 2)):6.2f}  {np.max(np.abs(col)):6.2f}" if col.size \
                else "     --      --      --"
            if col.size:
                worst = max(worst, float(np.max(np.abs(col))))
            tm = f"{np.mean(tcol):+8.2f}  {np.max(np.abs(tcol)):8.2f}" if tcol.size else "      --        --"
            print(f"{kind:8s} {b:7.4f}  {cm}  {100 * share:6.0f} %  {tm}")
        print(f"{kind:8s} calibrated: worst |error| {worst:.2f} dB, {100 * n_rep / ec.size:.0f} % of band x section "
              f"reported, {ec.shape[0]} sections; today worst |mean| "
              f"{np.nanmax(np.abs(np.nanmean(et, axis=0))):.2f} dB")
    wheels = [o for o in out if o["kind"] == "wheel"]
    if wheels and rail_truth_all:
        wt = _wheel_truth_levels(os.path.join(args.dir, man["wheel"]), bands)
        rail = 10 * np.log10(np.mean(10 ** (np.array(rail_truth_all) / 10), axis=0))
        wl = np.array([np.nan if v is None else v for v in wheels[0]["levels_db"]])
        print("wheel (sensor 1L): band_m  truth  rail  estimate  error   (within 10 dB of the rail: *)")
        for j, b in enumerate(bands):
            star = "*" if wt[j] >= rail[j] - 10 else " "
            est = f"{wl[j]:7.1f}  {wl[j] - wt[j]:+5.1f}" if math.isfinite(wl[j]) else "     --     --"
            print(f"wheel {b:7.4f} {wt[j]:6.1f} {rail[j]:6.1f} {est} {star}")
        near = wt >= rail - 10
        ok = near & np.isfinite(wl)
        print(f"wheel: {int(near.sum())} bands within 10 dB of the rail, {int(ok.sum())} estimated, worst |error| "
              f"{np.max(np.abs(wl[ok] - wt[ok])) if ok.any() else float('nan'):.2f} dB")
    return 0


def today(recs, rx, rr, track, cfg) -> int:
    """Today's error (the derivation's levels against the rail's truth, nothing calibrated or
    removed) per kind of track and band: per section span the mean square over its passes."""
    from edge.depot.compare import truth_levels_db

    print(f"today's derivation ({'coupled H, axle spacing %.2f m' % cfg.axle_spacing_m if cfg.axle_spacing_m else 'single-wheel H'}, "
          "Table 2 everywhere), levels - rail truth, per section the mean square over its passes:")
    spans: dict[tuple, list[dict]] = {}
    for r in recs:
        spans.setdefault((round(r["chainage_start_m"], 3), round(r["chainage_end_m"], 3)), []).append(r)
    bands = np.array(recs[0]["bands_m"])
    per_kind: dict[str, list] = {}
    for (lo, hi), rows in sorted(spans.items()):
        kind = _kind_of(lo, hi, track)
        if kind is None:
            continue
        truth, n = truth_levels_db(rx, rr, lo, hi, bands, cfg.segment_length_m, cfg.segment_overlap)
        if n == 0:
            continue
        lv = np.array([[np.nan if v is None else v for v in r["levels_db"]] for r in rows], float)
        with np.errstate(all="ignore"):
            per_kind.setdefault(kind, []).append(10 * np.log10(np.nanmean(10 ** (lv / 10), axis=0)) - truth)
    print("kind     " + " ".join(f"{b:6.3f}" for b in bands))
    for kind in ("street", "ballast", "slab"):
        if kind in per_kind:
            e = np.array(per_kind[kind])
            with np.errstate(all="ignore"):
                print(f"{kind:8s} " + " ".join(f"{v:+6.2f}" for v in np.nanmean(e, axis=0)))
    return 0


def vehicle(args) -> int:
    from edge.core.derivation import DerivationConfig, SectionDeriver
    from sim.freqdomain import constant_speed_record, random_profile

    print("load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    fs, v, dur = 10000.0, 10.0, args.seconds
    x, r = random_profile(length_m=v * dur, dx_m=0.001, seed=7)
    rec = constant_speed_record(x, r, v, fs, pad_m=2.0, n_channels=4)
    n = int(dur * fs)
    acc, pos = rec.accel_mps2[:n], rec.position_m[:n]
    cfgs = {"today (inverse)": DerivationConfig(),
            "with calibration payload + wheel": DerivationConfig(calibration_data=True, wheel_circumference_m=2.89)}
    times: dict[str, list[float]] = {k: [] for k in cfgs}
    for _ in range(args.rounds):
        for name, cfg in cfgs.items():
            d = SectionDeriver(fs, cfg, 4)
            t0 = time.process_time()
            out = []
            for i in range(0, n, 1000):  # 100 ms blocks
                out += d.feed(acc[i:i + 1000], pos[i:i + 1000])
            out += d.flush()
            for s in out:
                json.dumps(s.record())
            times[name].append(time.process_time() - t0)
    base = min(times["today (inverse)"])
    for name, ts in times.items():
        best, med = min(ts), float(np.median(ts))
        print(f"vehicle [{name}]: {dur:.0f} s of 4 ch x 10000 Hz at {v:.0f} m/s in {best:.2f} s CPU (best of "
              f"{len(ts)}; median {med:.2f} s) = {100 * best / dur:.2f} % of one core (median {100 * med / dur:.2f} %)")
    cal = min(times["with calibration payload + wheel"])
    print(f"vehicle cost ratio with payload + wheel / today: {cal / base:.3f} (added {100 * (cal - base) / dur:.2f} % "
          f"of one core); goal: the daemon < 10 % of one core")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", nargs="?")
    ap.add_argument("--passes", type=int, default=None)
    ap.add_argument("--only-pass", type=int, default=None)
    ap.add_argument("--records", default=None,
                    help="JSON Lines of derived section records: read the passes it holds, derive and add the rest")
    ap.add_argument("--axle-spacing", type=float, default=None,
                    help="fit with the coupled H of two wheels this far apart (FitConfig.axle_spacing_m)")
    ap.add_argument("--derive-coupled", action="store_true",
                    help="with --axle-spacing: derive with it too (DerivationConfig.axle_spacing_m)")
    ap.add_argument("--dump", default=None, help="write the calibration and the calibrated records here (JSON Lines)")
    ap.add_argument("--today-only", action="store_true",
                    help="print today's error per kind and band (derivation only, no calibration)")
    ap.add_argument("--vehicle", action="store_true")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    if args.vehicle:
        return vehicle(args)
    if not args.dir:
        ap.error("DIR (a service day from roughlog sim service-day --out DIR) or --vehicle")
    return day(args)


if __name__ == "__main__":
    raise SystemExit(main())
