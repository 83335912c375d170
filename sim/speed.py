"""Speed profiles of the vehicle: constant, constant acceleration, and tables.

Every profile maps time t [s] (t = 0 at chainage s = 0) to the state
(s_m, v_mps, a_mps2) with ``.state(t_s)`` (vectorised) and inverts distance to
time with ``.time_to_distance(s_m)``. The vehicle never reverses: speeds are
>= 0 and a profile must move. Physically impossible input is refused with a
``ValueError`` naming the parameter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _finite(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _distance_arg(s_m) -> np.ndarray:
    s = np.asarray(s_m, dtype=float)
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ValueError(f"distance s_m must be finite and >= 0, got {s_m!r}")
    return s


@dataclass(frozen=True)
class ConstantSpeed:
    """Constant speed v [m/s] > 0: s = v t, a = 0."""

    speed_mps: float

    def __post_init__(self) -> None:
        v = _finite("speed_mps", self.speed_mps)
        if v <= 0:
            raise ValueError(f"speed_mps must be > 0 (a profile that never moves is refused), got {v!r}")

    def state(self, t_s):
        t = np.asarray(t_s, dtype=float)
        v = float(self.speed_mps)
        return v * t, np.full(t.shape, v), np.zeros(t.shape)

    def time_to_distance(self, s_m):
        return _distance_arg(s_m) / float(self.speed_mps)

    @property
    def is_constant(self) -> bool:
        return True


@dataclass(frozen=True)
class ConstantAcceleration:
    """Constant acceleration from v0: v = v0 + a t, s = v0 t + a t^2 / 2.

    Parameters
    ----------
    v0_mps : float
        Speed at t = 0 (s = 0) [m/s], >= 0. 0 with accel_mps2 = 1.6 is the paper's case.
    accel_mps2 : float
        Acceleration [m/s^2]; negative brakes: the vehicle stops at t = -v0/a and
        stays stopped (a distance beyond the stopping distance is refused by
        ``time_to_distance``). v0 = 0 with a <= 0 never moves and is refused.
    """

    v0_mps: float
    accel_mps2: float

    def __post_init__(self) -> None:
        v0 = _finite("v0_mps", self.v0_mps)
        a = _finite("accel_mps2", self.accel_mps2)
        if v0 < 0:
            raise ValueError(f"v0_mps must be >= 0 (no reversing), got {v0!r}")
        if v0 == 0 and a <= 0:
            raise ValueError(f"accel_mps2 must be > 0 when v0_mps is 0 (the profile never moves), got {a!r}")

    @property
    def stop_time_s(self) -> float:
        return math.inf if self.accel_mps2 >= 0 else -self.v0_mps / self.accel_mps2

    @property
    def is_constant(self) -> bool:
        return self.accel_mps2 == 0

    def state(self, t_s):
        t = np.asarray(t_s, dtype=float)
        v0, a = float(self.v0_mps), float(self.accel_mps2)
        tc = np.minimum(t, self.stop_time_s)
        s = v0 * tc + 0.5 * a * tc * tc
        v = v0 + a * tc
        acc = np.where(t < self.stop_time_s, a, 0.0) * np.ones(t.shape)
        return s, np.maximum(v, 0.0), acc

    def time_to_distance(self, s_m):
        s = _distance_arg(s_m)
        v0, a = float(self.v0_mps), float(self.accel_mps2)
        if a == 0:
            return s / v0
        if a < 0 and np.any(s > v0 * v0 / (-2 * a)):
            raise ValueError(f"distance {float(np.max(s))} m is beyond the stopping distance "
                             f"{v0 * v0 / (-2 * a):.6g} m of v0_mps={v0}, accel_mps2={a}")
        # stable root of a/2 t^2 + v0 t - s = 0
        disc = np.sqrt(np.maximum(v0 * v0 + 2 * a * s, 0.0))
        return 2 * s / (v0 + disc) if v0 > 0 else np.sqrt(2 * s / a)


@dataclass(frozen=True)
class SpeedTable:
    """Speed given by a table, linear in time or in distance between the points.

    Parameters
    ----------
    points : sequence of (x, speed_mps)
        x is time [s] (``against="time"``) or distance [m] (``against="distance"``),
        strictly increasing, the first at 0. Beyond the last point the last speed
        is held.
    against : {"time", "distance"}
        Time table: speeds >= 0, piecewise linear in t (s is its exact integral);
        at least one speed must be > 0. Distance table: speeds > 0 everywhere
        (v linear in s from 0 would take infinite time to leave a standstill; use
        a time table or ConstantAcceleration for a start from rest); within a
        segment v = v_i + g (s - s_i) gives t = ln(v/v_i)/g exactly.
    """

    points: tuple
    against: str = "time"
    _x: np.ndarray = field(init=False, repr=False, compare=False)
    _v: np.ndarray = field(init=False, repr=False, compare=False)
    _t: np.ndarray = field(init=False, repr=False, compare=False)  # time at knots
    _s: np.ndarray = field(init=False, repr=False, compare=False)  # distance at knots

    def __post_init__(self) -> None:
        if self.against not in ("time", "distance"):
            raise ValueError(f"against must be 'time' or 'distance', got {self.against!r}")
        try:
            arr = np.asarray(self.points, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"points must be a sequence of (x, speed_mps) pairs: {exc}") from None
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
            raise ValueError(f"points must be a non-empty sequence of (x, speed_mps) pairs, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("points must be finite numbers")
        x, v = arr[:, 0], arr[:, 1]
        unit = "time_s" if self.against == "time" else "distance_m"
        if x[0] != 0:
            raise ValueError(f"points: the first {unit} must be 0, got {x[0]!r}")
        if np.any(np.diff(x) <= 0):
            raise ValueError(f"points: {unit} must be strictly increasing")
        if np.any(v < 0):
            raise ValueError(f"points: speed_mps must be >= 0 (no reversing), got {float(v.min())!r}")
        if self.against == "distance" and np.any(v <= 0):
            raise ValueError("points: speed_mps must be > 0 at every point of a speed-vs-distance table "
                             "(a standstill is never left); use against='time' to start from rest")
        if not np.any(v > 0):
            raise ValueError("points: all speed_mps are 0 (the profile never moves)")
        if self.against == "time":
            t = x
            s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        else:
            s = x
            g = np.diff(v) / np.diff(s)
            with np.errstate(divide="ignore", invalid="ignore"):
                dt = np.where(g != 0, np.log(v[1:] / v[:-1]) / np.where(g == 0, 1, g), np.diff(s) / v[:-1])
            t = np.concatenate([[0.0], np.cumsum(dt)])
        object.__setattr__(self, "_x", x)
        object.__setattr__(self, "_v", v)
        object.__setattr__(self, "_t", t)
        object.__setattr__(self, "_s", s)

    @property
    def is_constant(self) -> bool:
        return bool(np.all(self._v == self._v[0]))

    def state(self, t_s):
        """(s_m, v_mps, a_mps2) at times t_s [s], vectorised; τ = t − t_i in knot interval i.

        Time table: a_i = (v_{i+1} − v_i) / (t_{i+1} − t_i) [m/s²], v = v_i + a_i τ,
        s = s_i + v_i τ + a_i τ²/2. Distance table: g_i = (v_{i+1} − v_i) / (s_{i+1} − s_i)
        [1/s], so dv/dt = g v: v = v_i e^{g τ}, s = s_i + v_i (e^{g τ} − 1)/g, a = g v.
        Past the last knot the last speed is held (a = 0).
        """
        t = np.asarray(t_s, dtype=float)
        tk, sk, vk = self._t, self._s, self._v
        i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 1)
        tau = t - tk[i]
        last = i == len(tk) - 1
        ip = np.minimum(i + 1, len(tk) - 1)
        if self.against == "time":
            span = np.where(last, 1.0, tk[ip] - tk[i])
            acc = np.where(last, 0.0, (vk[ip] - vk[i]) / span)
            v = vk[i] + acc * tau
            s = sk[i] + vk[i] * tau + 0.5 * acc * tau * tau
        else:
            span = np.where(last, 1.0, sk[ip] - sk[i])
            g = np.where(last, 0.0, (vk[ip] - vk[i]) / span)
            e = np.exp(g * tau)
            v = vk[i] * e
            with np.errstate(divide="ignore", invalid="ignore"):
                s = sk[i] + np.where(g != 0, vk[i] * (e - 1) / np.where(g == 0, 1, g), vk[i] * tau)
            acc = g * v
        return s, v, acc

    def time_to_distance(self, s_m):
        """Time [s] at which distance s_m [m] is reached: the inverse of `state`.

        With Δs = s − s_i in knot interval i: time table τ = 2 Δs / (v_i + √(v_i² + 2 a_i Δs))
        (the root of s_i + v_i τ + a_i τ²/2 = s, in the form without cancellation);
        distance table τ = ln(1 + g_i Δs / v_i) / g_i (Δs / v_i for g_i = 0).
        Raises ValueError for a distance a table ending at standstill never reaches.
        """
        s = _distance_arg(s_m)
        tk, sk, vk = self._t, self._s, self._v
        if vk[-1] == 0 and np.any(s > sk[-1]):
            raise ValueError(f"distance {float(np.max(s))} m is never reached: the table ends at "
                             f"{sk[-1]:.6g} m with speed 0")
        # the first knot interval whose end reaches s (standstill intervals skipped)
        i = np.clip(np.searchsorted(sk, s, side="left") - 1, 0, len(sk) - 1)
        ds = s - sk[i]
        last = i == len(sk) - 1
        ip = np.minimum(i + 1, len(sk) - 1)
        if self.against == "time":
            span = np.where(last, 1.0, tk[ip] - tk[i])
            acc = np.where(last, 0.0, (vk[ip] - vk[i]) / span)
            v0 = vk[i]
            disc = np.sqrt(np.maximum(v0 * v0 + 2 * acc * ds, 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                tau = np.where(v0 + disc > 0, 2 * ds / np.where(v0 + disc > 0, v0 + disc, 1), 0.0)
        else:
            span = np.where(last, 1.0, sk[ip] - sk[i])
            g = np.where(last, 0.0, (vk[ip] - vk[i]) / span)
            with np.errstate(divide="ignore", invalid="ignore"):
                tau = np.where(g != 0, np.log1p(g * ds / vk[i]) / np.where(g == 0, 1, g), ds / vk[i])
        return tk[i] + tau


# a speed profile: `state(t_s) -> (s_m, v_mps, a_mps2)` (sim.scenario.SpeedConfig.build makes one)
SpeedProfile = ConstantSpeed | ConstantAcceleration | SpeedTable
