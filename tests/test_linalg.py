"""The node solve: fill-reducing sparse LU of the Schur complement (orders, fill, the
checked pivots and their band fallback, clusters, active sets) against SuperLU and
against the band LU it replaces."""

import numpy as np
import pytest

import peelnet as pn
from peelnet import linalg
from peelnet.discretise import discretise
from peelnet.kernels import assemble

from netgen import CHANNEL, add_cluster_faces, binary_tree, ladder_array, random_network, square_lattice


def _jacobian(system, seed, hb=1e-2, dry_fraction=0.3):
    """Jacobian data ``dV - hb dF`` at a random state with wet and dry cells."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(0, 3e4, system.n_p)
    y[rng.random(system.n_p) < dry_fraction] = 0.0
    K = system.kern
    P = np.concatenate([y, system.bc_pressures(0.0)])
    out = [np.zeros(system.n_p), np.zeros(system.nnz), np.zeros(K.n_cells),
           np.zeros(system.nnz), np.zeros(system.n_bnd)]
    cache = [np.zeros(K.n_cells) for _ in range(3)]
    assemble(K, P, system.bc_flows(0.0), True, *out, *cache)
    return out[3] - hb * out[1]


def _solve(system, Jd, method="sparse", act=None, **kw):
    plan = linalg.make_plan_for(system, method=method, **kw)
    work = linalg.make_work(plan)
    if act is None:
        act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    code = linalg.factor(plan, work, Jd, act, 1e-2)
    x = np.zeros(system.n_p)
    J = system.csr(Jd)[:system.n_p, :system.n_p].tolil()
    add_cluster_faces(system, J, 1e-2)
    b = J.tocsr() @ (np.random.default_rng(0).normal(size=system.n_p) * 1e3)
    if code == 0:
        linalg.solve(plan, work, Jd, b, x, act)
    return code, x, b, plan, work


def _matrix(system, Jd, hb=1e-2):
    J = system.csr(Jd)[:system.n_p, :system.n_p].tolil()
    add_cluster_faces(system, J, hb)
    return J.tocsr()


def _backward_error(J, x, b):
    # rows of dry cells are ~1e-30 of wet ones: measure each row on its own scale
    return float(np.max(np.abs(J @ x - b) / (abs(J) @ np.abs(x) + np.abs(b))))


def valved_lattice(k=4, n_valves=3):
    """A lattice with valves on some channels, all driven by one free control node
    ``k`` fed through a control channel (its column of S is not dominant)."""
    net = square_lattice(k)
    net.add_inlet("kin", pressure=50e3)
    net.add_junction("k")
    net.add_junction("kend")
    net.add_channel("ctl1", "kin", "k", **CHANNEL)
    net.add_channel("ctl2", "k", "kend", **CHANNEL)
    for v, ch in enumerate([c for c in net.channels if c.startswith("h")][:n_valves]):
        net.add_valve(f"v{v}", channel=ch, span=(0.4, 0.6), control="k", coupling=0.5)
    return net


NETS = {
    "ladder": lambda: ladder_array(30),
    "lattice": lambda: square_lattice(7),
    "tree": lambda: binary_tree(6),
    "tree_sealed": lambda: binary_tree(6, leaves="sealed"),
    "random0": lambda: random_network(0, n_channels=40),
    "random1": lambda: random_network(1, n_channels=40, n_manifolds=10),
    "valves": valved_lattice,
}


@pytest.mark.parametrize("name", sorted(NETS))
@pytest.mark.parametrize("method", ["sparse", "band"])
def test_node_solve_matches_superlu(name, method):
    system = discretise(NETS[name](), cells=5)
    Jd = _jacobian(system, 3)
    code, x, b, plan, work = _solve(system, Jd, method)
    assert code == 0
    J = _matrix(system, Jd)
    assert _backward_error(J, x, b) < 1e-12
    if system.clusters:
        # floating clusters, dry: S assembled with g + eps is singular to round-off
        # (test_kernels checks these against exact arithmetic), and the root row of the
        # transformed S may have a zero diagonal: the band fallback pivots it
        assert method == "band" or plan.fb == 1
        return
    assert work.nfb[0] == 0 and work.mode[0] == plan.method   # no fallback needed
    ref = linalg.solve_ref(J.indptr, J.indices, J.data, system.n_p, b)
    wet = np.abs(J.diagonal()) > 1e-12 * np.abs(J.diagonal()).max()
    np.testing.assert_allclose(x[wet], ref[wet], rtol=1e-7, atol=1e-7 * np.abs(ref).max())


@pytest.mark.parametrize("leaves", ["outlet", "sealed"])
def test_tree_is_eliminated_without_fill(leaves):
    system = discretise(binary_tree(9, leaves=leaves), cells=3)
    plan = linalg.make_plan_for(system)
    st = linalg.factor_stats(plan)
    assert st["lu_nnz"] == st["s_nnz"]           # not one entry of fill
    assert st["flops"] == 2 * (st["nodes"] - 1)   # one division and one update per edge
    # the band it replaces holds the widest level
    assert st["band_entries"] > 50 * st["lu_nnz"]


def test_lattice_and_ladder_fill_is_small():
    lat = linalg.factor_stats(linalg.make_plan_for(discretise(square_lattice(30), 2)))
    assert lat["lu_nnz"] < 6 * lat["s_nnz"]            # measured 4.4
    assert lat["lu_nnz"] < lat["band_entries"] / 4
    lad = linalg.factor_stats(linalg.make_plan_for(discretise(ladder_array(300), 2)))
    assert lad["lu_nnz"] < 1.3 * lad["s_nnz"]          # measured 1.25


def test_random_patterns_against_symbolic_reference():
    """The filled pattern equals the nonzeros of a dense LU (no pivoting) of a random
    matrix with the permuted pattern (no cancellation with random values)."""
    for seed in range(3):
        system = discretise(random_network(seed, n_channels=30, n_manifolds=0), cells=2)
        plan = linalg.make_plan_for(system)
        n = plan.n_nodes
        rng = np.random.default_rng(seed)
        assert not system.clusters
        A = np.zeros((n, n))
        p = plan.perm
        A[p[plan.s_row], p[plan.s_col]] = rng.uniform(0.1, 1.0, plan.s_row.size)
        A[p[plan.s_col], p[plan.s_row]] = rng.uniform(0.1, 1.0, plan.s_row.size)
        A[np.arange(n), np.arange(n)] = n + 1.0                        # dominant: no pivots
        for k in range(n):                       # dense LU in place
            A[k + 1:, k] /= A[k, k]
            A[k + 1:, k + 1:] -= np.outer(A[k + 1:, k], A[k, k + 1:])
        dense = {(i, j) for i, j in zip(*np.nonzero(A))}
        rows = np.repeat(np.arange(n), np.diff(plan.lu_ptr))
        assert set(zip(rows.tolist(), plan.lu_col.tolist())) == dense


def test_valve_controls_are_eliminated_last():
    system = discretise(valved_lattice(), cells=4)
    plan = linalg.make_plan_for(system)
    k = system.free_nodes.index("k")
    assert plan.perm[k] == plan.n_nodes - 1
    assert plan.fb == 1                          # band fallback allocated (small, valves)


def _spoil_pivots(system, Jd, plan, nodes):
    """Make the Schur complement's diagonal at ``nodes`` ~1e-9 of itself (changing the
    node-node entries of the Jacobian only): diagonal pivots there are unstable while
    the matrix stays well conditioned enough for partial pivoting."""
    J = system.csr(Jd)[:system.n_p, :system.n_p].toarray()
    nc = system.n_cells
    S = J[nc:, nc:] - J[nc:, :nc] @ np.linalg.solve(J[:nc, :nc], J[:nc, nc:])
    Jd = Jd.copy()
    for j in nodes:
        e = np.flatnonzero((plan.D_row == j) & (plan.D_col == j))[0]
        Jd[plan.D_pos[e]] -= S[j, j] * (1 - 1e-9)
    return Jd


@pytest.mark.parametrize("fallback", [True, False])
def test_failed_pivot_check_falls_back_to_partial_pivoting(fallback):
    system = discretise(random_network(4, n_channels=24), cells=4)
    plan = linalg.make_plan_for(system)
    # every node whose column has an entry below its diagonal in the elimination order
    below = {int(r) for r, c in zip(plan.s_row, plan.s_col) if plan.perm[r] > plan.perm[c]}
    targets = sorted({int(c) for r, c in zip(plan.s_row, plan.s_col)
                      if plan.perm[r] > plan.perm[c] and int(r) in below})[:3]
    Jd = _spoil_pivots(system, _jacobian(system, 4), plan, targets)
    code, x, b, plan, work = _solve(system, Jd, "sparse", fallback=fallback)
    if not fallback:
        # never numbers from an unchecked factorisation: a status
        assert code == linalg.NEED_PIVOTING
        return
    assert code == 0 and work.nfb[0] == 1 and work.mode[0] == linalg.BAND
    J = _matrix(system, Jd)
    assert _backward_error(J, x, b) < 1e-11
    # the unchecked diagonal elimination would have been wrong by far more
    bad = linalg.make_work(plan)
    P2 = plan._replace(piv_tol=1e-300)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    if linalg.factor(P2, bad, Jd, act, 1e-2) == 0:
        xb = np.zeros(system.n_p)
        linalg.solve(P2, bad, Jd, b, xb, act)
        assert _backward_error(J, xb, b) > 1e3 * _backward_error(J, x, b)


def test_singular_node_system_reports_status():
    system = discretise(ladder_array(6), cells=3)
    Jd = _jacobian(system, 1)
    plan = linalg.make_plan_for(system)
    for e in range(plan.D_row.size):              # one node row made zero
        if plan.D_row[e] == 2:
            Jd[plan.D_pos[e]] = 0.0
    for e in range(plan.C_row.size):
        if plan.C_row[e] == 2:
            Jd[plan.C_pos[e]] = 0.0
    code, *_ = _solve(system, Jd, "sparse", fallback=False)
    assert code == linalg.SINGULAR_NODE


@pytest.mark.parametrize("name", ["lattice", "valves", "random1"])
def test_active_subset_sparse_equals_band(name):
    """Part of the cells and nodes out of the Newton system (identity rows)."""
    system = discretise(NETS[name](), cells=6)
    Jd = _jacobian(system, 5)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    rng = np.random.default_rng(5)
    act.hi[:] = rng.integers(0, 7, act.hi.size)
    act.node_on[rng.random(act.node_on.size) < 0.3] = 0
    xs = _solve(system, Jd, "sparse", act=act)
    xb = _solve(system, Jd, "band", act=act)
    assert xs[0] == 0 and xb[0] == 0
    np.testing.assert_allclose(xs[1], xb[1], rtol=1e-9, atol=1e-12 * np.abs(xb[1]).max())


def test_band_method_selectable_for_runs():
    runs = {}
    for m in ("sparse", "band"):
        net = ladder_array(5)        # a fresh network: its systems (and plans) are cached
        old = linalg.NODE_SOLVER
        linalg.NODE_SOLVER = m
        try:
            runs[m] = pn.simulate(net, 0.02, cells=8, save_at=[0.02])
        finally:
            linalg.NODE_SOLVER = old
        assert discretise(net, 8).memo["plan"].method == (linalg.SPARSE if m == "sparse"
                                                          else linalg.BAND)
    a, b = (runs[m].flow("c0", "end")[-1] for m in ("sparse", "band"))
    assert abs(a - b) <= 1e-6 * abs(b)
    with pytest.raises(ValueError, match="method"):
        linalg.make_plan_for(discretise(ladder_array(2), 2), method="dense")
