"""Receptances of the wheel and the rail, and the roughness-to-acceleration transfer.

Convention: e^{i omega t}; omega in rad/s; receptances in m/N; H in (m/s^2)/m = 1/s^2.
All functions are pure and vectorised over omega.

References: method.md section 1; Thompson, Railway Noise and Vibration (2009) section 3.2.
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
    r = np.abs(k4) ** 0.25
    phi = np.angle(k4)  # (-pi, pi]
    roots = np.stack([r * np.exp(1j * (phi + 2 * np.pi * n) / 4) for n in range(4)])
    # pick the root in the fourth quadrant (Re > 0, Im <= 0); on the axes (k^4 > 0,
    # undamped above cut-on) Im = 0 with Re > 0 is the propagating wave.
    score = np.where((roots.real > 0) & (roots.imag <= 1e-12 * np.abs(roots)), 0, 1)
    idx = np.argmin(score, axis=0)
    return np.take_along_axis(roots, idx[None, ...], axis=0)[0]


def rail_receptance(omega_rad_s, params: VehicleTrack = VehicleTrack()) -> np.ndarray:
    """Point receptance of an infinite Euler-Bernoulli beam on a viscoelastic foundation.

    H_r(omega) = -(1 + i) / (4 EI k^3) [m/N], k from :func:`_beam_wavenumber`.
    Static limit H_r(0) = 1 / (8 EI beta^3), beta^4 = k' / (4 EI).
    """
    k = _beam_wavenumber(omega_rad_s, params)
    return -(1 + 1j) / (4.0 * params.bending_stiffness_nm2 * k ** 3)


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


def transfer_magnitude_sq(freq_hz, params: VehicleTrack = VehicleTrack()) -> np.ndarray:
    """|H(2 pi f)|^2 [(m/s^2)^2 / m^2] at frequencies f in Hz."""
    h = transfer(2 * np.pi * np.asarray(freq_hz, dtype=float), params)
    return (h * np.conj(h)).real
