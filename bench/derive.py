"""Benchmark of the derivation: 4 channels at 10 kHz fed in 100 ms blocks on one core.

Prints samples per second (channel-samples) and the real-time factor per mode (CPU time
of this process: median and spread of --repeat interleaved rounds, after one warm-up
round reported apart), the baseline measured in the same rounds, scipy.signal.welch over
the same samples (4 m segments at the bench speed, 50 % overlap, Hann: the ratio
derivation / welch per round), the cost ratio inverse / paper, whether each mode meets
the goals (>= 500x real time, <= 1.2x welch), the load average, and the peak of the
derivation's own allocations (tracemalloc, in a separate short pass so the timing is not
slowed by tracing). BLAS/OpenMP threads are pinned to one before numpy is imported.
Run: python bench/derive.py [--seconds S] [--repeat N] [--accuracy]
"""

from __future__ import annotations

import argparse
import os
import sys
import statistics
import time
import tracemalloc

# `python bench/derive.py` puts bench/ first on the path, where bench/sim.py would
# shadow the sim package: look packages up from the installed tree instead
if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/derive.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.derive", *sys.argv[1:]])

# one core: the derivation is single-threaded; BLAS/OpenMP pools are sized when numpy
# is imported, so the limits are set before that import (afterwards they do nothing)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np

from edge.core.derivation import DerivationConfig, SectionDeriver


GOAL_RTF = 500.0  # issue 2 / issue 9: real-time factor for 4 channels at 10 kHz on one core
GOAL_WELCH = 1.2  # issue 21: derivation CPU <= 1.2 x scipy.signal.welch's on the same samples


