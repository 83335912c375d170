"""One timeline: ADC sample counter and GPS UTC, tied through the host's receive times → position per sample.

The timing model is docs/timing.md. Samples are placed by the ADC's own counter,
positions are functions of the fixes' own UTC; the host's receive times (the kernel's
timestamp of a CAN frame where the bus gives one, else `time.monotonic()` at reading)
only tie the two clocks together. All streaming, in fixed memory:

1. **ADC clock** (`ClockFit`, a `LowerEnvelope`). Each `SampleBlock` gives one point:
   the counter of its last row and the receive time of the frame holding it, which is
   the emission time plus a delay that is never negative (bus, USB, scheduler, a
   stall). Per bin of `clock_bin_s` the least-delayed point is kept over
   `clock_window_s`; the line is their lower envelope (`envelope_line`: the linear
   programme min Σ (t_i − line) with every point on or above the line), not their
   mean, its slope within ±`max_rate_offset_ppm` of nominal. The ADC's rate on the
   host clock is its inverse slope.

2. **GPS clock** (a `LowerEnvelope` of (fix UTC, receive time of its first sentence)):
   the same, nominal slope 1, within ±`max_host_drift_ppm`. Fixes are placed at their
   own UTC (without a date: their time of day, unwrapped at midnight; without any time:
   their receive time through this envelope), so a late sentence never moves its fix.
   The one mapping sample counter → UTC (`SlewedMapping`) follows the estimate
   G⁻¹(H(c) + gps_latency_s) without ever stepping: block by block only its slope
   changes, by at most `max_slew_ppm`. The remaining constant latencies (the ADC's
   frame to the kernel, the receiver's fix to its first byte and that sentence's time
   on the line) are a constant time shift, i.e. a constant position shift of at most
   v × latency; they do not change spectra, and no stream can show them.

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
pending sample, each envelope holds `clock_window_s / clock_bin_s` points.

The effective sample rate (valid samples per second over the clock window) is
measured all the time; below `min_rate_hz` (default ``2 v_max / λ_min`` =
1333.3 Hz for 20 m/s and 30 mm, which the method rounds to 1.34 kHz) every popped
block carries the flag "below-min-rate" and `status()` says so. A configured
nominal rate below it is refused (`check_sample_rate`).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.types import SampleBlock
from edge.core.params import SampleRateError, min_sample_rate_hz

EARTH_MEAN_RADIUS_M = 6371008.8   # IUGG mean radius R1 of WGS84

__all__ = ["ClockFit", "LowerEnvelope", "PositionedBlock", "SampleRateError", "SlewedMapping", "Timeline",
           "TimelineConfig", "check_sample_rate", "envelope_line", "haversine_m", "min_sample_rate_hz"]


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


def envelope_line(x: np.ndarray, r: np.ndarray, max_slope: float, at: float | None = None) -> tuple[float, float]:
    """The line ``r = alpha + beta x`` under every point that is highest at x = `at`.

    With `at` the mean x it solves the linear programme  min Σ (r_i − alpha − beta x_i)
    subject to  r_i ≥ alpha + beta x_i,  |beta| ≤ max_slope  (the lower envelope of
    one-sided delays: docs/timing.md); with another `at` it is the highest lower bound
    at that x. For a slope beta the highest line below the points has
    alpha(beta) = min_i (r_i − beta x_i); its value at `at` is
    f(beta) = min_i (r_i − beta (x_i − at)), concave in beta with the subgradient
    −(x_i* − at) of the point i* that attains the minimum: f is maximal where the
    touching point crosses `at`, i.e. on the edge of the lower convex hull over `at`.
    Found by bisection on that sign (to 1e-6 of max_slope), then alpha. One point, or
    max_slope 0: beta = 0.

    Parameters: x (n,), r (n,) [any units]; max_slope [r per x]; at [x units].
    Returns (alpha, beta). Pure.
    """
    if x.size == 1 or max_slope <= 0:
        return float(np.min(r)), 0.0
    xc = x - (float(np.mean(x)) if at is None else float(at))

    def touch_x(beta: float) -> float:
        return float(xc[(r - beta * xc).argmin()])

    lo, hi = -max_slope, max_slope
    if touch_x(hi) < 0:
        beta = hi             # still rising at the bound
    elif touch_x(lo) > 0:
        beta = lo
    else:
        while hi - lo > 1e-6 * max_slope:
            mid = 0.5 * (lo + hi)
            if touch_x(mid) < 0:
                lo = mid
            else:
                hi = mid
        beta = 0.5 * (lo + hi)
    return float(np.min(r - beta * x)), beta


class LowerEnvelope:
    """A sender's own clock x seen through the host's receive times y, in fixed memory.

    Every arrival is ``y = a + b x + d`` with a delay ``d ≥ 0`` (bus, kernel,
    scheduler, a stall of the whole process): the line is the lower envelope of the
    points, not their mean (docs/timing.md). Per bin of `bin_s` seconds of receive
    time the point of least residual ``r = y − b_nom x`` is kept (a ring of
    ``window_s / bin_s`` bins); the line is `envelope_line` of the kept points of the
    last `window_s` seconds, its slope held within ``b_nom (1 ± max_slope_offset)``.

    Parameters
    ----------
    nominal_slope : float
        b_nom, y units per x unit (1 / nominal rate for a sample counter, 1 for UTC s).
    window_s, bin_s : float
        The fit window and the envelope bin, s of receive time.
    max_slope_offset : float
        Largest relative slope offset believed (the crystal's tolerance), e.g. 1e-3.
    """

    def __init__(self, nominal_slope: float, window_s: float = 120.0, bin_s: float = 0.25,
                 max_slope_offset: float = 1e-3) -> None:
        if not (nominal_slope > 0 and math.isfinite(nominal_slope)):
            raise ValueError(f"nominal_slope must be > 0, got {nominal_slope!r}")
        if not (window_s > 0 and bin_s > 0 and max_slope_offset >= 0):
            raise ValueError(f"window_s, bin_s must be > 0 and max_slope_offset >= 0, got "
                             f"{window_s!r}, {bin_s!r}, {max_slope_offset!r}")
        self.nominal_slope = float(nominal_slope)
        self.window_s = float(window_s)
        self.bin_s = float(bin_s)
        self.max_slope_offset = float(max_slope_offset)
        # the kept points, oldest first: a ring of fixed size (x − x0, residual, y)
        self._cap = max(4, math.ceil(window_s / bin_s) + 1)
        self._ring = np.zeros((self._cap, 3))
        self.reset()

    def reset(self) -> None:
        self._head = 0                  # next slot to write
        self._n = 0                     # closed bins held
        self._x0: float | None = None
        self._cur_bin: int | None = None
        self._cur: tuple[float, float, float] | None = None   # the open bin's point
        self._last_x = -math.inf
        self._line: tuple[float, float] | None = None          # (alpha, beta) on (x − x0, residual)
        self._delays: np.ndarray = np.empty(0)
        self._split_lines: tuple[float, float, float, float] | None = None
        self._median = math.nan
        self._xs: np.ndarray = np.empty(0)
        self._rs: np.ndarray = np.empty(0)
        self._local: dict[float, float] = {}
        self._ln: tuple[float, float, float] | None = None
        self._dirty = False

    @property
    def ready(self) -> bool:
        return self._cur is not None

    @property
    def n_points(self) -> int:
        return self._n + (self._cur is not None)

    def add(self, x: float, y: float) -> bool:
        """One arrival: sender's time x, receive time y [s]. False (ignored) unless x increases."""
        x, y = float(x), float(y)
        if not (math.isfinite(x) and math.isfinite(y)):
            return False
        if self._x0 is None:
            self._x0 = x
        xr = x - self._x0
        if xr <= self._last_x:
            return False
        self._last_x = xr
        r = y - self.nominal_slope * xr
        b = math.floor(y / self.bin_s)
        if self._cur is None or b != self._cur_bin:
            if self._cur is not None:
                self._ring[self._head] = self._cur
                self._head = (self._head + 1) % self._cap
                self._n = min(self._n + 1, self._cap)
            self._cur_bin = b
            self._cur = (xr, r, y)
            self._dirty = True      # the window moved: refit (once per bin)
        elif r < self._cur[1]:
            self._cur = (xr, r, y)
            # a lower point of the open bin changes the line only if it lies below it
            if self._line is None or r < self._line[0] + self._line[1] * xr:
                self._dirty = True
        return True

    def _points(self) -> tuple[np.ndarray, np.ndarray]:
        """(x − x0, residual) of the kept points of the last window_s, oldest first."""
        assert self._cur is not None
        i0 = (self._head - self._n) % self._cap
        idx = (i0 + np.arange(self._n)) % self._cap
        pts = np.vstack((self._ring[idx], np.asarray(self._cur)[None, :]))
        pts = pts[pts[:, 2] >= self._cur[2] - self.window_s]
        return pts[:, 0], pts[:, 1]

    def _fit(self) -> tuple[float, float] | None:
        if self._cur is None:
            return None
        if self._dirty or self._line is None:
            assert self._x0 is not None
            self._dirty = False
            x, r = self._xs, self._rs = self._points()
            self._line = envelope_line(x, r, self.max_slope_offset * self.nominal_slope)
            self._delays = r - (self._line[0] + self._line[1] * x)
            self._split_lines = None
            self._median = math.nan
            self._local = {}
            self._ln = (self._x0, self._line[0], self.nominal_slope + self._line[1])
        return self._line

    def line(self) -> tuple[float, float, float] | None:
        """(x0, a, b): ``y = a + b (x − x0)``, or None before the first point."""
        if self._cur is None:
            return None
        if self._dirty or self._line is None:
            self._fit()
        return self._ln

    @property
    def slope(self) -> float:
        """b: y units per x unit (the nominal one before the first point)."""
        ln = self.line()
        return self.nominal_slope if ln is None else ln[2]

    def at(self, x):
        """y on the envelope at x (array or float); NaN before the first point."""
        ln = self.line()
        if ln is None:
            return math.nan if isinstance(x, (float, int)) else np.full(np.shape(x), np.nan)
        x0, a, b = ln
        if isinstance(x, (float, int)):
            return a + b * (x - x0)
        return a + b * (np.asarray(x, np.float64) - x0)

    def inverse(self, y: float) -> float:
        """x at which the envelope reaches y; NaN before the first point."""
        ln = self.line()
        if ln is None:
            return math.nan
        x0, a, b = ln
        return x0 + (float(y) - a) / b

    def local_at(self, x: float) -> float:
        """y of the highest lower bound at x itself (`envelope_line` at x): within the
        kept points the lower hull's value, tighter than the window's line, whose slope
        error grows with the distance from the window's middle. Outside them, the line."""
        if self._fit() is None or self._x0 is None:
            return math.nan
        xr = float(x) - self._x0
        xs = self._xs
        if not (xs[0] < xr < xs[-1]):
            return float(self.at(float(x)))
        v = self._local.get(xr)
        if v is None:
            a, b = envelope_line(xs, self._rs, self.max_slope_offset * self.nominal_slope, at=xr)
            v = a + (b + self.nominal_slope) * xr
            if len(self._local) > 16:
                self._local.clear()
            self._local[xr] = v
        return v

    def local_inverse(self, y: float) -> float:
        """x at which `local_at` reaches y (Newton steps on the window's slope)."""
        x = self.inverse(y)
        if not math.isfinite(x):
            return x
        b = self.slope
        for _ in range(3):
            d = float(y) - self.local_at(x)
            if abs(d) < 1e-7:       # 0.1 us: far below any delay
                break
            x += d / b
        return x

    @property
    def residual_s(self) -> float:
        """Median height of the kept points above the line, s (how late the least-delayed
        arrival of a bin typically is); NaN under two points."""
        self._fit()
        if math.isnan(self._median) and self._delays.size >= 2:
            self._median = float(np.median(self._delays))
        return self._median

    def split_uncertainty(self, x: float) -> float:
        """Half the difference at x between the lines of the even and of the odd kept
        points, y units: an empirical scale of the line's scatter with the data (each
        half has the same span and half the points). NaN under four points."""
        if self._fit() is None or self._x0 is None:
            return math.nan
        if self._split_lines is None:   # cached until the next fit
            xs, rs = self._xs, self._rs
            if xs.size < 4:
                return math.nan
            m = self.max_slope_offset * self.nominal_slope
            self._split_lines = envelope_line(xs[0::2], rs[0::2], m) + envelope_line(xs[1::2], rs[1::2], m)
        a0, b0, a1, b1 = self._split_lines
        xr = float(x) - self._x0
        return 0.5 * abs((a0 + b0 * xr) - (a1 + b1 * xr))


class ClockFit(LowerEnvelope):
    """The ADC's sample counter against the host's receive times (a `LowerEnvelope`).

    Parameters
    ----------
    nominal_rate_hz : float
        The ADC's nominal rate (the envelope's nominal slope is its inverse).
    window_s : float
        Length of the fit window, s of receive time.
    bin_s : float
        Envelope bin, s: one point (the least delayed) per bin.
    max_rate_offset_ppm : float
        The largest rate offset believed (the crystal's tolerance with margin).

    A counter going backwards (an ADC restart) resets the fit.
    """

    def __init__(self, nominal_rate_hz: float, window_s: float = 120.0, bin_s: float = 0.25,
                 max_rate_offset_ppm: float = 1000.0) -> None:
        if not nominal_rate_hz > 0:
            raise ValueError(f"nominal_rate_hz must be > 0, got {nominal_rate_hz}")
        self.nominal_rate_hz = float(nominal_rate_hz)
        super().__init__(1.0 / self.nominal_rate_hz, window_s, bin_s, max_rate_offset_ppm * 1e-6)

    def reset(self) -> None:
        super().reset()
        self.last_counter: int | None = None

    def add(self, counter: int, t_rx_s: float) -> bool:  # type: ignore[override]
        """One (counter, receive time) point; a counter going backwards resets."""
        if self.last_counter is not None and counter < self.last_counter:
            self.reset()
        self.last_counter = int(counter)
        return super().add(float(counter), t_rx_s)

    @property
    def rate_hz(self) -> float:
        """The ADC's measured rate on the host clock, Hz."""
        return 1.0 / self.slope

    def times(self, counters) -> np.ndarray:
        """Host time of each sample counter on the envelope, s."""
        return np.asarray(self.at(np.asarray(counters, np.float64)), np.float64)


class SlewedMapping:
    """Sample counter → the fixes' time base (UTC), continuous and slewed (docs/timing.md).

    The mapping in use is a line from its last knot (c_k, u_k) with slope s. At each
    block it is committed from the block's first counter c0 on: u0 continues the
    line (no step), and the new slope follows the current estimate E (its slope b_E
    and its offset error e = E(c0) − u0):

        s = b_E (1 + clip(e / slew_time_s, ±max_slew)),

    so the mapping converges on E without ever jumping: its slope stays within
    max_slew of the estimate's. Only the first commit, and an error beyond
    `step_s` (a restart, a clock that jumped), set u0 = E(c0) (counted in `steps`).
    """

    def __init__(self, slew_time_s: float = 1.0, max_slew: float = 1e-3, step_s: float = 0.1) -> None:
        self.slew_time_s = float(slew_time_s)
        self.max_slew = float(max_slew)
        self.step_s = float(step_s)
        self.steps = 0
        self.reset()

    def reset(self) -> None:
        self._c: int | None = None
        self._u = math.nan
        self._s = math.nan
        self.last_error_s = math.nan

    @property
    def ready(self) -> bool:
        return self._c is not None

    def _plan(self, c0: int, estimate: tuple[float, float, float]) -> tuple[float, float, bool]:
        """(u0, slope, stepped) for a commit at c0 against estimate (c_ref, u_ref, b_E)."""
        c_ref, u_ref, b_e = estimate
        e_u0 = u_ref + b_e * (c0 - c_ref)
        if self._c is None or c0 < self._c:
            return e_u0, b_e, True
        u0 = self._u + self._s * (c0 - self._c)
        err = e_u0 - u0
        if not abs(err) <= self.step_s:
            return e_u0, b_e, True
        corr = min(max(err / self.slew_time_s, -self.max_slew), self.max_slew)
        return u0, b_e * (1.0 + corr), False

    def times(self, counters: np.ndarray, estimate: tuple[float, float, float]) -> np.ndarray:
        """What a commit at counters[0] would give, without committing (provisional)."""
        c = np.asarray(counters, np.int64)
        u0, s, _ = self._plan(int(c[0]), estimate)
        return u0 + s * (c - c[0]).astype(np.float64)

    def commit(self, counters: np.ndarray, estimate: tuple[float, float, float]) -> np.ndarray:
        """Fix the mapping from counters[0] on and return the times of `counters`."""
        c = np.asarray(counters, np.int64)
        c0 = int(c[0])
        c_ref, u_ref, b_e = estimate
        u0, s, stepped = self._plan(c0, estimate)
        if stepped and self._c is not None:
            self.steps += 1
        self.last_error_s = (u_ref + b_e * (c0 - c_ref)) - u0
        self._c, self._u, self._s = c0, u0, s
        return u0 + s * (c - c0).astype(np.float64)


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
        Window and bin of the ADC's and the GPS's lower envelopes, s of receive
        time (`LowerEnvelope`).
    max_rate_offset_ppm : float
        The largest ADC rate offset from nominal the fit believes (crystals are
        within ±200 ppm; the margin covers a host clock that runs off too).
    max_host_drift_ppm : float
        The largest rate offset of the host's monotonic clock from GPS UTC believed.
    slew_time_s, max_slew_ppm : float
        How the counter → UTC mapping follows its estimate (`SlewedMapping`): an
        offset error e is taken out at e / slew_time_s, at most max_slew_ppm.
    clock_step_s : float
        An offset error beyond this is stepped, not slewed (counted `clock_steps`).
    max_pending_s : float
        Longest a block waits for fixes before it is released unpositioned, s.
    distance_check_abs_m, distance_check_rel : float
        Tolerance of the integrated-speed vs geodesic-distance check.
    gps_latency_s : float
        The receiver's known constant output latency (fix epoch to first byte of
        its sentence), s, subtracted; it cannot be measured from the stream (see
        docs/timing.md), 0 unless the receiver's data sheet gives it.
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
    clock_window_s: float = 120.0
    clock_bin_s: float = 0.25
    max_rate_offset_ppm: float = 1000.0
    max_host_drift_ppm: float = 200.0
    slew_time_s: float = 1.0
    max_slew_ppm: float = 1000.0
    clock_step_s: float = 0.1
    max_pending_s: float = 30.0
    distance_check_abs_m: float = 3.0
    distance_check_rel: float = 0.2
    gps_latency_s: float = 0.0
    distance_check_s: float = 5.0
    reverse_course_deg: float = 135.0
    course_min_speed_mps: float = 1.0
    stop_speed_mps: float = 0.3

    def __post_init__(self) -> None:
        for k in ("max_fix_gap_s", "fix_wait_s", "min_rate_hz", "clock_window_s", "clock_bin_s",
                  "max_pending_s", "max_rate_offset_ppm", "max_host_drift_ppm", "slew_time_s", "max_slew_ppm",
                  "clock_step_s"):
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
    """Streaming timeline (see the module docstring and docs/timing.md).

    Parameters
    ----------
    config : TimelineConfig
    nominal_rate_hz : float, optional
        The configured ADC rate; refused (SampleRateError) below `config.min_rate_hz`.
        Otherwise taken from the first block.
    chainage_fn : callable (lat_deg, lon_deg) -> chainage_m, optional
    """

    _MAX_FIXES = 4096
    #: a fix arriving this much before the GPS envelope says it can have been made, or
    #: later than max_pending_s, means the receiver's time base moved (a time step)
    _GPS_EARLY_S = 1.0
    #: envelope points (bins) each clock needs before the mapping takes its first value:
    #: the first arrivals alone may all be late
    _FIRST_POINTS = 4

    def __init__(self, config: TimelineConfig | None = None, nominal_rate_hz: float | None = None,
                 chainage_fn: Callable[[float, float], float] | None = None) -> None:
        self.config = config or TimelineConfig()
        if nominal_rate_hz is not None:
            check_sample_rate(nominal_rate_hz, self.config.min_rate_hz)
        self.nominal_rate_hz = nominal_rate_hz
        self.chainage_fn = chainage_fn
        c = self.config
        self.clock: ClockFit | None = None
        self.gps_clock = LowerEnvelope(1.0, c.clock_window_s, c.clock_bin_s, c.max_host_drift_ppm * 1e-6)
        self.mapping = SlewedMapping(c.slew_time_s, c.max_slew_ppm * 1e-6, c.clock_step_s)
        self._pending: collections.deque[SampleBlock] = collections.deque()
        self._released: list[PositionedBlock] = []
        # valid fixes, in time order: u (the fixes' time base, s), s (m), v (m/s), chainage, lat, lon
        self._fx: list[tuple[float, float, float, float, float, float]] = []
        self._carry: tuple[float, float, float] | None = None   # (s, lat, lon) across a GPS time step
        self._dated = False            # the fixes' time base is UTC (a date was seen)
        self._tod_day_s = 0.0          # without a date: the time of day, unwrapped at midnight
        self._last_tod: float | None = None
        self._latest_s = -math.inf     # the latest receive time seen, host s
        # (receive time, valid samples, samples) of the last blocks, for the effective rate
        self._valid_hist: collections.deque = collections.deque(maxlen=1024)
        self._last_end_counter: int | None = None
        self._last_committed: int | None = None
        self._fx_arr: np.ndarray | None = None     # self._fx as an array, rebuilt on change
        self._check_speed_m = self._check_geo_m = self._check_t_s = 0.0
        self._valid_sum = 0
        self._direction = 1.0
        self._ref_course: float | None = None
        self._stopped = False
        self._stop_t: float | None = None
        self._stop_v = 0.0
        self.counts: collections.Counter = collections.Counter()

    # ------------------------------------------------------------------ clocks
    def _utc_of_host(self, t_s: float) -> float:
        """The fixes' time base at host time t [s]: the GPS envelope inverted, less the known
        receiver latency (NaN before the first fix with a time)."""
        return self.gps_clock.local_inverse(t_s + self.config.gps_latency_s)

    def _estimate(self, counter: int, precise: bool = True) -> tuple[float, float, float] | None:
        """E(c) = G⁻¹(H(c) + latency) at c = `counter`, as (c, E(c), dE/dc), or None until
        both clocks have a point. The value from the envelopes' lower hulls at c (the
        tightest bounds there), the slope from their windows' lines (the stable rates);
        not `precise` (to decide what to wait for): the windows' lines alone, cheaper."""
        if self.clock is None or not self.clock.ready or not self.gps_clock.ready:
            return None
        if precise:
            u = self._utc_of_host(self.clock.local_at(float(counter)))
        else:
            u = self.gps_clock.inverse(float(self.clock.at(float(counter))) + self.config.gps_latency_s)
        return float(counter), u, self.clock.slope / self.gps_clock.slope

    def _clock_break(self) -> None:
        """The ADC restarted or changed its rate: what is pending is released with what is
        known (its counters belong to the old clock), and the mapping starts again."""
        if self._pending:
            self._released.extend(self._pop(force=True))
        self.mapping.reset()
        self._last_committed = None

    # ------------------------------------------------------------------ input
    def push_block(self, block: SampleBlock) -> None:
        new_rate = self.clock is not None and self.nominal_rate_hz is None \
            and block.sample_rate_hz != self.clock.nominal_rate_hz
        restart = self._last_end_counter is not None and block.first_counter < self._last_end_counter
        if new_rate or restart:
            self._clock_break()
        if self.clock is None or new_rate:
            # first block, or the ADC announced another rate: a new clock fit
            rate = self.nominal_rate_hz or block.sample_rate_hz
            if self.clock is not None:
                self.counts["rate_changes"] += 1
            c = self.config
            self.clock = ClockFit(rate, c.clock_window_s, c.clock_bin_s, c.max_rate_offset_ppm)
        if restart:
            self.counts["adc_restarts"] += 1
            self.clock.reset()
            self._valid_hist.clear()
            self._valid_sum = 0
        self._last_end_counter = block.end_counter
        self.clock.add(block.end_counter - 1, block.receive_monotonic_s)
        if len(self._valid_hist) == self._valid_hist.maxlen:
            self._valid_sum -= self._valid_hist[0][1]
        nv = int(np.count_nonzero(block.valid))
        self._valid_hist.append((block.receive_monotonic_s, nv, block.n_samples))
        self._valid_sum += nv
        if math.isfinite(block.receive_monotonic_s):
            self._latest_s = max(self._latest_s, block.receive_monotonic_s)
        self._pending.append(block)
        self.counts["blocks_in"] += 1

    def _fix_time(self, fix) -> tuple[float, bool]:
        """(time of the fix in the fixes' time base [s], whether it is the fix's own time).

        Its UTC; without a date (GGA-only receivers) its time of day, unwrapped at
        midnight; without either, its receive time through the GPS envelope (NaN if
        there is none yet)."""
        if math.isfinite(fix.utc_s):
            if not self._dated and self._last_tod is not None:
                self._gps_time_step()       # from time of day to UTC: another time base
            self._dated = True
            return float(fix.utc_s), True
        tod = getattr(fix, "time_of_day_s", math.nan)
        if not self._dated and math.isfinite(tod):
            if self._last_tod is not None and tod < self._last_tod - 43200.0:
                self._tod_day_s += 86400.0
            self._last_tod = float(tod)
            return self._tod_day_s + float(tod), True
        rx = fix.receive_monotonic_s
        if math.isfinite(rx) and self.gps_clock.ready:
            return self._utc_of_host(rx), False
        return math.nan, False

    def _gps_time_step(self) -> None:
        """The receiver's time base moved: its envelope, the mapping and the fixes start
        again; the distance travelled carries on from the last fix."""
        self.counts["gps_time_steps"] += 1
        self.gps_clock.reset()
        self.mapping.reset()
        self._last_committed = None
        if self._fx:
            _, s, _, _, la, lo = self._fx[-1]
            self._carry = (s, la, lo)
        self._fx.clear()
        self._fx_arr = None
        self._stopped = False
        self._stop_t = None
        self._check_speed_m = self._check_geo_m = self._check_t_s = 0.0

    def push_fix(self, fix) -> None:
        """A `drivers.nmea.Fix` (only valid fixes with a position are used)."""
        self.counts["fixes_in"] += 1
        rx = float(fix.receive_monotonic_s)
        if math.isfinite(rx):
            self._latest_s = max(self._latest_s, rx)
        if not (fix.valid and math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg)):
            # void fixes often carry a wrong date/time too: they never set the clocks
            self.counts["fixes_invalid"] += 1
            return
        t, own = self._fix_time(fix)
        if not math.isfinite(t):
            self.counts["fixes_without_time"] += 1
            return
        if own and math.isfinite(rx):
            if self.gps_clock.ready:
                late = rx - float(self.gps_clock.at(t))
                if late < -self._GPS_EARLY_S or late > self.config.max_pending_s:
                    self._gps_time_step()
            self.gps_clock.add(t, rx)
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
        elif self._carry is not None:
            s0, la0, lo0 = self._carry
            s = s0 + self._direction * float(haversine_m(la0, lo0, fix.lat_deg, fix.lon_deg))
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
    def _positions(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Position [m], speed [m/s] and off-route mask at times t [s] of the fixes' time base.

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
        if self.chainage_fn is None and n:
            # the common case, a block inside one bracket of fixes (a block is ~50 ms, the
            # fixes 100 ms apart): the same arithmetic with the bracket's values as scalars,
            # a third of the array operations (the largest cost of a replay, docs/performance.md)
            t_lo, t_hi = float(t.min()), float(t.max())
            j0 = int(np.searchsorted(ft, t_lo, side="right"))
            if 1 <= j0 < ft.size and t_hi < ft[j0]:
                a0, b0 = j0 - 1, j0
                dt0 = ft[b0] - ft[a0]
                if dt0 <= self.config.max_fix_gap_s:
                    tau = t - ft[a0]
                    va, vb = fv[a0], fv[b0]
                    frac_lin = tau / dt0
                    if math.isfinite(va) and math.isfinite(vb):
                        pos = fs[a0] + va * tau + (vb - va) * tau ** 2 / (2 * dt0)
                        spd = np.abs(va + (vb - va) * frac_lin)
                    else:
                        pos = fs[a0] + (fs[b0] - fs[a0]) * frac_lin
                        spd = np.full(n, abs((fs[b0] - fs[a0]) / dt0))
                    return pos, spd, off_route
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

    def _provisional(self, counters: np.ndarray) -> np.ndarray | None:
        """About the fix-time-base times the next commit would give `counters` (the windows'
        lines for the estimate: to decide what to wait for; None without an estimate)."""
        est = self._estimate(int(counters[0]), precise=False)
        if est is None:
            return None
        if self.mapping.ready and self._last_committed is not None and int(counters[0]) >= self._last_committed:
            return self.mapping.times(counters, est)
        return est[1] + est[2] * (np.asarray(counters, np.float64) - est[0])

    def _decided(self, blk: SampleBlock) -> bool:
        """Whether every sample of `blk` can be placed for good: a fix after its last
        sample is in (after a stop, one after the direction is known again), or so much
        time passed that any later fix would be beyond the gap limit."""
        c = self.config
        wait_s = c.max_fix_gap_s + c.fix_wait_s
        last = np.array([blk.end_counter - 1], np.int64)
        u = self._provisional(last)
        assert self.clock is not None
        if u is None:
            return self._latest_s >= float(self.clock.at(float(last[0]))) + wait_s
        if not self.mapping.ready and min(self.clock.n_points, self.gps_clock.n_points) < self._FIRST_POINTS:
            return False     # the mapping's first value waits for a few envelope points
        u_last = float(u[0])
        u_certain = self._fx[-1][0] if self._fx else -math.inf
        if self._stopped and self._stop_t is not None:
            u_certain = min(u_certain, self._stop_t)
        if u_certain >= u_last:
            return True
        return self._utc_of_host(self._latest_s) >= u_last + wait_s

    def pop(self, force: bool = False) -> list[PositionedBlock]:
        """Blocks whose every sample is now positioned or known unpositioned.

        `force`: release everything pending (end of a run) with what is known.
        """
        out, self._released = self._released, []
        return out + self._pop(force)

    def _pop(self, force: bool) -> list[PositionedBlock]:
        out: list[PositionedBlock] = []
        if self.clock is None:
            return out
        flags = ("below-min-rate",) if self.below_min_rate else ()
        while self._pending:
            blk = self._pending[0]
            too_old = self._latest_s - float(self.clock.at(float(blk.first_counter))) > self.config.max_pending_s
            decided = self._decided(blk)
            if not (force or too_old or decided):
                break
            self._pending.popleft()
            counters = blk.counters
            est = self._estimate(blk.first_counter)
            if est is None:
                # no fix with a time yet: host times, nothing positioned
                t = self.clock.times(counters)
                n = blk.n_samples
                pos, spd = np.full(n, np.nan), np.full(n, np.nan)
                off_route = np.zeros(n, bool) if self.chainage_fn is not None else None
                utc = np.full(n, np.nan)
            else:
                if self._last_committed is not None and blk.first_counter < self._last_committed:
                    self.mapping.reset()
                u = self.mapping.commit(counters, est)
                self._last_committed = blk.end_counter
                pos, spd, off_route = self._positions(u)
                t = self.clock.times(counters)
                utc = u if self._dated else np.full(blk.n_samples, np.nan)
            if too_old and not decided:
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
        u = self._provisional(np.array([c0], np.int64))
        if u is None:
            return
        # 1 s of margin: the mapping may still move the next samples' times a little
        u0 = float(u[0]) - 1.0
        ft = [f[0] for f in self._fx]
        i = int(np.searchsorted(ft, u0, side="right")) - 1
        if i > 0:
            del self._fx[:i]
            self._fx_arr = None

    # ------------------------------------------------------------------ status
    @property
    def rate_hz(self) -> float:
        """The ADC's rate measured on the host clock, Hz."""
        return self.clock.rate_hz if self.clock is not None and self.clock.ready else (
            self.clock.nominal_rate_hz if self.clock is not None else math.nan)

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

    def timing(self) -> dict:
        """The clocks and their uncertainty (docs/timing.md), for `status()`.

        `adc_clock_uncertainty_ms`, `gps_clock_uncertainty_ms`: the split-half scatter of
        each envelope at the newest point (`LowerEnvelope.split_uncertainty`);
        `mapping_slew_ms`: how far the mapping in use still is from the estimate;
        `mapping_uncertainty_ms`: their root sum of squares plus the slew. Not
        included: the constant latencies no stream can show (docs/timing.md).
        """
        clk = self.clock
        u_adc = math.nan
        if clk is not None and clk.ready and clk.last_counter is not None:
            u_adc = clk.split_uncertainty(float(clk.last_counter))
        u_gps = math.nan
        if self.gps_clock.ready and self.gps_clock._x0 is not None:
            u_gps = self.gps_clock.split_uncertainty(self.gps_clock._x0 + self.gps_clock._last_x)
        slew = self.mapping.last_error_s
        parts = [x for x in (u_adc, u_gps) if math.isfinite(x)]
        total = math.sqrt(sum(x * x for x in parts)) + (abs(slew) if math.isfinite(slew) else 0.0) \
            if parts and self.mapping.ready else math.nan
        host_ppm = (self.gps_clock.slope - 1.0) * 1e6 if self.gps_clock.n_points >= 2 else math.nan
        return {
            "clock_residual_ms": clk.residual_s * 1e3 if clk is not None else math.nan,
            "gps_residual_ms": self.gps_clock.residual_s * 1e3,
            "host_rate_offset_ppm": host_ppm,
            "adc_clock_uncertainty_ms": u_adc * 1e3,
            "gps_clock_uncertainty_ms": u_gps * 1e3,
            "mapping_slew_ms": slew * 1e3,
            "mapping_uncertainty_ms": total * 1e3,
            "clock_steps": self.mapping.steps,
            "gps_time_base": "utc" if self._dated else ("time-of-day" if self._last_tod is not None else "none"),
        }

    def status(self) -> dict:
        nom = self.clock.nominal_rate_hz if self.clock else math.nan
        rate = self.rate_hz
        return {
            "rate_hz": rate,
            "rate_offset_ppm": (rate / nom - 1) * 1e6 if self.clock else math.nan,
            "effective_rate_hz": self.effective_rate_hz,
            "min_rate_hz": self.config.min_rate_hz,
            "below_min_rate": self.below_min_rate,
            "utc_offset_s": self._utc_of_host(self._latest_s) - self._latest_s
            if self._dated and math.isfinite(self._latest_s) else math.nan,
            **self.timing(),
            "pending_blocks": len(self._pending),
            "fixes_held": len(self._fx),
            **{k: int(v) for k, v in self.counts.items()},
        }
