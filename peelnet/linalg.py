r"""Direct solver for the network Jacobian, exploiting its structure.

Unknowns are ordered cells (channel by channel) then free nodes, so the Jacobian is

.. math::  J = \begin{pmatrix} T & B \\ C & D \end{pmatrix}

with ``T`` block-diagonal of tridiagonals (one per channel), ``B`` the coupling of cells
to node columns (the channel's end nodes, and the control nodes of its valves), ``C``
the node rows' dependence on end cells, and ``D`` node-to-node terms (manifolds).
We eliminate the cells channel by channel (Thomas algorithm, no pivoting: with
Kirchhoff fluxes every cell column is diagonally dominant) and factor the Schur
complement ``S = D - C T^{-1} B`` on the node unknowns.

**Node solve (default, ``method="sparse"``).** ``S`` is factored as a sparse LU in a
fill-reducing order: multiple minimum degree on the pattern of ``S + S^T``
(SuperLU's ``MMD_AT_PLUS_A``, through :func:`scipy.sparse.linalg.splu`, at plan time
only), so a tree is eliminated leaves first with no fill at all, a lattice with the
fill of a minimum-degree order, an array with a few entries per node. The symbolic
factorisation (elimination tree, row patterns of ``L`` and ``U``) is computed once per
pattern in :func:`make_plan`; the numeric factorisation (row-by-row, IKJ, into the
fixed pattern) and the solves are compiled. Pivots are the diagonal ones, in a static
order that keeps them stable: without valves every column of ``J`` is diagonally
dominant, a property the Schur complement inherits and elimination preserves, so no
multiplier exceeds one; the columns that are not dominant (valve control nodes) are
ordered last. Every multiplier is still checked (``|l_ik| <= 1 / PIVOT_TOL``) and every
pivot must be finite and non-zero: when one fails the node system is refactored as a
band matrix with partial pivoting (the fallback, counted in ``LinWork.nfb``), or, when
the plan holds no band storage (it is allocated where valves or floating clusters
could need it: a cluster's root row, its net exchange, can have a zero diagonal),
:func:`factor` returns ``NEED_PIVOTING``. Numbers are never returned from an unchecked
factorisation.

**Band node solve (``method="band"``, and the fallback).** ``S`` after a reverse
Cuthill-McKee order, LU with partial pivoting: ``O(n bw^2)``. The bandwidth of a
lattice grows like its side, of a tree like its widest level.

Floating manifold clusters are kept exact in both: each cluster's common mode is moved
into its root row and column (see :func:`_cluster_transform`); the root is the member
eliminated last. Cost per factorisation and per solve is linear in the number of cells
(and in the fill of the node factor).

**Threads across channels (off by default).** The channels are independent: each
one's elimination, and its sweeps in a solve, write only its own cells. With a work
from ``make_work(plan, threads=True)`` (``simulate(..., threads=True)``) those loops are
numba ``prange`` loops over blocks of channels of equal work, with the serial
arithmetic per channel (the same bits); the node factor and solve stay serial. The
choice is made on the work's type when the caller compiles, so serial runs never
compile the parallel kernels (cold start) nor start a threading layer.

``factor`` and ``solve`` are compiled and return a status code; :func:`solve_ref` is a
scipy ``spsolve`` twin used in the tests.
"""

from __future__ import annotations

import os
from collections import namedtuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

import numba
from numba.extending import overload

from ._jit import jit

__all__ = ["Plan", "make_plan", "make_plan_for", "factor", "solve", "solve_ref", "LinWork",
           "LinWorkThreads", "make_work", "check_threads", "Act",
           "full_active", "NODE_SOLVER", "PIVOT_TOL"]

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
#: a diagonal pivot of the sparse node factor failed its check and no band fallback
#: is allocated
NEED_PIVOTING = 3

SPARSE = 0
BAND = 1

#: Node solver of new plans (``"sparse"`` or ``"band"``); :func:`make_plan` takes it
#: as ``method=``. A module switch so that benchmarks can run the band solver through
#: :func:`peelnet.simulate` unchanged.
NODE_SOLVER = "sparse"

#: Threshold of the diagonal-pivot check: a multiplier ``|l_ik|`` above
#: ``1 / PIVOT_TOL`` (the pivot smaller than ``PIVOT_TOL`` times an entry below it) is
#: refused (UMFPACK and MA48 use 0.001-0.1 for their threshold pivoting).
PIVOT_TOL = 1e-2

Plan = namedtuple("Plan", [
    "n_cells", "n_nodes", "ch_off", "cell_ch",
    "pos_d", "pos_l", "pos_u",                  # tridiagonal entries per cell
    "ch_ncol", "ch_col", "pos_B",               # coupled node columns per channel
    "C_row", "C_cell", "C_pos",                 # node rows x end cells
    "D_row", "D_col", "D_pos",                  # node x node
    # the pattern of S (node x node, CSR in node numbering): where each D entry and
    # each (C entry, coupled column) product lands, the diagonal, the row of each entry
    "s_ptr", "s_col", "s_row", "s_diag", "D_s", "C_s",
    "method", "piv_tol",
    # sparse LU: node -> position in the elimination order; filled pattern of L + U by
    # rows in that order (columns ascending), the diagonal's place in each row; where
    # each entry of S goes (the cluster transform included: up to 4 places)
    "perm", "lu_ptr", "lu_col", "lu_diag", "st_ptr", "st_pos",
    # band LU (method "band" or the fallback): reverse Cuthill-McKee order and widths;
    # fb = 1 when the band storage is allocated for the fallback
    "bperm", "kl", "ku", "fb",
    # floating manifold clusters: members (CSR by cluster), the root of each (the member
    # eliminated last), and the manifolds inside them (node indices, conductance), their
    # places in the sparse factor ((i,i), (j,j), (i,j), (j,i); -1 where not added)
    "cl_off", "cl_mem", "cl_root", "cf_i", "cf_j", "cf_g", "cf_ri", "cf_rj", "cf_pos",
    # the cluster of each node (-1: none)
    "cl_of",
])

