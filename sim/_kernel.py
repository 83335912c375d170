"""Compiled inner loops of the route stepper (numba; docs/simulator.md section 7).

Band storage as LAPACK's: ab[KU + i - j, j] = A[i, j], kl = ku = 4. The Newmark
matrix S = M + dt/2 C + dt^2/4 K is factorised without pivoting (it is dominated by
the consistent mass matrix, symmetric positive definite; the gyroscopic and
convective parts are ~1e-3 of it); tests/test_sim_route.py checks the stepper
against the independent frequency-domain solution.
"""

from __future__ import annotations

import numpy as np
from numba import njit

KL = 4
KU = 4


@njit(cache=True)
def band_lu(ab: np.ndarray) -> np.ndarray:
    """In-place-style LU of a band matrix without pivoting; returns the factors (L below, U on/above)."""
    a = ab.copy()
    n = a.shape[1]
    for k in range(n):
        piv = a[KU, k]
        for i in range(k + 1, min(k + KL + 1, n)):
            lik = a[KU + i - k, k] / piv
            a[KU + i - k, k] = lik
            for j in range(k + 1, min(k + KU + 1, n)):
                a[KU + i - j, j] -= lik * a[KU + k - j, j]
    return a


@njit(cache=True)
def band_lu_solve(lu: np.ndarray, b: np.ndarray) -> None:
    """Solve (LU) x = b in place (b overwritten by x)."""
    n = lu.shape[1]
    for k in range(n):
        bk = b[k]
        for i in range(k + 1, min(k + KL + 1, n)):
            b[i] -= lu[KU + i - k, k] * bk
    for k in range(n - 1, -1, -1):
        s = b[k]
        for j in range(k + 1, min(k + KU + 1, n)):
            s -= lu[KU + k - j, j] * b[j]
        b[k] = s / lu[KU, k]


@njit(cache=True)
def newmark_block(u, vel, acc, lam, speed, accel, delta, cfa, dcf, gm, eik, dkf, kgm, gca, dgc,
                  lu, p, solve, e_t, b_static, dt, force, offset):
    """Newmark average-acceleration steps with the foundation interpolated per step.

    Per row i: C = (cfa + lam dcf) - 2 v gm, K = (eik + lam dkf) - v^2 kgm - v (gca + lam dgc) - alpha gm
    (band storage, the rail and wheel DOFs), r = b - C v~ - K u~, a0 = S^-1 r (S's LU),
    then the linear contacts (I + k_H Q) F = k_H (delta - e^T u~ - dt^2/4 e^T a0) via ``solve``,
    a = a0 + p F. Writes the measured wheel's force F_0 into force[offset + i].
    """
    n = u.shape[0]
    nw = p.shape[1]
    b1 = dt
    b2 = 0.25 * dt * dt
    hdt = 0.5 * dt
    ut = np.empty(n)
    vt = np.empty(n)
    r = np.empty(n)
    rhs = np.empty(nw)
    f = np.empty(nw)
    for s in range(len(speed)):
        v = speed[s]
        al = accel[s]
        lm = lam[s]
        for j in range(n):
            ut[j] = u[j] + b1 * vel[j] + b2 * acc[j]
            vt[j] = vel[j] + hdt * acc[j]
            r[j] = b_static[j]
        vv = v * v
        two_v = 2.0 * v
        for bi in range(KL + KU + 1):
            off = bi - KU  # row i = j + off
            j0 = max(0, -off)
            j1 = min(n, n - off)
            for j in range(j0, j1):
                c = cfa[bi, j] + lm * dcf[bi, j] - two_v * gm[bi, j]
                k = eik[bi, j] + lm * dkf[bi, j] - vv * kgm[bi, j] - v * (gca[bi, j] + lm * dgc[bi, j]) \
                    - al * gm[bi, j]
                r[j + off] -= c * vt[j] + k * ut[j]
        band_lu_solve(lu, r)  # r is a0 now
        for w in range(nw):
            s1 = 0.0
            s2 = 0.0
            for j in range(n):
                s1 += e_t[w, j] * ut[j]
                s2 += e_t[w, j] * r[j]
            rhs[w] = delta[s, w] - s1 - b2 * s2
        for w in range(nw):
            acc_f = 0.0
            for x in range(nw):
                acc_f += solve[w, x] * rhs[x]
            f[w] = acc_f
        for j in range(n):
            a = r[j]
            for w in range(nw):
                a += p[j, w] * f[w]
            acc[j] = a
            u[j] = ut[j] + b2 * a
            vel[j] = vt[j] + hdt * a
        force[offset + s] = f[0]
