"""Route chainage: GPS fixes projected onto a fixed line, so every pass agrees.

A route is a polyline on the WGS84 ellipsoid (a GeoJSON LineString, or a CSV of
latitude,longitude; see docs/route.md). Its chainage is the distance along it from
its first vertex, in metres. Each GPS fix is projected onto the nearest point of
the route; the chainage of that point is the fix's chainage and the distance
between fix and point is its offset (signed: positive left of the route looking
towards increasing chainage). Because the chainage belongs to the route, the same
place on the rail gets the same chainage on every pass, in either direction, and a
section grid laid on it is fixed on the ground.

Geometry: vertices and fixes are placed on the ellipsoid surface (height 0) in
Earth-centred Earth-fixed (ECEF) coordinates, and each route segment is the
straight chord between two consecutive vertices. Segment lengths are chord lengths;
the chord of an arc of length L on a sphere of radius R is shorter by L³/(24 R²),
1.0e-6 m for a 1 km segment, so the chainage agrees with the geodesic distance
along the vertices (tested against the closed-form meridian and parallel arcs).
Fix heights are ignored on purpose: GPS height is noisy and the route is 2-D.

`ChainageTracker` adds what one fix cannot give: the direction of travel from
successive projections (with a hysteresis so GPS noise on a standing tram does not
flip it), the off-route flag, and continuity (a route that passes close to itself,
e.g. a terminal loop, keeps the chainage of the branch the tram is on). Its state
is a handful of floats: fixed memory.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge.errors import RoughlogError

__all__ = [
    "Route",
    "RouteError",
    "ChainageTracker",
    "TrackedFix",
    "RouteChainage",
    "geodetic_to_ecef",
    "ecef_to_geodetic",
    "WGS84_A_M",
    "WGS84_F",
]

# WGS84 ellipsoid (NIMA TR8350.2).
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)

# Work on at most this many fix x segment pairs at once: bounded memory (a few
# arrays of pairs x 3 doubles, ~12 MB each).
_MAX_PAIRS = 500_000

DEFAULT_OFF_ROUTE_M = 20.0


class RouteError(RoughlogError, ValueError):
    """A route file or route geometry that cannot be used (the message says why)."""


def geodetic_to_ecef(lat_deg, lon_deg, height_m=0.0) -> np.ndarray:
    """WGS84 geodetic latitude/longitude/height to ECEF (X, Y, Z) in metres.

    Parameters
    ----------
    lat_deg, lon_deg : array_like, degrees (geodetic latitude, longitude east).
    height_m : array_like, metres above the ellipsoid.

    Returns
    -------
    ndarray, shape (..., 3), metres. Standard closed form: with the prime vertical
    radius N = a / sqrt(1 − e² sin²φ), X = (N + h) cosφ cosλ, Y = (N + h) cosφ sinλ,
    Z = (N (1 − e²) + h) sinφ.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    h = np.asarray(height_m, dtype=float)
    sin_lat = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - _E2 * sin_lat**2)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - _E2) + h) * sin_lat
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_geodetic(xyz_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF metres (..., 3) to WGS84 (lat_deg, lon_deg, height_m).

    Fixed-point iteration on the latitude (converges to < 1e-12 rad in a few steps
    for points near the surface, which is all a route needs).
    """
    xyz = np.asarray(xyz_m, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _E2))
    h = np.zeros_like(lat)
    for _ in range(8):
        sin_lat = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - _E2 * sin_lat**2)
        h = p / np.maximum(np.cos(lat), 1e-300) - n
        lat = np.arctan2(z, p * (1.0 - _E2 * n / (n + h)))
    return np.degrees(lat), np.degrees(lon), h


def _up_vectors(lat_deg, lon_deg) -> np.ndarray:
    """Unit ellipsoid normals (local 'up') at the given points, shape (..., 3)."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=-1)


@dataclass(frozen=True, eq=False)
class Route:
    """A polyline route on the WGS84 ellipsoid with chainage along it.

    Build with `Route.from_file(path)` or `Route.from_points(lat_deg, lon_deg)`.

    Attributes
    ----------
    lat_deg, lon_deg : vertex coordinates, degrees, in route order (chainage 0 at
        the first vertex). Consecutive duplicate vertices are dropped.
    off_route_m : a fix whose |offset| exceeds this is off the route.
    name : free text (GeoJSON property "name", else the file name).
    vertex_chainage_m : chainage of each vertex, metres (0 first, `length_m` last).
    """

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    off_route_m: float = DEFAULT_OFF_ROUTE_M
    name: str = ""
    vertex_chainage_m: np.ndarray = field(init=False, repr=False)
    _xyz: np.ndarray = field(init=False, repr=False)
    _seg_vec: np.ndarray = field(init=False, repr=False)
    _seg_len2: np.ndarray = field(init=False, repr=False)
    _seg_up: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        lat = np.asarray(self.lat_deg, dtype=float).ravel()
        lon = np.asarray(self.lon_deg, dtype=float).ravel()
        if lat.shape != lon.shape:
            raise RouteError(f"route: {lat.size} latitudes but {lon.size} longitudes")
        if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
            bad = int(np.flatnonzero(~(np.isfinite(lat) & np.isfinite(lon)))[0])
            raise RouteError(f"route: vertex {bad} is not a finite number")
        if np.any(np.abs(lat) > 90.0):
            bad = int(np.flatnonzero(np.abs(lat) > 90.0)[0])
            raise RouteError(f"route: vertex {bad} latitude {float(lat[bad])!r} is outside [-90, 90] "
                             "(GeoJSON positions are [longitude, latitude])")
        if np.any(np.abs(lon) > 180.0):
            bad = int(np.flatnonzero(np.abs(lon) > 180.0)[0])
            raise RouteError(f"route: vertex {bad} longitude {float(lon[bad])!r} is outside [-180, 180]")
        if not (math.isfinite(self.off_route_m) and self.off_route_m > 0):
            raise RouteError(f"route: off_route_m must be a positive number, got {self.off_route_m!r}")
        xyz = geodetic_to_ecef(lat, lon)
        if xyz.shape[0] >= 2:
            # Drop zero-length segments (repeated vertices): they have no direction.
            step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
            keep = np.concatenate([[True], step > 1e-6])
            lat, lon, xyz = lat[keep], lon[keep], xyz[keep]
        if lat.size < 2:
            raise RouteError("route: needs at least two distinct vertices")
        seg_vec = np.diff(xyz, axis=0)
        seg_len = np.linalg.norm(seg_vec, axis=1)
        chain = np.concatenate([[0.0], np.cumsum(seg_len)])
        set_ = object.__setattr__
        set_(self, "lat_deg", lat)
        set_(self, "lon_deg", lon)
        set_(self, "off_route_m", float(self.off_route_m))
        set_(self, "vertex_chainage_m", chain)
        set_(self, "_xyz", xyz)
        set_(self, "_seg_vec", seg_vec)
        set_(self, "_seg_len2", seg_len**2)
        mid_lat, mid_lon, _ = ecef_to_geodetic(0.5 * (xyz[:-1] + xyz[1:]))
        set_(self, "_seg_up", _up_vectors(mid_lat, mid_lon))

    # -- construction -------------------------------------------------------------
    @classmethod
    def from_points(cls, lat_deg, lon_deg, off_route_m: float = DEFAULT_OFF_ROUTE_M,
                    name: str = "") -> "Route":
        """A route through the given vertices (degrees), chainage from the first."""
        return cls(np.asarray(lat_deg, float), np.asarray(lon_deg, float), off_route_m, name)

    @classmethod
    def from_file(cls, path, off_route_m: float = DEFAULT_OFF_ROUTE_M) -> "Route":
        """Read a route file: GeoJSON (.geojson/.json) or CSV (anything else).

        See docs/route.md for the accepted shapes. Errors (`RouteError`) name the
        file and what is wrong with it.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise RouteError(f"{path}: cannot read route file: {exc.strerror or exc}") from exc
        except UnicodeDecodeError as exc:
            raise RouteError(f"{path}: route file is not UTF-8 text") from exc
        looks_json = path.suffix.lower() in (".geojson", ".json") or text.lstrip().startswith("{")
        try:
            if looks_json:
                lat, lon, name = _parse_geojson(text)
            else:
                lat, lon = _parse_csv(text)
                name = ""
            return cls(lat, lon, off_route_m, name or path.name)
        except RouteError as exc:
            raise RouteError(f"{path}: {exc}") from None

    # -- geometry -------------------------------------------------------------------
    @property
    def length_m(self) -> float:
        """Route length, metres (chainage of the last vertex)."""
        return float(self.vertex_chainage_m[-1])

    def _candidates(self, xyz: np.ndarray):
        """Per fix (N,3) and segment (M): chainage, |offset|, signed offset. Shapes (N, M)."""
        a = self._xyz[:-1]  # (M, 3)
        rel = xyz[:, None, :] - a[None, :, :]  # (N, M, 3)
        t = np.einsum("nmk,mk->nm", rel, self._seg_vec) / self._seg_len2
        t = np.clip(t, 0.0, 1.0)
        closest = a[None] + t[..., None] * self._seg_vec[None]
        diff = xyz[:, None, :] - closest
        # Horizontal offset only: the chord sags below the surface by L²/(8R)
        # (1 cm for a 700 m segment); that vertical part is not a distance from the rail.
        diff = diff - np.einsum("nmk,mk->nm", diff, self._seg_up)[..., None] * self._seg_up[None]
        dist = np.linalg.norm(diff, axis=2)
        # Left of the direction of increasing chainage is positive: (D x (P - A)) . up > 0.
        side = np.einsum("nmk,mk->nm", np.cross(self._seg_vec[None], rel), self._seg_up)
        chain = self.vertex_chainage_m[:-1][None, :] + t * np.sqrt(self._seg_len2)[None, :]
        return chain, dist, np.where(side < 0.0, -dist, dist)

    def project(self, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
        """Project fixes onto the route (nearest point along it).

        Parameters
        ----------
        lat_deg, lon_deg : array_like (any matching shapes), degrees.

        Returns
        -------
        chainage_m, offset_m : ndarrays of the broadcast shape (0-d for scalars).
            chainage_m in [0, length_m]; offset_m signed (positive left of the route
            looking towards increasing chainage), metres. A fix beyond either end
            projects onto the end vertex, so its offset grows with the distance past
            the end and the off-route test catches it. Non-finite or out-of-range
            coordinates give NaN for both (a bad fix never raises here: this runs
            inside the daemon).
        """
        lat, lon = np.broadcast_arrays(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
        shape = lat.shape
        lat, lon = lat.ravel(), lon.ravel()
        ok = np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180)
        chain_out = np.full(lat.size, np.nan)
        off_out = np.full(lat.size, np.nan)
        idx = np.flatnonzero(ok)
        if idx.size:
            xyz = geodetic_to_ecef(lat[idx], lon[idx])
            n_seg = self._seg_vec.shape[0]
            step = max(1, _MAX_PAIRS // n_seg)
            for start in range(0, idx.size, step):
                sl = slice(start, start + step)
                chain, dist, signed = self._candidates(xyz[sl])
                best = np.argmin(dist, axis=1)
                rows = np.arange(best.size)
                chain_out[idx[sl]] = chain[rows, best]
                off_out[idx[sl]] = signed[rows, best]
        return chain_out.reshape(shape), off_out.reshape(shape)

    def is_off_route(self, offset_m) -> np.ndarray:
        """True where |offset_m| > off_route_m or the offset is NaN (no projection)."""
        off = np.asarray(offset_m, float)
        return ~(np.abs(off) <= self.off_route_m)

    def point_at(self, chainage_m) -> tuple[np.ndarray, np.ndarray]:
        """Latitude and longitude (degrees) of the route point at `chainage_m`.

        Chainage outside [0, length_m] is clamped to the ends; NaN gives NaN. The
        point is on the segment's chord, brought back to the ellipsoid's surface.
        """
        c = np.asarray(chainage_m, float)
        shape = c.shape
        c = c.ravel()
        finite = np.isfinite(c)
        cc = np.clip(np.where(finite, c, 0.0), 0.0, self.length_m)
        seg = np.clip(np.searchsorted(self.vertex_chainage_m, cc, side="right") - 1,
                      0, self._seg_vec.shape[0] - 1)
        t = (cc - self.vertex_chainage_m[seg]) / np.sqrt(self._seg_len2[seg])
        xyz = self._xyz[seg] + t[:, None] * self._seg_vec[seg]
        lat, lon, _ = ecef_to_geodetic(xyz)
        lat = np.where(finite, lat, np.nan)
        lon = np.where(finite, lon, np.nan)
        return lat.reshape(shape), lon.reshape(shape)

    def to_geojson(self) -> dict:
        """The route as a GeoJSON Feature (LineString, [lon, lat] positions)."""
        return {
            "type": "Feature",
            "properties": {"name": self.name, "length_m": self.length_m},
            "geometry": {"type": "LineString",
                         "coordinates": [[float(lo), float(la)] for la, lo in zip(self.lat_deg, self.lon_deg)]},
        }


# -- file parsers --------------------------------------------------------------------

def _parse_geojson(text: str):
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RouteError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    if not isinstance(doc, dict) or "type" not in doc:
        raise RouteError("GeoJSON must be an object with a \"type\"")
    name = ""
    geometry: Any = doc  # parsed JSON: checked below
    if doc["type"] == "FeatureCollection":
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise RouteError("FeatureCollection without a \"features\" list")
        lines = [f for f in feats if isinstance(f, dict) and isinstance(f.get("geometry"), dict)
                 and f["geometry"].get("type") == "LineString"]
        if len(lines) != 1:
            raise RouteError(f"FeatureCollection must hold exactly one LineString feature, found {len(lines)}")
        doc = lines[0]
    if doc.get("type") == "Feature":
        props = doc.get("properties") or {}
        name = str(props.get("name", "")) if isinstance(props, dict) else ""
        geometry = doc.get("geometry")
        if not isinstance(geometry, dict):
            raise RouteError("Feature has no geometry")
    gtype = geometry.get("type")
    if gtype != "LineString":
        raise RouteError(f"geometry type must be LineString, got {gtype!r}"
                         + (" (join the parts into one line first)" if gtype == "MultiLineString" else ""))
    coords = geometry.get("coordinates")
    if not isinstance(coords, list):
        raise RouteError("LineString has no \"coordinates\" list")
    lat, lon = [], []
    for i, pos in enumerate(coords):
        if (not isinstance(pos, list) or len(pos) < 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pos[:2])):
            raise RouteError(f"position {i} must be [longitude, latitude(, height)], got {pos!r}")
        lon.append(float(pos[0]))
        lat.append(float(pos[1]))
    return lat, lon, name


_LAT_NAMES = ("latitude", "lat", "lat_deg", "latitude_deg")
_LON_NAMES = ("longitude", "lon", "lng", "lon_deg", "longitude_deg")


def _parse_csv(text: str):
    rows = [(n, r) for n, r in enumerate(csv.reader(text.splitlines()), start=1)
            if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise RouteError("CSV route is empty")
    header_line, header = rows[0]
    names = [c.strip().lower() for c in header]
    lat_col = next((names.index(n) for n in _LAT_NAMES if n in names), None)
    lon_col = next((names.index(n) for n in _LON_NAMES if n in names), None)
    if lat_col is None or lon_col is None:
        raise RouteError(f"CSV line {header_line}: header must name a latitude column "
                         f"({'/'.join(_LAT_NAMES)}) and a longitude column ({'/'.join(_LON_NAMES)}), "
                         f"got {header!r}")
    lat, lon = [], []
    for line_no, row in rows[1:]:
        try:
            lat.append(float(row[lat_col]))
            lon.append(float(row[lon_col]))
        except (IndexError, ValueError):
            raise RouteError(f"CSV line {line_no}: expected numbers in columns "
                             f"{header[lat_col].strip()!r} and {header[lon_col].strip()!r}, got {row!r}") from None
    return lat, lon


# -- tracker ---------------------------------------------------------------------------

@dataclass(frozen=True)
class TrackedFix:
    """One fix placed on the route by `ChainageTracker.update`."""

    chainage_m: float  # NaN when the fix could not be projected
    offset_m: float  # signed, metres (positive left of increasing chainage)
    off_route: bool
    direction: str | None  # "increasing" | "decreasing" | None (not yet known)


class ChainageTracker:
    """Chainage, offset, off-route flag and direction of travel, fix after fix.

    Parameters
    ----------
    route : the Route.
    off_route_m : threshold on |offset|; default the route's `off_route_m`.
    hysteresis_m : the chainage must move this far from where the direction was
        last decided before the direction is (re)decided, so GPS noise on a
        standing or slow tram does not flip it. Default 2 m (a few times the
        horizontal noise of a consumer receiver between fixes).
    continuity_m : when the previous on-route chainage is known and the route passes
        the fix more than once within off_route_m (a loop, a route passing close to
        itself), the pass whose chainage is closest to the previous one is taken,
        if it is within ±continuity_m of it. Default 200 m (more than a tram covers in a few seconds of GPS
        outage at line speed; a longer outage falls back to the global nearest).
    """

    def __init__(self, route: Route, off_route_m: float | None = None,
                 hysteresis_m: float = 2.0, continuity_m: float = 200.0) -> None:
        if not hysteresis_m >= 0:
            raise ValueError(f"hysteresis_m must be >= 0, got {hysteresis_m!r}")
        if not continuity_m > 0:
            raise ValueError(f"continuity_m must be > 0, got {continuity_m!r}")
        self.route = route
        self.off_route_m = route.off_route_m if off_route_m is None else float(off_route_m)
        if not self.off_route_m > 0:
            raise ValueError(f"off_route_m must be > 0, got {off_route_m!r}")
        self.hysteresis_m = float(hysteresis_m)
        self.continuity_m = float(continuity_m)
        self.reset()

    def reset(self) -> None:
        """Forget the history (e.g. after a long outage or a change of route)."""
        self._last_chainage_m: float | None = None
        self._anchor_m: float | None = None
        self.direction: str | None = None

    def update(self, lat_deg: float, lon_deg: float) -> TrackedFix:
        """Place one fix; returns its chainage, offset, off-route flag and direction."""
        lat, lon = float(lat_deg), float(lon_deg)
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
            return TrackedFix(math.nan, math.nan, True, self.direction)
        xyz = geodetic_to_ecef(np.array([lat]), np.array([lon]))
        chain, dist, signed = (a[0] for a in self.route._candidates(xyz))
        best = int(np.argmin(dist))
        if self._last_chainage_m is not None:
            best = self._continuous_choice(chain, dist, best)
        chainage_m, offset_m = float(chain[best]), float(signed[best])
        off_route = abs(offset_m) > self.off_route_m
        if not off_route:
            self._last_chainage_m = chainage_m
            if self._anchor_m is None:
                self._anchor_m = chainage_m
            else:
                moved = chainage_m - self._anchor_m
                if abs(moved) > self.hysteresis_m:
                    self.direction = "increasing" if moved > 0 else "decreasing"
                    self._anchor_m = chainage_m
        return TrackedFix(chainage_m, offset_m, off_route, self.direction)

    def _continuous_choice(self, chain: np.ndarray, dist: np.ndarray, best: int) -> int:
        assert self._last_chainage_m is not None  # called only once a chainage is known
        """Index of the route segment to use, preferring the branch the tram is on.

        The on-route segments (|offset| <= off_route_m) form runs of consecutive
        segments, one per pass of the route near the fix (one on a plain line, two
        on a narrow loop). Within a run the nearest segment wins; among runs, the
        one whose chainage is closest to the last on-route chainage, if within
        continuity_m. Otherwise the global nearest (`best`).
        """
        on = dist <= self.off_route_m
        if not on.any():
            return best
        idx = np.flatnonzero(on)
        # split the on-route segment indices into runs of consecutive indices
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
        choice, gap = best, math.inf
        for run in runs:
            k = int(run[np.argmin(dist[run])])
            jump = abs(float(chain[k]) - self._last_chainage_m)
            if jump < gap:
                choice, gap = k, jump
        return choice if gap <= self.continuity_m else best


class RouteChainage:
    """The `chainage_fn` for `edge.timeline.Timeline`: fix -> route chainage, NaN off the route.

    A `ChainageTracker` called once per valid fix in time order (as the timeline
    does), so it gets the tracker's continuity on loops; `direction` is the
    direction of travel so far, `off_route_fixes` counts the fixes it refused.

        timeline = Timeline(config, rate_hz, chainage_fn=RouteChainage(route))
    """

    def __init__(self, route: Route, off_route_m: float | None = None,
                 hysteresis_m: float = 2.0, continuity_m: float = 200.0) -> None:
        self.tracker = ChainageTracker(route, off_route_m, hysteresis_m, continuity_m)
        self.off_route_fixes = 0
        self.last: TrackedFix | None = None

    @property
    def route(self) -> Route:
        return self.tracker.route

    @property
    def direction(self) -> str | None:
        return self.tracker.direction

    def __call__(self, lat_deg: float, lon_deg: float) -> float:
        fix = self.tracker.update(lat_deg, lon_deg)
        self.last = fix
        if fix.off_route:
            self.off_route_fixes += 1
            return math.nan
        return fix.chainage_m