#: m: Thomas multipliers; dd: reciprocal pivots; X = (T^-1 B)^T (one row per coupled
#: column); up: the upper diagonal of T, gathered. sv: the values of S (its pattern);
#: lu: the sparse node factor; wv: its dense row work vector; AB, piv: band LU of S
#: (empty unless allocated); z, rn: work vectors. mode[0]: which factor holds (0 sparse,
#: 1 band); nfb[0]: factorisations that fell back to the band.
#: cl_fix: 1 for a floating cluster cut off from every active cell (its common pressure
#: is then held: no flow reaches it).
LinWork = namedtuple("LinWork", ["m", "dd", "X", "up", "sv", "lu", "wv", "AB", "piv", "z",
                                 "rn", "mode", "nfb", "cl_fix"])
#: The same with ``blk``, the channel blocks of the threaded loops (see :func:`_split`):
#: a distinct type, so :func:`factor`, :func:`solve_nodes` and :func:`back_substitute`
#: compiled for it run the channels in parallel (see :func:`make_work`).
LinWorkThreads = namedtuple("LinWorkThreads", LinWork._fields + ("blk",))

#: Blocks of channels of a threaded loop (numba hands each thread an equal run of them)
N_BLOCKS = 64

#: Systems with fewer cells run the threaded loops serially: starting the threads costs
#: a few microseconds per loop, the work of 500-1000 cells (2 cores, measured: a
#: 512-cell ladder ran its solve slower threaded, a 1024-cell one 1.25x faster). A
#: compile-time constant of the threaded kernels.
PAR_MIN_CELLS = 2048


def make_plan_for(system, method=None, fallback="auto") -> Plan:
    """:func:`make_plan` for a :class:`peelnet.discretise.System` (with its floating
    manifold clusters; a system that has any is given the band solver unless
    ``method`` says otherwise)."""
    K = system.kern
    nc = system.n_cells
    if method is None and system.clusters and NODE_SOLVER == "sparse":
        # floating clusters: the band LU with partial pivoting. With the sparse one
        # (static pivots; a cluster's root row can have a zero diagonal) a random
        # network with two clusters ran off its steady state near it (3.7e-3 of its
        # largest flow at 30 s, 2e-4 at 10 s; seed 0 of tests/test_transient.py)
        method = "band"
    faces = np.flatnonzero(K.face_clu)
    cf = [(int(K.face_L[f]) - nc, int(K.face_R[f]) - nc, float(K.face_cond[f])) for f in faces]
    return make_plan(system.indptr, system.indices, nc, system.n_p, system.cell_offset,
                     clusters=system.clusters, cluster_faces=cf, method=method,
                     fallback=fallback)


