"""The derivation on route chainage: both directions of travel, GPS noise, off-route stretches.

`edge.derivation.SectionDeriver` wants a position that only grows along a run, with
steps from sample to sample that are exact to a few centimetres (its segments are
4 m long and their speeds come from when they are crossed). Route chainage from
GPS (`edge.timeline.Timeline` with `chainage_fn=edge.route.RouteChainage(route)`)
is neither: it decreases on a pass in the "decreasing" direction, and each fix's
chainage carries the receiver's position error (metres, correlated over seconds).
`RouteSectionDeriver` sits between the two:

1. **Anchoring.** Relative distance comes from the integrated speed (the timeline's
   per-sample speed, from the receiver's Doppler speed over ground: accurate to
   centimetres per second), absolute chainage from the fixes:

       c(t) = σ s(t) + o(t),   s(t) = ∫ v dt,   σ = +1 increasing / −1 decreasing,

   where o is the fixes' chainage minus σ s, smoothed by a first-order low pass of
   time constant `anchor_time_constant_s` (default 10 s, so 1 m of GPS noise
   correlated over 2 s moves the chainage by a few decimetres, not the length of a
   segment). After any gap in the position, o restarts from the first new value.
   Where the speed is unknown (receivers that send no speed) the raw chainage is used.

2. **Direction.** Every `direction_window_m` of travel (s), the change of the raw
   chainage says the direction: more than half the window up: "increasing", down:
   "decreasing", else undecided (crossing the route, off it). A change of direction
   ends the current deriver (its open sections are flushed) and starts a new one.
   Samples before the first decision of a run are not used (at most one window).

3. **Mirroring.** A decreasing pass is fed to its deriver as u = C − c with
   C = N·hop + section_length (N a whole number), which maps the deriver's fixed
   grid exactly onto the route's: the deriver's section i covers route chainage
   [(N − i)·hop, (N − i)·hop + section_length], and is reported as section N − i.
   So both directions put the same rail in the same section, segment for segment.

4. **Off-route.** Samples the timeline left unpositioned because their fixes were
   off the route (its `off_route` mask) are NaN to the deriver, like a GPS gap; the
   segments of each section that overlap an off-route stretch are then reported as
   discarded "off-route" instead of "gps-gap". (As after a long GPS gap, a section
   lying wholly inside an off-route stretch gets no record: the deriver never
   opens it.)

Fixed memory: a few floats, one SectionDeriver, and the off-route stretches of the
sections still open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from edge.core import dsp
from edge.core.derivation import DerivationConfig, Section, SectionDeriver

__all__ = ["RouteSection", "RouteSectionDeriver"]


@dataclass(frozen=True)
class RouteSection:
    """A `Section` on route chainage, with the direction of travel of its pass."""

    section: Section
    direction: str

    @property
    def index(self) -> int:
        return self.section.index

    @property
    def channel(self) -> int:
        return self.section.channel

    def record(self, **meta) -> dict:
        """The shared summary record with chainage_ref "route" and the direction."""
        return self.section.record(chainage_ref="route", direction=self.direction, **meta)


class RouteSectionDeriver:
    """`SectionDeriver` fed with route chainage in either direction (module docstring).

    Parameters
    ----------
    sample_rate_hz, config, n_channels : as for `SectionDeriver`.
    direction_window_m : distance travelled over which the direction is decided, m.
    anchor_time_constant_s : time constant of the chainage anchoring low pass, s.
    """

    def __init__(self, sample_rate_hz: float, config: DerivationConfig | None = None, n_channels: int = 1,
                 direction_window_m: float = 6.0, anchor_time_constant_s: float = 10.0, anti_alias=None) -> None:
        self.config = config if config is not None else DerivationConfig()
        self.anti_alias = anti_alias  # edge.core.acquisition.AntiAliasFilter or None
        if not (direction_window_m > 0 and math.isfinite(direction_window_m)):
            raise ValueError(f"direction_window_m must be > 0, got {direction_window_m!r}")
        if not (anchor_time_constant_s > 0 and math.isfinite(anchor_time_constant_s)):
            raise ValueError(f"anchor_time_constant_s must be > 0, got {anchor_time_constant_s!r}")
        self.fs = float(sample_rate_hz)
        self.n_channels = int(n_channels)
        # fail early (bad rate/config) rather than at the first decided direction
        SectionDeriver(self.fs, self.config, self.n_channels, anti_alias=self.anti_alias)
        self.direction_window_m = float(direction_window_m)
        self._alpha = 1.0 - math.exp(-1.0 / (anchor_time_constant_s * self.fs))
        self._section = np.array([[self._alpha, 0.0, 0.0, 1.0, self._alpha - 1.0, 0.0]])
        self._hop = self.config.section_hop_m
        self._seg_step = self.config.segment_step_m
        self._seg_len = self.config.segment_length_m
        self._sec_len = self.config.section_length_m
        self._k = self.config.segments_per_section
        self.direction: str | None = None
        self._deriver: SectionDeriver | None = None
        self._mirror_n = 0
        self._s = 0.0                      # distance travelled (integrated speed), m
        self._ref: tuple[float, float] | None = None  # (s, raw chainage) at the last decision
        self._offset: float | None = None  # anchoring offset o, m
        self._prev_raw = math.nan          # last sample's raw chainage
        self._last_u = math.nan            # last finite position fed to the deriver
        self._off_since_u: float | None = None  # in an off-route stretch since this u
        self._off_spans: list[tuple[float, float]] = []
        self.samples_unused = 0            # before a direction was known
        self.direction_changes = 0

    # ------------------------------------------------------------------ input
    def feed(self, accel_mps2, chainage_m, valid=None, utc_s=None, speed_mps=None,
             off_route=None) -> list[RouteSection]:
        """Add samples (as `SectionDeriver.feed`, plus per-sample speed and off-route mask).

        chainage_m : route chainage per sample (NaN = unpositioned), m.
        speed_mps : speed per sample (NaN = unknown), m/s; None = unknown throughout.
        off_route : bool per sample, True where unpositioned because off the route.
        """
        a = np.asarray(accel_mps2, dtype=float)
        if a.ndim == 1:
            a = a[:, None]
        n = a.shape[0]
        p = np.asarray(chainage_m, dtype=float)
        if p.shape != (n,):
            raise ValueError(f"chainage_m must have shape ({n},), got {p.shape}")
        v = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
        u = None if utc_s is None else np.asarray(utc_s, float)
        spd = np.full(n, np.nan) if speed_mps is None else np.asarray(speed_mps, float)
        off = np.zeros(n, bool) if off_route is None else np.asarray(off_route, bool)
        for name, arr in (("valid", v), ("utc_s", u), ("speed_mps", spd), ("off_route", off)):
            if arr is not None and arr.shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
        # distance travelled: integrated speed; where unknown, the raw chainage's steps
        prev = np.r_[self._prev_raw, p[:-1]]
        raw_step = np.where(np.isfinite(p) & np.isfinite(prev), np.abs(p - prev), 0.0)
        ds = np.where(np.isfinite(spd), np.maximum(spd, 0.0) / self.fs, raw_step)
        s = self._s + np.cumsum(ds)
        if n:
            self._s = float(s[-1])
            self._prev_raw = float(p[-1])
        out: list[RouteSection] = []
        i = 0
        while i < n:
            j, new_dir = self._next_decision(s, p, i)
            if self.direction is not None:
                out.extend(self._feed_run(a[i:j], p[i:j], s[i:j], v[i:j], None if u is None else u[i:j],
                                          np.isfinite(spd[i:j]), off[i:j]))
            else:
                self.samples_unused += j - i
            if j < n and new_dir is not None and new_dir != self.direction:
                out.extend(self._start(new_dir))
            i = j
        return out

    def mark_gap(self) -> list[RouteSection]:
        """Samples were lost before the next one fed (`SectionDeriver.mark_gap`)."""
        if self._deriver is None:
            return []
        return [self._convert(sec) for sec in self._deriver.mark_gap()]

    def flush(self) -> list[RouteSection]:
        """End of the run: flush the current deriver's open sections."""
        out = self._finish()
        self.direction = None
        return out

    # --------------------------------------------------------------- internals
    def _next_decision(self, s: np.ndarray, p: np.ndarray, i: int) -> tuple[int, str | None]:
        """Index of the next direction decision at or after i (len(s) if none) and its verdict."""
        n = s.size
        while True:
            if self._ref is None:
                fin = np.flatnonzero(np.isfinite(p[i:]))
                if fin.size == 0:
                    return n, None
                k = i + int(fin[0])
                self._ref = (float(s[k]), float(p[k]))
            target = self._ref[0] + self.direction_window_m
            k = int(np.searchsorted(s, target, side="left"))
            k = max(k, i)
            if k >= n:
                return n, None
            fin = np.flatnonzero(np.isfinite(p[k:]))
            if fin.size == 0:
                return n, None
            k += int(fin[0])
            moved = float(p[k]) - self._ref[1]
            travelled = float(s[k]) - self._ref[0]
            self._ref = (float(s[k]), float(p[k]))
            verdict = None
            if moved > 0.5 * travelled:
                verdict = "increasing"
            elif moved < -0.5 * travelled:
                verdict = "decreasing"
            if verdict is not None and verdict != self.direction:
                return k, verdict
            i = k + 1
            if i >= n:
                return n, None

    def _start(self, direction: str) -> list[RouteSection]:
        out = self._finish()
        if self.direction is not None:
            self.direction_changes += 1
        self.direction = direction
        self._deriver = SectionDeriver(self.fs, self.config, self.n_channels, anti_alias=self.anti_alias)
        self._offset = None
        self._last_u = math.nan
        self._off_since_u = None
        self._off_spans = []
        # mirror constant: C = N hop + section length, N so that u = C - c >= 0 on the route ahead
        ref_c = self._ref[1] if self._ref is not None else 0.0
        self._mirror_n = max(int(math.ceil((ref_c + 2 * self._sec_len) / self._hop)) + 1, 1)
        return out

    def _finish(self) -> list[RouteSection]:
        if self._deriver is None:
            return []
        if self._off_since_u is not None:
            self._off_spans.append((self._off_since_u, math.inf))
            self._off_since_u = None
        sections = self._deriver.flush()
        self._deriver = None
        return [self._convert(sec) for sec in sections]

    def _anchored(self, p: np.ndarray, s: np.ndarray, have_speed: np.ndarray) -> np.ndarray:
        """Chainage per sample: σ s + low-passed (raw − σ s); raw where no speed; NaN kept."""
        sigma = 1.0 if self.direction == "increasing" else -1.0
        c = np.full(p.shape, np.nan)
        fin = np.isfinite(p)
        if not fin.any():
            self._offset = None  # a gap: restart the anchoring after it
            return c
        # runs of consecutive finite samples (a NaN anywhere restarts the anchoring)
        edges = np.flatnonzero(np.diff(np.r_[False, fin, False].astype(np.int8)))
        starts, stops = edges[::2], edges[1::2]
        if starts[0] > 0:
            self._offset = None
        for k, (a, b) in enumerate(zip(starts, stops)):
            if k > 0:
                self._offset = None
            target = p[a:b] - sigma * s[a:b]
            if self._offset is None:
                self._offset = float(target[0])
            # y_n = alpha x_n + (1 - alpha) y_(n-1) as one section (scipy.signal.lfilter's
            # arithmetic, without its import: edge.core.dsp)
            filtered, _ = dsp.sosfilt(self._section, target, zi=[[(1.0 - self._alpha) * self._offset, 0.0]])
            c[a:b] = sigma * s[a:b] + filtered
            self._offset = float(filtered[-1])
            no_speed = ~have_speed[a:b]
            if no_speed.any():
                c[a:b][no_speed] = p[a:b][no_speed]
        if stops[-1] < p.size:
            self._offset = None
        return c

    def _feed_run(self, a, p, s, v, u, have_speed, off) -> list[RouteSection]:
        assert self._deriver is not None  # a run with a direction has its deriver
        c = self._anchored(p, s, have_speed)
        pos = c if self.direction == "increasing" else self._mirror_c() - c
        self._note_off_route(pos, off)
        sections = self._deriver.feed(a, pos, valid=v, utc_s=u)
        return [self._convert(sec) for sec in sections]

    def _mirror_c(self) -> float:
        return self._mirror_n * self._hop + self._sec_len

    def _note_off_route(self, pos: np.ndarray, off: np.ndarray) -> None:
        """Track the off-route stretches in deriver position u [m]: a stretch starts at
        the last finite u before the first off-route sample and ends at the next finite u."""
        fin = np.isfinite(pos)
        if off.any() or self._off_since_u is not None:
            # samples that can change the state: off the route (True) or positioned (False);
            # unpositioned for another reason (a GPS gap) leaves it as it is. Only the
            # transitions are walked in Python (a handful per block), not every sample.
            idx = np.flatnonzero((off & ~fin) | fin)
            is_off = ~fin[idx]
            was_off = np.r_[self._off_since_u is not None, is_off[:-1]]
            for t in np.flatnonzero(is_off != was_off):
                if is_off[t]:
                    last_u = float(pos[idx[t - 1]]) if t > 0 else self._last_u
                    self._off_since_u = last_u if math.isfinite(last_u) else -math.inf
                else:
                    assert self._off_since_u is not None  # a transition from off the route
                    self._off_spans.append((self._off_since_u, float(pos[idx[t]])))
                    self._off_since_u = None
        if fin.any():
            self._last_u = float(pos[np.flatnonzero(fin)[-1]])
        # forget stretches no open section can reach any more
        horizon = self._last_u - 3.0 * (self._sec_len + self._hop)
        self._off_spans = [sp for sp in self._off_spans if sp[1] >= horizon]

    def _convert(self, sec: Section) -> RouteSection:
        discarded = dict(sec.segments_discarded)
        gaps = discarded.get("gps-gap", 0)
        spans = list(self._off_spans)
        if self._off_since_u is not None:
            # still off the route: the deriver gives up on a segment whose position
            # stands still for too long, before the stretch has ended
            spans.append((self._off_since_u, math.inf))
        if gaps and spans:
            base = sec.index * self._hop
            n_off = 0
            for m in range(self._k):
                x0 = base + m * self._seg_step
                x1 = x0 + self._seg_len
                if any(x0 < hi and x1 > lo for lo, hi in spans):
                    n_off += 1
            moved = min(n_off, gaps)
            if moved:
                discarded["gps-gap"] = gaps - moved
                if not discarded["gps-gap"]:
                    del discarded["gps-gap"]
                discarded["off-route"] = discarded.get("off-route", 0) + moved
        if self.direction == "decreasing":
            k = self._mirror_n - sec.index
            sec = replace(sec, index=k, chainage_start_m=k * self._hop,
                          chainage_end_m=k * self._hop + self._sec_len, segments_discarded=discarded)
        else:
            sec = replace(sec, segments_discarded=discarded)
        return RouteSection(sec, self.direction or "increasing")
