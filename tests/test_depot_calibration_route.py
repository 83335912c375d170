"""Issue 15, second stop: the bogie's second wheel, transitions, the calibration plot.

Physics against independent checks: the two-wheel transfer solved here by hand (the 2 x 2
system of docs/calibration.md "Wheel-to-wheel coupling", with the beam's cross-receptance
checked against its static closed form), a two-wheel record synthesised here in the
frequency domain, derived by the real derivation.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from edge.core.derivation import DerivationConfig, derive_sections
from edge.core.params import VehicleTrack
from edge.core.receptance import (rail_cross_receptance, rail_receptance, transfer, transfer_magnitude_sq,
                                  wheel_transfer_magnitude_sq)
from edge.depot.calibration import calibrate_record, fit_route, observations_from_records, stretch_record
from edge.depot.compare import truth_levels_db
from sim.freqdomain import random_profile

FS_HZ = 4000.0
SPACING_M = 1.8


def _two_wheel_by_hand(f_hz: np.ndarray, p: VehicleTrack, a_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(T00, T01) of two equal wheels a_m apart: A = [[D, X], [X, D]], D = H_w + 1/k_H + H_r(0),
    X = H_r(a); T = A^-1 / m_w = [[D, -X], [-X, D]] / (m_w (D^2 - X^2))."""
    w = 2 * np.pi * f_hz
    d = -1.0 / (p.wheel_mass_kg * w * w) + 1.0 / p.contact_stiffness_n_per_m + rail_receptance(w, p)
    x = rail_cross_receptance(w, a_m, p)
    den = p.wheel_mass_kg * (d * d - x * x)
    return d / den, -x / den


def test_cross_receptance_static_closed_form():
    """H_r(x, omega -> 0) = e^{-beta x} (cos beta x + sin beta x) / (8 EI beta^3), beta^4 = k' / (4 EI)."""
    p = VehicleTrack()
    beta = (p.foundation_stiffness_n_per_m2 / (4 * p.bending_stiffness_nm2)) ** 0.25
    for x in (0.0, 0.6, 1.8):
        cf = math.exp(-beta * x) * (math.cos(beta * x) + math.sin(beta * x)) / (8 * p.bending_stiffness_nm2 * beta ** 3)
        assert rail_cross_receptance(np.array([1e-3]), x, p)[0].real == pytest.approx(cf, rel=1e-4)


def test_coupled_magnitudes_against_the_two_by_two_by_hand():
    p = VehicleTrack()
    f = np.geomspace(2.0, 2000.0, 300)
    t00, t01 = _two_wheel_by_hand(f, p, SPACING_M)
    assert transfer_magnitude_sq(f, p, SPACING_M) == pytest.approx(np.abs(t00) ** 2 + np.abs(t01) ** 2, rel=1e-9)
    assert wheel_transfer_magnitude_sq(f, p, SPACING_M) == pytest.approx(np.abs(t00) ** 2, rel=1e-9)
    # far apart the wheels do not see each other: the single wheel's H
    h = transfer(2 * np.pi * f, p)
    assert transfer_magnitude_sq(f, p, 60.0) == pytest.approx(np.abs(h) ** 2, rel=1e-3)
    assert transfer_magnitude_sq(f, p, 0.0) == pytest.approx(np.abs(h) ** 2, rel=1e-12)


