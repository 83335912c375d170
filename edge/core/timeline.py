"""One timeline: ADC sample counter ↔ monotonic clock ↔ GPS fixes → position per sample.

Three estimates, all streaming with fixed memory:

1. **ADC clock** (`ClockFit`). Each `SampleBlock` gives one point: the counter of
   its last row and the `time.monotonic()` when the frame holding it arrived. The
   receive time is the emission time plus a latency that is never negative and
   jitters by milliseconds (bus, USB, scheduler). The fit keeps, per bin of
   `bin_s` seconds, the point of least delay (the lower envelope of
   ``t_rx - c / f_nominal``), and fits ``t = a + b (c - c_ref)`` by least squares to
   the bins of the last `window_s` seconds, twice dropping bins more than
   3 × 1.4826 × MAD above the line (bins whose every frame was delayed by a stall).
   The ADC's true rate is ``1 / b`` (its crystal may be ±200 ppm off and drift);
   sample ``c`` was taken at ``a + b (c - c_ref)`` on the monotonic clock.

2. **GPS onto the same clock**. A fix's UTC is mapped to monotonic time by the
   offset ``O = max over the last fixes of (utc - t_rx)``: the sentence that
   arrived with the least delay fixes it (any remaining constant latency of the
   receiver is a constant time shift, i.e. a constant position shift of at most
   v × latency; it does not change spectra). Fixes without a date (receivers
   that send GGA only) are placed at their receive time.

3. **Position along the track** (the run's signed distance, m). The fixes' speed
   gets the sign of the direction of travel: it turns negative when, after a stop,
   the course comes back more than `reverse_course_deg` from the course before it
   (a tram reversing: its position then decreases and the derivation discards
   those segments as "reversing"). Between two
   consecutive valid fixes a and b less than `max_fix_gap_s` apart, with speeds
   v_a, v_b, the speed is taken as linear in time, so

       s(t) = s_a + v_a τ + (v_b − v_a) τ² / (2 Δt),   τ = t − t_a,   Δt = t_b − t_a,

   exact for constant acceleration, with s_b − s_a = (v_a + v_b) Δt / 2 (the
   trapezoid integral of the fixes' speed). Without speeds (GGA-only receivers)
   s is linear between fixes over their geodesic distance. The geodesic distance
   between fixes (haversine on the WGS84 mean radius) checks the integral: summed
   over `distance_check_s`, a disagreement beyond ``distance_check_abs_m +
   distance_check_rel × distance`` is counted (`status()['distance_mismatches']`). Samples between fixes further apart
   than `max_fix_gap_s` (tunnels; invalid fixes count as absent), or before the
   first fix, get position NaN ("unpositioned": the derivation discards their
   segments as "gps-gap"); across such a gap s continues by the geodesic distance.
   With `chainage_fn(lat, lon) -> chainage_m` (e.g. `edge.route.Route.project`'s
   chainage) the fixes' chainages are used instead and s(t) only shapes the
   interpolation between them (NaN chainage = off route = unpositioned).

Streaming API: `push_block`, `push_fix`, `pop` → `PositionedBlock`s in order, as
soon as every sample of a block is decided (a fix after it has arrived, or so
much time passed that any later fix would be beyond the gap limit). Memory is
bounded: blocks wait at most `max_pending_s`, fixes are pruned behind the oldest
pending sample, the clock fit holds `window_s / bin_s` points.

The effective sample rate (valid samples per second over the clock window) is
measured all the time; below `min_rate_hz` (default ``2 v_max / λ_min`` =
1333.3 Hz for 20 m/s and 30 mm, which the method rounds to 1.34 kHz) every popped
block carries the flag "below-min-rate" and `status()` says so. A configured
nominal rate below it is refused (`check_sample_rate`).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from drivers.types import SampleBlock
from edge.core.params import SampleRateError, min_sample_rate_hz

EARTH_MEAN_RADIUS_M = 6371008.8   # IUGG mean radius R1 of WGS84

__all__ = ["min_sample_rate_hz", "check_sample_rate", "haversine_m", "ClockFit", "TimelineConfig",
           "PositionedBlock", "Timeline", "SampleRateError"]


# the one sampling rule and its error live with the parameters (edge.core.params)


def check_sample_rate(rate_hz: float, min_rate_hz: float | None = None) -> None:
    """Refuse a configured rate below the minimum (SampleRateError naming both)."""
    m = min_sample_rate_hz() if min_rate_hz is None else float(min_rate_hz)
    if not (rate_hz >= m):
        raise SampleRateError(
            f"sample rate {rate_hz:g} Hz is below the method's minimum {m:.1f} Hz "
            f"(2 v_max / lambda_min); raise the ADC's rate or lower v_max")


def haversine_m(lat1_deg, lon1_deg, lat2_deg, lon2_deg):
    """Great-circle distance on the WGS84 mean sphere, m (vectorised).

    d = 2 R asin( sqrt( sin²(Δφ/2) + cos φ1 cos φ2 sin²(Δλ/2) ) ), R = 6 371 008.8 m.
    Differs from the ellipsoidal geodesic by < 0.5 %; enough for a check.
    """
    p1, p2 = np.radians(lat1_deg), np.radians(lat2_deg)
    dp = p2 - p1
    dl = np.radians(np.asarray(lon2_deg) - np.asarray(lon1_deg))
    h = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_MEAN_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


class ClockFit:
    """Robust, continuous fit of the ADC counter against the monotonic clock.

    Parameters
    ----------
    nominal_rate_hz : float
        The ADC's nominal rate (start value and reference for the envelope).
    window_s : float
        Length of the fit window, s of receive time.
    bin_s : float
        Envelope bin, s: one point (the least delayed) per bin.
    """

    def __init__(self, nominal_rate_hz: float, window_s: float = 60.0, bin_s: float = 0.25) -> None:
        if not nominal_rate_hz > 0:
            raise ValueError(f"nominal_rate_hz must be > 0, got {nominal_rate_hz}")
        self.nominal_rate_hz = float(nominal_rate_hz)
        self.window_s = float(window_s)
        self.bin_s = float(bin_s)
        self._bins: collections.deque = collections.deque(maxlen=max(4, int(window_s / bin_s)))
        self.reset()

    def reset(self) -> None:
        self._bins.clear()
        self._cur_bin: int | None = None
        self._cur: tuple[float, int, float] | None = None   # (residual, counter, t)
        self.last_counter: int | None = None
        self._a = math.nan
        self._b = 1.0 / self.nominal_rate_hz
        self._c_ref = 0
        self._dirty = False
        self.residual_s = math.nan

    def add(self, counter: int, t_rx_s: float) -> None:
        """One (counter, receive time) point; a counter going backwards resets."""
        if self.last_counter is not None and counter < self.last_counter:
            self.reset()
        self.last_counter = int(counter)
        r = t_rx_s - counter / self.nominal_rate_hz
        b = math.floor(t_rx_s / self.bin_s)
        if self._cur_bin is None or b != self._cur_bin:
            if self._cur is not None:
                self._bins.append(self._cur)
            self._cur_bin = b
            self._cur = (r, int(counter), float(t_rx_s))
            self._dirty = True      # refit once per bin: the fit is a few hundred points
        elif r < self._cur[0]:
            self._cur = (r, int(counter), float(t_rx_s))
            if len(self._bins) < 3:
                self._dirty = True

    def _points(self) -> tuple[np.ndarray, np.ndarray]:
        pts = list(self._bins) + ([self._cur] if self._cur is not None else [])
        if not pts:
            return np.empty(0, np.int64), np.empty(0)
        t_last = pts[-1][2]
        pts = [p for p in pts if p[2] >= t_last - self.window_s]
        return np.array([p[1] for p in pts], np.int64), np.array([p[2] for p in pts])

    def _fit(self) -> None:
        """Refit t = a + b (c − c_ref) [s] (b = 1 / rate, s per count) to the envelope points.

        Least squares, up to three passes, each dropping the points more than
        3 · max(1.4826 · MAD, 10 µs) above the median residual (late arrivals; the
        envelope is the earliest). Under 3 points or 2 bins of counter span: the
        nominal slope through the least delayed point.
        """
        if not self._dirty:
            return
        self._dirty = False
        c, t = self._points()
        if c.size == 0:
            return
        self._c_ref = int(c[-1])
        x = (c - self._c_ref).astype(np.float64)
        if c.size < 3 or (c[-1] - c[0]) < self.nominal_rate_hz * 2 * self.bin_s:
            # too short to see the rate: nominal slope through the least delayed point
            b = 1.0 / self.nominal_rate_hz
            self._b = b
            self._a = float(np.min(t - b * x))
            self.residual_s = math.nan
            return
        keep = np.ones(c.size, bool)
        for _ in range(3):
            xa, ta = x[keep], t[keep]
            # the least-squares line in closed form (normal equations about the means;
            # np.linalg.lstsq per refit was about 9 % of a replay: docs/performance.md)
            xm, tm = xa.mean(), ta.mean()
            dx = xa - xm
            sxx = float(dx @ dx)
            b = float(dx @ (ta - tm)) / sxx if sxx > 0 else 1.0 / self.nominal_rate_hz
            a = tm - b * xm
            e = t - (a + b * x)
            med = np.median(e[keep])
            mad = 1.4826 * np.median(np.abs(e[keep] - med))
            new_keep = e <= med + 3 * max(mad, 1e-5)
            if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        self._a, self._b = float(a), float(b)
        self.residual_s = float(np.std(e[keep]))

    @property
    def ready(self) -> bool:
        return self._cur is not None

    @property
    def rate_hz(self) -> float:
        """The ADC's measured rate on the monotonic clock, Hz."""
        self._fit()
        return 1.0 / self._b

    def times(self, counters) -> np.ndarray:
        """Monotonic time of each sample counter, s."""
        self._fit()
        return self._a + self._b * (np.asarray(counters, np.float64) - self._c_ref)


