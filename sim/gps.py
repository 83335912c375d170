"""GPS synthesis: the route on Earth, the fixes a receiver makes, and its NMEA text.

The simulated vehicle runs along a route (`edge.route.Route`, WGS84 chords): a
polyline from the scenario, or a straight line from a start point and heading.
Distance travelled s(t) from the speed profile is the chainage along it. A
receiver makes fixes at ``rate_hz`` on whole multiples of its period in UTC, adds
optional position noise (white, or first-order Gauss-Markov with
``noise_correlation_s``) and speed noise, and writes RMC, GGA and VTG sentences
with the quantisation of a real receiver (minutes to ``minute_decimals``, speed to
``speed_decimals``, time to ``time_decimals``) and correct checksums. During an
outage it writes void sentences (status V / quality 0) or nothing.

Each line gets a reception time: the fix time plus ``latency_s`` plus the time its
bytes take on the serial line at ``baud`` (10 bits a byte), as a real receiver's
burst of sentences arrives.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass

import numpy as np

from edge.core.route import WGS84_A_M, WGS84_F, Route, ecef_to_geodetic, geodetic_to_ecef
from sim.scenario import GpsConfig, RouteConfig, ScenarioError

KNOTS_PER_MPS = 3600.0 / 1852.0
KMH_PER_MPS = 3.6


def nmea_checksum(body: str) -> str:
    """Two hex digits: XOR of every character between '$' and '*' (NMEA 0183)."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def nmea_sentence(body: str) -> str:
    """'$' + body + '*' + checksum (no CR LF)."""
    return f"${body}*{nmea_checksum(body)}"


def format_lat(lat_deg: float, minute_decimals: int) -> tuple[str, str]:
    """Latitude as NMEA 'ddmm.mmmmm' and 'N'/'S', rounded to `minute_decimals` of a minute."""
    return _format_angle(lat_deg, 2, minute_decimals, "N", "S")


def format_lon(lon_deg: float, minute_decimals: int) -> tuple[str, str]:
    """Longitude as NMEA 'dddmm.mmmmm' and 'E'/'W'."""
    return _format_angle(lon_deg, 3, minute_decimals, "E", "W")