def welch_cpu(seconds: float, fs: float, n_ch: int, speed_mps: float) -> float:
    """CPU time of scipy.signal.welch over the samples `_blocks` feeds (4 m segments, 50 %, Hann)."""
    from scipy import signal

    a = np.concatenate([blk.copy() for blk, _ in _blocks(seconds, fs, n_ch, speed_mps, 0.1)], axis=0)
    nper = int(round(4.0 / speed_mps * fs))
    t0 = time.process_time()
    signal.welch(a, fs=fs, window="hann", nperseg=nper, noverlap=nper // 2, axis=0)
    return time.process_time() - t0


def _blocks(seconds: float, fs: float, n_ch: int, speed_mps: float, block_s: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    n_block = int(round(block_s * fs))
    base = rng.standard_normal((n_block * 8, n_ch))  # reused: the cost is the derivation's, not the generator's
    n_blocks = int(round(seconds / block_s))
    # positions: one add per block into a reused array (the generator's own cost is kept
    # out of the timing as far as it can be; the deriver copies what it keeps)
    step = np.arange(n_block) * (speed_mps / fs)
    pos = np.empty(n_block)
    for b in range(n_blocks):
        k = b % 8
        a = base[k * n_block:(k + 1) * n_block]
        np.add(step, b * n_block * (speed_mps / fs), out=pos)
        yield a, pos


def run(seconds: float, fs: float, n_ch: int, speed_mps: float, config: DerivationConfig, trace: bool):
    if trace:
        tracemalloc.start()
    d = SectionDeriver(fs, config, n_ch)
    if trace:
        tracemalloc.reset_peak()  # the design's temporaries are gone; keep what the deriver holds
    n_sections = 0
    t0 = time.process_time()
    for a, pos in _blocks(seconds, fs, n_ch, speed_mps, 0.1):
        n_sections += len(d.feed(a, pos))
    n_sections += len(d.flush())
    cpu = time.process_time() - t0
    peak = None
    if trace:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return cpu, n_sections, peak


def accuracy() -> None:
    """Round trip per speed and mode: worst |derived - actual| per band over the complete sections.

    The profile is sim.roughness's (300 m, seed 7, ISO 3095 + 0.1 m corrugation), the
    acceleration is synthesised in the frequency domain (sim.freqdomain), the actual
    levels are scipy.signal.welch of the profile on the same sections.
    """
    from scipy import signal

    from edge.core.bands import band_mean_squares, exact_centres_cpm, level_db, nominal_wavelengths_m
    from edge.core.derivation import derive_sections
    from sim.freqdomain import profile_record
    from sim.roughness import RoughnessSpec, generate_profile

    prof = generate_profile(RoughnessSpec(length_m=300.0), seed=7)
    dx = prof.spacing_m
    centres = exact_centres_cpm(nominal_wavelengths_m())
    bands = nominal_wavelengths_m()
    print("round trip (frequency-domain synthesis, 10 kHz): worst |derived - actual| per band [dB] "
          "over complete sections")
    print("mode                      v(m/s) sections  " + " ".join(f"{b:>6g}" for b in bands) + "   worst")
    for name, cfg in (("inverse (default)", DerivationConfig(mode="inverse")),
                      ("paper, pre-whitened", DerivationConfig(mode="paper")),
                      ("paper, as written", DerivationConfig(mode="paper", prewhiten=False))):
        for v in (5.0, 10.0, 20.0):
            rec = profile_record(prof, v, 10000.0)
            errs = []
            for s in derive_sections(rec.accel_mps2, 10000.0, rec.position_m, cfg):
                if s.segments_used < 10 or s.chainage_end_m > prof.length_m - 0.5:
                    continue
                i0, i1 = int(round(s.chainage_start_m / dx)), int(round(s.chainage_end_m / dx))
                k, p = signal.welch(prof.roughness_m[i0:i1], fs=1 / dx, window="hann",
                                    nperseg=int(round(4 / dx)), noverlap=int(round(2 / dx)))
                errs.append(s.levels_db - level_db(band_mean_squares(p, k[1] - k[0], centres)))
            e = np.max(np.abs(np.array(errs)), axis=0)
            print(f"{name:<26}{v:6g} {len(errs):8d}  " + " ".join(f"{x:6.2f}" for x in e) + f"  {e.max():6.3f}")


def modes_table() -> None:
    """Both modes per case per band: derived - actual [dB] ('--' = not reported).

    Accelerating (1.6 m/s^2 from standstill, the paper's three sections) and braking
    (6 -> 0.5 m/s, 2 s at 0.5 m/s, -> 6 m/s) runs come from the time-domain simulator
    (sim.model) at 5 kHz through the sensor model (1e-3 m/s^2/sqrt(Hz), 16-bit ADC over
    +-500 m/s^2), after 5 s standing; each derivation is given that noise model. Paper
    mode keeps its v_min 3.8 m/s and 19 % smearing checks. Constant speeds: frequency-
    domain synthesis at 10 kHz, no noise, worst over the complete sections.
    """
    from scipy import signal

    from edge.core.bands import band_mean_squares, exact_centres_cpm, level_db, nominal_wavelengths_m
    from edge.core.derivation import derive_sections
    from sim import model, sensor, speed
    from sim.freqdomain import profile_record
    from sim.roughness import RoughnessSpec, generate_profile
    from sim.scenario import AcquisitionConfig

    bands = nominal_wavelengths_m()
    centres = exact_centres_cpm(bands)
    fs, noise = 5000.0, 1e-3

    def truth(prof, a, b):
        dx = prof.spacing_m
        k, p = signal.welch(prof.roughness_m[int(round(a / dx)):int(round(b / dx))], fs=1 / dx, window="hann",
                            nperseg=int(round(4 / dx)), noverlap=int(round(2 / dx)))
        return level_db(band_mean_squares(p, k[1] - k[0], centres))

    def run(prof, spd, end_m):
        r = model.simulate(prof, spd, sample_rate_hz=fs, start_m=0.0, end_m=end_m)
        n0 = int(5 * fs)
        sm = sensor.SensorModel(AcquisitionConfig(sample_rate_hz=fs, noise_density_mps2_per_rthz=noise), seed=3)
        a = sm.process(np.r_[np.full(n0, r.accel_mps2[0]), r.accel_mps2]).counts[:, 0] * sm.scale_mps2_per_count
        return a, np.r_[np.zeros(n0), r.position_m], sm.scale_mps2_per_count

    def row(label, mode, err, used):
        cells = " ".join(f"{e:6.2f}" if np.isfinite(e) else f"{'--':>6}" for e in err)
        n = int(np.isfinite(err).sum())
        worst = np.nanmax(np.abs(err)) if n else float("nan")
        print(f"{label:<22}{mode:<8}{used:>4} {cells} {n:>3} {worst:6.2f}")

    print("derived - actual per band [dB], '--' not reported; used = segments kept of 10")
    print(f"{'case':<22}{'mode':<8}{'used':>4} " + " ".join(f"{b:>6g}" for b in bands) + "   n  worst")
    prof = generate_profile(RoughnessSpec(length_m=36.0), seed=1)
    a, pos, lsb = run(prof, speed.ConstantAcceleration(0.0, 1.6), 33.0)
    for label, s0 in (("accel 5.5->10 m/s", 5.5**2 / 3.2), ("accel 3.8->9.2 m/s", 3.8**2 / 3.2),
                      ("accel 1.0->8.4 m/s", 1.0 / 3.2)):
        for mode in ("paper", "inverse"):
            cfg = DerivationConfig(mode=mode, noise_density_mps2_per_rthz=noise, adc_lsb_mps2=lsb)
            s = [x for x in derive_sections(a, fs, pos - s0, cfg) if x.index == 0][0]
            row(label, mode, s.levels_db - truth(prof, s0, s0 + 22), s.segments_used)
    prof = generate_profile(RoughnessSpec(length_m=36.0), seed=2)
    table = ((0.0, 6.0), (1.0, 6.0), (1.0 + 5.5 / 1.6, 0.5), (3.0 + 5.5 / 1.6, 0.5), (3.0 + 11.0 / 1.6, 6.0),
             (12.0, 6.0))
    a, pos, lsb = run(prof, speed.SpeedTable(table), 32.0)
    for mode in ("paper", "inverse"):
        cfg = DerivationConfig(mode=mode, noise_density_mps2_per_rthz=noise, adc_lsb_mps2=lsb)
        s = [x for x in derive_sections(a, fs, pos - 5.0, cfg) if x.index == 0][0]
        row("stop 6->0.5->6 m/s", mode, s.levels_db - truth(prof, 5.0, 27.0), s.segments_used)
    prof = generate_profile(RoughnessSpec(length_m=200.0), seed=7)
    for v in (5.0, 10.0, 20.0):
        rec = profile_record(prof, v, 10000.0)
        for mode in ("paper", "inverse"):
            errs = [s.levels_db - truth(prof, s.chainage_start_m, s.chainage_end_m)
                    for s in derive_sections(rec.accel_mps2, 10000.0, rec.position_m, DerivationConfig(mode=mode))
                    if s.segments_used == 10 and s.chainage_end_m <= prof.length_m - 0.5]
            e = np.array(errs)
            worst = e[np.argmax(np.abs(e), axis=0), np.arange(e.shape[1])]
            row(f"constant {v:g} m/s ({len(errs)}s)", mode, worst, 10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=120.0, help="simulated run length [s] (default 120)")
    ap.add_argument("--speed", type=float, default=10.0, help="constant speed [m/s] (default 10)")
    ap.add_argument("--repeat", type=int, default=5,
                    help="interleaved rounds of the three modes and welch; medians are reported (default 5)")
    ap.add_argument("--accuracy", action="store_true",
                    help="also print the round-trip error per band, speed and mode")
    ap.add_argument("--modes", action="store_true",
                    help="only print the table of both modes per case per band (simulator runs, ~1 min)")
    args = ap.parse_args()
    if args.modes:
        modes_table()
        return 0
    fs, n_ch = 10000.0, 4
    modes = (("paper, pre-whitened", DerivationConfig(mode="paper")),
             ("paper, as written (no pre-whitening)", DerivationConfig(mode="paper", prewhiten=False)),
             ("inverse (default)", DerivationConfig(mode="inverse")))
    # warm-up: first use of each mode (imports, FFT plans, response tables), reported apart
    warm = {}
    for name, cfg in modes:
        warm[name] = run(args.seconds, fs, n_ch, args.speed, cfg, trace=False)[0]
    warm_welch = welch_cpu(args.seconds, fs, n_ch, args.speed)
    # the modes and the welch baseline interleaved, --repeat rounds: a shared machine slows
    # single runs by tens of %, so every figure is a median over rounds with its spread,
    # and each ratio is taken within a round
    runs: dict[str, list[float]] = {name: [] for name, _ in modes}
    welch: list[float] = []
    n_secs: dict[str, int] = {}
    for _ in range(args.repeat):
        welch.append(welch_cpu(args.seconds, fs, n_ch, args.speed))
        for name, cfg in modes:
            cpu, n_sec, _ = run(args.seconds, fs, n_ch, args.speed, cfg, trace=False)
            runs[name].append(cpu)
            n_secs[name] = n_sec
    med = statistics.median
    load = os.getloadavg()
    print(f"derive: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; threads OMP={os.environ['OMP_NUM_THREADS']} "
          f"OPENBLAS={os.environ['OPENBLAS_NUM_THREADS']}; {args.repeat} rounds after one warm-up round")
    print("derive warm-up round (excluded) CPU: " + ", ".join(f"{name} {cpu:.3f} s" for name, cpu in warm.items())
          + f", welch {warm_welch:.3f} s")
    samples = args.seconds * fs * n_ch
    for name, _ in modes:
        v = runs[name]
        print(f"derive [{name}]: {args.seconds:.0f} s of {n_ch} ch x {fs:.0f} Hz at {args.speed:g} m/s in "
              f"{med(v):.3f} s CPU (median of {args.repeat}; min {min(v):.3f}, max {max(v):.3f}): "
              f"{samples / med(v):,.0f} samples/s, real-time factor {args.seconds / med(v):,.0f}x "
              f"({args.seconds / max(v):,.0f}-{args.seconds / min(v):,.0f}x), {n_secs[name]} section records")
    print(f"derive baseline [scipy.signal.welch, same samples, 4 m segments at {args.speed:g} m/s, 50 %, Hann]: "
          f"{med(welch):.3f} s CPU (min {min(welch):.3f}, max {max(welch):.3f})")
    for name, _ in modes:
        r = [c / w for c, w in zip(runs[name], welch)]
        print(f"derive ratio [{name}] / welch, per round: median {med(r):.2f} (min {min(r):.2f}, max {max(r):.2f})")
    ri = [a / b for a, b in zip(runs["inverse (default)"], runs["paper, pre-whitened"])]
    print(f"derive cost ratio inverse / paper (pre-whitened), per round: median {med(ri):.2f} "
          f"(min {min(ri):.2f}, max {max(ri):.2f})")
    verdict = []
    for label, name in (("paper (pre-whitened)", "paper, pre-whitened"), ("inverse", "inverse (default)")):
        x = args.seconds / med(runs[name])
        w = med([c / b for c, b in zip(runs[name], welch)])
        verdict.append(f"{label} {x:,.0f}x {'meets' if x >= GOAL_RTF else 'MISSES'}, "
                       f"{w:.2f}x welch {'meets' if w <= GOAL_WELCH else 'MISSES'}")
    print(f"derive goals: >= {GOAL_RTF:.0f}x real time for 4 ch x 10 kHz on one core and <= {GOAL_WELCH}x welch CPU: "
          + "; ".join(verdict))
    for name, cfg in (("paper", DerivationConfig(mode="paper")), ("inverse", DerivationConfig(mode="inverse"))):
        _, _, peak_short = run(10.0, fs, n_ch, args.speed, cfg, trace=True)
        _, _, peak_long = run(60.0, fs, n_ch, args.speed, cfg, trace=True)
        print(f"derive peak memory [{name}] (tracemalloc, own allocations): {peak_short / 1e6:.2f} MB for 10 s, "
              f"{peak_long / 1e6:.2f} MB for 60 s")
    if args.accuracy:
        accuracy()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