def make_plan(indptr, indices, n_cells, n_p, cell_offset, clusters=(),
              cluster_faces=(), method=None, fallback="auto") -> Plan:
    """Analyse the pattern (restricted to the ``n_p`` pressure unknowns) once.

    ``clusters`` (lists of node indices) are floating manifold clusters whose internal
    manifolds, ``cluster_faces`` = ``[(i, j, conductance), ...]``, are *not* in the
    Jacobian data: :func:`factor` adds them after moving each cluster's common mode
    into its root row and column (see :func:`_cluster_transform`).

    ``method``: ``"sparse"`` (fill-reducing order, sparse LU with checked diagonal
    pivots) or ``"band"`` (RCM band LU with partial pivoting); default
    :data:`NODE_SOLVER`. ``fallback`` (sparse only): allocate the band storage that a
    failed pivot check falls back to -- ``True``, ``False``, or ``"auto"``: when the
    network has valve controls or floating clusters (the band solver's storage, as
    before). Without them every column of S is diagonally dominant, no multiplier
    exceeds one, and a failed check means a singular system: the storage, which grows
    like ``n bw`` (a lattice's side, a tree's widest level), is not allocated.
    """
    method = NODE_SOLVER if method is None else method
    if method not in ("sparse", "band"):
        raise ValueError(f"make_plan: method must be 'sparse' or 'band', not {method!r}")
    indptr = np.asarray(indptr, dtype=np.int64)
    indices = np.asarray(indices)
    cell_offset = np.asarray(cell_offset, dtype=np.int64)
    n_nodes = n_p - n_cells
    n_ch = len(cell_offset) - 1
    cell_ch = np.repeat(np.arange(n_ch, dtype=np.int64), np.diff(cell_offset))
    pos_d = np.full(n_cells, -1, np.int64)
    pos_l = np.full(n_cells, -1, np.int64)
    pos_u = np.full(n_cells, -1, np.int64)
    couples: list[dict] = [dict() for _ in range(n_ch)]   # node col -> {cell: pos}
    # the cell rows' entries, classified at once: diagonal, the channel's cell before and
    # after, a node column (the channel's ends, a valve control); any other cell is an error
    e_p = np.arange(indptr[0], indptr[n_cells], dtype=np.int64)          # entry
    e_i = np.repeat(np.arange(n_cells, dtype=np.int64), np.diff(indptr[:n_cells + 1]))
    e_j = np.asarray(indices[e_p], dtype=np.int64)                       # its column
    e_c = cell_ch[e_i]                                                   # its channel
    is_d = e_j == e_i
    is_l = (e_j == e_i - 1) & (e_j >= cell_offset[e_c])
    is_u = (e_j == e_i + 1) & (e_j < cell_offset[e_c + 1])
    pos_d[e_i[is_d]] = e_p[is_d]
    pos_l[e_i[is_l]] = e_p[is_l]
    pos_u[e_i[is_u]] = e_p[is_u]
    rest = ~(is_d | is_l | is_u) & (e_j < n_p)
    off = rest & (e_j < n_cells)
    if off.any():
        k = int(np.flatnonzero(off)[0])
        raise ValueError(f"cell {e_i[k]} couples to cell {e_j[k]} outside its channel")
    for k in np.flatnonzero(rest).tolist():
        couples[e_c[k]].setdefault(int(e_j[k]) - n_cells, {})[int(e_i[k])] = int(e_p[k])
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
    ends: list[set] = [set() for _ in range(n_ch)]       # node rows of a channel's ends
    for j in range(n_nodes):
        r = n_cells + j
        for p in range(indptr[r], indptr[r + 1]):
            col = indices[p]
            if col < n_cells:
                c = cell_ch[col]
                if col not in (cell_offset[c], cell_offset[c + 1] - 1):
                    raise ValueError(f"node row {j} couples to interior cell {col}")
                C_row.append(j), C_cell.append(col), C_pos.append(p)
                ends[c].add(j)
            elif col < n_p:
                D_row.append(j), D_col.append(col - n_cells), D_pos.append(p)
    a = lambda x: np.array(x, dtype=np.int64)  # noqa: E731
    C_row, C_cell, C_pos, D_row, D_col, D_pos = map(a, (C_row, C_cell, C_pos, D_row, D_col,
                                                        D_pos))
    # a column a channel couples to that is not one of its ends: a valve control (its
    # column of S is not diagonally dominant)
    late = sorted({int(ch_col[c, k]) for c in range(n_ch) for k in range(ch_ncol[c])
                   if int(ch_col[c, k]) not in ends[c]})
    # pattern of S: D, (C row) x (coupled columns of that cell's channel), the diagonal
    cc = cell_ch[C_cell] if C_cell.size else np.zeros(0, np.int64)
    C_cols = ch_col[cc] if C_cell.size else np.zeros((0, kmax), np.int64)   # (nC, kmax)
    cmask = C_cols >= 0
    sr = np.concatenate([D_row, np.repeat(C_row, cmask.sum(axis=1)), np.arange(n_nodes)])
    sc = np.concatenate([D_col, C_cols[cmask], np.arange(n_nodes)])
    S = sp.csr_matrix((np.ones(sr.size), (sr, sc)), shape=(n_nodes, n_nodes))
    S.sum_duplicates()
    S.sort_indices()
    s_ptr = S.indptr.astype(np.int64)
    s_col = S.indices.astype(np.int64)
    s_row = np.repeat(np.arange(n_nodes, dtype=np.int64), np.diff(s_ptr))
    s_key = s_row * max(n_nodes, 1) + s_col

    def s_index(r, c):
        return np.searchsorted(s_key, np.asarray(r, np.int64) * max(n_nodes, 1) +
                               np.asarray(c, np.int64)).astype(np.int64)

    D_s = s_index(D_row, D_col)
    C_s = np.full(C_cols.shape, -1, np.int64)
    if C_cols.size:
        C_s[cmask] = s_index(np.broadcast_to(C_row[:, None], C_cols.shape)[cmask],
                             C_cols[cmask])
    s_diag = s_index(np.arange(n_nodes), np.arange(n_nodes))

    cl_off = np.zeros(len(clusters) + 1, np.int64)
    cl_off[1:] = np.cumsum([len(m) for m in clusters])
    cl_mem = np.array([j for m in clusters for j in m], dtype=np.int64)
    cl_root = np.zeros(len(clusters), np.int64)
    cf_i = a([f[0] for f in cluster_faces])
    cf_j = a([f[1] for f in cluster_faces])
    if n_nodes:
        sym = (S + S.T).tocsr()
        border = reverse_cuthill_mckee(sym, symmetric_mode=True)
        bperm = np.empty(n_nodes, np.int64)
        bperm[border] = np.arange(n_nodes)
    else:
        bperm = np.zeros(0, np.int64)
    deg = np.diff(s_ptr)
    if method == "band":
        # each cluster's root is its member eliminated last: the root row (the sum of
        # the cluster's rows) then only ever receives small multiples of the others
        for c, m in enumerate(clusters):
            cl_root[c] = max(m, key=lambda j: bperm[j])
    else:
        for c, m in enumerate(clusters):          # provisional: the best connected
            cl_root[c] = max(m, key=lambda j: deg[j])
    root_of = np.arange(n_nodes)
    member = np.zeros(n_nodes, bool)
    for c, m in enumerate(clusters):
        root_of[m] = cl_root[c]
        member[m] = True
    nonroot = member & (root_of != np.arange(n_nodes))
    # the transformed pattern: every entry of a member's row (column) also lands in its
    # root's row (column); the internal manifolds on the offset rows and columns
    tr = [s_row, s_row, root_of[s_row], root_of[s_row]]
    tc = [s_col, root_of[s_col], s_col, root_of[s_col]]
    tk = [np.ones(s_row.size, bool), nonroot[s_col], nonroot[s_row],
          nonroot[s_row] & nonroot[s_col]]
    cf_ri = a([int(i == root_of[i]) for i in cf_i]) if n_nodes else a([])
    cf_rj = a([int(j == root_of[j]) for j in cf_j]) if n_nodes else a([])
    fr = [cf_i, cf_j, cf_i, cf_j]
    fc = [cf_i, cf_j, cf_j, cf_i]
    fk = [cf_ri == 0, cf_rj == 0, (cf_ri == 0) & (cf_rj == 0), (cf_ri == 0) & (cf_rj == 0)]
    allr = np.concatenate([x[k] for x, k in zip(tr + fr, tk + fk)] + [np.arange(n_nodes)])
    allc = np.concatenate([x[k] for x, k in zip(tc + fc, tk + fk)] + [np.arange(n_nodes)])
    if n_nodes:
        pr = bperm[allr]
        pc = bperm[allc]
        kl = int(max(0, np.max(pr - pc)))
        ku = int(max(0, np.max(pc - pr)))
    else:
        kl = ku = 0
    empty = np.zeros(0, np.int64)
    perm = np.arange(n_nodes, dtype=np.int64)
    lu_ptr, lu_col, lu_diag = np.zeros(1, np.int64), empty, empty
    st_ptr, st_pos = np.zeros(s_row.size + 1, np.int64), empty
    cf_pos = np.full((cf_i.size, 4), -1, np.int64)
    if method == "sparse" and n_nodes:
        T = sp.csr_matrix((np.ones(allr.size), (allr, allc)), shape=(n_nodes, n_nodes))
        order = _min_degree_order(T, late)
        for c, m in enumerate(clusters):          # the root after its members
            ms = set(int(j) for j in m)
            r = int(cl_root[c])
            seq = [j for j in order if j != r]
            last = max(k for k, j in enumerate(seq) if j in ms)
            order = np.array(seq[:last + 1] + [r] + seq[last + 1:], np.int64)
        perm[order] = np.arange(n_nodes)
        Tp = sp.csr_matrix((np.ones(allr.size), (perm[allr], perm[allc])),
                           shape=(n_nodes, n_nodes))
        Tp = ((Tp + Tp.T) != 0).tocsr()
        Tp.sort_indices()
        lu_ptr, lu_col, lu_diag = _symbolic(Tp.indptr.astype(np.int64),
                                            Tp.indices.astype(np.int64), n_nodes)
        lu_row = np.repeat(np.arange(n_nodes, dtype=np.int64), np.diff(lu_ptr))
        lu_key = lu_row * n_nodes + lu_col

        def lu_index(r, c):
            k = np.searchsorted(lu_key, perm[r] * n_nodes + perm[c])
            assert np.all(lu_key[k] == perm[r] * n_nodes + perm[c])
            return k.astype(np.int64)

        # S entry s -> its places in the factor (in the order of the band transform)
        src = np.concatenate([np.flatnonzero(k) for k in tk])
        dst = np.concatenate([lu_index(x[k], y[k]) for x, y, k in zip(tr, tc, tk)])
        o = np.argsort(src, kind="stable")
        st_pos = dst[o]
        st_ptr = np.zeros(s_row.size + 1, np.int64)
        st_ptr[1:] = np.cumsum(np.bincount(src, minlength=s_row.size))
        for q, (x, y, k) in enumerate(zip(fr, fc, fk)):
            cf_pos[k, q] = lu_index(x[k], y[k])
    fb = 0
    if method == "sparse" and n_nodes:
        fb = int(fallback is True or (fallback == "auto" and (len(late) > 0 or
                                                              len(clusters) > 0)))
    roots = set(int(r) for r in cl_root)
    cl_of = np.full(n_nodes, -1, np.int64)
    for c, m in enumerate(clusters):
        cl_of[np.asarray(m, np.int64)] = c
    assert all(int(i in roots) == ri for i, ri in zip(cf_i, cf_ri))
    return Plan(n_cells=n_cells, n_nodes=n_nodes, ch_off=np.asarray(cell_offset, np.int64),
                cell_ch=cell_ch, pos_d=pos_d, pos_l=pos_l, pos_u=pos_u, ch_ncol=ch_ncol,
                ch_col=ch_col, pos_B=pos_B, C_row=C_row, C_cell=C_cell, C_pos=C_pos,
                D_row=D_row, D_col=D_col, D_pos=D_pos,
                s_ptr=s_ptr, s_col=s_col, s_row=s_row, s_diag=s_diag, D_s=D_s, C_s=C_s,
                method=SPARSE if method == "sparse" else BAND, piv_tol=float(PIVOT_TOL),
                perm=perm, lu_ptr=lu_ptr, lu_col=lu_col, lu_diag=lu_diag, st_ptr=st_ptr,
                st_pos=st_pos, bperm=bperm, kl=kl, ku=ku, fb=fb,
                cl_off=cl_off, cl_mem=cl_mem, cl_root=cl_root, cf_i=cf_i, cf_j=cf_j,
                cf_g=np.array([f[2] for f in cluster_faces], dtype=float),
                cf_ri=cf_ri, cf_rj=cf_rj, cf_pos=cf_pos, cl_of=cl_of)


