"""Track that varies along the route, several wheels on one rail, and a fast pass.

The model is the moving-element beam of ``sim.model`` (docs/simulator.md section 3),
generalised in three ways (docs/simulator.md sections 6-7):

- **Foundation along the route.** k'(x) and c'(x) are functions of route chainage x
  (a ``TrackLayout``: stretches with a linear blend over ``transition_m`` centred on
  each boundary). The mesh moves with the wheel, so element e's quadrature point at
  r (ahead of the measured wheel, in the direction of travel d = +-1) sits on
  chainage x = c(t) + d r and sees k'(c(t) + d r): the foundation matrices change
  with c(t).
- **Static load.** Where the foundation changes under the mesh, the static
  deflection under the wheel loads is no longer stationary in the moving frame; the
  stepper carries the static load F0 on every wheel (state = total displacement,
  started in the static equilibrium of the first stretch), so a transition
  excites the wheel as it physically does. On uniform track the static part is
  stationary and drops out.
- **Wheels.** Several wheels (the bogie's axles) at positions r_j in the moving frame
  (the measured one at r = 0), each a mass m_w on its own linear contact spring,
  loading the rail through the Hermite shape functions at r_j.

Fast pass (``PassModel``): where the whole mesh lies inside one stretch the scheme is
linear and, up to the moving frame's convective terms (< the finite elements' own
discretisation at tram speeds, docs/simulator.md section 7), time-invariant, so the
measured wheel's contact force is sum_j h_0j * delta_j with h the impulse responses
of the closed-form transfer (``edge.core.receptance.coupled_transfer``) at the
trapezoidal rule's warped frequency omega~ = (2/dt) tan(omega dt / 2): one FFT
convolution of the roughness samples, whatever the speed profile. Where the mesh
overlaps a transition, the finite-element stepper (``RouteStepper``, compiled inner
loop in ``sim._kernel``) integrates in time, from a warm-up before to a settling
time after, cross-faded with the convolution where both are valid.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.linalg.lapack as lapack
import scipy.signal as signal
import scipy.sparse as sp

from edge.core.params import ParameterError, VehicleTrack
from sim.model import ModelOptions, _decimate, _decimation_filter, _hermite

_KL = 4
_KU = 4

# Built-in kinds of track (docs/scenario.md "Track stretches"): foundation per metre of rail.
TABLE2 = VehicleTrack()
BUILTIN_TRACKS: dict[str, dict[str, float]] = {
    # embedded street track: soft elastomer, highly damped (4 x Table 2's c')
    "street": {"foundation_stiffness_n_per_m2": 40e6, "foundation_damping_ns_per_m2": 4 * TABLE2.foundation_damping_ns_per_m2},
    # ballasted track: the paper's Table 2
    "ballast": {"foundation_stiffness_n_per_m2": TABLE2.foundation_stiffness_n_per_m2,
                "foundation_damping_ns_per_m2": TABLE2.foundation_damping_ns_per_m2},
    # slab track: stiff, Table 2's damping
    "slab": {"foundation_stiffness_n_per_m2": 300e6, "foundation_damping_ns_per_m2": TABLE2.foundation_damping_ns_per_m2},
}
TRACK_KEYS = ("foundation_stiffness_n_per_m2", "foundation_damping_ns_per_m2")


@dataclass(frozen=True)
class Stretch:
    """A stretch of uniform track: route chainage start_m..end_m with its foundation."""

    name: str
    start_m: float
    end_m: float
    foundation_stiffness_n_per_m2: float
    foundation_damping_ns_per_m2: float
    kind: str = ""

    def params(self, base: VehicleTrack) -> VehicleTrack:
        """``base`` with this stretch's foundation."""
        return dataclasses.replace(base, foundation_stiffness_n_per_m2=self.foundation_stiffness_n_per_m2,
                                   foundation_damping_ns_per_m2=self.foundation_damping_ns_per_m2)


