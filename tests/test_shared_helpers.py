"""The helpers every part uses once each (issue 18): the one-sided density scale
(against scipy.signal.periodogram), the UTC formatter (against known instants), the
durable-write helper (real files, a failure leaves the old content), the sampling rule."""

from __future__ import annotations

import datetime as dt
import os

import numpy as np
import pytest
from scipy import signal

from edge.core.params import ParameterError, SampleRateError, min_sample_rate_hz
from edge.core.spectra import one_sided_density_scale
from edge.core.utc import utc_iso
from edge.formats.durable import atomic_write_bytes, atomic_write_json, fsync_dir, replace_durably


@pytest.mark.parametrize("n", [64, 65, 1000, 1])
def test_density_scale_is_scipys_one_sided_periodogram(n):
    rng = np.random.default_rng(n)
    y = rng.normal(size=n)
    fs = 1337.0
    w = signal.get_window("hann", n) if n > 1 else np.ones(1)
    p = one_sided_density_scale(n, fs, float(np.sum(w * w))) * np.abs(np.fft.rfft(y * w)) ** 2
    _, ref = signal.periodogram(y, fs, window=w, detrend=False, scaling="density", return_onesided=True)
    assert p.shape == ref.shape and np.allclose(p, ref, rtol=1e-12, atol=0)


def test_density_scale_lines_beyond_nyquist_are_zero_and_parseval_holds():
    n, fs = 32, 100.0
    s = one_sided_density_scale(n, fs, float(n), n_lines=40)  # rectangular window: S_2 = N
    assert s.shape == (40,) and np.all(s[n // 2 + 1:] == 0)
    assert s[0] == s[n // 2] == pytest.approx(1 / (fs * n)) and s[1] == pytest.approx(2 / (fs * n))
    # Parseval: the density integrates (df = fs / N) to the mean square
    y = np.random.default_rng(3).normal(size=n)
    p = s[:n // 2 + 1] * np.abs(np.fft.rfft(y)) ** 2
    assert np.sum(p) * fs / n == pytest.approx(np.mean(y ** 2), rel=1e-12)
    with pytest.raises(ValueError, match="n_samples"):
        one_sided_density_scale(0, fs, 1.0)


def test_utc_iso_of_known_instants():
    t = dt.datetime(2026, 1, 1, 8, 0, 0, 123900, tzinfo=dt.timezone.utc).timestamp()
    assert utc_iso(t) == "2026-01-01T08:00:00.123Z"          # truncated, not rounded
    assert utc_iso(t, 0) == "2026-01-01T08:00:00Z"
    assert utc_iso(t, 6) == "2026-01-01T08:00:00.123900Z"
    assert utc_iso(0.0, 1) == "1970-01-01T00:00:00.0Z"
    assert utc_iso(None) is None and utc_iso(float("nan")) is None
    naive = dt.datetime(2026, 3, 4, 5, 6, 7, 890000)  # DuckDB's timestamps: naive UTC
    assert utc_iso(naive) == "2026-03-04T05:06:07.890Z"
    cet = dt.timezone(dt.timedelta(hours=1))
    assert utc_iso(dt.datetime(2026, 3, 4, 6, 6, 7, tzinfo=cet), 0) == "2026-03-04T05:06:07Z"
    with pytest.raises(ValueError, match="decimals"):
        utc_iso(t, 7)


def test_durable_writes_replace_whole_and_a_failure_keeps_the_old_file(tmp_path):
    target = tmp_path / "state.json"
    atomic_write_json(target, {"n": 1})
    assert target.read_text() == '{\n "n": 1\n}\n' and (target.stat().st_mode & 0o777) == 0o600
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")  # type: ignore[arg-type]  # the failure under test
    assert target.read_text() == '{\n "n": 1\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]  # no temporary left
    tmp = tmp_path / "new.partial"
    tmp.write_bytes(b"x" * 10)
    replace_durably(tmp, target)
    assert target.read_bytes() == b"x" * 10 and not tmp.exists()
    fsync_dir(tmp_path)
    with pytest.raises(FileNotFoundError):
        fsync_dir(tmp_path / "gone")  # one policy: errors raise (the storage's copy swallowed them)
    with pytest.raises(FileNotFoundError):
        replace_durably(tmp_path / "gone.partial", target)
    assert os.path.exists(target)


def test_one_sampling_rule_and_one_sample_rate_error():
    from edge.core.derivation import DerivationConfig, check_sample_rate
    from edge.core.timeline import SampleRateError as TimelineSampleRateError
    from edge.core.timeline import check_sample_rate as timeline_check
    from edge.service.config import min_sample_rate_hz as config_rule

    cfg = DerivationConfig(v_max_mps=15.0, lambda_min_m=0.025)
    assert min_sample_rate_hz(15.0, 0.025) == pytest.approx(1200.0)
    assert cfg.min_sample_rate_hz == config_rule(cfg) == min_sample_rate_hz(15.0, 0.025)
    assert TimelineSampleRateError is SampleRateError and issubclass(SampleRateError, ParameterError)
    with pytest.raises(SampleRateError, match="1100 Hz"):
        check_sample_rate(1100.0, cfg)
    with pytest.raises(SampleRateError, match="1100 Hz"):
        timeline_check(1100.0, cfg.min_sample_rate_hz)
    with pytest.raises(ParameterError, match="must be > 0"):
        min_sample_rate_hz(0.0, 0.03)
