"""edge.plots / roughlog plot: files written, and the plotted data are the records' data."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import require_module

require_module("matplotlib")

from edge.depot.plots import PlotError, plot_compare, plot_spectrum, plot_track, select_section_records  # noqa: E402

BANDS = [1.0, 0.8, 0.63, 0.5, 0.4, 0.315, 0.25]
LIMIT = [None, None, None, None, 17.1, 15.0, 13.0]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def summary(section, levels, channel=0, run_id="run-1", direction="increasing", psd=True):
    return {
        "schema_version": 1, "mode": "paper", "vehicle_id": "T7", "sensor_id": "a", "channel": channel,
        "axle_box": "1L", "rail": "left", "run_id": run_id, "section": section,
        "chainage_start_m": 20.0 * section, "chainage_end_m": 20.0 * section + 22.0,
        "chainage_ref": "route", "direction": direction,
        "time_start_utc": "2026-12-10T08:00:00.000Z", "time_end_utc": "2026-12-10T08:00:03.000Z",
        "lat_deg": 52.2, "lon_deg": 0.12, "speed_min_mps": 7.25, "speed_mean_mps": 8.0, "speed_max_mps": 8.75,
        "segments_used": 9, "segments_discarded": {"low-speed": 1, "smearing": 0},
        "bands_m": BANDS, "levels_db": levels, "limit_db": LIMIT,
        "exceedance_db": [None if a is None or b is None else a - b for a, b in zip(levels, LIMIT)],
        "rms_accel_mps2": 1.5, "quality": [],
        "psd": {"kappa_cpm": [0.25 * j for j in range(1, 200)],
                "roughness_m2_per_cpm": [1e-10 / j ** 2 for j in range(1, 200)]},
    }


def nan_list(values):
    return np.array([np.nan if v is None else v for v in values], float)


def check_png(path):
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.shape[0] >= 500 and img.shape[1] >= 900  # a readable size
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_spectrum_plots_the_records_levels_limit_and_invalid_bands(tmp_path):
    levels = [5.0, 6.5, None, 9.25, 12.0, None, 8.5]
    recs = [summary(s, [None if v is None else v + s for v in levels]) for s in range(4)]
    res = plot_spectrum(recs, tmp_path / "s.png", section=2)
    check_png(res.path)
    np.testing.assert_array_equal(res.series["levels"]["x"], BANDS)
    np.testing.assert_array_equal(res.series["levels"]["y"], nan_list(recs[2]["levels_db"]))
    np.testing.assert_array_equal(res.series["ISO 3095 limit"]["y"], nan_list(LIMIT))
    np.testing.assert_array_equal(np.sort(res.series["not valid"]["x"]), [0.315, 0.63])
    assert "Section 2: chainage 40–62 m (route)" in res.title
    assert "speed 7.2–8.8 m/s (mean 8.0)" in res.title
    assert "9 segments used, 1 discarded (low-speed 1)" in res.title


def test_spectrum_by_chainage_picks_the_section_whose_centre_is_nearest():
    recs = [summary(s, [1.0] * 7) for s in range(5)]
    # 41 m lies in section 1 (20-42 m) and section 2 (40-62 m); section 1's centre (31) is nearer
    assert {r["section"] for r in select_section_records(recs, chainage_m=41.0)} == {1}
    assert {r["section"] for r in select_section_records(recs, chainage_m=61.0)} == {2}
    with pytest.raises(PlotError, match="no summary record covers chainage 500"):
        select_section_records(recs, chainage_m=500.0)
    with pytest.raises(PlotError, match=r"sections present: 0\.\.4"):
        select_section_records(recs, section=9)


def test_spectrum_with_psd_and_several_channels(tmp_path):
    recs = [summary(3, [2.0] * 7, channel=0), summary(3, [4.0] * 7, channel=1)]
    res = plot_spectrum(recs, tmp_path / "s.svg", section=3, psd=True)
    assert res.path.read_text().lstrip().startswith("<?xml")
    levels = {k: v for k, v in res.series.items() if k.startswith("levels")}
    assert len(levels) == 2
    assert sorted(float(v["y"][0]) for v in levels.values()) == [2.0, 4.0]
    psd = res.series["PSD run-1, ch 0, left rail, increasing"]
    np.testing.assert_allclose(psd["x"], 1 / np.array(recs[0]["psd"]["kappa_cpm"]))
    np.testing.assert_allclose(psd["y"], recs[0]["psd"]["roughness_m2_per_cpm"])
    no_psd = [dict(recs[0], psd=None)]
    with pytest.raises(PlotError, match="no narrow-band psd"):
        plot_spectrum(no_psd, tmp_path / "x.png", section=3, psd=True)
    with pytest.raises(PlotError, match=r"\.png, \.svg or \.pdf"):
        plot_spectrum(recs, tmp_path / "x.jpg", section=3)


def aggregate_record(day, section, levels, rms_section=None):
    if rms_section is not None:
        return {"schema_version": 1, "kind": "rms", "by": "day", "period": day, "period_start": day,
                "chainage_ref": "route", "rail": None, "direction": None, "rms_section": rms_section,
                "rms_section_m": 50.0, "chainage_start_m": 50.0 * rms_section,
                "chainage_end_m": 50.0 * rms_section + 50, "n_passes": 2, "n_records": 5,
                "rms_accel_mps2": levels, "rms_min_mps2": levels, "rms_max_mps2": levels}
    return {"schema_version": 1, "kind": "section", "by": "day", "period": day, "period_start": day,
            "mode": "paper", "chainage_ref": "route", "rail": None, "direction": None, "section": section,
            "chainage_start_m": 20.0 * section, "chainage_end_m": 20.0 * section + 22,
            "n_passes": 2, "n_runs": 2, "vehicles": ["T7"], "time_first_utc": f"{day}T08:00:00.000Z",
            "time_last_utc": f"{day}T09:00:00.000Z", "speed_mean_mps": 8.0, "lat_deg": None, "lon_deg": None,
            "bands_m": BANDS, "levels_db": levels, "n_valid": [2] * 7, "std_db": [0.1] * 7,
            "min_db": levels, "max_db": levels, "limit_db": LIMIT, "exceedance_db": [None] * 7}


@pytest.fixture
def aggregate():
    days = ("2026-12-08", "2026-12-09", "2026-12-10")
    recs = []
    for d, day in enumerate(days):
        for s in range(8):
            lv = [float(10 * d + s + 0.5 * b) for b in range(7)]
            if s == 3:
                lv[4] = None
            recs.append(aggregate_record(day, s, lv))
        for k in range(4):
            recs.append(aggregate_record(day, None, 0.5 + d + 0.1 * k, rms_section=k))
    return recs


def test_track_one_line_per_day_with_the_aggregate_levels(tmp_path, aggregate):
    res = plot_track(aggregate, tmp_path / "t.png", band_m=0.4)
    check_png(res.path)
    assert sorted(res.series) == ["2026-12-08", "2026-12-09", "2026-12-10", "ISO 3095 limit (17.1 dB)"]
    for day in ("2026-12-08", "2026-12-09", "2026-12-10"):
        recs = sorted((r for r in aggregate if r["kind"] == "section" and r["period"] == day),
                      key=lambda r: r["section"])
        np.testing.assert_array_equal(res.series[day]["x"], [20.0 * r["section"] + 11 for r in recs])
        np.testing.assert_array_equal(res.series[day]["y"], nan_list([r["levels_db"][4] for r in recs]))
    assert np.isnan(res.series["2026-12-09"]["y"][3])
    sub = plot_track(aggregate, tmp_path / "t2.png", band_m=0.4, from_date="2026-12-09", to_date="2026-12-09")
    assert [k for k in sub.series if k.startswith("2026")] == ["2026-12-09"]
    with pytest.raises(PlotError, match="not in the aggregate"):
        plot_track(aggregate, tmp_path / "t3.png", band_m=0.125)
    with pytest.raises(PlotError, match="YYYY-MM-DD"):
        plot_track(aggregate, tmp_path / "t3.png", band_m=0.4, from_date="9 Dec")
    with pytest.raises(PlotError, match="date range"):
        plot_track(aggregate, tmp_path / "t3.png", band_m=0.4, from_date="2027-01-01")


def test_track_rms(tmp_path, aggregate):
    res = plot_track(aggregate, tmp_path / "r.png", rms=True)
    check_png(res.path)
    for day, d in (("2026-12-08", 0), ("2026-12-10", 2)):
        np.testing.assert_array_equal(res.series[day]["x"], [25.0, 75.0, 125.0, 175.0])
        np.testing.assert_allclose(res.series[day]["y"], [0.5 + d + 0.1 * k for k in range(4)])
    assert "50 m" in res.title


def test_compare_plots_derived_and_actual(tmp_path):
    recs = [summary(s, [5.0, 6.0, None, 8.0, 9.0, 10.0, 11.0]) for s in range(3)]
    actual = [[5.5, 6.0, 7.0, 8.0, 9.0, 10.0, 12.0] for _ in range(3)]
    res = plot_compare(recs, actual, tmp_path / "c.png")
    check_png(res.path)
    d = res.series["derived (mean over 3 sections)"]["y"]
    a = res.series["actual (mean over 3 sections)"]["y"]
    np.testing.assert_allclose(d, [5.0, 6.0, np.nan, 8.0, 9.0, 10.0, 11.0])
    np.testing.assert_allclose(a, [5.5, 6.0, np.nan, 8.0, 9.0, 10.0, 12.0])  # only where both valid
    np.testing.assert_allclose(res.series["difference section 1"]["y"], [-0.5, 0, np.nan, 0, 0, 0, -1.0])
    assert "≤ 1 dB in 100 %" in res.title
    with pytest.raises(PlotError, match="3 summary records but 2 rows"):
        plot_compare(recs, actual[:2], tmp_path / "c.png")


def test_cli_spectrum_and_track_write_files(tmp_path, aggregate):
    sums = tmp_path / "s.jsonl"
    sums.write_text("".join(json.dumps(summary(s, [1.0 + s] * 7)) + "\n" for s in range(3)) + '{"torn')
    agg = tmp_path / "a.jsonl"
    agg.write_text("".join(json.dumps(r) + "\n" for r in aggregate))
    for argv, out in ((["spectrum", str(sums), "--chainage", "25"], "spectrum-chainage-25.png"),
                      (["spectrum", str(sums), "--section", "1", "--psd", "--out", "sp.png"], "sp.png"),
                      (["track", str(agg), "--band", "0.4"], "track-band-0.4.png"),
                      (["track", str(agg), "--rms", "--from", "2026-12-09"], "track-rms.png")):
        proc = subprocess.run([sys.executable, "-m", "edge.cli", "plot", *argv], cwd=tmp_path,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        check_png(tmp_path / out)
        if argv[0] == "spectrum":  # the torn last line of the summaries is named, the rest plotted
            assert "s.jsonl: line 4: not a JSON object" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "edge.cli", "plot", "spectrum", str(sums), "--section", "7"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "section 7" in proc.stderr
