"""edge.route_sections: both directions on one grid, anchoring against GPS noise, off-route."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.core.derivation import DerivationConfig
from edge.core.route_sections import RouteSectionDeriver
from sim.freqdomain import constant_speed_record, random_profile

FS_HZ = 2500.0
LENGTH_M = 200.0


@pytest.fixture(scope="module")
def rail():
    x, r = random_profile(length_m=LENGTH_M, dx_m=0.001, seed=5, corrugations=((0.1, 30e-6),))
    return x, r


def synth(rail, direction, speed_mps):
    x, r = rail
    seen = r if direction == "increasing" else r[::-1]
    rec = constant_speed_record(np.arange(seen.size) * 0.001, seen, speed_mps, FS_HZ)
    chain = rec.position_m if direction == "increasing" else x[-1] - rec.position_m
    return rec.accel_mps2, chain


def derive(accel, chain, speed, block=500, off_route=None, mode="inverse", **kw):
    der = RouteSectionDeriver(FS_HZ, DerivationConfig(mode=mode), **kw)
    out = []
    n = accel.size
    spd = np.full(n, speed) if np.isscalar(speed) else speed
    for i in range(0, n, block):
        sl = slice(i, i + block)
        out += der.feed(accel[sl], chain[sl], speed_mps=spd[sl],
                        off_route=None if off_route is None else off_route[sl])
    return out + der.flush(), der


def full_levels(sections):
    return {s.index: s.section.levels_db for s in sections if s.section.segments_used == 10}


def test_both_directions_land_on_the_same_grid_and_agree(rail):
    inc, _ = derive(*synth(rail, "increasing", 10.0), 10.0)
    dec, der = derive(*synth(rail, "decreasing", 10.0), 10.0)
    assert {s.direction for s in inc} == {"increasing"} and {s.direction for s in dec} == {"decreasing"}
    for s in inc + dec:
        assert s.section.chainage_start_m == 20.0 * s.index
        assert s.section.chainage_end_m == 20.0 * s.index + 22.0
        rec = s.record()
        assert rec["chainage_ref"] == "route" and rec["direction"] == s.direction
    a, b = full_levels(inc), full_levels(dec)
    common = sorted(set(a) & set(b))
    assert len(common) >= 4
    for k in common:
        # the same 10 segments of the same rail, read backwards: the band levels agree
        # to the windowed-periodogram edge effects of a causal response (a few 0.01 dB)
        ok = np.isfinite(a[k]) & np.isfinite(b[k])
        assert ok.sum() >= 15
        assert np.abs(a[k][ok] - b[k][ok]).max() < 0.3, (k, (a[k] - b[k]).round(2))
    assert der.direction_changes == 0 and der.samples_unused > 0


def gps_error_m(n, sigma_m, corr_s, seed, fix_rate_hz=10.0):
    """Receiver position error along the track: first-order Gauss-Markov at the fix
    rate, linearly interpolated to the samples (as the timeline interpolates fixes)."""
    rng = np.random.default_rng(seed)
    n_fix = int(n / FS_HZ * fix_rate_hz) + 2
    phi = math.exp(-1.0 / (fix_rate_hz * corr_s))
    e = np.empty(n_fix)
    e[0] = rng.standard_normal() * sigma_m
    for i in range(1, n_fix):
        e[i] = phi * e[i - 1] + math.sqrt(1 - phi * phi) * sigma_m * rng.standard_normal()
    return np.interp(np.arange(n) / FS_HZ, np.arange(n_fix) / fix_rate_hz, e)


def test_anchoring_removes_gps_noise_from_the_chainage(rail):
    accel, chain = synth(rail, "increasing", 10.0)
    noisy_chain = chain + gps_error_m(chain.size, 1.5, 2.0, seed=3)  # metres of GPS error
    anchored, _ = derive(accel, noisy_chain, 10.0)
    full = [s.section for s in anchored if s.index >= 3]
    assert len(full) >= 6
    for sec in full:  # every segment kept, each segment's speed right to a few per cent
        assert sec.segments_used >= 9 and set(sec.segments_discarded) <= {"missing-samples", "settling"}, sec.segments_discarded
        assert 9.5 < sec.speed_min_mps <= sec.speed_max_mps < 10.5
    # the same chainage without the speed to anchor it: segment speeds from the noisy
    # chainage alone are far off, and most segments are discarded for it (the paper
    # mode's smearing check; the inverse mode has none: it resamples what it is given)
    raw, _ = derive(accel, noisy_chain, np.full(chain.size, np.nan), mode="paper")
    used = sum(s.section.segments_used for s in raw if s.index >= 3)
    lost = sum(n for s in raw if s.index >= 3 for r, n in s.section.segments_discarded.items()
               if r in ("smearing", "low-speed", "reversing"))
    assert lost > used


def test_a_reversal_starts_a_new_pass_in_the_other_direction(rail):
    a1, c1 = synth(rail, "increasing", 10.0)
    a2, c2 = synth(rail, "decreasing", 10.0)
    accel = np.concatenate([a1, a2])
    chain = np.concatenate([c1, c2])
    out, der = derive(accel, chain, 10.0)
    assert der.direction_changes == 1
    dirs = [s.direction for s in out]
    assert dirs[0] == "increasing" and dirs[-1] == "decreasing"
    assert any("flushed" in s.section.quality for s in out if s.direction == "increasing")
    assert len(full_levels([s for s in out if s.direction == "decreasing"])) >= 5


def test_off_route_stretch_is_reported_as_off_route_and_a_gap_as_gps_gap(rail):
    accel, chain = synth(rail, "increasing", 10.0)
    off = (chain > 100.0) & (chain < 125.0)
    gap = (chain > 50.0) & (chain < 60.0)
    pos = chain.copy()
    pos[off | gap] = np.nan
    out, _ = derive(accel, pos, 10.0, off_route=off)
    by_index = {s.index: s.section.segments_discarded for s in out}
    # sections 4 (80-102), 5 (100-122), 6 (120-142) overlap the off-route stretch
    for k in (4, 5, 6):
        assert by_index[k].get("off-route", 0) > 0, (k, by_index[k])
        assert "gps-gap" not in by_index[k], (k, by_index[k])
    # sections 2 (40-62) and 3 (60-82): the plain gap
    assert by_index[2].get("gps-gap", 0) > 0 and "off-route" not in by_index[2]
    rec = next(s for s in out if s.index == 5).record()
    assert rec["segments_discarded"].get("off-route", 0) > 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="direction_window_m"):
        RouteSectionDeriver(FS_HZ, direction_window_m=0)
    with pytest.raises(ValueError, match="anchor_time_constant_s"):
        RouteSectionDeriver(FS_HZ, anchor_time_constant_s=-1)
    with pytest.raises(ValueError, match="sample_rate"):
        RouteSectionDeriver(100.0)
    der = RouteSectionDeriver(FS_HZ)
    with pytest.raises(ValueError, match="chainage_m must have shape"):
        der.feed(np.zeros(10), np.zeros(9))


def test_pipeline_with_a_route_discards_off_route_segments_as_off_route():
    """Real timeline + RouteChainage + pipeline: fixes 60 m off the line for 40 m of track."""
    import dataclasses

    from edge.core.pipeline import Pipeline, PipelineMeta
    from tests.across_days import SAMPLE_RATE_HZ, build_route, make_pass, rail_profiles

    route = build_route()
    x, rough, _ = rail_profiles()
    p = make_pass(route, x, rough, "increasing", 12.5, 1.7e9, seed=4, gps_noise_m=0.5)
    chain_of = {id(f): float(route.project(f.lat_deg, f.lon_deg)[0]) for f in p.fixes if f.valid}
    fixes = [dataclasses.replace(f, lat_deg=f.lat_deg + 60 / 111_200)
             if f.valid and 300.0 < chain_of[id(f)] < 340.0 else f for f in p.fixes]
    pipeline = Pipeline(PipelineMeta(run_id="off"), SAMPLE_RATE_HZ, 1, route=route)
    items = sorted([(b.receive_monotonic_s, 0, b) for b in p.blocks]
                   + [(f.receive_monotonic_s, 1, f) for f in fixes], key=lambda t: (t[0], t[1]))
    recs = []
    for _, kind, item in items:
        recs += pipeline.push_block(item) if kind == 0 else pipeline.push_fix(item)
    recs += pipeline.flush()
    by_section = {r["section"]: r for r in recs}
    assert pipeline._chainage.off_route_fixes > 20
    # 280-302 m and 320-342 m overlap the stretch; 300-322 m lies wholly inside it and,
    # as after a long GPS gap, gets no record; nowhere is it called a GPS gap
    for k in (14, 16):
        assert by_section[k]["segments_discarded"].get("off-route", 0) >= 1, by_section[k]["segments_discarded"]
    assert 15 not in by_section
    assert not any("gps-gap" in r["segments_discarded"] for r in recs)
    for k in (6, 7, 8, 20):
        assert by_section[k]["segments_used"] == 10, by_section[k]
    assert {r["chainage_ref"] for r in recs} == {"route"} and {r["direction"] for r in recs} == {"increasing"}
