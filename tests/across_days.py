"""Simulated runs over one route on several days, for the across-passes test and the docs' examples.

One route (~480 m: straight, a 250 m radius curve, straight) near Cambridge; one
rail roughness profile along it (ISO 3095 band levels plus a 0.1 m corrugation);
on the "ground" day the roughness between chainage 200 m and 320 m is lowered by
`GROUND_DROP_DB`. Each pass is synthesised at constant speed in the frequency
domain (sim.freqdomain, exact steady-state response of the Table 2 vehicle-track
model), quantised to int16 ADC counts in `drivers.types.SampleBlock`s, with a GPS
receiver (sim.gps: noisy fixes at 10 Hz, real NMEA text) parsed by the real
`drivers.nmea.NmeaDecoder`. A pass in the "decreasing" direction starts at the far
end: the wheel meets the same rail roughness in reverse order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.nmea import NmeaDecoder
from drivers.types import SampleBlock
from edge.core.route import Route, ecef_to_geodetic, geodetic_to_ecef
from sim.freqdomain import constant_speed_record, random_profile
from sim.gps import synthesize_gps
from sim.scenario import GpsConfig
from sim.speed import ConstantSpeed

START_LAT_DEG, START_LON_DEG = 52.2053, 0.1218
PROFILE_LENGTH_M = 480.0
DX_M = 0.001
SAMPLE_RATE_HZ = 2500.0
SCALE_MPS2_PER_COUNT = 0.004
GROUND_FROM_M, GROUND_TO_M = 200.0, 320.0
GROUND_DROP_DB = 15.0
BLOCK_SAMPLES = 250
MONOTONIC_START_S = 5000.0


def build_route() -> Route:
    """Straight 150 m east, a 250 m radius curve turning 30° left, then straight on."""
    pts_en = []
    for s in np.arange(0.0, 150.0, 5.0):
        pts_en.append((s, 0.0))
    radius, turn = 250.0, math.radians(30.0)
    for phi in np.linspace(0.0, turn, 27)[:-1]:
        pts_en.append((150.0 + radius * math.sin(phi), radius * (1 - math.cos(phi))))
    e0, n0 = 150.0 + radius * math.sin(turn), radius * (1 - math.cos(turn))
    for s in np.arange(0.0, 230.0, 5.0):
        pts_en.append((e0 + s * math.cos(turn), n0 + s * math.sin(turn)))
    en = np.array(pts_en)
    lat0, lon0 = math.radians(START_LAT_DEG), math.radians(START_LON_DEG)
    east = np.array([-math.sin(lon0), math.cos(lon0), 0.0])
    north = np.array([-math.sin(lat0) * math.cos(lon0), -math.sin(lat0) * math.sin(lon0), math.cos(lat0)])
    xyz = geodetic_to_ecef(START_LAT_DEG, START_LON_DEG)[None, :] + en[:, :1] * east + en[:, 1:] * north
    lat, lon, _ = ecef_to_geodetic(xyz)
    return Route.from_points(lat, lon, name="test line")


def rail_profiles(seed: int = 11) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_m, rough_m, ground_m): the rail before and after grinding, on x = i dx."""
    x, rough = random_profile(length_m=PROFILE_LENGTH_M, dx_m=DX_M, seed=seed,
                              corrugations=((0.1, 30e-6),), taper_m=0.5)
    gain = np.ones_like(x)
    ramp_m = 1.0
    inside = (x >= GROUND_FROM_M) & (x <= GROUND_TO_M)
    low = 10 ** (-GROUND_DROP_DB / 20)
    gain[inside] = low
    # half-cosine ramps so that the step itself adds no broadband content
    for lo_m, hi_m, edge_m in ((GROUND_FROM_M - ramp_m, GROUND_FROM_M, GROUND_FROM_M),
                               (GROUND_TO_M, GROUND_TO_M + ramp_m, GROUND_TO_M)):
        sel = (x >= lo_m) & (x <= hi_m)
        u = np.abs(x[sel] - edge_m) / ramp_m
        gain[sel] = low + (1 - low) * (0.5 - 0.5 * np.cos(np.pi * u))
    return x, rough, rough * gain


@dataclass(frozen=True)
class Pass:
    """One simulated pass: what the drivers would deliver, and the truth."""

    direction: str
    speed_mps: float
    start_utc_s: float
    blocks: tuple[SampleBlock, ...]
    fixes: tuple            # drivers.nmea.Fix, in arrival order
    nmea_lines: tuple       # (receive monotonic s, text)
    chainage_m: np.ndarray  # true route chainage of each sample
    accel_mps2: np.ndarray  # the synthesised acceleration (before quantisation)


def make_pass(route: Route, x_m: np.ndarray, rail_m: np.ndarray, direction: str, speed_mps: float,
              start_utc_s: float, seed: int, gps_noise_m: float = 1.0) -> Pass:
    """Synthesise one pass over the whole profile in `direction` at constant speed."""
    if direction == "increasing":
        seen = rail_m
    elif direction == "decreasing":
        seen = rail_m[::-1]
    else:
        raise ValueError(f"direction must be increasing or decreasing, got {direction!r}")
    s_grid = np.arange(seen.size) * DX_M
    rec = constant_speed_record(s_grid, seen, speed_mps, SAMPLE_RATE_HZ)
    travelled = rec.position_m
    far_end = x_m[-1]
    chain = travelled if direction == "increasing" else far_end - travelled
    counts = np.clip(np.round(rec.accel_mps2 / SCALE_MPS2_PER_COUNT), -32768, 32767).astype(np.int16)
    n = counts.size
    blocks = []
    for i0 in range(0, n, BLOCK_SAMPLES):
        i1 = min(i0 + BLOCK_SAMPLES, n)
        blocks.append(SampleBlock(first_counter=i0, samples=counts[i0:i1, None],
                                  valid=np.ones(i1 - i0, bool),
                                  receive_monotonic_s=MONOTONIC_START_S + i1 / SAMPLE_RATE_HZ + 0.002,
                                  scale_mps2_per_count=SCALE_MPS2_PER_COUNT,
                                  sample_rate_hz=SAMPLE_RATE_HZ))
    # GPS along the route in the direction of travel: a reversed copy of the route
    # for the decreasing pass, so that sim.gps's "chainage = distance travelled" holds.
    if direction == "increasing":
        gps_route, offset_m = route, 0.0
    else:
        gps_route = Route.from_points(route.lat_deg[::-1], route.lon_deg[::-1])
        offset_m = gps_route.length_m - far_end
    duration_s = n / SAMPLE_RATE_HZ
    config = GpsConfig(rate_hz=10.0, noise_m=gps_noise_m, noise_correlation_s=2.0, latency_s=0.02)
    track = synthesize_gps(config, gps_route, ConstantSpeed(speed_mps), duration_s,
                           start_utc_ns=int(round(start_utc_s * 1e9)), chainage_offset_m=offset_m, seed=seed)
    decoder = NmeaDecoder()
    fixes, lines = [], []
    for line in track.lines:
        rx = MONOTONIC_START_S + line.receive_time_s
        lines.append((rx, line.text))
        fixes += decoder.feed((line.text + "\r\n").encode("ascii"), rx)
    fixes += decoder.flush(MONOTONIC_START_S + duration_s + 1.0)
    return Pass(direction, float(speed_mps), float(start_utc_s), tuple(blocks), tuple(fixes),
                tuple(lines), chain, rec.accel_mps2)
