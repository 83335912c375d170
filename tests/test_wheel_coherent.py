"""The wheel removed coherently (docs/calibration.md, eq. C1-C2), against cases whose truth is known.

* The projections and the Gram matrix against the spectrum of the cells with the wheel's
  lines taken out in distance, computed here with numpy (the algebra of eq. C2).
* A rail and a wheel synthesised here, derived with the payload, and the same rail
  derived without the wheel: the truth of the rail x wheel cross term is the difference.
"""

import json

import numpy as np
import pytest
from scipy import signal

from edge.core.bands import band_weights, exact_centres_cpm, nominal_wavelengths_m
from edge.core.derivation import DerivationConfig, derive_sections
from edge.core.spectra import one_sided_density_scale
from edge.core.wheel import CoherentSetup, coherent_gram
from edge.depot.coherent import coherent_rail
from sim.freqdomain import constant_speed_record, random_profile

FS_HZ = 10000.0
CIRC_M = 2.890265


def test_projections_and_gram_equal_the_spectrum_without_the_wheel():
    """sum_s sum_l w s |FFT(hann (y - mean) - wheel)|^2 / K, computed directly, equals
    ms_b - 2 Re conj(b) P + b Gamma conj(b) (the wheel's positive-frequency lines; the
    images at -n / C are 60 dB down at these wavenumbers): within 1e-3 of the rail's ms."""
    rng = np.random.default_rng(3)
    nc, dx, step = 1024, 4.0 / 1024, 512
    bands = nominal_wavelengths_m(0.02, 1.0)
    dk = 1.0 / (nc * dx)
    n_lines = 60
    bw_all = band_weights(n_lines, dk, exact_centres_cpm(bands))
    win = signal.get_window("hann", nc)
    scale = one_sided_density_scale(nc, 1.0 / dx, float(np.sum(win ** 2)), n_lines)
    setup = CoherentSetup(nc, dx, CIRC_M, bands, bw_all, scale, dk)
    n = setup.orders
    b = (rng.normal(size=n.size) + 1j * rng.normal(size=n.size)) * 1e-6 / np.sqrt(n)
    x = (np.arange(nc + 9 * step) + 0.5) * dx
    rail = np.cumsum(rng.normal(0, 1e-7, x.size))                 # a red rail
    wheel = 2 * np.real(np.exp(2j * np.pi * np.outer(x, n) / CIRC_M) @ b)
    resp = 0.8 + 0.4 * rng.random(n_lines)                        # a response the cells carry
    seg_x, specs, rails = [], [], []
    for s in range(10):
        sl = slice(s * step, s * step + nc)
        for prof, out in ((rail + wheel, specs), (rail, rails)):
            y = prof[sl] - prof[sl].mean()
            out.append(np.fft.rfft(y * win)[:n_lines])
        seg_x.append(s * step * dx)
    spec = np.array(specs)[:, None, :]
    inv = np.tile(1.0 / resp, (10, 1))
    pp = setup.projections(spec, inv, seg_x).mean(axis=0)[0]          # (pairs,)
    p = np.zeros((n.size, len(setup.ranges)), complex)                # (orders, bands)
    for k, (i0, i1) in enumerate(setup.ranges):
        p[i0:i1, k] = pp[setup.offsets[k]:setup.offsets[k + 1]]
    gam = coherent_gram(setup.kernel, setup.scale, setup.band_w, 1.0 / resp[:setup.n_lines], n, seg_x, CIRC_M)
    w_b = setup.band_w
    ms = np.mean(np.abs(spec[:, 0, :setup.n_lines]) ** 2 * scale[:setup.n_lines] / resp[:setup.n_lines], axis=0) @ w_b.T
    ms_rail = np.mean(np.abs(np.array(rails)[:, :setup.n_lines]) ** 2 * scale[:setup.n_lines]
                      / resp[:setup.n_lines], axis=0) @ w_b.T
    est = ms - 2 * np.real(np.conj(b) @ p) + np.real(np.einsum("n,bnm,m->b", b, gam, np.conj(b)))
    assert np.all(ms > 1.5 * ms_rail)                                # the wheel is there
    assert est == pytest.approx(ms_rail, rel=1e-3)


def _records(x, prof, v_mps, cfg):
    rec = constant_speed_record(x, prof, v_mps, FS_HZ, pad_m=5.0)
    return [json.loads(json.dumps(s.record(run_id="p", chainage_ref="route")))
            for s in derive_sections(rec.accel_mps2, FS_HZ, rec.position_m, cfg)
            if s.segments_used == 10 and s.chainage_end_m < x[-1] - 5.0]


