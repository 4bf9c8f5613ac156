r"""Direct solver for the network Jacobian, exploiting its structure.

Unknowns are ordered cells (channel by channel) then free nodes, so the Jacobian is

.. math::  J = \begin{pmatrix} T & B \\ C & D \end{pmatrix}

with ``T`` block-diagonal of tridiagonals (one per channel), ``B`` the coupling of cells
to node columns (the channel's end nodes, and the control nodes of its valves), ``C``
the node rows' dependence on end cells, and ``D`` node-to-node terms (manifolds).
We eliminate the cells channel by channel (Thomas algorithm, no pivoting: with
Kirchhoff fluxes every cell column is diagonally dominant) and factor the Schur
complement ``S = D - C T^{-1} B`` on the node unknowns as a band matrix (after a
reverse Cuthill-McKee ordering) with partial pivoting (valve couplings make it
non-symmetric). Cost per factorisation and per solve is linear in the number of cells.

``factor`` and ``solve`` are compiled and return a status code; :func:`solve_ref` is a
scipy ``spsolve`` twin used in the tests.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

from ._jit import jit

__all__ = ["Plan", "make_plan", "make_plan_for", "factor", "solve", "solve_ref", "LinWork", "make_work", "Act",
           "full_active"]

#: The active set: per channel the cell range ``lo <= i < hi`` (local indices) that
#: takes part in the Newton system, and per free node whether it does.
#: ``lo0``, ``hi0``, ``on0`` hold the previous set while the stepper updates it.
Act = namedtuple("Act", ["lo", "hi", "node_on", "faces", "nf", "lo0", "hi0", "on0"])


def full_active(cell_offset, n_nodes, n_faces=None) -> "Act":
    """An active set with every cell, node and face in it."""
    n = np.diff(np.asarray(cell_offset, dtype=np.int64))
    if n_faces is None:
        raise ValueError("full_active needs n_faces")
    return Act(lo=np.zeros(n.size, np.int64), hi=n.astype(np.int64).copy(),
               node_on=np.ones(n_nodes, np.int64), faces=np.arange(n_faces, dtype=np.int64),
               nf=np.array([n_faces], dtype=np.int64), lo0=np.zeros(n.size, np.int64),
               hi0=n.astype(np.int64).copy(), on0=np.ones(n_nodes, np.int64))

OK = 0
SINGULAR_CELL = 1
SINGULAR_NODE = 2

Plan = namedtuple("Plan", [
    "n_cells", "n_nodes", "ch_off", "cell_ch",
    "pos_d", "pos_l", "pos_u",                  # tridiagonal entries per cell
    "ch_ncol", "ch_col", "pos_B",               # coupled node columns per channel
    "C_row", "C_cell", "C_pos",                 # node rows x end cells
    "D_row", "D_col", "D_pos",                  # node x node
    "perm", "kl", "ku",                         # band ordering and widths
    # floating manifold clusters: members (CSR by cluster), the root of each (the member
    # eliminated last), and the manifolds inside them (node indices, conductance)
    "cl_off", "cl_mem", "cl_root", "cf_i", "cf_j", "cf_g", "cf_ri", "cf_rj",
])

#: m: Thomas multipliers; dd: reciprocal pivots; X = (T^-1 B)^T (one row per coupled
#: column); AB, piv: band LU of S; up: the upper diagonal of T, gathered.
#: cl_fix: 1 for a floating cluster cut off from every active cell (its common pressure
#: is then held: no flow reaches it).
LinWork = namedtuple("LinWork", ["m", "dd", "X", "AB", "piv", "z", "rn", "up", "cl_fix"])


def make_plan_for(system) -> Plan:
    """:func:`make_plan` for a :class:`peelnet.discretise.System` (with its floating
    manifold clusters)."""
    K = system.kern
    nc = system.n_cells
    faces = np.flatnonzero(K.face_clu)
    cf = [(int(K.face_L[f]) - nc, int(K.face_R[f]) - nc, float(K.face_cond[f])) for f in faces]
    return make_plan(system.indptr, system.indices, nc, system.n_p, system.cell_offset,
                     clusters=system.clusters, cluster_faces=cf)


def make_plan(indptr, indices, n_cells, n_p, cell_offset, clusters=(),
              cluster_faces=()) -> Plan:
    """Analyse the pattern (restricted to the ``n_p`` pressure unknowns) once.

    ``clusters`` (lists of node indices) are floating manifold clusters whose internal
    manifolds, ``cluster_faces`` = ``[(i, j, conductance), ...]``, are *not* in the
    Jacobian data: :func:`factor` adds them after moving each cluster's common mode
    into its root row and column (see :func:`factor`).
    """
    n_nodes = n_p - n_cells
    n_ch = len(cell_offset) - 1
    cell_ch = np.repeat(np.arange(n_ch, dtype=np.int64), np.diff(cell_offset))
    pos_d = np.full(n_cells, -1, np.int64)
    pos_l = np.full(n_cells, -1, np.int64)
    pos_u = np.full(n_cells, -1, np.int64)
    couples: list[dict] = [dict() for _ in range(n_ch)]   # node col -> {cell: pos}
    for i in range(n_cells):
        c = cell_ch[i]
        lo, hi = cell_offset[c], cell_offset[c + 1]
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            if j == i:
                pos_d[i] = p
            elif j == i - 1 and j >= lo:
                pos_l[i] = p
            elif j == i + 1 and j < hi:
                pos_u[i] = p
            elif n_cells <= j < n_p:
                couples[c].setdefault(j - n_cells, {})[i] = p
            elif j < n_p:
                raise ValueError(f"cell {i} couples to cell {j} outside its channel")
    kmax = max([len(d) for d in couples] + [1])
    ch_ncol = np.array([len(d) for d in couples], np.int64)
    ch_col = np.full((n_ch, kmax), -1, np.int64)
    pos_B = np.full((n_cells, kmax), -1, np.int64)
    for c, d in enumerate(couples):
        for k, (col, cells) in enumerate(sorted(d.items())):
            ch_col[c, k] = col
            for i, p in cells.items():
                pos_B[i, k] = p
    C_row, C_cell, C_pos, D_row, D_col, D_pos = [], [], [], [], [], []
    for j in range(n_nodes):
        r = n_cells + j
        for p in range(indptr[r], indptr[r + 1]):
            col = indices[p]
            if col < n_cells:
                c = cell_ch[col]
                if col not in (cell_offset[c], cell_offset[c + 1] - 1):
                    raise ValueError(f"node row {j} couples to interior cell {col}")
                C_row.append(j), C_cell.append(col), C_pos.append(p)
            elif col < n_p:
                D_row.append(j), D_col.append(col - n_cells), D_pos.append(p)
    # pattern of S: D, plus (C row) x (coupled columns of that cell's channel)
    sr, sc = list(D_row), list(D_col)
    for j, i in zip(C_row, C_cell):
        c = cell_ch[i]
        for k in range(ch_ncol[c]):
            sr.append(j), sc.append(ch_col[c, k])
    sr += list(range(n_nodes))
    sc += list(range(n_nodes))
    for i, j, _ in cluster_faces:
        sr += [i, i, j, j]
        sc += [i, j, i, j]
    cl_off = np.zeros(len(clusters) + 1, np.int64)
    cl_off[1:] = np.cumsum([len(m) for m in clusters])
    cl_mem = np.array([j for m in clusters for j in m], dtype=np.int64)
    cl_root = np.zeros(len(clusters), np.int64)
    if n_nodes > 0:
        S = sp.csr_matrix((np.ones(len(sr)), (sr, sc)), shape=(n_nodes, n_nodes))
        order = reverse_cuthill_mckee((S + S.T).tocsr(), symmetric_mode=True)
        perm = np.empty(n_nodes, np.int64)
        perm[order] = np.arange(n_nodes)
        # each cluster's root is its member eliminated last: the root row (the sum of
        # the cluster's rows) then only ever receives small multiples of the others
        root_of = np.arange(n_nodes)
        for c, m in enumerate(clusters):
            r = max(m, key=lambda j: perm[j])
            cl_root[c] = r
            root_of[m] = r
        # the band must hold the transformed pattern: every entry of a member's row
        # (column) also lands in its root's row (column)
        r_, c_ = np.array(sr), np.array(sc)
        rr, rc = root_of[r_], root_of[c_]
        pr = perm[np.concatenate([r_, rr, r_, rr])]
        pc = perm[np.concatenate([c_, c_, rc, rc])]
        kl = int(max(0, np.max(pr - pc)))
        ku = int(max(0, np.max(pc - pr)))
    else:
        perm = np.zeros(0, np.int64)
        kl = ku = 0
    a = lambda x: np.array(x, dtype=np.int64)  # noqa: E731
    roots = set(int(r) for r in cl_root)
    return Plan(n_cells=n_cells, n_nodes=n_nodes, ch_off=np.asarray(cell_offset, np.int64),
                cell_ch=cell_ch, pos_d=pos_d, pos_l=pos_l, pos_u=pos_u, ch_ncol=ch_ncol,
                ch_col=ch_col, pos_B=pos_B, C_row=a(C_row), C_cell=a(C_cell), C_pos=a(C_pos),
                D_row=a(D_row), D_col=a(D_col), D_pos=a(D_pos), perm=perm, kl=kl, ku=ku,
                cl_off=cl_off, cl_mem=cl_mem, cl_root=cl_root,
                cf_i=a([f[0] for f in cluster_faces]), cf_j=a([f[1] for f in cluster_faces]),
                cf_g=np.array([f[2] for f in cluster_faces], dtype=float),
                cf_ri=a([int(f[0] in roots) for f in cluster_faces]),
                cf_rj=a([int(f[1] in roots) for f in cluster_faces]))


def make_work(plan: Plan) -> LinWork:
    n_nodes = plan.n_nodes
    bw = 2 * plan.kl + plan.ku + 1
    return LinWork(m=np.zeros(plan.n_cells), dd=np.zeros(plan.n_cells),
                   X=np.zeros((plan.pos_B.shape[1], plan.n_cells)),
                   AB=np.zeros((n_nodes, bw)), piv=np.zeros(n_nodes, np.int64),
                   z=np.zeros(plan.n_cells), rn=np.zeros(n_nodes), up=np.zeros(plan.n_cells),
                   cl_fix=np.zeros(plan.cl_root.size, np.int64))


@jit
def _tri_solve(o, e, m, rd, up, x):
    """In place: solve the factored tridiagonal of cells o..e-1 (``rd`` = 1/pivots,
    ``up`` the upper diagonal)."""
    for i in range(o + 1, e):
        x[i] -= m[i] * x[i - 1]
    x[e - 1] *= rd[e - 1]
    for i in range(e - 2, o - 1, -1):
        x[i] = (x[i] - up[i] * x[i + 1]) * rd[i]


@jit
def _cluster_transform(P, AB, kl, hb):
    """Move each floating cluster's common mode into its root row and column.

    With ``p_i = z_r + z_i`` (``z_r`` the common pressure, ``z_i`` the member's offset;
    ``z`` of the root is its pressure) the root column becomes the sum of the members'
    columns; the root row becomes the sum of the members' rows. The internal manifolds
    (``hb g (p_i - p_j)``, not in the Jacobian data) are zero on the common mode and
    cancel in the row sum exactly, so they are added afterwards to the offset rows and
    columns only: the root row keeps the cluster's small net exchange with the rest
    (dry channels, 1e-19 of a manifold) to full relative precision.
    """
    perm = P.perm
    for c in range(P.cl_root.size):
        R = perm[P.cl_root[c]]
        for k in range(P.cl_off[c], P.cl_off[c + 1]):
            M = perm[P.cl_mem[k]]
            if M == R:
                continue
            # column M into column R (rows that hold an entry in column M)
            for q in range(max(0, M - P.ku), min(AB.shape[0], M + kl + 1)):
                v = AB[q, M - q + kl]
                if v != 0.0:
                    AB[q, R - q + kl] += v
        for k in range(P.cl_off[c], P.cl_off[c + 1]):
            M = perm[P.cl_mem[k]]
            if M == R:
                continue
            for j in range(max(0, M - kl), min(AB.shape[0], M + P.ku + 1)):
                v = AB[M, j - M + kl]
                if v != 0.0:
                    AB[R, j - R + kl] += v
    for e in range(P.cf_g.size):
        i = P.cf_i[e]
        j = P.cf_j[e]
        g = hb * P.cf_g[e]
        I = perm[i]
        J = perm[j]
        ri = P.cf_ri[e] == 1
        rj = P.cf_rj[e] == 1
        if not ri:
            AB[I, kl] += g
        if not rj:
            AB[J, kl] += g
        if not ri and not rj:
            AB[I, J - I + kl] -= g
            AB[J, I - J + kl] -= g


@jit
def factor(P, W, Jd, A, hb):
    """Factor the Jacobian with data ``Jd`` over the active set ``A``. Returns a status
    code (0 = ok). Inactive cells are left out; an inactive node gets an identity row.
    ``hb`` scales the floating clusters' internal manifolds (not in ``Jd``; see
    :func:`_cluster_transform`)."""
    m, dd, X, AB, piv, up = W.m, W.dd, W.X, W.AB, W.piv, W.up
    n_ch = P.ch_off.size - 1
    for c in range(n_ch):
        if A.hi[c] <= A.lo[c]:
            continue
        o = P.ch_off[c] + A.lo[c]
        e = P.ch_off[c] + A.hi[c]
        d = Jd[P.pos_d[o]]
        rd = 1.0 / d
        dd[o] = rd
        m[o] = 0.0
        check = rd
        for i in range(o + 1, e):
            mi = Jd[P.pos_l[i]] * rd
            d = Jd[P.pos_d[i]] - mi * Jd[P.pos_u[i - 1]]
            rd = 1.0 / d
            m[i] = mi
            dd[i] = rd
            check += (d + rd) * 0.0     # a zero or non-finite pivot leaves inf or nan
        if not np.isfinite(check):
            return SINGULAR_CELL
        for i in range(o, e - 1):
            up[i] = Jd[P.pos_u[i]]
        # X = T^-1 B, column by column. A column of B is zero above its first coupled
        # cell (an end node couples to one end cell), so the forward sweep starts there;
        # two columns (a channel's two end nodes) share one backward sweep.
        nk = P.ch_ncol[c]
        for k in range(nk):
            Xk = X[k]
            first = e
            for i in range(o, e):
                p = P.pos_B[i, k]
                if p >= 0:
                    Xk[i] = Jd[p]
                    if first == e:
                        first = i
                else:
                    Xk[i] = 0.0
            for i in range(max(first, o) + 1, e):
                Xk[i] -= m[i] * Xk[i - 1]
            Xk[e - 1] *= dd[e - 1]
        k = 0
        while k + 1 < nk:
            Xa = X[k]
            Xb = X[k + 1]
            for i in range(e - 2, o - 1, -1):
                Xa[i] = (Xa[i] - up[i] * Xa[i + 1]) * dd[i]
                Xb[i] = (Xb[i] - up[i] * Xb[i + 1]) * dd[i]
            k += 2
        if k < nk:
            Xk = X[k]
            for i in range(e - 2, o - 1, -1):
                Xk[i] = (Xk[i] - up[i] * Xk[i + 1]) * dd[i]
    n = P.n_nodes
    if n == 0:
        return OK
    kl = P.kl
    ku = P.ku
    AB[:, :] = 0.0
    for e in range(P.D_row.size):
        r = P.perm[P.D_row[e]]
        AB[r, P.perm[P.D_col[e]] - r + kl] += Jd[P.D_pos[e]]
    for e in range(P.C_row.size):
        i = P.C_cell[e]
        c = P.cell_ch[i]
        loc = i - P.ch_off[c]
        if loc < A.lo[c] or loc >= A.hi[c]:
            continue                       # an inactive end cell: its face is sealed
        val = Jd[P.C_pos[e]]
        r = P.perm[P.C_row[e]]
        for k in range(P.ch_ncol[c]):
            AB[r, P.perm[P.ch_col[c, k]] - r + kl] -= val * X[k, i]
    for j in range(n):
        if A.node_on[j] == 0:
            r = P.perm[j]
            for q in range(AB.shape[1]):
                AB[r, q] = 0.0
            AB[r, kl] = 1.0
    if P.cl_root.size:
        _cluster_transform(P, AB, kl, hb)
        for c in range(P.cl_root.size):
            # a cluster whose channels are all outside the active set exchanges nothing:
            # its row sum is exactly zero; hold its common pressure
            R = P.perm[P.cl_root[c]]
            empty = True
            for q in range(AB.shape[1]):
                if AB[R, q] != 0.0:
                    empty = False
                    break
            W.cl_fix[c] = 1 if empty else 0
            if empty:
                AB[R, kl] = 1.0
    # banded LU with partial pivoting (rows stored in their own frame, offset kl)
    for k in range(n):
        p = k
        amax = abs(AB[k, kl])
        rmax = min(n, k + kl + 1)
        for r in range(k + 1, rmax):
            v = abs(AB[r, k - r + kl])
            if v > amax:
                amax = v
                p = r
        piv[k] = p
        if not (amax > 0.0 and np.isfinite(amax)):
            return SINGULAR_NODE
        jmax = min(n, k + kl + ku + 1)
        if p != k:
            for j in range(k, jmax):
                t = AB[k, j - k + kl]
                AB[k, j - k + kl] = AB[p, j - p + kl]
                AB[p, j - p + kl] = t
        pivot = AB[k, kl]
        for r in range(k + 1, rmax):
            lr = AB[r, k - r + kl] / pivot
            AB[r, k - r + kl] = lr
            if lr != 0.0:
                for j in range(k + 1, jmax):
                    AB[r, j - r + kl] -= lr * AB[k, j - k + kl]
    return OK


@jit
def solve_nodes(P, W, Jd, b, x, A):
    """First half of :func:`solve`: ``x[:n_cells] = T^-1 b_cells`` and the node unknowns.

    The cells still lack their node coupling, which :func:`back_substitute` subtracts;
    between the two the node increments may be changed (the stepper's potential-space
    node update), and the cell increments then follow consistently.
    """
    n_ch = P.ch_off.size - 1
    nc = P.n_cells
    for c in range(n_ch):
        o = P.ch_off[c]
        e = P.ch_off[c + 1]
        lo = o + A.lo[c]
        hi = o + A.hi[c]
        for i in range(o, e):
            x[i] = b[i] if lo <= i < hi else 0.0
        if hi > lo:
            _tri_solve(lo, hi, W.m, W.dd, W.up, x)
    n = P.n_nodes
    if n == 0:
        return
    rn = W.rn
    for j in range(n):
        rn[P.perm[j]] = b[nc + j] if A.node_on[j] != 0 else 0.0
    for e in range(P.C_row.size):
        rn[P.perm[P.C_row[e]]] -= Jd[P.C_pos[e]] * x[P.C_cell[e]]
    for c in range(P.cl_root.size):                  # root row: the cluster's row sum
        R = P.perm[P.cl_root[c]]
        for k in range(P.cl_off[c], P.cl_off[c + 1]):
            M = P.perm[P.cl_mem[k]]
            if M != R:
                rn[R] += rn[M]
        if W.cl_fix[c] == 1:
            rn[R] = 0.0
    kl = P.kl
    ku = P.ku
    AB = W.AB
    for k in range(n):
        p = W.piv[k]
        if p != k:
            t = rn[k]
            rn[k] = rn[p]
            rn[p] = t
        for r in range(k + 1, min(n, k + kl + 1)):
            rn[r] -= AB[r, k - r + kl] * rn[k]
    for k in range(n - 1, -1, -1):
        s = rn[k]
        for j in range(k + 1, min(n, k + kl + ku + 1)):
            s -= AB[k, j - k + kl] * rn[j]
        rn[k] = s / AB[k, kl]
    for j in range(n):
        x[nc + j] = rn[P.perm[j]]
    for c in range(P.cl_root.size):                  # offsets -> pressures
        zr = rn[P.perm[P.cl_root[c]]]
        for k in range(P.cl_off[c], P.cl_off[c + 1]):
            m = P.cl_mem[k]
            if m != P.cl_root[c]:
                x[nc + m] += zr


@jit
def back_substitute(P, W, x, A):
    """Second half of :func:`solve`: ``x_cells -= X x_nodes`` (active cells)."""
    n_ch = P.ch_off.size - 1
    nc = P.n_cells
    if P.n_nodes == 0:
        return
    for c in range(n_ch):
        lo = P.ch_off[c] + A.lo[c]
        hi = P.ch_off[c] + A.hi[c]
        for k in range(P.ch_ncol[c]):
            xn = x[nc + P.ch_col[c, k]]
            Xk = W.X[k]
            for i in range(lo, hi):
                x[i] -= Xk[i] * xn


@jit
def solve(P, W, Jd, b, x, A):
    """Solve ``J x = b`` over the active set with the factors in ``W`` (``b`` and ``x``
    may not alias); inactive unknowns get 0."""
    solve_nodes(P, W, Jd, b, x, A)
    back_substitute(P, W, x, A)


def solve_ref(indptr, indices, data, n_p, b):
    """scipy twin: solve the pressure block ``J[:n_p, :n_p] x = b`` with SuperLU."""
    from scipy.sparse.linalg import spsolve

    n = len(indptr) - 1
    J = sp.csr_matrix((data, indices, indptr), shape=(n, n))[:n_p, :n_p]
    return spsolve(J.tocsc(), b)
