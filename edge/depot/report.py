"""The network map: one self-contained HTML file of the dataset's sections on a day.

`report_data` asks a query engine (edge/depot/query.py) for the per-day section
aggregates (docs/aggregate.md) from `since` to `day` and keeps, per section and rail,
the band levels on `day` and their history; `render_html` (pure) writes the page:
the route drawn from the sections' mean coordinates (lat_deg, lon_deg), each section
coloured by

- the exceedance of the ISO 3095 limit in the chosen band on `day`,
  E = L̄ − L_limit (dB), in the classes of `EXCEEDANCE_CLASSES`, or
- the trend since the chosen day, ΔL = L̄(day) − L̄(since) (dB), in `TREND_CLASSES`;

a click on a section shows its spectrum on `day` against the limit and its history
in the chosen band. Band, colouring, day of comparison and rail are chosen in the
page. Everything (data, script, styles) is inside the file: it opens with no network.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from edge.depot.aggregate import AggregateConfig
from edge.depot.query import DayRange, QueryEngine
from edge.errors import RoughlogError

__all__ = ["EXCEEDANCE_CLASSES", "ReportError", "TREND_CLASSES", "colour_class", "render_html", "report_data",
           "write_report"]


class ReportError(RoughlogError, ValueError):
    """Nothing to report (no section on the day), or bad report options."""


# (upper edge dB, colour, label): a value v falls in the first class with v < edge.
EXCEEDANCE_CLASSES: tuple[tuple[float, str, str], ...] = (
    (-6.0, "#1a9850", "more than 6 dB below the limit"),
    (-3.0, "#91cf60", "3 to 6 dB below"),
    (0.0, "#fee08b", "0 to 3 dB below"),
    (3.0, "#fc8d59", "0 to 3 dB above"),
    (math.inf, "#d73027", "more than 3 dB above the limit"),
)
TREND_CLASSES: tuple[tuple[float, str, str], ...] = (
    (-3.0, "#2166ac", "more than 3 dB lower (ground, replaced)"),
    (-1.0, "#92c5de", "1 to 3 dB lower"),
    (1.0, "#bdbdbd", "within 1 dB"),
    (3.0, "#f4a582", "1 to 3 dB higher"),
    (math.inf, "#b2182b", "more than 3 dB higher"),
)
NO_DATA_COLOUR = "#6b6b6b"


def colour_class(value_db: float | None, classes: Sequence[tuple[float, str, str]]) -> str:
    """The colour of `value_db` in `classes` (NO_DATA_COLOUR for None or NaN)."""
    if value_db is None or not math.isfinite(value_db):
        return NO_DATA_COLOUR
    for edge, colour, _ in classes:
        if value_db < edge:
            return colour
    return classes[-1][1]


def _day(v: str, what: str) -> _dt.date:
    try:
        d = _dt.date.fromisoformat(v)
    except (TypeError, ValueError):
        raise ReportError(f"{what} {v!r} is not a YYYY-MM-DD day") from None
    return d


def report_data(engine: QueryEngine, dataset: str | Path, day: str, band_m: float = 0.1,
                since: str | None = None, history_days: int = 28) -> dict:
    """What the page shows, as a JSON-able dict.

    day : the UTC day shown. since : the day the trend is taken from (default: the
    first day with data among the `history_days` before `day`); the history runs
    from min(since, day - history_days) to `day`. band_m : the band chosen first
    (nominal wavelength, m; the page offers every band).
    """
    d = _day(day, "--day")
    first = d - _dt.timedelta(days=history_days)
    if since is not None:
        first = min(first, _day(since, "--since"))
        if _day(since, "--since") > d:
            raise ReportError(f"--since {since} is after --day {day}")
    records = engine.sections(dataset, AggregateConfig(by="day"), DayRange(first.isoformat(), day))
    today = [r for r in records if r["period"] == day]
    if not today:
        raise ReportError(f"no section aggregate on {day} in {dataset} (nothing measured that day?)")
    bands = today[0]["bands_m"]
    if not any(abs(b - band_m) < 1e-9 for b in bands):
        raise ReportError(f"band {band_m} m is not one of the dataset's bands ({', '.join(f'{b:g}' for b in bands)})")
    days = sorted({r["period"] for r in records})
    if since is None:
        since = days[0]
    key = ("mode", "chainage_ref", "rail", "section")
    sections: dict[tuple, dict[str, Any]] = {}
    for r in sorted(today, key=lambda r: (str(r["rail"]), r["section"])):
        sections[tuple(r[k] for k in key)] = {
            "rail": r["rail"], "mode": r["mode"], "chainage_ref": r["chainage_ref"], "section": r["section"],
            "chainage_start_m": r["chainage_start_m"], "chainage_end_m": r["chainage_end_m"],
            "lat": r["lat_deg"], "lon": r["lon_deg"], "n_passes": r["n_passes"], "vehicles": r["vehicles"],
            "levels_db": r["levels_db"], "n_valid": r["n_valid"], "std_db": r["std_db"],
            "limit_db": r["limit_db"], "history": {}}
    for r in records:
        s = sections.get(tuple(r[k] for k in key))
        if s is not None and r["bands_m"] == bands:
            s["history"][r["period"]] = r["levels_db"]
    rails = sorted({str(s["rail"]) for s in sections.values()})
    return {"day": day, "since": since, "band_m": float(band_m), "bands_m": bands,
            "limit_db": today[0]["limit_db"], "days": days, "rails": rails,
            "vehicles": sorted({v for r in today for v in (r["vehicles"] or [])}),
            "n_passes": sum(r["n_passes"] for r in today),
            "sections": list(sections.values()),
            "exceedance_classes": [[e if math.isfinite(e) else None, c, lab] for e, c, lab in EXCEEDANCE_CLASSES],
            "trend_classes": [[e if math.isfinite(e) else None, c, lab] for e, c, lab in TREND_CLASSES],
            "no_data_colour": NO_DATA_COLOUR}


_STYLE = """
body { font: 14px system-ui, sans-serif; margin: 0; display: flex; height: 100vh; }
#left { flex: 3; display: flex; flex-direction: column; min-width: 0; }
#controls { padding: 6px 10px; background: #f3f3f3; border-bottom: 1px solid #ccc; }
#controls label { margin-right: 12px; }
#map { flex: 1; }
#panel { flex: 2; padding: 10px; overflow: auto; border-left: 1px solid #ccc; min-width: 360px; }
.sec { fill: none; stroke-width: 7; stroke-linecap: butt; cursor: pointer; }
.sec.selected { stroke-width: 12; }
#legend span { display: inline-block; width: 14px; height: 10px; margin: 0 4px 0 10px; }
table { border-collapse: collapse; font-size: 12px; }
td, th { padding: 1px 6px; text-align: right; border-bottom: 1px solid #eee; }
svg text { font-size: 10px; }
"""

_SCRIPT = r"""
const D = JSON.parse(document.getElementById('data').textContent);
const $ = id => document.getElementById(id);
const fmt = v => (v === null || v === undefined || !isFinite(v)) ? '\u2013' : v.toFixed(2);
let selected = null;

function classColour(v, classes) {
  if (v === null || v === undefined || !isFinite(v)) return D.no_data_colour;
  for (const [edge, colour] of classes) { if (edge === null || v < edge) return colour; }
  return classes[classes.length - 1][1];
}
function bandIndex() { return D.bands_m.findIndex(b => Math.abs(b - parseFloat($('band').value)) < 1e-9); }
function value(s) {
  const i = bandIndex();
  const now = s.levels_db[i], lim = s.limit_db[i];
  if ($('colour').value === 'exceedance') return (now === null || lim === null) ? null : now - lim;
  const then = s.history[$('since').value];
  return (now === null || !then || then[i] === null) ? null : now - then[i];
}
function setup() {
  for (const b of D.bands_m) $('band').add(new Option(b + ' m', b, false, Math.abs(b - D.band_m) < 1e-9));
  for (const d of D.days) if (d < D.day) $('since').add(new Option(d, d, false, d === D.since));
  if (!$('since').options.length) $('since').add(new Option(D.day, D.day));
  for (const r of D.rails) $('rail').add(new Option(r, r));
  $('title').textContent = `${D.day}: ${D.sections.length} sections, ${D.vehicles.length} vehicles, ${D.n_passes} passes over sections`;
  for (const id of ['band', 'colour', 'since', 'rail']) $(id).addEventListener('change', draw);
  draw();
}
function draw() {
  const rail = $('rail').value;
  const secs = D.sections.filter(s => String(s.rail) === rail && s.lat !== null && s.lon !== null);
  const svg = $('map');
  svg.innerHTML = '';
  if (!secs.length) return;
  const lat0 = secs.reduce((a, s) => a + s.lat, 0) / secs.length;
  const kx = Math.cos(lat0 * Math.PI / 180);
  const pts = secs.map(s => [s.lon * kx, -s.lat]);
  const xs = pts.map(p => p[0]), ys = pts.map(p => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  const span = Math.max(x1 - x0, y1 - y0) || 1e-4, pad = span * 0.05;
  svg.setAttribute('viewBox', `${x0 - pad} ${y0 - pad} ${x1 - x0 + 2 * pad} ${y1 - y0 + 2 * pad}`);
  const w = span / 150;
  const byIdx = new Map(secs.map((s, i) => [s.chainage_ref + '/' + s.mode + '/' + s.section, i]));
  const classes = $('colour').value === 'exceedance' ? D.exceedance_classes : D.trend_classes;
  secs.forEach((s, i) => {
    const p = pts[i];
    const prev = byIdx.get(s.chainage_ref + '/' + s.mode + '/' + (s.section - 1));
    const next = byIdx.get(s.chainage_ref + '/' + s.mode + '/' + (s.section + 1));
    const a = prev === undefined ? p : [(pts[prev][0] + p[0]) / 2, (pts[prev][1] + p[1]) / 2];
    const b = next === undefined ? p : [(pts[next][0] + p[0]) / 2, (pts[next][1] + p[1]) / 2];
    const path = document.createElementNS('http://www.w3.org/2000/svg', 'path');
    path.setAttribute('d', `M${a[0]},${a[1]} L${p[0]},${p[1]} L${b[0]},${b[1]}`);
    path.setAttribute('class', 'sec' + (selected === s ? ' selected' : ''));
    path.setAttribute('stroke', classColour(value(s), classes));
    path.style.strokeWidth = (selected === s ? 2 : 1.2) * w;
    path.dataset.section = s.section;
    path.dataset.rail = s.rail;
    path.dataset.value = value(s) === null ? '' : value(s).toFixed(6);
    path.addEventListener('click', () => { selected = s; draw(); show(s); });
    const tip = document.createElementNS('http://www.w3.org/2000/svg', 'title');
    tip.textContent = `section ${s.section} (${s.chainage_start_m}\u2013${s.chainage_end_m} m)`;
    path.appendChild(tip);
    svg.appendChild(path);
  });
  $('legend').innerHTML = ($('colour').value === 'exceedance'
      ? `exceedance of the ISO 3095 limit at ${$('band').value} m on ${D.day}: `
      : `change at ${$('band').value} m from ${$('since').value} to ${D.day}: `)
    + classes.map(([e, c, l]) => `<span style="background:${c}"></span>${l}`).join('')
    + `<span style="background:${D.no_data_colour}"></span>no valid level`;
  if (selected) show(selected);
}
function chart(xs, series, opts) {
  // series: [{ys, colour, dash, cls}]; log x axis when opts.logx
  const W = 420, H = 220, L = 40, R = 10, T = 10, B = 30;
  const tx = opts.logx ? (v => Math.log10(v)) : (v => v);
  const fx = xs.map(tx);
  const all = series.flatMap(s => s.ys).filter(v => v !== null && isFinite(v));
  if (!all.length) return '<p>no valid level</p>';
  let y0 = Math.min(...all), y1 = Math.max(...all);
  if (y1 - y0 < 1) { y0 -= 0.5; y1 += 0.5; }
  const xa = Math.min(...fx), xb = Math.max(...fx) === xa ? xa + 1 : Math.max(...fx);
  const X = v => L + (W - L - R) * (v - xa) / (xb - xa), Y = v => T + (H - T - B) * (y1 - v) / (y1 - y0);
  let s = `<svg width="${W}" height="${H}" class="${opts.cls}">`;
  s += `<rect x="${L}" y="${T}" width="${W - L - R}" height="${H - T - B}" fill="none" stroke="#999"/>`;
  const dec = y1 - y0 < 8 ? 1 : 0;
  for (let k = 0; k <= 4; k++) { const v = y0 + (y1 - y0) * k / 4;
    s += `<text x="${L - 4}" y="${Y(v) + 3}" text-anchor="end">${v.toFixed(dec)}</text>`; }
  xs.forEach((x, i) => { if (opts.ticks(i)) s += `<text x="${X(fx[i])}" y="${H - B + 12}" text-anchor="middle">${opts.label(x)}</text>`; });
  s += `<text x="${L}" y="${H - 4}">${opts.xlabel}</text>`;
  for (const ser of series) {
    let d = '', pen = 'M';
    ser.ys.forEach((v, i) => { if (v === null || !isFinite(v)) { pen = 'M'; return; }
      d += `${pen}${X(fx[i]).toFixed(1)},${Y(v).toFixed(1)} `; pen = 'L'; });
    s += `<path d="${d}" fill="none" stroke="${ser.colour}" stroke-width="1.5" ${ser.dash ? 'stroke-dasharray="4 3"' : ''}/>`;
    if (ser.cls) ser.ys.forEach((v, i) => { if (v !== null && isFinite(v))
      s += `<circle class="${ser.cls}" cx="${X(fx[i]).toFixed(1)}" cy="${Y(v).toFixed(1)}" r="2.5" fill="${ser.colour}" data-x="${xs[i]}" data-y="${v}"/>`; });
  }
  return s + '</svg>';
}
function show(s) {
  const i = bandIndex();
  const hist = D.days.filter(d => s.history[d]);
  let h = `<h3 id="sec-title">section ${s.section}, ${s.chainage_start_m}\u2013${s.chainage_end_m} m, rail ${s.rail}</h3>`;
  h += `<p>${s.n_passes} passes on ${D.day} (${(s.vehicles || []).join(', ')}); ${s.mode}, chainage ${s.chainage_ref}</p>`;
  h += `<h4>spectrum on ${D.day} against the ISO 3095 limit (dB re 1 \u00b5m)</h4>`;
  h += chart(D.bands_m, [{ys: s.levels_db, colour: '#d73027', cls: 'level'}, {ys: s.limit_db, colour: '#333', dash: true}],
             {logx: true, cls: 'spectrum', xlabel: 'wavelength (m)', label: x => x, ticks: k => k % 3 === 0});
  h += `<h4>history at ${D.bands_m[i]} m (dB re 1 \u00b5m; limit ${fmt(s.limit_db[i])})</h4>`;
  const hx = hist.map((d, k) => k);
  h += chart(hx, [{ys: hist.map(d => s.history[d][i]), colour: '#2166ac', cls: 'hist'}],
             {logx: false, cls: 'history', xlabel: 'day', label: k => hist[k].slice(5), ticks: k => true});
  h += '<table id="spectrum-table"><tr><th>band (m)</th><th>level (dB)</th><th>limit (dB)</th><th>exceedance (dB)</th><th>passes</th><th>std (dB)</th></tr>';
  D.bands_m.forEach((b, k) => { const lv = s.levels_db[k], li = s.limit_db[k];
    h += `<tr data-band="${b}"><td>${b}</td><td class="level">${fmt(lv)}</td><td>${fmt(li)}</td>`
       + `<td class="exceedance">${lv === null || li === null ? '\u2013' : fmt(lv - li)}</td><td>${s.n_valid[k]}</td><td>${fmt(s.std_db[k])}</td></tr>`; });
  h += '</table><table id="history-table"><tr><th>day</th><th>level (dB)</th></tr>';
  for (const d of hist) h += `<tr data-day="${d}"><td>${d}</td><td class="level">${fmt(s.history[d][i])}</td></tr>`;
  $('panel').innerHTML = h + '</table>';
}
setup();
"""


def _script_safe_json(data: dict) -> str:
    """JSON for a <script type="application/json"> element: no '</' can end it early."""
    return json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")


def render_html(data: dict) -> str:
    """The page for `report_data`'s dict: one HTML string, no external resource."""
    title = html.escape(f"roughlog network map {data['day']}")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; style-src 'unsafe-inline'; script-src 'unsafe-inline'; img-src data:">
<style>{_STYLE}</style></head>
<body>
<div id="left">
<div id="controls"><b id="title"></b><br>
<label>band <select id="band"></select></label>
<label>colour by <select id="colour"><option value="exceedance">exceedance of the ISO 3095 limit</option>
<option value="trend">trend since</option></select></label>
<label>since <select id="since"></select></label>
<label>rail <select id="rail"></select></label>
<div id="legend"></div></div>
<svg id="map" xmlns="http://www.w3.org/2000/svg" preserveAspectRatio="xMidYMid meet"></svg>
</div>
<div id="panel"><p>Click a section of the route: its spectrum against the ISO 3095 limit and its history.</p></div>
<script type="application/json" id="data">{_script_safe_json(data)}</script>
<script>{_SCRIPT}</script>
</body></html>
"""


def write_report(data: dict, out: str | Path) -> int:
    """Write the page to `out` (via `out`.tmp, renamed when whole); returns its size in bytes."""
    from edge.formats.durable import atomic_write_bytes

    body = render_html(data).encode("utf-8")
    atomic_write_bytes(Path(out), body, mode=0o644)
    return len(body)
