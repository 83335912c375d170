"""Benchmark of the simulator's time integration against scipy.integrate.solve_ivp.

The same semi-discrete model (sim.model's mesh: Hermite beam in the moving frame,
wheel, linear Hertz spring; Table 2; the paper's 30.5 m ISO 3095 + 0.1 m
corrugation profile at 10 m/s, f_s = 10 kHz) is integrated

  * by sim.model.simulate, method "auto" (impulse response of the Newmark scheme +
    FFT convolution) and method "step" (Newmark step by step on the banded LU);
  * by scipy.integrate.solve_ivp (Radau, constant dense Jacobian, first-order form
    y = [u, u_t], u_tt = M^-1 (e F - C u_t - K u)) at rtol = 0.05 (the paper's
    ode23t setting) and tighter.

Reference: the exact response of the same semi-discrete linear model started at
rest, computed in the frequency domain (zero-padded DFT of the roughness samples
times the model's own transfer function from a banded complex solve of
-w^2 M + i w C + K per line) — no time stepping at all. As a check of both,
the simulator's error against it is printed at internal rates 20, 40, 80 kHz
(it must fall as dt^2).

Accuracy = the largest |level difference| over the one-third-octave bands (base-10,
Hz) of the axle-box acceleration from 10 Hz to v / 0.02 m (Welch, Hann; bands fully
inside the roughness's frequency range), against the reference over the same
record. solve_ivp is too slow for the full 30.5 m on a shared machine, so it runs
on a stated shorter length (``--ivp-length-m``, default 2 m = 0.2 s) where the
simulator is timed too; ``--full-ivp`` runs it (rtol 0.05) on the whole length as
well. Wall and CPU (process) times are both printed: on a loaded machine the CPU
time is the fairer figure.

Usage: python bench/sim.py [--ivp-length-m 2] [--full-ivp] [--seed 1]

``--ratio [--repeat 5]``: the fair figure of the comparison (issue 21): BLAS/OpenMP
threads pinned to one for both sides before numpy is imported (solve_ivp's dense LU
otherwise takes both cores, counted against it in CPU time), one warm-up round of each
reported apart (solve_ivp's first run in a process is much slower than the next ones),
then interleaved rounds on the short record of `simulate` (auto, 40 kHz internal: the
setting at least as accurate as Radau rtol 0.05) and `solve_ivp` (Radau, rtol 0.05):
CPU per round, the ratio per round (median and spread), each side's accuracy against
the exact reference, the load average.

``--varying``: a pass at varying speed (5 m/s + 1.6 m/s^2 over the paper's 30.5 m
profile, Table 2), today's stepper (sim.model.simulate, method "step") beside the
fast pass (sim.route_model.PassModel: closed-form impulse responses + FFT
convolution), each with its largest band-level difference from |H|^2 S_dd (the
validation's metric) and from each other; then one pass of the built-in service
day (transitions stepped, the rest convolved). ``--day DIR``: the whole built-in
service day written to DIR (wall and CPU time). The load average is printed: the
machine is shared, CPU time is the fairer figure.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/sim.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.sim", *sys.argv[1:]])

# one thread for both sides: BLAS/OpenMP pools are sized when numpy is imported, so the
# limits are set before that import (afterwards they do nothing); the caller may override
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np
import scipy.linalg as sla
import scipy.signal as sg
from scipy.integrate import solve_ivp

from edge.core import bands
from edge.core.params import VehicleTrack
from sim.model import ModelOptions, _band, _build_mesh, _decimation_filter, simulate
from sim.roughness import RoughnessSpec, generate_profile
from sim.speed import ConstantSpeed

V_MPS = 10.0
FS_HZ = 10000.0


def band_levels(accel, fs, v, nperseg):
    nperseg = min(nperseg, len(accel))
    f, p = sg.welch(accel, fs=fs, nperseg=nperseg)
    centres = 10.0 ** (np.arange(10, 31) / 10.0)
    lo, hi = bands.band_edges(centres)
    centres = centres[(lo >= v / 1.0 * 0.999) & (hi <= v / 0.02 * 1.001) & (lo >= 2 * f[1])]
    return centres, 10 * np.log10(bands.band_mean_squares(p, f[1], centres))


def reference(mesh, params, delta, fs, v, pad_s=1.0, f_cut_hz=2500.0):
    """Exact rest-start response (wheel acceleration) of the semi-discrete model to delta samples."""
    n = len(delta)
    nfft = 1 << int(math.ceil(math.log2(n + pad_s * fs)))
    spec = np.fft.rfft(delta, nfft)
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    mb = _band(mesh.m).astype(complex)
    cb = _band(mesh.c(v)).astype(complex)
    kb = _band(mesh.k(v, 0.0)).astype(complex)
    e = np.zeros(mesh.n_dof, dtype=complex)
    e[mesh.i_rail], e[mesh.i_wheel] = -1.0, 1.0
    k_h = params.contact_stiffness_n_per_m
    out = np.zeros_like(spec)
    for j in range(1, len(f)):
        if f[j] > f_cut_hz:
            break
        w = 2 * np.pi * f[j]
        x = sla.solve_banded((4, 4), -w * w * mb + 1j * w * cb + kb, e, check_finite=False)
        q = x[mesh.i_rail] - x[mesh.i_wheel]  # compression per unit contact force
        force = k_h * spec[j] / (1.0 - k_h * q)
        out[j] = force / params.wheel_mass_kg
    return np.fft.irfft(out, nfft)[:n]


def ivp(mesh, params, profile, v, duration_s, fs, rtol):
    n = mesh.n_dof
    m = mesh.m.toarray()
    c = mesh.c(v).toarray()
    k = mesh.k(v, 0.0).toarray()
    g = np.zeros(n)
    g[mesh.i_rail], g[mesh.i_wheel] = 1.0, -1.0
    k_h = params.contact_stiffness_n_per_m
    kc = k + k_h * np.outer(g, g)  # e = -g: -e k_H g^T = +k_H g g^T
    minv = np.linalg.inv(m)
    jac = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ kc, -minv @ c]])
    b = np.concatenate([np.zeros(n), -minv @ g * k_h])
    n_out = int(math.floor(duration_s * fs + 1e-9)) + 1
    t_eval = np.arange(n_out) / fs

    def fun(t, y):
        return jac @ y + b * float(profile.at(min(v * t, profile.length_m)))

    t0 = time.perf_counter()
    sol = solve_ivp(fun, (0.0, t_eval[-1]), np.zeros(2 * n), method="Radau", jac=jac, rtol=rtol,
                    atol=1e-14, t_eval=t_eval)
    wall = time.perf_counter() - t0
    if sol.status != 0:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    u = sol.y[:n]
    delta = profile.at(np.minimum(v * t_eval, profile.length_m))
    accel = k_h * (g @ u + delta) / params.wheel_mass_kg
    return accel, wall, sol.nfev, sol.nlu


def timed_sim(profile, end_m, method, **opts):
    t0, c0 = time.perf_counter(), time.process_time()
    res = simulate(profile, ConstantSpeed(V_MPS), sample_rate_hz=FS_HZ, end_m=end_m,
                   options=ModelOptions(method=method, **opts))
    return res, time.perf_counter() - t0, time.process_time() - c0


def validation() -> None:
    """Print the figures the tests check (tests/test_sim_model.py), for docs/simulator.md."""
    from edge.core.receptance import transfer, transfer_magnitude_sq
    from sim.speed import ConstantAcceleration

    profile = generate_profile(RoughnessSpec(), seed=11)

    def errors(res, v):
        f, paa = sg.welch(res.accel_mps2, fs=res.sample_rate_hz, nperseg=8192)
        _, pdd = sg.welch(res.roughness_m, fs=res.sample_rate_hz, nperseg=8192)
        centres = 10.0 ** (np.arange(10, 31) / 10.0)
        lo, hi = bands.band_edges(centres)
        centres = centres[(lo >= v / 1.0 * 0.999) & (hi <= v / 0.02 * 1.001)]
        sim_ms = bands.band_mean_squares(paa, f[1], centres)
        pred = bands.band_mean_squares(pdd * transfer_magnitude_sq(f), f[1], centres)
        return centres, 10 * np.log10(sim_ms / pred), f, paa, pdd

    params = VehicleTrack()
    mesh = _build_mesh(params, ModelOptions())
    freqs = np.array([10.0, 20, 30, 44, 60, 100, 150, 200, 300, 500, 700, 1000])
    fe = []
    for fr in freqs:
        w = 2 * np.pi * fr
        e = np.zeros(mesh.n_dof, dtype=complex)
        e[mesh.i_rail], e[mesh.i_wheel] = -1.0, 1.0
        x = sla.solve_banded((4, 4), (-w * w * _band(mesh.m) + 1j * w * _band(mesh.c(10.0))
                                      + _band(mesh.k(10.0, 0.0))).astype(complex), e)
        q = x[mesh.i_rail] - x[mesh.i_wheel]
        k_h = params.contact_stiffness_n_per_m
        fe.append(k_h / (1.0 - k_h * q) / params.wheel_mass_kg)
    dev = np.max(np.abs(20 * np.log10(np.abs(np.array(fe) / transfer(2 * np.pi * freqs)))))
    print(f"validation semi-discrete model (default mesh, v = 10 m/s) vs infinite-beam H(omega) at "
          f"{freqs[0]:.0f}..{freqs[-1]:.0f} Hz: within {dev:.4f} dB")
    for v in (5.0, 10.0, 20.0):
        res = simulate(profile, ConstantSpeed(v), sample_rate_hz=FS_HZ)
        c, err, f, paa, pdd = errors(res, v)
        above = f > 30
        band = (f > 20) & (f < 100)
        print(f"validation v={v:g} m/s: {len(c)} bands {c[0]:.1f}..{c[-1]:.0f} Hz, simulated - |H|^2 S_dd: "
              f"max |dL| {np.max(np.abs(err)):.3f} dB (mean {np.mean(err):+.3f}); largest line above 30 Hz at "
              f"{f[above][np.argmax(paa[above])]:.1f} Hz; S_aa/S_dd peaks at {f[band][np.argmax((paa / pdd)[band])]:.1f} Hz")
    coarse = simulate(profile, ConstantSpeed(10.0), sample_rate_hz=FS_HZ, end_m=20.0)
    fine = simulate(profile, ConstantSpeed(10.0), sample_rate_hz=FS_HZ, end_m=20.0,
                    options=ModelOptions(element_length_m=0.0625, min_internal_rate_hz=40000.0))
    d = np.max(np.abs(errors(coarse, 10.0)[1] - errors(fine, 10.0)[1]))
    print(f"validation refinement: h 0.125 -> 0.0625 m and dt 1/20000 -> 1/40000 s moves band levels by at most {d:.4f} dB")
    worst = 0.0
    for lam in (0.5, 0.2, 0.1, 0.05, 0.02):
        spec = RoughnessSpec(length_m=6.0, offset_db=-300.0, corrugations=((lam, 1e-6, 0.0),))
        res = simulate(generate_profile(spec, seed=0), ConstantSpeed(10.0), sample_rate_hz=FS_HZ)
        a = res.accel_mps2[len(res.accel_mps2) // 2: -int(0.1 * FS_HZ)]
        amp = math.sqrt(2 * np.mean(a * a))
        worst = max(worst, abs(20 * math.log10(amp / (abs(transfer(2 * math.pi * 10.0 / lam)) * 1e-6))))
    print(f"validation steady sines 20..500 Hz at 10 m/s: amplitude vs |H| within {worst:.4f} dB")
    prof12 = generate_profile(RoughnessSpec(length_m=12.0), seed=3)
    a = simulate(prof12, ConstantSpeed(10.0), sample_rate_hz=FS_HZ, options=ModelOptions(method="step"))
    b = simulate(prof12, ConstantSpeed(10.0), sample_rate_hz=FS_HZ, options=ModelOptions(method="convolve"))
    rel = np.sqrt(np.mean((a.accel_mps2 - b.accel_mps2) ** 2) / np.mean(a.accel_mps2 ** 2))
    print(f"validation 12 m at 10 m/s: step-by-step and impulse-response convolution differ by {rel:.2e} rms relative")
    for load in (50e3, 100e3):
        her = simulate(profile, ConstantSpeed(10.0), sample_rate_hz=FS_HZ,
                       options=ModelOptions(contact="hertz", static_load_n=load))
        lin = simulate(profile, ConstantSpeed(10.0), sample_rate_hz=FS_HZ)
        dl = np.max(np.abs(band_levels(her.accel_mps2, FS_HZ, 10.0, 8192)[1]
                           - band_levels(lin.accel_mps2, FS_HZ, 10.0, 8192)[1]))
        print(f"validation paper profile at 10 m/s, Hertz contact, static load {load / 1e3:.0f} kN: "
              f"{her.loss_of_contact} of {int(her.internal_rate_hz * her.time_s[-1])} internal steps without "
              f"contact; band levels differ from the linear contact by up to {dl:.2f} dB")
    lam = 0.05
    spec = RoughnessSpec(length_m=12.0, offset_db=-300.0, corrugations=((lam, 1e-6, 0.0),))
    prof = generate_profile(spec, seed=0)
    speed = ConstantAcceleration(5.0, 1.6)
    res = simulate(prof, speed, sample_rate_hz=FS_HZ, end_m=11.0)
    tight = simulate(prof, speed, sample_rate_hz=FS_HZ, end_m=11.0, options=ModelOptions(speed_tolerance_mps=0.005))
    env = np.abs(sg.hilbert(res.accel_mps2))
    expect = np.abs(transfer(2 * np.pi * res.speed_mps / lam)) * 1e-6
    mid = (res.position_m > 2.0) & (res.position_m < 10.0)
    err = np.max(np.abs(20 * np.log10(env[mid] / expect[mid])))
    diff = np.sqrt(np.mean((tight.accel_mps2 - res.accel_mps2) ** 2) / np.mean(res.accel_mps2 ** 2))
    print(f"validation accelerating 5 m/s + 1.6 m/s^2 over a 0.05 m sine: envelope vs |H(v(t)/lambda)| within "
          f"{err:.3f} dB; {res.factorisations} factorisations at tolerance 0.05 m/s vs {tight.factorisations} at "
          f"0.005 m/s differ by {diff:.2e} rms relative")


def _load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def varying(seed: int, day_pass: int) -> None:
    """Today's stepper vs the fast pass at varying speed (see the module docstring)."""
    from edge.core.receptance import transfer_magnitude_sq
    from sim import route_model as rm
    from sim.speed import ConstantAcceleration

    print(_load(), flush=True)
    params = VehicleTrack()
    profile = generate_profile(RoughnessSpec(), seed=seed)
    speed = ConstantAcceleration(5.0, 1.6)
    end = profile.length_m - 0.01
    duration = float(speed.time_to_distance(end))
    t0, c0 = time.perf_counter(), time.process_time()
    old = simulate(profile, speed, params, FS_HZ, 0.0, end, ModelOptions(method="step"))
    wall_o, cpu_o = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    model = rm.PassModel(rm.TrackLayout.uniform(params), params, ModelOptions(), (0.0,), sample_rate_hz=FS_HZ)
    n_int = (len(old.accel_mps2) - 1) * model.ratio + 1
    t = np.arange(n_int) * model.dt
    s_m, v, a = (np.asarray(x, float) for x in speed.state(t))
    s_m = np.minimum(s_m, end)
    delta = profile.contact_at(s_m)
    new = model.accel(rm.PassInput(s_m, v, a, delta[:, None], 1), len(old.accel_mps2))
    wall_n, cpu_n = time.perf_counter() - t0, time.process_time() - c0
    # the validation's metric: simulated vs |H|^2 S_dd in third octaves, bands inside the
    # roughness's range at the lowest and highest speed of the run
    f, pdd = sg.welch(old.roughness_m, fs=FS_HZ, nperseg=8192)
    pred = pdd * transfer_magnitude_sq(f, params)
    centres = 10.0 ** (np.arange(10, 31) / 10.0)
    lo, hi = bands.band_edges(centres)
    centres = centres[(lo >= float(v.max()) / 1.0) & (hi <= float(v.min()) / 0.02)]
    ref = 10 * np.log10(bands.band_mean_squares(pred, f[1], centres))

    def lev(acc):
        _, p = sg.welch(acc, fs=FS_HZ, nperseg=8192)
        return 10 * np.log10(bands.band_mean_squares(p, f[1], centres))

    l_o, l_n = lev(old.accel_mps2), lev(new)
    print(f"varying speed 5 m/s + 1.6 m/s^2 over {end:.2f} m = {duration:.3f} s simulated, {len(centres)} bands "
          f"{centres[0]:.0f}..{centres[-1]:.0f} Hz")
    for name, wall, cpu, lv in (("today: simulate step (Newmark banded LU)", wall_o, cpu_o, l_o),
                                ("fast pass (closed-form IR + FFT)", wall_n, cpu_n, l_n)):
        print(f"{name:44s} wall {wall:7.2f} s  cpu {cpu:7.2f} s  sim/cpu {duration / cpu:8.1f}  "
              f"max |dL| vs |H|^2 S_dd {np.max(np.abs(lv - ref)):.3f} dB", flush=True)
    rel = float(np.sqrt(np.mean((new - old.accel_mps2) ** 2) / np.mean(old.accel_mps2 ** 2)))
    print(f"fast pass vs today's stepper: max |dL| {np.max(np.abs(l_n - l_o)):.4f} dB, {rel:.2e} rms relative; "
          f"real-time factor (cpu) {duration / cpu_n:.1f} vs {duration / cpu_o:.1f}: {cpu_o / cpu_n:.1f}x faster")
    # one pass of the built-in service day: three transitions stepped, the rest convolved
    from sim.day import DaySimulator, load_day

    t0, c0 = time.perf_counter(), time.process_time()
    sim_day = DaySimulator(load_day("service-day"))
    setup_c = time.process_time() - c0
    plan = sim_day.plans[day_pass - 1]
    t0, c0 = time.perf_counter(), time.process_time()
    sim_day.simulate_pass(plan)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    st = sim_day.model.stats
    print(f"service-day pass {plan.index} ({plan.length_m:.0f} m, cruise {'/'.join(f'{x:.1f}' for x in plan.cruise_mps)} "
          f"m/s, {plan.duration_s:.1f} s): wall {wall:.2f} s cpu {cpu:.2f} s sim/cpu {plan.duration_s / cpu:.1f} "
          f"(stepped {st.stepped_samples * sim_day.model.dt:.1f} s of it across the transitions; day setup "
          f"{setup_c:.1f} s cpu: the 2 km rail profile)")
    print(_load())


