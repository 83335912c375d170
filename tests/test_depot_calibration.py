"""The track fit (edge.depot.calibration) against closed forms and independent derivations.

Data: frequency-domain constant-speed synthesis (sim.freqdomain) through the true track's
H, derived by the real derivation configured with Table 2 (calibration_data on), fitted.
"""

from __future__ import annotations

import json
import math
from functools import cache

import numpy as np
import pytest

from edge.depot.calibration import (CalibrationError, FitConfig, calibrate_record, fit_route, fit_track,
                                    observations_from_records, p2_frequency_hz, recompensation_ratio,
                                    stretch_record)
from edge.depot.compare import truth_levels_db
from edge.core.derivation import DerivationConfig, derive_sections
from edge.core.params import VehicleTrack
from sim.freqdomain import constant_speed_record, random_profile

FS_HZ = 4000.0
RAIL_M = 59.9


def _track(k_n_per_m2: float, zeta: float) -> VehicleTrack:
    return VehicleTrack(foundation_stiffness_n_per_m2=k_n_per_m2,
                        foundation_damping_ns_per_m2=2 * zeta * math.sqrt(k_n_per_m2 * RAIL_M))


def p2_closed_form_hz(p: VehicleTrack) -> float:
    """Undamped P2: the wheel mass on the rail's dynamic stiffness in series with the contact.

    Derived here, not taken from edge.receptance: the undamped Euler-Bernoulli beam on a
    Winkler foundation (EI w'''' + k' w - m omega^2 w = F delta(x)) has, below cut-on,
    w(0) = F / (8 EI b^3) with b^4 = (k' - m omega^2) / (4 EI), so its dynamic stiffness is
    K_r = 8 EI b^3; the wheel (mass m_w) on K_r in series with k_H resonates where
    m_w omega^2 = 1 / (1/K_r(omega) + 1/k_H). Solved by bisection.
    """
    def g(w: float) -> float:
        b = ((p.foundation_stiffness_n_per_m2 - p.rail_mass_kg_per_m * w * w) / (4 * p.bending_stiffness_nm2)) ** 0.25
        kr = 8 * p.bending_stiffness_nm2 * b ** 3
        return p.wheel_mass_kg * w * w - 1 / (1 / kr + 1 / p.contact_stiffness_n_per_m)

    lo, hi = 1.0, 0.99 * math.sqrt(p.foundation_stiffness_n_per_m2 / p.rail_mass_kg_per_m)
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if g(mid) < 0 else (lo, mid)
    return lo / (2 * math.pi)


@cache
def _records(k_n_per_m2: float, zeta: float, speeds: tuple, seed: int = 3, length_m: float = 160.0,
             start_m: float = 80.0) -> tuple:
    """Summary records (JSON round trip) of passes at the given speeds over one profile."""
    truth = _track(k_n_per_m2, zeta)
    x, r = random_profile(length_m=length_m, dx_m=0.001, seed=seed)
    cfg = DerivationConfig(calibration_data=True)
    out = []
    for run, v in enumerate(speeds):
        rec = constant_speed_record(x, r, v, FS_HZ, params=truth, pad_m=5.0)
        for s in derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, cfg):
            if s.segments_used == 10 and s.chainage_start_m >= start_m and s.chainage_end_m <= length_m - 5:
                out.append(json.loads(json.dumps(s.record(run_id=f"run{run}-{v}"))))
    return tuple(out)


def test_record_carries_payload_and_schema_2():
    recs = _records(300e6, 0.5, (8.0,))
    assert recs and all(r["schema_version"] == 2 for r in recs)
    cal = recs[0]["calibration"]
    assert cal["track"]["foundation_stiffness_n_per_m2"] == 100e6      # what the derivation used
    assert len(cal["segment_speeds_mps"]) == 10
    assert cal["segment_speeds_mps"][0] == pytest.approx(8.0, rel=1e-3)
    assert cal["dkappa_cpm"] == 0.25
    from pathlib import Path

    import jsonschema

    docs = Path(__file__).resolve().parents[1] / "docs"
    jsonschema.validate(recs[0], json.loads((docs / "summary.schema.json").read_text()))
    # without the key the record stays schema 1, no payload
    x, r = random_profile(length_m=60.0, seed=1)
    rec = constant_speed_record(x, r, 10.0, FS_HZ, pad_m=5.0)
    s = derive_sections(rec.accel_mps2, FS_HZ, rec.position_m)[0].record()
    assert s["schema_version"] == 1 and "calibration" not in s


def test_p2_function_matches_closed_form_light_damping():
    for k in (40e6, 100e6, 300e6):
        p = _track(k, 0.02)
        assert p2_frequency_hz(p) == pytest.approx(p2_closed_form_hz(p), rel=0.005)


