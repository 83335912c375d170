"""Receptances of the wheel and the rail, and the roughness-to-acceleration transfer.

Convention: e^{i omega t}; omega in rad/s; receptances in m/N; H in (m/s^2)/m = 1/s^2.
All functions are pure and vectorised over omega.

References: docs/derivation.md; Carrigan, Fidler & Talbot 2019; Thompson, Railway Noise and Vibration (2009) section 3.2.
"""

from __future__ import annotations

import numpy as np

from edge.core.params import VehicleTrack


def wheel_receptance(omega_rad_s, params: VehicleTrack = VehicleTrack()) -> np.ndarray:
    """Point receptance of a lumped unsprung mass, H_w = -1 / (m_w omega^2) [m/N].

    Infinite at omega = 0 (returned as -inf).
    """
    w = np.asarray(omega_rad_s, dtype=float)
    with np.errstate(divide="ignore"):
        return (-1.0 / (params.wheel_mass_kg * w * w)).astype(complex)


def _beam_wavenumber(omega_rad_s, params: VehicleTrack) -> np.ndarray:
    """Complex wavenumber k of the free wave of a beam on a Winkler foundation [rad/m].

    k^4 = (m omega^2 - k' - i omega c') / EI; of the four roots the one with
    Re k > 0 and Im k < 0 is taken (a wave decaying away from the load for
    e^{i(omega t - k x)}). numpy's principal fourth root picks Re k > 0, Im k > 0
    when c' = 0 below cut-on (k^4 real negative), so the root is chosen explicitly.
    """
    w = np.asarray(omega_rad_s, dtype=float)
    p = params
    k4 = (p.rail_mass_kg_per_m * w * w - p.foundation_stiffness_n_per_m2
          - 1j * w * p.foundation_damping_ns_per_m2) / p.bending_stiffness_nm2
    k4 = np.asarray(k4, dtype=complex)
    # the principal root z0 = |k4|^(1/4) e^{i arg(k4)/4} has arg in (-pi/4, pi/4], so Re z0 > 0;
    # the others are z0 i^n. The root in the fourth quadrant (Re > 0, Im <= 0; on the
    # axis, k^4 > 0 undamped above cut-on, Im = 0 is the propagating wave) is z0 itself
    # when Im z0 <= 0 (to rounding), else z0 (-i) (arg in (-pi/2, -pi/4]): one exp, not four
    z0 = np.abs(k4) ** 0.25 * np.exp(0.25j * np.angle(k4))
    return np.where(z0.imag <= 1e-12 * np.abs(z0), z0, -1j * z0)


def rail_receptance(omega_rad_s, params: VehicleTrack = VehicleTrack()) -> np.ndarray:
    """Point receptance of an infinite Euler-Bernoulli beam on a viscoelastic foundation.

    H_r(omega) = -(1 + i) / (4 EI k^3) [m/N], k from :func:`_beam_wavenumber`.
    Static limit H_r(0) = 1 / (8 EI beta^3), beta^4 = k' / (4 EI).
    """
    k = _beam_wavenumber(omega_rad_s, params)
    return -(1 + 1j) / (4.0 * params.bending_stiffness_nm2 * k ** 3)


def rail_cross_receptance(omega_rad_s, distance_m, params: VehicleTrack = VehicleTrack()) -> np.ndarray:
    """Transfer receptance of the infinite beam: displacement at distance x per force at 0 [m/N].

    Euler-Bernoulli beam on a damped Winkler foundation, EI y'''' + (k' + i omega c' - m omega^2) y
    = F delta(x), i.e. EI (y'''' - k^4 y) = F delta(x) with k from :func:`_beam_wavenumber`.
    Closing the Fourier integral y(x) = (F / 2 pi) int e^{i xi x} / (EI (xi^4 - k^4)) d xi on the
    poles xi = -k and xi = i k (Re k > 0, Im k < 0: the two in the upper half plane for x > 0):

        H_r(x) = -(e^{-k|x|} + i e^{-i k|x|}) / (4 EI k^3)

    (docs/simulator.md section 6), which is :func:`rail_receptance` at x = 0; even in x
    (a stationary load: the convective terms of a moving one are dropped). Static limit
    H_r(x, 0) = e^{-beta|x|} (cos beta x + sin beta|x|) / (8 EI beta^3), beta^4 = k'/(4 EI).
    Broadcasts omega against distance_m.
    """
    k = _beam_wavenumber(omega_rad_s, params)
    x = np.abs(np.asarray(distance_m, dtype=float))
    return -(np.exp(-k * x) + 1j * np.exp(-1j * k * x)) / (4.0 * params.bending_stiffness_nm2 * k ** 3)


