"""The moving-element vehicle-track model and its time integration.

Model (docs/derivation.md; Carrigan, Fidler & Talbot 2019; Koh, Ong, Chua & Feng 2003). In the coordinate
r = x - s(t) that moves with the wheel (v = ds/dt, alpha = dv/dt), the rail's
vertical displacement y(r, t) (up positive) obeys

    EI y'''' + m (y_tt - 2 v y_t' + v^2 y'' - alpha y') + c'(r) (y_t - v y') + k' y = -F delta(r)

and the lumped wheel (unsprung mass m_w, displacement y_w) m_w y_w_tt = F, with the
contact force F = k_H (y_r(0) + delta_rough - y_w) (linearised Hertz; or the
non-linear Hertz law with loss of contact). Displacements and F are perturbations
about the static equilibrium under the static wheel load.

Discretisation: Hermite cubic beam elements of length h over -L..L; Galerkin gives
per element

    M_e = m int N^T N,      C_e = int c' N^T N - 2 m v int N^T N'
    K_e = EI int N''^T N'' + k' int N^T N - m v^2 int N'^T N' - int (c' v + m alpha) N^T N'

(integrated by 5-point Gauss-Legendre quadrature, exact for these polynomial
integrands with the quadratic damping ramp). Both end nodes are clamped (their
displacement and slope deleted); c'(r) is raised quadratically from c' to
``absorbing_damping_factor`` x c' over the last ``absorbing_length_m`` at each end
so that waves leaving the wheel are absorbed rather than reflected. The wheel's
degree of freedom sits next to the middle node's displacement, so every matrix is
banded with kl = ku = 4.

Integration: Newmark average acceleration (beta = 1/4, gamma = 1/2: the
trapezoidal rule, ode23t's core, unconditionally stable and non-dissipative,
second order) at an internal rate R x the output rate. The effective matrix
S = M + dt/2 C + dt^2/4 K *without* the contact spring is LU-factorised once
(LAPACK dgbtrf); the contact enters as a scalar equation per step (closed form
when linear, Newton when Hertzian), so loss of contact needs no refactorisation.
The right-hand side uses the exact C(v), K(v, alpha) of each step; S is
refactorised only when v drifts by more than ``speed_tolerance_mps`` (or alpha by
more than ``accel_tolerance_mps2``) from the speed it was factorised at.

At constant speed with the linear contact the discrete scheme is linear and
time-invariant with the roughness as its one input, so its output is exactly the
convolution of the roughness samples with the scheme's own impulse response
(computed by the same stepping until the energy of its decimation-filtered tail
falls below ``impulse_tolerance``); ``method="auto"`` uses that (FFT convolution),
matching step-by-step integration to ~4e-5 rms relative (bench/sim.py --validation)
at a fraction of the cost.

Output: the wheel's (axle box's) vertical acceleration F/m_w at the internal rate
is low-pass filtered by a linear-phase FIR (Kaiser beta 8, cut-off 0.42 f_s) with its
delay compensated and decimated by R to ``sample_rate_hz``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg.blas as blas
import scipy.linalg.lapack as lapack
import scipy.signal as signal
import scipy.sparse as sp

from edge.core.params import ParameterError, VehicleTrack

_KL = 4
_KU = 4
# decimation low-pass cut-off as a fraction of the output rate (flat to ~0.37 f_s,
# >= 80 dB down from ~0.47 f_s with the default 48 R + 1 taps)
DECIMATION_CUTOFF = 0.42


@dataclass(frozen=True)
class ModelOptions:
    """Numerical options of :func:`simulate` (all have working defaults).

    Attributes:
        half_length_m: the moving beam spans -L..L around the wheel [m].
        element_length_m: Hermite element length h [m]; -L..L holds an even number
            of elements (L/h rounded), the wheel on the middle node.
        absorbing_length_m: length of the raised-damping zone at each end [m].
        absorbing_damping_factor: c' at the clamped ends divided by c' (>= 1),
            reached by a quadratic ramp over the zone.
        oversampling: minimum internal steps per output sample (integer >= 1).
        min_internal_rate_hz: the internal rate is at least this [Hz]
            (steps per output sample R = max(oversampling, ceil(min / f_s))).
        contact: "linear" (k_H, default) or "hertz" (F = C_H delta^1.5, C_H chosen
            so that dF/d delta = k_H at the static load; F = 0 on loss of contact).
        static_load_n: static wheel load for the Hertz law [N] (default 50 kN).
        speed_tolerance_mps: refactorise S when v differs by more from its value
            at the last factorisation [m/s].
        accel_tolerance_mps2: likewise for alpha [m/s^2].
        method: "auto" (convolution of the impulse response when the speed is
            constant and the contact linear, else stepping), "step", "convolve".
        impulse_tolerance: the impulse response is cut where the energy of its
            remaining tail is below this fraction of its total.
        decimation_taps_per_step: FIR length per unit of R (taps = this x R + 1, even
            multiple so the delay is a whole number of output samples).
    """

    half_length_m: float = 8.0
    element_length_m: float = 0.125
    absorbing_length_m: float = 3.0
    absorbing_damping_factor: float = 20.0
    oversampling: int = 2
    min_internal_rate_hz: float = 20000.0
    contact: str = "linear"
    static_load_n: float = 50e3
    speed_tolerance_mps: float = 0.05
    accel_tolerance_mps2: float = 1.0
    method: str = "auto"
    impulse_tolerance: float = 1e-11
    decimation_taps_per_step: int = 48

    def __post_init__(self) -> None:
        for name in ("half_length_m", "element_length_m", "absorbing_length_m", "min_internal_rate_hz",
                     "static_load_n", "speed_tolerance_mps", "accel_tolerance_mps2", "impulse_tolerance"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ParameterError(f"ModelOptions.{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.absorbing_damping_factor, (int, float)) and self.absorbing_damping_factor >= 1):
            raise ParameterError(f"ModelOptions.absorbing_damping_factor must be >= 1, got {self.absorbing_damping_factor!r}")
        for name in ("oversampling", "decimation_taps_per_step"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ParameterError(f"ModelOptions.{name} must be an integer >= 1, got {value!r}")
        if self.decimation_taps_per_step % 2:
            raise ParameterError("ModelOptions.decimation_taps_per_step must be even")
        if self.contact not in ("linear", "hertz"):
            raise ParameterError(f"ModelOptions.contact must be 'linear' or 'hertz', got {self.contact!r}")
        if self.method not in ("auto", "step", "convolve"):
            raise ParameterError(f"ModelOptions.method must be 'auto', 'step' or 'convolve', got {self.method!r}")
        if self.absorbing_length_m >= self.half_length_m:
            raise ParameterError("ModelOptions.absorbing_length_m must be shorter than half_length_m")
        if self.element_length_m > self.half_length_m / 4:
            raise ParameterError("ModelOptions.element_length_m must be at most half_length_m / 4")


@dataclass(frozen=True)
class SimResult:
    """Output of :func:`simulate`, one entry per output sample.

    Attributes:
        time_s: sample times [s] on the speed profile's clock (t = 0 at s = 0).
        accel_mps2: vertical acceleration of the wheel / axle box [m/s^2], up positive.
        position_m: contact position along the rail s(t) [m].
        speed_mps: v(t) [m/s].
        roughness_m: roughness at the contact (rail + wheel roughness) [m].
        sample_rate_hz: output rate [Hz].
        internal_rate_hz: integration rate [Hz].
        contact_force_n: dynamic contact force (perturbation about the static load) [N].
        loss_of_contact: number of internal steps with no contact (Hertz only).
        method: "step" or "convolve" (what was run).
        factorisations: number of LU factorisations of S.
    """

    time_s: np.ndarray
    accel_mps2: np.ndarray
    position_m: np.ndarray
    speed_mps: np.ndarray
    roughness_m: np.ndarray
    sample_rate_hz: float
    internal_rate_hz: float
    contact_force_n: np.ndarray = field(repr=False)
    loss_of_contact: int = 0
    method: str = "step"
    factorisations: int = 0


# ---------------------------------------------------------------------------
# Finite elements


def _hermite(xi: np.ndarray, h: float):
    """Hermite cubic shape functions on [0, h] at xi in [0, 1]: N, dN/dr, d2N/dr2 (shape (q, 4))."""
    n = np.stack([1 - 3 * xi**2 + 2 * xi**3, h * (xi - 2 * xi**2 + xi**3),
                  3 * xi**2 - 2 * xi**3, h * (-xi**2 + xi**3)], axis=-1)
    d1 = np.stack([-6 * xi + 6 * xi**2, h * (1 - 4 * xi + 3 * xi**2),
                   6 * xi - 6 * xi**2, h * (-2 * xi + 3 * xi**2)], axis=-1) / h
    d2 = np.stack([-6 + 12 * xi, h * (-4 + 6 * xi), 6 - 12 * xi, h * (-2 + 6 * xi)], axis=-1) / h**2
    return n, d1, d2


@dataclass(frozen=True)
class _Mesh:
    """Global sparse component matrices of the beam + wheel (free DOFs only)."""

    n_dof: int
    i_rail: int   # middle node's displacement DOF
    i_wheel: int  # wheel DOF
    m: sp.csr_matrix       # mass (beam + wheel)
    c0: sp.csr_matrix      # int c'(r) N^T N
    g_m: sp.csr_matrix     # m int N^T N'
    g_c: sp.csr_matrix     # int c'(r) N^T N'
    k0: sp.csr_matrix      # EI int N''^T N'' + k' int N^T N
    kg_m: sp.csr_matrix    # m int N'^T N'
    n_elements: int
    element_length_m: float

    def c(self, v: float) -> sp.csr_matrix:
        return self.c0 - 2.0 * v * self.g_m

    def k(self, v: float, a: float) -> sp.csr_matrix:
        return self.k0 - v * v * self.kg_m - v * self.g_c - a * self.g_m


def _build_mesh(params: VehicleTrack, opt: ModelOptions) -> _Mesh:
    n_half = max(2, int(round(opt.half_length_m / opt.element_length_m)))
    ne = 2 * n_half
    h = opt.half_length_m / n_half
    mid = n_half
    length = opt.half_length_m
    # DOF numbering: free nodes 1..ne-1 (w, theta); the wheel right after w_mid.
    dof = np.full((ne + 1, 2), -1, dtype=int)
    idx = 0
    i_wheel = -1
    for node in range(1, ne):
        dof[node, 0] = idx
        idx += 1
        if node == mid:
            i_wheel = idx
            idx += 1
        dof[node, 1] = idx
        idx += 1
    n_dof = idx
    xg, wg = np.polynomial.legendre.leggauss(5)
    xi = 0.5 * (xg + 1.0)
    wq = 0.5 * wg * h
    nn, d1, d2 = _hermite(xi, h)
    mass = params.rail_mass_kg_per_m
    ei = params.bending_stiffness_nm2
    kf = params.foundation_stiffness_n_per_m2
    cf = params.foundation_damping_ns_per_m2
    ntn = np.einsum("q,qi,qj->ij", wq, nn, nn)
    ntd = np.einsum("q,qi,qj->ij", wq, nn, d1)
    dtd = np.einsum("q,qi,qj->ij", wq, d1, d1)
    btb = np.einsum("q,qi,qj->ij", wq, d2, d2)
    comps: dict[str, tuple[list, list, list]] = {name: ([], [], []) for name in ("m", "c0", "g_m", "g_c", "k0", "kg_m")}
    for e in range(ne):
        r = -length + h * (e + xi)
        depth = np.clip((np.abs(r) - (length - opt.absorbing_length_m)) / opt.absorbing_length_m, 0.0, 1.0)
        cr = cf * (1.0 + (opt.absorbing_damping_factor - 1.0) * depth**2)
        mats = {
            "m": mass * ntn,
            "c0": np.einsum("q,qi,qj->ij", wq * cr, nn, nn),
            "g_m": mass * ntd,
            "g_c": np.einsum("q,qi,qj->ij", wq * cr, nn, d1),
            "k0": ei * btb + kf * ntn,
            "kg_m": mass * dtd,
        }
        gl = np.array([dof[e, 0], dof[e, 1], dof[e + 1, 0], dof[e + 1, 1]])
        keep = gl >= 0
        ii, jj = np.meshgrid(gl[keep], gl[keep], indexing="ij")
        for name, mat in mats.items():
            rows, cols, vals = comps[name]
            rows.append(ii.ravel())
            cols.append(jj.ravel())
            vals.append(mat[np.ix_(keep, keep)].ravel())
    built = {}
    for name, (rows, cols, vals) in comps.items():
        built[name] = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                    shape=(n_dof, n_dof))
    built["m"] = (built["m"] + sp.csr_matrix(([params.wheel_mass_kg], ([i_wheel], [i_wheel])),
                                             shape=(n_dof, n_dof))).tocsr()
    return _Mesh(n_dof=n_dof, i_rail=int(dof[mid, 0]), i_wheel=i_wheel, n_elements=ne,
                 element_length_m=h, **built)


def _band(a: sp.spmatrix, extra_rows: int = 0) -> np.ndarray:
    """LAPACK band storage ab[extra + ku + i - j, j] = a[i, j] (extra = kl for dgbtrf)."""
    coo = a.tocoo()
    if coo.nnz and (np.max(coo.row - coo.col) > _KL or np.max(coo.col - coo.row) > _KU):
        raise AssertionError("matrix bandwidth exceeds kl = ku = 4")
    ab = np.zeros((extra_rows + _KL + _KU + 1, a.shape[0]))
    np.add.at(ab, (extra_rows + _KU + coo.row - coo.col, coo.col), coo.data)
    return ab


# ---------------------------------------------------------------------------
# Contact laws (perturbation force as a function of perturbation compression)


def _hertz_constants(params: VehicleTrack, opt: ModelOptions):
    f0 = opt.static_load_n
    c_h = (params.contact_stiffness_n_per_m / (1.5 * f0 ** (1.0 / 3.0))) ** 1.5
    delta0 = (f0 / c_h) ** (2.0 / 3.0)
    return c_h, delta0, f0


# ---------------------------------------------------------------------------
# The integrator


class _Stepper:
    """Newmark average-acceleration integration of the banded model.

    ``run(delta, v, a)`` advances from the current state one step per input
    sample and returns the contact force after each step.
    """

    def __init__(self, mesh: _Mesh, params: VehicleTrack, opt: ModelOptions, dt: float):
        self.mesh, self.params, self.opt, self.dt = mesh, params, opt, dt
        n = mesh.n_dof
        self.u = np.zeros(n)
        self.vel = np.zeros(n)
        self.acc = np.zeros(n)
        self.e = np.zeros(n)
        self.e[mesh.i_rail] = -1.0
        self.e[mesh.i_wheel] = 1.0
        # band storage of every component once; C(v), K(v, alpha) and S are combined from
        # them with a few array operations (no sparse algebra inside the time loop)
        self.m_band = _band(mesh.m)
        self.c0_band = _band(mesh.c0)
        self.gm_band = _band(mesh.g_m)
        self.gc_band = _band(mesh.g_c)
        self.k0_band = _band(mesh.k0)
        self.kg_band = _band(mesh.kg_m)
        self.v_ref: float | None = None   # the speed [m/s] and acceleration [m/s^2] the factorisation is for
        self.a_ref: float | None = None
        self.v_rhs: float | None = None   # ... and the banded RHS matrices
        self.a_rhs: float | None = None
        self.factorisations = 0
        self.lost = 0
        self.contact_d = 0.0
        if opt.contact == "hertz":
            self.c_h, self.delta0, self.f0 = _hertz_constants(params, opt)

    def _factorise(self, v: float, a: float) -> None:
        m = self.mesh
        dt = self.dt
        s = self.m_band + 0.5 * dt * self._c_band(v) + 0.25 * dt * dt * self._k_band(v, a)
        ab = np.zeros((2 * _KL + _KU + 1, m.n_dof))
        ab[_KL:] = s
        lu, piv, info = lapack.dgbtrf(ab, _KL, _KU)
        if info != 0:
            raise ArithmeticError(f"LU factorisation of the Newmark matrix failed (info={info})")
        self.lu, self.piv = lu, piv
        p, info = lapack.dgbtrs(lu, _KL, _KU, self.e, piv)
        self.p = p
        self.q = 0.25 * dt * dt * (p[m.i_rail] - p[m.i_wheel])
        self.v_ref, self.a_ref = v, a
        self.factorisations += 1

    def _c_band(self, v: float) -> np.ndarray:
        return self.c0_band - (2.0 * v) * self.gm_band

    def _k_band(self, v: float, a: float) -> np.ndarray:
        return self.k0_band - (v * v) * self.kg_band - v * self.gc_band - a * self.gm_band

    def _rhs_matrices(self, v: float, a: float) -> None:
        self.c_band = self._c_band(v)
        self.k_band = self._k_band(v, a)
        self.v_rhs, self.a_rhs = v, a

    def run(self, delta: np.ndarray, speed: np.ndarray, accel: np.ndarray, generic: bool = False) -> np.ndarray:
        mesh, opt, dt = self.mesh, self.opt, self.dt
        n = mesh.n_dof
        ir, iw = mesh.i_rail, mesh.i_wheel
        b1, b2, hdt = dt, 0.25 * dt * dt, 0.5 * dt
        force = np.empty(len(delta))
        k_h = self.params.contact_stiffness_n_per_m
        hertz = opt.contact == "hertz"
        if hertz:
            c_h, delta0, f0 = self.c_h, self.delta0, self.f0
        u, vel, acc = self.u, self.vel, self.acc
        dgbmv, dgbtrs = blas.dgbmv, lapack.dgbtrs
        constant = bool(np.all(speed == speed[0]) and np.all(accel == accel[0])) if len(speed) else True
        if constant and not hertz and len(delta) and not generic:
            return self._run_constant_linear(delta, float(speed[0]), float(accel[0]))
        d_prev = self.contact_d
        for i in range(len(delta)):
            v_i, a_i = speed[i], accel[i]
            if self.v_ref is None or abs(v_i - self.v_ref) > opt.speed_tolerance_mps \
                    or abs(a_i - self.a_ref) > opt.accel_tolerance_mps2:
                self._factorise(v_i, a_i)
            if self.v_rhs is None or (not constant and (v_i != self.v_rhs or a_i != self.a_rhs)):
                self._rhs_matrices(v_i, a_i)
            ut = u + b1 * vel + b2 * acc
            vt = vel + hdt * acc
            r = dgbmv(n, n, _KL, _KU, -1.0, self.c_band, vt)
            r = dgbmv(n, n, _KL, _KU, -1.0, self.k_band, ut, beta=1.0, y=r, overwrite_y=1)
            a0, _ = dgbtrs(self.lu, _KL, _KU, r, self.piv, overwrite_b=1)
            d0 = (ut[ir] - ut[iw]) + b2 * (a0[ir] - a0[iw])
            q = self.q
            dl = delta[i]
            if not hertz:
                d = (d0 + q * k_h * dl) / (1.0 - q * k_h)
                f = k_h * (d + dl)
            else:
                d = d_prev
                for _ in range(50):
                    comp = delta0 + d + dl
                    if comp > 0:
                        f = c_h * comp**1.5 - f0
                        df = 1.5 * c_h * comp**0.5
                    else:
                        f, df = -f0, 0.0
                    phi = d - d0 - q * f
                    step = phi / (1.0 - q * df)
                    d -= step
                    if abs(step) <= 1e-15 + 1e-12 * abs(d):
                        break
                comp = delta0 + d + dl
                f = c_h * comp**1.5 - f0 if comp > 0 else -f0
                if comp <= 0:
                    self.lost += 1
                d_prev = d
            acc = a0 + f * self.p
            u = ut + b2 * acc
            vel = vt + hdt * acc
            force[i] = f
        self.u, self.vel, self.acc, self.contact_d = u, vel, acc, d_prev
        return force

    def _run_constant_linear(self, delta: np.ndarray, v: float, a: float) -> np.ndarray:
        """The same Newmark step as ``_Stepper.run`` for a constant speed and the linear contact,
        arranged for few calls per step (this is the inner loop of the impulse response).

        With X_n = [u; u_t; u_tt] the predictors are P = [u~; v~] = B0 X_n and the update
        X_{n+1} = E [u~; v~; a], so P_{n+1} = (B0 E) Y with Y = [u~; v~; a]: per step one sparse
        product [-K -C] P, one banded solve, one axpy and one 2x3 by 3xn product.
        """
        mesh, dt = self.mesh, self.dt
        n = mesh.n_dof
        ir, iw = mesh.i_rail, mesh.i_wheel
        b1, b2, hdt = dt, 0.25 * dt * dt, 0.5 * dt
        if self.v_ref is None or self.a_ref is None or abs(v - self.v_ref) > self.opt.speed_tolerance_mps \
                or abs(a - self.a_ref) > self.opt.accel_tolerance_mps2:
            self._factorise(v, a)
        neg_kc = sp.hstack([-mesh.k(v, a), -mesh.c(v)]).tocsr()
        b0 = np.array([[1.0, b1, b2], [0.0, 1.0, hdt]])
        e_mat = np.array([[1.0, 0.0, b2], [0.0, 1.0, hdt], [0.0, 0.0, 1.0]])
        bmat = b0 @ e_mat
        ya = np.empty((3, n))
        yb = np.empty((3, n))
        np.dot(b0, np.stack([self.u, self.vel, self.acc]), out=ya[:2])
        lu, piv, p, q = self.lu, self.piv, self.p, self.q
        k_h = self.params.contact_stiffness_n_per_m
        den = 1.0 - q * k_h
        dgbtrs, daxpy = lapack.dgbtrs, blas.daxpy
        matvec_into = _csr_matvec_into(neg_kc)
        force = np.empty(len(delta))
        for i in range(len(delta)):
            row = ya[2]
            row[:] = 0.0
            matvec_into(ya[:2].reshape(-1), row)
            a0, _ = dgbtrs(lu, _KL, _KU, row, piv, overwrite_b=1)
            d0 = (ya[0, ir] - ya[0, iw]) + b2 * (a0[ir] - a0[iw])
            dl = delta[i]
            d = (d0 + q * k_h * dl) / den
            f = k_h * (d + dl)
            a0 = daxpy(p, a0, a=f)
            if a0 is not row:
                row[:] = a0
            np.dot(bmat, ya, out=yb[:2])
            ya, yb = yb, ya
            force[i] = f
        # back to X = [u; u_t; u_tt]: the last Y is in yb (before the swap it was ya)
        x = e_mat @ yb
        self.u, self.vel, self.acc = x[0].copy(), x[1].copy(), x[2].copy()
        self.v_rhs = None  # the banded RHS matrices were not (re)built here
        return force


def _csr_matvec_into(a: sp.csr_matrix):
    """y += a @ x into a given y. scipy's public ``a.dot`` spends ~5 us per call in Python
    checks and a fresh result array, a third of a time step here, so the compiled kernel
    is called directly when this scipy has it (private API; the public path otherwise).
    The private kernel is tried once against ``a.dot`` on a test vector: a scipy whose
    kernel is gone, renamed, has another signature or another result falls back to the
    public path instead of failing (or silently differing) in the time loop."""
    n_rows, n_cols = a.shape
    indptr, indices, data = a.indptr, a.indices, a.data

    def public(x, y):
        y += a.dot(x)

    try:
        from scipy.sparse import _sparsetools
        kernel = _sparsetools.csr_matvec

        def private(x, y):
            kernel(n_rows, n_cols, indptr, indices, data, x, y)

        x_test = np.linspace(-1.0, 1.0, n_cols)
        y_test = np.ones(n_rows)
        private(x_test, y_test)
        if not np.allclose(y_test, 1.0 + a.dot(x_test), rtol=1e-12, atol=1e-12 * (1.0 + float(np.abs(data).sum()))):
            return public
    except (ImportError, AttributeError, TypeError, ValueError):
        return public
    return private




def _impulse_response(mesh: _Mesh, params: VehicleTrack, opt: ModelOptions, dt: float,
                      speed_mps: float, max_steps: int, fir: np.ndarray) -> tuple[np.ndarray, int]:
    """Contact force of the discrete scheme after a unit roughness sample at step 0.

    Stepped in blocks until the energy of the last block, low-passed by the output
    decimation filter ``fir`` (the trapezoidal rule leaves stiff element modes ringing
    near the internal Nyquist frequency, undamped numerically and removed by the
    decimation anyway), falls below ``impulse_tolerance`` x the filtered total.
    """
    st = _Stepper(mesh, params, dataclasses.replace(opt, contact="linear"), dt)
    block = 1024
    chunks: list[np.ndarray] = []
    total = 0.0
    zi = np.zeros(len(fir) - 1)
    while True:
        x = np.zeros(block)
        if not chunks:
            x[0] = 1.0
        f = st.run(x, np.full(block, speed_mps), np.zeros(block))
        chunks.append(f)
        low, zi = signal.lfilter(fir, 1.0, f, zi=zi)
        e = float(np.dot(low, low))
        total += e
        n_done = block * len(chunks)
        if (e <= opt.impulse_tolerance * total and n_done > 2 * block) or n_done >= max_steps:
            break
    return np.concatenate(chunks), st.factorisations


def _decimation_filter(ratio: int, opt: ModelOptions, internal_rate_hz: float, out_rate_hz: float) -> np.ndarray:
    taps = opt.decimation_taps_per_step * ratio + 1
    return signal.firwin(taps, DECIMATION_CUTOFF * out_rate_hz, window=("kaiser", 8.0), fs=internal_rate_hz)


def _decimate(x: np.ndarray, ratio: int, fir: np.ndarray, n_out: int) -> np.ndarray:
    if ratio == 1:
        return x[:n_out].copy()
    delay = (len(fir) - 1) // 2  # a whole number of output samples
    y = signal.upfirdn(fir, np.concatenate([x, np.zeros(delay)]), 1, ratio)
    k0 = delay // ratio
    return y[k0:k0 + n_out]


def _contact_roughness(profile, s_m: np.ndarray) -> np.ndarray:
    fn = getattr(profile, "contact_at", None) or profile.at
    return np.asarray(fn(s_m), dtype=float)


def simulate(profile, speed, params: VehicleTrack = VehicleTrack(), sample_rate_hz: float = 10000.0,
             start_m: float = 0.0, end_m: float | None = None,
             options: ModelOptions = ModelOptions()) -> SimResult:
    """Simulate the wheel rolling over a roughness profile; return the axle-box acceleration.

    Parameters
    ----------
    profile : sim.roughness.Profile (or any object with ``at(x_m)`` and ``distance_m``)
        Rail roughness [m] against distance; ``contact_at`` (rail + wheel roughness)
        is used when the profile has it.
    speed : sim.speed profile
        ``state(t_s) -> (s_m, v_mps, a_mps2)`` and ``time_to_distance(s_m)``.
    params : VehicleTrack
        Track and vehicle (Table 2 defaults).
    sample_rate_hz : float
        Output (acquisition) rate [Hz].
    start_m, end_m : float
        Contact positions where the run starts (the system at rest in static
        equilibrium, with zero roughness one step before) and ends; end_m defaults
        to the end of the profile.
    options : ModelOptions

    Returns
    -------
    SimResult
        Samples at t_k = t(start_m) + k / sample_rate_hz, k = 0.. while s(t_k) <= end_m.
    """
    if not (isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ParameterError(f"sample_rate_hz must be a finite number > 0, got {sample_rate_hz!r}")
    if not isinstance(params, VehicleTrack):
        raise ParameterError("params must be an edge.params.VehicleTrack")
    if not isinstance(options, ModelOptions):
        raise ParameterError("options must be a sim.model.ModelOptions")
    dist = np.asarray(profile.distance_m, dtype=float)
    if end_m is None:
        end_m = float(dist[-1])
    for name, value in (("start_m", start_m), ("end_m", end_m)):
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParameterError(f"{name} must be a finite number, got {value!r}")
    if not (dist[0] <= start_m < end_m <= dist[-1] + 1e-9):
        raise ParameterError(f"need {dist[0]} <= start_m ({start_m}) < end_m ({end_m}) <= {dist[-1]} "
                             "(the profile's extent)")
    t0 = float(speed.time_to_distance(start_m))
    t1 = float(speed.time_to_distance(end_m))
    n_out = int(math.floor((t1 - t0) * sample_rate_hz + 1e-9)) + 1
    ratio = max(options.oversampling, int(math.ceil(options.min_internal_rate_hz / sample_rate_hz - 1e-9)))
    internal_rate = ratio * sample_rate_hz
    dt = 1.0 / internal_rate
    n_int = (n_out - 1) * ratio + 1
    t_int = t0 + np.arange(n_int) * dt
    s_int, v_int, a_int = speed.state(t_int)
    s_int = np.minimum(s_int, end_m)
    if np.any(v_int < 0):
        raise ParameterError("speed profile gives a negative speed")
    delta = _contact_roughness(profile, s_int)
    mesh = _build_mesh(params, options)
    constant = bool(np.all(v_int == v_int[0]) and np.all(a_int == 0))
    method = options.method
    if method == "auto":
        method = "convolve" if (constant and options.contact == "linear") else "step"
    if method == "convolve" and not (constant and options.contact == "linear"):
        raise ParameterError("ModelOptions.method 'convolve' needs a constant speed and the linear contact")
    fir = _decimation_filter(ratio, options, internal_rate, sample_rate_hz)
    if method == "convolve":
        h, nfact = _impulse_response(mesh, params, options, dt, float(v_int[0]), max_steps=max(n_int, 1024),
                                     fir=fir)
        force = signal.fftconvolve(delta, h[:n_int])[:n_int]
        lost = 0
    else:
        st = _Stepper(mesh, params, options, dt)
        force = st.run(delta, v_int, a_int)
        nfact, lost = st.factorisations, st.lost
    accel_int = force / params.wheel_mass_kg
    accel = _decimate(accel_int, ratio, fir, n_out)
    sel = slice(0, n_int, ratio)
    return SimResult(time_s=t_int[sel], accel_mps2=accel, position_m=s_int[sel], speed_mps=v_int[sel],
                     roughness_m=delta[sel], sample_rate_hz=float(sample_rate_hz),
                     internal_rate_hz=float(internal_rate), contact_force_n=force[sel],
                     loss_of_contact=int(lost), method=method, factorisations=int(nfact))
