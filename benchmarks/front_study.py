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

Round 2 (``LandauV``, ``MultiFit``, ``StepCase``):

* ``landau-v`` -- the Landau map above with the interior face flux written in the
  velocity potential, ``q = a p(v_f) (v_i - v_{i+1}) / dz``, ``v_f`` linear between the
  cell centres and the ALE face area ``a p(v_f)`` (v is smooth, linear at the front;
  the Kirchhoff difference of ``Phi ~ d^(4/3)`` is not), centre values from the cell means
  by the ``p ~ d^(1/3)`` factor, the two-cell front fit (its inner face flux taken from
  the fit itself, ``q = a p v_d``), ``ds/dt = b_1 / w_f``.  Ablations, one switch each
  (``LandauV`` options): Kirchhoff interior flux; no mean-to-centre correction; an exact
  per-cell inversion ``mean p(v_c + g t) = pbar`` (``points="vmean"``); 1-cell linear
  front model; 3-cell cubic fit; 3-cell least-squares quadratic; the last 3 xi-cells
  geometrically graded (x0.6).  Tight rtol 1e-10 (``--tight-v``): at 1e-8 the time error
  floors the L1 at ~1.5e-7 from 128 cells on.
* Case 2, *stepped inlet* (not steady in xi): the same channel, 30 kPa stepped to 60 kPa
  at t_end/3 (front at 0.46 L), run until the front is at 0.8 L.  Reference: landau-v at
  ``--step-ref`` cells (512) at rtol 1e-10, checked against itself at half the cells and
  against peelnet's uniform mesh at 2048 cells (rtol 1e-8, compared on the reference's
  cells); cell averages of the reference on a coarser mesh from a PCHIP of its cumulative
  volume (error 3e-8 at 32-64 cells, measured on case 1).  Uniform mesh vs landau-v.
* Case 3, *exact tree* (``TreeCase``, ``TreeV``; thin law): a parent (r, a, L/3) splitting
  into two children (r/2, a/2, 2L/3), run until the path front is at 0.8 L, parent +
  child cells 8 + 16 (+ 16), 16 + 32, 32 + 64.  Parent phase: landau-v on the parent until
  its front reaches the junction (event).  Nucleation rule: the parent's cells freeze as a
  fixed mesh; each child gets a front at ``eps`` x (a parent cell) (default 1e-2; 1e-4 and
  0.1 as variants) holding ``v = g d`` with the parent's front speed g, its volume taken
  from the parent's last cell.  Then one composite path: fixed parent cells + mapped child
  cells, the same v-flux across the junction, 2-cell front fit in the child.  The two
  children are simulated as one branch with twice a child's area and flux (exact for the
  symmetric tree).  Against peelnet's uniform mesh on the real three-channel network.
* The exact cell averages now integrate each cell clipped at the exact front in
  ``u = (z_f - z)^(1/3)`` (1e-11); the first study's plain 32-point Gauss-Legendre was off
  by up to 7e-6 in L1 with the front inside a cell (so its figures moved by <= that).
  ``UMAX`` is 0.8 (60 kPa: u = 0.64); the fits still check to 1e-14; ``law(thin=True)``
  is the thin-gap law; arguments of the fits are clipped to their domains (only
  out-of-range Newton iterates reach the clip, which had overflowed before).

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python benchmarks/front_study.py [--quick]
        [--tight 1e-8] [--tight-v 1e-10] [--no-step] [--step-ref 512] [--no-tree]

``--quick`` (~1.5 min): cells 16..64, methods uniform / landau / frontcell / landau-v, the
step case with a 128-cell reference and no uniform check, the tree at 8 + 16 cells only.
Full run ~6 min.
Writes ``benchmarks/results/front_study.json`` (the command is recorded in it) and
``front_study.png``.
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
UMAX = 0.8                             # fits cover u <= UMAX (inlet: u = 0.32; 60 kPa: 0.64)


# ======================================================================================
# the law in the velocity-potential variable (Chebyshev fits, checked on construction)
# ======================================================================================
class Law:
    """``H(u) = int_0^u G(w)/w dw`` and ``zeta = (18 H)^(1/3)`` (~ u, analytic in u);
    ``u(zeta)``; the front-cell mean ``Ubar(omega) = int_0^1 u(omega y) 3 y^2 dy`` (the
    mean of u over a cell with v linear in distance, omega = zeta at its inner face) and
    its inverse. All smooth: fitted by Chebyshev series."""

    def __init__(self, deg=28, thin=False):
        # thin=True: the thin-gap law G = u^3/6 (H = u^3/18, zeta = u exactly)
        self.thin = thin
        self.G = (lambda u: np.asarray(u, float) ** 3 / 6.0) if thin else G_u
        G = self.G
        xg, wg = np.polynomial.legendre.leggauss(40)
        xg, wg = 0.5 * (xg + 1), 0.5 * wg

        def H(u):
            u = np.atleast_1d(u)
            g = G((u[:, None] * xg[None, :]).ravel()).reshape(u.size, xg.size)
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
        self.ubmax = float(ub[-1])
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
        # clipped to the fit's domain (only out-of-range Newton iterates reach the clip)
        return self._u_of_z(np.clip(z, 0.0, self.zmax)) / ALPHA

    def phi(self, p):
        """Kirchhoff potential ``int_0^p K`` (Pa m^3/s... : q = -dphi/dz)."""
        u = ALPHA * np.maximum(np.asarray(p, float), 0.0)
        return (KC / ALPHA) * (u ** 4 / 24.0 if self.thin else I_u(u))

    # the front cell (v linear in the distance d to the front)
    def omega_of_pbar(self, pbar):
        """``omega`` (zeta at the inner face) of a front cell of mean pressure ``pbar``."""
        return self._om_of_ub(np.clip(ALPHA * np.asarray(pbar, float), 0.0, self.ubmax))

    def mean_within(self, omega, x):
        """Mean pressure over the part ``d < x delta`` (0 < x <= 1) of a front cell."""
        return self._ubar(omega * np.cbrt(x)) / ALPHA


