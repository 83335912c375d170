"""Settling after a start or a break (issue 17): data usable within 1 s at the same accuracy.

The pre-whitening's leaky double integrator forgets a start only with 1/omega_c
(docs/derivation.md "Settling"); its missing state is estimated and taken off
(edge.core.inverse.settle_initial_state). The references are independent of that
estimate: the steady-state response of G_1 to a sinusoid (its z-domain transfer function
at e^{j omega T}), and the same segments derived after a long run-in with no break.
"""

from __future__ import annotations

import numpy as np
import pytest

from edge.core.derivation import DerivationConfig, SectionDeriver
from edge.core.inverse import design_prewhitening, settle_initial_state
from sim.freqdomain import constant_speed_record, random_profile

FS = 10000.0


def test_a_sinusoid_started_at_rest_is_its_steady_state_from_the_first_sample():
    design = design_prewhitening(FS)
    sos = design.sos
    # far above the corner: the sinusoid's own projection on G_1's two slow free responses
    # (e^{-t/tau}, t e^{-t/tau}, tau = 1/omega_c) is about 2/(omega tau) of it, 1 % at 100 Hz
    f0 = 100.0
    t = np.arange(int(1.5 * FS)) / FS
    x = np.sin(2 * np.pi * f0 * t)
    from scipy import signal

    u = signal.sosfilt(sos, x)  # started at rest: the steady state plus G_1's transient
    # steady state, from the biquad's own transfer function at z = e^{j 2 pi f0 / fs}
    z = np.exp(2j * np.pi * f0 / FS)
    b, a = sos[0, :3], sos[0, 3:]
    g = np.polyval(b[::-1], 1 / z) / np.polyval(a[::-1], 1 / z)
    steady = np.abs(g) * np.sin(2 * np.pi * f0 * t + np.angle(g))
    scale = np.abs(g)
    assert np.max(np.abs(u - steady)) > 10 * scale  # the transient is there, and large
    settled, dz = settle_initial_state(sos, u[None, :], int(FS))
    assert np.max(np.abs(settled[0] - steady)) < 0.03 * scale
    # the state correction carries on: continuing from the corrected state stays steady
    zf = signal.sosfilt(sos, x, zi=np.zeros((1, 2)))[1] - dz[0]
    t2 = t[-1] + (1 + np.arange(int(0.5 * FS))) / FS
    more = signal.sosfilt(sos, np.sin(2 * np.pi * f0 * t2), zi=zf)[0]
    assert np.max(np.abs(more - np.abs(g) * np.sin(2 * np.pi * f0 * t2 + np.angle(g)))) < 0.03 * scale


def _derive(a, pos, cfg, i0=0, valid=None):
    d = SectionDeriver(FS, cfg, 1)
    out = []
    for k in range(i0, a.size, 2000):
        out += d.feed(a[k:k + 2000], pos[k:k + 2000], None if valid is None else valid[k:k + 2000])
    return {s.index: s for s in out + d.flush()}, d


@pytest.fixture(scope="module")
def record():
    x, r = random_profile(70.0, 0.001, seed=3)
    rec = constant_speed_record(x, r, 10.0, FS, pad_m=10.0)
    return rec.accel_mps2 + 9.81, rec.position_m  # with a sensor offset, as a real accelerometer


# one segment per section (4 m, hop 2 m): every segment is compared on its own
ONE = dict(segments_per_section=1, section_hop_m=2.0)


@pytest.mark.parametrize("what", ["start", "break"])
def test_segments_within_one_second_of_a_start_or_a_break_match_the_steady_state(record, what):
    a, pos = record
    cfg = DerivationConfig(**ONE)
    ref, d = _derive(a, pos, cfg)
    assert d.prewhitening.settle_samples <= int(0.1 * FS) + 1  # one FIR length
    i0 = int(np.searchsorted(pos, 30.0))
    if what == "start":
        got, _ = _derive(a, pos, cfg, i0=i0)
        t0 = float(pos[i0])
    else:
        valid = np.ones(a.size, dtype=bool)
        valid[i0: i0 + int(0.5 * FS)] = False  # half a second of samples lost
        got, _ = _derive(a, pos, cfg, valid=valid)
        t0 = float(pos[i0 + int(0.5 * FS)])
    early = [(s.chainage_start_m - t0, float(np.nanmax(np.abs(s.levels_db - ref[i].levels_db))))
             for i, s in sorted(got.items())
             if i in ref and s.segments_used == 1 and t0 <= s.chainage_start_m <= t0 + 10.0]
    assert early, "no segment kept within 1 s (10 m at 10 m/s) of the " + what
    assert early[0][0] <= 4.0  # the first kept segment starts within 0.4 s
    assert max(e for _, e in early) <= 0.01, early
