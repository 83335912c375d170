"""Derived band levels beside the actual roughness's: the library of `roughlog compare`.

For every summary record (one section of one channel), the actual roughness of
the truth profile (`roughlog sim`'s truth.csv: distance_m, roughness_m) is put
through the same analysis the derivation uses: segments of `segment_length_m`
(4 m) every `segment_length_m × (1 − overlap)` (2 m) across the section's span,
each with its mean removed, a periodic Hann window and the one-sided periodogram
(method eq. 5–7, here in distance: Δκ = 1 / l_s), averaged over the segments
(Welch), then EN 15610 band mean squares (`edge.core.bands.band_mean_squares`, Annex C
edge sharing) and levels in dB re 1 µm. The error per band is derived − actual.

A section is *comparable* when the truth has as many whole segments in it as the
derivation used (the derivation may have discarded segments — low speed,
smearing, gaps — that the truth cannot know about). `offset_m` adds to the
records' chainage to get the truth's distance (a GPS latency shifts the chainage
by v × latency).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from edge.core.bands import band_mean_squares, exact_centres_cpm, level_db
from edge.core.spectra import one_sided_density_scale


def truth_levels_db(distance_m: np.ndarray, roughness_m: np.ndarray, start_m: float, end_m: float,
                    bands_m, segment_length_m: float = 4.0, overlap: float = 0.5) -> tuple[np.ndarray, int]:
    """Band levels [dB re 1 um] of the truth over [start_m, end_m] by the derivation's Welch.

    Parameters:
        distance_m, roughness_m: the profile on a uniform grid (dx) [m].
        start_m, end_m: the section's span [m]; segments start at start_m + m step,
            step = segment_length_m (1 - overlap), and must lie wholly within both the
            span and the profile.
        bands_m: nominal centre wavelengths [m].

    Returns:
        (levels_db per band, number of segments averaged). One-sided PSD of segment
        y (N samples, mean removed, periodic Hann w): P_k = c_k |sum y w e^{-2 pi i k n/N}|^2
        / (f_x S_2), f_x = 1/dx samples per m, S_2 = sum w^2, c_k = 2 except DC and the
        Nyquist line (1); lines kappa_k = k / (N dx) = k / l_s.
    """
    d = np.asarray(distance_m, float)
    r = np.asarray(roughness_m, float)
    dx = float(d[1] - d[0])
    n = int(round(segment_length_m / dx))
    step = segment_length_m * (1.0 - overlap)
    w = signal.get_window("hann", n)
    scale = one_sided_density_scale(n, 1.0 / dx, float(np.sum(w * w)))
    psd_sum = None
    used = 0
    k_max = int(math.floor((end_m - start_m - segment_length_m) / step + 1e-9))
    for m in range(k_max + 1):
        x0 = start_m + m * step
        i0 = int(math.ceil((x0 - d[0]) / dx - 1e-6))
        if i0 < 0 or i0 + n > len(d):
            continue
        y = r[i0:i0 + n]
        y = y - y.mean()
        p = np.abs(np.fft.rfft(y * w)) ** 2 * scale
        psd_sum = p if psd_sum is None else psd_sum + p
        used += 1
    centres = exact_centres_cpm(np.asarray(bands_m, float))
    if psd_sum is None:  # no whole segment in the span
        return np.full(len(centres), np.nan), 0
    dk = 1.0 / (n * dx)
    return np.asarray(level_db(band_mean_squares(psd_sum / used, dk, centres)), float), used


@dataclass
class SectionComparison:
    section: int
    channel: int
    chainage_start_m: float
    chainage_end_m: float
    speed_min_mps: float | None
    speed_max_mps: float | None
    segments_used: int
    truth_segments: int
    comparable: bool
    bands_m: list
    derived_db: list
    actual_db: list
    error_db: list
    worst_abs_error_db: float | None
    worst_band_m: float | None


def compare_records(records, distance_m, roughness_m, segment_length_m: float = 4.0, overlap: float = 0.5,
                    offset_m: float = 0.0) -> list[SectionComparison]:
    """One SectionComparison per record (see the module docstring)."""
    out = []
    for rec in records:
        bands = [float(b) for b in rec["bands_m"]]
        start = float(rec["chainage_start_m"]) + offset_m
        end = float(rec["chainage_end_m"]) + offset_m
        actual, n_truth = truth_levels_db(distance_m, roughness_m, start, end, bands, segment_length_m, overlap)
        derived = np.array([np.nan if v is None else float(v) for v in rec["levels_db"]])
        err = derived - actual
        comparable = n_truth > 0 and n_truth == int(rec["segments_used"])
        fin = np.isfinite(err)
        worst = worst_band = None
        if fin.any():
            i = int(np.nanargmax(np.where(fin, np.abs(err), -1.0)))
            worst, worst_band = float(abs(err[i])), bands[i]
        tolist = lambda a: [None if not math.isfinite(x) else round(float(x), 3) for x in a]  # noqa: E731
        out.append(SectionComparison(int(rec["section"]), int(rec.get("channel", 0)), float(rec["chainage_start_m"]),
                                     float(rec["chainage_end_m"]), rec.get("speed_min_mps"), rec.get("speed_max_mps"),
                                     int(rec["segments_used"]), n_truth, comparable, bands, tolist(derived),
                                     tolist(actual), tolist(err), None if worst is None else round(worst, 3),
                                     worst_band))
    return out


def read_records(path: str) -> list[dict]:
    records = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{i}: not JSON: {exc}") from None
            for key in ("section", "chainage_start_m", "chainage_end_m", "bands_m", "levels_db", "segments_used"):
                if key not in rec:
                    raise ValueError(f"{path}:{i}: summary record has no {key!r}")
            records.append(rec)
    return records