LAW = {}


def law(thin=False):
    if thin not in LAW:
        LAW[thin] = Law(thin=thin)
    return LAW[thin]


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
        u = self.lw._u_of_z(np.clip(z, 0.0, self.lw.zmax))
        g = self.lw.G(np.maximum(u, 1e-300).ravel()).reshape(u.shape)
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

    def cell_average(self, edges, t, nq=48):
        """Exact cell averages, accurate to ~1e-11 (round 2; the first study used plain
        32-point Gauss-Legendre, whose error with the front inside a cell is up to 7e-6
        of the L1 norm): each cell is clipped at the exact front and integrated in
        ``u = (z_f - z)^(1/3)``, in which ``p ~ u`` is smooth."""
        x, wq = np.polynomial.legendre.leggauss(nq)
        x, wq = 0.5 * (x + 1.0), 0.5 * wq
        e = np.asarray(edges, float)
        zf = float(self.ref.front(t))
        a, b = np.minimum(e[:-1], zf), np.minimum(e[1:], zf)
        u1, u2 = np.cbrt(zf - a), np.cbrt(zf - b)
        u = u2[:, None] + (u1 - u2)[:, None] * x[None, :]
        z = np.clip(zf - u ** 3, 0.0, zf)
        integ = (self.ref.pressure(z, t) * 3.0 * u ** 2 * wq[None, :]).sum(axis=1) * (u1 - u2)
        return integ / np.diff(e)

    def l1(self, edges, p, s_h=None, t=None):
        """L1 of cell values ``p`` on ``edges`` against exact cell averages; with the
        method's front ``s_h`` below the exact one, the exact fluid in [s_h, z_f] counts
        too (the method says p = 0 there)."""
        t = self.t_end if t is None else t
        pbar = self.cell_average(edges, t)
        err = float(np.sum(np.abs(p - pbar) * np.diff(edges)))
        zf = float(self.ref.front(t))
        top = edges[-1] if s_h is None else s_h
        if top < zf:
            e = np.array([top, zf])
            err += float(np.sum(self.cell_average(e, t) * np.diff(e)))
        return err / (P0 * zf)

    def volumes(self, edges, t):
        """Exact volumes ``a int p`` of the cells ``edges`` at time ``t``."""
        return A * self.cell_average(edges, t) * np.diff(edges)


# ======================================================================================
# method 1: uniform mesh (peelnet)
# ======================================================================================
def run_uniform(case, n, rtol, p2=None):
    net, _ = channel_case()
    if p2 is not None:                    # the step case: rebuild with a Step schedule
        c = CHANNEL
        net = pn.Network(viscosity=c["mu"], contact_gap=c["contact_gap"])
        net.add_inlet("in", pressure=pn.Step(case.t1, p2, initial=c["p0"]))
        net.add_junction("end")
        net.add_channel("c", "in", "end", length=c["L"], radius=c["r"], compliance=c["a"])
    t0 = time.perf_counter()
    res = pn.simulate(net, case.t_end, cells=n, rtol=rtol, save_at=[case.t_end])
    wall = time.perf_counter() - t0
    p = res.pressure("c")[-1]
    edges = np.linspace(0.0, L, n + 1)
    s_h = float(res.front("c")[-1])
    return dict(l1=case.l1(edges, p), front=s_h, front_err=abs(s_h - case.zf) / L,
                steps=int(res.stats["steps"]), wall=wall,
                mass_err=float(res.mass_balance_error()), rhs=int(res.stats["residuals"]),
                _p=p)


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


# ======================================================================================
# method 2b (round 2): Landau map with the flux in the velocity potential
# ======================================================================================
class MultiFit:
    """K-cell front reconstruction ``v(x) = sum_{k=1..P} b_k x^k`` (``x = d / w_f``, d the
    distance to the front, w_f the front-cell width) matched to the means of ``p(v)``
    over the last K cells: exactly (Newton) when P == K, by Gauss-Newton least squares on
    the relative residuals when P < K. Means are exact for the model (Gauss-Legendre in
    ``d = w_f y^3`` on the front cell, where p ~ d^(1/3); plain GL on the others)."""

    def __init__(self, lw, K, P, nq=12):
        self.lw, self.K, self.P = lw, K, P
        yg, wy = np.polynomial.legendre.leggauss(nq)
        self.yg, self.wy = 0.5 * (yg + 1.0), 0.5 * wy
        self.b = None
        self.ff = FrontFit(lw)                # p(v), dp/dv
        self.cond = 0.0

    def nodes(self, X):
        yg, wy = self.yg, self.wy
        xs = [X[1] * yg ** 3]
        ws = [3.0 * yg ** 2 * wy]
        for k in range(1, self.K):
            xs.append(X[k] + (X[k + 1] - X[k]) * yg)
            ws.append(wy)
        return np.array(xs), np.array(ws)

    def v(self, b, x):
        return np.maximum(sum(b[k] * x ** (k + 1) for k in range(b.size)), 0.0)

    def dv(self, b, x):
        return sum((k + 1) * b[k] * x ** k for k in range(b.size))

    def p(self, b, x):
        return self.lw.p_of_zeta(self.lw.zeta_of_v(self.v(b, x)))

    def fit(self, pb, X, guess_b1):
        """``pb``: cell means from the front outward (K), ``X``: their faces in x units."""
        P = self.P
        xs, ws = self.nodes(X)
        B = np.stack([xs ** (k + 1) for k in range(P)], axis=-1)      # (K, nq, P)
        b = self.b
        if b is None or b.size != P or not np.all(np.isfinite(b)) or b[0] <= 0:
            b = np.r_[guess_b1, np.zeros(P - 1)]
        scale = 1.0 / pb if P < self.K else np.ones(self.K)
        xm = np.linspace(0.0, X[-1], 9)
        for it in range(40):
            vv = np.maximum(B @ b, 0.0)
            p, dp = self.ff._p_dp(vv)
            r = ((p * ws).sum(axis=1) - pb) * scale
            J = (dp[..., None] * B * ws[..., None]).sum(axis=1) * scale[:, None]
            if P == self.K:
                db = np.linalg.solve(J, -r)
            else:
                db = np.linalg.lstsq(J, -r, rcond=None)[0]
            lam = 1.0
            while lam > 1e-3:
                bt = b + lam * db
                if bt[0] > 0 and np.all(self.dv(bt, xm) > 0):
                    break
                lam *= 0.5
            b = b + lam * db
            if np.all(np.abs(lam * db) <= 1e-13 * abs(b[0]) + 1e-300):
                break
        self.b = b
        return b