def _format_angle(value_deg: float, deg_digits: int, decimals: int, pos: str, neg: str) -> tuple[str, str]:
    total_min = round(abs(value_deg) * 60.0, decimals)  # round once, then split: no "59.99999 -> 60.00000"
    deg = int(total_min // 60)
    minutes = total_min - deg * 60
    if minutes < 0:  # float residue
        minutes = 0.0
    width = 3 + decimals if decimals else 2
    text = f"{deg:0{deg_digits}d}{minutes:0{width}.{decimals}f}"
    return text, (pos if value_deg >= 0 else neg)


def format_utc_time(t: _dt.datetime, decimals: int) -> str:
    """'hhmmss.ss' (to `decimals` of a second)."""
    frac = t.microsecond / 1e6
    if decimals:
        fs = f"{frac:.{decimals}f}"[1:]  # ".25"
    else:
        fs = ""
    return f"{t.hour:02d}{t.minute:02d}{t.second:02d}{fs}"


@dataclass(frozen=True)
class GpsFix:
    """One receiver fix (what the receiver believes, after noise).

    Attributes:
        time_s: fix time on the run's clock [s] (t = 0 at the start of the run).
        utc_ns: the fix's UTC [ns since 1970].
        valid: False during an outage (void sentences, no position).
        lat_deg, lon_deg, altitude_m: reported position (NaN when not valid).
        speed_mps, course_deg: reported speed over ground and course.
        true_chainage_m: distance travelled at time_s (the truth, not reported).
    """

    time_s: float
    utc_ns: int
    valid: bool
    lat_deg: float
    lon_deg: float
    altitude_m: float
    speed_mps: float
    course_deg: float
    true_chainage_m: float


@dataclass(frozen=True)
class NmeaLine:
    """One NMEA sentence and when its last byte arrived on the run's clock [s]."""

    text: str
    receive_time_s: float
    fix_index: int


@dataclass(frozen=True)
class GpsTrack:
    fixes: tuple[GpsFix, ...]
    lines: tuple[NmeaLine, ...]
    route: Route


def build_route(config: RouteConfig, length_m: float, spacing_m: float = 50.0) -> Route:
    """The run's route: the scenario's polyline, or a straight line from the start along heading_deg.

    The straight line is laid in the local east-north plane at the start point and
    its vertices (every `spacing_m`) brought to the WGS84 surface, so its chainage
    equals the planar distance to well under a millimetre per kilometre.
    Raises ScenarioError (naming route.polyline) if the polyline is shorter than the run.
    """
    if config.polyline:
        lat, lon = zip(*config.polyline)
        route = Route.from_points(lat, lon, name="scenario polyline")
        if route.length_m + 1e-6 < length_m:
            raise ScenarioError(f"route.polyline is {route.length_m:.3f} m long, shorter than the run ({length_m:.3f} m)")
        return route
    n = max(2, int(math.ceil((length_m + 10.0) / spacing_m)) + 1)
    d = np.linspace(0.0, (n - 1) * spacing_m, n)
    lat0, lon0 = math.radians(config.start_lat_deg), math.radians(config.start_lon_deg)
    east = np.array([-math.sin(lon0), math.cos(lon0), 0.0])
    north = np.array([-math.sin(lat0) * math.cos(lon0), -math.sin(lat0) * math.sin(lon0), math.cos(lat0)])
    h = math.radians(config.heading_deg)
    direction = math.sin(h) * east + math.cos(h) * north
    xyz0 = geodetic_to_ecef(config.start_lat_deg, config.start_lon_deg, 0.0)
    lat_deg, lon_deg, _ = ecef_to_geodetic(xyz0[None, :] + d[:, None] * direction[None, :])
    return Route.from_points(lat_deg, lon_deg, name="straight line from the scenario's start")


def _course_deg(route: Route, chainage_m: np.ndarray) -> np.ndarray:
    """Course over ground (degrees clockwise from true north) along the route at chainage_m."""
    a = np.clip(chainage_m, 0.0, max(route.length_m - 0.5, 0.0))
    lat1, lon1 = route.point_at(a)
    lat2, lon2 = route.point_at(a + 0.5)
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dl = np.radians(lon2 - lon1)
    y = np.sin(dl) * np.cos(p2)
    x = np.cos(p1) * np.sin(p2) - np.sin(p1) * np.cos(p2) * np.cos(dl)
    return np.degrees(np.arctan2(y, x)) % 360.0


def _offset_deg(lat_deg: np.ndarray, east_m: np.ndarray, north_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Small east/north offsets [m] to (Δlat, Δlon) [degrees].

    Δφ = north / M, Δλ = east / (N cos φ), with the WGS84 meridian radius
    M = a (1 − e²) / (1 − e² sin²φ)^{3/2} and prime-vertical radius
    N = a / sqrt(1 − e² sin²φ) [m] (the ellipsoid of `edge.route`).
    """
    a, e2 = WGS84_A_M, WGS84_F * (2.0 - WGS84_F)
    s = np.sin(np.radians(lat_deg))
    n_radius = a / np.sqrt(1 - e2 * s * s)
    m_radius = a * (1 - e2) / (1 - e2 * s * s) ** 1.5
    return np.degrees(north_m / m_radius), np.degrees(east_m / (n_radius * np.cos(np.radians(lat_deg))))


def synthesize_gps(config: GpsConfig, route: Route, speed_profile, duration_s: float, start_utc_ns: int,
                   altitude_m: float = 10.0, chainage_offset_m: float = 0.0, seed: int = 0) -> GpsTrack:
    """Fixes and NMEA lines for a run of `duration_s` seconds along `route`.

    Parameters:
        config: the scenario's GpsConfig.
        route: where the vehicle runs; chainage = chainage_offset_m + distance travelled.
        speed_profile: sim.speed profile, ``state(t_s) -> (s, v, a)``.
        duration_s: the run's length in time [s]; fixes at t in [0, duration_s].
        start_utc_ns: UTC of t = 0 [ns]; fixes fall on whole multiples of 1/rate_hz in UTC.
        seed: random seed for the noise.
    """
    period_ns = int(round(1e9 / config.rate_hz))
    first = -(-start_utc_ns // period_ns) * period_ns  # first whole period at or after the start
    end_ns = start_utc_ns + int(round(duration_s * 1e9))
    utc = np.arange(first, end_ns + 1, period_ns, dtype=np.int64)
    t = (utc - start_utc_ns) / 1e9
    s, v, _ = speed_profile.state(t)
    s = np.asarray(s, float)
    v = np.asarray(v, float)
    chain = chainage_offset_m + s
    lat, lon = route.point_at(chain)
    course = _course_deg(route, chain)
    rng = np.random.default_rng([int(seed), 0x6B5])
    n = t.size
    if config.noise_m > 0:
        white = rng.standard_normal((n, 2)) * config.noise_m
        if config.noise_correlation_s > 0:
            # first-order Gauss-Markov with stationary std noise_m
            phi = math.exp(-1.0 / (config.rate_hz * config.noise_correlation_s))
            noise = np.empty_like(white)
            noise[0] = white[0]
            drive = math.sqrt(1 - phi * phi)
            for i in range(1, n):
                noise[i] = phi * noise[i - 1] + drive * white[i]
        else:
            noise = white
        dlat, dlon = _offset_deg(lat, noise[:, 0], noise[:, 1])
        lat, lon = lat + dlat, lon + dlon
    v_rep = v + (rng.standard_normal(n) * config.speed_noise_mps if config.speed_noise_mps > 0 else 0.0)
    v_rep = np.maximum(v_rep, 0.0)
    valid = np.ones(n, bool)
    for a, b in config.outages:
        valid &= ~((t >= a) & (t < b))
    fixes = []
    lines: list[NmeaLine] = []
    talker = config.talker
    for i in range(n):
        when = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc) + _dt.timedelta(microseconds=int(utc[i]) // 1000)
        hms = format_utc_time(when, config.time_decimals)
        date = f"{when.day:02d}{when.month:02d}{when.year % 100:02d}"
        ok = bool(valid[i])
        fixes.append(GpsFix(float(t[i]), int(utc[i]), ok, float(lat[i]) if ok else math.nan,
                            float(lon[i]) if ok else math.nan, altitude_m if ok else math.nan,
                            float(v_rep[i]) if ok else math.nan, float(course[i]) if ok else math.nan, float(chain[i])))
        if not ok and config.outage_output == "silent":
            continue
        bodies = []
        if ok:
            la, ns = format_lat(lat[i], config.minute_decimals)
            lo, ew = format_lon(lon[i], config.minute_decimals)
            kn = f"{v_rep[i] * KNOTS_PER_MPS:.{config.speed_decimals}f}"
            kmh = f"{v_rep[i] * KMH_PER_MPS:.{config.speed_decimals}f}"
            crs = f"{course[i]:.2f}"
            for kind in config.sentences:
                if kind == "RMC":
                    bodies.append(f"{talker}RMC,{hms},A,{la},{ns},{lo},{ew},{kn},{crs},{date},,,A")
                elif kind == "GGA":
                    bodies.append(f"{talker}GGA,{hms},{la},{ns},{lo},{ew},1,{config.satellites:02d},"
                                  f"{config.hdop:.1f},{altitude_m:.1f},M,0.0,M,,")
                else:
                    bodies.append(f"{talker}VTG,{crs},T,,M,{kn},N,{kmh},K,A")
        else:
            for kind in config.sentences:
                if kind == "RMC":
                    bodies.append(f"{talker}RMC,{hms},V,,,,,,,{date},,,N")
                elif kind == "GGA":
                    bodies.append(f"{talker}GGA,{hms},,,,,0,00,99.99,,,,,,")
                else:
                    bodies.append(f"{talker}VTG,,T,,M,,N,,K,N")
        t_line = t[i] + config.latency_s
        for body in bodies:
            text = nmea_sentence(body)
            t_line += (len(text) + 2) * 10.0 / config.baud  # + CR LF, 10 bits a byte (8N1)
            lines.append(NmeaLine(text, float(t_line), i))
    return GpsTrack(tuple(fixes), tuple(lines), route)
