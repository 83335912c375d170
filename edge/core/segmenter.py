"""Segments of fixed length in distance: kinematics and wavelength smearing (docs/derivation.md; Carrigan, Fidler & Talbot 2019).

Pure functions used by the streaming deriver (edge.derivation), which owns the sample
buffer: the segment grid, each segment's entry / average / exit speed from the times at
which it crosses its start, middle and end, and the smearing of method section 4.
"""

from __future__ import annotations

import math

import numpy as np

# discard reasons of the shared record, in the order a segment is tested
DISCARD_REASONS = ("missing-samples", "gps-gap", "reversing", "low-speed", "smearing",
                   "off-route", "queue-overflow", "below-min-rate", "settling")


def exit_speed_mps(v1_mps, accel_mps2, length_m):
    """Speed leaving a segment entered at v1 with constant acceleration: sqrt(v1^2 + 2 a l_s).

    NaN where the vehicle stops inside the segment (v1^2 + 2 a l_s < 0).
    """
    v1 = np.asarray(v1_mps, dtype=float)
    arg = v1 * v1 + 2.0 * np.asarray(accel_mps2, dtype=float) * float(length_m)
    with np.errstate(invalid="ignore"):
        return np.where(arg >= 0, np.sqrt(np.maximum(arg, 0.0)), np.nan)


def smearing_pct(v1_mps, v2_mps):
    """Wavelength smearing at entry and exit of a constant-acceleration segment [%].

    v_avg = (v1 + v2) / 2 (constant acceleration: v_avg = l_s / T_s); the smearing at
    each end is the ratio of the larger to the smaller of (v_end, v_avg) minus one, in
    percent (docs/derivation.md; Carrigan, Fidler & Talbot 2019: (v_avg/v1 - 1) 100 at entry, (v2/v_avg - 1) 100 at exit
    when accelerating). Infinite where an end speed is <= 0.

    Returns
    -------
    (entry_pct, exit_pct) : ndarrays
    """
    v1 = np.asarray(v1_mps, dtype=float)
    v2 = np.asarray(v2_mps, dtype=float)
    va = 0.5 * (v1 + v2)
    return _ratio_pct(v1, va), _ratio_pct(v2, va)


def _ratio_pct(a, b):
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(lo > 0, (hi / np.where(lo > 0, lo, 1.0) - 1.0) * 100.0, np.inf)


def segment_kinematics(t_entry_s: float, t_mid_s: float, t_exit_s: float, length_m: float):
    """Entry speed, average speed, exit speed and acceleration of a segment.

    Fits s(t) = v1 t + a t^2 / 2 through the crossings of the segment's start (t_entry),
    middle (t_mid, s = l_s/2) and end (t_exit, s = l_s): v_avg = l_s / T_s exactly, and
    v1, v2 = v1 + a T_s, a the constant-acceleration reading of method section 4. Using
    crossing times (integrals of the speed) rather than differences of neighbouring
    positions keeps position noise from entering the speeds.

    Returns (v1_mps, v_avg_mps, v2_mps, accel_mps2).
    """
    T = t_exit_s - t_entry_s
    tau = t_mid_s - t_entry_s
    if not (T > 0 and 0 < tau < T):
        return (math.nan, math.nan, math.nan, math.nan)
    l = float(length_m)
    det = T * tau * (tau - T) / 2.0
    v1 = (l * tau * tau / 2.0 - (l / 2.0) * T * T / 2.0) / det
    a = (T * l / 2.0 - tau * l) / det
    return (v1, l / T, v1 + a * T, a)