class LandauV(Landau):
    """Round-2 Landau variants (same states and ALE fluxes as :class:`Landau`).

    Options (each an ablation switch):

    * ``flux="v"``: interior face flux in the velocity potential, ``q = a p(v_f) (v_i -
      v_{i+1}) / dz`` with ``v_f`` linearly interpolated between centres (v is smooth and
      linear at the front; the Kirchhoff difference of ``Phi ~ d^(4/3)`` is not), and the
      ALE face area ``a p(v_f)``; ``"kirchhoff"``: the first study's.
    * ``points="vmean"``: centre values of v from the cell means by an exact inversion
      of ``mean over the cell of p(v_c + g t) = pbar`` (g: the central-difference slope of
      v, two sweeps); ``"ratio"``: the first study's ``p ~ d^(1/3)`` mean-to-centre
      factor; ``"none"``: centre value = mean.
    * ``fit=(K, P)``: front reconstruction over the last K cells with P coefficients
      (:class:`MultiFit`); faces inside it use the fit exactly (q = a p v_d); front speed
      ``ds/dt = v_d(0) = b_1 / w_f``.
    * ``fgrade=(m, rho)``: the last m xi-cells geometrically smaller (widths h rho^k,
      k = 1..m, the front cell smallest), the rest uniform.
    * ``pin``: inlet pressure, a float or ``(t_switch, p_before, p_after)``.
    """

    def __init__(self, n, flux="v", points="vmean", fit=(2, 2), fgrade=None, sweeps=2,
                 pin=P0, thin=False):
        self.n, self.flux, self.points, self.sweeps = n, flux, points, sweeps
        self.K, self.P = fit
        self.fgrade = fgrade
        self.law = lw = law(thin)
        self.mf = MultiFit(lw, self.K, self.P)
        self.ff = self.mf.ff
        self.set_inlet(pin if np.isscalar(pin) else pin[1])
        self.pin_sched = pin
        if fgrade is None:
            dZ = np.full(n, 1.0 / n)
        else:
            m, rho = fgrade
            wts = np.r_[np.ones(n - m), rho ** np.arange(1, m + 1)]
            dZ = wts / wts.sum()
        self.dZ = dZ
        self.Z = np.r_[0.0, np.cumsum(dZ)]
        self.Z[-1] = 1.0
        self.zc = 0.5 * (self.Z[1:] + self.Z[:-1])
        self.xif = self.Z[1:-1]
        self.grade = None
        dfa = 1.0 - self.Z                         # distances to the front (units of s)
        d1, d2 = dfa[1:], dfa[:-1]
        dcen = 1.0 - self.zc
        self.ratio_all = np.cbrt(dcen) / (0.75 * (d2 ** (4 / 3) - d1 ** (4 / 3)) / (d2 - d1))
        yg, wy = np.polynomial.legendre.leggauss(8)
        self.tq, self.wq = 0.5 * yg, 0.5 * wy      # t in [-1/2, 1/2] (cell widths)

    def set_inlet(self, p):
        self.pin = float(p)
        self.phi0 = float(self.law.phi(p))
        self.vin = float(self.law.v_of_p(p))

    def p_of_v(self, v):
        return self.law.p_of_zeta(self.law.zeta_of_v(v))

    def rhs(self, t, y):
        n, K, lw = self.n, self.K, self.law
        s = y[n]
        w = s * self.dZ
        pbar = y[:n] / (A * w)
        # --- front reconstruction over the last K cells (from the front outward)
        wf = w[-1]
        X = np.r_[0.0, np.cumsum(w[::-1][:K])] / wf
        om = lw.omega_of_pbar(pbar[-1])
        mf = self.mf
        b = mf.fit(pbar[::-1][:K].copy(), X, KV * float(om) ** 3 / 18.0)
        sd = b[0] / wf
        xc_fit = 0.5 * (X[1:] + X[:-1])
        vc = np.empty(n)
        vc[n - K:] = mf.v(b, xc_fit)[::-1]
        m = n - K                                  # cells 0..m-1: interior treatment
        zc = s * self.zc
        if self.points == "none":
            vc[:m] = lw.v_of_p(pbar[:m])
        else:
            vc[:m] = lw.v_of_p(pbar[:m] * self.ratio_all[:m])
            if self.points == "vmean" and m > 0:
                zz = np.r_[0.0, zc]
                for _ in range(self.sweeps):
                    vv = np.r_[self.vin, vc]
                    g = (vv[2:m + 2] - vv[0:m]) / (zz[2:m + 2] - zz[0:m])
                    for _it in range(2):
                        nod = vc[:m, None] + g[:, None] * w[:m, None] * self.tq[None, :]
                        p, dp = self.ff._p_dp(np.maximum(nod, 0.0))
                        f = (p * self.wq).sum(axis=1) - pbar[:m]
                        fp = (dp * self.wq).sum(axis=1)
                        vc[:m] -= f / np.maximum(fp, 1e-300)
        vc = np.maximum(vc, 0.0)
        pc = self.p_of_v(vc)
        # --- fluxes (+z) at faces 0..n (0: inlet, n: front)
        q = np.empty(n + 1)
        q[0] = (self.phi0 - float(lw.phi(pc[0]))) / zc[0]
        zf = s * self.xif
        lam = (zf - zc[:-1]) / (zc[1:] - zc[:-1])
        vf = (1 - lam) * vc[:-1] + lam * vc[1:]
        pf = self.p_of_v(vf)
        if self.flux == "v":
            q[1:n] = A * pf * (vc[:-1] - vc[1:]) / (zc[1:] - zc[:-1])
        else:
            ph = lw.phi(pc)
            q[1:n] = (ph[:-1] - ph[1:]) / (zc[1:] - zc[:-1])
        # faces inside the fit region: the fit itself
        if K > 1:
            xfit = X[1:K]                          # faces between fit cells, from the front
            pfit = mf.p(b, xfit)
            qfit = A * pfit * mf.dv(b, xfit) / wf
            q[n - 1:n - K:-1] = qfit
            pf[n - 2:n - K - 1:-1] = pfit
        q[n] = 0.0
        F = q.copy()
        F[1:n] -= A * pf * self.xif * sd
        dy = np.empty(n + 2)
        dy[:n] = F[:-1] - F[1:]
        dy[n] = sd
        dy[n + 1] = q[0]
        return dy

    def sparsity(self):
        n, K = self.n, self.K
        bw = 2 * self.sweeps + 2
        S = lil_matrix((n + 2, n + 2))
        for i in range(n):
            for j in list(range(i - bw, i + bw + 1)) + list(range(n - K - 1, n + 1)):
                if 0 <= j < n + 1:
                    S[i, j] = 1
        S[n, list(range(max(n - K, 0), n + 1))] = 1
        S[n + 1, list(range(0, min(bw + 1, n))) + list(range(max(n - K, 0), n + 1))] = 1
        return S.tocsr()

    def run(self, case, rtol, t0_rel=1e-6, method="BDF", stop_at=None):
        """Integrate ``case`` (segments of constant inlet pressure: ``case.segments``,
        default one segment at P0 to ``case.t_end``) from the exact similarity profile at
        ``t0``; ``stop_at``: stop when the front reaches it (a terminal event)."""
        t = getattr(case, "t0", None) or t0_rel * case.t_end
        segs = getattr(case, "segments", None) or [(case.t_end, P0)]
        y = self.y0(case, t)
        y0 = y.copy()
        n = self.n
        atol = np.r_[rtol * A * P0 * L * self.dZ, rtol * L, rtol * A * P0 * L]
        stats = dict(steps=0, rhs=0, jac=0, lu=0)
        ev = None
        if stop_at is not None:
            def ev(t, yy):
                return yy[n] - stop_at
            ev.terminal, ev.direction = True, 1
        w0 = time.perf_counter()
        for tb, pin in segs:
            if tb <= t:
                continue
            self.set_inlet(pin)
            self.mf.b = None
            sol = solve(self.rhs, (t, tb), y, method=method, rtol=rtol, atol=atol,
                        jac_sparsity=self.sparsity(), t_eval=[tb], events=ev)
            if not sol.success:
                raise RuntimeError(sol.message)
            stats["steps"] += sol.n_steps
            stats["rhs"] += sol.nfev
            stats["jac"] += sol.njev
            stats["lu"] += sol.nlu
            if ev is not None and sol.t_events[0].size:
                t, y = float(sol.t_events[0][0]), sol.y_events[0][0]
                break
            t, y = tb, sol.y[:, -1]
        wall = time.perf_counter() - w0
        s = y[n]
        w = s * self.dZ
        pbar = y[:n] / (A * w)
        edges = s * self.Z
        vol, vol0 = y[:n].sum(), y0[:n].sum()
        out = dict(front=float(s), steps=stats["steps"], wall=wall,
                   mass_err=float(abs(vol - vol0 - y[n + 1]) / vol), rhs=stats["rhs"],
                   jac=stats["jac"], lu=stats["lu"], t0=getattr(case, "t0", None) or t0_rel * case.t_end,
                   t_final=t, min_cell=float(w.min()), max_cell=float(w.max()))
        if stop_at is None:
            out.update(l1=case.l1(edges, pbar, s_h=s), front_err=abs(s - case.zf) / L)
        out["_state"] = (edges, pbar)
        out["_y"], out["_vol0"] = y, vol0
        return out