def _min_degree_order(T, late=()):
    """Elimination order (node indices, first eliminated first) of the pattern ``T``:
    multiple minimum degree on ``T + T^T`` (SuperLU's ``MMD_AT_PLUS_A``, read off a
    factorisation of a diagonally dominant matrix with that pattern: no pivoting, so
    the column order is the ordering itself), with the nodes ``late`` moved to the end
    in their relative order."""
    from scipy.sparse.linalg import splu

    n = T.shape[0]
    G = ((T + T.T) != 0).astype(float).tocsr()
    G.setdiag(0.0)
    G.eliminate_zeros()
    deg = np.asarray(G.sum(axis=1)).ravel()
    M = (sp.diags(deg + 1.0) - G).tocsc()
    lu = splu(M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options=dict(SymmetricMode=True))
    order = np.empty(n, np.int64)
    order[lu.perm_c] = np.arange(n)              # perm_c[j]: position of node j
    if len(late):
        is_late = np.zeros(n, bool)
        is_late[list(late)] = True
        order = np.concatenate([order[~is_late[order]], order[is_late[order]]])
    return order


@jit
def _symbolic(ptr, col, n):
    """Filled pattern of ``L + U`` of a matrix with the symmetric pattern ``(ptr, col)``
    (CSR, both triangles) eliminated in its own order without pivoting: rows of the
    result are ``L``'s row (ascending), the diagonal, then ``U``'s row (ascending).
    Elimination tree (Liu, with path compression), then each row of ``L`` as its row
    subtree; ``U`` is its transpose."""
    parent = np.full(n, -1, np.int64)
    anc = np.full(n, -1, np.int64)
    for i in range(n):
        for p in range(ptr[i], ptr[i + 1]):
            k = col[p]
            while k != -1 and k < i:
                nxt = anc[k]
                anc[k] = i
                if nxt == -1:
                    parent[k] = i
                k = nxt
    flag = np.full(n, -1, np.int64)
    lcnt = np.zeros(n, np.int64)
    ucnt = np.zeros(n, np.int64)
    for i in range(n):
        flag[i] = i
        for p in range(ptr[i], ptr[i + 1]):
            k = col[p]
            while k != -1 and k < i and flag[k] != i:
                flag[k] = i
                lcnt[i] += 1
                ucnt[k] += 1
                k = parent[k]
    rp = np.zeros(n + 1, np.int64)
    for i in range(n):
        rp[i + 1] = rp[i] + lcnt[i] + 1 + ucnt[i]
    cols = np.empty(rp[n], np.int64)
    diag = np.empty(n, np.int64)
    unext = np.empty(n, np.int64)
    for i in range(n):
        diag[i] = rp[i] + lcnt[i]
        cols[diag[i]] = i
        unext[i] = diag[i] + 1
    flag[:] = -1
    for i in range(n):                 # rows in order: U rows come out ascending
        flag[i] = i
        q = rp[i]
        for p in range(ptr[i], ptr[i + 1]):
            k = col[p]
            while k != -1 and k < i and flag[k] != i:
                flag[k] = i
                cols[q] = k
                q += 1
                cols[unext[k]] = i
                unext[k] += 1
                k = parent[k]
        cols[rp[i]:diag[i]] = np.sort(cols[rp[i]:diag[i]])
    return rp, cols, diag


