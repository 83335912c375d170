"""EN 15610 third-octave bands and the ISO 3095 limit against closed forms (docs/derivation.md; Carrigan, Fidler & Talbot 2019)."""

import numpy as np
import pytest
from scipy import signal

from edge.core.bands import (band_edges, band_mean_squares, exact_centres_cpm, iso3095_limit_db, level_db,
                        nominal_wavelengths_m)

PAPER_LIST = [1, 0.8, 0.63, 0.5, 0.4, 0.315, 0.25, 0.2, 0.16, 0.125, 0.1, 0.08, 0.063, 0.05, 0.04,
              0.0315, 0.025, 0.02]


def test_nominal_wavelengths_are_the_r10_list_longest_first():
    np.testing.assert_allclose(nominal_wavelengths_m(), PAPER_LIST, rtol=1e-12)
    np.testing.assert_allclose(nominal_wavelengths_m(0.0315, 0.4), PAPER_LIST[4:16], rtol=1e-12)
    # exact centres are 10^(k/10) cycles/m, within 1.5 % of 1/nominal
    c = exact_centres_cpm(nominal_wavelengths_m())
    np.testing.assert_allclose(c, 10 ** (np.arange(18) / 10), rtol=1e-12)
    np.testing.assert_allclose(c * np.array(PAPER_LIST), 1, rtol=0.015)


def test_white_psd_gives_psd_times_band_width():
    centres = exact_centres_cpm(nominal_wavelengths_m())
    d = 0.25  # kappa grid of a 4 m segment
    n = 400   # up to 100 cycles/m
    psd = np.full(n, 3.7e-12)
    ms = band_mean_squares(psd, d, centres)
    lo, hi = band_edges(centres)
    np.testing.assert_allclose(ms, 3.7e-12 * (hi - lo), rtol=1e-12)
    # the bands tile the axis: their sum is the PSD over [lo_first, hi_last]
    assert ms.sum() == pytest.approx(3.7e-12 * (hi[-1] - lo[0]), rel=1e-12)


def test_edge_line_is_shared_by_width():
    # a line straddling the edge between bands 0 and 1 contributes to each the part inside
    centres = np.array([1.0, 10 ** 0.1])
    edge = 10 ** 0.05
    d = 0.05
    n = 60
    j = int(round(edge / d))  # the line whose cell contains the edge
    psd = np.zeros(n)
    psd[j] = 2.0
    ms = band_mean_squares(psd, d, centres)
    inside_low = edge - (j - 0.5) * d
    assert ms[0] == pytest.approx(2.0 * inside_low, rel=1e-12)
    assert ms[1] == pytest.approx(2.0 * (d - inside_low), rel=1e-12)


def test_single_line_at_centre_lands_wholly_in_its_band():
    centres = exact_centres_cpm(nominal_wavelengths_m())
    k = 10  # 0.1 m band, 10 cycles/m
    d = centres[k] / 40  # a grid with a line exactly at the centre
    n = int(60 / d)
    psd = np.zeros(n)
    psd[40] = 5e-9
    ms = band_mean_squares(psd, d, centres)
    assert ms[k] == pytest.approx(5e-9 * d, rel=1e-12)
    assert np.count_nonzero(ms) == 1


def test_parseval_sine_of_known_amplitude():
    # a sine on a bin of a Hann-windowed Welch: its power (amplitude^2 / 2) lies in bins k-1..k+1,
    # all inside one band, so the band mean square is A^2/2 to rounding.
    fs = 1000.0
    nper = 1000  # 1 Hz lines
    amp = 3e-5
    t = np.arange(20 * nper) / fs
    x = amp * np.sin(2 * np.pi * 100.0 * t + 0.3)
    f, p = signal.welch(x, fs=fs, window="hann", nperseg=nper, noverlap=nper // 2, detrend=False)
    ms = band_mean_squares(p, f[1] - f[0], np.array([100.0]))
    assert ms[0] == pytest.approx(amp**2 / 2, rel=1e-9)
    assert level_db(ms[0]) == pytest.approx(10 * np.log10(amp**2 / 2 / 1e-12), abs=1e-9)


def test_band_not_covered_is_nan():
    centres = exact_centres_cpm(nominal_wavelengths_m())
    psd = np.ones(100)  # lines to 24.75 cycles/m
    ms = band_mean_squares(psd, 0.25, centres)
    lo, hi = band_edges(centres)
    assert np.all(np.isnan(ms[hi > 99.5 * 0.25]))
    assert np.all(np.isfinite(ms[hi <= 99.5 * 0.25]))
    psd[60] = np.nan  # 15 cycles/m is in band 12 (0.063 m, 15.85 cpm centre)
    ms2 = band_mean_squares(psd, 0.25, centres)
    assert np.isnan(ms2[12]) and np.isfinite(ms2[11]) and np.isfinite(ms2[10])


def test_band_mean_squares_works_along_last_axis():
    centres = exact_centres_cpm(nominal_wavelengths_m())
    psd = np.stack([np.ones(400), 2 * np.ones(400)])
    ms = band_mean_squares(psd, 0.25, centres)
    np.testing.assert_allclose(ms[1], 2 * ms[0])


def test_iso3095_table_and_extensions():
    assert iso3095_limit_db(0.4) == pytest.approx(17.1)
    assert iso3095_limit_db(0.1) == pytest.approx(4.9)
    assert iso3095_limit_db(0.0315) == pytest.approx(-5.0)
    assert iso3095_limit_db(0.02) == pytest.approx(-6.2)
    assert iso3095_limit_db(0.00315) == pytest.approx(-11.0)
    # "slope": 40-20 cm is 6.1 dB over 3 bands; 1 m is 4 bands above 40 cm
    assert iso3095_limit_db(1.0, "slope") == pytest.approx(17.1 + 4 * 6.1 / 3)
    assert iso3095_limit_db(0.5, "slope") == pytest.approx(17.1 + 6.1 / 3)
    np.testing.assert_allclose(iso3095_limit_db([1.0, 0.8, 0.63, 0.5], "flat"), 17.1)
    lim = iso3095_limit_db(nominal_wavelengths_m())
    assert lim.shape == (18,) and np.all(np.diff(lim) < 0)


@pytest.mark.parametrize("call,match", [
    (lambda: iso3095_limit_db(0.1, "curvy"), "extension"),
    (lambda: iso3095_limit_db(0.11), "band centre"),
    (lambda: nominal_wavelengths_m(-1.0), "lambda_min_m"),
    (lambda: nominal_wavelengths_m(1.0, 0.02), "must not exceed"),
    (lambda: band_mean_squares(np.ones(10), 0.0, [1.0]), "line_spacing"),
    (lambda: band_mean_squares(np.ones(10), 0.1, [-1.0]), "centres"),
    (lambda: level_db(-1.0), "mean_square"),
])
def test_bad_input_is_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()