@dataclass(frozen=True)
class TrackLayout:
    """Contiguous stretches along the route; k', c' blend linearly over transition_m at each boundary.

    Chainage outside start..end of the route continues the first (last) stretch.
    """

    stretches: tuple[Stretch, ...]
    transition_m: float = 2.0

    def __post_init__(self) -> None:
        if not self.stretches:
            raise ParameterError("track: at least one stretch is needed")
        for i, s in enumerate(self.stretches):
            if not s.end_m > s.start_m:
                raise ParameterError(f"track.stretches[{i}]: end_m ({s.end_m}) must be > start_m ({s.start_m})")
            if i and abs(s.start_m - self.stretches[i - 1].end_m) > 1e-9:
                raise ParameterError(f"track.stretches[{i}].start_m ({s.start_m}) must equal the previous end_m "
                                     f"({self.stretches[i - 1].end_m}): stretches are contiguous")
            if s.foundation_stiffness_n_per_m2 <= 0 or s.foundation_damping_ns_per_m2 < 0:
                raise ParameterError(f"track.stretches[{i}]: foundation stiffness must be > 0 and damping >= 0")
            if i and s.end_m - s.start_m < self.transition_m:
                raise ParameterError(f"track.stretches[{i}] ({s.end_m - s.start_m} m) is shorter than transition_m")
        if not (math.isfinite(self.transition_m) and self.transition_m >= 0):
            raise ParameterError(f"track.transition_m must be >= 0, got {self.transition_m!r}")

    @classmethod
    def uniform(cls, params: VehicleTrack, length_m: float = 1e9) -> "TrackLayout":
        return cls((Stretch("uniform", -length_m, length_m, params.foundation_stiffness_n_per_m2,
                            params.foundation_damping_ns_per_m2),), 0.0)

    @property
    def boundaries_m(self) -> np.ndarray:
        return np.array([s.start_m for s in self.stretches[1:]])

    def foundation(self, x_m) -> tuple[np.ndarray, np.ndarray]:
        """(k' [N/m^2], c' [N s/m^2]) at route chainage x_m (any shape)."""
        x = np.asarray(x_m, dtype=float)
        k = np.full(x.shape, self.stretches[0].foundation_stiffness_n_per_m2)
        c = np.full(x.shape, self.stretches[0].foundation_damping_ns_per_m2)
        half = 0.5 * self.transition_m
        for prev, s in zip(self.stretches[:-1], self.stretches[1:]):
            b = s.start_m
            if half > 0:
                w = np.clip((x - (b - half)) / (2 * half), 0.0, 1.0)
            else:
                w = (x >= b).astype(float)
            k = k + w * (s.foundation_stiffness_n_per_m2 - prev.foundation_stiffness_n_per_m2)
            c = c + w * (s.foundation_damping_ns_per_m2 - prev.foundation_damping_ns_per_m2)
        return k, c

    def uniform_index(self, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
        """Index of the stretch whose uniform part (outside the transitions) holds [lo, hi], else -1."""
        lo = np.asarray(lo_m, float)
        hi = np.asarray(hi_m, float)
        out = np.full(lo.shape, -1, dtype=int)
        half = 0.5 * self.transition_m
        n = len(self.stretches)
        for i, s in enumerate(self.stretches):
            a = -np.inf if i == 0 else s.start_m + half
            b = np.inf if i == n - 1 else s.end_m - half
            out[(lo >= a) & (hi <= b)] = i
        return out

    def stretch_at(self, x_m: float) -> int:
        for i, s in enumerate(self.stretches):
            if x_m < s.end_m:
                return i
        return len(self.stretches) - 1


# ---------------------------------------------------------------------------
# The mesh with a foundation that moves under it


@dataclass
class _MovingMesh:
    """Banded component matrices of the rail (free DOFs) and the wheel DOFs after them.

    Rail DOFs 0..n_r-1 (w, theta per free node), wheel j at n_r + j. The foundation
    parts are assembled from per-quadrature-point values by ``foundation_bands``.
    """

    n_rail: int
    n_wheels: int
    r_nodes: np.ndarray      # node positions [m] in the moving frame
    r_quad: np.ndarray       # (ne, q) quadrature point positions [m]
    absorb: np.ndarray       # (ne, q) factor on c' (absorbing ends)
    m_band: np.ndarray       # rail mass, band storage (9, n_rail)
    ei_band: np.ndarray      # EI int N''^T N''
    gm_band: np.ndarray      # m int N^T N'
    kgm_band: np.ndarray     # m int N'^T N'
    g: np.ndarray            # (n_wheels, n_rail): rail displacement at wheel j = g_j . u
    wheel_mass_kg: float
    _ntn_map: sp.csr_matrix  # (9 n_rail, ne q): band entries of sum_q f_q w_q N_q^T N_q
    _ntd_map: sp.csr_matrix  # same for N^T N'

    @property
    def n_dof(self) -> int:
        return self.n_rail + self.n_wheels

    def foundation_bands(self, k_q: np.ndarray, c_q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(int k' N^T N, int c'_abs N^T N, int c'_abs N^T N') in band storage from (ne, q) values."""
        ca = (c_q * self.absorb).ravel()
        shape = (_KL + _KU + 1, self.n_rail)
        kf = (self._ntn_map @ k_q.ravel()).reshape(shape)
        cf = (self._ntn_map @ ca).reshape(shape)
        gc = (self._ntd_map @ ca).reshape(shape)
        return kf, cf, gc


def _build_moving_mesh(params: VehicleTrack, opt: ModelOptions, wheel_positions_m: Sequence[float]) -> _MovingMesh:
    """Mesh over min(r_j) - L .. max(r_j) + L, nodes at multiples of h from the measured wheel (r = 0)."""
    h = opt.element_length_m
    r_w = np.asarray(wheel_positions_m, dtype=float)
    if r_w[0] != 0.0:
        raise ParameterError("the measured wheel must be the first, at r = 0")
    n_back = int(math.ceil((opt.half_length_m - float(r_w.min())) / h - 1e-9))
    n_front = int(math.ceil((opt.half_length_m + float(r_w.max())) / h - 1e-9))
    ne = n_back + n_front
    r_nodes = (np.arange(ne + 1) - n_back) * h
    r0, r1 = r_nodes[0], r_nodes[-1]
    n_rail = 2 * (ne - 1)
    dof = np.full((ne + 1, 2), -1, dtype=int)
    dof[1:ne, 0] = np.arange(ne - 1) * 2
    dof[1:ne, 1] = np.arange(ne - 1) * 2 + 1
    xg, wg = np.polynomial.legendre.leggauss(5)
    xi = 0.5 * (xg + 1.0)
    wq = 0.5 * wg * h
    nn, d1, d2 = _hermite(xi, h)
    r_quad = r_nodes[:-1, None] + h * xi[None, :]
    al = opt.absorbing_length_m
    dist_end = np.minimum(r_quad - r0, r1 - r_quad)
    depth = np.clip((al - dist_end) / al, 0.0, 1.0)
    absorb = 1.0 + (opt.absorbing_damping_factor - 1.0) * depth**2
    mass, ei = params.rail_mass_kg_per_m, params.bending_stiffness_nm2
    ntn_q = wq[:, None, None] * nn[:, :, None] * nn[:, None, :]
    ntd_q = wq[:, None, None] * nn[:, :, None] * d1[:, None, :]
    const = {"m": mass * ntn_q.sum(0), "ei": ei * np.einsum("q,qi,qj->ij", wq, d2, d2),
             "gm": mass * ntd_q.sum(0), "kgm": mass * np.einsum("q,qi,qj->ij", wq, d1, d1)}
    bands = {k: np.zeros((_KL + _KU + 1, n_rail)) for k in const}
    rows_n, cols_n, vals_n, rows_d, vals_d, cols_d = [], [], [], [], [], []
    nq = len(xi)
    for e in range(ne):
        gl = np.array([dof[e, 0], dof[e, 1], dof[e + 1, 0], dof[e + 1, 1]])
        for a in range(4):
            for b in range(4):
                i, j = gl[a], gl[b]
                if i < 0 or j < 0:
                    continue
                brow = _KU + i - j
                for name, mat in const.items():
                    bands[name][brow, j] += mat[a, b]
                flat = brow * n_rail + j
                for q in range(nq):
                    rows_n.append(flat)
                    cols_n.append(e * nq + q)
                    vals_n.append(ntn_q[q, a, b])
                    rows_d.append(flat)
                    cols_d.append(e * nq + q)
                    vals_d.append(ntd_q[q, a, b])
    shape = ((_KL + _KU + 1) * n_rail, ne * nq)
    ntn_map = sp.csr_matrix((vals_n, (rows_n, cols_n)), shape=shape)
    ntd_map = sp.csr_matrix((vals_d, (rows_d, cols_d)), shape=shape)
    g = np.zeros((len(r_w), n_rail))
    for jw, rw in enumerate(r_w):
        e = min(int(math.floor((rw - r0) / h + 1e-9)), ne - 1)
        x = np.array([(rw - r_nodes[e]) / h])
        nval, _, _ = _hermite(x, h)
        for a, gi in enumerate((dof[e, 0], dof[e, 1], dof[e + 1, 0], dof[e + 1, 1])):
            if gi >= 0:
                g[jw, gi] += nval[0, a]
    return _MovingMesh(n_rail=n_rail, n_wheels=len(r_w), r_nodes=r_nodes, r_quad=r_quad, absorb=absorb,
                       m_band=bands["m"], ei_band=bands["ei"], gm_band=bands["gm"], kgm_band=bands["kgm"],
                       g=g, wheel_mass_kg=params.wheel_mass_kg, _ntn_map=ntn_map, _ntd_map=ntd_map)


def _band_matvec(ab: np.ndarray, x: np.ndarray) -> np.ndarray:
    """y = A x for A in band storage ab[KU + i - j, j] (kl = ku = 4); x may have trailing axes."""
    n = ab.shape[1]
    y = np.zeros_like(x, dtype=np.result_type(ab, x))
    for row in range(_KL + _KU + 1):
        off = row - _KU  # i - j
        if off >= 0:
            y[off:n] += (ab[row, :n - off] * x[:n - off].T).T if x.ndim > 1 else ab[row, :n - off] * x[:n - off]
        else:
            y[:n + off] += (ab[row, -off:] * x[-off:].T).T if x.ndim > 1 else ab[row, -off:] * x[-off:]
    return y


# ---------------------------------------------------------------------------
# Time stepping (transitions)


class RouteStepper:
    """Newmark average acceleration of the moving mesh over a varying foundation, n wheels, linear contacts.

    ``run(chainage, speed, accel, delta)`` advances one step per row: chainage of the
    measured wheel [m], speed [m/s] and acceleration [m/s^2] along the direction of
    travel, delta (n, n_wheels) roughness under each wheel [m]; returns the measured
    wheel's contact force perturbation [N] after each step. The static load F0 is
    carried (see the module docstring): the state is the total displacement.
    """

    def __init__(self, mesh: _MovingMesh, layout: TrackLayout, params: VehicleTrack, opt: ModelOptions,
                 dt: float, direction: int, static_load_n: float, foundation_step_m: float = 0.025,
                 refactor_m: float = 0.1):
        self.mesh, self.layout, self.params, self.opt, self.dt = mesh, layout, params, opt, dt
        self.direction = direction
        self.f0 = static_load_n
        self.foundation_step_m = foundation_step_m
        self.refactor_m = refactor_m
        nw = mesh.n_wheels
        self.k_h = params.contact_stiffness_n_per_m
        n = mesh.n_dof
        # e_j: contact force distribution (-g_j on the rail, +1 on wheel j)
        self.e = np.zeros((n, nw))
        self.e[:mesh.n_rail] = -mesh.g.T
        self.e[mesh.n_rail + np.arange(nw), np.arange(nw)] = 1.0
        self.b_static = -static_load_n * mesh.g.sum(axis=0)  # the wheels' static load on the rail
        self.m_full = np.zeros((_KL + _KU + 1, n))
        self.m_full[:, :mesh.n_rail] = mesh.m_band
        self.m_full[_KU, mesh.n_rail:] = mesh.wheel_mass_kg
        self.ei = self._full(mesh.ei_band)
        self.gm = self._full(mesh.gm_band)
        self.kgm = self._full(mesh.kgm_band)
        self.v_ref: float | None = None
        self.a_ref = 0.0
        self.c_ref = 0.0
        self._c_now = 0.0
        self.factorisations = 0
        self.u = np.zeros(n)
        self.vel = np.zeros(n)
        self.acc = np.zeros(n)

    def _foundation_at(self, chainage: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k_q, c_q = self.layout.foundation(chainage + self.direction * self.mesh.r_quad)
        kf, cf, gc = self.mesh.foundation_bands(k_q, c_q)
        return self._full(kf), self._full(cf), self._full(gc)

    def _full(self, rail_band: np.ndarray) -> np.ndarray:
        out = np.zeros((_KL + _KU + 1, self.mesh.n_dof))
        out[:, :self.mesh.n_rail] = rail_band
        return out

    def _factorise(self, kf: np.ndarray, cf: np.ndarray, gc: np.ndarray, v: float, a: float, c: float) -> None:
        from sim._kernel import band_lu, band_lu_solve

        m = self.mesh
        dt = self.dt
        c_band = cf - 2.0 * v * self.gm
        k_band = self.ei + kf - v * v * self.kgm - v * gc - a * self.gm
        s = self.m_full + 0.5 * dt * c_band + 0.25 * dt * dt * k_band
        self.lu = band_lu(s)
        if not np.all(np.isfinite(self.lu)):
            raise ArithmeticError("LU factorisation of the Newmark matrix failed")
        p = np.array(self.e, copy=True)
        for j in range(m.n_wheels):
            col = np.ascontiguousarray(p[:, j])
            band_lu_solve(self.lu, col)
            p[:, j] = col
        self.p = np.ascontiguousarray(p)
        b2 = 0.25 * dt * dt
        self.q = b2 * (self.e.T @ p)  # Q_ij: e_i^T S^-1 e_j dt^2/4
        # F = k_H (delta - e^T u_{n+1}) and u_{n+1} = u~ + b2 (a0 + p F):  (I + k_H Q) F = k_H (delta - e^T u~ - b2 e^T a0)
        self.solve = np.linalg.inv(np.eye(m.n_wheels) + self.k_h * self.q) * self.k_h
        self.v_ref, self.a_ref, self.c_ref = v, a, c
        self.factorisations += 1

    def start_static(self, chainage: float, v: float, a: float) -> None:
        """Rest in the static equilibrium under the wheel loads at this chainage (speed v)."""
        m = self.mesh
        k_q, c_q = self.layout.foundation(chainage + self.direction * m.r_quad)
        kf, _, gc = m.foundation_bands(k_q, c_q)
        kr = m.ei_band + kf - v * v * m.kgm_band - v * gc - a * m.gm_band
        ab = np.zeros((2 * _KL + _KU + 1, m.n_rail))
        ab[_KL:] = kr
        _, _, x, info = lapack.dgbsv(_KL, _KU, ab, self.b_static)
        if info != 0:
            raise ArithmeticError(f"static equilibrium solve failed (info={info})")
        self.u = np.zeros(m.n_dof)
        self.u[:m.n_rail] = x
        self.u[m.n_rail:] = m.g @ x  # each wheel sits on the rail; the static compression is apart
        self.vel = np.zeros(m.n_dof)
        self.acc = np.zeros(m.n_dof)

    def run(self, chainage: np.ndarray, speed: np.ndarray, accel: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Step through the rows; see the class docstring.

        The foundation matrices of the right-hand side are exact to a linear
        interpolation between assemblies ``foundation_step_m`` apart in chainage (no
        staircase); the factorised S lags: refactorised when the chainage has moved
        by ``refactor_m`` or v, alpha by their tolerances since (S's foundation part is
        dt^2/4 k' ~ 1e-3 of its mass part, so the lag is a ~1e-6 effect). The steps
        run in the compiled ``sim._kernel.newmark_block``.
        """
        from sim._kernel import newmark_block

        opt = self.opt
        n_steps = len(speed)
        chainage = np.ascontiguousarray(chainage, dtype=float)
        speed = np.ascontiguousarray(speed, dtype=float)
        accel = np.ascontiguousarray(accel, dtype=float)
        delta = np.ascontiguousarray(np.reshape(delta, (n_steps, self.mesh.n_wheels)), dtype=float)
        force = np.empty(n_steps)
        step = self.foundation_step_m
        seg_idx = np.floor(chainage / step)
        e_t = np.ascontiguousarray(self.e.T)
        b_full = np.zeros(self.mesh.n_dof)
        b_full[:self.mesh.n_rail] = self.b_static
        seg_key = None
        fb: tuple[np.ndarray, np.ndarray, np.ndarray]  # the foundation at the segment's end, set below before use
        i = 0
        while i < n_steps:
            if seg_idx[i] != seg_key:
                nxt = seg_idx[i] == seg_key + 1 if seg_key is not None else False
                seg_key = seg_idx[i]
                x_a = seg_key * step
                fa = fb if nxt else self._foundation_at(x_a)  # noqa: F821 (fb set below before use)
                fb = self._foundation_at(x_a + step)
                dk, dc, dg = fb[0] - fa[0], fb[1] - fa[1], fb[2] - fa[2]
                eik = self.ei + fa[0]
            c_i, v_i, a_i = float(chainage[i]), float(speed[i]), float(accel[i])
            if self.v_ref is None or abs(v_i - self.v_ref) > opt.speed_tolerance_mps \
                    or abs(a_i - self.a_ref) > opt.accel_tolerance_mps2 or abs(c_i - self.c_ref) >= self.refactor_m:
                lam_i = (c_i - x_a) / step
                self._factorise(fa[0] + lam_i * dk, fa[1] + lam_i * dc, fa[2] + lam_i * dg, v_i, a_i, c_i)
            look = min(n_steps, i + 8192)
            bad = (seg_idx[i:look] != seg_key) | (np.abs(speed[i:look] - self.v_ref) > opt.speed_tolerance_mps) \
                | (np.abs(accel[i:look] - self.a_ref) > opt.accel_tolerance_mps2) \
                | (np.abs(chainage[i:look] - self.c_ref) >= self.refactor_m)
            j = i + int(np.argmax(bad)) if bad.any() else look
            j = max(j, i + 1)
            lam = (chainage[i:j] - x_a) / step
            newmark_block(self.u, self.vel, self.acc, lam, speed[i:j], accel[i:j], delta[i:j],
                          fa[1], dc, self.gm, eik, dk, self.kgm, fa[2], dg,
                          self.lu, self.p, self.solve, e_t, b_full, self.dt, force, i)
            i = j
        return force


# ---------------------------------------------------------------------------
# Impulse responses in the frequency domain (uniform track)


def _batched_band_solve(ab: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve A x = b for many complex banded systems at once, without pivoting.

    ab: (9, n, m) band storage ab[KU + i - j, j] for m systems; b: (n, m, r). Gaussian
    elimination along the band (the systems here, -w~^2 M + i w~ C + K of a damped beam,
    are dominated by their diagonal; the result is checked against the stepper's own
    output in tests/test_sim_route.py).
    """
    ab = ab.copy()
    x = b.copy()
    n = ab.shape[1]
    for k in range(n):
        piv = ab[_KU, k]
        for i in range(k + 1, min(k + _KL + 1, n)):
            lik = ab[_KU + i - k, k] / piv
            js = np.arange(k + 1, min(k + _KU + 1, n))
            ab[_KU + i - js, js] -= lik * ab[_KU + k - js, js]
            x[i] -= lik[:, None] * x[k]
    for k in range(n - 1, -1, -1):
        js = np.arange(k + 1, min(k + _KU + 1, n))
        if len(js):
            x[k] -= np.einsum("jm,jmr->mr", ab[_KU + k - js, js], x[js])
        x[k] /= ab[_KU, k][:, None]
    return x


def discrete_transfer(mesh: _MovingMesh, params: VehicleTrack, v: float, omega_rad_s: np.ndarray,
                      dt: float | None) -> np.ndarray:
    """Transfer from the roughness under each wheel to the measured wheel's contact force [N/m].

    Uniform foundation ``params`` under the whole mesh, speed v, frequencies omega (> 0).
    With dt, the Newmark scheme's own transfer (the semi-discrete one at the warped
    frequency (2/dt) tan(omega dt/2)); dt None: the semi-discrete model's.
    Returns (len(omega), n_wheels).
    """
    w = np.asarray(omega_rad_s, float)
    wt = w if dt is None else (2.0 / dt) * np.tan(0.5 * w * dt)
    nq = mesh.r_quad.shape
    kf, cf, gc = mesh.foundation_bands(np.full(nq, params.foundation_stiffness_n_per_m2),
                                       np.full(nq, params.foundation_damping_ns_per_m2))
    c_band = cf - 2.0 * v * mesh.gm_band
    k_band = mesh.ei_band + kf - v * v * mesh.kgm_band - v * gc
    s = 1j * wt
    ab = (s * s)[None, None, :] * mesh.m_band[:, :, None] + s[None, None, :] * c_band[:, :, None] + k_band[:, :, None]
    nw = mesh.n_wheels
    rhs = np.broadcast_to(-mesh.g.T[:, None, :], (mesh.n_rail, len(w), nw)).astype(complex)
    x = _batched_band_solve(ab, rhs)  # rail displacement per unit force at each wheel (down)
    # Q_ij = e_i^T p_j: rail part (-g_i . x_j) + wheel part (delta_ij / (m_w s^2))
    q = -np.einsum("in,nmj->mij", mesh.g, x)
    q = q + np.eye(nw)[None] / (params.wheel_mass_kg * (s * s))[:, None, None]
    k_h = params.contact_stiffness_n_per_m
    t = np.linalg.solve(np.eye(nw)[None] + k_h * q, np.broadcast_to(k_h * np.eye(nw), q.shape))
    return t[:, 0, :]


def impulse_responses(params: VehicleTrack, wheel_positions_m: Sequence[float], dt: float, fir: np.ndarray,
                      tolerance: float = 1e-11, n_min: int = 4096) -> np.ndarray:
    """Contact-force responses of the measured wheel to a unit roughness sample under each wheel [N/m].

    (n_wheels, N) on the internal grid dt: the inverse DFT on N lines of
    m_w T_0j(omega~) (``edge.core.receptance.coupled_transfer``: the infinite beam on a uniform
    foundation, several wheels), at the warped frequency omega~ = (2/dt) tan(omega dt / 2),
    i.e. the trapezoidal rule's (the Newmark stepper's) discretisation of the same
    continuous system. N is doubled until the energy of the last eighth (low-passed by the
    decimation filter ``fir``) is below ``tolerance`` x the total, so the circular
    wrap-around is negligible. The convective (moving-load) terms are left out: at tram
    speeds they change the transfer by < 0.01 dB (docs/simulator.md section 7).
    """
    from edge.core.receptance import coupled_transfer

    n = n_min
    while True:
        w = 2 * np.pi * np.fft.rfftfreq(n, dt)
        tr = np.zeros((len(w), len(wheel_positions_m)), complex)
        wt = (2.0 / dt) * np.tan(0.5 * w[1:-1] * dt)
        # DC: H = 0; the Nyquist line is removed by the decimation filter
        tr[1:-1] = params.wheel_mass_kg * coupled_transfer(wt, wheel_positions_m, params)[:, 0, :]
        h = np.fft.irfft(tr, n, axis=0).T
        low = signal.lfilter(fir, 1.0, h[0])
        tail = float(np.dot(low[-n // 8:], low[-n // 8:]))
        if tail <= tolerance * float(np.dot(low, low)) or n >= 2**21:
            return h[:, : n - n // 8]
        n *= 2


# ---------------------------------------------------------------------------
# A pass


@dataclass(frozen=True)
class PassInput:
    """What the model needs of one pass, on the internal time grid.

    chainage_m: route chainage of the measured wheel; speed_mps, accel_mps2 along
    the direction of travel (>= 0); direction: +1 towards increasing chainage;
    delta_m (n, n_wheels): roughness under each wheel (rail at its chainage + its wheel's).
    """

    chainage_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    delta_m: np.ndarray
    direction: int


@dataclass
class PassStats:
    stepped_samples: int = 0
    convolved_samples: int = 0
    impulse_responses: int = 0
    factorisations: int = 0


SETTLE_TOLERANCE = 1e-8


class PassModel:
    """The fast pass simulator over a ``TrackLayout`` (see the module docstring)."""

    def __init__(self, layout: TrackLayout, params: VehicleTrack = VehicleTrack(), options: ModelOptions = ModelOptions(),
                 wheel_positions_m: Sequence[float] = (0.0,), sample_rate_hz: float = 10000.0,
                 static_load_n: float | None = None):
        self.layout, self.params, self.options = layout, params, options
        self.wheel_positions_m = tuple(float(r) for r in wheel_positions_m)
        self.sample_rate_hz = float(sample_rate_hz)
        ratio = max(options.oversampling, int(math.ceil(options.min_internal_rate_hz / sample_rate_hz - 1e-9)))
        self.ratio = ratio
        self.internal_rate_hz = ratio * self.sample_rate_hz
        self.dt = 1.0 / self.internal_rate_hz
        self.fir = _decimation_filter(ratio, options, self.internal_rate_hz, self.sample_rate_hz)
        self.static_load_n = options.static_load_n if static_load_n is None else float(static_load_n)
        self._meshes: dict[int, _MovingMesh] = {}
        self._h: dict[int, np.ndarray] = {}
        self.stats = PassStats()

    def mesh(self, direction: int) -> _MovingMesh:
        if direction not in self._meshes:
            # the other axles are behind the measured one when running towards increasing
            # chainage and ahead of it on the way back (the tram does not turn round)
            r = [0.0] + [direction * x for x in self.wheel_positions_m[1:]]
            self._meshes[direction] = _build_moving_mesh(self.params, self.options, r)
        return self._meshes[direction]

    def impulse(self, stretch: int) -> np.ndarray:
        """(n_wheels, N) impulse responses on a stretch (the same both ways: H_r(x) is even)."""
        if stretch not in self._h:
            p = self.layout.stretches[stretch].params(self.params)
            self._h[stretch] = impulse_responses(p, self.wheel_positions_m, self.dt, self.fir,
                                                 self.options.impulse_tolerance)
            self.stats.impulse_responses += 1
        return self._h[stretch]

    def settle_samples(self, stretch: int, tolerance: float = SETTLE_TOLERANCE) -> int:
        """Samples after which the decimation-filtered impulse response holds < tolerance of its energy.

        The stepper's warm-up before a transition and the time after it until the
        convolution takes over again: the part of the response each misses is below
        sqrt(tolerance) relative (1e-4 at the default).
        """
        low = signal.lfilter(self.fir, 1.0, self.impulse(stretch)[0])
        e = np.cumsum((low * low)[::-1])[::-1]
        return int(np.argmax(e <= tolerance * e[0]))

    def force(self, pi: PassInput, progress: Callable[[float], None] | None = None) -> np.ndarray:
        """The measured wheel's contact force [N] on the internal grid."""
        n = len(pi.speed_mps)
        mesh = self.mesh(pi.direction)
        r_lo, r_hi = float(mesh.r_nodes[0]), float(mesh.r_nodes[-1])
        ends = np.stack([pi.chainage_m + pi.direction * r_lo, pi.chainage_m + pi.direction * r_hi])
        where = self.layout.uniform_index(ends.min(axis=0), ends.max(axis=0))
        # the settling time of the uniform-track impulse responses (samples)
        h_len = max(self.settle_samples(int(s)) for s in np.unique(where[where >= 0])) \
            if np.any(where >= 0) else self.settle_samples(0)
        fade = max(16, int(0.02 * self.internal_rate_hz))
        windows = _transition_windows(where, h_len, fade, n)
        conv_mask = np.ones(n)
        force = np.zeros(n)
        stepped = np.zeros(n)
        for a, b in windows:
            # stepper valid from a + h_len + fade (warm-up) .. b; cross-fades at both ends
            st = RouteStepper(mesh, self.layout, self.params, self.options, self.dt, pi.direction, self.static_load_n)
            st.start_static(float(pi.chainage_m[a]), float(pi.speed_mps[a]), float(pi.accel_mps2[a]))
            f = st.run(pi.chainage_m[a:b], pi.speed_mps[a:b], pi.accel_mps2[a:b], pi.delta_m[a:b])
            self.stats.factorisations += st.factorisations
            self.stats.stepped_samples += b - a
            w = np.ones(b - a)
            lead = h_len
            w[:lead] = 0.0
            ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(fade) + 0.5) / fade)
            if a > 0:
                w[lead:lead + fade] = ramp
            else:
                w[:lead + fade] = 1.0  # the pass starts here: nothing to fade from
            if b < n:
                w[-fade:] = np.minimum(w[-fade:], ramp[::-1])
            stepped[a:b] = np.maximum(stepped[a:b], w)
            force[a:b] += w * f
            if progress is not None:
                progress((b - a) * self.dt)
        conv_mask = 1.0 - stepped
        need = conv_mask > 0
        if np.any(need):
            force += conv_mask * self._convolved(pi, where, need)
        return force

    def _convolved(self, pi: PassInput, where: np.ndarray, need: np.ndarray) -> np.ndarray:
        """sum_j h_{0j} * delta_j of each sample's stretch, on the samples in ``need``."""
        n = len(where)
        out = np.zeros(n)
        for s in np.unique(where[need]):
            if s < 0:
                continue  # inside a transition window: the stepper's weight is 1 there
            h = self.impulse(int(s))
            for lo, hi in _runs(np.nonzero(need & (where == s))[0]):
                a = max(0, lo - h.shape[1])
                y = np.zeros(hi - a)
                for j in range(h.shape[0]):
                    y += signal.oaconvolve(pi.delta_m[a:hi, j], h[j])[: hi - a]
                out[lo:hi] = y[lo - a:]
                self.stats.convolved_samples += hi - lo
        return out

    def accel(self, pi: PassInput, n_out: int, progress: Callable[[float], None] | None = None) -> np.ndarray:
        """Measured axle-box acceleration [m/s^2] at the output rate (n_out samples)."""
        f = self.force(pi, progress)
        return _decimate(f / self.params.wheel_mass_kg, self.ratio, self.fir, n_out)