def check_threads(threads) -> bool:
    """The ``threads`` switch as a bool; a clear ValueError for anything but a bool."""
    if not isinstance(threads, (bool, np.bool_)):
        raise ValueError(f"threads must be True or False, got {threads!r} (the thread count "
                         "is numba's: NUMBA_NUM_THREADS or numba.set_num_threads)")
    return bool(threads)


def _start_threads():
    """Start numba's threading layer, once per process, for the threaded kernels.

    GNU OpenMP (numba's ``omp`` layer, the one available here) lets a worker that waits
    for the next parallel loop spin first (``GOMP_SPINCOUNT`` 300000 unless
    ``OMP_WAIT_POLICY`` is set; 0 when it is passive). While another process held
    one of the 2 cores, that spinning and the thread it pushed off its core made a
    10^3-channel run 4-9x *slower* threaded than serial (the solve alone 20-40x);
    with passive waiting the same runs were 1.0-1.05x faster, and on an idle machine
    passive was as fast as spinning (1.1-1.15x; ``benchmarks/topology_scaling.py --part
    threads``). So unless ``OMP_WAIT_POLICY`` is set, the layer is started with
    ``OMP_WAIT_POLICY=passive``: libgomp reads it once, when numba loads it, and the
    variable is removed again (child processes do not inherit it). A layer already
    started (by other parallel numba code) keeps its policy."""
    try:
        numba.threading_layer()
        return
    except ValueError:                     # not started yet
        pass
    mine = "OMP_WAIT_POLICY" not in os.environ
    if mine:
        os.environ["OMP_WAIT_POLICY"] = "passive"
    try:
        numba.get_num_threads()            # starts the layer
    finally:
        if mine:
            os.environ.pop("OMP_WAIT_POLICY", None)


def make_work(plan: Plan, threads=False) -> LinWork:
    """Work arrays of the factor of ``plan``.

    ``threads=True`` (off by default) returns a :data:`LinWorkThreads`, for which the
    compiled callers run the per-channel loops (Thomas elimination and ``X = T^-1 B`` in
    :func:`factor`, the cell sweeps of :func:`solve_nodes` and :func:`back_substitute`)
    as numba ``prange`` loops over the channels. Every channel writes only its own cells
    and its arithmetic is the serial one, so the results are the same bits. The thread
    count is numba's for the calling thread: ``NUMBA_NUM_THREADS`` (read when numba is
    imported; by default the number of CPUs), or less after ``numba.set_num_threads(n)``.
    The threaded kernels are compiled (or loaded from the cache) only when first used
    with such a work: serial runs never compile them nor start numba's threading layer
    (``NUMBA_THREADING_LAYER`` picks one: tbb, omp or workqueue, the first available;
    workqueue allows one parallel caller at a time). The first threaded work starts the
    layer, with passive waiting unless ``OMP_WAIT_POLICY`` says otherwise (see
    :func:`_start_threads`)."""
    threads = check_threads(threads)
    if threads:
        _start_threads()
    n_nodes = plan.n_nodes
    band = plan.method == BAND or plan.fb == 1
    bw = 2 * plan.kl + plan.ku + 1
    W = LinWork(m=np.zeros(plan.n_cells), dd=np.zeros(plan.n_cells),
                X=np.zeros((plan.pos_B.shape[1], plan.n_cells)),
                up=np.zeros(plan.n_cells), sv=np.zeros(plan.s_col.size),
                lu=np.zeros(plan.lu_col.size), wv=np.zeros(n_nodes),
                AB=np.zeros((n_nodes, bw) if band else (0, 1)),
                piv=np.zeros(n_nodes if band else 0, np.int64),
                z=np.zeros(plan.n_cells), rn=np.zeros(n_nodes),
                mode=np.zeros(1, np.int64), nfb=np.zeros(1, np.int64),
                cl_fix=np.zeros(plan.cl_root.size, np.int64))
    if not threads:
        return W
    return LinWorkThreads(*W, blk=np.zeros(N_BLOCKS + 1, np.int64))


def factor_stats(plan: Plan) -> dict:
    """Size of the node factor: nodes, entries of S, of the sparse ``L + U`` (its fill
    over S), of the band storage, and the multiply-adds of one sparse numeric
    factorisation (an entry ``l_ik`` costs one division and ``|U row k|`` updates)."""
    out = dict(method="sparse" if plan.method == SPARSE else "band", nodes=plan.n_nodes,
               s_nnz=int(plan.s_col.size), lu_nnz=int(plan.lu_col.size),
               band_entries=int(plan.n_nodes * (2 * plan.kl + plan.ku + 1)),
               kl=plan.kl, ku=plan.ku, fallback_allocated=bool(plan.fb), flops=0)
    if plan.lu_col.size:
        rows = np.repeat(np.arange(plan.n_nodes), np.diff(plan.lu_ptr))
        ucnt = plan.lu_ptr[1:] - plan.lu_diag - 1
        k = plan.lu_col[plan.lu_col < rows]
        out["flops"] = int(k.size + ucnt[k].sum())
    return out


@jit
def _tri_solve(o, e, m, rd, up, x):
    """In place: solve the factored tridiagonal of cells o..e-1 (``rd`` = 1/pivots,
    ``up`` the upper diagonal)."""
    for i in range(o + 1, e):
        x[i] -= m[i] * x[i - 1]
    x[e - 1] *= rd[e - 1]
    for i in range(e - 2, o - 1, -1):
        x[i] = (x[i] - up[i] * x[i + 1]) * rd[i]


