"""The wheel removed coherently: its complex harmonics estimated over a pass, taken out of
each section's spectrum together with their cross term with the rail (docs/calibration.md,
"The wheel removed coherently"; the vehicle's sums: edge.core.wheel).

Within one pass the wheel's harmonic n enters every section's tapered sum with the same
complex amplitude (the run distance is the wheel's rolled distance up to a constant, and
its sign), scaled by the section's transfer: the sum of section i is

    a_in = g_in z_n + rho_in,    g_in = sqrt(R_in) (T00_new / T00_used)(f_in) |T00_used / H_used|(f_in)   (C1)

with z_n the wheel's amplitude [m], rho_in the rail's leak, R_in the response the cells
carry, f_in = n v_i / C and T00, H the wheel's own and the rail's transfers under the
fitted (new) and the configured (used) track. The pass's other sections estimate z_n
(leave-one-out mean of a_jn / g_jn, so that the estimate does not hold section i's own
rail), and with b_in = g_in z_n the section's band mean square without the wheel is

    ms_rail,b = ms_b - 2 Re sum_n conj(b_n) P_nb + sum_nm b_n conj(b_m) Gamma_nmb - E_b         (C2)

(P the vehicle's projections, Gamma edge.core.wheel.coherent_gram, E_b = sum_n
var(z_n) |g_n|^2 Gamma_nnb the mean of the estimate's own error's power, taken off).
Pure functions over summary records.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np

from edge.core.bands import band_weights, exact_centres_cpm
from edge.core.params import VehicleTrack
from edge.core.receptance import coupled_transfer, transfer, transfer_magnitude_sq
from edge.core.spectra import one_sided_density_scale
from edge.core.wheel import coherent_gram, segment_line_kernel

__all__ = ["MIN_SECTIONS", "SPEED_RATIO_MAX", "SPREAD_MAX", "apply_coherent", "coherent_rail", "coherent_wheel", "section_transfer_ratio"]

MIN_SECTIONS = 5   # sections of one pass on one track needed to estimate the wheel (z_n)
SPREAD_MAX = 0.1   # largest RMS relative change of eq. C1's ratio among a section's segments
SPEED_RATIO_MAX = 1.2   # largest ratio of a section's segment speeds (a stop inside it: not coherent)


@lru_cache(maxsize=16)
def _kernel(n_cells: int, cell_m: float, circumference_m: float, n_orders: int, n_lines: int) -> np.ndarray:
    return segment_line_kernel(n_cells, cell_m, circumference_m, np.arange(1, n_orders + 1), n_lines)


@lru_cache(maxsize=16)
def _scale(n_cells: int, cell_m: float, n_lines: int) -> np.ndarray:
    from scipy import signal as _signal

    w = _signal.get_window("hann", n_cells)
    return one_sided_density_scale(n_cells, 1.0 / cell_m, float(np.sum(w * w)), n_lines)


def _wheel_t00(f_hz: np.ndarray, track: VehicleTrack, spacing_m: float) -> np.ndarray:
    """The measured wheel's own transfer T00 (complex) at f (> 0)."""
    if not spacing_m:
        return transfer(2 * np.pi * f_hz, track)
    return coupled_transfer(2 * np.pi * f_hz, [0.0, -spacing_m], track)[..., 0, 0]


def section_transfer_ratio(f_hz, used: VehicleTrack, new: VehicleTrack, used_spacing_m: float = 0.0,
                           new_spacing_m: float = 0.0) -> np.ndarray:
    """(T00_new / T00_used) |T00_used| / |H_used| at f [Hz] (eq. C1 without sqrt R): what the
    wheel's amplitude in the cells of a section compensated with H_used is per metre of wheel
    roughness, where the fitted track is the true one. Complex; 0 where f <= 0."""
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    out = np.zeros(f.shape, dtype=complex)
    ok = f > 0
    if np.any(ok):
        t_new = _wheel_t00(f[ok], new, new_spacing_m)
        t_used = _wheel_t00(f[ok], used, used_spacing_m)
        h_used = np.sqrt(transfer_magnitude_sq(f[ok], used, used_spacing_m))
        out[ok] = t_new / t_used * np.abs(t_used) / h_used
    return out


def _track_of(mapping: dict) -> VehicleTrack:
    names = {f for f in VehicleTrack.__dataclass_fields__}
    return VehicleTrack(**{k: float(v) for k, v in mapping.items() if k in names})


