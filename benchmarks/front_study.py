r"""Work-precision prototype study for the front-aware discretisation (issue 15).

Case (``_common.CHANNEL``): dry full-law channel, L = 50 mm, r = 0.25 mm,
a = 2.11 mm^2/MPa, water, 30 kPa inlet step at t = 0, sealed end, run until the exact
front is at 0.8 L.  PDE ``a p_t = (K(p) p_z)_z``, ``K = pi r^4 G(u) / (8 mu)``,
``u = a p / (pi r^2)``.  Exact reference: ``peelnet.reference.Similarity``.

Methods (cells N = 16 ... 256):

* ``uniform``  -- the current peelnet discretisation, whole ``peelnet.simulate`` call
  (uniform finite volumes, Kirchhoff face fluxes, contact gap 1e-13 m).  Front:
  ``res.front`` (the project's p^3 extrapolation through the last two wet cells).
* ``landau``   -- front-fixing map: the wet part [0, s(t)] mapped onto xi in [0, 1] with N
  uniform xi-cells; conservative ALE finite volumes (states: cell volumes, s, inflow Q).
* ``frontcell`` -- fixed uniform mesh; the wet cells are the mesh cells, the last one is a
  *front cell* [z_{k-1}, s] of width delta in [h/2, 3h/2) whose right face is the front
  unknown s; when delta reaches 3h/2 the front cell splits (an event: solve_ivp restarts).

Near-front model (both front methods).  With the velocity potential
``v(p) = int_0^p K(q) / (a q) dq`` the fluid velocity is ``U = q / A = -v_z``; for any
law with ``K ~ p^3`` as p -> 0 (the full law: ``v = (pi r^4 / (8 mu a)) H(u)``,
``H(u) = int_0^u G(w)/w dw ~ u^3/18``) v is smooth and linear in the distance d to the
front, while p ~ d^(1/3) is not.  The front cell stores the volume of the profile
``v = W d / delta`` (W = v at its inner face); its pressure at the centre is ``p(W/2)``.
Front condition: a dry front moves with the fluid, ``ds/dt = lim q/A = -v_z(s)``, taken
from the quadratic in d through v = 0 at the front, the front cell's centre value and the
neighbouring cell's value (``--front-fit linear``: ``W / delta``).

Both front methods use scipy ``solve_ivp`` (BDF, finite-difference Jacobian with its
sparsity pattern), rtol 1e-4 (steps, wall) and a tight rtol (spatial error); states are
volumes, so the mass balance is a linear invariant (exact to round-off).  Start: the
exact similarity profile (cell volumes) at ``t0`` -- landau at ``t0 = 1e-6 t_end``
(s0 = 1e-3 z_f), frontcell when the front is at 2 h (one full cell + a front cell of h).

Error (the project's): ``L1 = sum_i |p_i - pbar_i| h_i / (p0 z_f(t_end))`` over the
method's own cells at t_end (pbar: exact cell averages; cells beyond the method's front
are dry, p = 0, and any exact fluid beyond it counts too).  Front: ``|s_h - z_f| / L``.
Mass: ``|V(t_end) - V(t0) - Q| / V(t_end)``.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python benchmarks/front_study.py [--quick]

Writes ``benchmarks/results/front_study.json`` and ``front_study.png``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import numpy as np  # noqa: E402
from numpy.polynomial import chebyshev as C  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.sparse import lil_matrix  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import peelnet as pn  # noqa: E402
from peelnet.gap import G_u, I_u  # noqa: E402
from peelnet.reference import Similarity  # noqa: E402

from _common import CHANNEL, RESULTS, channel_case, footer, write  # noqa: E402

L, R, A, MU, P0 = (CHANNEL[k] for k in ("L", "r", "a", "mu", "p0"))
ALPHA = A / (math.pi * R * R)          # u = ALPHA p
KC = math.pi * R ** 4 / (8.0 * MU)     # K = KC G(u)
KV = KC / A                            # v = KV H(u)
UMAX = 0.6                             # fits cover u <= UMAX (the inlet: u = 0.32)


# ======================================================================================
# the law in the velocity-potential variable (Chebyshev fits, checked on construction)
# ======================================================================================
class Law:
    """``H(u) = int_0^u G(w)/w dw`` and ``zeta = (18 H)^(1/3)`` (~ u, analytic in u);
    ``u(zeta)``; the front-cell mean ``Ubar(omega) = int_0^1 u(omega y) 3 y^2 dy`` (the
    mean of u over a cell with v linear in distance, omega = zeta at its inner face) and
    its inverse. All smooth: fitted by Chebyshev series."""

    def __init__(self, deg=28):
        xg, wg = np.polynomial.legendre.leggauss(40)
        xg, wg = 0.5 * (xg + 1), 0.5 * wg

        def H(u):
            u = np.atleast_1d(u)
            g = G_u((u[:, None] * xg[None, :]).ravel()).reshape(u.size, xg.size)
            return (g / xg[None, :] * wg).sum(axis=1)

        self.H = H
        uu = 0.5 * UMAX * (1 - np.cos(np.linspace(0, np.pi, 600)))
        zz = np.cbrt(18.0 * H(uu))
        self.zmax = float(zz[-1])
        self._z_of_u = C.Chebyshev.fit(uu, np.r_[1.0, zz[1:] / uu[1:]], deg, domain=[0, UMAX])
        self._u_of_z = C.Chebyshev.fit(zz, uu, deg, domain=[0, self.zmax])
        err1 = np.max(np.abs(self._u_of_z(zz) - uu)) / UMAX
        yg, wy = np.polynomial.legendre.leggauss(24)
        yg, wy = 0.5 * (yg + 1), 0.5 * wy
        om = 0.5 * self.zmax * (1 - np.cos(np.linspace(0, np.pi, 600)))
        ub = (self._u_of_z(om[:, None] * yg[None, :]) * 3 * yg ** 2 * wy).sum(axis=1)
        self._ubar = C.Chebyshev.fit(om, ub, deg, domain=[0, self.zmax])
        self._om_of_ub = C.Chebyshev.fit(ub, om, deg, domain=[0, float(ub[-1])])
        err2 = np.max(np.abs(self._om_of_ub(ub) - om)) / self.zmax
        self.fit_errors = dict(u_of_zeta=float(err1), omega_of_ubar=float(err2))
        assert err1 < 1e-12 and err2 < 1e-12, self.fit_errors

    # pressures <-> potentials
    def zeta_of_p(self, p):
        u = ALPHA * np.asarray(p, float)
        return u * self._z_of_u(u)

    def v_of_p(self, p):
        return KV * self.zeta_of_p(p) ** 3 / 18.0

    def zeta_of_v(self, v):
        return np.cbrt(18.0 * np.maximum(v, 0.0) / KV)

    def p_of_zeta(self, z):
        return self._u_of_z(z) / ALPHA

    def phi(self, p):
        """Kirchhoff potential ``int_0^p K`` (Pa m^3/s... : q = -dphi/dz)."""
        return (KC / ALPHA) * I_u(ALPHA * np.maximum(np.asarray(p, float), 0.0))

    # the front cell (v linear in the distance d to the front)
    def omega_of_pbar(self, pbar):
        """``omega`` (zeta at the inner face) of a front cell of mean pressure ``pbar``."""
        return self._om_of_ub(ALPHA * np.maximum(pbar, 0.0))

    def mean_within(self, omega, x):
        """Mean pressure over the part ``d < x delta`` (0 < x <= 1) of a front cell."""
        return self._ubar(omega * np.cbrt(x)) / ALPHA


LAW = None


def law():
    global LAW
    if LAW is None:
        LAW = Law()
    return LAW


_YG, _WY = np.polynomial.legendre.leggauss(12)
_YG, _WY = 0.5 * (_YG + 1.0), 0.5 * _WY


class FrontFit:
    """Two-cell sub-cell reconstruction at a front: ``v(d) = b1 x + b2 x^2``,
    ``x = d / delta`` (d: distance to the front, delta: front-cell width), fitted so that
    the means of ``p(v)`` over the front cell ``[0, delta]`` and its neighbour
    ``[delta, delta + hn]`` equal their cell means (2 x 2 Newton, Gauss-Legendre in
    ``d = delta y^3`` on the front cell where p ~ d^(1/3)). Exact for any profile with v
    quadratic in d, so the front speed ``-v_z = b1 / delta`` is second order."""

    def __init__(self, lw):
        self.lw = lw
        self.b = None

    def _p_dp(self, v):
        """p(v) and dp/dv = a p / K."""
        z = self.lw.zeta_of_v(v)
        u = self.lw._u_of_z(z)
        g = G_u(np.maximum(u, 1e-300).ravel()).reshape(u.shape)
        return u / ALPHA, A * (u / ALPHA) / (KC * np.maximum(g, 1e-300))

    def _nodes(self, delta, hn):
        x1 = _YG ** 3                            # front cell, x = y^3, weight 3 y^2
        w1 = 3.0 * _YG ** 2 * _WY
        x2 = 1.0 + (hn / delta) * _YG            # neighbour, plain GL
        return x1, w1, x2, _WY

    def fit(self, pf, delta, pn, hn, linear_guess):
        x1, w1, x2, w2 = self._nodes(delta, hn)
        b = self.b if self.b is not None else np.array([linear_guess, 0.0])
        if not np.all(np.isfinite(b)) or b[0] <= 0:
            b = np.array([linear_guess, 0.0])
        for it in range(30):
            v1 = np.maximum(b[0] * x1 + b[1] * x1 * x1, 0.0)
            v2 = np.maximum(b[0] * x2 + b[1] * x2 * x2, 0.0)
            p1, d1 = self._p_dp(v1)
            p2, d2 = self._p_dp(v2)
            r = np.array([(p1 * w1).sum() - pf, (p2 * w2).sum() - pn])
            J = np.array([[(d1 * x1 * w1).sum(), (d1 * x1 * x1 * w1).sum()],
                          [(d2 * x2 * w2).sum(), (d2 * x2 * x2 * w2).sum()]])
            db = np.linalg.solve(J, -r)
            # keep v increasing away from the front on both cells
            lam = 1.0
            while lam > 1e-3:
                bt = b + lam * db
                xm = 1.0 + hn / delta
                if bt[0] > 0 and bt[0] + 2 * bt[1] * xm > 0:
                    break
                lam *= 0.5
            b = b + lam * db
            if np.all(np.abs(lam * db) <= 1e-13 * abs(b[0]) + 1e-300):
                break
        self.b = b
        return b

    def v(self, b, x):
        return np.maximum(b[0] * x + b[1] * x * x, 0.0)

    def p(self, b, x):
        return self.lw.p_of_zeta(self.lw.zeta_of_v(self.v(b, x)))

    def mean_within(self, b, X):
        """Mean pressure over ``0 < x < X`` (x = d / delta)."""
        x = X * _YG ** 3
        return float((self.p(b, x) * 3.0 * _YG ** 2 * _WY).sum())


def front_speed(v_c, d_c, v_n, d_n, fit):
    """``-v_z`` at the front from v = 0 there, ``v_c`` at distance ``d_c`` (front-cell
    centre) and ``v_n`` at ``d_n`` (neighbour centre): the quadratic through the three
    (``fit = "quadratic"``) or the front-cell line (``"linear"``)."""
    if fit == "linear" or v_n is None:
        return v_c / d_c
    return (v_c * d_n * d_n - v_n * d_c * d_c) / (d_c * d_n * (d_n - d_c))


# ======================================================================================
# exact reference and errors
# ======================================================================================
class Case:
    def __init__(self):
        self.ref = Similarity(P0, R, A, MU)
        self.t_end = float((0.8 * L / self.ref.eta_f) ** 2)
        self.zf = float(self.ref.front(self.t_end))

    def l1(self, edges, p, s_h=None, t=None):
        """L1 of cell values ``p`` on ``edges`` against exact cell averages; with the
        method's front ``s_h`` below the exact one, the exact fluid in [s_h, z_f] counts
        too (the method says p = 0 there)."""
        t = self.t_end if t is None else t
        pbar = self.ref.cell_average(edges, t, sub=32)
        err = float(np.sum(np.abs(p - pbar) * np.diff(edges)))
        zf = float(self.ref.front(t))
        top = edges[-1] if s_h is None else s_h
        if top < zf:
            e = np.linspace(top, zf, 65)
            err += float(np.sum(self.ref.cell_average(e, t, sub=32) * np.diff(e)))
        return err / (P0 * zf)

    def volumes(self, edges, t):
        """Exact volumes ``a int p`` of the cells ``edges`` at time ``t``."""
        return A * self.ref.cell_average(edges, t, sub=32) * np.diff(edges)


# ======================================================================================
# method 1: uniform mesh (peelnet)
# ======================================================================================
def run_uniform(case, n, rtol):
    net, _ = channel_case()
    t0 = time.perf_counter()
    res = pn.simulate(net, case.t_end, cells=n, rtol=rtol, save_at=[case.t_end])
    wall = time.perf_counter() - t0
    p = res.pressure("c")[-1]
    edges = np.linspace(0.0, L, n + 1)
    s_h = float(res.front("c")[-1])
    return dict(l1=case.l1(edges, p), front=s_h, front_err=abs(s_h - case.zf) / L,
                steps=int(res.stats["steps"]), wall=wall,
                mass_err=float(res.mass_balance_error()), rhs=int(res.stats["residuals"]))


# ======================================================================================
# method 2: front-fixing (Landau) map, conservative ALE finite volumes
# ======================================================================================
class Landau:
    """States ``y = [m_0 .. m_{N-1}, s, Q]``: volumes of the xi-cells, front, inflow.

    Cell i spans ``[Z_i, Z_{i+1}] s`` with fixed reference faces ``Z`` (uniform, or graded
    towards the front: ``1 - Z = psi(1 - eta)``, eta uniform, ``psi(y) = y^3 / (c + (1 - c)
    y^2)``, so that ``p ~ d^(1/3)`` is smooth in eta); cells move with the map (face
    velocity ``Z s'``), so ``dm_i/dt = F_{i-1/2} - F_{i+1/2}``, ``F = q - A Z s'`` (q:
    Kirchhoff flux between cell centres -- images of the eta-midpoints --, half cell at
    the inlet; at the front face F = 0: q = A s' there).  The last cell is a front cell
    (see the module docstring)."""

    def __init__(self, n, fit="twocell", grade=None, correct=True):
        self.n, self.fit, self.grade = n, fit, grade
        # centre value / cell mean of d^(1/3) in cell j (counted from the front): the
        # point values the Kirchhoff fluxes need, for cells j >= 3 (uniform xi only)
        j = np.arange(n, 0, -1, dtype=float)
        ratio = np.cbrt(j - 0.5) / (0.75 * (j ** (4 / 3) - (j - 1) ** (4 / 3)))
        self.ratio = ratio[:-2] if (correct and grade is None) else np.ones(max(n - 2, 0))
        self.law = law()
        self.ff = FrontFit(self.law)
        self.phi0 = float(self.law.phi(P0))
        eta = np.linspace(0.0, 1.0, n + 1)
        mid = 0.5 * (eta[1:] + eta[:-1])
        self.Z = 1.0 - self.psi(1.0 - eta)
        self.Zc = 1.0 - self.psi(1.0 - mid)
        self.dZ = np.diff(self.Z)
        self.xif = self.Z[1:-1]               # interior faces
        zc = self.Zc.copy()
        zc[-1] = 1.0 - 0.5 * self.dZ[-1]      # front cell: centre of its linear-v profile
        self.zc = zc
        self.dc = np.r_[zc[0], np.diff(zc)]   # centre distances of faces 0..N-1

    def psi(self, y):
        c = self.grade
        if c is None:
            return y
        return y ** 3 / (c + (1.0 - c) * y * y)

    def unpack(self, y):
        n = self.n
        s = y[n]
        w = s * self.dZ
        pbar = y[:n] / (A * w)
        om = self.law.omega_of_pbar(pbar[-1])
        return s, w, pbar, om

    def rhs(self, t, y):
        n, lw = self.n, self.law
        s, w, pbar, om = self.unpack(y)
        pc = pbar.copy()
        pc[:-2] *= self.ratio
        if self.fit == "twocell":
            ff = self.ff
            b = ff.fit(pbar[-1], w[-1], pbar[-2], w[-2], KV * om ** 3 / 18.0)
            sd = b[0] / w[-1]
            pc[-1] = ff.p(b, 0.5)
            pc[-2] = ff.p(b, 1.0 + 0.5 * w[-2] / w[-1])
            p_face = ff.p(b, 1.0)
        else:
            pc[-1] = lw.p_of_zeta(om / np.cbrt(2.0))      # front-cell centre (v = W/2)
            v_c = KV * (om / np.cbrt(2.0)) ** 3 / 18.0
            v_n = float(lw.v_of_p(pc[-2])) if n > 1 else None
            sd = front_speed(v_c, 0.5 * w[-1], v_n, s * (1.0 - self.zc[-2]), self.fit)
            p_face = lw.p_of_zeta(om)                      # v = W at the inner face
        ph = lw.phi(pc)
        q = np.empty(n + 1)
        d = s * self.dc
        q[0] = (self.phi0 - ph[0]) / d[0]
        q[1:n] = (ph[:-1] - ph[1:]) / d[1:]
        q[n] = 0.0
        # face areas: linear interpolation between centres, the front cell's own face value
        zf, zc = self.xif, self.zc
        lam = (zf - zc[:-1]) / (zc[1:] - zc[:-1])
        af = A * ((1 - lam) * pc[:-1] + lam * pc[1:])
        af[-1] = A * p_face
        F = q.copy()
        F[1:n] -= af * self.xif * sd
        dy = np.empty(n + 2)
        dy[:n] = F[:-1] - F[1:]
        dy[n] = sd
        dy[n + 1] = q[0]
        return dy

    def sparsity(self):
        n = self.n
        S = lil_matrix((n + 2, n + 2))
        for i in range(n):
            for j in (i - 1, i, i + 1, n - 2, n - 1, n):
                if 0 <= j < n + 2:
                    S[i, j] = 1
        S[n, [max(n - 2, 0), n - 1, n]] = 1
        S[n + 1, [0, n - 1, n]] = 1
        return S.tocsr()

    def y0(self, case, t0):
        s0 = float(case.ref.front(t0))
        m = case.volumes(s0 * self.Z, t0)
        return np.r_[m, s0, 0.0]

    def run(self, case, rtol, t0_rel=1e-6, method="BDF"):
        t0 = t0_rel * case.t_end
        y0 = self.y0(case, t0)
        n = self.n
        atol = np.r_[rtol * A * P0 * L * self.dZ, rtol * L, rtol * A * P0 * L]
        w0 = time.perf_counter()
        sol = solve(self.rhs, (t0, case.t_end), y0, method=method, rtol=rtol, atol=atol,
                    jac_sparsity=self.sparsity(), t_eval=[case.t_end])
        wall = time.perf_counter() - w0
        if not sol.success:
            raise RuntimeError(sol.message)
        y = sol.y[:, -1]
        s, w, pbar, _ = self.unpack(y)
        edges = s * self.Z
        vol, vol0 = y[:n].sum(), y0[:n].sum()
        return dict(l1=case.l1(edges, pbar, s_h=s), front=float(s),
                    front_err=abs(s - case.zf) / L, steps=int(sol.n_steps), wall=wall,
                    mass_err=float(abs(vol - vol0 - y[n + 1]) / vol), rhs=int(sol.nfev),
                    jac=int(sol.njev), lu=int(sol.nlu), t0=t0,
                    min_cell=float(w.min()), max_cell=float(w.max()))


def _patch_step_counter():
    from scipy.integrate._ivp import base

    orig = base.OdeSolver.step
    if getattr(orig, "_counted", False):
        return

    def step(self):
        msg = orig(self)
        self._n_steps = getattr(self, "_n_steps", 0) + (self.status != "failed")
        _patch_step_counter.last = self._n_steps
        return msg

    step._counted = True
    base.OdeSolver.step = step


def solve(fun, t_span, y0, **kw):
    _patch_step_counter.last = 0
    sol = solve_ivp(fun, t_span, y0, **kw)
    sol.n_steps = _patch_step_counter.last
    return sol


# ======================================================================================
# method 3: fixed uniform mesh with a front cell (sub-cell front unknown)
# ======================================================================================
class FrontCell:
    """Fixed mesh of width ``h = L/N``; wet cells ``0 .. k-2`` full, cell ``k-1`` the
    front cell ``[(k-1) h, s]`` of width ``delta`` in [h/2, 3h/2).  States
    ``[m_0 .. m_{k-1}, s, Q]``; the front cell's left face is fixed, its right face is the
    front (F = 0 there).  When delta reaches 3h/2 the front cell splits into a full cell
    and a front cell of h/2 (volumes from the front-cell profile: exact mass), and the
    integrator restarts with the last step size."""

    def __init__(self, n, fit="twocell"):
        self.n, self.fit = n, fit
        self.h = L / n
        self.law = law()
        self.phi0 = float(self.law.phi(P0))
        self.ff = FrontFit(self.law)

    def model(self, y):
        """Front-cell reconstruction of state ``y``: ``(k, delta, b)`` (b: FrontFit
        coefficients, or the linear model's ``[W, 0]``)."""
        k = y.size - 2
        h = self.h
        delta = y[k] - (k - 1) * h
        pf = y[k - 1] / (A * delta)
        W = KV * float(self.law.omega_of_pbar(pf)) ** 3 / 18.0
        if self.fit == "twocell" and k > 1:
            return k, delta, self.ff.fit(pf, delta, y[k - 2] / (A * h), h, W)
        return k, delta, np.array([W, 0.0])
        self.phi0 = float(self.law.phi(P0))

    def rhs(self, t, y):
        k = y.size - 2
        h, lw = self.h, self.law
        s = y[k]
        delta = s - (k - 1) * h
        p = y[:k] / (A * h)
        if self.fit == "twocell" and k > 1:
            _, _, b = self.model(y)
            sd = b[0] / delta
            p[k - 1] = self.ff.p(b, 0.5)
            p[k - 2] = self.ff.p(b, 1.0 + 0.5 * h / delta)
        else:
            pf = y[k - 1] / (A * delta)
            om = lw.omega_of_pbar(pf)
            zc = om / np.cbrt(2.0)
            p[k - 1] = lw.p_of_zeta(zc)
            v_c = KV * zc ** 3 / 18.0
            v_n = float(lw.v_of_p(p[k - 2])) if k > 1 else None
            sd = front_speed(v_c, 0.5 * delta, v_n, delta + 0.5 * h, self.fit)
        ph = lw.phi(p)
        d = np.full(k, h)                     # centre-to-centre distances of faces 0..k-1
        d[0] = 0.5 * (h if k > 1 else delta)
        if k > 1:
            d[k - 1] = 0.5 * (h + delta)
        q = np.empty(k + 1)
        q[0] = (self.phi0 - ph[0]) / d[0]
        q[1:k] = (ph[:-1] - ph[1:]) / d[1:]
        q[k] = 0.0
        dy = np.empty(k + 2)
        dy[:k] = q[:-1] - q[1:]
        dy[k] = sd
        dy[k + 1] = q[0]
        return dy

    def sparsity(self, k):
        S = lil_matrix((k + 2, k + 2))
        for i in range(k):
            for j in (i - 1, i, i + 1, k - 2, k - 1, k):
                if 0 <= j < k + 1 and abs(j - i) <= 3 or j == k:
                    S[i, j] = 1
        S[k, [max(k - 2, 0), k - 1, k]] = 1
        S[k + 1, [0, k - 1, k]] = 1
        return S.tocsr()

    def split(self, y):
        """Front cell of width 3h/2 -> full cell + front cell of h/2 (same profile)."""
        k, delta, b = self.model(y)
        h = self.h
        s = y[k]
        x = 0.5 * h / delta
        m_front = A * x * delta * self.ff.mean_within(b, x)
        self.ff.b = None
        return np.r_[y[:k - 1], y[k - 1] - m_front, m_front, s, y[k + 1]]

    def cells(self, y):
        """Mean pressures of the fixed mesh cells (front cell's volume shared between
        the mesh cells it covers with its profile) and the front."""
        k, delta, b = self.model(y)
        h, n = self.h, self.n
        s = y[k]
        p = np.zeros(n)
        p[:k - 1] = y[:k - 1] / (A * h)
        if delta <= h:
            p[k - 1] = y[k - 1] / (A * h)
        else:
            x = (delta - h) / delta
            m_out = A * x * delta * self.ff.mean_within(b, x)
            p[k - 1] = (y[k - 1] - m_out) / (A * h)
            if k < n:
                p[k] = m_out / (A * h)
        return p, s

    def run(self, case, rtol, start_cells=2, method="BDF"):
        h, n = self.h, self.n
        s0 = start_cells * h
        t0 = float((s0 / case.ref.eta_f) ** 2)
        edges = np.r_[np.arange(start_cells) * h, s0]
        y = np.r_[case.volumes(edges, t0), s0, 0.0]
        vol0 = y[:-2].sum()
        t, steps, nfev, njev, nlu, restarts = t0, 0, 0, 0, 0, 0
        first = None
        w0 = time.perf_counter()
        while True:
            k = y.size - 2

            def ev(t, yy, k=k):
                return yy[k] - (k - 1) * h - 1.5 * h
            ev.terminal, ev.direction = True, 1
            atol = np.r_[np.full(k, rtol * A * P0 * h), rtol * L, rtol * A * P0 * L]
            kw = dict(first_step=first) if first else {}
            sol = solve(self.rhs, (t, case.t_end), y, method=method, rtol=rtol, atol=atol,
                        jac_sparsity=self.sparsity(k), events=ev if k < n else None, **kw)
            if not sol.success:
                raise RuntimeError(sol.message)
            steps += sol.n_steps
            nfev += sol.nfev
            njev += sol.njev
            nlu += sol.nlu
            if sol.status == 1:                 # split event
                t = float(sol.t_events[0][0])
                y = self.split(sol.y_events[0][0])
                first = max(float(np.diff(sol.t[-2:])[0]) if sol.t.size > 1 else 0, 1e-12)
                first = min(first, case.t_end - t) if case.t_end > t else None
                restarts += 1
                continue
            y = sol.y[:, -1]
            break
        wall = time.perf_counter() - w0
        p, s = self.cells(y)
        edges = np.linspace(0.0, L, n + 1)
        vol = y[:-2].sum()
        return dict(l1=case.l1(edges, p, s_h=s), front=float(s),
                    front_err=abs(s - case.zf) / L, steps=steps, wall=wall,
                    mass_err=float(abs(vol - vol0 - y[-1]) / vol), rhs=nfev, jac=njev,
                    lu=nlu, restarts=restarts, t0=t0)


# ======================================================================================
# driver
# ======================================================================================
def orders(ns, errs):
    return [float(math.log(errs[i] / errs[i + 1]) / math.log(ns[i + 1] / ns[i]))
            for i in range(len(ns) - 1)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="cells 16..64, fewer variants")
    ap.add_argument("--tight", type=float, default=1e-8, help="rtol of the spatial-error runs")
    args = ap.parse_args(argv)
    _patch_step_counter()
    ns = [16, 32, 64] if args.quick else [16, 32, 64, 128, 256]
    case = Case()
    lw = law()
    log = print
    log(f"t_end = {case.t_end:.6f} s, z_f = {case.zf * 1e3:.4f} mm, fits {lw.fit_errors}")

    methods = {
        "uniform": lambda n, rtol: run_uniform(case, n, rtol),
        "landau": lambda n, rtol: Landau(n).run(case, rtol),
        "frontcell": lambda n, rtol: FrontCell(n).run(case, rtol),
    }
    variants = {} if args.quick else {
        "landau (no point-value correction)":
            lambda n, rtol: Landau(n, correct=False).run(case, rtol),
        "landau (1-cell linear front model)":
            lambda n, rtol: Landau(n, fit="linear", correct=False).run(case, rtol),
        "landau (graded xi mesh c=0.3, 1-cell model)":
            lambda n, rtol: Landau(n, fit="linear", grade=0.3).run(case, rtol),
        "landau (t0 = 1e-3 t_end)": lambda n, rtol: Landau(n).run(case, rtol, t0_rel=1e-3),
    }
    # the spatial-error rtol per method (frontcell: its Python split/restart loop is
    # slow at 1e-8 and its error, 1e-4..1e-3, is spatial already at 1e-7)
    tight = {name: (min(1e-7, args.tight * 10) if name == "frontcell" else args.tight)
             for name in {**methods, **variants}}
    rows = []
    for name, f in {**methods, **variants}.items():
        f(16, 1e-4)                                 # warm-up (compile, caches)
        rtols = (1e-4, 1e-6, tight[name]) if name in ("uniform", "landau") else (
            1e-4, tight[name])
        for n in ns:
            for rtol in rtols:
                try:
                    r = f(n, rtol)
                except Exception as e:              # noqa: BLE001 -- a failure is a result
                    rows.append(dict(method=name, cells=n, rtol=rtol, failed=repr(e)[:200]))
                    log(f"{name:30s} N={n:4d} rtol={rtol:.0e} FAILED {e!r}"[:160])
                    continue
                rows.append(dict(method=name, cells=n, rtol=rtol, **r))
                log(f"{name:30s} N={n:4d} rtol={rtol:.0e} L1={r['l1']:.3e} "
                    f"front={r['front_err']:.2e} steps={r['steps']:5d} "
                    f"wall={r['wall'] * 1e3:8.1f} ms mass={r['mass_err']:.1e}", flush=True)

    def pick(name, n, rtol):
        for r in rows:
            if r["method"] == name and r["cells"] == n and r["rtol"] == rtol and "l1" in r:
                return r
        return None

    summary = {}
    for name in {**methods, **variants}:
        tr = [pick(name, n, tight[name]) for n in ns]
        loose = [pick(name, n, 1e-4) for n in ns]
        if any(r is None for r in tr + loose):
            continue
        l1 = [r["l1"] for r in tr]
        summary[name] = dict(
            cells=ns, tight_rtol=tight[name], l1=l1, order=orders(ns, l1),
            order_16_64=float(math.log(l1[0] / l1[2]) / math.log(4)),
            front_err=[float(r["front_err"]) for r in tr],
            l1_rtol1e4=[r["l1"] for r in loose],
            front_err_rtol1e4=[float(r["front_err"]) for r in loose],
            steps_rtol1e4=[r["steps"] for r in loose],
            wall_rtol1e4=[r["wall"] for r in loose],
            mass_err_rtol1e4=[r["mass_err"] for r in loose],
            steps_tight=[r["steps"] for r in tr], wall_tight=[r["wall"] for r in tr],
            mass_err_tight=[r["mass_err"] for r in tr])
        s = summary[name]
        log(f"\n{name}: L1 {['%.2e' % x for x in l1]} order {['%.2f' % x for x in s['order']]}"
            f" (16-64: {s['order_16_64']:.2f}) front {['%.1e' % x for x in s['front_err']]}"
            f" steps@1e-4 {s['steps_rtol1e4']}")

    targets = {}
    for name, s in summary.items():
        if len(s["cells"]) < 5:
            continue
        targets[name] = dict(
            l1_32_le_2e4=bool(s["l1"][1] <= 2e-4), l1_64_le_5e5=bool(s["l1"][2] <= 5e-5),
            order_16_64_ge_1p8=bool(s["order_16_64"] >= 1.8),
            front_32_le_1e4=bool(s["front_err"][1] <= 1e-4),
            steps_256_over_32=float(s["steps_rtol1e4"][4] / s["steps_rtol1e4"][1]),
            steps_ratio_le_1p5=bool(s["steps_rtol1e4"][4] / s["steps_rtol1e4"][1] <= 1.5))
    payload = dict(
        case=dict(CHANNEL, t_end=case.t_end, z_f=case.zf, eta_f=case.ref.eta_f),
        command="python benchmarks/front_study.py" + (" --quick" if args.quick else ""),
        tight_rtol=tight, fit_errors=lw.fit_errors, rows=rows, summary=summary,
        targets=targets, load=list(os.getloadavg()),
        threads={k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")})
    path = write("front_study", payload)
    log(f"wrote {path}")
    plot(summary, footer())


def plot(summary, foot):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.3))
    for name, s in summary.items():
        ls = "--" if "(" in name else "-"
        a1.loglog(s["cells"], s["l1"], "o" + ls, label=name, ms=4)
        a2.loglog(s["cells"], s["steps_rtol1e4"], "o" + ls, label=name, ms=4)
    n = np.array([16, 256])
    a1.loglog(n, 4e-3 * (n / 16.0) ** -2, "k:", lw=0.8, label="order 2")
    a1.plot([32, 64], [2e-4, 5e-5], "rx", ms=9, label="issue 15 targets")
    a1.set_xlabel("cells N")
    a1.set_ylabel("L1 error / (p0 z_f)  (tight rtol)")
    a1.set_title("spatial error, dry full-law channel at z_f = 0.8 L")
    a2.set_xlabel("cells N")
    a2.set_ylabel("accepted steps at rtol 1e-4")
    a2.set_title("steps (uniform: peelnet BDF; others: scipy BDF)")
    for a in (a1, a2):
        a.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=7)
    fig.text(0.01, 0.005, foot, fontsize=6)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(RESULTS / "front_study.png", dpi=120)


if __name__ == "__main__":
    main()
