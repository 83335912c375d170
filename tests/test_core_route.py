"""edge.route: chainage against closed-form ellipsoid arcs, projection, files, tracker."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import quad

from edge.core.route import (WGS84_A_M, WGS84_F, ChainageTracker, Route, RouteError,
                        ecef_to_geodetic, geodetic_to_ecef)

E2 = WGS84_F * (2 - WGS84_F)


def meridian_radius_m(lat_rad: float) -> float:
    """M(φ) = a (1 − e²) / (1 − e² sin²φ)^{3/2}: radius of curvature in the meridian."""
    return WGS84_A_M * (1 - E2) / (1 - E2 * math.sin(lat_rad) ** 2) ** 1.5


def meridian_arc_m(lat1_deg: float, lat2_deg: float) -> float:
    return quad(meridian_radius_m, math.radians(lat1_deg), math.radians(lat2_deg), epsabs=1e-9)[0]


def parallel_arc_m(lat_deg: float, dlon_deg: float) -> float:
    """Arc along a parallel: N(φ) cos φ Δλ, N = a / sqrt(1 − e² sin²φ)."""
    phi = math.radians(lat_deg)
    return WGS84_A_M / math.sqrt(1 - E2 * math.sin(phi) ** 2) * math.cos(phi) * math.radians(dlon_deg)


def test_ecef_known_points_and_round_trip():
    np.testing.assert_allclose(geodetic_to_ecef(0.0, 0.0), [WGS84_A_M, 0, 0], atol=1e-6)
    b = WGS84_A_M * (1 - WGS84_F)
    np.testing.assert_allclose(geodetic_to_ecef(90.0, 0.0), [0, 0, b], atol=1e-6)
    lat = np.array([-60.0, 0.0, 45.5, 52.2053, 89.0])
    lon = np.array([-170.0, 10.0, 0.12, 0.1218, 179.9])
    la, lo, h = ecef_to_geodetic(geodetic_to_ecef(lat, lon, 12.0))
    np.testing.assert_allclose(la, lat, atol=1e-10)
    np.testing.assert_allclose(lo, lon, atol=1e-10)
    np.testing.assert_allclose(h, 12.0, atol=1e-6)


def test_length_along_a_meridian_matches_the_meridian_arc():
    lat = np.linspace(50.0, 51.0, 1001)  # a vertex every ~111 m
    route = Route.from_points(lat, np.zeros_like(lat))
    expected = meridian_arc_m(50.0, 51.0)
    assert abs(route.length_m - expected) < 0.01, (route.length_m, expected)
    # chainage of an interior vertex: the arc from the start
    c, off = route.project(50.5, 0.0)
    assert abs(float(c) - meridian_arc_m(50.0, 50.5)) < 0.01
    assert abs(float(off)) < 0.01


def test_length_along_a_parallel_matches_the_parallel_arc():
    lon = np.linspace(0.0, 0.1, 201)
    route = Route.from_points(np.full_like(lon, 45.0), lon)
    assert abs(route.length_m - parallel_arc_m(45.0, 0.1)) < 0.01


def test_offset_perpendicular_to_the_route_is_the_meridian_distance():
    # Route running east along 52 N; fixes displaced due north/south by known metres.
    lon = np.linspace(0.0, 0.02, 41)
    route = Route.from_points(np.full_like(lon, 52.0), lon)
    d_m = np.array([-30.0, -5.0, 0.0, 7.5, 40.0])
    dlat_deg = np.degrees(d_m / meridian_radius_m(math.radians(52.0)))
    c, off = route.project(52.0 + dlat_deg, np.full(d_m.shape, 0.01))
    # north of an eastbound line is its left: positive
    np.testing.assert_allclose(off, d_m, atol=0.02)
    np.testing.assert_allclose(c, parallel_arc_m(52.0, 0.01), atol=0.05)


def test_projection_beyond_the_ends_clamps_and_grows_the_offset():
    route = Route.from_points([52.0, 52.0], [0.0, 0.01])
    c, off = route.project([52.0, 52.0], [-0.001, 0.011])
    np.testing.assert_allclose(c, [0.0, route.length_m], atol=1e-6)
    expected = parallel_arc_m(52.0, 0.001)
    np.testing.assert_allclose(np.abs(off), [expected, expected], rtol=1e-3)
    assert route.is_off_route(off).all()


def test_project_is_vectorised_keeps_shape_and_gives_nan_for_bad_fixes():
    lat = np.linspace(52.0, 52.01, 50)
    route = Route.from_points(lat, 0.001 * np.sin(np.linspace(0, 6, 50)))
    rng = np.random.default_rng(1)
    qlat = rng.uniform(52.0, 52.01, size=(3, 400))
    qlon = rng.uniform(-0.002, 0.002, size=(3, 400))
    c, off = route.project(qlat, qlon)
    assert c.shape == off.shape == (3, 400)
    for i in (0, 137, 399):
        cs, os_ = route.project(qlat[1, i], qlon[1, i])
        assert cs.shape == ()
        assert float(cs) == pytest.approx(c[1, i]) and float(os_) == pytest.approx(off[1, i])
    # brute force: the nearest of densely sampled route points has the same chainage
    dense_c = np.linspace(0, route.length_m, 20001)
    dlat, dlon = route.point_at(dense_c)
    dense_xyz = geodetic_to_ecef(dlat, dlon)
    q = geodetic_to_ecef(qlat[0, :50], qlon[0, :50])
    nearest = np.argmin(np.linalg.norm(q[:, None] - dense_xyz[None], axis=2), axis=1)
    np.testing.assert_allclose(c[0, :50], dense_c[nearest], atol=route.length_m / 20000 + 0.01)
    c_bad, off_bad = route.project([np.nan, 91.0, 52.0], [0.0, 0.0, np.inf])
    assert np.isnan(c_bad).all() and np.isnan(off_bad).all()
    assert route.is_off_route(off_bad).all()


def test_point_at_is_the_inverse_of_project():
    route = Route.from_points([48.0, 48.003, 48.004, 48.01], [2.0, 2.002, 2.006, 2.007])
    c = np.linspace(0, route.length_m, 37)
    lat, lon = route.point_at(c)
    c2, off = route.project(lat, lon)
    np.testing.assert_allclose(c2, c, atol=1e-3)
    np.testing.assert_allclose(off, 0, atol=1e-3)
    assert np.isnan(route.point_at(np.nan)[0])


def test_duplicate_vertices_are_dropped_and_bad_geometry_refused():
    r = Route.from_points([52.0, 52.0, 52.0, 52.001], [0.0, 0.0, 0.0, 0.0])
    assert r.lat_deg.size == 2
    with pytest.raises(RouteError, match="two distinct"):
        Route.from_points([52.0, 52.0], [0.0, 0.0])
    with pytest.raises(RouteError, match="latitude 120"):
        Route.from_points([52.0, 120.0], [0.0, 0.0])
    with pytest.raises(RouteError, match="not a finite"):
        Route.from_points([52.0, np.nan], [0.0, 0.0])
    with pytest.raises(RouteError, match="off_route_m"):
        Route.from_points([52.0, 52.1], [0.0, 0.0], off_route_m=0)


def test_files_geojson_and_csv(tmp_path):
    coords = [[0.1218, 52.2053], [0.1230, 52.2060], [0.1250, 52.2062]]
    ref = Route.from_points([c[1] for c in coords], [c[0] for c in coords])
    line = {"type": "LineString", "coordinates": coords}
    feature = {"type": "Feature", "properties": {"name": "Line 1"}, "geometry": line}
    collection = {"type": "FeatureCollection",
                  "features": [{"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": [0, 0]}},
                               feature]}
    for i, doc in enumerate((line, feature, collection)):
        p = tmp_path / f"r{i}.geojson"
        p.write_text(json.dumps(doc))
        r = Route.from_file(p, off_route_m=15)
        assert r.length_m == pytest.approx(ref.length_m)
        assert r.off_route_m == 15
    assert Route.from_file(tmp_path / "r1.geojson").name == "Line 1"
    csv_path = tmp_path / "r.csv"
    csv_path.write_text("# exported from the line survey\nLatitude, Longitude,name\n"
                        + "".join(f"{c[1]},{c[0]},v{i}\n" for i, c in enumerate(coords)) + "\n")
    assert Route.from_file(csv_path).length_m == pytest.approx(ref.length_m)
    # round trip through to_geojson
    p = tmp_path / "back.geojson"
    p.write_text(json.dumps(ref.to_geojson()))
    assert Route.from_file(p).length_m == pytest.approx(ref.length_m)


@pytest.mark.parametrize("text,match", [
    ('{"type": "MultiLineString", "coordinates": []}', "MultiLineString"),
    ('{"type": "LineString", "coordinates": [[0, 52], "x"]}', "position 1"),
    ('{"type": "LineString", "coordinates": [[52.2, 0.1], [52.3, 100.0]]}', "outside"),
    ('{"type": "FeatureCollection", "features": []}', "exactly one LineString"),
    ('{"type": "LineString", ', "not valid JSON"),
])
def test_bad_geojson_names_the_file_and_the_problem(tmp_path, text, match):
    p = tmp_path / "bad.geojson"
    p.write_text(text)
    with pytest.raises(RouteError, match=match) as info:
        Route.from_file(p)
    assert "bad.geojson" in str(info.value)


def test_bad_csv_names_the_line(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("lat,lon\n52.0,0.1\n52.1,zero\n")
    with pytest.raises(RouteError, match="line 3"):
        Route.from_file(p)
    p.write_text("x,y\n52.0,0.1\n")
    with pytest.raises(RouteError, match="header"):
        Route.from_file(p)
    with pytest.raises(RouteError, match="cannot read"):
        Route.from_file(tmp_path / "missing.csv")


def _fixes_along(route, chainages, noise_m=0.0, seed=0):
    lat, lon = route.point_at(np.asarray(chainages, float))
    rng = np.random.default_rng(seed)
    m_per_deg_lat = meridian_radius_m(math.radians(float(np.mean(lat)))) * math.pi / 180
    lat = lat + rng.normal(0, noise_m, lat.shape) / m_per_deg_lat
    lon = lon + rng.normal(0, noise_m, lat.shape) / (m_per_deg_lat * math.cos(math.radians(float(np.mean(lat)))))
    return lat, lon


def test_tracker_direction_both_ways_with_gps_noise():
    route = Route.from_points(np.linspace(52.0, 52.01, 30), np.linspace(0.0, 0.004, 30))
    up = np.arange(100.0, 800.0, 8.0)  # 8 m/s at 1 Hz
    for chain, expected in ((up, "increasing"), (up[::-1], "decreasing")):
        tracker = ChainageTracker(route)
        lat, lon = _fixes_along(route, chain, noise_m=1.5, seed=2)
        out = [tracker.update(a, b) for a, b in zip(lat, lon)]
        assert out[0].direction is None
        assert all(f.direction == expected for f in out[3:])
        assert not any(f.off_route for f in out)
        np.testing.assert_allclose([f.chainage_m for f in out], chain, atol=6.0)


def test_tracker_standing_tram_does_not_flip_direction():
    route = Route.from_points([52.0, 52.01], [0.0, 0.0])
    tracker = ChainageTracker(route, hysteresis_m=5.0)
    lat, lon = _fixes_along(route, np.arange(100.0, 200.0, 10.0))
    for a, b in zip(lat, lon):
        tracker.update(a, b)
    assert tracker.direction == "increasing"
    lat, lon = _fixes_along(route, np.full(300, 200.0), noise_m=1.0, seed=3)  # standing, noisy
    assert {tracker.update(a, b).direction for a, b in zip(lat, lon)} == {"increasing"}


def test_tracker_off_route_fix_is_flagged_and_does_not_move_the_state():
    route = Route.from_points([52.0, 52.01], [0.0, 0.0], off_route_m=20)
    tracker = ChainageTracker(route)
    lat, lon = _fixes_along(route, [100.0, 110.0, 120.0])
    for a, b in zip(lat, lon):
        tracker.update(a, b)
    far = tracker.update(52.0 + 115 / 111_250, 0.001)  # ~68 m east of the line
    assert far.off_route and abs(far.offset_m) > 60
    assert far.direction == "increasing"
    bad = tracker.update(math.nan, 0.0)
    assert bad.off_route and math.isnan(bad.chainage_m)


def test_tracker_continuity_on_a_route_that_passes_close_to_itself():
    # Out along a line and back on a parallel track 12 m away (a narrow loop):
    # the global nearest point of a fix on the way back can be on the way out.
    east = np.linspace(0.0, 0.01, 21)
    offset_deg = 12.0 / meridian_radius_m(math.radians(52.0)) / (math.pi / 180)
    lat = np.concatenate([np.full(21, 52.0), np.full(21, 52.0 + offset_deg)])
    lon = np.concatenate([east, east[::-1]])
    route = Route.from_points(lat, lon, off_route_m=20)
    half = route.length_m / 2
    # fixes on the return leg, biased 7 m towards the outbound leg (GPS error)
    chain = np.arange(half + 50, half + 400, 10.0)
    flat, flon = route.point_at(chain)
    flat = flat - 7.0 / meridian_radius_m(math.radians(52.0)) / (math.pi / 180)
    c_global, _ = route.project(flat, flon)
    assert np.all(c_global < half)  # the global nearest picks the wrong leg ...
    tracker = ChainageTracker(route)
    tracker.update(*route.point_at(half + 40))  # ... but a tracker that knows where it is
    out = [tracker.update(a, b) for a, b in zip(flat, flon)]
    np.testing.assert_allclose([f.chainage_m for f in out], chain, atol=1.0)
    assert out[-1].direction == "increasing"


def test_route_chainage_callable_gives_nan_off_the_route():
    from edge.core.route import RouteChainage

    route = Route.from_points([52.0, 52.01], [0.0, 0.0], off_route_m=20)
    fn = RouteChainage(route)
    lat, lon = _fixes_along(route, [300.0, 290.0, 280.0])
    out = [fn(a, b) for a, b in zip(lat, lon)]
    np.testing.assert_allclose(out, [300.0, 290.0, 280.0], atol=1e-3)
    assert fn.direction == "decreasing"
    assert math.isnan(fn(52.0 + 270 / 111_250, 0.001)) and fn.off_route_fixes == 1
    assert fn.last.off_route and fn.route is route