@pytest.mark.parametrize("k_true", [300e6, 40e6])
def test_multi_speed_fit_recovers_p2_closed_form(k_true):
    """Passes at 6-16 m/s over a lightly damped track (zeta 0.1), derived with Table 2:
    the fitted track's P2 equals the closed form of the true track within 2 %, k' within 5 %."""
    recs = _records(k_true, 0.1, (6.0, 9.0, 12.0, 16.0))
    obs, skipped = observations_from_records(recs)
    assert skipped == 0
    fit = fit_track(obs)
    assert fit.method == "multi-speed"
    truth = _track(k_true, 0.1)
    f_cf = p2_closed_form_hz(replace_damping(truth, 0.0))
    assert fit.p2_hz == pytest.approx(f_cf, rel=0.02)
    assert fit.track.foundation_stiffness_n_per_m2 == pytest.approx(k_true, rel=0.05)
    assert fit.track.foundation_damping_ns_per_m2 == pytest.approx(truth.foundation_damping_ns_per_m2, rel=0.2)
    assert fit.chi2_per_dof < 1.0  # noise-free synthesis: residual below periodogram scatter


def replace_damping(p: VehicleTrack, c: float) -> VehicleTrack:
    from dataclasses import replace

    return replace(p, foundation_damping_ns_per_m2=c)


def test_one_speed_fit_is_wider_and_flagged():
    recs = _records(300e6, 0.5, (10.0,))
    obs, _ = observations_from_records(recs)
    fit = fit_track(obs)
    assert fit.method == "p2-peak" and "one-speed" in fit.flags
    truth = _track(300e6, 0.5)
    p2_true = p2_frequency_hz(truth)
    assert abs(fit.p2_hz - p2_true) <= max(3 * fit.p2_sigma_hz, 0.1 * p2_true)
    assert fit.sigma_rel("foundation_stiffness_n_per_m2") >= 0.15


def test_recompensation_equals_deriving_with_the_other_track():
    """Derived with Table 2 then re-compensated to track B == derived with track B (one code
    path through the time-domain pre-whitening, the other through eq. 2)."""
    b = _track(250e6, 0.3)
    x, r = random_profile(length_m=110.0, seed=5)
    rec = constant_speed_record(x, r, 11.0, FS_HZ, params=b, pad_m=5.0)
    a_secs = derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, DerivationConfig(calibration_data=True))
    b_secs = derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, DerivationConfig(vehicle_track=b))
    stretch = {"stretch_id": "s", "method": "multi-speed", "fitted": ["foundation_stiffness_n_per_m2"],
               "cov_ln": [[0.0]], "track": {k: float(getattr(b, k)) for k in b.__dataclass_fields__}}
    n = 0
    for sa, sb in zip(a_secs, b_secs):
        if sa.segments_used < 10:
            continue
        out = calibrate_record(sa.record(), stretch)
        la = np.array([np.nan if v is None else v for v in out["levels_db"]])
        truth, _ = truth_levels_db(x, r, sa.chainage_start_m, sa.chainage_end_m, sa.bands_m)
        ok = np.isfinite(la) & np.isfinite(sb.levels_db)
        assert ok.sum() >= 15
        # the window's leakage of a realisation is not known from its PSD: 0.5 dB
        assert np.max(np.abs(la[ok] - sb.levels_db[ok])) < 0.5
        assert np.max(np.abs(la[ok] - truth[ok])) < 0.5
        before = np.nanmax(np.abs(sa.levels_db - truth))
        assert before > 10.0  # the re-compensation had something to correct
        n += 1
    assert n >= 1
    # and eq. 2 against its definition at one line
    ratio = recompensation_ratio([10.0], [11.0], VehicleTrack(), b)
    from edge.core.receptance import transfer_magnitude_sq as h2
    assert ratio[0] == pytest.approx(h2(110.0, b) / h2(110.0, VehicleTrack()), rel=1e-12)


def test_route_finds_the_transition():
    """Two tracks along the route (street k' 40 then slab 300): the boundary from the data."""
    a = _records(40e6, 0.5, (6.0, 15.0), seed=11, length_m=140.0, start_m=60.0)
    b = _records(300e6, 0.5, (6.0, 15.0), seed=12, length_m=140.0, start_m=60.0)
    recs = [dict(r) for r in a]
    for r in b:  # shift the second stretch 200 m along
        r = dict(r)
        r["section"] += 10
        r["chainage_start_m"] += 200.0
        r["chainage_end_m"] += 200.0
        recs.append(r)
    obs, _ = observations_from_records(recs)
    stretches = fit_route(obs)
    assert len(stretches) == 2
    assert stretches[0].chainage_end_m <= 200.0 + 1e-9 < stretches[1].chainage_start_m + 1e-9
    assert stretches[0].fit.track.foundation_stiffness_n_per_m2 == pytest.approx(40e6, rel=0.1)
    assert stretches[1].fit.track.foundation_stiffness_n_per_m2 == pytest.approx(300e6, rel=0.1)
    rec = stretch_record(stretches[1], "s1")
    assert rec["kind"] == "stretch" and rec["method"] == "multi-speed"
    from pathlib import Path

    import jsonschema

    schema = json.loads((Path(__file__).resolve().parents[1] / "docs" / "calibration.schema.json").read_text())
    jsonschema.validate(json.loads(json.dumps(rec, allow_nan=False)), schema)


