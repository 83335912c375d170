"""`roughlog compare SUMMARIES TRUTH.csv [--json]`: derived band levels beside the actual roughness's.

For every summary record (one section of one channel), the actual roughness of
the truth profile (`roughlog sim`'s truth.csv: distance_m, roughness_m) is put
through the same analysis the derivation uses: segments of `segment_length_m`
(4 m) every `segment_length_m × (1 − overlap)` (2 m) across the section's span,
each with its mean removed, a periodic Hann window and the one-sided periodogram
(method eq. 5–7, here in distance: Δκ = 1 / l_s), averaged over the segments
(Welch), then EN 15610 band mean squares (`edge.bands.band_mean_squares`, Annex C
edge sharing) and levels in dB re 1 µm. The error per band is derived − actual.

A section is *comparable* when the truth has as many whole segments in it as the
derivation used (the derivation may have discarded segments — low speed,
smearing, gaps — that the truth cannot know about); the worst error is taken over
comparable sections. `--offset-m` adds to the records' chainage to get the
truth's distance (a GPS latency shifts the chainage by v × latency).

Exit status: 0 done, 1 nothing comparable, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np
from scipy import signal

from edge.bands import band_mean_squares, exact_centres_cpm, level_db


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
    s2 = float(np.sum(w * w))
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
        p = np.abs(np.fft.rfft(y * w)) ** 2 / ((1.0 / dx) * s2)
        p[1:] *= 2.0
        if n % 2 == 0:
            p[-1] /= 2.0
        psd_sum = p if psd_sum is None else psd_sum + p
        used += 1
    centres = exact_centres_cpm(np.asarray(bands_m, float))
    if used == 0:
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


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = (
        "examples:\n"
        "  roughlog sim --out run1 && roughlog replay run1/raw.mcap --out run1 --set prewhiten=false \\\n"
        "      --section-origin-m 5 && roughlog compare run1/summaries.jsonl run1/truth.csv\n"
        "exit status: 0 done, 1 nothing comparable, 2 bad input")
    parser.add_argument("summaries", metavar="SUMMARIES", help="summary records (JSON Lines)")
    parser.add_argument("truth", metavar="TRUTH.csv", help="truth profile (distance_m,roughness_m)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--markdown", action="store_true", help="print Markdown tables (for docs)")
    parser.add_argument("--segment-length-m", type=float, default=4.0, help="derivation segment length (4)")
    parser.add_argument("--overlap", type=float, default=0.5, help="segment overlap (0.5)")
    parser.add_argument("--offset-m", type=float, default=0.0, help="truth distance = chainage + offset (0)")
    parser.add_argument("--channel", type=int, default=None, help="only this channel")
    parser.add_argument("--section", type=int, default=None, help="only this section index")
    parser.add_argument("--min-segments", type=int, default=1, metavar="K",
                        help="only sections whose derivation used at least K segments (default 1)")


def _fmt(x) -> str:
    return "   -  " if x is None else f"{x:6.2f}"


def run(args: argparse.Namespace) -> int:
    from sim.run import read_truth_csv

    try:
        records = read_records(args.summaries)
        dist, rough = read_truth_csv(args.truth)
        if not (args.segment_length_m > 0 and 0 <= args.overlap < 1):
            raise ValueError("--segment-length-m must be > 0 and --overlap in [0, 1)")
    except (OSError, ValueError) as exc:
        print(f"roughlog compare: {exc}", file=sys.stderr)
        return 2
    if args.channel is not None:
        records = [r for r in records if int(r.get("channel", 0)) == args.channel]
    if args.section is not None:
        records = [r for r in records if int(r["section"]) == args.section]
    records = [r for r in records if int(r["segments_used"]) >= args.min_segments]
    comps = compare_records(records, dist, rough, args.segment_length_m, args.overlap, args.offset_m)
    ok = [c for c in comps if c.comparable and c.worst_abs_error_db is not None]
    worst = max(ok, key=lambda c: c.worst_abs_error_db) if ok else None
    if args.json:
        print(json.dumps({
            "sections": [asdict(c) for c in comps],
            "comparable_sections": len(ok),
            "worst_abs_error_db": worst.worst_abs_error_db if worst else None,
            "worst_section": worst.section if worst else None,
            "worst_channel": worst.channel if worst else None,
            "worst_band_m": worst.worst_band_m if worst else None,
        }, indent=1))
    elif args.markdown:
        for c in comps:
            sp = ""
            if c.speed_min_mps is not None and c.speed_max_mps is not None:
                sp = f", {c.speed_min_mps:.2f}→{c.speed_max_mps:.2f} m/s"
            state = "" if c.comparable else f" — not comparable (derived used {c.segments_used}, truth has {c.truth_segments} segments)"
            print(f"Section {c.section} (channel {c.channel}): {c.chainage_start_m:.2f}–{c.chainage_end_m:.2f} m{sp}, "
                  f"{c.segments_used} segments{state}\n")
            print("| band (m) | derived (dB) | actual (dB) | error (dB) |")
            print("|---|---|---|---|")
            for b, d, a, e in zip(c.bands_m, c.derived_db, c.actual_db, c.error_db):
                print(f"| {b:g} | {_fmt(d).strip()} | {_fmt(a).strip()} | {_fmt(e).strip()} |")
            if c.worst_abs_error_db is not None:
                print(f"\nworst \\|error\\| {c.worst_abs_error_db:.2f} dB at {c.worst_band_m:g} m\n")
        if worst:
            print(f"worst \\|error\\| over {len(ok)} comparable section(s): {worst.worst_abs_error_db:.2f} dB "
                  f"(section {worst.section}, channel {worst.channel}, {worst.worst_band_m:g} m)")
    else:
        for c in comps:
            sp = ""
            if c.speed_min_mps is not None and c.speed_max_mps is not None:
                sp = f", {c.speed_min_mps:.2f}-{c.speed_max_mps:.2f} m/s"
            state = "" if c.comparable else f"  NOT COMPARABLE (derived used {c.segments_used}, truth has {c.truth_segments} segments)"
            print(f"section {c.section} channel {c.channel}: {c.chainage_start_m:.2f}-{c.chainage_end_m:.2f} m{sp}, "
                  f"{c.segments_used} segments{state}")
            print("  band_m   derived  actual   error")
            for b, d, a, e in zip(c.bands_m, c.derived_db, c.actual_db, c.error_db):
                print(f"  {b:<7g} {_fmt(d)}  {_fmt(a)}  {_fmt(e)}")
            if c.worst_abs_error_db is not None:
                print(f"  worst |error| {c.worst_abs_error_db:.2f} dB at {c.worst_band_m:g} m")
        if worst:
            print(f"worst |error| over {len(ok)} comparable section(s): {worst.worst_abs_error_db:.2f} dB "
                  f"(section {worst.section}, channel {worst.channel}, {worst.worst_band_m:g} m)")
    if not ok:
        print("roughlog compare: no comparable section with valid bands", file=sys.stderr)
        return 1
    return 0
