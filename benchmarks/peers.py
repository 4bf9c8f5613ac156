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


# ------------------------------------------------------------------------------------
# A whole network (channels and manifolds, pressure boundaries): the array peer
# ------------------------------------------------------------------------------------
@numba.njit(cache=True)
def _net_fv(p, pd, n_cells, cell_ch, w, consts, fL, fR, fd, fch, fg, cap_node,
            F, c, dc, jv):
    """Right-hand side pieces and Jacobian values of the network ODE.

    Unknown ``k < n`` is a cell (``k < n_cells``) or a free node; index ``k >= n`` is the
    prescribed node ``k - n`` with pressure ``pd``. Face ``f`` carries ``q`` from ``fL`` to
    ``fR``: Kirchhoff ``kc/alpha (J_L - J_R)/d`` with channel ``fch`` law, or linear
    ``g (p_L - p_R)`` when ``fch < 0``. ``jv[4 f + (LL, LR, RL, RR)]`` are ``dF/dp``.
    """
    n = p.size
    for k in range(n):
        F[k] = 0.0
        dc[k] = 0.0
        if k < n_cells:
            ch = cell_ch[k]
            U0 = consts[ch, 0]
            alpha = consts[ch, 1]
            Uc = consts[ch, 2]
            r = law_eval(p[k], 0.0, U0, alpha, 0.0, Uc, consts[ch, 3], consts[ch, 4],
                         consts[ch, 7] != 0.0)
            c[k] = w[k] * consts[ch, 6] * r[1]
            X = U0 + alpha * p[k]
            if X < Uc:
                q = 2.0 * Uc - X
                dc[k] = w[k] * consts[ch, 6] * alpha * alpha * 2.0 * Uc * Uc / (q * q * q)
        else:
            c[k] = cap_node[k - n_cells]
    for f in range(fL.size):
        a = fL[f]
        b = fR[f]
        pa = p[a] if a < n else pd[a - n]
        pb = p[b] if b < n else pd[b - n]
        ch = fch[f]
        if ch < 0:
            q = fg[f] * (pa - pb)
            da = fg[f]
            db = -fg[f]
        else:
            U0 = consts[ch, 0]
            alpha = consts[ch, 1]
            Uc = consts[ch, 2]
            thin = consts[ch, 7] != 0.0
            ra = law_eval(pa, 0.0, U0, alpha, 0.0, Uc, consts[ch, 3], consts[ch, 4], thin)
            rb = law_eval(pb, 0.0, U0, alpha, 0.0, Uc, consts[ch, 3], consts[ch, 4], thin)
            kc = consts[ch, 5]
            q = kc / alpha * (ra[4] - rb[4]) / fd[f]
            da = kc * ra[3] / fd[f]
            db = -kc * rb[3] / fd[f]
        if a < n:
            F[a] -= q
        if b < n:
            F[b] += q
        jv[4 * f] = -da
        jv[4 * f + 1] = -db
        jv[4 * f + 2] = da
        jv[4 * f + 3] = db