def _valid_orders(rec: dict, n_orders: int, circumference_m: float) -> np.ndarray:
    """Harmonics whose wavenumber lies inside the record's valid PSD lines."""
    cal = rec["calibration"]
    psd = cal["roughness_m2_per_cpm"]
    dk = float(cal["dkappa_cpm"])
    ok = [i for i, v in enumerate(psd) if v is not None]
    if not ok:
        return np.zeros(n_orders, dtype=bool)
    lo, hi = (int(cal["line0"]) + ok[0]) * dk, (int(cal["line0"]) + ok[-1]) * dk
    k = np.arange(1, n_orders + 1) / circumference_m
    return (k >= lo) & (k <= hi)


def _pass_groups(originals: Sequence[dict], stretch_ids: Sequence[Any], stretches: Sequence[dict]) -> list[dict]:
    """The records of one pass, sensor and channel on one fitted stretch, with each section's
    z_in = a_in / g_in (eq. C1), g_in and where z_in is usable (the harmonic inside the PSD's
    valid lines, g known and steady over the section's segments)."""
    by_id = {s.get("stretch_id"): s for s in stretches if s.get("kind") == "stretch"}
    groups: dict[tuple, list[int]] = {}
    for i, (o, sid) in enumerate(zip(originals, stretch_ids)):
        coh = ((o.get("calibration") or {}).get("wheel") or {}).get("coherent")
        st = by_id.get(sid)
        if coh is None or st is None or st.get("method") == "transition":
            continue
        key = (o.get("run_id"), o.get("vehicle_id"), o.get("sensor_id"), o.get("channel"), sid)
        groups.setdefault(key, []).append(i)
    out = []
    for key, idx in groups.items():
        if len(idx) < MIN_SECTIONS:
            continue
        st = by_id[key[-1]]
        new = _track_of(st["track"])
        new_spacing = float(st.get("axle_spacing_m") or 0.0)
        z, g, valid, speeds = [], [], [], []
        n_c = min(len(originals[i]["calibration"]["wheel"]["coherent"]["amplitude_re"]) for i in idx)
        for i in idx:
            o = originals[i]
            w = o["calibration"]["wheel"]
            coh = w["coherent"]
            circ = float(w["circumference_m"])
            a = (np.array(coh["amplitude_re"], float) + 1j * np.array(coh["amplitude_im"], float))[:n_c]
            n = np.arange(1, n_c + 1)
            sp = [float(v) for v in o["calibration"].get("segment_speeds_mps") or [] if v]
            if not sp:
                sp = [float(o.get("speed_mean_mps") or 0.0)]
            # the ratio at each kept segment's speed: the sum averages the wheel's amplitude
            # over the segments; where it changes by more than SPREAD_MAX among them (a stop
            # inside the section), one amplitude does not describe the section (eq. C1)
            ratios = section_transfer_ratio(np.outer(sp, n) / circ, _track_of(o["calibration"]["track"]), new,
                                            float(o["calibration"].get("axle_spacing_m") or 0.0), new_spacing)
            ratios = ratios.reshape(len(sp), n.size)
            ratio = ratios.mean(axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                spread = np.sqrt(np.mean(np.abs(ratios - ratio[None, :]) ** 2, axis=0)) / np.abs(ratio)
            gi = np.sqrt(np.maximum(np.array(coh["harmonic_response"], float)[:n_c], 0.0)) * ratio
            ok = _valid_orders(o, n_c, circ) & (np.abs(gi) > 0) & (spread <= SPREAD_MAX)
            # the cells' response |G H| and its phase change with f = n v / C too, and the
            # payload keeps only their mean over the section: its segments' speeds must agree
            if max(sp) > SPEED_RATIO_MAX * min(sp):
                ok[:] = False
            z.append(np.where(ok, a / np.where(ok, gi, 1.0), 0.0))
            g.append(gi)
            valid.append(ok)
            speeds.append(float(np.mean(sp)))
        out.append({"key": key, "idx": idx, "z": np.array(z), "g": np.array(g), "valid": np.array(valid),
                    "speed_mps": np.array(speeds),
                    "circumference_m": float(originals[idx[0]]["calibration"]["wheel"]["circumference_m"])})
    return out


def coherent_wheel(originals: Sequence[dict], stretches: Sequence[dict],
                   stretch_ids: Sequence[Any]) -> dict[tuple, dict]:
    """The wheel's harmonics' mean squares from the coherent averages, per (vehicle, sensor,
    channel): per pass and stretch W_n = 2 (|mean_i z_in|^2 - var_n) (the rail's part of the
    mean, its scatter over the sections over their number, taken off), then the mean over
    those groups and its standard error over them. {key: {"harmonic_ms_m2" (N,), "sem_m2" (N,),
    "groups" (N,) int, "per_group" (G, N) NaN where not seen}}; stretch_ids: the stretch each
    record lies in (edge.depot.calibration.stretch_for), None outside every stretch."""
    per: dict[tuple, list[np.ndarray]] = {}
    for grp in _pass_groups(originals, stretch_ids, stretches):
        zz, vv = grp["z"], grp["valid"]
        cnt = vv.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            zbar = zz.sum(axis=0) / cnt
            var = np.where(vv, np.abs(zz - zbar[None, :]) ** 2, 0.0).sum(axis=0) / (cnt - 1) / cnt
            wn = np.where(cnt >= MIN_SECTIONS, 2.0 * (np.abs(zbar) ** 2 - var), np.nan)
        per.setdefault(grp["key"][1:4], []).append(wn)
    out = {}
    for key, rows in per.items():
        n_c = min(r.size for r in rows)
        m = np.array([r[:n_c] for r in rows])
        seen = np.isfinite(m).sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(m, axis=0)
            sem = np.nanstd(m, axis=0, ddof=1) / np.sqrt(seen)
        out[key] = {"harmonic_ms_m2": mean, "sem_m2": sem, "groups": seen, "per_group": m}
    return out


def coherent_rail(originals: Sequence[dict], calibrated: Sequence[dict], stretches: Sequence[dict]) -> list[dict | None]:
    """Per record, the rail's band mean squares without the wheel by eq. (C2), in the units of
    the calibrated record, or None where the record has no coherent payload or its pass has
    fewer than MIN_SECTIONS sections on its stretch.

    originals: the summary records (with `calibration.wheel.coherent`); calibrated: the same
    records after calibrate_record (same order: the correction levels_db -
    levels_uncalibrated_db and the stretch used); stretches: the stretch records.
    Each result: {"bands_m", "rail_ms_m2" (per coherent band, NaN where not valid),
    "error_ms_m2" (E_b, the estimate's own error power), "wheel_ms_m2" (b^H Gamma b)}.
    """
    sids = [(c.get("track_calibrated") or {}).get("stretch_id") for c in calibrated]
    out: list[dict | None] = [None] * len(originals)
    for grp in _pass_groups(originals, sids, stretches):
        idx, zz, vv, g, v = grp["idx"], grp["z"], grp["valid"], grp["g"], grp["speed_mps"]
        for r, i in enumerate(idx):
            # the other sections at the section's speed (within SPEED_RATIO_MAX): the cells'
            # response G H, whose phase the payload does not keep, is then the same in them
            # (a slow stretch at 2.7 m/s estimated from sections at 6 m/s was 3.3 dB off)
            pool = (np.maximum(v, v[r]) <= SPEED_RATIO_MAX * np.minimum(v, v[r]))
            pool[r] = False
            vp = vv & pool[:, None]
            m = vp.sum(axis=0)
            if not np.any((m >= MIN_SECTIONS - 1) & vv[r]):
                continue
            with np.errstate(invalid="ignore", divide="ignore"):
                zhat = np.where(m > 0, np.where(vp, zz, 0.0).sum(axis=0) / np.maximum(m, 1), 0.0)
                dev = np.where(vp, np.abs(zz - zhat[None, :]) ** 2, 0.0)
                var_z = np.where(m > 1, dev.sum(axis=0) / np.maximum(m - 1, 1), np.inf) / np.maximum(m, 1)
            usable = (m >= MIN_SECTIONS - 1) & vv[r]   # the section's own harmonic too (steady, valid)
            out[i] = _section_removal(originals[i], calibrated[i], np.where(usable, zhat * g[r], 0.0),
                                      np.where(usable, var_z * np.abs(g[r]) ** 2, 0.0), usable)
    return out


def _section_removal(o: dict, c: dict, b: np.ndarray, var_b: np.ndarray, usable: np.ndarray) -> dict | None:
    w = o["calibration"]["wheel"]
    coh = w["coherent"]
    circ = float(w["circumference_m"])
    dk = float(o["calibration"]["dkappa_cpm"])
    n_lines = len(coh["line_response"])
    n_orders = b.size
    kern = _kernel(int(coh["segment_cells"]), float(coh["cell_m"]), circ, n_orders, n_lines)
    scale = _scale(int(coh["segment_cells"]), float(coh["cell_m"]), n_lines)
    resp = np.array(coh["line_response"], float)
    inv = np.where(resp > 0, 1.0 / np.where(resp > 0, resp, 1.0), 1.0)
    bands_all = [float(x) for x in o["bands_m"]]
    cb = [float(e["band_m"]) for e in coh["bands"]]
    bw = band_weights(n_lines, dk, exact_centres_cpm(np.array(cb)))
    lv0 = np.array([np.nan if v is None else v for v in o["levels_db"]], float)
    lv1 = np.array([np.nan if v is None else v for v in c["levels_db"]], float)
    lvu = np.array([np.nan if v is None else v for v in c.get("levels_uncalibrated_db", o["levels_db"])], float)
    rail, err, wheel = [], [], []
    for k, e in enumerate(coh["bands"]):
        j = bands_all.index(float(e["band_m"]))
        p = np.array(e["re"], float) + 1j * np.array(e["im"], float)
        o0 = int(e["order0"])
        sel = np.arange(o0 - 1, o0 - 1 + p.size)
        sel = sel[sel < n_orders]
        p = p[: sel.size]
        # the harmonics whose lines carry at least 1 % of the band's wheel power must be
        # estimated; the others' kernel tails (below -20 dB of it) are left in
        pw = np.abs(kern[sel]) ** 2 @ bw[k] if sel.size else np.zeros(0)
        main = pw >= 0.01 * pw.max() if sel.size else np.zeros(0, bool)
        if sel.size == 0 or not np.all(usable[sel][main]) or not math.isfinite(lv0[j]) or not math.isfinite(lv1[j]):
            rail.append(math.nan)
            err.append(math.nan)
            wheel.append(math.nan)
            continue
        gam = coherent_gram(kern[sel], scale, bw[k:k + 1], inv, sel + 1, coh["segment_x_m"], circ)[0]
        bs = b[sel]
        cross = 2.0 * float(np.real(np.sum(np.conj(bs) * p)))
        ww = float(np.real(bs @ gam @ np.conj(bs)))
        e_b = float(np.sum(var_b[sel] * np.real(np.diag(gam))))
        ms0 = 10 ** (lv0[j] / 10) * 1e-12
        corr = 10 ** ((lv1[j] - lvu[j]) / 10)
        rail.append((ms0 - cross + ww - e_b) * corr)
        err.append(e_b * corr)
        wheel.append((cross - ww) * corr)
    return {"bands_m": cb, "rail_ms_m2": rail, "error_ms_m2": err, "wheel_ms_m2": wheel}


def apply_coherent(rec: dict, res: dict | None, k_seg: int, n_h: Sequence[float] | np.ndarray,
                   max_sigma_db: float = 0.75) -> dict:
    """remove_wheel's output `rec` with its coherent bands replaced by eq. (C2) where it holds
    (rail > 0): `rail_levels_db`, the random part sqrt(4 x / (K N_h)) of the estimate's own
    error x = E_b / ms_rail beating with the rail (eq. 6 with x for the wheel), the
    systematic part x (E_b taken off, 100 % uncertain); `levels_db` where 1 sigma <= max_sigma_db;
    `wheel_coherent_bands_m` lists the bands done so."""
    if res is None:
        return rec
    out = dict(rec)
    bands = [float(x) for x in rec["bands_m"]]
    tol = 10 ** (max_sigma_db / 10) - 1

    def arr(name: str) -> list[Any]:
        return list(rec.get(name) or [None] * len(bands))

    est, sr, ss, lv = arr("rail_levels_db"), arr("rail_sigma_random_rel"), arr("rail_sigma_systematic_rel"), arr("levels_db")
    unsure = set(float(x) for x in rec.get("wheel_unsure_bands_m", []))
    done = []
    limit = [None if v is None else float(v) for v in rec["limit_db"]]
    for bm, ms, e in zip(res["bands_m"], res["rail_ms_m2"], res["error_ms_m2"]):
        j = bands.index(bm)
        if not (math.isfinite(ms) and ms > 0 and math.isfinite(e)):
            continue
        x = e / ms
        s_rand = math.sqrt(4.0 * x / (max(k_seg, 1) * max(float(n_h[j]), 1.0)))
        s_sys = x
        est[j] = 10 * math.log10(ms / 1e-12)
        sr[j], ss[j] = s_rand, s_sys
        if math.hypot(s_rand, s_sys) <= tol:
            lv[j] = est[j]
            unsure.discard(bm)
        else:
            lv[j] = None
            unsure.add(bm)
        done.append(bm)
    out["rail_levels_db"], out["rail_sigma_random_rel"], out["rail_sigma_systematic_rel"] = est, sr, ss
    out["levels_db"] = lv
    out["exceedance_db"] = [None if (a is None or b is None) else a - b for a, b in zip(lv, limit)]
    out["wheel_unsure_bands_m"] = [b for b in bands if b in unsure]
    out["wheel_coherent_bands_m"] = done
    return out
