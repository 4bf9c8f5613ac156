"""scipy peers: the same finite-volume discretisation, solved with ``solve_ivp``.

A single channel, cell-centred, Kirchhoff face fluxes ``(Phi(p_L) - Phi(p_R))/d``, a
prescribed inlet pressure and a sealed end, written as the ODE
``dp_i/dt = F_i(p) / (w_i dA/dp(p_i))``. The right-hand side and its exact tridiagonal
Jacobian are compiled with numba (the fastest a scipy user could give it), using the
same gap law as peelnet. LSODA gets the Jacobian in banded form (``lband = uband = 1``);
BDF gets it as a sparse matrix plus ``jac_sparsity``.
"""

from __future__ import annotations

import time

import numba
import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_ivp

from peelnet.gap import GapLaw, law_eval


@numba.njit(cache=True)
def _fv(p, p_in, w, d, U0, alpha, Uc, Jc, Ic, kc, pir2, F, c, dFd, dFl, dFu, dc):
    n = p.size
    kphi = kc / alpha
    J = np.empty(n)
    G = np.empty(n)
    for i in range(n):
        r = law_eval(p[i], 0.0, U0, alpha, 0.0, Uc, Jc, Ic, False)
        J[i] = r[4]
        G[i] = r[3]
        c[i] = w[i] * pir2 * r[1]
        X = U0 + alpha * p[i]
        if X >= Uc:
            dc[i] = 0.0
        else:
            q = 2.0 * Uc - X
            dc[i] = w[i] * pir2 * alpha * alpha * 2.0 * Uc * Uc / (q * q * q)
    r0 = law_eval(p_in, 0.0, U0, alpha, 0.0, Uc, Jc, Ic, False)
    for i in range(n):
        F[i] = 0.0
        dFd[i] = 0.0
        dFl[i] = 0.0
        dFu[i] = 0.0
    # inlet face
    q = kphi * (r0[4] - J[0]) / d[0]
    F[0] += q
    dFd[0] -= kc * G[0] / d[0]
    for i in range(1, n):
        q = kphi * (J[i - 1] - J[i]) / d[i]
        F[i - 1] -= q
        F[i] += q
        dFd[i - 1] -= kc * G[i - 1] / d[i]
        dFu[i - 1] += kc * G[i] / d[i]
        dFl[i] += kc * G[i - 1] / d[i]
        dFd[i] -= kc * G[i] / d[i]


class ChannelODE:
    """The single-channel finite-volume ODE (inlet pressure ``p_in``, sealed end)."""

    def __init__(self, n, length, radius, compliance, viscosity, p_in, contact_gap):
        law = GapLaw(radius, compliance, viscosity, 0.0, contact_gap)
        self.consts = law.constants()[:7]
        self.n = n
        self.w = np.full(n, length / n)
        self.d = np.concatenate([[0.5 * self.w[0]], 0.5 * (self.w[1:] + self.w[:-1])])
        self.p_in = p_in
        self.buf = [np.zeros(n) for _ in range(7)]
        self.nfev = 0
        self.njev = 0

    def _eval(self, p):
        F, c, dFd, dFl, dFu, dc, _ = self.buf
        _fv(np.ascontiguousarray(p), self.p_in, self.w, self.d, *self.consts, F, c, dFd, dFl,
            dFu, dc)
        return F, c, dFd, dFl, dFu, dc

    def rhs(self, t, p):
        self.nfev += 1
        F, c, *_ = self._eval(p)
        return F / c

    def _jac_diagonals(self, p):
        self.njev += 1
        F, c, dFd, dFl, dFu, dc = self._eval(p)
        diag = dFd / c - F * dc / (c * c)
        upper = dFu[:-1] / c[:-1]       # d f_i / d p_{i+1}
        lower = dFl[1:] / c[1:]         # d f_i / d p_{i-1}
        return diag, upper, lower

    def jac_banded(self, t, p):
        diag, upper, lower = self._jac_diagonals(p)
        out = np.zeros((3, self.n))
        out[0, 1:] = upper              # jac_packed[uband + i - j, j], uband = 1
        out[1] = diag
        out[2, :-1] = lower
        return out

    def jac_sparse(self, t, p):
        diag, upper, lower = self._jac_diagonals(p)
        return sp.diags([lower, diag, upper], [-1, 0, 1], format="csc")

    def sparsity(self):
        return sp.diags([np.ones(self.n - 1), np.ones(self.n), np.ones(self.n - 1)],
                        [-1, 0, 1], format="csc")


def solve_peer(ode: ChannelODE, t_end, method, rtol, atol, time_limit=None):
    """Run one peer configuration; returns (final pressures, wall time, stats)."""
    p0 = np.zeros(ode.n)
    kw = dict(rtol=rtol, atol=atol, t_eval=[t_end])
    if method == "LSODA":
        kw.update(jac=ode.jac_banded, lband=1, uband=1)
    elif method == "BDF":
        kw.update(jac=ode.jac_sparse, jac_sparsity=ode.sparsity())
    else:
        raise ValueError(method)
    t0 = time.perf_counter()
    sol = solve_ivp(ode.rhs, (0.0, t_end), p0, method=method, **kw)
    wall = time.perf_counter() - t0
    return sol.y[:, -1], wall, {"nfev": int(sol.nfev), "njev": int(sol.njev),
                                 "nlu": int(getattr(sol, "nlu", 0)), "success": bool(sol.success),
                                 "message": sol.message}


class ChannelODENumpy(ChannelODE):
    """The same ODE with a numpy right-hand side that calls peelnet's compiled,
    vectorised gap law (how one would usually write it for scipy); the Jacobian is left
    to the solver's finite differences (LSODA: banded, BDF: ``jac_sparsity``)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        from peelnet.gap import _vec_law

        self._vec = _vec_law
        self._bufs = [np.empty(self.n + 1) for _ in range(5)]

    def rhs(self, t, p):
        self.nfev += 1
        U0, alpha, Uc, Jc, Ic, kc, pir2 = self.consts
        pp, u, dudp, g, J = self._bufs
        pp[0] = self.p_in
        pp[1:] = p
        self._vec(pp, np.zeros(self.n + 1), U0, alpha, 0.0, Uc, Jc, Ic, False, u, dudp, g, J)
        q = kc / alpha * (J[:-1] - J[1:]) / self.d          # into cell i through its left face
        F = q.copy()
        F[:-1] -= q[1:]
        return F / (self.w * pir2 * dudp[1:])


def solve_peer_fd(ode, t_end, method, rtol, atol):
    """Peer with finite-difference Jacobians (banded for LSODA, sparse for BDF)."""
    p0 = np.zeros(ode.n)
    kw = dict(rtol=rtol, atol=atol, t_eval=[t_end])
    if method == "LSODA":
        kw.update(lband=1, uband=1)
    else:
        kw.update(jac_sparsity=ode.sparsity())
    t0 = time.perf_counter()
    sol = solve_ivp(ode.rhs, (0.0, t_end), p0, method=method, **kw)
    wall = time.perf_counter() - t0
    return sol.y[:, -1], wall, {"nfev": int(sol.nfev), "njev": int(sol.njev),
                                 "nlu": int(getattr(sol, "nlu", 0)), "success": bool(sol.success),
                                 "message": sol.message}
