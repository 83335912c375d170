"""The pictures engineers look at: a section's spectrum, levels along the line, derived vs actual.

Every function takes records (summary or aggregate dicts, as read from the JSON
Lines files), draws them with matplotlib's object API on an Agg canvas (no pyplot,
no global backend switch, no display needed), writes the file (PNG by default; the
format follows the file name's extension: .png, .svg, .pdf) and returns a
`PlotResult` whose `series` are read back from the drawn artists themselves, so
a test compares what is on the picture with the records, not a parallel
computation.

matplotlib is an optional dependency (extra `plots`), imported only here and only
when a plot is made.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edge.errors import RoughlogError

__all__ = [
    "PlotError",
    "PlotResult",
    "import_matplotlib",
    "select_section_records",
    "plot_spectrum",
    "plot_track",
    "plot_compare",
    "compare_records_with_truth",
    "plot_calibration",
]

# Sizes: a figure readable on a laptop screen and in a report at 100 dpi.
_FIGSIZE_IN = (10.0, 6.0)
_DPI = 110


class PlotError(RoughlogError, ValueError):
    """Records that cannot be plotted as asked (the message says why)."""


@dataclass(frozen=True)
class PlotResult:
    """What a plot function drew.

    path : the file written.
    title : the figure's title text.
    series : label -> {"x": ndarray, "y": ndarray}, read from the plotted lines
        (a line's NaNs are its gaps).
    """

    path: Path
    title: str
    series: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)



ISO3095_DEFINED_MAX_M = 0.4  # the longest wavelength ISO 3095:2013 gives a limit for

def import_matplotlib():
    """Return (Figure, FigureCanvasAgg), or raise ImportError saying how to install matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError("roughlog plot needs matplotlib, which the vehicle does not install: "
                          "pip install 'roughlog[plots]' (or pip install matplotlib)") from exc
    return Figure, FigureCanvasAgg


def _new_figure(nrows: int = 1, height_ratios=None):
    Figure, FigureCanvasAgg = import_matplotlib()
    fig = Figure(figsize=_FIGSIZE_IN if nrows == 1 else (_FIGSIZE_IN[0], 8.5), dpi=_DPI,
                 layout="constrained")
    FigureCanvasAgg(fig)
    kw = {"height_ratios": height_ratios} if height_ratios else {}
    axes = fig.subplots(nrows, 1, squeeze=False, gridspec_kw=kw)[:, 0]
    return fig, axes


def _save(fig, out: str | Path, title: str, axes_list) -> PlotResult:
    out = Path(out)
    if out.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise PlotError(f"{out}: output must end in .png, .svg or .pdf")
    out.parent.mkdir(parents=True, exist_ok=True)
    series: dict[str, dict[str, np.ndarray]] = {}
    for ax in axes_list:
        for line in ax.get_lines():
            label = line.get_label()
            if label.startswith("_"):
                continue
            series[label] = {"x": np.asarray(line.get_xdata(), float),
                             "y": np.asarray(line.get_ydata(), float)}
    tmp = out.with_name(out.name + ".tmp")
    fig.savefig(tmp, format=out.suffix.lower().lstrip("."))
    tmp.replace(out)
    return PlotResult(path=out, title=title, series=series)


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _arr(values) -> np.ndarray:
    return np.array([_num(v) for v in (values or [])], dtype=float)


# ---------------------------------------------------------------------------------
# spectrum

def select_section_records(records: Sequence[dict], section: int | None = None,
                           chainage_m: float | None = None) -> list[dict]:
    """The summary records of one section: by index, or the section whose span holds
    `chainage_m` (of the overlapping ones, the one whose centre is nearest)."""
    if (section is None) == (chainage_m is None):
        raise PlotError("give exactly one of a section index or a chainage")
    recs = [r for r in records if isinstance(r, dict) and "levels_db" in r]
    if section is not None:
        chosen = [r for r in recs if r.get("section") == section]
        if not chosen:
            have = sorted({s for r in recs if (s := r.get("section")) is not None})
            span = f"{have[0]}..{have[-1]}" if have else "none"
            raise PlotError(f"no summary record for section {section} (sections present: {span})")
        return chosen
    holding = [r for r in recs if r.get("chainage_start_m") is not None and r.get("chainage_end_m") is not None
               and r["chainage_start_m"] <= chainage_m < r["chainage_end_m"]]
    if not holding:
        raise PlotError(f"no summary record covers chainage {chainage_m} m")

    def distance(r):
        return abs(0.5 * (r["chainage_start_m"] + r["chainage_end_m"]) - chainage_m)

    best = min(distance(r) for r in holding)
    nearest_section = next(r["section"] for r in holding if distance(r) == best)
    return [r for r in holding if r.get("section") == nearest_section]


def _record_label(r: dict, many: bool) -> str:
    parts = []
    if r.get("run_id"):
        parts.append(str(r["run_id"]))
    parts.append(f"ch {r.get('channel')}")
    if r.get("rail"):
        parts.append(f"{r['rail']} rail")
    if r.get("direction"):
        parts.append(r["direction"])
    return "levels " + ", ".join(parts) if many else "levels"


def _spectrum_title(r: dict) -> str:
    ref = r.get("chainage_ref") or "run"
    title = (f"Section {r.get('section')}: chainage {_num(r.get('chainage_start_m')):.0f}–"
             f"{_num(r.get('chainage_end_m')):.0f} m ({ref})")
    if r.get("direction"):
        title += f", {r['direction']}"
    v = [_num(r.get(k)) for k in ("speed_min_mps", "speed_mean_mps", "speed_max_mps")]
    if all(math.isfinite(x) for x in v):
        title += f"\nspeed {v[0]:.1f}–{v[2]:.1f} m/s (mean {v[1]:.1f})"
    else:
        title += "\nspeed unknown"
    discarded = r.get("segments_discarded") or {}
    n_disc = sum(int(n) for n in discarded.values())
    title += f", {r.get('segments_used', 0)} segments used, {n_disc} discarded"
    reasons = [f"{k} {v}" for k, v in sorted(discarded.items()) if v]
    if reasons:
        title += " (" + ", ".join(reasons) + ")"
    if r.get("time_start_utc"):
        title += f"\n{r['time_start_utc']}"
    return title


def plot_spectrum(records: Sequence[dict], out: str | Path, section: int | None = None,
                  chainage_m: float | None = None, psd: bool = False) -> PlotResult:
    """One section's one-third-octave band levels against the ISO 3095 limit.

    Parameters
    ----------
    records : summary records (one run's, or several: every record of the chosen
        section is drawn, one line per channel/run).
    out : file to write (.png/.svg/.pdf).
    section, chainage_m : which section (exactly one).
    psd : also draw the narrow-band roughness PSD (the records' optional `psd`).

    Series: "levels[...]" (x: band centre wavelength m, y: level dB re 1 µm, NaN
    where the band is not valid), "ISO 3095 limit" (the records' limit_db),
    "not valid" (x: invalid bands, y: the axis floor), and with psd "PSD[...]"
    (x: wavelength m = 1/κ, y: roughness PSD m²/(cycle/m)).
    """
    chosen = select_section_records(records, section, chainage_m)
    many = len(chosen) > 1
    if psd and not all(isinstance(r.get("psd"), dict) for r in chosen):
        raise PlotError(f"section {chosen[0].get('section')}: the records carry no narrow-band psd; the "
                        "derivation writes it with include_psd = true ([derivation] include_psd = true in "
                        "the daemon's TOML, or roughlog replay --set include_psd=true)")
    fig, axes = _new_figure(2 if psd else 1, height_ratios=[3, 2] if psd else None)
    ax = axes[0]
    all_levels, invalid_bands = [], set()
    for r in chosen:
        bands = _arr(r.get("bands_m"))
        levels = _arr(r.get("levels_db"))
        if bands.size == 0 or levels.size != bands.size:
            raise PlotError(f"section {r.get('section')}: bands_m and levels_db missing or of different lengths")
        ax.plot(bands, levels, marker="o", label=_record_label(r, many))
        all_levels.append(levels)
        invalid_bands.update(bands[~np.isfinite(levels)].tolist())
    ref = chosen[0]
    limit = _arr(ref.get("limit_db"))
    bands = _arr(ref.get("bands_m"))
    if limit.size == bands.size and np.isfinite(limit).any():
        # ISO 3095:2013 defines the limit from 40 cm down (method.md section 7); above 40 cm the
        # record's extension is a choice, drawn apart and labelled as such
        defined = bands <= ISO3095_DEFINED_MAX_M * (1 + 1e-9)
        ax.plot(bands, np.where(defined, limit, np.nan), color="black", linestyle="--", linewidth=1.5,
                marker="_", markersize=12, label="ISO 3095 limit")
        if np.any(~defined & np.isfinite(limit)):
            ext = np.flatnonzero(~defined)
            ext = np.r_[ext, ext[-1] + 1] if ext[-1] + 1 < bands.size else ext  # joined to the 40 cm point
            ax.plot(bands[ext], limit[ext], color="0.55", linestyle=":", linewidth=1.2,
                    label="extension above 40 cm (not ISO 3095)")
    finite = np.concatenate([lv[np.isfinite(lv)] for lv in all_levels] + [limit[np.isfinite(limit)]])
    lo = (np.floor(finite.min() / 5) * 5 - 5) if finite.size else -20.0
    hi = (np.ceil(finite.max() / 5) * 5 + 5) if finite.size else 30.0
    ax.set_ylim(lo, hi)
    if invalid_bands:
        inv = np.array(sorted(invalid_bands, reverse=True))
        for lam in inv:
            # shade the band's extent (edges 10^(±1/20) of its centre wavenumber)
            ax.axvspan(lam * 10 ** (-1 / 20), lam * 10 ** (1 / 20), color="0.88", zorder=0)
        ax.plot(inv, np.full(inv.shape, lo + 1.0), linestyle="none", marker="x", color="0.45",
                markersize=8, label="not valid")
    ax.set_xscale("log")
    ax.invert_xaxis()  # long wavelengths left, as in EN 15610 / ISO 3095 plots
    ax.set_xlabel("wavelength (m)")
    ax.set_ylabel("roughness level (dB re 1 µm)")
    ticks = [b for b in bands if np.isfinite(b)]
    ax.set_xticks(ticks)
    ax.set_xticklabels([f"{b:g}" for b in ticks], rotation=45)
    ax.minorticks_off()
    ax.grid(True, which="major", alpha=0.4)
    ax.legend(loc="best", fontsize=9)
    title = _spectrum_title(ref)
    ax.set_title(title, fontsize=11)
    if psd:
        pax = axes[1]
        for r in chosen:
            kappa = _arr(r["psd"].get("kappa_cpm"))
            s = _arr(r["psd"].get("roughness_m2_per_cpm"))
            ok = (kappa > 0) & np.isfinite(s) & (s > 0)
            pax.plot(1.0 / kappa[ok], s[ok], label=_record_label(r, many).replace("levels", "PSD", 1))
        pax.set_xscale("log")
        pax.set_yscale("log")
        pax.invert_xaxis()
        from matplotlib.ticker import FuncFormatter

        pax.xaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
        pax.set_xlabel("wavelength (m)")
        pax.set_ylabel("roughness PSD (m² per cycle/m)")
        pax.grid(True, which="both", alpha=0.3)
        pax.legend(loc="best", fontsize=9)
    return _save(fig, out, title, axes)


# ---------------------------------------------------------------------------------
# track

def _parse_date(text: str | None, what: str) -> dt.date | None:
    if text is None:
        return None
    try:
        return dt.date.fromisoformat(text)
    except ValueError:
        raise PlotError(f"{what} must be a date YYYY-MM-DD, got {text!r}") from None


def _band_index(bands: np.ndarray, band_m: float) -> int | None:
    if bands.size == 0:
        return None
    i = int(np.argmin(np.abs(np.log(bands / band_m))))
    return i if abs(math.log(bands[i] / band_m)) < 0.02 else None


def plot_track(records: Sequence[dict], out: str | Path, band_m: float | None = None,
               rms: bool = False, from_date: str | None = None, to_date: str | None = None) -> PlotResult:
    """Level along the chainage, one line per period (day or week), from aggregate records.

    Parameters
    ----------
    records : aggregate records (`roughlog aggregate` output).
    out : file to write.
    band_m : draw this band's mean-square-averaged level (nominal wavelength, m) ...
    rms : ... or the RMS acceleration per RMS section (exactly one of the two).
    from_date, to_date : keep periods whose period_start is within [from, to]
        (YYYY-MM-DD, inclusive).

    Series: one per period (and rail/direction when the aggregate has several),
    labelled with the period; x = section centre chainage (m), y = level (dB re
    1 µm, NaN where no pass was valid) or RMS acceleration (m/s²).
    """
    if (band_m is None) == (not rms):
        raise PlotError("give exactly one of a band (--band) or --rms")
    start, end = _parse_date(from_date, "--from"), _parse_date(to_date, "--to")
    kind = "rms" if rms else "section"
    recs = [r for r in records if r.get("kind") == kind]
    if start or end:
        recs = [r for r in recs if (start is None or dt.date.fromisoformat(r["period_start"]) >= start)
                and (end is None or dt.date.fromisoformat(r["period_start"]) <= end)]
    if not recs:
        raise PlotError(f"no {kind} records" + (" in the date range" if (start or end) else "")
                        + " in the aggregate")
    variants = sorted({(r.get("rail"), r.get("direction")) for r in recs}, key=str)
    groups: dict[tuple, list[dict]] = {}
    for r in recs:
        groups.setdefault((r["period_start"], r["period"], r.get("rail"), r.get("direction")), []).append(r)
    fig, axes = _new_figure()
    ax = axes[0]
    limit_db = None
    # distinct markers and dashes too: days with the same levels must not hide each other
    styles = [("o", "-"), ("s", "--"), ("^", "-."), ("D", ":"), ("v", "-"), ("P", "--")]
    for n_line, ((period_start, period, rail, direction), rs) in enumerate(
            sorted(groups.items(), key=lambda kv: str(kv[0]))):
        marker, dashes = styles[n_line % len(styles)]
        rs = sorted(rs, key=lambda r: (r["chainage_start_m"], r["chainage_end_m"]))
        x = np.array([0.5 * (r["chainage_start_m"] + r["chainage_end_m"]) for r in rs])
        if rms:
            y = np.array([_num(r.get("rms_accel_mps2")) for r in rs])
        else:
            assert band_m is not None  # exactly one of band_m and rms (checked above)
            y = np.full(x.shape, np.nan)
            for i, r in enumerate(rs):
                bands = _arr(r.get("bands_m"))
                k = _band_index(bands, band_m)
                if k is None:
                    continue
                y[i] = _num(r["levels_db"][k])
                if limit_db is None and r.get("limit_db") and r["limit_db"][k] is not None:
                    limit_db = float(r["limit_db"][k])
        label = period
        if len(variants) > 1:
            label += "".join(f", {v}" for v in (f"{rail} rail" if rail else None, direction) if v)
        ax.plot(x, y, marker=marker, markersize=4 if x.size > 60 else 5, linestyle=dashes,
                markerfacecolor="none" if n_line % 2 else None,
                drawstyle="steps-mid" if rms else "default", label=label)
    if not rms:
        bands_present = sorted({b for r in recs for b in (r.get("bands_m") or [])}, reverse=True)
        if all(np.isnan(line.get_ydata()).all() for line in ax.get_lines()):
            raise PlotError(f"band {band_m} m is not in the aggregate (bands: "
                            f"{', '.join(f'{b:g}' for b in bands_present)})")
        if limit_db is not None:
            ax.axhline(limit_db, color="black", linestyle="--", linewidth=1.2,
                       label=f"ISO 3095 limit ({limit_db:g} dB)")
    ax.set_xlabel(f"chainage (m, {recs[0].get('chainage_ref', 'route')})")
    by = recs[0].get("by", "day")
    if rms:
        length = recs[0].get("rms_section_m")
        ax.set_ylabel("RMS axle-box acceleration (m/s²)")
        title = f"RMS acceleration per {length:g} m section, mean over the passes of each {by}"
    else:
        ax.set_ylabel("roughness level (dB re 1 µm)")
        title = f"{band_m:g} m band: roughness level along the line, mean-square average over the passes of each {by}"
    ax.set_title(title, fontsize=11)
    ax.grid(True, alpha=0.4)
    ax.legend(loc="best", fontsize=9, title=by)
    return _save(fig, out, title, axes)


# ---------------------------------------------------------------------------------
# compare

def plot_compare(records: Sequence[dict], actual_levels_db: Sequence[Sequence[float | None]],
                 out: str | Path, truth_label: str = "actual") -> PlotResult:
    """Derived band levels against the actual ones (from the true roughness profile).

    Parameters
    ----------
    records : the summary records of one run (one channel), in section order.
    actual_levels_db : per record, the actual band levels (dB re 1 µm) of the true
        profile over the same section and bands (from the run's compare logic).
    out : file to write.

    Top: the mean-square average over the sections of derived and actual levels per
    band (series "derived (mean over N sections)" and "actual (...)"), with the
    ISO 3095 limit. Bottom: derived − actual per band, one faint line per section
    ("difference section K") and the ±1 dB lines; x = wavelength (m).
    """
    recs = [r for r in records if "levels_db" in r]
    if not recs:
        raise PlotError("no summary records to compare")
    if len(actual_levels_db) != len(recs):
        raise PlotError(f"{len(recs)} summary records but {len(actual_levels_db)} rows of actual levels")
    bands = _arr(recs[0]["bands_m"])
    derived = np.array([_arr(r["levels_db"]) for r in recs])
    actual = np.array([_arr(a) for a in actual_levels_db])
    if derived.shape != actual.shape or derived.shape[1] != bands.size:
        raise PlotError(f"derived levels {derived.shape} and actual levels {actual.shape} do not match "
                        f"{bands.size} bands")
    both = np.isfinite(derived) & np.isfinite(actual)

    def ms_mean(levels):
        with np.errstate(invalid="ignore", divide="ignore"):
            lin = np.where(both, 10 ** (levels / 10), np.nan)
            n = both.sum(axis=0)
            m = np.where(n > 0, np.nansum(np.nan_to_num(lin, nan=0.0), axis=0) / np.maximum(n, 1), np.nan)
            return 10 * np.log10(m)

    fig, axes = _new_figure(2, height_ratios=[3, 2])
    ax, dax = axes
    n = len(recs)
    ax.plot(bands, ms_mean(derived), marker="o", label=f"derived (mean over {n} sections)")
    ax.plot(bands, ms_mean(actual), marker="s", linestyle="-.", label=f"{truth_label} (mean over {n} sections)")
    limit = _arr(recs[0].get("limit_db"))
    if limit.size == bands.size and np.isfinite(limit).any():
        ax.plot(bands, limit, color="black", linestyle="--", linewidth=1.2, label="ISO 3095 limit")
    diff = np.where(both, derived - actual, np.nan)
    for r, d in zip(recs, diff):
        dax.plot(bands, d, color="tab:blue", alpha=0.35, linewidth=1, label=f"difference section {r.get('section')}")
    dax.axhline(1.0, color="black", linestyle=":", linewidth=1)
    dax.axhline(-1.0, color="black", linestyle=":", linewidth=1)
    dax.axhline(0.0, color="0.5", linewidth=0.8)
    for a in (ax, dax):
        a.set_xscale("log")
        a.invert_xaxis()
        a.set_xticks(bands)
        a.set_xticklabels([f"{b:g}" for b in bands], rotation=45)
        a.minorticks_off()
        a.grid(True, alpha=0.4)
        a.set_xlabel("wavelength (m)")
    ax.set_ylabel("roughness level (dB re 1 µm)")
    dax.set_ylabel("derived − actual (dB)")
    finite = diff[np.isfinite(diff)]
    span = max(2.0, float(np.ceil(np.abs(finite).max() + 0.5))) if finite.size else 2.0
    dax.set_ylim(-span, span)
    ax.legend(loc="best", fontsize=9)
    r0, r1 = recs[0], recs[-1]
    speeds = [_num(r.get("speed_mean_mps")) for r in recs]
    title = (f"Derived vs {truth_label}: {n} sections, chainage {_num(r0.get('chainage_start_m')):.0f}–"
             f"{_num(r1.get('chainage_end_m')):.0f} m, mean speed {np.nanmean(speeds):.1f} m/s"
             if np.isfinite(speeds).any() else
             f"Derived vs {truth_label}: {n} sections")
    if finite.size:
        title += f"\n|derived − actual| ≤ 1 dB in {np.mean(np.abs(finite) <= 1.0) * 100:.0f} % of valid bands"
    ax.set_title(title, fontsize=11)
    return _save(fig, out, title, axes)


def compare_records_with_truth(records: Sequence[dict], truth, channel: int | None = None,
                               offset_m: float = 0.0, segment_length_m: float = 4.0,
                               overlap: float = 0.5) -> tuple[list[dict], list[list[float | None]]]:
    """The comparable records of one channel and the actual levels over their sections.

    The actual levels come from `roughlog compare`'s own computation
    (`edge.depot.compare.compare_records`: the truth profile through the same
    segments, window and bands); "comparable" is its definition too (the truth
    has as many whole segments in the section as the derivation used).

    Parameters
    ----------
    records : summary records.
    truth : path of a truth CSV (distance_m, roughness_m), or a (distance_m, roughness_m) pair.
    channel : the channel to compare (default: the lowest present).
    offset_m : truth distance = chainage + offset_m.
    """
    from edge.depot.compare import compare_records

    if isinstance(truth, (str, Path)):
        from sim.run import read_truth_csv

        dist, rough = read_truth_csv(truth)
    else:
        dist, rough = (np.asarray(a, float) for a in truth)
    recs = [r for r in records if "levels_db" in r and "section" in r]
    if not recs:
        raise PlotError("no summary records to compare")
    chans = sorted({int(r.get("channel", 0)) for r in recs})
    ch = chans[0] if channel is None else int(channel)
    if ch not in chans:
        raise PlotError(f"no records of channel {ch} (channels present: {', '.join(map(str, chans))})")
    recs = sorted((r for r in recs if int(r.get("channel", 0)) == ch and int(r.get("segments_used", 0)) > 0),
                  key=lambda r: (r["chainage_start_m"], r["section"]))
    comps = compare_records(recs, dist, rough, segment_length_m, overlap, offset_m)
    keep = [(r, c) for r, c in zip(recs, comps) if c.comparable]
    if not keep:
        raise PlotError("no section is comparable with the truth (the truth does not cover the sections "
                        "with the segments the derivation used; check --offset-m)")
    return [r for r, _ in keep], [c.actual_db for _, c in keep]


# ---------------------------------------------------------------------------------
# calibration

def plot_calibration(records: Sequence[dict], out: str | Path, chainage_ref: str | None = None) -> PlotResult:
    """The fitted track along the route: P2 frequency (top) and k' (bottom) against chainage.

    Parameters
    ----------
    records : a calibration file's records (`roughlog calibrate`, docs/calibration.md);
        the "stretch" records are drawn, "wheel" records ignored.
    out : file to write.
    chainage_ref : draw only the stretches of this chainage reference (default: the
        first one found).

    Each stretch is a horizontal step over its span at its fitted value, with its
    +-1 standard uncertainty shaded (p2_sigma_hz; k' from sigma_rel, relative); the
    per-section fits of the change-point search (section_p2_hz, section_k_n_per_m2) are
    markers at the sections' centres. A transition (method "transition", not fitted) is
    shaded grey over its span and has no value (NaN in the series).
    Series: "P2, stretch" and "k', stretch" (x: start and end of each stretch, NaN
    between stretches; y: P2 in Hz, k' in MN/m^2), "P2, sections" and "k', sections".
    """
    st = [r for r in records if r.get("kind") == "stretch"]
    if chainage_ref is None and st:
        chainage_ref = st[0].get("chainage_ref")
    st = sorted((r for r in st if r.get("chainage_ref") == chainage_ref), key=lambda r: r["chainage_start_m"])
    if not st:
        raise PlotError("no stretch records in the calibration file" +
                        (f" for chainage reference {chainage_ref!r}" if chainage_ref else ""))
    fig, axes = _new_figure(2, height_ratios=[1, 1])
    xs, p2, kk = [], [], []
    sec_x, sec_p2, sec_k = [], [], []
    for r in st:
        a, b = float(r["chainage_start_m"]), float(r["chainage_end_m"])
        transition = r.get("method") == "transition"
        k = float(r["track"]["foundation_stiffness_n_per_m2"]) / 1e6
        xs += [a, b, math.nan]
        p2 += [math.nan if transition else float(r["p2_hz"])] * 2 + [math.nan]
        kk += [math.nan if transition else k] * 2 + [math.nan]
        for ax in axes:
            if transition:
                ax.axvspan(a, b, color="0.85", zorder=0)
        if not transition:
            sp = _num(r.get("p2_sigma_hz"))
            if math.isfinite(sp):
                axes[0].fill_between([a, b], [r["p2_hz"] - sp] * 2, [r["p2_hz"] + sp] * 2, color="C0", alpha=0.2,
                                     linewidth=0)
            sk = _num((r.get("sigma_rel") or {}).get("foundation_stiffness_n_per_m2"))
            if math.isfinite(sk):
                axes[1].fill_between([a, b], [k * math.exp(-sk)] * 2, [k * math.exp(sk)] * 2, color="C1",
                                     alpha=0.2, linewidth=0)
        width = (b - a) / max(len(r.get("sections") or [1]), 1)
        for n, sec in enumerate(r.get("sections") or []):
            key = str(sec)
            if key in (r.get("section_p2_hz") or {}):
                sec_x.append(a + (n + 0.5) * width)
                sec_p2.append(float(r["section_p2_hz"][key]))
                sec_k.append(float(r["section_k_n_per_m2"][key]) / 1e6)
    axes[0].plot(xs, p2, color="C0", linewidth=2.5, label="P2, stretch")
    axes[0].plot(sec_x, sec_p2, "o", color="C0", markersize=3, markerfacecolor="none", label="P2, sections")
    axes[1].plot(xs, kk, color="C1", linewidth=2.5, label="k', stretch")
    axes[1].plot(sec_x, sec_k, "o", color="C1", markersize=3, markerfacecolor="none", label="k', sections")
    axes[1].set_yscale("log")
    axes[0].set_ylabel("P2 frequency (Hz)")
    axes[1].set_ylabel("k' (MN/m²)")
    axes[1].set_xlabel(f"chainage (m, {chainage_ref or 'route'})")
    for ax in axes:
        ax.grid(True, alpha=0.4)
        ax.legend(loc="best", fontsize=9)
        ax.set_xlim(st[0]["chainage_start_m"], st[-1]["chainage_end_m"])
    n_tr = sum(r.get("method") == "transition" for r in st)
    title = (f"fitted track along the route: {len(st) - n_tr} stretches"
             + (f", {n_tr} transition{'s' if n_tr != 1 else ''} (grey, not fitted)" if n_tr else "")
             + "; shading +-1 sigma")
    axes[0].set_title(title, fontsize=11)
    return _save(fig, out, title, axes)