@jit(inline="always")
def _channel(c, ch_off, alo, ahi, pos_d, pos_l, pos_u, ch_ncol, pos_B, Jd, m, dd, up, X):
    """Thomas factorisation of the active cells of channel ``c`` and its rows of
    ``X = T^-1 B``; status. Writes only the channel's own cell range of ``m``, ``dd``,
    ``up`` and ``X[k]``, so channels may run in any order, or at once."""
    o = ch_off[c] + alo[c]
    e = ch_off[c] + ahi[c]
    d = Jd[pos_d[o]]
    rd = 1.0 / d
    dd[o] = rd
    m[o] = 0.0
    check = rd
    for i in range(o + 1, e):
        mi = Jd[pos_l[i]] * rd
        d = Jd[pos_d[i]] - mi * Jd[pos_u[i - 1]]
        rd = 1.0 / d
        m[i] = mi
        dd[i] = rd
        check += (d + rd) * 0.0     # a zero or non-finite pivot leaves inf or nan
    if not np.isfinite(check):
        return SINGULAR_CELL
    for i in range(o, e - 1):
        up[i] = Jd[pos_u[i]]
    # X = T^-1 B, column by column. A column of B is zero above its first coupled
    # cell (an end node couples to one end cell), so the forward sweep starts there;
    # two columns (a channel's two end nodes) share one backward sweep.
    nk = ch_ncol[c]
    for k in range(nk):
        Xk = X[k]
        first = e
        for i in range(o, e):
            p = pos_B[i, k]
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
    return OK


@jit(inline="always")
def _channels(P, W, Jd, A):
    """Thomas factorisation of every active channel and ``X = T^-1 B``; status."""
    for c in range(P.ch_off.size - 1):
        if A.hi[c] > A.lo[c]:
            if _channel(c, P.ch_off, A.lo, A.hi, P.pos_d, P.pos_l, P.pos_u, P.ch_ncol,
                        P.pos_B, Jd, W.m, W.dd, W.up, W.X) != OK:
                return SINGULAR_CELL
    return OK


@jit(inline="always")
def _channel_forward(c, ch_off, alo, ahi, b, x, m, dd, up):
    """``x = T^-1 b`` on the active cells of channel ``c``, 0 on its others."""
    o = ch_off[c]
    e = ch_off[c + 1]
    lo = o + alo[c]
    hi = o + ahi[c]
    for i in range(o, e):
        x[i] = b[i] if lo <= i < hi else 0.0
    if hi > lo:
        _tri_solve(lo, hi, m, dd, up, x)


@jit(inline="always")
def _cells_forward(P, W, b, x, A):
    """First part of :func:`solve_nodes`: ``x_cells = T^-1 b_cells``, channel by channel."""
    for c in range(P.ch_off.size - 1):
        _channel_forward(c, P.ch_off, A.lo, A.hi, b, x, W.m, W.dd, W.up)


@jit(inline="always")
def _channel_back(c, ch_off, alo, ahi, ch_ncol, ch_col, nc, X, x):
    """``x_cells -= X x_nodes`` on the active cells of channel ``c``."""
    lo = ch_off[c] + alo[c]
    hi = ch_off[c] + ahi[c]
    for k in range(ch_ncol[c]):
        xn = x[nc + ch_col[c, k]]
        Xk = X[k]
        for i in range(lo, hi):
            x[i] -= Xk[i] * xn


@jit(inline="always")
def _cells_back(P, W, x, A):
    """:func:`back_substitute`, channel by channel."""
    for c in range(P.ch_off.size - 1):
        _channel_back(c, P.ch_off, A.lo, A.hi, P.ch_ncol, P.ch_col, P.n_cells, W.X, x)


# ---------------------------------------------------------------------------------------
# threads across channels (off by default; see make_work)
# ---------------------------------------------------------------------------------------

@jit
def _split(P, A, blk):
    """``blk[0..nb]``: channel boundaries of ``nb = blk.size - 1`` consecutive blocks of
    about equal work (active cells plus 4 per channel). numba gives each thread an equal
    run of a parallel loop's indices: over channels, a tree filling its deepest level
    (its last half of channels) would leave one thread idle; over such blocks each
    thread gets its share of the active cells."""
    n_ch = P.ch_off.size - 1
    nb = blk.size - 1
    tot = 0
    for c in range(n_ch):
        tot += max(A.hi[c] - A.lo[c], 0) + 4
    blk[0] = 0
    b = 1
    acc = 0
    for c in range(n_ch):
        acc += max(A.hi[c] - A.lo[c], 0) + 4
        while b < nb and acc * nb >= b * tot:
            blk[b] = c + 1
            b += 1
    while b <= nb:
        blk[b] = n_ch
        b += 1


@jit(parallel=True)
def _channels_par(P, W, Jd, A):
    """:func:`_channels` with blocks of channels shared among threads (the same
    arithmetic per channel, so the same bits); serial below :data:`PAR_MIN_CELLS`
    cells; status."""
    if P.n_cells < PAR_MIN_CELLS:
        return _channels(P, W, Jd, A)
    ch_off, alo, ahi = P.ch_off, A.lo, A.hi
    pos_d, pos_l, pos_u, ch_ncol, pos_B = P.pos_d, P.pos_l, P.pos_u, P.ch_ncol, P.pos_B
    m, dd, up, X, blk = W.m, W.dd, W.up, W.X, W.blk
    _split(P, A, blk)
    bad = 0
    for j in numba.prange(blk.size - 1):
        f = 0
        for c in range(blk[j], blk[j + 1]):
            if ahi[c] > alo[c] and f == 0:
                if _channel(c, ch_off, alo, ahi, pos_d, pos_l, pos_u, ch_ncol, pos_B, Jd,
                            m, dd, up, X) != OK:
                    f = 1
        bad += f
    return SINGULAR_CELL if bad > 0 else OK


@jit(parallel=True)
def _cells_forward_par(P, W, b, x, A):
    """:func:`_cells_forward` with blocks of channels shared among threads."""
    if P.n_cells < PAR_MIN_CELLS:
        _cells_forward(P, W, b, x, A)
        return
    ch_off, alo, ahi = P.ch_off, A.lo, A.hi
    m, dd, up, blk = W.m, W.dd, W.up, W.blk
    _split(P, A, blk)
    for j in numba.prange(blk.size - 1):
        for c in range(blk[j], blk[j + 1]):
            _channel_forward(c, ch_off, alo, ahi, b, x, m, dd, up)