def whole_day(out_dir: str) -> None:
    from sim.day import load_day, plan_passes, write_day

    print(_load(), flush=True)
    day = load_day("service-day")
    total = sum(p.duration_s for p in plan_passes(day))
    t0, c0 = time.perf_counter(), time.process_time()
    report = write_day(day, out_dir, log=lambda m: print(m, flush=True))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"built-in service day: {report['passes']} passes, {total:.0f} s of recording, wall {wall:.0f} s, "
          f"cpu {cpu:.0f} s (sim/cpu {total / cpu:.1f}); stepped {report['stats']['stepped_samples'] / 20000.0:.0f} s")
    print(_load())


def fair_ratio(seed: int, length_m: float, repeat: int) -> None:
    """`--ratio`: simulate (auto, 40 kHz) against solve_ivp (Radau, rtol 0.05), interleaved, threads pinned."""
    import statistics

    params = VehicleTrack()
    opt = ModelOptions()
    profile = generate_profile(RoughnessSpec(), seed=seed)
    mesh = _build_mesh(params, opt)
    duration = length_m / V_MPS

    def one_sim():
        return timed_sim(profile, length_m, "auto", min_internal_rate_hz=40000.0)

    def one_ivp():
        t0, c0 = time.perf_counter(), time.process_time()
        acc, _, nfev, nlu = ivp(mesh, params, profile, V_MPS, duration, FS_HZ, 0.05)
        return acc, time.perf_counter() - t0, time.process_time() - c0

    load0 = os.getloadavg()
    res_w, wall_sw, cpu_sw = one_sim()
    acc_w, wall_iw, cpu_iw = one_ivp()
    ref = reference(mesh, params, res_w.roughness_m, FS_HZ, V_MPS)
    _, l_ref = band_levels(ref, FS_HZ, V_MPS, len(ref))
    err_s = float(np.max(np.abs(band_levels(res_w.accel_mps2, FS_HZ, V_MPS, len(ref))[1] - l_ref)))
    err_i = float(np.max(np.abs(band_levels(acc_w, FS_HZ, V_MPS, len(ref))[1] - l_ref)))
    sim_cpu, ivp_cpu, ratios = [], [], []
    for _ in range(repeat):
        sim_cpu.append(one_sim()[2])
        ivp_cpu.append(one_ivp()[2])
        ratios.append(ivp_cpu[-1] / sim_cpu[-1])
    load = os.getloadavg()

    def fmt(xs):
        return f"median {statistics.median(xs):.3f} s (min {min(xs):.3f}, max {max(xs):.3f}, n={len(xs)})"

    print(f"sim ratio: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (at the start {load0[0]:.2f}); threads "
          f"OMP={os.environ.get('OMP_NUM_THREADS')} OPENBLAS={os.environ.get('OPENBLAS_NUM_THREADS')}; "
          f"{length_m:g} m = {duration:g} s simulated, {repeat} interleaved rounds after one warm-up round")
    print(f"sim ratio warm-up round (excluded): simulate {cpu_sw:.3f} s CPU ({wall_sw:.3f} s wall), solve_ivp "
          f"{cpu_iw:.3f} s CPU ({wall_iw:.3f} s wall)")
    print(f"sim ratio [simulate auto, internal rate 40 kHz, max |dL| {err_s:.4f} dB]: {fmt(sim_cpu)} CPU")
    print(f"sim ratio baseline [solve_ivp Radau rtol=0.05, max |dL| {err_i:.4f} dB]: {fmt(ivp_cpu)} CPU")
    print(f"sim ratio solve_ivp / simulate CPU, per round: median {statistics.median(ratios):.1f}x "
          f"(min {min(ratios):.1f}, max {max(ratios):.1f}); goal >= 20x: "
          f"{'meets' if statistics.median(ratios) >= 20 else 'MISSES'}"
          f"{'' if err_s <= err_i else ' (the simulate setting is LESS accurate here)'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ratio", action="store_true", help="the repeated, thread-pinned simulate / solve_ivp ratio")
    ap.add_argument("--repeat", type=int, default=5, help="with --ratio: interleaved rounds after the warm-up")
    ap.add_argument("--ivp-length-m", type=float, default=2.0, help="length for the solve_ivp comparison [m]")
    ap.add_argument("--full-ivp", action="store_true", help="also run solve_ivp (rtol 0.05) on the full 30.5 m")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--validation", action="store_true", help="print the validation figures instead of timing")
    ap.add_argument("--varying", action="store_true", help="real-time factor at varying speed, today's vs the fast pass")
    ap.add_argument("--day-pass", type=int, default=11, help="with --varying: which pass of the built-in day to time")
    ap.add_argument("--day", metavar="DIR", default=None, help="write the built-in service day to DIR and time it")
    args = ap.parse_args(argv)
    if args.ratio:
        fair_ratio(args.seed, args.ivp_length_m, args.repeat)
        return 0
    if args.validation:
        validation()
        return 0
    if args.varying:
        varying(args.seed, args.day_pass)
        return 0
    if args.day:
        whole_day(args.day)
        return 0

    params = VehicleTrack()
    opt = ModelOptions()
    profile = generate_profile(RoughnessSpec(), seed=args.seed)
    mesh = _build_mesh(params, opt)
    ratio = max(opt.oversampling, int(math.ceil(opt.min_internal_rate_hz / FS_HZ)))
    print(f"model: {mesh.n_elements} elements of {mesh.element_length_m} m over +-{opt.half_length_m} m, "
          f"{mesh.n_dof} DOFs, internal rate {ratio * FS_HZ:.0f} Hz, output {FS_HZ:.0f} Hz, v = {V_MPS} m/s")
    fir = _decimation_filter(ratio, opt, ratio * FS_HZ, FS_HZ)
    w, h = sg.freqz(fir, worN=1 << 16, fs=ratio * FS_HZ)
    mag = 20 * np.log10(np.abs(h) + 1e-300)
    print(f"decimation FIR: {len(fir)} taps, passband ripple to 0.37 fs {np.max(np.abs(mag[w <= 0.37 * FS_HZ])):.4f} dB, "
          f"attenuation from 0.47 fs {-np.max(mag[w >= 0.47 * FS_HZ]):.1f} dB")

    results = {}
    for label, length in (("full", profile.length_m), ("short", args.ivp_length_m)):
        duration = length / V_MPS
        print(f"--- {label}: {length:g} m = {duration:g} s simulated", flush=True)
        res_a, wall_a, cpu_a = timed_sim(profile, length, "auto")
        res_s, wall_s, cpu_s = timed_sim(profile, length, "step")
        t0 = time.perf_counter()
        ref = reference(mesh, params, res_a.roughness_m, FS_HZ, V_MPS)
        wall_r = time.perf_counter() - t0
        nper = 8192 if label == "full" else len(ref)
        c, l_ref = band_levels(ref, FS_HZ, V_MPS, nper)
        print(f"reference (frequency-domain exact, same model): {wall_r:.2f} s wall, {len(c)} bands "
              f"{c[0]:.1f}..{c[-1]:.0f} Hz", flush=True)

        def report(name, acc, wall, cpu):
            err = float(np.max(np.abs(band_levels(acc, FS_HZ, V_MPS, nper)[1] - l_ref)))
            print(f"{name:48s} wall {wall:8.3f} s  cpu {cpu:8.3f} s  sim/wall {duration / wall:7.2f}  "
                  f"sim/cpu {duration / cpu:7.2f}  max |dL| {err:.4f} dB", flush=True)
            return name, wall, cpu, err

        rows = [report("simulate auto (Newmark IR + FFT)", res_a.accel_mps2, wall_a, cpu_a),
                report("simulate step (Newmark banded LU)", res_s.accel_mps2, wall_s, cpu_s)]
        # the time-step error against the exact reference falls as dt^2 (a check of both)
        for rate in ((40000.0, 80000.0) if label == "full" else (40000.0, 400000.0)):
            res, wall, cpu = timed_sim(profile, length, "auto", min_internal_rate_hz=rate)
            rows.append(report(f"simulate auto, internal rate {rate / 1000:.0f} kHz", res.accel_mps2, wall, cpu))
        if label == "short" or args.full_ivp:
            for rtol in ((0.05, 1e-3) if label == "short" else (0.05,)):
                t0, c0 = time.perf_counter(), time.process_time()
                acc, _, nfev, nlu = ivp(mesh, params, profile, V_MPS, duration, FS_HZ, rtol)
                rows.append(report(f"solve_ivp Radau rtol={rtol:g} (nfev {nfev}, nlu {nlu})", acc,
                                   time.perf_counter() - t0, time.process_time() - c0))
        results[label] = rows
        ivp_rows = [r for r in rows if r[0].startswith("solve_ivp")]
        if len(ivp_rows) >= 2:
            print(f"check of the reference: solve_ivp Radau converges to it, max |dL| "
                  f"{' -> '.join(f'{r[3]:.4f}' for r in ivp_rows)} dB as rtol tightens")
    for label, rows in results.items():
        mine = [r for r in rows if r[0].startswith("simulate")]
        for name, wall, cpu, err in rows:
            if not name.startswith("solve_ivp"):
                continue
            ok = [r for r in mine if r[3] <= err]
            if not ok:
                print(f"ratio [{label}] {name.split(' (')[0]}: no simulate setting here is as accurate ({err:.4f} dB)")
                continue
            best = min(ok, key=lambda r: r[2])
            print(f"ratio [{label}] {name.split(' (')[0]} ({err:.4f} dB) / {best[0]} ({best[3]:.4f} dB, equal or "
                  f"better accuracy): {wall / best[1]:.1f}x wall, {cpu / best[2]:.1f}x cpu (one run each, "
                  f"solve_ivp's the first in the process: --ratio gives the repeated figure)")
        if label == "short" and "full" in results:
            # solve_ivp's cost grows in proportion to the simulated time (fixed step-size regime)
            for name, wall, cpu, err in rows:
                if name.startswith("solve_ivp"):
                    scale = profile.length_m / args.ivp_length_m
                    f_ok = [r for r in results["full"] if r[0].startswith("simulate") and r[3] <= err]
                    if f_ok:
                        best = min(f_ok, key=lambda r: r[2])
                        print(f"ratio [full, solve_ivp cpu scaled x{scale:.2f} from short] {name.split(' (')[0]} "
                              f"/ {best[0]}: {cpu * scale / best[2]:.0f}x cpu (estimate, not measured on 30.5 m)")
    full = results["full"]
    print(f"goal sim/wall >= 5 on 30.5 m: simulate auto {profile.length_m / V_MPS / full[0][1]:.1f} "
          f"(cpu {profile.length_m / V_MPS / full[0][2]:.1f}), simulate step {profile.length_m / V_MPS / full[1][1]:.1f} "
          f"(cpu {profile.length_m / V_MPS / full[1][2]:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