def _two_wheel_record(x, r, v_mps: float, p: VehicleTrack, a_m: float, pad_m: float = 5.0):
    """Constant-speed axle-box acceleration of the leading wheel with a second wheel a_m
    behind on the same rail, synthesised here: per Fourier line (wavenumber kappa, f = kappa v)
    A = (T00 + T01 e^{-2 pi i kappa a}) R, the second wheel meeting the rail a_m later."""
    dx = x[1] - x[0]
    n_pad = int(round(pad_m / dx))
    while abs((x.size + n_pad) * dx * FS_HZ / v_mps - round((x.size + n_pad) * dx * FS_HZ / v_mps)) > 1e-9:
        n_pad += 1
    prof = np.concatenate([r, np.zeros(n_pad)])
    period = prof.size * dx
    nt = int(round(period * FS_HZ / v_mps))
    spec = np.fft.rfft(prof) / prof.size
    spec = spec[: nt // 2 + 1]
    kappa = np.arange(spec.size) / period
    f = kappa * v_mps
    t00, t01 = np.zeros(f.size, complex), np.zeros(f.size, complex)
    t00[1:], t01[1:] = _two_wheel_by_hand(f[1:], p, a_m)
    h = t00 + t01 * np.exp(-2j * np.pi * kappa * a_m)
    tspec = np.zeros(nt // 2 + 1, complex)
    tspec[: spec.size] = spec * h
    if nt % 2 == 0:
        tspec[-1] = tspec[-1].real
    acc = np.fft.irfft(tspec * nt, nt)
    return acc, x[0] + v_mps * np.arange(nt) / FS_HZ


def test_coupled_derivation_removes_the_second_wheels_bias():
    """Ballast (Table 2), 14 m/s, two wheels 1.8 m apart, synthesised by hand: derived with
    the single wheel's H the 20-31.5 mm bands (560-700 Hz, where the second wheel's rail
    wave reaches the first) are biased; with DerivationConfig(axle_spacing_m=1.8) they are
    within 1 dB of the truth, and the single-wheel default is unchanged by the option's
    existence (the paper's case)."""
    p = VehicleTrack()
    x, r = random_profile(length_m=130.0, dx_m=0.001, seed=8)
    acc, pos = _two_wheel_record(x, r, 14.0, p, SPACING_M)
    err = {}
    for a in (None, SPACING_M):
        secs = [s for s in derive_sections(acc, FS_HZ, pos, DerivationConfig(axle_spacing_m=a))
                if s.segments_used == 10 and s.chainage_end_m < 125.0]
        assert len(secs) >= 3
        e = []
        for s in secs:
            t, _ = truth_levels_db(x, r, s.chainage_start_m, s.chainage_end_m, s.bands_m)
            e.append(s.levels_db - t)
        err[a] = np.nanmean(np.array(e), axis=0)
        bands = secs[0].bands_m
    short = (bands <= 0.0316) & (bands >= 0.0199)
    assert np.nanmax(np.abs(err[None][short])) > 1.5, err[None]
    assert np.nanmax(np.abs(err[SPACING_M][short])) < 1.0, err[SPACING_M]
    assert np.nanmax(np.abs(err[SPACING_M])) < 1.0


def _section_records(k_n_per_m2: float, speeds, seed: int, first_section: int, start_m: float):
    """Summary records (JSON round trip) of passes over one single-wheel track: four sections."""
    from sim.freqdomain import constant_speed_record

    truth = VehicleTrack(foundation_stiffness_n_per_m2=k_n_per_m2,
                         foundation_damping_ns_per_m2=2 * 0.5 * math.sqrt(k_n_per_m2 * 59.9))
    x, r = random_profile(length_m=170.0, dx_m=0.001, seed=seed)
    out = []
    for run, v in enumerate(speeds):
        rec = constant_speed_record(x, r, v, FS_HZ, params=truth, pad_m=5.0)
        for s in derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, DerivationConfig(calibration_data=True)):
            if s.segments_used == 10 and s.chainage_end_m <= 165.0:
                out.append(json.loads(json.dumps(s.record(run_id=f"run{run}", chainage_ref="route"))))
    # the first four whole sections, numbered from first_section at start_m (hop 20 m)
    secs = sorted(set.intersection(*({d["section"] for d in out if d["run_id"] == f"run{n}"}
                                     for n in range(len(speeds)))))[:4]
    out = [d for d in out if d["section"] in secs]
    for d in out:
        i = secs.index(d["section"])
        d.update(section=first_section + i, chainage_start_m=start_m + 20.0 * i,
                 chainage_end_m=start_m + 20.0 * i + 22.0)
    return out


def test_a_one_section_stretch_between_two_is_a_transition_not_a_track():
    """Street (k' 40) - one section of slab - street: the lone section is flagged a
    transition (not fitted, no level published, the record says so); at an end of the
    route a one-section stretch joins its neighbour."""
    speeds = (6.0, 15.0)
    street_a = _section_records(40e6, speeds, 31, 0, 0.0)              # sections 0-3, 0-82 m
    lone = [dict(r, section=4, chainage_start_m=80.0, chainage_end_m=102.0)
            for r in _section_records(300e6, speeds, 32, 0, 0.0) if r["section"] == 1]
    street_b = _section_records(40e6, speeds, 33, 5, 100.0)            # sections 5-8, 100-182 m
    assert {r["section"] for r in street_a} == {0, 1, 2, 3} and len(lone) == 2
    obs, _ = observations_from_records(street_a + lone + street_b)
    stretches = fit_route(obs)
    assert [s.fit.method for s in stretches] == ["multi-speed", "transition", "multi-speed"]
    tr = stretch_record(stretches[1], "t")
    assert tr["flags"] == ["transition"] and tr["sections"] == [4]
    from pathlib import Path

    import jsonschema

    schema = json.loads((Path(__file__).resolve().parents[1] / "docs" / "calibration.schema.json").read_text())
    jsonschema.validate(json.loads(json.dumps(tr, allow_nan=False)), schema)
    out = calibrate_record(lone[0], tr)
    assert all(v is None for v in out["levels_db"]) and "transition" in out["quality"]
    assert out["levels_uncalibrated_db"] == lone[0]["levels_db"]
    assert out["calibration_unsure_bands_m"]
    for st in stretches[::2]:
        assert st.fit.track.foundation_stiffness_n_per_m2 == pytest.approx(40e6, rel=0.15)
    # the same lone section at the start of the route joins the stretch after it
    first = [dict(r, section=4, chainage_start_m=80.0, chainage_end_m=102.0) for r in lone]
    s2 = fit_route(observations_from_records(first + street_b)[0])
    assert [s.fit.method for s in s2] == ["multi-speed"] and s2[0].sections == (4, 5, 6, 7, 8)


def test_plot_calibration_draws_p2_and_k_along_the_route(tmp_path):
    """The plot's series are the stretch records' values: P2 and k' as steps over each
    stretch's span, the per-section fits as markers, a transition a gap."""
    from tests.conftest import require_module

    require_module("matplotlib")
    import matplotlib.image

    from edge.depot.plots import PlotError, plot_calibration

    def stretch(a, b, k, p2, method="multi-speed", secs=(0, 1)):
        return {"kind": "stretch", "chainage_ref": "route", "stretch_id": f"route:{a}", "chainage_start_m": a,
                "chainage_end_m": b, "method": method, "sections": list(secs), "p2_hz": p2, "p2_sigma_hz": 0.5,
                "sigma_rel": {"foundation_stiffness_n_per_m2": 0.02},
                "track": {"foundation_stiffness_n_per_m2": k, "foundation_damping_ns_per_m2": 7e4},
                "section_p2_hz": {str(s): p2 + 0.1 * n for n, s in enumerate(secs)},
                "section_k_n_per_m2": {str(s): k for s in secs}}

    recs = [stretch(0.0, 440.0, 40e6, 30.1, secs=range(22)), stretch(440.0, 462.0, 1e8, 43.4, "transition", (22,)),
            stretch(462.0, 1250.0, 100e6, 43.4, secs=range(23, 62)), {"kind": "wheel"}]
    res = plot_calibration(recs, tmp_path / "cal.png")
    img = matplotlib.image.imread(res.path)
    assert img.shape[0] > 400 and img.shape[1] > 600 and float(img[..., :3].std()) > 0.05
    p2 = res.series["P2, stretch"]
    assert list(p2["x"][:2]) == [0.0, 440.0] and list(p2["y"][:2]) == [30.1, 30.1]
    assert np.all(np.isnan(p2["y"][3:5]))           # the transition has no value
    assert list(p2["y"][6:8]) == [43.4, 43.4]
    k = res.series["k', stretch"]
    assert k["y"][0] == pytest.approx(40.0) and k["y"][6] == pytest.approx(100.0)
    sec = res.series["P2, sections"]
    assert sec["x"].size == 22 + 1 + 39 and sec["y"][1] == pytest.approx(30.2)
    assert "1 transition" in res.title
    with pytest.raises(PlotError, match="no stretch"):
        plot_calibration([{"kind": "wheel"}], tmp_path / "none.png")


def test_combine_passes_counts_the_cross_term_once_unless_it_averages():
    """Two passes of the same rail, each with the rail's estimate at 10 dB, random part 0.2 and
    no systematic part: correlated (the wheel at the same angle: one direction) s = 0.2 =
    0.79 dB, above a 0.75 dB limit; independent (the two directions, or told so) s = 0.2 /
    sqrt(2) = 0.61 dB, below it (eq. 7)."""
    from edge.depot.calibration import combine_passes

    def rec(run):
        return {"section": 1, "chainage_start_m": 0.0, "chainage_end_m": 22.0, "run_id": run,
                "bands_m": [0.1], "levels_db": [None], "limit_db": [0.0], "rail_levels_db": [10.0],
                "rail_sigma_random_rel": [0.2], "rail_sigma_systematic_rel": [0.0], "wheel_unsure_bands_m": [0.1]}

    same = combine_passes([rec("a"), rec("b")], max_sigma_db=0.75)
    assert [r["levels_db"] for r in same] == [[None], [None]]
    # out and back: the wheel at another angle, the two cross terms independent
    both = combine_passes([dict(rec("a"), direction="increasing"), dict(rec("b"), direction="decreasing")],
                          max_sigma_db=0.75)
    assert [r["levels_db"] for r in both] == [[10.0], [10.0]]
    indep = combine_passes([rec("a"), rec("b")], max_sigma_db=0.75, cross_term_averages=True)
    assert [r["levels_db"] for r in indep] == [[10.0], [10.0]]
    assert indep[0]["combined_bands_m"] == [0.1] and indep[0]["wheel_unsure_bands_m"] == []
    assert 10 * math.log10(1.2) > 0.75 > 10 * math.log10(1 + 0.2 / math.sqrt(2))


def test_one_speed_on_a_heavily_damped_track_says_it_cannot():
    """One speed over a track with no P2 peak to find (k' 40 MN/m^2, zeta 3: |Q| rises 1.1
    times, computed here from |Q| = |H| / omega^2 on a grid): the fit is flagged "no-peak"
    and every band of its records is left unsure by calibrate_record; a lightly damped one
    (zeta 0.1) is not flagged."""
    from edge.depot.calibration import Stretch, fit_track, p2_prominence

    def q_rise(p):
        f = np.geomspace(2.0, 1000.0, 5000)
        q = np.abs(transfer(2 * np.pi * f, p)) / (2 * np.pi * f) ** 2
        return q.max() / q[0]

    def track(k, zeta):
        return VehicleTrack(foundation_stiffness_n_per_m2=k,
                            foundation_damping_ns_per_m2=2 * zeta * math.sqrt(k * 59.9))

    heavy, light = track(40e6, 3.0), track(300e6, 0.1)
    assert p2_prominence(heavy) == pytest.approx(q_rise(heavy), rel=1e-3) and q_rise(heavy) < 1.5
    assert p2_prominence(light) > 5
    for truth, flagged in ((heavy, True), (light, False)):
        from sim.freqdomain import constant_speed_record

        x, r = random_profile(length_m=110.0, dx_m=0.001, seed=41)
        rec = constant_speed_record(x, r, 10.0, FS_HZ, params=truth, pad_m=5.0)
        recs = [json.loads(json.dumps(s.record(run_id="one")))
                for s in derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, DerivationConfig(calibration_data=True))
                if s.segments_used == 10]
        fit = fit_track(observations_from_records(recs)[0])
        assert fit.method == "p2-peak" and ("no-peak" in fit.flags) == flagged
        if flagged:
            out = calibrate_record(recs[0], stretch_record(Stretch(0.0, 110.0, (0,), fit), "s"))
            assert all(v is None for v in out["levels_db"])