@jit(parallel=True)
def _cells_back_par(P, W, x, A):
    """:func:`_cells_back` with blocks of channels shared among threads."""
    if P.n_cells < PAR_MIN_CELLS:
        _cells_back(P, W, x, A)
        return
    ch_off, alo, ahi, ch_ncol, ch_col = P.ch_off, A.lo, A.hi, P.ch_ncol, P.ch_col
    nc = P.n_cells
    X, blk = W.X, W.blk
    _split(P, A, blk)
    for j in numba.prange(blk.size - 1):
        for c in range(blk[j], blk[j + 1]):
            _channel_back(c, ch_off, alo, ahi, ch_ncol, ch_col, nc, X, x)


def _threaded(W) -> bool:
    """Whether the numba type of a LinWork is the threaded one (its ``blk`` field):
    the choice of kernel is made on the type, when the caller is compiled, so a caller
    compiled for the serial work never compiles (or loads) a parallel kernel."""
    if isinstance(W, numba.types.BaseNamedTuple):
        return "blk" in W.fields
    if isinstance(W, numba.types.StructRef):
        return "blk" in W.field_dict
    return False


def _eliminate(P, W, Jd, A):
    """Compiled code only: :func:`_channels` or :func:`_channels_par` by the type of
    ``W``."""
    raise NotImplementedError


def _forward(P, W, b, x, A):
    """Compiled code only: :func:`_cells_forward` or its threaded twin."""
    raise NotImplementedError


def _back(P, W, x, A):
    """Compiled code only: :func:`_cells_back` or its threaded twin."""
    raise NotImplementedError


@overload(_eliminate, inline="always")
def _eliminate_impl(P, W, Jd, A):
    if _threaded(W):
        return lambda P, W, Jd, A: _channels_par(P, W, Jd, A)
    return lambda P, W, Jd, A: _channels(P, W, Jd, A)


@overload(_forward, inline="always")
def _forward_impl(P, W, b, x, A):
    if _threaded(W):
        return lambda P, W, b, x, A: _cells_forward_par(P, W, b, x, A)
    return lambda P, W, b, x, A: _cells_forward(P, W, b, x, A)


@overload(_back, inline="always")
def _back_impl(P, W, x, A):
    if _threaded(W):
        return lambda P, W, x, A: _cells_back_par(P, W, x, A)
    return lambda P, W, x, A: _cells_back(P, W, x, A)


@jit
def _schur_values(P, W, Jd, A):
    """``W.sv`` = the values of ``S = D - C X`` on its pattern; an inactive node's row
    becomes an identity row."""
    sv = W.sv
    X = W.X
    sv[:] = 0.0
    for e in range(P.D_row.size):
        sv[P.D_s[e]] += Jd[P.D_pos[e]]
    for e in range(P.C_row.size):
        i = P.C_cell[e]
        c = P.cell_ch[i]
        loc = i - P.ch_off[c]
        if loc < A.lo[c] or loc >= A.hi[c]:
            continue                       # an inactive end cell: its face is sealed
        val = Jd[P.C_pos[e]]
        for k in range(P.ch_ncol[c]):
            sv[P.C_s[e, k]] -= val * X[k, i]
    for j in range(P.n_nodes):
        if A.node_on[j] == 0:
            for q in range(P.s_ptr[j], P.s_ptr[j + 1]):
                sv[q] = 0.0
            sv[P.s_diag[j]] = 1.0


@jit
def _sparse_values(P, W, hb):
    """The transformed S (cluster common modes in the root rows and columns, internal
    manifolds on the offsets, held clusters) into the sparse factor's pattern."""
    lu = W.lu
    sv = W.sv
    lu[:] = 0.0
    for s in range(sv.size):
        v = sv[s]
        if v != 0.0:
            for q in range(P.st_ptr[s], P.st_ptr[s + 1]):
                lu[P.st_pos[q]] += v
    for e in range(P.cf_g.size):
        g = hb * P.cf_g[e]
        for q in range(4):
            p = P.cf_pos[e, q]
            if p >= 0:
                lu[p] += g if q < 2 else -g
    for c in range(P.cl_root.size):
        # a cluster whose channels are all outside the active set exchanges nothing:
        # its row sum is exactly zero; hold its common pressure
        R = P.perm[P.cl_root[c]]
        empty = True
        for q in range(P.lu_ptr[R], P.lu_ptr[R + 1]):
            if lu[q] != 0.0:
                empty = False
                break
        W.cl_fix[c] = 1 if empty else 0
        if empty:
            lu[P.lu_diag[R]] = 1.0


@jit
def _sparse_lu(ptr, col, diag, lu, w, tol):
    """Row-by-row (IKJ) LU without pivoting in the filled pattern ``(ptr, col, diag)``:
    ``L`` (unit diagonal, strictly lower part) and ``U`` overwrite ``lu``. Refuses
    (``NEED_PIVOTING``) a multiplier above ``1 / tol`` -- the threshold-pivoting test of
    the diagonal pivot -- and (``SINGULAR_NODE``) a zero or non-finite pivot."""
    n = diag.size
    lmax = 1.0 / tol
    for i in range(n):
        for p in range(ptr[i], ptr[i + 1]):
            w[col[p]] = lu[p]
        for p in range(ptr[i], diag[i]):
            k = col[p]
            lik = w[k] / lu[diag[k]]
            if not abs(lik) <= lmax:       # also catches nan
                return NEED_PIVOTING
            w[k] = lik
            if lik != 0.0:
                for q in range(diag[k] + 1, ptr[k + 1]):
                    w[col[q]] -= lik * lu[q]
        for p in range(ptr[i], ptr[i + 1]):
            lu[p] = w[col[p]]
        d = lu[diag[i]]
        if not (d != 0.0 and np.isfinite(d)):
            return SINGULAR_NODE
    return OK