def test_bad_payload_is_named():
    recs = [dict(r) for r in _records(300e6, 0.5, (8.0,))[:1]]
    recs[0]["calibration"] = dict(recs[0]["calibration"], segment_speeds_mps=[-1.0])
    with pytest.raises(CalibrationError, match="section"):
        observations_from_records(recs)
    with pytest.raises(CalibrationError, match="no observations"):
        fit_track([])
    assert FitConfig().one_speed_ratio > 1


def test_calibrate_and_aggregate_commands(tmp_path, capsys):
    """roughlog calibrate on passes over slab track derived with Table 2, then roughlog
    aggregate --calibration: the daily levels are the calibrated ones, each record names
    its track; without --calibration they are today's (wrong) ones."""
    from edge.depot.aggregate import read_aggregate
    from edge.cli import main

    recs = []
    for n, r in enumerate(_records(300e6, 0.5, (6.0, 9.0, 12.0, 16.0))):
        r = dict(r, chainage_ref="route", time_start_utc=f"2026-12-16T08:{n % 60:02d}:00.000Z")
        recs.append(r)
    summaries = tmp_path / "summaries.jsonl"
    summaries.write_text("".join(json.dumps(r) + "\n" for r in recs))
    cal = tmp_path / "calibration.jsonl"
    assert main(["calibrate", str(summaries), "--out", str(cal)]) == 0
    printed = capsys.readouterr().out
    assert "multi-speed" in printed and "MN/m2" in printed
    stretches = [json.loads(line) for line in cal.read_text().splitlines()]
    assert len(stretches) == 1 and stretches[0]["kind"] == "stretch"
    assert stretches[0]["track"]["foundation_stiffness_n_per_m2"] == pytest.approx(300e6, rel=0.05)
    agg_cal = tmp_path / "agg-cal.jsonl"
    agg_raw = tmp_path / "agg-raw.jsonl"
    assert main(["aggregate", str(summaries), "--calibration", str(cal), "--out", str(agg_cal),
                 "--no-progress"]) == 0
    assert main(["aggregate", str(summaries), "--out", str(agg_raw), "--no-progress"]) == 0
    cal_secs = [r for r in read_aggregate(agg_cal) if r["kind"] == "section"]
    raw_secs = {r["section"]: r for r in read_aggregate(agg_raw) if r["kind"] == "section"}
    assert cal_secs
    x, rough = random_profile(length_m=160.0, dx_m=0.001, seed=3)
    for s in cal_secs:
        assert s["track"]["stretch_id"] == stretches[0]["stretch_id"]
        truth, _ = truth_levels_db(x, rough, s["chainage_start_m"], s["chainage_end_m"], s["bands_m"])
        lc = np.array([np.nan if v is None else v for v in s["levels_db"]])
        lr = np.array([np.nan if v is None else v for v in raw_secs[s["section"]]["levels_db"]])
        ok = np.isfinite(lc)
        assert ok.sum() >= 15
        assert np.max(np.abs(lc[ok] - truth[ok])) < 1.0
        assert np.nanmax(np.abs(lr - truth)) > 10.0
    assert main(["calibrate", str(tmp_path / "missing.jsonl"), "--out", str(cal)]) == 2
    assert "missing.jsonl" in capsys.readouterr().err


WHEEL_C_M = 2.136