def test_derived_rail_without_the_wheel_and_its_cross_term():
    """A random rail and a wheel of 40 random harmonics 10 dB below to 2 dB above it (1 m-0.1 m
    bands), one pass at 11 m/s, synthesised here (single wheel, Table 2): the derivation's
    payload (schema_version 3) and eq. C2 give each section's rail within 0.6 dB of the same
    rail derived without the wheel, where taking off the wheel's own mean square (the
    incoherent removal, exact wheel) leaves its cross term, over 1.5 dB somewhere."""
    x, r = random_profile(length_m=250.0, dx_m=0.001, seed=3, corrugations=())
    rng = np.random.default_rng(5)
    n = np.arange(1, 41)
    amp = 9e-6 * (n / 3.0) ** -0.9 * rng.uniform(0.6, 1.4, n.size)
    ph = rng.uniform(0, 2 * np.pi, n.size)
    w = (amp[:, None] * np.cos(2 * np.pi * np.outer(n, x) / CIRC_M + ph[:, None])).sum(axis=0)
    tap = np.clip(np.minimum(x - x[0], x[-1] - x) / 0.5, 0, 1)
    w *= np.sin(0.5 * np.pi * tap) ** 2
    cfg = DerivationConfig(calibration_data=True, wheel_circumference_m=CIRC_M)
    both, rail, wheel = (_records(x, p, 11.0, cfg) for p in (r + w, r, w))
    assert len(both) >= 9 and {d["schema_version"] for d in both} == {3}
    st = {"kind": "stretch", "stretch_id": "s", "method": "multi-speed", "track": both[0]["calibration"]["track"]}
    cal = [dict(d, track_calibrated={"stretch_id": "s"}, levels_uncalibrated_db=d["levels_db"]) for d in both]
    res = coherent_rail(both, cal, [st])
    bands = both[0]["bands_m"]
    cb = [b for b in res[0]["bands_m"] if 0.1 <= b <= 0.8]
    idx = [bands.index(b) for b in cb]
    k = [res[0]["bands_m"].index(b) for b in cb]
    coh, inc = [], []
    for d, d0, dw, rr in zip(both, rail, wheel, res):
        lv, l0, lw = (np.array([q["levels_db"][j] for j in idx], float) for q in (d, d0, dw))
        coh.append(10 * np.log10(np.array(rr["rail_ms_m2"])[k] / 1e-12) - l0)
        inc.append(10 * np.log10(10 ** (lv / 10) - 10 ** (lw / 10)) - l0)
    coh, inc = np.array(coh), np.array(inc)
    assert np.all(np.isfinite(coh))
    assert np.max(np.abs(coh)) < 0.6, np.max(np.abs(coh), axis=0)
    assert np.nanmax(np.abs(inc)) > 1.5


def test_a_harmonic_no_section_saw_leaves_the_bands_it_reaches_unsure():
    """The wheel's harmonics 1-2 (0.35, 0.69 cycle/m) below every PSD's valid lines: their
    Hann lines reach the 1 m band (0.89-1.12 cycle/m), so its wheel is not known there and the
    rail is not published; the 0.5 m band, far from them, is. Given the two harmonics, the
    1 m band is published too."""
    from edge.depot.calibration import remove_wheel

    bands = [float(b) for b in nominal_wavelengths_m(0.02, 1.0)]
    nb = len(bands)
    rec = {"bands_m": bands, "levels_db": [20.0] * nb, "limit_db": [0.0] * nb, "segments_used": 10,
           "calibration": {"dkappa_cpm": 0.25}}
    n_h = int(56.2 * CIRC_M)
    wheel = {"circumference_m": CIRC_M, "levels_db": [0.0] * nb, "sigma_db": [0.05] * nb,
             "systematic_db": [0.1] * nb, "harmonic_ms_m2": [None, None] + [1e-15] * (n_h - 2)}
    out = remove_wheel(rec, wheel)
    assert out["levels_db"][bands.index(1.0)] is None and 1.0 in out["wheel_unsure_bands_m"]
    assert out["levels_db"][bands.index(0.5)] is not None
    wheel["harmonic_ms_m2"] = [1e-15] * n_h
    assert remove_wheel(rec, wheel)["levels_db"][bands.index(1.0)] is not None
