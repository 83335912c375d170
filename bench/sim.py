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
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

# run as `python bench/sim.py`, this file's directory is sys.path[0] and the file itself
# would shadow the `sim` package: drop that entry before importing the simulator.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

import numpy as np
import scipy.linalg as sla
import scipy.signal as sg
from scipy.integrate import solve_ivp

from edge import bands
from edge.params import VehicleTrack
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ivp-length-m", type=float, default=2.0, help="length for the solve_ivp comparison [m]")
    ap.add_argument("--full-ivp", action="store_true", help="also run solve_ivp (rtol 0.05) on the full 30.5 m")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)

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
        if label == "full":
            # the time-step error against the exact reference falls as dt^2 (a check of both)
            for rate in (40000.0, 80000.0):
                res, wall, cpu = timed_sim(profile, length, "auto", min_internal_rate_hz=rate)
                report(f"simulate auto, internal rate {rate / 1000:.0f} kHz", res.accel_mps2, wall, cpu)
        if label == "short" or args.full_ivp:
            for rtol in ((0.05, 1e-3) if label == "short" else (0.05,)):
                t0, c0 = time.perf_counter(), time.process_time()
                acc, _, nfev, nlu = ivp(mesh, params, profile, V_MPS, duration, FS_HZ, rtol)
                rows.append(report(f"solve_ivp Radau rtol={rtol:g} (nfev {nfev}, nlu {nlu})", acc,
                                   time.perf_counter() - t0, time.process_time() - c0))
        results[label] = rows
    for label, rows in results.items():
        mine, step = rows[0], rows[1]
        for name, wall, cpu, err in rows[2:]:
            print(f"ratio [{label}] {name.split(' (')[0]} / simulate auto: {wall / mine[1]:.1f}x wall, "
                  f"{cpu / mine[2]:.1f}x cpu (accuracy {err:.4f} vs {mine[3]:.4f} dB); / simulate step: "
                  f"{wall / step[1]:.1f}x wall, {cpu / step[2]:.1f}x cpu (accuracy {step[3]:.4f} dB)")
    full = results["full"]
    print(f"goal sim/wall >= 5 on 30.5 m: simulate auto {profile.length_m / V_MPS / full[0][1]:.1f} "
          f"(cpu {profile.length_m / V_MPS / full[0][2]:.1f}), simulate step {profile.length_m / V_MPS / full[1][1]:.1f} "
          f"(cpu {profile.length_m / V_MPS / full[1][2]:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
