"""The functional core shared by the daemon and the replay: samples + fixes -> summary records.

    pipeline = Pipeline(PipelineMeta.from_run_metadata(meta), sample_rate_hz=10000.0, n_channels=1)
    for item in source:                          # in reception order
        records += pipeline.push_block(block)    # drivers.types.SampleBlock
        records += pipeline.push_fix(fix)        # drivers.nmea.Fix
        records += pipeline.push_nmea(text, rx_s)  # or raw NMEA lines (parsed by drivers.nmea)
    records += pipeline.flush()                  # end of the run

Inside: `edge.timeline.Timeline` (ADC clock fit, GPS onto the same clock,
position per sample; with a `route`, chainage along it via
`edge.route.RouteChainage`) -> `edge.derivation.SectionDeriver` -> one record per
section per channel (`Section.record`, the shared schema_version 1 record), with
the vehicle, sensor, run, channel mounting, UTC span, section-centre latitude and
longitude and (with a route) the direction filled in.

Nothing here touches files, threads or clocks: the daemon calls it from its
worker thread, `roughlog replay` from a loop over a recording, with the same
results. Memory is fixed: the timeline and the deriver are bounded, and the
position/UTC and fix histories kept for the section centres are fixed rings
(`FixedRing`: numpy arrays allocated once, at their full size, when the pipeline
is built, so the resident memory does not creep up while they fill).

`section_origin_m` shifts the section grid: the deriver sees chainage −
origin, so section 0 spans [origin, origin + section length) (the paper's "22 m
section from 5 m" is origin 5 m); the records carry the true chainage.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from edge.core.acquisition import AntiAliasFilter
from edge.core.provenance import vehicle_track_values
from edge.core.derivation import DerivationConfig, SectionDeriver
from edge.core.timeline import Timeline, TimelineConfig

if TYPE_CHECKING:  # types only: both are imported when first needed
    from drivers.nmea import NmeaParser
    from edge.core.derivation import Section
    from edge.core.route_sections import RouteSection, RouteSectionDeriver

# Histories for the section centres: one entry per block / per fix; ~10 minutes
# at 20 blocks/s and 10 fixes/s, far longer than a section takes to be emitted.
_POS_HISTORY = 12000
_FIX_HISTORY = 6000


class FixedRing:
    """The newest `capacity` rows of `width` floats, in an array allocated once.

    Unlike a deque of tuples, which allocates an object per entry until it is full
    (minutes of growing memory), the ring's memory is taken at construction.
    """

    def __init__(self, capacity: int, width: int) -> None:
        if capacity < 1 or width < 1:
            raise ValueError(f"FixedRing needs capacity >= 1 and width >= 1, got {capacity}, {width}")
        self._a = np.zeros((int(capacity), int(width)), dtype=np.float64)
        self._a.fill(0.0)  # touch every page now: resident from the start, not as it fills
        self._next = 0
        self._n = 0

    def append(self, *row: float) -> None:
        self._a[self._next] = row
        self._next = (self._next + 1) % self._a.shape[0]
        self._n = min(self._n + 1, self._a.shape[0])

    def clear(self) -> None:
        self._next = 0
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def array(self) -> np.ndarray:
        """The rows held, oldest first (a new array)."""
        if self._n < self._a.shape[0]:
            return self._a[:self._n].copy()
        return np.concatenate((self._a[self._next:], self._a[:self._next]))


@dataclass(frozen=True)
class ChannelMeta:
    channel: int
    axle_box: str | None = None
    rail: str | None = None


@dataclass(frozen=True)
class PipelineMeta:
    """What the records say about where they come from."""

    vehicle_id: str | None = None
    sensor_id: str | None = None
    run_id: str | None = None
    channels: tuple[ChannelMeta, ...] = ()

    @classmethod
    def from_run_metadata(cls, meta) -> "PipelineMeta":
        """From an `edge.rawlog.RunMetadata`."""
        return cls(meta.vehicle_id, meta.sensor_id, meta.run_id,
                   tuple(ChannelMeta(c.channel, c.axle_box, c.rail) for c in meta.channels))

    def channel(self, index: int) -> ChannelMeta:
        for c in self.channels:
            if c.channel == index:
                return c
        return ChannelMeta(index)


@dataclass(frozen=True)
class PipelineConfig:
    """The derivation, the timeline and the section grid origin [m]."""

    derivation: DerivationConfig = field(default_factory=DerivationConfig)
    timeline: TimelineConfig = field(default_factory=TimelineConfig)
    section_origin_m: float = 0.0
    anti_alias: AntiAliasFilter | None = None  # the ADC's filter, compensated (edge.core.acquisition)

    def __post_init__(self) -> None:
        if not (isinstance(self.section_origin_m, (int, float)) and math.isfinite(self.section_origin_m)):
            raise ValueError(f"section_origin_m must be a finite number, got {self.section_origin_m!r}")


class Pipeline:
    """Streaming samples + fixes -> summary records (see the module docstring).

    Parameters:
        meta: PipelineMeta (ids and channel mounting).
        sample_rate_hz: the ADC's nominal rate [Hz] (the timeline measures the true one).
        n_channels: accelerometer channels.
        config: PipelineConfig.
        route: an `edge.route.Route`: chainage along it ("route"), else distance
            travelled from the first fix ("run").
    """

    def __init__(self, meta: PipelineMeta, sample_rate_hz: float, n_channels: int,
                 config: PipelineConfig | None = None, route=None) -> None:
        self.meta = meta
        self.config = config or PipelineConfig()
        self.n_channels = int(n_channels)
        self._chainage = None
        self.deriver: RouteSectionDeriver | SectionDeriver
        self._route_deriver: RouteSectionDeriver | None = None  # the same object, when on a route
        if route is not None:
            from edge.core.route import RouteChainage
            from edge.core.route_sections import RouteSectionDeriver

            self._chainage = RouteChainage(route)
            # route chainage: either direction, anchored to the integrated speed, off-route
            self.deriver = self._route_deriver = RouteSectionDeriver(
                float(sample_rate_hz), self.config.derivation, self.n_channels, anti_alias=self.config.anti_alias)
        else:
            # the deriver does its own sampling-rate check; the timeline's is the same rule
            self.deriver = SectionDeriver(float(sample_rate_hz), self.config.derivation, self.n_channels,
                                          anti_alias=self.config.anti_alias)
        self.timeline = Timeline(self.config.timeline, float(sample_rate_hz), chainage_fn=self._chainage)
        self._parser: NmeaParser | None = None
        self._pos_hist = FixedRing(_POS_HISTORY, 2)  # (position_m, utc_s)
        self._fix_hist = FixedRing(_FIX_HISTORY, 3)  # (utc_s, lat_deg, lon_deg)
        self._flags: set[str] = set()
        self._fed_end: int | None = None  # sample counter after the last block fed to the derivation
        self.counts: collections.Counter[str] = collections.Counter()
        self._vehicle_track = vehicle_track_values(self.config.derivation.vehicle_track)

    # ------------------------------------------------------------------ input
    def push_block(self, block) -> list[dict]:
        """One `drivers.types.SampleBlock`; returns the records it completed."""
        if block.n_channels != self.n_channels:
            raise ValueError(f"block has {block.n_channels} channels, the pipeline {self.n_channels}")
        self.timeline.push_block(block)
        self.counts["blocks"] += 1
        return self._drain(force=False)

    def push_fix(self, fix) -> list[dict]:
        """One `drivers.nmea.Fix`; returns the records it completed."""
        self.timeline.push_fix(fix)
        self.counts["fixes"] += 1
        if fix.valid and math.isfinite(fix.lat_deg) and math.isfinite(fix.lon_deg) and math.isfinite(fix.utc_s):
            self._fix_hist.append(float(fix.utc_s), float(fix.lat_deg), float(fix.lon_deg))
        return self._drain(force=False)

    def push_nmea(self, text: str | bytes, receive_monotonic_s: float) -> list[dict]:
        """One NMEA line as received (parsed by `drivers.nmea.NmeaParser`, epochs into fixes)."""
        if self._parser is None:
            from drivers.nmea import NmeaParser

            self._parser = NmeaParser()
        raw = text.encode("ascii", "replace") if isinstance(text, str) else bytes(text)
        raw = raw.rstrip(b"\r\n")
        out: list[dict] = []
        for fix in self._parser.push(raw, float(receive_monotonic_s)):
            out.extend(self.push_fix(fix))
        return out

    def flush(self) -> list[dict]:
        """End of the run: everything pending is positioned with what is known and derived."""
        out: list[dict] = []
        if self._parser is not None:
            for fix in self._parser.flush():
                out.extend(self.push_fix(fix))
        out.extend(self._drain(force=True))
        out.extend(self._records(self.deriver.flush()))
        return out

    # --------------------------------------------------------------- internals
    def _drain(self, force: bool) -> list[dict]:
        out: list[dict] = []
        origin = self.config.section_origin_m
        for pb in self.timeline.pop(force=force):
            pos = pb.position_m - origin if origin else pb.position_m
            fin = np.flatnonzero(np.isfinite(pb.position_m) & np.isfinite(pb.utc_s))
            if fin.size:
                for i in (fin[0], fin[-1]):
                    self._pos_hist.append(float(pb.position_m[i]), float(pb.utc_s[i]))
            self._flags.update(pb.flags)
            if self._fed_end is not None and pb.block.first_counter != self._fed_end:
                # samples lost before this block (a queue overflow, an ADC restart): the
                # derivation must not take the filter's transient over the gap for roughness
                out.extend(self._records(self.deriver.mark_gap()))
            self._fed_end = pb.block.end_counter
            accel = pb.block.samples.astype(np.float64) * pb.block.scale_mps2_per_count
            sections: list[RouteSection] | list[Section]
            if self._route_deriver is not None:
                sections = self._route_deriver.feed(accel, pos, valid=pb.block.valid, utc_s=pb.utc_s,
                                                    speed_mps=pb.speed_mps, off_route=pb.off_route)
            else:
                sections = self.deriver.feed(accel, pos, valid=pb.block.valid, utc_s=pb.utc_s)
            out.extend(self._records(sections))
            self.counts["samples"] += pb.block.n_samples
        return out

    def _histories(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(position_m, utc_s) sorted by position, and the (utc_s, lat, lon) fixes, as
        arrays; None while there are fewer than two of either."""
        if len(self._pos_hist) < 2 or len(self._fix_hist) < 2:
            return None
        ph = self._pos_hist.array()
        order = np.argsort(ph[:, 0], kind="stable")
        return ph[order, 0], ph[order, 1], self._fix_hist.array()

    def _centre(self, chainage_m: float, hist) -> tuple[float | None, float | None]:
        """Latitude/longitude where the vehicle was at chainage_m (interpolated), or (None, None).

        `hist`: `self._histories()`, built once for all records of a batch."""
        if self._chainage is not None:
            # on a route: the route's own point (a run over it both ways has no single
            # position -> time mapping to interpolate)
            lat, lon = self._chainage.route.point_at(chainage_m)
            return float(lat), float(lon)
        if hist is None:
            return None, None
        p, u, fh = hist
        if not (p[0] <= chainage_m <= p[-1]):
            return None, None
        t = float(np.interp(chainage_m, p, u))
        if not (fh[0, 0] <= t <= fh[-1, 0]):
            return None, None
        return float(np.interp(t, fh[:, 0], fh[:, 1])), float(np.interp(t, fh[:, 0], fh[:, 2]))

    def _records(self, sections) -> list[dict]:
        out = []
        origin = self.config.section_origin_m
        ref = "route" if self._chainage is not None else "run"
        # the histories as arrays once per batch, the centre once per section (not per channel)
        hist = self._histories() if sections and self._chainage is None else None
        centres: dict[tuple[float, float], tuple[float | None, float | None]] = {}
        for s in sections:
            # with a route: edge.route_sections.RouteSection (a Section and its pass's direction)
            direction = getattr(s, "direction", None)
            s = getattr(s, "section", s)
            c = self.meta.channel(int(s.channel))
            start = float(s.chainage_start_m) + origin
            end = float(s.chainage_end_m) + origin
            if (start, end) not in centres:
                centres[(start, end)] = self._centre(0.5 * (start + end), hist)
            lat, lon = centres[(start, end)]
            rec = s.record(vehicle_id=self.meta.vehicle_id, sensor_id=self.meta.sensor_id, run_id=self.meta.run_id,
                           axle_box=c.axle_box, rail=c.rail, chainage_ref=ref, direction=direction,
                           lat_deg=lat, lon_deg=lon)
            rec["chainage_start_m"] = start
            rec["chainage_end_m"] = end
            rec["vehicle_track"] = dict(self._vehicle_track)  # the receptance's parameters (edge.core.provenance)
            if "below-min-rate" in self._flags and "below-min-rate" not in rec["quality"]:
                rec["quality"] = list(rec["quality"]) + ["below-min-rate"]
            out.append(rec)
            self.counts["records"] += 1
        if sections:
            self._flags.clear()
        return out

    def status(self) -> dict:
        st = {"counts": dict(self.counts), "timeline": self.timeline.status()}
        if self._parser is not None:
            st["nmea"] = self._parser.stats.as_dict()
        return st