def _wheel_profile(x: np.ndarray, phase_m: float, level: float = 1e-6, seed: int = 1):
    """A wheel's roughness as seen at the contact: harmonics n / C up to 56 cycles/m with a
    falling spectrum, on the profile's 1 mm grid (C = 2136 grid steps); returns (roughness
    at x, harmonic numbers, amplitudes)."""
    rng = np.random.default_rng(seed)
    n = np.arange(1, int(WHEEL_C_M * 56) + 1)
    amp = level * (n / 10.0) ** -0.8 * rng.uniform(0.5, 1.5, n.size)
    ph = rng.uniform(0, 2 * np.pi, n.size)
    nb = round(WHEEL_C_M / 0.001)
    spec = np.zeros(nb // 2 + 1, dtype=complex)
    spec[n] = amp * np.exp(1j * ph) * nb / 2
    one_turn = np.fft.irfft(spec, nb)
    idx = (np.arange(x.size) + round(phase_m / 0.001)) % nb
    return one_turn[idx], n, amp


@pytest.mark.parametrize("wheel_level", [0.5e-6, 3e-6])
def test_wheel_separated_and_removed(wheel_level):
    """Rail + a wheel 3-10 dB under the rail (0.5e-6) or rougher than it at short
    wavelengths (3e-6), slab track derived with Table 2: the wheel's band levels within
    3 dB of its truth wherever it is within 10 dB of the rail; the rail without it within
    2 dB of the rail's truth wherever reported, and (smoother wheel) at least 80 % of the
    bands reported; where the wheel is the rougher, the bands not reported are listed."""
    from edge.depot.calibration import calibrate, calibrate_records, combine_passes

    truth = _track(300e6, 0.5)
    x, r = random_profile(length_m=200.0, dx_m=0.001, seed=21)
    cfg = DerivationConfig(calibration_data=True, wheel_circumference_m=WHEEL_C_M)
    recs = []
    for run, v in enumerate((6.0, 9.0, 12.0, 16.0)):
        w, n, amp = _wheel_profile(x, phase_m=0.37 * run, level=wheel_level)
        rec = constant_speed_record(x, r + w, v, FS_HZ, params=truth, pad_m=5.0, drop_above_nyquist=True)
        for s in derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, cfg):
            if s.segments_used == 10 and s.chainage_start_m >= 60 and s.chainage_end_m <= 195:
                recs.append(json.loads(json.dumps(s.record(run_id=f"run{run}", sensor_id="A1"))))
    out, _ = calibrate(recs)
    from pathlib import Path

    import jsonschema

    schema = json.loads((Path(__file__).resolve().parents[1] / "docs" / "calibration.schema.json").read_text())
    for o in out:
        jsonschema.validate(json.loads(json.dumps(o, allow_nan=False)), schema)
    stretch = [o for o in out if o["kind"] == "stretch"]
    wheel = [o for o in out if o["kind"] == "wheel"]
    assert len(stretch) == 1 and len(wheel) == 1
    assert stretch[0]["track"]["foundation_stiffness_n_per_m2"] == pytest.approx(300e6, rel=0.1)
    bands = np.array(wheel[0]["bands_m"])
    from edge.core.bands import band_edges, level_db
    lo, hi = band_edges(exact_centres(bands))
    kh = n / WHEEL_C_M
    wheel_true = level_db(np.array([np.sum(amp[(kh >= a) & (kh < b)] ** 2 / 2) for a, b in zip(lo, hi)]))
    rail_true = np.mean([truth_levels_db(x, r, c["chainage_start_m"], c["chainage_end_m"], bands)[0]
                         for c in recs[:3]], axis=0)
    wl = np.array([np.nan if v is None else v for v in wheel[0]["levels_db"]])
    near = wheel_true >= rail_true - 10
    assert near.sum() >= 6
    err = wl[near] - wheel_true[near]
    # wherever reported, within 3 dB; where the wheel is within 3 dB of the rail, reported
    assert np.all(np.isfinite(wl[wheel_true >= rail_true - 3]))
    assert np.all(np.abs(err[np.isfinite(err)]) <= 3.0), "\n".join(" ".join(f"{v:6.1f}" for v in row) for row in (wheel_true, rail_true, wl))
    # the product: per section, the mean square over the passes (as roughlog aggregate,
    # which publishes the rail where that average is sure enough: combine_passes); here
    # each pass meets the wheel 0.37 m further round, so the cross terms are independent
    cal = combine_passes(calibrate_records(recs, out), cross_term_averages=True)
    by_sec: dict = {}
    for c in cal:
        by_sec.setdefault(c["section"], []).append(c)
    n_rep = 0
    for sec, cs in by_sec.items():
        t, _ = truth_levels_db(x, r, cs[0]["chainage_start_m"], cs[0]["chainage_end_m"], bands)
        lv = np.array([[np.nan if v is None else v for v in c["levels_db"]] for c in cs])
        with np.errstate(divide="ignore", invalid="ignore"):
            lr = 10 * np.log10(np.nanmean(10 ** (lv / 10), axis=0))
        ok = np.isfinite(lr)
        assert np.all(np.abs(lr[ok] - t[ok]) <= 2.0), (sec, lr - t)
        n_rep += ok.sum()
    if wheel_level < 1e-6:
        assert n_rep >= 0.8 * len(by_sec) * bands.size
    else:
        rougher = bands[wheel_true > rail_true + 1]
        assert rougher.size >= 3
        for c in cal:  # every band where the wheel is the rougher is said to be unsure
            assert set(rougher) <= set(c["wheel_unsure_bands_m"]) | {b for b, v in zip(bands, c["levels_db"]) if v is None}


def exact_centres(bands):
    from edge.core.bands import exact_centres_cpm
    return exact_centres_cpm(bands)
