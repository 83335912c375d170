"""`roughlog report` in a real headless Chromium (Debian's chromium + chromium-driver,
driven by selenium): the route's sections coloured by the ISO 3095 exceedance in a
band and by the trend since a day, computed here independently from the generated
records; a click on a section shows its spectrum against the limit and its history;
the page loads nothing from anywhere (docs/depot.md)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from edge.depot.dataset import ingest
from edge.depot.report import EXCEEDANCE_CLASSES, TREND_CLASSES, colour_class
from sim.fleet import FleetSpec, fleet_day_records, write_upload_tree

from conftest import require_module, require_tool

ROOT = Path(__file__).resolve().parents[1]
SPEC = FleetSpec(vehicles=2, days=3, sections=24, passes=2, channels=2, null_fraction=0.0)
DAY = SPEC.day(2)


def _levels() -> dict[tuple, np.ndarray]:
    """(day, rail, section) -> the mean-square average band levels over the passes, dB."""
    groups: dict[tuple, list] = defaultdict(list)
    for v in range(SPEC.vehicles):
        for d in range(SPEC.days):
            for rec in fleet_day_records(SPEC, v, d):
                groups[(SPEC.day(d), rec["rail"], rec["section"])].append(rec["levels_db"])
    return {k: 10 * np.log10(np.mean(10 ** (np.array(v, dtype=float) / 10), axis=0)) for k, v in groups.items()}


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    require_module("pyarrow")
    require_module("duckdb")
    require_module("selenium")
    chromium = require_tool("chromium")
    driver_path = require_tool("chromedriver")
    tmp = tmp_path_factory.mktemp("report")
    write_upload_tree(tmp / "up", SPEC)
    ingest(tmp / "up", tmp / "ds")
    out = tmp / "report.html"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-m", "edge.cli", "report", "--dataset", str(tmp / "ds"), "--day", DAY,
                          "--band", "0.1", "--out", str(out)], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    from edge.depot.query import open_engine
    from edge.depot.report import ReportError, report_data

    with open_engine("duckdb") as duck, pytest.raises(ReportError, match="no section aggregate on 2027-01-01"):
        report_data(duck, tmp / "ds", "2027-01-01")

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"  # selenium must never look for a driver on the network
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
                "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                f"--user-data-dir={tempfile.mkdtemp(dir=tmp)}",
                "--window-size=1400,900"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(driver_path), options=opts)
    try:
        driver.get(out.as_uri())
        yield driver
    finally:
        driver.quit()


def _sections(driver) -> dict[int, tuple[str, str]]:
    rows = driver.execute_script("""return [...document.querySelectorAll('#map path.sec')].map(
        p => [p.dataset.section, p.getAttribute('stroke'), p.dataset.value]);""")
    return {int(sec): (stroke, value) for sec, stroke, value in rows}


def _select(driver, element_id: str, value: str) -> None:
    from selenium.webdriver.support.ui import Select

    Select(driver.find_element("id", element_id)).select_by_value(value)


def test_route_coloured_by_exceedance_and_trend(page):
    levels = _levels()
    bands = [float(b) for b in fleet_band_list()]
    i01, i05 = bands.index(0.1), bands.index(0.5)
    limit = _limit()
    drawn = _sections(page)
    assert sorted(drawn) == list(range(SPEC.sections))  # rail "left" first: one path per section
    for s, (stroke, value) in drawn.items():
        e = levels[(DAY, "left", s)][i01] - limit[i01]
        assert abs(float(value) - e) < 2e-6, (s, value, e)
        assert stroke == colour_class(e, EXCEEDANCE_CLASSES), s
    assert len({stroke for stroke, _ in drawn.values()}) >= 3  # the route crosses several classes

    _select(page, "band", "0.5")
    for s, (stroke, value) in _sections(page).items():
        e = levels[(DAY, "left", s)][i05] - limit[i05]
        assert abs(float(value) - e) < 2e-6 and stroke == colour_class(e, EXCEEDANCE_CLASSES)

    _select(page, "band", "0.1")
    _select(page, "colour", "trend")
    _select(page, "since", SPEC.day(0))
    for s, (stroke, value) in _sections(page).items():
        t = levels[(DAY, "left", s)][i01] - levels[(SPEC.day(0), "left", s)][i01]
        assert abs(float(value) - t) < 2e-6 and stroke == colour_class(t, TREND_CLASSES), s
    _select(page, "rail", "right")
    for s, (_, value) in _sections(page).items():
        t = levels[(DAY, "right", s)][i01] - levels[(SPEC.day(0), "right", s)][i01]
        assert abs(float(value) - t) < 2e-6
    _select(page, "rail", "left")
    _select(page, "colour", "exceedance")


def test_click_shows_spectrum_and_history(page):
    from selenium.webdriver.common.by import By

    levels = _levels()
    bands = [float(b) for b in fleet_band_list()]
    limit = _limit()
    s = SPEC.worn_sections[0]
    path = next(p for p in page.find_elements(By.CSS_SELECTOR, "#map path.sec")
                if p.get_attribute("data-section") == str(s))
    # a real click on the stroke, at its middle vertex (a bent path's box centre is off the line)
    x, y = page.execute_script("""
        const p = arguments[0], q = p.getPointAtLength(p.getTotalLength() / 2).matrixTransform(p.getScreenCTM());
        return [Math.round(q.x), Math.round(q.y)];""", path)
    from selenium.webdriver.common.action_chains import ActionChains

    clicks = ActionChains(page)
    clicks.w3c_actions.pointer_action.move_to_location(x, y)
    clicks.w3c_actions.pointer_action.click()
    clicks.perform()
    assert page.find_element(By.ID, "sec-title").text == f"section {s}, {20 * s}\u2013{20 * s + 22} m, rail left"
    rows = page.find_elements(By.CSS_SELECTOR, "#spectrum-table tr[data-band]")
    assert [float(r.get_attribute("data-band")) for r in rows] == bands
    for k, r in enumerate(rows):
        want = levels[(DAY, "left", s)][k]
        assert r.find_element(By.CLASS_NAME, "level").text == f"{want:.2f}"
        assert r.find_element(By.CLASS_NAME, "exceedance").text == f"{want - limit[k]:.2f}"
    dots = page.find_elements(By.CSS_SELECTOR, "svg.spectrum circle.level")
    assert [float(c.get_attribute("data-y")) for c in dots] == pytest.approx(list(levels[(DAY, "left", s)]), abs=1e-9)
    hist = page.find_elements(By.CSS_SELECTOR, "#history-table tr[data-day]")
    i01 = bands.index(0.1)
    assert [h.get_attribute("data-day") for h in hist] == [SPEC.day(d) for d in range(SPEC.days)]
    for d, h in enumerate(hist):
        assert h.find_element(By.CLASS_NAME, "level").text == f"{levels[(SPEC.day(d), 'left', s)][i01]:.2f}"
    # the worn stretch's history rises (0.3 dB a day in the generator, 2 vehicles x 2 passes of noise)
    assert len(page.find_elements(By.CSS_SELECTOR, "svg.history circle.hist")) == SPEC.days


def test_page_needs_no_network(page):
    assert page.execute_script("return performance.getEntriesByType('resource').length") == 0
    severe = [e for e in page.get_log("browser") if e.get("level") == "SEVERE"]
    assert severe == []
    src = page.page_source
    assert "src=\"http" not in src and "href=\"http" not in src and "@import" not in src


def fleet_band_list():
    return next(fleet_day_records(SPEC, 0, 0))["bands_m"]


def _limit() -> list[float]:
    return next(fleet_day_records(SPEC, 0, 0))["limit_db"]


assert math.isfinite(EXCEEDANCE_CLASSES[0][0])
