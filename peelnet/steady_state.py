r"""Steady states solved directly on the node pressures.

The steady flux through a uniform peeling channel is exact whatever its law,
``q = (Phi(p_u) - Phi(p_v)) / L`` (Kirchhoff), and a manifold carries
``q = C (p_u - p_v)``, a check valve its one-way ramp (:mod:`peelnet.faces`). Mass balance at every node that is not pressure-prescribed
(junctions, sealed ends, flow inlets) gives a small nonlinear system, solved by
Newton's method with a backtracking line search, in a mixed formulation (manifold flows
are unknowns, see :func:`steady`). The start is a linear network whose
edges carry the secant conductance of each channel over the range of boundary
pressures, so a dry guess (``K(0) = 0``) is never the linearisation point. Channels with
valves are not uniform; their steady flux comes from their own finite-volume column
(:mod:`peelnet.valves`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.integrate import trapezoid

from ._jit import jit
from .errors import NetworkError, SolverError
from .elements import EDGE_ELEMENTS
from .faces import edge_flux_ref
from .gap import law_eval

__all__ = ["steady", "SteadySolution"]


@dataclass
class SteadySolution:
    """Result of :func:`steady`.

    Attributes
    ----------
    pressures : dict
        Node name -> pressure (Pa).
    flows : dict
        Edge name -> volume flow from its start to its end node (m^3/s).
    iterations : int
        Newton iterations used.
    residual : float
        Largest relative node mass imbalance (or edge-law defect beyond rounding) at the
        solution.
    tol : float
        The tolerance asked for; :func:`steady` raises instead of returning a solution
        with ``residual > tol``, so ``converged`` is always true for a returned one
        (a ``SolverError``'s ``.result`` holds the unconverged solution).
    """

    network: object
    pressures: dict
    flows: dict
    iterations: int
    residual: float
    time: float = 0.0
    _profiles: dict = None
    tol: float = 1e-13

    @property
    def converged(self) -> bool:
        """Whether ``residual <= tol``."""
        return self.residual <= self.tol

    def pressure(self, node: str) -> float:
        """Pressure (Pa) at node ``node``."""
        try:
            return self.pressures[node]
        except KeyError:
            raise NetworkError(f"unknown node {node!r}") from None

    def flow(self, edge: str) -> float:
        """Volume flow (m^3/s) through ``edge``, positive from its start to its end."""
        try:
            return self.flows[edge]
        except KeyError:
            raise NetworkError(f"unknown edge {edge!r}") from None

    def profile(self, edge: str, z=None):
        """Pressure (Pa) along channel ``edge`` at positions ``z`` (m from its start).

        Uniform channels: ``Phi`` is linear in ``z`` (exact). With ``z=None``, 201 points.
        """
        net = self.network
        d = net.edge(edge)
        if d["kind"] != "channel":
            raise NetworkError(f"edge {edge!r} is a manifold; it has no gap profile")
        L = d["length"]
        z = np.linspace(0.0, L, 201) if z is None else np.asarray(z, dtype=float)
        if self._profiles and edge in self._profiles:
            zc, pc = self._profiles[edge][:2]
            return np.interp(z, zc, pc)
        u, v = net.ends(edge)
        law = net.law(edge)
        pu, pv = self.pressures[u], self.pressures[v]
        phi = law.potential(np.array([pu, pv]))
        s = np.clip(z / L, 0.0, 1.0)
        target = phi[0] * (1.0 - s) + phi[1] * s      # convex: never below min(phi)
        return law.inverse_potential(target, p_hi=max(abs(pu), abs(pv), 1.0))

    def gap(self, edge: str, z=None):
        """Gap width (m) along channel ``edge`` at positions ``z``."""
        if self._profiles and edge in self._profiles:
            from .gap import gap_from_area

            zc, _, A = self._profiles[edge]
            L = self.network.edge(edge)["length"]
            z = np.linspace(0.0, L, 201) if z is None else np.asarray(z, dtype=float)
            return gap_from_area(np.interp(z, zc, A), self.network.edge(edge)["radius"])
        return self.network.law(edge).gap(self.profile(edge, z))

    def cell_pressures(self, edge: str):
        """``(z, p)`` of the finite-volume steady state of a channel with valves."""
        if not (self._profiles and edge in self._profiles):
            raise NetworkError(f"channel {edge!r} has no valve: its profile is exact, see "
                               f"profile()")
        return self._profiles[edge][0], self._profiles[edge][1]

    def volume(self) -> float:
        """Fluid volume stored in all channel gaps (m^3), by quadrature of the profiles."""
        total = 0.0
        for ch in self.network.channels:
            L = self.network.edge(ch)["length"]
            z = np.linspace(0, L, 401)
            A = self.network.law(ch).area(self.profile(ch, z))
            total += float(trapezoid(A, z))
        return total


@jit
def _channel_fluxes(pu, pv, U0, alpha, Uc, Jc, Ic, kc, thin, L, q, du, dv, scale):
    for k in range(pu.size):
        a = law_eval(pu[k], 0.0, U0[k], alpha[k], 0.0, Uc[k], Jc[k], Ic[k], thin[k])
        b = law_eval(pv[k], 0.0, U0[k], alpha[k], 0.0, Uc[k], Jc[k], Ic[k], thin[k])
        q[k] = kc[k] / alpha[k] * (a[4] - b[4]) / L[k]
        du[k] = kc[k] * a[3] / L[k]
        dv[k] = -kc[k] * b[3] / L[k]
        scale[k] = kc[k] / alpha[k] * (abs(a[4]) + abs(b[4])) / L[k]


class _Edges:
    """Vectorised steady fluxes of all edges of a network."""

    def __init__(self, net, cells=64):
        self.net = net
        self.names = net.edges
        self.nodes = net.nodes
        self.idx = {n: i for i, n in enumerate(self.nodes)}
        self.u = np.array([self.idx[net.ends(e)[0]] for e in self.names], dtype=np.int64)
        self.v = np.array([self.idx[net.ends(e)[1]] for e in self.names], dtype=np.int64)
        kinds = [net.edge(e)["kind"] for e in self.names]
        self.columns = {}
        if net.valves:
            from .valve_steady import steady_columns

            self.columns = steady_columns(net, cells)
        self.ch = np.array([k for k, e in enumerate(self.names)
                            if kinds[k] == "channel" and e not in self.columns], dtype=np.int64)
        # edges that store nothing (manifolds, check valves): their face law
        self.mf = np.array([k for k in range(len(self.names)) if kinds[k] in EDGE_ELEMENTS],
                           dtype=np.int64)
        faces = [EDGE_ELEMENTS[kinds[k]].face(net, net.edge(self.names[k])) for k in self.mf]
        self.mf_kind = np.array([EDGE_ELEMENTS[kinds[k]].face_kind for k in self.mf],
                                dtype=np.int64)
        self.mf_crack = np.array([f[2] for f in faces], dtype=float)
        self.mf_band = np.array([f[3] for f in faces], dtype=float)
        self.col = [k for k, e in enumerate(self.names) if e in self.columns]
        # one law object per distinct parameter set (a network of 10^4 equal channels
        # has one): building and evaluating a law in Python costs ~0.1 ms
        made: dict = {}
        laws, consts = [], []
        for k in self.ch:
            d = net.edge(self.names[k])
            key = (d["radius"], d["compliance"], d["prewet"], d["contact_gap"],
                   d.get("law", "full"))
            if key not in made:
                law = net.law(self.names[k])
                made[key] = (law, law.constants())
            laws.append(made[key][0])
            consts.append(made[key][1])
        c = np.array(consts, dtype=float).reshape(len(laws), 8)
        self.lc = [c[:, j].copy() for j in range(6)]
        self.thin = c[:, 7].astype(np.bool_)
        self.L = np.array([net.edge(self.names[k])["length"] for k in self.ch], dtype=float)
        self.cond = np.array([f[0] for f in faces], dtype=float)
        self.ctrl = -np.ones(len(self.names), dtype=np.int64)
        for k in self.col:
            self.ctrl[k] = self.idx[self.columns[self.names[k]].control]
        self.laws_all = {self.names[k]: l for k, l in zip(self.ch, laws)}

    def secant(self, ref):
        """Secant conductance of every edge over [0, ref] (m^3/(Pa s))."""
        g = np.empty(len(self.names))
        g[self.mf] = self.cond          # (check valves open: Newton closes reversed ones)
        if self.ch.size:                     # compiled: (Phi(ref) - Phi(0)) / (ref L)
            q, a, b, sc = (np.empty(self.ch.size) for _ in range(4))
            U0, alpha, Uc, Jc, Ic, kc = self.lc
            _channel_fluxes(np.full(self.ch.size, float(ref)), np.zeros(self.ch.size),
                            U0, alpha, Uc, Jc, Ic, kc, self.thin, self.L, q, a, b, sc)
            g[self.ch] = q / ref
        for k in self.col:
            e = self.names[k]
            law = self.columns[e].law if e in self.columns else self.laws_all[e]
            ph = law.potential(np.array([0.0, ref]))
            g[k] = (ph[1] - ph[0]) / (ref * self.net.edge(e)["length"])
        return g

    def secant_between(self, p):
        """Secant conductance of every edge between its current end pressures."""
        q, du, dv, _ = self.fluxes(p)
        dp = p[self.u] - p[self.v]
        tangent = 0.5 * (du - dv)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(np.abs(dp) > 1e-9 * np.maximum(np.abs(p[self.u]), np.abs(p[self.v])),
                         q / dp, tangent)
        return np.maximum(g, 1e-300)

    def fluxes(self, p, rounding=False):
        """Edge flows and their derivatives at node pressures ``p``.

        With ``rounding``, also the rounding error each flow carries (a few ulps of the
        potentials or pressures it is a difference of).
        """
        n = len(self.names)
        q, du, dv, dc, rnd = (np.zeros(n) for _ in range(5))
        pu, pv = p[self.u], p[self.v]
        eps4 = 4.0 * np.finfo(float).eps
        if self.ch.size:
            qq, a, b, sc = (np.empty(self.ch.size) for _ in range(4))
            U0, alpha, Uc, Jc, Ic, kc = self.lc
            _channel_fluxes(np.ascontiguousarray(pu[self.ch]), np.ascontiguousarray(pv[self.ch]),
                            U0, alpha, Uc, Jc, Ic, kc, self.thin, self.L, qq, a, b, sc)
            q[self.ch], du[self.ch], dv[self.ch] = qq, a, b
            rnd[self.ch] = eps4 * sc
        if self.mf.size:
            k = self.mf
            q[k], du[k] = edge_flux_ref(self.mf_kind, self.cond, pu[k] - pv[k], self.mf_crack,
                                        self.mf_band)
            dv[k] = -du[k]
            rnd[k] = eps4 * self.cond * np.maximum(np.abs(pu[k]), np.abs(pv[k]))
        for k in self.col:
            col = self.columns[self.names[k]]
            q[k], du[k], dv[k], dc[k] = col.flux(pu[k], pv[k], p[self.ctrl[k]])
            rnd[k] = eps4 * 64 * abs(q[k])
        if rounding:
            return q, du, dv, dc, rnd
        return q, du, dv, dc


def steady(net, t: float = 0.0, *, tol: float = 1e-13, max_iter: int = 100,
           initial: dict | None = None, cells=64) -> SteadySolution:
    """Steady state of ``net`` with its boundary values at time ``t`` (see :func:`_steady`).

    When Newton fails from a given ``initial`` guess, the solve is repeated from the
    default (secant-linear) start before an error is raised. ``cells`` discretises the
    channels that carry valves (their steady state is that of the finite-volume column,
    as in a run with the same cells); uniform channels are exact.
    """
    if initial is None:
        return _steady(net, t, tol=tol, max_iter=max_iter, initial=None, cells=cells)
    try:
        return _steady(net, t, tol=tol, max_iter=max_iter, initial=initial, cells=cells)
    except SolverError:
        return _steady(net, t, tol=tol, max_iter=max_iter, initial=None, cells=cells)


def _steady(net, t: float = 0.0, *, tol: float = 1e-13, max_iter: int = 100,
            initial: dict | None = None, cells=64) -> SteadySolution:
    """Steady state of ``net`` with its boundary values at time ``t``.

    The state is the free node pressures *and* every edge flow. Each Newton step is
    the usual one on the node pressures; the flows are then updated from the linearised
    edge laws. So node mass balance holds to the precision of the linear solve, relative
    to the flows themselves, while the rounding of the pressures only affects how well
    each edge satisfies its law. (A stiff manifold, or a channel between nearly equal
    pressures, carries a flow that is a difference of two nearly equal rounded numbers;
    computed from the pressures alone it would be good to only a few digits.)

    Parameters
    ----------
    net : Network
    t : float
        Time at which boundary schedules are evaluated (s).
    tol : float
        Convergence: every free node balanced to ``tol`` of the flow through it, and
        every edge law satisfied to ``tol`` of its flow beyond the rounding of its
        end values.
    max_iter : int
        Newton iteration limit.
    initial : dict, optional
        Node name -> starting pressure (Pa); otherwise a secant-linear network solve.
    Returns
    -------
    SteadySolution

    Raises
    ------
    SolverError
        Newton did not converge (the message gives the worst node or edge).
    """
    net.validate(steady=True)
    E = _Edges(net, cells)
    # Parts that hang off one node carry no flow: their pressure is their root's (with a
    # dry root their Jacobian is singular). Their edges are re-attached root to root (zero
    # flow, exactly) and their nodes leave the unknowns.
    dead = net.dead_end_parts()
    alias = np.arange(len(E.nodes))
    for n, r in dead.items():
        alias[E.idx[n]] = E.idx[r]
    dead_e = alias[E.u] != E.u
    dead_e |= alias[E.v] != E.v
    E.u, E.v = alias[E.u], alias[E.v]
    E.ctrl = np.where(E.ctrl >= 0, alias[np.maximum(E.ctrl, 0)], -1)
    edges, nodes, idx, eu, ev = E.names, E.nodes, E.idx, E.u, E.v
    g = net.graph
    nn = len(nodes)
    ne = len(edges)
    fixed = np.zeros(nn, dtype=bool)
    p = np.zeros(nn)
    inj = np.zeros(nn)
    for n, d in g.nodes(data=True):
        i = idx[n]
        if d["control"] == "pressure":
            fixed[i] = True
            p[i] = d["schedule"](t)
        elif d["control"] == "flow":
            inj[i] = d["schedule"](t)
    free = np.flatnonzero(~fixed & (alias == np.arange(nn)))
    nf = free.size
    pos = -np.ones(nn, dtype=np.int64)
    pos[free] = np.arange(nf)
    ectrl = E.ctrl
    pscale = max([abs(x) for x in p[fixed]] + [0.0])

    # ---- start --------------------------------------------------------------------------
    if initial is not None:
        for n, val in initial.items():
            if n not in idx:
                raise NetworkError(f"steady: initial names unknown node {n!r}")
            if not fixed[idx[n]]:
                p[idx[n]] = float(val)
        if nf:
            # one linear solve with the conductances of the guess (tangents where dry)
            p[free] = _secant_solve(E, p, fixed, free, pos, inj, E.secant_between(p))
    elif nf:
        ref = pscale if pscale > 0 else 1e3
        p[free] = _secant_solve(E, p, fixed, free, pos, inj, E.secant(ref))
        if pscale == 0:
            # flow-driven: find the pressure scale (flux ~ p^4: ref <- ref^3/4 pmax^1/4)
            for _ in range(4):
                pmax = max(float(np.max(np.abs(p[free]))), 1e-6)
                ref = ref ** 0.75 * pmax ** 0.25
                p[free] = _secant_solve(E, p, fixed, free, pos, inj, E.secant(ref))
    # discrete maximum principle: with non-negative injections no pressure falls below
    # the smallest prescribed one (and none rises above the largest without injections)
    p_lo = float(np.min(p[fixed])) if np.all(inj >= 0) else -np.inf
    p_hi = float(np.max(p[fixed])) if np.all(inj <= 0) else np.inf
    p[free] = np.clip(p[free], p_lo, p_hi)

    # ---- Newton with a backtracking line search ----------------------------------------
    # The merit is sum (w_n r_n)^2 with weights w_n = 1/(flow through node n) frozen at
    # the start of each iteration, for which the Newton direction is a descent
    # direction; trial points are kept inside the maximum-principle bounds.
    def evaluate(pp):
        f, du, dv, dc, rnd = E.fluxes(pp, rounding=True)
        r = inj.copy()
        np.add.at(r, eu, -f)
        np.add.at(r, ev, f)
        mag = np.abs(inj).copy()
        np.add.at(mag, eu, np.abs(f))
        np.add.at(mag, ev, np.abs(f))
        rn = np.zeros(nn)
        np.add.at(rn, eu, rnd)
        np.add.at(rn, ev, rnd)
        floor = max(1e-16 * float(np.max(mag, initial=0.0)), 1e-300)
        err = np.maximum(np.abs(r[free]) - rn[free], 0.0) / np.maximum(mag[free], floor)
        return dict(f=f, du=du, dv=dv, dc=dc, r=r, mag=np.maximum(mag, floor), rnd=rnd,
                    err=err)

    def jacobian(ev_):
        du, dv, dc = ev_["du"], ev_["dv"], ev_["dc"]
        rows, cols, vals = [], [], []
        for node, sgn in ((eu, -1.0), (ev, 1.0)):
            okr = ~fixed[node]
            for other, dq in ((eu, du), (ev, dv)):
                mm = okr & ~fixed[other]
                rows.append(pos[node[mm]]), cols.append(pos[other[mm]]), vals.append(sgn * dq[mm])
            mm = okr & (ectrl >= 0)
            mm &= ~fixed[np.maximum(ectrl, 0)]
            rows.append(pos[node[mm]]), cols.append(pos[ectrl[mm]]), vals.append(sgn * dc[mm])
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                     np.concatenate(cols))), shape=(nf, nf))

    def solve_step(ev_, shift):
        A = -jacobian(ev_)                    # r decreases with p: -J is an M-matrix-like
        if shift is not None:
            A = A + sp.diags(shift)
        dp = _linsolve(A, ev_["r"][free])
        if not np.all(np.isfinite(dp)):
            raise SolverError("steady: singular Jacobian (a part of the network carries "
                              "no flow and has no pressure set)")
        return dp

    ev_ = evaluate(p)
    m = float(ev_["err"].max(initial=0.0))
    it = 0
    stalled = 0
    lam_prev = 1.0
    while nf and m > tol:
        if it >= max_iter:
            worst = nodes[free[int(np.argmax(ev_["err"]))]]
            raise SolverError(f"steady: Newton did not converge in {max_iter} iterations "
                              f"(relative imbalance {m:.2e}, worst at node {worst!r})",
                              worst=worst, residual=m)
        dp = solve_step(ev_, None)
        w = 1.0 / ev_["mag"][free]
        f0 = float(np.sum((ev_["r"][free] * w) ** 2))
        # full step first; then on from 8 times the last accepted step (from a far
        # start the accepted step grows ~4x per iteration: 2^-39, 2^-36, 2^-34, ... on a
        # 2^14-channel tree, and halving down from 1 each time cost up to 40 residual
        # evaluations per iteration; the accepted steps are the same)
        lam = 1.0
        for trial in range(60):
            if trial == 1 and 8.0 * lam_prev < 0.5:
                lam = 8.0 * lam_prev
            p_t = p.copy()
            p_t[free] = np.clip(p[free] + lam * dp, p_lo, p_hi)
            ev_t = evaluate(p_t)
            f1 = float(np.sum((ev_t["r"][free] * w) ** 2))
            mt = float(ev_t["err"].max(initial=0.0))
            # Armijo on the merit; near convergence the merit may sit at the rounding
            # level of other nodes, so a fall of the rounding-aware error also counts
            if f1 <= (1.0 - 1e-4 * lam) * f0 or (m < 1e-6 and mt < m):
                break
            lam *= 0.5
        else:
            if m < 1e-8:
                break   # no further decrease: the residual sits at its rounding level
            worst = nodes[free[int(np.argmax(ev_["err"]))]]
            raise SolverError(f"steady: line search failed after {it} Newton iterations "
                              f"(relative imbalance {m:.2e}, worst at node {worst!r})",
                              worst=worst, residual=m)
        stalled = stalled + 1 if mt >= 0.5 * m else 0
        lam_prev = lam
        p, ev_, m = p_t, ev_t, mt
        it += 1
        if stalled >= 3 and m < 1e-8:
            break

    # ---- flows that balance exactly --------------------------------------------------------
    # One more linearised step, applied to the flows: q = f + (df/dtheta) dtheta balances
    # every node to the precision of the solve, relative to the flows themselves (a flow
    # computed from two rounded, nearly equal pressures or potentials is only good to the
    # few digits their difference keeps); the pressures move by the same dtheta.
    q = ev_["f"].copy()
    q_rnd = ev_["rnd"]
    if nf:
        dpf = solve_step(ev_, None)
        dpn = np.zeros(nn)
        dpn[free] = dpf
        q = q + ev_["du"] * dpn[eu] + ev_["dv"] * dpn[ev] + \
            np.where(ectrl >= 0, ev_["dc"] * dpn[np.maximum(ectrl, 0)], 0.0)
        p = p + dpn
    q[dead_e] = 0.0
    p = p[alias]
    # residual: node balance of q, and how well q obeys the edge laws at the final p
    fin = evaluate(p)
    rq = inj.copy()
    np.add.at(rq, eu, -q)
    np.add.at(rq, ev, q)
    floor = max(1e-16 * float(np.max(fin["mag"], initial=0.0)), 1e-300)
    mag_q = np.abs(inj).copy()
    np.add.at(mag_q, eu, np.abs(q))
    np.add.at(mag_q, ev, np.abs(q))
    # (a node through which only round-off flows, a dead end say, is balanced when its
    # imbalance is below the rounding its edges' flows carry)
    rn_q = np.zeros(nn)
    np.add.at(rn_q, eu, fin["rnd"])
    np.add.at(rn_q, ev, fin["rnd"])
    e_node = np.maximum(np.abs(rq[free]) - rn_q[free], 0.0) / np.maximum(mag_q[free], floor)
    # (q carries the rounding of the flows it was corrected from, fin["f"] its own: on a
    # 123 x 123 lattice an edge carrying 2e-3 of the largest flow differed by 1.2 times
    # one of them, 1.4e-12 of its flow, and the solve was refused)
    e_edge = np.maximum(np.abs(fin["f"] - q) - fin["rnd"] - q_rnd, 0.0) / \
        np.maximum(np.abs(q), floor)
    m = float(max(e_node.max(initial=0.0), e_edge.max(initial=0.0)))
    pressures = {n: float(p[idx[n]]) for n in nodes}
    flows = {e: float(q[k]) for k, e in enumerate(edges)}
    profiles = {}
    for k in E.col:
        e = edges[k]
        profiles[e] = E.columns[e].profile(p[eu[k]], p[ev[k]], p[ectrl[k]])
    sol = SteadySolution(network=net, pressures=pressures, flows=flows, iterations=it,
                         residual=m, time=t, _profiles=profiles or None, tol=tol)
    if m > tol:
        worst = nodes[free[int(np.argmax(e_node))]] if nf and e_node.size else None
        raise SolverError(f"steady: Newton stopped at a relative imbalance of {m:.2e}, above "
                          f"tol = {tol:g} (worst at node {worst!r}); the residual no longer "
                          f"decreases. The best solution found is attached as .result; pass "
                          f"a larger tol to accept it.", result=sol, worst=worst, residual=m)
    return sol


def _secant_solve(E, p, fixed, free, pos, inj, gsec):
    """Free pressures of the linear network with edge conductances ``gsec``."""
    eu, ev = E.u, E.v
    nf = free.size
    rows, cols, vals = [], [], []
    b = inj[free].copy()
    for a_, c_ in ((eu, ev), (ev, eu)):
        m_ = ~fixed[a_]
        rows.append(pos[a_[m_]]), cols.append(pos[a_[m_]]), vals.append(gsec[m_])
        mm = m_ & ~fixed[c_]
        rows.append(pos[a_[mm]]), cols.append(pos[c_[mm]]), vals.append(-gsec[mm])
        mfx = m_ & fixed[c_]
        np.add.at(b, pos[a_[mfx]], gsec[mfx] * p[c_[mfx]])
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(nf, nf))
    d = np.abs(A.diagonal())
    dmax = max(float(d.max(initial=0.0)), 1e-300)
    if np.any(d <= 1e-30 * dmax):
        A = A + sp.diags(np.where(d <= 1e-30 * dmax, 1e-12 * dmax, 0.0))
    return _linsolve(A, b)


def _linsolve(A, b):
    """Solve the sparse node system with SuperLU in a minimum-degree order of
    ``A + A^T`` (the pattern is symmetric but for valve controls), whatever its size,
    with one step of iterative refinement (on a 5041-node lattice the plain solve left
    node imbalances of 2e-13 of the flow, above the default ``tol``).

    (Dense LAPACK below 300 unknowns, as before, cost 0.15 ms per solve in one thread
    but up to 70 ms with OpenBLAS threads on a loaded 2-core machine: a 255-channel tree
    took 1.9 s. The sparse solve of such a system takes ~0.1 ms.) A singular matrix
    gives a nan vector (the caller reports it).
    """
    from scipy.sparse.linalg import splu

    A = A.tocsc()
    try:
        lu = splu(A, permc_spec="MMD_AT_PLUS_A")
    except RuntimeError:                     # "Factor is exactly singular"
        return np.full(b.shape, np.nan)
    x = lu.solve(b)
    return x + lu.solve(b - A @ x)