@jit
def _sparse_solve(ptr, col, diag, lu, x):
    """In place: ``x <- U^-1 L^-1 x`` with the factor of :func:`_sparse_lu`."""
    n = diag.size
    for i in range(n):
        s = x[i]
        for p in range(ptr[i], diag[i]):
            s -= lu[p] * x[col[p]]
        x[i] = s
    for i in range(n - 1, -1, -1):
        s = x[i]
        for p in range(diag[i] + 1, ptr[i + 1]):
            s -= lu[p] * x[col[p]]
        x[i] = s / lu[diag[i]]


@jit
def _cluster_transform(P, AB, kl, hb):
    """Move each floating cluster's common mode into its root row and column (band
    storage in the order ``P.bperm``; the sparse factor does the same through the places
    ``P.st_pos`` and ``P.cf_pos`` computed at plan time).

    With ``p_i = z_r + z_i`` (``z_r`` the common pressure, ``z_i`` the member's offset;
    ``z`` of the root is its pressure) the root column becomes the sum of the members'
    columns; the root row becomes the sum of the members' rows. The internal manifolds
    (``hb g (p_i - p_j)``, not in the Jacobian data) are zero on the common mode and
    cancel in the row sum exactly, so they are added afterwards to the offset rows and
    columns only: the root row keeps the cluster's small net exchange with the rest
    (dry channels, 1e-19 of a manifold) to full relative precision.
    """
    perm = P.bperm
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
def _band_factor(P, W, hb):
    """Band LU with partial pivoting of the transformed S (from ``W.sv``); status."""
    AB, piv = W.AB, W.piv
    n = P.n_nodes
    kl = P.kl
    ku = P.ku
    perm = P.bperm
    AB[:, :] = 0.0
    for s in range(W.sv.size):
        r = perm[P.s_row[s]]
        AB[r, perm[P.s_col[s]] - r + kl] += W.sv[s]
    if P.cl_root.size:
        _cluster_transform(P, AB, kl, hb)
        for c in range(P.cl_root.size):
            # a cluster whose channels are all outside the active set exchanges nothing:
            # its row sum is exactly zero; hold its common pressure
            R = perm[P.cl_root[c]]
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
def _band_solve(P, W, rn):
    """In place: ``rn <- S^-1 rn`` with the band factor (``rn`` in band order)."""
    n = P.n_nodes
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


@jit
def factor(P, W, Jd, A, hb):
    """Factor the Jacobian with data ``Jd`` over the active set ``A``. Returns a status
    code (0 = ok). Inactive cells are left out; an inactive node gets an identity row.
    ``hb`` scales the floating clusters' internal manifolds (not in ``Jd``; see
    :func:`_cluster_transform`). The sparse node factor falls back to the band one when
    a pivot check fails and the band storage exists (``W.nfb`` counts it)."""
    code = _eliminate(P, W, Jd, A)
    if code != OK or P.n_nodes == 0:
        return code
    _schur_values(P, W, Jd, A)
    if P.method == SPARSE:
        _sparse_values(P, W, hb)
        code = _sparse_lu(P.lu_ptr, P.lu_col, P.lu_diag, W.lu, W.wv, P.piv_tol)
        if code == OK:
            W.mode[0] = SPARSE
            return OK
        if W.AB.shape[0] == 0:
            return code
        W.nfb[0] += 1
    W.mode[0] = BAND
    return _band_factor(P, W, hb)


@jit
def solve_nodes(P, W, Jd, b, x, A):
    """First half of :func:`solve`: ``x[:n_cells] = T^-1 b_cells`` and the node unknowns.

    The cells still lack their node coupling, which :func:`back_substitute` subtracts;
    between the two the node increments may be changed (the stepper's potential-space
    node update), and the cell increments then follow consistently.
    """
    nc = P.n_cells
    _forward(P, W, b, x, A)
    n = P.n_nodes
    if n == 0:
        return
    sparse = W.mode[0] == SPARSE
    perm = P.perm if sparse else P.bperm
    rn = W.rn
    for j in range(n):
        rn[perm[j]] = b[nc + j] if A.node_on[j] != 0 else 0.0
    ncl = P.cl_root.size
    exact = ncl > 0 and b.size >= nc + n + ncl
    if exact:
        # root row: the cluster's row sum, its right-hand side the cluster's net
        # residual as the kernel summed it over the faces leaving the cluster
        # (``b[n_p + c]``, see kernels.assemble_step). Summing the members' entries
        # instead cancels their manifolds' fluxes only to rounding: ~1e-16 of
        # h g dp, against a net inflow through dry peeling faces of ~1e-30 m^3 --
        # the cluster's common pressure then jumped by kPa from one iterate to the next.
        for c in range(ncl):
            rn[perm[P.cl_root[c]]] = b[nc + n + c]
        for e in range(P.C_row.size):
            r = P.C_row[e]
            v = Jd[P.C_pos[e]] * x[P.C_cell[e]]
            c = P.cl_of[r]
            if c >= 0 and r != P.cl_root[c]:
                rn[perm[P.cl_root[c]]] -= v
            rn[perm[r]] -= v
    else:
        for e in range(P.C_row.size):
            rn[perm[P.C_row[e]]] -= Jd[P.C_pos[e]] * x[P.C_cell[e]]
    for c in range(ncl):                             # root row: the cluster's row sum
        R = perm[P.cl_root[c]]
        if not exact:
            for k in range(P.cl_off[c], P.cl_off[c + 1]):
                M = perm[P.cl_mem[k]]
                if M != R:
                    rn[R] += rn[M]
        if W.cl_fix[c] == 1:
            rn[R] = 0.0
    if sparse:
        _sparse_solve(P.lu_ptr, P.lu_col, P.lu_diag, W.lu, rn)
    else:
        _band_solve(P, W, rn)
    for j in range(n):
        x[nc + j] = rn[perm[j]]
    for c in range(P.cl_root.size):                  # offsets -> pressures
        zr = rn[perm[P.cl_root[c]]]
        for k in range(P.cl_off[c], P.cl_off[c + 1]):
            m = P.cl_mem[k]
            if m != P.cl_root[c]:
                x[nc + m] += zr


@jit
def back_substitute(P, W, x, A):
    """Second half of :func:`solve`: ``x_cells -= X x_nodes`` (active cells)."""
    if P.n_nodes == 0:
        return
    _back(P, W, x, A)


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