class NetworkODE:
    """The network's finite-volume ODE for ``solve_ivp``, built from the graph alone.

    Channels get ``cells`` equal cells with Kirchhoff face fluxes (half-cell faces to
    their end nodes), manifolds a Poiseuille conductance, pressure boundaries are
    prescribed. ``solve_ivp`` has no algebraic equations, so a free node gets a small
    storage ``C = node_capacity`` times the dry capacity ``w a / 4`` of the cells next
    to it (``1e-6`` changes the flows by far less than the tolerances studied; the
    benchmark checks it). Unknowns are renumbered by reverse Cuthill-McKee so that LSODA
    can use a banded Jacobian; BDF gets the sparse one.
    """

    def __init__(self, net, cells, node_capacity=1e-6):
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        g = net.graph
        mu = net.viscosity
        chans = net.channels
        free = [n for n, d in g.nodes(data=True) if d["control"] is None]
        fixed = [n for n, d in g.nodes(data=True) if d["control"] == "pressure"]
        if any(d["control"] == "flow" for _, d in g.nodes(data=True)):
            raise ValueError("NetworkODE: flow inlets are not supported")
        if any(d.get("kind") == "valve" for _, _, d in g.edges(data=True)) or net.valves:
            raise ValueError("NetworkODE: valves are not supported")
        n_cells = cells * len(chans)
        self.n_cells = n_cells
        self.n = n = n_cells + len(free)
        slot = {m: n_cells + i for i, m in enumerate(free)}
        slot.update({m: n + i for i, m in enumerate(fixed)})
        self.fixed = fixed
        self.pd = np.array([float(g.nodes[m]["schedule"](0.0)) for m in fixed])
        consts = np.zeros((len(chans), 8))
        cell_ch = np.repeat(np.arange(len(chans)), cells)
        w = np.zeros(n_cells)
        fL, fR, fd, fch, fg = [], [], [], [], []
        cap = np.zeros(len(free))
        self.end_face = {}
        for ic, name in enumerate(chans):
            u, v = net.ends(name)
            d = net.edge(name)
            law = net.law(name)
            consts[ic] = law.constants()
            o = ic * cells
            wc = d["length"] / cells
            w[o:o + cells] = wc
            dry_cap = wc * d["compliance"] / 4.0
            for m in (u, v):
                if m in slot and slot[m] < n:
                    cap[slot[m] - n_cells] = max(cap[slot[m] - n_cells], node_capacity * dry_cap)
            faces = [(slot[u], o, 0.5 * wc)]
            faces += [(o + i - 1, o + i, wc) for i in range(1, cells)]
            faces += [(o + cells - 1, slot[v], 0.5 * wc)]
            if g.degree(u) == 1 and slot[u] < n:
                faces = faces[1:]                      # sealed start: no face
            if g.degree(v) == 1 and slot[v] < n:
                faces = faces[:-1]
            for a, b, dist in faces:
                fL.append(a); fR.append(b); fd.append(dist); fch.append(ic); fg.append(0.0)
            self.end_face[name] = len(fL) - 1 if faces[-1][1] == slot[v] else -1
        for name in net.manifolds:
            u, v = net.ends(name)
            fL.append(slot[u]); fR.append(slot[v]); fd.append(1.0); fch.append(-1)
            fg.append(net.manifold_conductance(name))
        # a free node with no channel next to it (manifolds only) gets a tiny storage too
        cap[cap == 0] = node_capacity * (cap[cap > 0].min() if (cap > 0).any() else 1e-20)
        self.args = (n_cells, cell_ch, w, consts, np.array(fL), np.array(fR),
                     np.array(fd), np.array(fch), np.array(fg), cap)
        self.fL, self.fR = np.array(fL), np.array(fR)
        nf = len(fL)
        # Jacobian pattern (original numbering), then the RCM renumbering
        rows, cols, src = [], [], []
        for f in range(nf):
            a, b = fL[f], fR[f]
            for k, (i, j) in enumerate(((a, a), (a, b), (b, a), (b, b))):
                if i < n and j < n:
                    rows.append(i); cols.append(j); src.append(4 * f + k)
        self.rows, self.cols, self.src = map(np.array, (rows, cols, src))
        diag = np.arange(n)
        pat = sp.csr_matrix((np.ones(len(rows) + n), (np.r_[self.rows, diag],
                                                      np.r_[self.cols, diag])), shape=(n, n))
        perm = reverse_cuthill_mckee(pat.tocsr(), symmetric_mode=True).astype(np.int64)
        self.perm = perm
        self.inv = np.empty(n, dtype=np.int64)
        self.inv[perm] = np.arange(n)
        ri, ci = self.inv[self.rows], self.inv[self.cols]
        self.lband = int(max(0, (ri - ci).max()))
        self.uband = int(max(0, (ci - ri).max()))
        self.ri, self.ci = ri, ci
        self.buf = dict(F=np.zeros(n), c=np.zeros(n), dc=np.zeros(n), jv=np.zeros(4 * nf))
        self.nfev = 0
        self.njev = 0

    def _eval(self, y):
        p = np.empty(self.n)
        p[self.perm] = y
        b = self.buf
        _net_fv(p, self.pd, *self.args, b["F"], b["c"], b["dc"], b["jv"])
        return p, b["F"], b["c"], b["dc"], b["jv"]

    def rhs(self, t, y):
        self.nfev += 1
        _, F, c, _, _ = self._eval(y)
        return (F / c)[self.perm]

    def _jac_coo(self, y):
        """Jacobian of ``F/c`` in the RCM numbering as (rows, cols, values)."""
        self.njev += 1
        _, F, c, dc, jv = self._eval(y)
        vals = jv[self.src] / c[self.rows]
        dvals = -F * dc / (c * c)
        n = self.n
        return (np.r_[self.ri, np.arange(n)], np.r_[self.ci, np.arange(n)],
                np.r_[vals, dvals[self.perm]])

    def jac_banded(self, t, y):
        r, cc, v = self._jac_coo(y)
        out = np.zeros((self.lband + self.uband + 1, self.n))
        np.add.at(out, (self.uband + r - cc, cc), v)
        return out

    def jac_sparse(self, t, y):
        r, cc, v = self._jac_coo(y)
        return sp.csc_matrix((v, (r, cc)), shape=(self.n, self.n))

    def sparsity(self):
        r, cc, _ = self._jac_coo(np.zeros(self.n))
        self.njev -= 1
        return sp.csc_matrix((np.ones(r.size), (r, cc)), shape=(self.n, self.n))

    def end_flows(self, y, channels):
        """Flow out of the end of each channel in ``channels`` (m^3/s), state ``y``."""
        p, *_ = self._eval(y)
        pf = np.r_[p, self.pd]
        out = []
        for name in channels:
            f = self.end_face[name]
            ch, d = self.args[7][f], self.args[6][f]
            U0, alpha, Uc, Jc, Ic, kc, _, thin = self.args[3][ch]
            ra = law_eval(pf[self.fL[f]], 0.0, U0, alpha, 0.0, Uc, Jc, Ic, thin != 0)
            rb = law_eval(pf[self.fR[f]], 0.0, U0, alpha, 0.0, Uc, Jc, Ic, thin != 0)
            out.append(kc / alpha * (ra[4] - rb[4]) / d)
        return np.array(out)


def solve_network_peer(ode: NetworkODE, t_end, t_eval, method, rtol, atol, time_limit=None):
    """One peer run on ``ode`` from dry; returns (solution, wall time, stats)."""
    kw = dict(rtol=rtol, atol=atol, t_eval=t_eval)
    if method == "LSODA":
        kw.update(jac=ode.jac_banded, lband=ode.lband, uband=ode.uband)
    elif method in ("BDF", "Radau"):
        kw.update(jac=ode.jac_sparse, jac_sparsity=ode.sparsity())
    else:
        raise ValueError(method)
    ode.nfev = ode.njev = 0
    t0 = time.perf_counter()
    sol = solve_ivp(ode.rhs, (0.0, t_end), np.zeros(ode.n), method=method, **kw)
    wall = time.perf_counter() - t0
    return sol, wall, {"nfev": int(sol.nfev), "njev": int(sol.njev),
                       "nlu": int(getattr(sol, "nlu", 0)), "success": bool(sol.success),
                       "message": sol.message}