def test_first_stop_records_without_half_orders_are_still_read():
    """Schema 2 records of the first stop carry no `between_ms_m2` (and no `axle_spacing_m`):
    the wheel falls back to the modelled leak (W2) for them, the payload's H is the single
    wheel's, and the records are re-compensated and have the wheel removed as before."""
    from edge.depot.calibration import calibrate, calibrate_records, wheel_spectra
    from sim.freqdomain import constant_speed_record

    x, r = random_profile(length_m=150.0, dx_m=0.001, seed=43)
    recs = []
    for run, v in enumerate((7.0, 12.0)):
        rec = constant_speed_record(x, r, v, FS_HZ, pad_m=5.0)
        cfg = DerivationConfig(calibration_data=True, wheel_circumference_m=2.89)
        for s in derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, cfg):
            if s.segments_used == 10:
                d = json.loads(json.dumps(s.record(run_id=f"r{run}", chainage_ref="route")))
                assert len(d["calibration"]["wheel"]["between_ms_m2"]) == len(d["calibration"]["wheel"]["harmonic_ms_m2"]) + 1
                del d["calibration"]["wheel"]["between_ms_m2"]
                recs.append(d)
    assert len(recs) >= 6 and all("axle_spacing_m" not in d["calibration"] for d in recs)
    out, skipped = calibrate(recs)
    assert skipped == 0 and [o["kind"] for o in out].count("wheel") == 1
    w = wheel_spectra(recs, out)[0]
    assert w["systematic_db"] and set(w["systematic_db"]) == {3.0}   # modelled leak: 3 dB
    cal = calibrate_records(recs, out)
    assert all(c["track_calibrated"] is not None and "rail_levels_db" in c for c in cal)