@dataclass(frozen=True)
class TimelineConfig:
    """Timeline parameters.

    Attributes
    ----------
    max_fix_gap_s : float
        Longest interval between two valid fixes across which samples are still
        positioned, s.
    fix_wait_s : float
        How long past a sample's time a fix may still arrive (NMEA latency plus the
        parser's epoch assembly), s.
    min_rate_hz : float
        The method's minimum sample rate (default 2 v_max / λ_min = 1333.3 Hz).
    clock_window_s, clock_bin_s : float
        See `ClockFit`.
    max_pending_s : float
        Longest a block waits for fixes before it is released unpositioned, s.
    distance_check_abs_m, distance_check_rel : float
        Tolerance of the integrated-speed vs geodesic-distance check.
    utc_window : int
        Fixes over which the UTC offset is taken.
    gps_latency_s : float
        The receiver's known constant output latency (fix epoch to first byte of
        its sentence), s, subtracted; it cannot be measured from the stream (see
        the module docstring), 0 unless the receiver's data sheet gives it.
    distance_check_s : float
        Interval over which integrated speed and geodesic distance are compared, s.
    reverse_course_deg, course_min_speed_mps, stop_speed_mps : float
        Direction of travel: after a stop (speed below `stop_speed_mps`), a course
        more than `reverse_course_deg` from the last course seen while moving
        (faster than `course_min_speed_mps`) reverses the sign of the speed.
    """

    max_fix_gap_s: float = 3.0
    fix_wait_s: float = 2.0
    min_rate_hz: float = field(default_factory=min_sample_rate_hz)
    clock_window_s: float = 60.0
    clock_bin_s: float = 0.25
    max_pending_s: float = 30.0
    distance_check_abs_m: float = 3.0
    distance_check_rel: float = 0.2
    utc_window: int = 64
    gps_latency_s: float = 0.0
    distance_check_s: float = 5.0
    reverse_course_deg: float = 135.0
    course_min_speed_mps: float = 1.0
    stop_speed_mps: float = 0.3

    def __post_init__(self) -> None:
        for k in ("max_fix_gap_s", "fix_wait_s", "min_rate_hz", "clock_window_s", "clock_bin_s",
                  "max_pending_s"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TimelineConfig.{k} must be a number > 0, got {v!r}")
        if self.max_pending_s < self.max_fix_gap_s + self.fix_wait_s:
            raise ValueError("TimelineConfig.max_pending_s must be >= max_fix_gap_s + fix_wait_s")


@dataclass(frozen=True, eq=False)
class PositionedBlock:
    """A `SampleBlock` with its samples placed in time and along the track.

    Attributes
    ----------
    block : SampleBlock
    time_s : ndarray (n,)
        Monotonic time of each sample, s.
    position_m : ndarray (n,)
        Distance along the track (or route chainage), m; NaN = unpositioned.
    utc_s : ndarray (n,)
        UTC, POSIX s (NaN before the GPS gave a date).
    speed_mps : ndarray (n,)
        Speed interpolated from the fixes, m/s (NaN where unpositioned or unknown).
    flags : tuple of str
        "below-min-rate" when the measured rate is below the minimum.
    off_route : ndarray (n,) of bool, or None
        With a `chainage_fn`: True where the position is NaN because a bracketing
        fix was off the route (its chainage NaN), not because of a GPS gap; the
        derivation reports those segments "off-route" (edge.route_sections).
    """

    block: SampleBlock
    time_s: np.ndarray
    position_m: np.ndarray
    utc_s: np.ndarray
    speed_mps: np.ndarray
    flags: tuple[str, ...] = ()
    off_route: np.ndarray | None = None

    @property
    def accel_mps2(self) -> np.ndarray:
        return self.block.accel_mps2

    @property
    def valid(self) -> np.ndarray:
        return self.block.valid


class Timeline:
    """Streaming timeline (see the module docstring).

    Parameters
    ----------
    config : TimelineConfig
    nominal_rate_hz : float, optional
        The configured ADC rate; refused (SampleRateError) below `config.min_rate_hz`.
        Otherwise taken from the first block.
    chainage_fn : callable (lat_deg, lon_deg) -> chainage_m, optional
    """

    _MAX_FIXES = 4096

    def __init__(self, config: TimelineConfig | None = None, nominal_rate_hz: float | None = None,
                 chainage_fn: Callable[[float, float], float] | None = None) -> None:
        self.config = config or TimelineConfig()
        if nominal_rate_hz is not None:
            check_sample_rate(nominal_rate_hz, self.config.min_rate_hz)
        self.nominal_rate_hz = nominal_rate_hz
        self.chainage_fn = chainage_fn
        self.clock: ClockFit | None = None
        self._pending: collections.deque[SampleBlock] = collections.deque()
        # valid fixes, in time order: t (monotonic), s (m), v (m/s), chainage, lat, lon
        self._fx: list[tuple[float, float, float, float, float, float]] = []
        self._offsets: collections.deque = collections.deque(maxlen=self.config.utc_window)
        self._latest_s = -math.inf
        # (receive time, valid samples, samples) of the last blocks, for the effective rate
        self._valid_hist: collections.deque = collections.deque(maxlen=1024)
        self._last_end_counter: int | None = None
        self._fx_arr: np.ndarray | None = None     # self._fx as an array, rebuilt on change
        self._check_speed_m = self._check_geo_m = self._check_t_s = 0.0
        self._valid_sum = 0
        self._direction = 1.0
        self._ref_course: float | None = None
        self._stopped = False
        self._stop_t: float | None = None
        self._stop_v = 0.0
        self.counts = collections.Counter()

    # ------------------------------------------------------------------ input
    def push_block(self, block: SampleBlock) -> None:
        if self.clock is None or (self.nominal_rate_hz is None
                                  and block.sample_rate_hz != self.clock.nominal_rate_hz):
            # first block, or the ADC announced another rate: a new clock fit
            rate = self.nominal_rate_hz or block.sample_rate_hz
            if self.clock is not None:
                self.counts["rate_changes"] += 1
            self.clock = ClockFit(rate, self.config.clock_window_s, self.config.clock_bin_s)
        if self._last_end_counter is not None and block.first_counter < self._last_end_counter:
            self.counts["adc_restarts"] += 1
            self._valid_hist.clear()
            self._valid_sum = 0
        self._last_end_counter = block.end_counter
        self.clock.add(block.end_counter - 1, block.receive_monotonic_s)
        if len(self._valid_hist) == self._valid_hist.maxlen:
            self._valid_sum -= self._valid_hist[0][1]
        nv = int(np.count_nonzero(block.valid))
        self._valid_hist.append((block.receive_monotonic_s, nv, block.n_samples))
        self._valid_sum += nv
        self._latest_s = max(self._latest_s, block.receive_monotonic_s)
        self._pending.append(block)
        self.counts["blocks_in"] += 1

    def push_fix(self, fix) -> None:
        """A `drivers.nmea.Fix` (only valid fixes with a position are used)."""
        self.counts["fixes_in"] += 1
        if not math.isfinite(fix.receive_monotonic_s):
            self.counts["fixes_without_time"] += 1
            return
        self._latest_s = max(self._latest_s, fix.receive_monotonic_s)
        if not (fix.valid and math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
            # void fixes often carry a wrong date/time too: they never set the UTC offset
            self.counts["fixes_invalid"] += 1
            return
        if math.isfinite(fix.utc_s):
            self._offsets.append(fix.utc_s - fix.receive_monotonic_s)
        if math.isfinite(fix.utc_s) and self._offsets:
            t = fix.utc_s - self._utc_offset()
        else:
            t = fix.receive_monotonic_s - self.config.gps_latency_s
        if self._fx and t <= self._fx[-1][0]:
            self.counts["fixes_out_of_order"] += 1
            return
        v = fix.speed_mps if (math.isfinite(fix.speed_mps) and fix.speed_mps >= 0) else math.nan
        self._direction_update(t, v, fix.course_deg)
        if math.isfinite(v):
            v = self._direction * v
        ch = math.nan
        if self.chainage_fn is not None:
            try:
                ch = float(self.chainage_fn(fix.lat_deg, fix.lon_deg))
            except (ValueError, ArithmeticError):
                ch = math.nan
        if self._fx:
            prev = self._fx[-1]
            t0, s0, v0, _, la0, lo0 = prev
            dt = t - t0
            geo = float(haversine_m(la0, lo0, fix.lat_deg, fix.lon_deg))
            ds = self._increment(prev, t, v, fix.lat_deg, fix.lon_deg, geo_m=geo)
            if dt <= self.config.max_fix_gap_s and math.isfinite(v0) and math.isfinite(v):
                self._check_speed_m += abs(ds)
                self._check_geo_m += geo
                self._check_t_s += dt
                if self._check_t_s >= self.config.distance_check_s:
                    a, b = self._check_speed_m, self._check_geo_m
                    if abs(a - b) > self.config.distance_check_abs_m + self.config.distance_check_rel * max(a, b):
                        self.counts["distance_mismatches"] += 1
                    self._check_speed_m = self._check_geo_m = self._check_t_s = 0.0
            else:
                if dt > self.config.max_fix_gap_s:
                    self.counts["fix_gaps"] += 1
                self._check_speed_m = self._check_geo_m = self._check_t_s = 0.0
            s = s0 + ds
        else:
            s = 0.0
        self._fx.append((t, s, v, ch, fix.lat_deg, fix.lon_deg))
        self.counts["fixes_used"] += 1
        if len(self._fx) > self._MAX_FIXES:
            del self._fx[: len(self._fx) - self._MAX_FIXES]
        self._fx_arr = None

    def _direction_update(self, t: float, v: float, course_deg: float) -> None:
        """Track the direction of travel (see TimelineConfig); on a reversal the
        fixes since the stop, whose sign was provisional, are re-signed."""
        c = self.config
        if not math.isfinite(v):
            return
        if v < c.stop_speed_mps:
            # the stop is the slowest fix (within GPS speed noise, 0.05 m/s) since braking:
            # fixes after it may already be going the other way
            if not self._stopped or v <= self._stop_v + 0.05:
                self._stop_t = t
                self._stop_v = v if not self._stopped else min(self._stop_v, v)
            self._stopped = True
            return
        if v < c.course_min_speed_mps or not math.isfinite(course_deg):
            return
        ref = self._ref_course
        if ref is None:
            self._ref_course = course_deg
        else:
            diff = abs((course_deg - ref + 180.0) % 360.0 - 180.0)
            if diff > c.reverse_course_deg and self._stopped:
                self._direction = -self._direction
                self.counts["reversals"] += 1
                self._ref_course = course_deg
                self._resign_since(self._stop_t)
            elif diff < 180.0 - c.reverse_course_deg:
                self._ref_course = course_deg   # follows curves
        self._stopped = False
        self._stop_t = None

    def _resign_since(self, t0: float | None) -> None:
        if t0 is None:
            return
        fx = self._fx
        i0 = next((i for i, f in enumerate(fx) if f[0] > t0), len(fx))
        for i in range(max(i0, 1), len(fx)):
            t, _, v, ch, la, lo = fx[i]
            v = -v if math.isfinite(v) else v
            fx[i] = (t, fx[i - 1][1] + self._increment(fx[i - 1], t, v, la, lo), v, ch, la, lo)
        self._fx_arr = None

    def _increment(self, prev, t: float, v: float, lat: float, lon: float, geo_m: float | None = None) -> float:
        """Signed distance from fix `prev` to a fix (t [s], v [m/s], lat, lon [deg]), m.

        Trapezoidal integral of the signed speeds, ½ (v_prev + v) Δt, when both are
        known and Δt ≤ max_fix_gap_s; otherwise the great-circle distance (`geo_m`
        if the caller has it) with the current direction's sign. One rule for a new
        fix and for re-signing fixes after a reversal.
        """
        t0, _, v0, _, la0, lo0 = prev
        dt = t - t0
        if dt <= self.config.max_fix_gap_s and math.isfinite(v0) and math.isfinite(v):
            return 0.5 * (v0 + v) * dt
        if geo_m is None:
            geo_m = float(haversine_m(la0, lo0, lat, lon))
        return self._direction * geo_m

    # ------------------------------------------------------------------ output
    def _utc_offset(self) -> float:
        """UTC minus monotonic time, s (the least-delayed sentence, less the known latency)."""
        return (max(self._offsets) + self.config.gps_latency_s) if self._offsets else math.nan

    def _positions(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Position [m], speed [m/s] and off-route mask at monotonic times t [s].

        Between the fixes a, b bracketing a sample (t_a ≤ t < t_b, Δt = t_b − t_a ≤
        max_fix_gap_s, τ = t − t_a): with both speeds known, constant acceleration,
        s = s_a + v_a τ + (v_b − v_a) τ² / (2 Δt), v = v_a + (v_b − v_a) τ / Δt;
        otherwise linear in time. With a `chainage_fn` the same fraction of the way
        is taken between the fixes' chainages, c = c_a + (c_b − c_a)(s − s_a)/(s_b − s_a).
        NaN outside any such bracket; the speed is |v| (the sign is in the position).
        """
        n = t.size
        pos = np.full(n, np.nan)
        spd = np.full(n, np.nan)
        off_route = np.zeros(n, bool) if self.chainage_fn is not None else None
        if len(self._fx) < 2:
            return pos, spd, off_route
        if self._fx_arr is None:
            self._fx_arr = np.array(self._fx)
        fx = self._fx_arr
        ft, fs, fv, fc = fx[:, 0], fx[:, 1], fx[:, 2], fx[:, 3]
        j = np.searchsorted(ft, t, side="right")   # ft[j-1] <= t < ft[j]
        a = j - 1
        ok = (a >= 0) & (j < ft.size)
        a_ok, b_ok = a[ok], j[ok]
        # a sample exactly at the last fix
        at_last = (a == ft.size - 1) & (t == ft[-1])
        dt = ft[b_ok] - ft[a_ok]
        ok_idx = np.flatnonzero(ok)
        close = dt <= self.config.max_fix_gap_s
        ok_idx, a_ok, b_ok, dt = ok_idx[close], a_ok[close], b_ok[close], dt[close]
        tau = t[ok_idx] - ft[a_ok]
        va, vb = fv[a_ok], fv[b_ok]
        have_v = np.isfinite(va) & np.isfinite(vb)
        frac_lin = tau / dt
        s_lin = fs[a_ok] + (fs[b_ok] - fs[a_ok]) * frac_lin
        s_kin = fs[a_ok] + va * tau + (vb - va) * tau ** 2 / (2 * dt)
        s = np.where(have_v, s_kin, s_lin)
        v = np.where(have_v, va + (vb - va) * frac_lin, (fs[b_ok] - fs[a_ok]) / dt)
        v = np.abs(v)   # speed_mps is a magnitude; the direction is in the position
        if self.chainage_fn is not None:
            ca, cb = fc[a_ok], fc[b_ok]
            span = fs[b_ok] - fs[a_ok]
            w = np.where(span != 0, (s - fs[a_ok]) / np.where(span != 0, span, 1.0), frac_lin)
            s = ca + (cb - ca) * w
        pos[ok_idx] = s
        spd[ok_idx] = v
        if at_last.any():
            pos[at_last] = fc[-1] if self.chainage_fn is not None else fs[-1]
            spd[at_last] = fv[-1]
        if off_route is not None:
            # unpositioned because a bracketing fix was off the route, not a GPS gap
            off_route[ok_idx] = ~(np.isfinite(fc[a_ok]) & np.isfinite(fc[b_ok]))
        return pos, spd, off_route

    def _decided(self, t_last: float) -> bool:
        # after a stop, fixes are provisional until the direction is known again
        t_certain = self._fx[-1][0] if self._fx else -math.inf
        if self._stopped and self._stop_t is not None:
            t_certain = min(t_certain, self._stop_t)
        if t_certain >= t_last:
            return True
        return self._latest_s >= t_last + self.config.max_fix_gap_s + self.config.fix_wait_s

    def pop(self, force: bool = False) -> list[PositionedBlock]:
        """Blocks whose every sample is now positioned or known unpositioned.

        `force`: release everything pending (end of a run) with what is known.
        """
        out: list[PositionedBlock] = []
        if self.clock is None:
            return out
        flags = ("below-min-rate",) if self.below_min_rate else ()
        off = self._utc_offset()
        while self._pending:
            blk = self._pending[0]
            t = self.clock.times(blk.counters)
            too_old = self._latest_s - t[0] > self.config.max_pending_s
            if not (force or too_old or self._decided(float(t[-1]))):
                break
            self._pending.popleft()
            pos, spd, off_route = self._positions(t)
            utc = t + off
            if too_old and not self._decided(float(t[-1])):
                self.counts["blocks_released_waiting"] += 1
            out.append(PositionedBlock(blk, t, pos, utc, spd, flags, off_route))
            self.counts["samples_out"] += blk.n_samples
            self.counts["samples_unpositioned"] += int(np.count_nonzero(np.isnan(pos)))
        self._prune()
        return out

    def _prune(self) -> None:
        # keep the last fix before the oldest pending sample and everything after
        if not self._fx or self.clock is None:
            return
        c0 = self._pending[0].first_counter if self._pending else self._last_end_counter
        if c0 is None:
            return
        # 1 s of margin: the clock fit may still move the next samples' times a little
        t0 = float(self.clock.times([c0])[0]) - 1.0
        ft = [f[0] for f in self._fx]
        i = int(np.searchsorted(ft, t0, side="right")) - 1
        if i > 0:
            del self._fx[:i]
            self._fx_arr = None

    # ------------------------------------------------------------------ status
    @property
    def rate_hz(self) -> float:
        return self.clock.rate_hz if self.clock is not None else math.nan

    @property
    def effective_rate_hz(self) -> float:
        """Valid samples per second over the clock window (lost samples excluded)."""
        h = self._valid_hist
        if len(h) < 2 or h[-1][0] <= h[0][0]:
            return math.nan
        # samples after the first block's receive time, over the time since it
        return (self._valid_sum - h[0][1]) / (h[-1][0] - h[0][0])

    @property
    def below_min_rate(self) -> bool:
        r = self.effective_rate_hz
        return bool(math.isfinite(r) and r < self.config.min_rate_hz)

    def status(self) -> dict:
        nom = self.clock.nominal_rate_hz if self.clock else math.nan
        rate = self.rate_hz
        return {
            "rate_hz": rate,
            "rate_offset_ppm": (rate / nom - 1) * 1e6 if self.clock else math.nan,
            "effective_rate_hz": self.effective_rate_hz,
            "min_rate_hz": self.config.min_rate_hz,
            "below_min_rate": self.below_min_rate,
            "clock_residual_ms": (self.clock.residual_s * 1e3) if self.clock else math.nan,
            "utc_offset_s": self._utc_offset(),
            "pending_blocks": len(self._pending),
            "fixes_held": len(self._fx),
            **{k: int(v) for k, v in self.counts.items()},
        }