def _runs(idx: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs [lo, hi) of sorted indices."""
    if not len(idx):
        return []
    cut = np.nonzero(np.diff(idx) > 1)[0]
    starts = np.concatenate([[idx[0]], idx[cut + 1]])
    stops = np.concatenate([idx[cut] + 1, [idx[-1] + 1]])
    return list(zip(starts.tolist(), stops.tolist()))


def _transition_windows(where: np.ndarray, h_len: int, fade: int, n: int) -> list[tuple[int, int]]:
    """Stepper windows [a, b): each run of where = -1 extended by h_len + fade before and after, merged."""
    bad = np.nonzero(where < 0)[0]
    out: list[list[int]] = []
    for lo, hi in _runs(bad):
        a = max(0, lo - h_len - fade)
        b = min(n, hi + h_len + fade)
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


_FAST_MODELS: dict[tuple, "PassModel"] = {}


def simulate_fast(profile, speed, params: VehicleTrack = VehicleTrack(), sample_rate_hz: float = 10000.0,
                  start_m: float = 0.0, end_m: float | None = None, options: ModelOptions = ModelOptions()):
    """``sim.model.simulate``'s contract (one wheel, uniform track ``params``, linear contact), by the fast pass.

    The same internal grid, roughness at the contact and decimation as ``sim.model.simulate``;
    the contact force is the convolution of the roughness samples with the closed-form
    impulse response (``impulse_responses``), started at rest with zero roughness before
    start_m. Used by ``sim.run`` (scenario key simulation.model = "fast", the default);
    its difference from the stepper is printed by ``python bench/sim.py --varying``.
    """
    from sim.model import SimResult, _contact_roughness

    if options.contact != "linear":
        raise ParameterError("the fast pass needs the linear contact (simulation.model = 'step' for Hertz)")
    dist = np.asarray(profile.distance_m, dtype=float)
    if end_m is None:
        end_m = float(dist[-1])
    if not (dist[0] <= start_m < end_m <= dist[-1] + 1e-9):
        raise ParameterError(f"need {dist[0]} <= start_m ({start_m}) < end_m ({end_m}) <= {dist[-1]}")
    key = (params, options, float(sample_rate_hz))
    model = _FAST_MODELS.get(key)
    if model is None:
        model = PassModel(TrackLayout.uniform(params), params, options, (0.0,), sample_rate_hz=sample_rate_hz)
        _FAST_MODELS.clear()
        _FAST_MODELS[key] = model
    t0 = float(speed.time_to_distance(start_m))
    t1 = float(speed.time_to_distance(end_m))
    n_out = int(math.floor((t1 - t0) * sample_rate_hz + 1e-9)) + 1
    n_int = (n_out - 1) * model.ratio + 1
    t_int = t0 + np.arange(n_int) * model.dt
    s_int, v_int, a_int = (np.asarray(x, float) for x in speed.state(t_int))
    s_int = np.minimum(s_int, end_m)
    if np.any(v_int < 0):
        raise ParameterError("speed profile gives a negative speed")
    delta = _contact_roughness(profile, s_int)
    h = model.impulse(0)[0]
    force = signal.oaconvolve(delta, h)[:n_int] if n_int > 1 else delta * h[0]
    accel = _decimate(force / params.wheel_mass_kg, model.ratio, model.fir, n_out)
    sel = slice(0, n_int, model.ratio)
    return SimResult(time_s=t_int[sel], accel_mps2=accel, position_m=s_int[sel], speed_mps=v_int[sel],
                     roughness_m=delta[sel], sample_rate_hz=float(sample_rate_hz),
                     internal_rate_hz=float(model.internal_rate_hz), contact_force_n=force[sel],
                     loss_of_contact=0, method="fast", factorisations=0)