# ======================================================================================
# case 2 (round 2): the inlet pressure stepped (not self-similar)
# ======================================================================================
class StepCase:
    """Dry full-law channel (same as :class:`Case`), inlet 30 kPa stepped to 60 kPa at
    ``t1 = t_end(30 kPa) / 3`` (front at 0.46 L), run until the front is at 0.8 L
    (``t2``, from the reference). No exact solution: the reference is the recommended
    Landau scheme at ``n_ref`` cells (rtol 1e-10); the uniform peelnet mesh at
    ``n_uni`` cells (rtol 1e-8) is an independent check of it. Reference cell averages
    on any mesh: differences of a monotone cubic (PCHIP) interpolant of the reference
    cumulative volume ``M(z) = int_0^z p``."""

    def __init__(self, n_ref=1024, n_uni=4096, p2=60e3, log=print):
        from scipy.interpolate import PchipInterpolator

        base = self._sim = Case()
        self.ref = base.ref                       # the start (t0 < t1) is self-similar
        self.p1, self.p2 = P0, p2
        self.t1 = base.t_end / 3.0
        self.t0 = 1e-6 * base.t_end
        self.segments = [(self.t1, P0), (10.0 * base.t_end, p2)]
        w0 = time.perf_counter()
        r = LandauV(n_ref, points="ratio").run(self, 1e-10, stop_at=0.8 * L)
        self.t_end = r["t_final"]
        self.segments = [(self.t1, P0), (self.t_end, p2)]
        self.zf = r["front"]
        edges, pbar = r["_state"]
        self.ref_info = dict(method=f"landau-v {n_ref} cells, rtol 1e-10",
                             steps=r["steps"], wall=time.perf_counter() - w0,
                             t1=self.t1, t_end=self.t_end, z_f=self.zf, p1=P0, p2=p2)
        self._M = PchipInterpolator(edges, np.r_[0.0, np.cumsum(pbar * np.diff(edges))])
        self._edges = edges
        # independent check: peelnet uniform mesh
        if n_uni:
            # compared on the reference's own (coarser) cells: the reference's PCHIP is
            # only accurate for meshes coarser than itself (measured on the similarity
            # case: 3e-8 at 32-64 cells, but 7.5e-5 spurious for a 1024-cell mesh)
            w0 = time.perf_counter()
            ru = run_uniform(self, n_uni, 1e-8, p2=p2)
            eu = np.linspace(0.0, L, n_uni + 1)
            Mu = PchipInterpolator(eu, np.r_[0.0, np.cumsum(ru["_p"] * np.diff(eu))])
            pu = np.diff(Mu(edges)) / np.diff(edges)
            extra = float(Mu(L) - Mu(edges[-1]))
            self.ref_info.update(uniform_check=dict(
                cells=n_uni, rtol=1e-8,
                l1_on_reference_cells=float((np.sum(np.abs(pu - pbar) * np.diff(edges))
                                             + extra) / (p2 * self.zf)),
                front_err_res_front=ru["front_err"], steps=ru["steps"],
                wall=time.perf_counter() - w0))
        # and the reference against half its cells (self-convergence)
        rh = LandauV(n_ref // 2, points="ratio").run(self, 1e-10)
        self.ref_info.update(half_cells=dict(cells=n_ref // 2, l1=rh["l1"],
                                             front_err=rh["front_err"]))
        log(f"step case reference: {self.ref_info}")

    def cell_average(self, edges, t=None):
        e = np.clip(np.asarray(edges, float), 0.0, self._edges[-1])
        return np.diff(self._M(e)) / np.diff(np.asarray(edges, float))

    def l1(self, edges, p, s_h=None, t=None):
        pbar = self.cell_average(edges)
        err = float(np.sum(np.abs(p - pbar) * np.diff(edges)))
        top = edges[-1] if s_h is None else s_h
        if top < self.zf:
            err += float(self._M(self.zf) - self._M(top))
        return err / (self.p2 * self.zf)

    def volumes(self, edges, t):
        """Start volumes: the exact similarity profile at 30 kPa (t < t1)."""
        return self._sim.volumes(edges, t)


# ======================================================================================
# case 3 (round 2): the exact tree, a front crossing a junction (thin law)
# ======================================================================================
class TreeCase(Case):
    """Thin-gap law. A parent (r, a, length Lp = L/3) splits at a junction into two
    children (r/2, a/2, length 2L/3 each); the single-channel similarity profile continues
    into both children (same K/a, fluxes and areas halve), so the exact solution along a
    path is :class:`Similarity` (``thin=True``). Run until the path front is at 0.8 L
    (in the children). L1 and front error along a path, normalised as in :class:`Case`
    (the two children are identical: the pair is simulated as one branch carrying twice
    a child's area and flux -- exact for the symmetric tree and its symmetric scheme)."""

    def __init__(self, frac_parent=1.0 / 3.0):
        self.ref = Similarity(P0, R, A, MU, thin=True)
        self.t_end = float((0.8 * L / self.ref.eta_f) ** 2)
        self.zf = float(self.ref.front(self.t_end))
        self.Lp = frac_parent * L


class TreeV:
    """Front crossing the junction with the landau-v scheme.

    Phase 1: the parent alone, a Landau map with ``n_p`` cells (``LandauV``, thin law),
    until its front reaches the junction (terminal event ``s = Lp``).
    Nucleation (phase 1 -> 2): the parent's mapped cells freeze as a fixed uniform mesh
    (they are exactly ``Lp / n_p`` at the event); each child gets a front at
    ``s_c0 = eps * Lp / n_p`` with ``n_c`` mapped cells holding the near-front profile
    ``v = g d`` continued from the parent (``g = b_1 / w_f``, the parent's front speed,
    cell means of ``p(v)`` integrated exactly), and that volume is taken from the
    parent's last cell (mass exact).
    Phase 2: one composite path, fixed parent cells + mapped child cells on
    ``[Lp, Lp + s_c]`` (ALE only on the child's faces), the same v-flux between centres
    across the junction (K/a is continuous; the children's areas sum to the parent's),
    the 2-cell front fit on the child's last cells, ``ds_c/dt = b_1 / w_f``."""

    def __init__(self, n_p=8, n_c=16, eps=1e-4):
        self.n_p, self.n_c, self.eps = n_p, n_c, eps
        self.lw = law(True)
        self.mf = MultiFit(self.lw, 2, 2)
        self.ff = self.mf.ff
        self.phi0 = float(self.lw.phi(P0))
        self.vin = float(self.lw.v_of_p(P0))
        self.Zc = np.linspace(0.0, 1.0, n_c + 1)

    def p_of_v(self, v):
        return self.lw.p_of_zeta(self.lw.zeta_of_v(v))

    def geometry(self, s_c):
        hp = self.Lp / self.n_p
        edges = np.r_[np.linspace(0.0, self.Lp, self.n_p + 1), self.Lp + s_c * self.Zc[1:]]
        return edges

    def rhs(self, t, y):
        n_p, n_c, lw, mf = self.n_p, self.n_c, self.lw, self.mf
        N = n_p + n_c
        s_c = y[N]
        e = self.geometry(s_c)
        w = np.diff(e)
        pbar = y[:N] / (A * w)
        zc = 0.5 * (e[1:] + e[:-1])
        stot = e[-1]
        wf = w[-1]
        X = np.r_[0.0, w[-1], w[-1] + w[-2]] / wf
        om = lw.omega_of_pbar(pbar[-1])
        b = mf.fit(pbar[::-1][:2].copy(), X, KV * float(om) ** 3 / 18.0)
        sd = b[0] / wf
        d1, d2 = np.maximum(stot - e[1:N - 1], 1e-300), np.maximum(stot - e[:N - 2], 2e-300)
        ratio = np.cbrt(stot - zc[:N - 2]) / (0.75 * (d2 ** (4 / 3) - d1 ** (4 / 3)) / (d2 - d1))
        vc = np.empty(N)
        vc[:N - 2] = lw.v_of_p(pbar[:N - 2] * ratio)
        vc[N - 2:] = mf.v(b, 0.5 * (X[1:] + X[:-1]))[::-1]
        pc = self.p_of_v(vc)
        q = np.empty(N + 1)
        q[0] = (self.phi0 - float(lw.phi(pc[0]))) / zc[0]
        zf = e[1:-1]
        lam = (zf - zc[:-1]) / (zc[1:] - zc[:-1])
        vf = (1 - lam) * vc[:-1] + lam * vc[1:]
        pf = self.p_of_v(vf)
        q[1:N] = A * pf * (vc[:-1] - vc[1:]) / (zc[1:] - zc[:-1])
        pfit = float(mf.p(b, X[1:2])[0])
        q[N - 1] = A * pfit * float(mf.dv(b, X[1:2])[0]) / wf
        pf[N - 2] = pfit
        q[N] = 0.0
        F = q.copy()
        # face velocities: parent faces and the junction fixed, child faces Z s_c'
        F[n_p + 1:N] -= A * pf[n_p:] * self.Zc[1:-1] * sd
        dy = np.empty(N + 2)
        dy[:N] = F[:-1] - F[1:]
        dy[N] = sd
        dy[N + 1] = q[0]
        return dy

    def sparsity(self):
        N = self.n_p + self.n_c
        S = lil_matrix((N + 2, N + 2))
        for i in range(N):
            for j in list(range(i - 3, i + 4)) + [N - 3, N - 2, N - 1, N]:
                if 0 <= j < N + 1:
                    S[i, j] = 1
        S[N, [N - 2, N - 1, N]] = 1
        S[N + 1, [0, 1, 2, N - 2, N - 1, N]] = 1
        return S.tocsr()

    def run(self, case, rtol):
        self.Lp = case.Lp
        n_p, n_c = self.n_p, self.n_c
        w0 = time.perf_counter()
        lv = LandauV(n_p, points="ratio", thin=True)
        r1 = lv.run(case, rtol, stop_at=case.Lp)
        y1, tJ = r1["_y"], r1["t_final"]
        lv.rhs(tJ, y1)                                   # the parent's fit at the event
        b = lv.mf.b
        wpf = case.Lp / n_p
        g = b[0] / wpf
        s_c0 = self.eps * wpf
        ec = s_c0 * self.Zc                              # child cells, from the junction
        xg, wq = np.polynomial.legendre.leggauss(24)
        xg, wq = 0.5 * (xg + 1.0), 0.5 * wq
        da, db = s_c0 - ec[:-1], s_c0 - ec[1:]           # distances to the new front
        u1, u2 = np.cbrt(da), np.cbrt(db)
        uu = u2[:, None] + (u1 - u2)[:, None] * xg[None, :]
        pm = (self.p_of_v(g * uu ** 3) * 3 * uu ** 2 * wq).sum(axis=1) * (u1 - u2)
        m_c = A * pm                                     # A * int p over each child cell
        m_p = y1[:n_p].copy()
        m_p[-1] -= m_c.sum()
        y = np.r_[m_p, m_c, s_c0, y1[n_p + 1]]
        vol0 = r1["_vol0"]
        N = n_p + n_c
        atol = np.r_[rtol * A * P0 * L * np.full(N, 1.0 / N), rtol * L, rtol * A * P0 * L]
        self.mf.b = None
        sol = solve(self.rhs, (tJ, case.t_end), y, method="BDF", rtol=rtol, atol=atol,
                    jac_sparsity=self.sparsity(), t_eval=[case.t_end])
        if not sol.success:
            raise RuntimeError(sol.message)
        wall = time.perf_counter() - w0
        y = sol.y[:, -1]
        e = self.geometry(y[N])
        pbar = y[:N] / (A * np.diff(e))
        vol = y[:N].sum()
        return dict(l1=case.l1(e, pbar, s_h=e[-1]), front=float(e[-1]),
                    front_err=abs(e[-1] - case.zf) / L, steps=r1["steps"] + sol.n_steps,
                    steps_parent=r1["steps"], t_junction=tJ,
                    t_junction_exact=float((case.Lp / case.ref.eta_f) ** 2), wall=wall,
                    mass_err=float(abs(vol - vol0 - y[N + 1]) / vol), rhs=r1["rhs"] + sol.nfev)


def run_uniform_tree(case, n_p, n_c, rtol):
    """The tree on peelnet's uniform mesh (thin law; ``n_p`` parent cells, ``n_c`` per
    child); L1 along parent + one child, front ``res.front`` of a child."""
    c = CHANNEL
    net = pn.Network(viscosity=c["mu"], contact_gap=c["contact_gap"])
    net.add_inlet("in", pressure=c["p0"])
    net.add_junction("J")
    net.add_junction("E1")
    net.add_junction("E2")
    net.add_channel("p", "in", "J", length=case.Lp, radius=R, compliance=A, law="thin")
    for k in ("1", "2"):
        net.add_channel("c" + k, "J", "E" + k, length=L - case.Lp, radius=R / 2,
                        compliance=A / 2, law="thin")
    t0 = time.perf_counter()
    res = pn.simulate(net, case.t_end, cells={"p": n_p, "c1": n_c, "c2": n_c}, rtol=rtol,
                      save_at=[case.t_end])
    wall = time.perf_counter() - t0
    p = np.r_[res.pressure("p")[-1], res.pressure("c1")[-1]]
    e = np.r_[np.linspace(0.0, case.Lp, n_p + 1), np.linspace(case.Lp, L, n_c + 1)[1:]]
    f1, f2 = float(res.front("c1")[-1]), float(res.front("c2")[-1])
    s_h = case.Lp + f1
    return dict(l1=case.l1(e, p), front=s_h, front_err=abs(s_h - case.zf) / L,
                front_sym=abs(f1 - f2) / L, steps=int(res.stats["steps"]), wall=wall,
                mass_err=float(res.mass_balance_error()))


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
    ap.add_argument("--tight-v", type=float, default=1e-10,
                    help="rtol of the landau-v spatial-error runs (1e-8 floors at ~1.5e-7)")
    ap.add_argument("--no-step", action="store_true", help="skip the stepped-inlet case")
    ap.add_argument("--no-tree", action="store_true", help="skip the exact-tree case")
    ap.add_argument("--step-ref", type=int, default=512, help="step case: reference cells")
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
        # round 2, the recommended scheme: flux in v, p ~ d^(1/3) centre values, 2-cell fit
        "landau-v": lambda n, rtol: LandauV(n, points="ratio").run(case, rtol),
    }
    variants = {} if args.quick else {
        "landau (no point-value correction)":
            lambda n, rtol: Landau(n, correct=False).run(case, rtol),
        "landau (1-cell linear front model)":
            lambda n, rtol: Landau(n, fit="linear", correct=False).run(case, rtol),
        "landau (graded xi mesh c=0.3, 1-cell model)":
            lambda n, rtol: Landau(n, fit="linear", grade=0.3).run(case, rtol),
        "landau (t0 = 1e-3 t_end)": lambda n, rtol: Landau(n).run(case, rtol, t0_rel=1e-3),
        # round-2 ablations of landau-v (one switch each)
        "landau-v (Kirchhoff interior flux)":
            lambda n, rtol: LandauV(n, flux="kirchhoff", points="ratio").run(case, rtol),
        "landau-v (no point-value correction)":
            lambda n, rtol: LandauV(n, points="none").run(case, rtol),
        "landau-v (cell-mean inversion in v)":
            lambda n, rtol: LandauV(n, points="vmean").run(case, rtol),
        "landau-v (1-cell linear front model)":
            lambda n, rtol: LandauV(n, points="ratio", fit=(1, 1)).run(case, rtol),
        "landau-v (3-cell cubic fit)":
            lambda n, rtol: LandauV(n, points="ratio", fit=(3, 3)).run(case, rtol),
        "landau-v (3-cell least-squares quadratic)":
            lambda n, rtol: LandauV(n, points="ratio", fit=(3, 2)).run(case, rtol),
        "landau-v (last 3 cells graded x0.6)":
            lambda n, rtol: LandauV(n, points="ratio", fgrade=(3, 0.6)).run(case, rtol),
    }
    # the spatial-error rtol per method (frontcell: its Python split/restart loop is
    # slow at 1e-8 and its error, 1e-4..1e-3, is spatial already at 1e-7)
    tight = {name: (min(1e-7, args.tight * 10) if name == "frontcell" else
                    args.tight_v if name.startswith("landau-v") else args.tight)
             for name in {**methods, **variants}}
    rows = []
    for name, f in {**methods, **variants}.items():
        f(16, 1e-4)                                 # warm-up (compile, caches)
        rtols = (1e-4, 1e-6, tight[name]) if name in ("uniform", "landau", "landau-v") else (
            1e-4, tight[name])
        for n in ns:
            for rtol in rtols:
                try:
                    r = f(n, rtol)
                except Exception as e:              # noqa: BLE001 -- a failure is a result
                    rows.append(dict(method=name, cells=n, rtol=rtol, failed=repr(e)[:200]))
                    log(f"{name:30s} N={n:4d} rtol={rtol:.0e} FAILED {e!r}"[:160])
                    continue
                r = {k: v for k, v in r.items() if not k.startswith("_")}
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
    step = None if args.no_step else step_study(ns, args, log)
    tree = None if args.no_tree else tree_study(args.quick, log)
    payload = dict(
        case=dict(CHANNEL, t_end=case.t_end, z_f=case.zf, eta_f=case.ref.eta_f),
        command="OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python benchmarks/front_study.py"
                + ("".join(" " + a for a in (sys.argv[1:] if argv is None else argv))),
        step_case=step, tree_case=tree,
        tight_rtol=tight, fit_errors=lw.fit_errors, rows=rows, summary=summary,
        targets=targets, load=list(os.getloadavg()),
        threads={k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")})
    path = write("front_study", payload)
    log(f"wrote {path}")
    plot(summary, footer(), step)


def step_study(ns, args, log):
    """Case 2: the stepped inlet (:class:`StepCase`), uniform mesh vs landau-v."""
    sc = StepCase(n_ref=args.step_ref // (4 if args.quick else 1),
                  n_uni=0 if args.quick else 4096, log=log)
    meths = {
        "uniform": (lambda n, rtol: run_uniform(sc, n, rtol, p2=sc.p2), 1e-8),
        "landau-v": (lambda n, rtol: LandauV(n, points="ratio").run(sc, rtol), args.tight_v),
    }
    rows, summ = [], {}
    for name, (f, tight) in meths.items():
        for n in ns:
            for rtol in (1e-4, tight):
                r = {k: v for k, v in f(n, rtol).items() if not k.startswith("_")}
                rows.append(dict(method=name, cells=n, rtol=rtol, **r))
                log(f"step {name:10s} N={n:4d} rtol={rtol:.0e} L1={r['l1']:.3e} "
                    f"front={r['front_err']:.2e} steps={r['steps']:5d} "
                    f"mass={r['mass_err']:.1e}", flush=True)
        tr = [x for x in rows if x["method"] == name and x["rtol"] == tight]
        lo = [x for x in rows if x["method"] == name and x["rtol"] == 1e-4]
        l1 = [x["l1"] for x in tr]
        summ[name] = dict(cells=ns, tight_rtol=tight, l1=l1, order=orders(ns, l1),
                          order_16_64=float(math.log(l1[0] / l1[2]) / math.log(4)),
                          front_err=[x["front_err"] for x in tr],
                          l1_rtol1e4=[x["l1"] for x in lo],
                          front_err_rtol1e4=[x["front_err"] for x in lo],
                          steps_rtol1e4=[x["steps"] for x in lo],
                          steps_tight=[x["steps"] for x in tr],
                          mass_err_rtol1e4=[x["mass_err"] for x in lo])
        s = summ[name]
        log(f"step {name}: L1 {['%.2e' % x for x in l1]} order "
            f"{['%.2f' % x for x in s['order']]} front {['%.1e' % x for x in s['front_err']]}"
            f" steps@1e-4 {s['steps_rtol1e4']}")
    return dict(reference=sc.ref_info, rows=rows, summary=summ)


def tree_study(quick, log):
    """Case 3: the exact tree (:class:`TreeCase`), :class:`TreeV` vs peelnet uniform."""
    tc = TreeCase()
    sizes = [(8, 16)] if quick else [(8, 16), (16, 32), (32, 64)]
    epss = [1e-2] if quick else [1e-2, 1e-4, 1e-1]
    rows = []

    def rec(name, npc, rtol, f, **kw):
        try:
            r = f()
        except Exception as e:                      # noqa: BLE001 -- a failure is a result
            rows.append(dict(method=name, cells=list(npc), rtol=rtol, failed=repr(e)[:200],
                             **kw))
            log(f"tree {name:22s} {npc} rtol={rtol:.0e} FAILED {e!r}"[:160])
            return
        r = {k: v for k, v in r.items() if not k.startswith("_")}
        rows.append(dict(method=name, cells=list(npc), rtol=rtol, **kw, **r))
        log(f"tree {name:22s} {npc} rtol={rtol:.0e} L1={r['l1']:.3e} front={r['front_err']:.2e}"
            f" steps={r['steps']:5d} mass={r['mass_err']:.1e}", flush=True)

    for eps in epss:
        for npc in sizes if eps == 1e-2 else sizes[:1]:
            for rtol in (1e-4, 1e-10):
                rec(f"landau-v eps={eps:g}", npc, rtol,
                    lambda: TreeV(npc[0], npc[1], eps).run(tc, rtol), eps=eps)
    for npc in sizes:
        for rtol in (1e-4, 1e-8):
            rec("uniform", npc, rtol, lambda: run_uniform_tree(tc, npc[0], npc[1], rtol))
    return dict(case=dict(law="thin", Lp=tc.Lp, L_child=L - tc.Lp, t_end=tc.t_end,
                          z_f=tc.zf, eta_f=tc.ref.eta_f,
                          t_junction_exact=float((tc.Lp / tc.ref.eta_f) ** 2)),
                targets="L1 <= 3e-4, front <= 3e-4 L at 8 + 16 + 16 cells", rows=rows)


def plot(summary, foot, step=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(16, 4.6))
    if step:
        for name, s in step["summary"].items():
            a3.loglog(s["cells"], s["l1"], "o-", label=f"{name}: L1", ms=4)
            a3.loglog(s["cells"], s["front_err"], "s--", label=f"{name}: front / L", ms=4)
        a3.set_xlabel("cells N")
        a3.set_title("stepped inlet 30 -> 60 kPa (vs landau-v reference)")
        a3.grid(True, which="both", alpha=0.3)
        a3.legend(fontsize=7)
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