def coupled_transfer(omega_rad_s, positions_m, params: VehicleTrack = VehicleTrack()) -> np.ndarray:
    """Roughness-to-acceleration transfer matrix of several wheels on one rail [(m/s^2)/m].

    Wheels i at positions x_i (e.g. a bogie's axles at 0 and -1.8 m), each a mass m_w on a
    contact spring k_H, all loading the same rail. With F_i the contact forces and
    delta_i the roughness under wheel i, per frequency (docs/simulator.md section 6):

        (H_w + 1/k_H) F_i + sum_j H_r(x_i - x_j) F_j = delta_i,   a_i = F_i / m_w,

    so T = A^{-1} / m_w with A_ij = (H_w + 1/k_H) delta_ij + H_r(x_i - x_j), and
    T[..., i, j] is the acceleration of wheel i per unit roughness under wheel j.
    For one wheel this is :func:`transfer`. Returns shape omega.shape + (n, n);
    omega must be non-zero (H_w is infinite in the static limit).
    """
    w = np.asarray(omega_rad_s, dtype=float)
    if np.any(w == 0):
        raise ValueError("coupled_transfer needs omega != 0")
    x = np.asarray(positions_m, dtype=float).reshape(-1)
    dist = x[:, None] - x[None, :]
    n = len(x)
    wf = w.reshape(-1)
    a = rail_cross_receptance(wf[:, None, None], dist[None, :, :], params)
    diag = wheel_receptance(wf, params) + contact_receptance(params)
    a = a + diag[:, None, None] * np.eye(n)[None]
    t = np.linalg.inv(a) / params.wheel_mass_kg
    return t.reshape(w.shape + (n, n))


def contact_receptance(params: VehicleTrack = VehicleTrack()) -> float:
    """Receptance of the linearised Hertzian contact spring, 1 / k_H [m/N]."""
    return 1.0 / params.contact_stiffness_n_per_m


def transfer(omega_rad_s, params: VehicleTrack = VehicleTrack()) -> np.ndarray:
    """Roughness-to-axle-box-acceleration transfer H(omega) [(m/s^2)/m], method eq. (3).

    H = -omega^2 H_w / (H_w + H_r + 1/k_H) = (1/m_w) / (H_w + H_r + 1/k_H).
    H(0) = 0 (the wheel follows a static roughness without accelerating).
    """
    w = np.asarray(omega_rad_s, dtype=float)
    out = np.zeros(w.shape, dtype=complex)
    nz = w != 0
    wn = w[nz]
    denom = wheel_receptance(wn, params) + rail_receptance(wn, params) + contact_receptance(params)
    out[nz] = (1.0 / params.wheel_mass_kg) / denom
    return out


def transfer_magnitude_sq(freq_hz, params: VehicleTrack = VehicleTrack(), axle_spacing_m: float = 0.0) -> np.ndarray:
    """|H(2 pi f)|^2 [(m/s^2)^2 / m^2] at frequencies f in Hz.

    axle_spacing_m = a > 0: the rail's band-averaged transfer to the measured wheel with a
    second wheel a metres away on the same rail (a bogie's other axle; docs/calibration.md,
    "Wheel-to-wheel coupling"). The measured wheel's acceleration is T00 delta_0 + T01 delta_1
    (coupled_transfer), and the other wheel runs over the same rail a metres later, so for a
    rail roughness of wavenumber kappa, delta_1 = delta_0 e^{-+2 pi i kappa a} and

        |H_c|^2 = |T00 + T01 e^{-+2 pi i kappa a}|^2 -> |T00|^2 + |T01|^2

    averaged over the phase 2 pi kappa a (one period per 1/a = 0.56 cycle/m at 1.8 m: a
    one-third-octave band above 2.4 cycle/m spans one or more; below, |T01 / T00| < -30 dB
    where f = kappa v < 30 Hz). The wheel's own roughness (under the measured wheel only)
    sees |T00|^2: wheel_transfer_magnitude_sq. 0: the single wheel, method eq. (3).
    """
    f = np.asarray(freq_hz, dtype=float)
    if not axle_spacing_m:
        h = transfer(2 * np.pi * f, params)
        return (h * np.conj(h)).real
    t = _coupled_pair(f, params, float(axle_spacing_m))
    return np.abs(t[..., 0, 0]) ** 2 + np.abs(t[..., 0, 1]) ** 2


def wheel_transfer_magnitude_sq(freq_hz, params: VehicleTrack = VehicleTrack(),
                                axle_spacing_m: float = 0.0) -> np.ndarray:
    """|T00(2 pi f)|^2: the measured wheel's own roughness to its acceleration with a second
    wheel axle_spacing_m away (coupled_transfer); |H|^2 for 0 [(m/s^2)^2 / m^2]."""
    f = np.asarray(freq_hz, dtype=float)
    if not axle_spacing_m:
        return transfer_magnitude_sq(f, params)
    return np.abs(_coupled_pair(f, params, float(axle_spacing_m))[..., 0, 0]) ** 2


def _coupled_pair(f: np.ndarray, params: VehicleTrack, spacing_m: float) -> np.ndarray:
    """coupled_transfer at 2 pi f for wheels at 0 and -spacing; zero at f = 0 (as transfer)."""
    out = np.zeros(f.shape + (2, 2), dtype=complex)
    nz = f != 0
    if np.any(nz):
        out[nz] = coupled_transfer(2 * np.pi * f[nz], [0.0, -spacing_m], params)
    return out
