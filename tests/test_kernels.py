"""Compiled kernels against their numpy twins; Jacobian against finite differences;
the structured direct solver against SuperLU."""

import numpy as np
import pytest

import peelnet as pn
from peelnet import linalg
from peelnet.discretise import discretise
from peelnet.kernels import assemble, assemble_ref, boundary_flux

from netgen import add_cluster_faces, random_network


def _state(system, seed, dry_fraction=0.3):
    rng = np.random.default_rng(seed)
    y = rng.uniform(0, 3e4, system.n_p)
    y[rng.random(system.n_p) < dry_fraction] = 0.0
    y[rng.random(system.n_p) < 0.05] *= -0.2    # some suction
    return y


def _eval(system, y, t=0.0, jac=True):
    K = system.kern
    P = np.concatenate([y, system.bc_pressures(t)])
    q = system.bc_flows(t)
    out = dict(F=np.zeros(system.n_p), dF=np.zeros(system.nnz), V=np.zeros(system.n_p),
               dV=np.zeros(system.nnz), bflux=np.zeros(system.n_bnd))
    cache = [np.zeros(K.n_cells) for _ in range(3)]
    assemble(K, P, q, jac, out["F"], out["dF"], out["V"], out["dV"], out["bflux"], *cache)
    return out, P, q


@pytest.mark.parametrize("seed", range(6))
def test_assemble_matches_numpy_twin(seed):
    system = discretise(random_network(seed, prewet_fraction=0.5), cells=6)
    y = _state(system, seed)
    out, P, q = _eval(system, y)
    F, dF, V, dV, bflux = assemble_ref(system.kern, P, q, system.nnz)
    for name, ref in (("F", F), ("dF", dF), ("V", V), ("dV", dV), ("bflux", bflux)):
        got = out[name]
        scale = np.max(np.abs(ref)) or 1.0
        assert np.max(np.abs(got - ref)) <= 1e-12 * scale, name


def test_boundary_flux_kernel_matches_assemble():
    system = discretise(random_network(2), cells=5)
    out, P, q = _eval(system, _state(system, 2))
    bf = np.zeros(system.n_bnd)
    boundary_flux(system.kern, P, bf)
    np.testing.assert_allclose(bf, out["bflux"], rtol=1e-13, atol=1e-30)


def _residual(system, y, hb):
    out, _, _ = _eval(system, y, jac=False)
    r = -hb * out["F"]
    r += out["V"]                      # (cells and chambers; zero for junctions)
    return r


def _fd_check(system, y, hb=1e-3):
    out, _, _ = _eval(system, y)
    J = system.csr(out["dV"] - hb * out["dF"])[:system.n_p, :system.n_p].toarray()
    Jfd = np.zeros_like(J)
    for j in range(system.n_p):
        h = 1e-6 * max(abs(y[j]), 1.0)
        e = np.zeros(system.n_p)
        e[j] = h
        Jfd[:, j] = (_residual(system, y + e, hb) - _residual(system, y - e, hb)) / (2 * h)
    # FD of rows holding stiff manifold fluxes is rounding-limited at ~1e-6 of the row
    # scale; a wrong derivative shows up at O(1)
    rowscale = np.maximum(np.abs(J).max(axis=1, keepdims=True), 1e-300)
    return np.max(np.abs(J - Jfd) / rowscale)


@pytest.mark.parametrize("seed", range(4))
def test_jacobian_matches_finite_differences(seed):
    system = discretise(random_network(seed), cells=6)
    assert _fd_check(system, _state(system, seed)) < 1e-5


def test_jacobian_near_a_front():
    """States from a real filling run: a dry front inside the channel."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, radius=0.25e-3, compliance=2.11e-12)
    res = pn.simulate(net, 0.05, cells=24, save_at=[0.005, 0.02])
    system = discretise(net, 24)
    for k in (1, 2):
        y = res.pressure("c")[k]
        assert np.any(y < 1.0) and np.any(y > 1e4)       # wet and dry cells
        assert _fd_check(system, y) < 1e-5


@pytest.mark.parametrize("seed", range(8))
def test_structured_solver_matches_superlu(seed):
    system = discretise(random_network(seed, n_channels=20 + seed), cells=4 + seed)
    out, _, _ = _eval(system, _state(system, seed))
    Jd = out["dV"] - 1e-2 * out["dF"]
    plan = linalg.make_plan(system.indptr, system.indices, system.n_cells, system.n_p,
                            system.cell_offset)
    work = linalg.make_work(plan)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    assert linalg.factor(plan, work, Jd, act, 1e-2) == 0
    J = system.csr(Jd)[:system.n_p, :system.n_p]
    x_true = np.random.default_rng(seed).normal(size=system.n_p) * 1e3
    b = J @ x_true
    x = np.zeros(system.n_p)
    linalg.solve(plan, work, Jd, b, x, act)
    ref = linalg.solve_ref(system.indptr, system.indices, Jd, system.n_p, b)

    def backward_error(z):
        # rows of dry cells are ~1e-30 of wet ones: measure each row on its own scale
        r = np.abs(J @ z - b)
        scale = abs(J) @ np.abs(z) + np.abs(b)
        return float(np.max(r / scale))

    assert backward_error(x) < 1e-12
    assert backward_error(ref) < 1e-12
    # both are solutions of the same well-posed wet part
    wet = np.abs(J.diagonal()) > 1e-12 * np.abs(J.diagonal()).max()
    np.testing.assert_allclose(x[wet], ref[wet], rtol=1e-6, atol=1e-6 * np.abs(ref).max())


def test_singular_matrix_reports_status():
    system = discretise(random_network(0), cells=4)
    plan = linalg.make_plan(system.indptr, system.indices, system.n_cells, system.n_p,
                            system.cell_offset)
    work = linalg.make_work(plan)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    assert linalg.factor(plan, work, np.zeros(system.nnz), act, 1.0) != 0


def test_sealed_end_has_no_unknown_and_no_face():
    net = pn.Network()
    net.add_inlet("in", pressure=1e4)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=1e-2, radius=2e-4, compliance=1e-12)
    system = discretise(net, 10)
    assert system.n_p == 10 and system.n_faces == 10
    assert system.node_slot["end"] == 9


@pytest.mark.parametrize("seed", range(4))
def test_fused_step_kernel_equals_assemble(seed):
    """assemble_step = (V - Vhist - hb F, dV - hb dF) from assemble."""
    from peelnet.kernels import assemble_step

    system = discretise(random_network(seed, prewet_fraction=0.5), cells=5)
    y = _state(system, seed)
    out, P, q = _eval(system, y)
    hb = 3e-3
    vhist = np.random.default_rng(seed).uniform(0, 1e-12, system.n_cells)
    K = system.kern
    R = np.zeros(system.n_p)
    Jd = np.zeros(system.nnz)
    V = np.zeros(K.n_cells)
    bf = np.zeros(system.n_bnd)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    dVJ = np.zeros(K.n_cells)
    assemble_step(K, act, P, q, True, hb, hb, vhist, R, Jd, V, bf, np.zeros(K.n_cells),
                  np.zeros(K.n_cells), dVJ, np.zeros(K.n_cells))
    ref_R = -hb * out["F"]
    ref_R[:K.n_cells] += out["V"][:K.n_cells] - vhist
    np.testing.assert_allclose(R, ref_R, rtol=1e-12, atol=1e-12 * np.abs(ref_R).max())
    ref_J = out["dV"] - hb * out["dF"]
    # manifolds inside floating clusters are left to the linear solver
    _add_cluster_faces(system, Jd, hb)
    np.testing.assert_allclose(Jd, ref_J, rtol=1e-12, atol=1e-12 * np.abs(ref_J).max())
    np.testing.assert_allclose(bf, out["bflux"], rtol=1e-12, atol=1e-30)
    # the storage derivatives it reports are the diagonal of dV
    diag = out["dV"][K.cell_pos[:, 0]]
    np.testing.assert_allclose(dVJ, diag, rtol=1e-14, atol=0)


def _add_cluster_faces(system, Jd, hb):
    K = system.kern
    for f in np.flatnonzero(K.face_clu):
        g = hb * K.face_cond[f]
        for col, val in ((0, g), (1, -g), (2, -g), (3, g)):
            Jd[K.face_pos[f, col]] += val


def ladder(stages=2, n=3, channel_length=10e-3):
    """inlet -> manifold -> n channels -> (floating middle manifolds -> n channels)* ->
    manifold -> outlet."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    cols = [chr(ord("a") + s) for s in range(stages + 1)]
    for i in range(n):
        for c in cols:
            net.add_junction(f"{c}{i}")
    for i in range(n):
        for c in cols:
            if i:
                net.add_manifold(f"m{c}{i}", f"{c}{i - 1}", f"{c}{i}", length=1e-3,
                                 radius=1e-3)
        for s in range(stages):
            net.add_channel(f"s{s}_{i}", f"{cols[s]}{i}", f"{cols[s + 1]}{i}",
                            length=channel_length, radius=0.25e-3, compliance=2.11e-12)
    net.add_manifold("min", "in", "a0", length=1e-3, radius=1e-3)
    net.add_manifold("mout", f"{cols[-1]}{n - 1}", "out", length=1e-3, radius=1e-3)
    return net


def test_floating_manifold_cluster_is_found():
    system = discretise(ladder(stages=3, n=4), cells=4)
    names = [sorted(system.free_nodes[j] for j in c) for c in system.clusters]
    # the inlet and outlet manifolds are pinned to a boundary; the middle ones float
    assert sorted(names) == [["b0", "b1", "b2", "b3"], ["c0", "c1", "c2", "c3"]]
    K = system.kern
    assert K.face_clu.sum() == 2 * 3          # the manifolds inside the two clusters


@pytest.mark.parametrize("method", ["sparse", "band"])
@pytest.mark.parametrize("active", ["wet", "dry"])
def test_cluster_solve_is_exact_where_plain_elimination_is_singular(active, method):
    """A floating cluster tied to the rest by dry channels (conductance ~1e-19 of a
    manifold): the solution of the linear system, computed exactly (mpmath, 60 digits)
    from the unrounded parts, is matched component by component to ~1e-15; assembling
    ``g + eps`` in floating point loses it (condition ~1e18)."""
    import mpmath

    from peelnet.kernels import assemble_step

    system = discretise(ladder(stages=2, n=3), cells=4)
    K = system.kern
    rng = np.random.default_rng(1)
    y = np.zeros(system.n_p)
    if active == "wet":                    # first stage partly wet, second dry
        for c, ch in enumerate(system.channels):
            if ch.startswith("s0"):
                sl = system.cells_of(ch)
                y[sl] = np.linspace(2.5e4, 0.0, sl.stop - sl.start) * rng.uniform(0.5, 1)
    P = np.concatenate([y, system.bc_pressures(0.0)])
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    hb = 1e-6
    R = np.zeros(system.n_p)
    Jd = np.zeros(system.nnz)
    V0 = np.zeros(K.n_cells)
    z = np.zeros(K.n_cells)
    assemble_step(K, act, P, np.zeros(0), False, 0.0, 0.0, np.zeros(K.n_cells), R, Jd, V0,
                  np.zeros(system.n_bnd), z.copy(), z.copy(), z.copy(), z.copy())
    assemble_step(K, act, P, np.zeros(0), True, hb, hb, V0 * 0.999, R, Jd,
                  np.zeros(K.n_cells), np.zeros(system.n_bnd), z.copy(), z.copy(), z.copy(),
                  z.copy())
    plan = linalg.make_plan_for(system, method=method)
    work = linalg.make_work(plan)
    assert linalg.factor(plan, work, Jd, act, hb) == 0
    assert work.nfb[0] == 0                  # the sparse factor needed no fallback
    x = np.zeros(system.n_p)
    linalg.solve(plan, work, Jd, -R, x, act)

    mpmath.mp.dps = 60
    J = mpmath.matrix(system.csr(Jd)[:system.n_p, :system.n_p].toarray().tolist())
    for f in np.flatnonzero(K.face_clu):
        i, j = int(K.face_L[f]), int(K.face_R[f])
        g = mpmath.mpf(hb) * mpmath.mpf(float(K.face_cond[f]))
        J[i, i] += g
        J[j, j] += g
        J[i, j] -= g
        J[j, i] -= g
    exact = np.array([float(v) for v in mpmath.lu_solve(J, mpmath.matrix((-R).tolist()))])
    err = np.abs(x - exact) / np.maximum(np.abs(exact), 1e-300)
    assert np.max(err) < 1e-12            # measured 4e-16 (wet and dry)
    # the same matrix assembled in floating point is singular to round-off
    Jf = system.csr(Jd)[:system.n_p, :system.n_p].toarray()
    add_cluster_faces(system, Jf, hb)
    assert np.linalg.cond(Jf) > 1e15        # measured 1e17


def test_cluster_net_residual_is_free_of_its_manifolds():
    """With room for them, ``assemble_step`` sums each floating cluster's net residual
    over the faces leaving it: the members' own entries are unchanged, the sum equals
    theirs when no manifold carries flow, and it does not depend on the manifolds inside
    at all (bitwise), whereas summing the members' entries cancels those manifolds'
    fluxes only to rounding -- against the net inflow through dry channels, that noise
    moved the cluster's common pressure by kPa per Newton iterate (two-stage ladder)."""
    from peelnet.kernels import assemble_step

    system = discretise(ladder(stages=3, n=4), cells=4)
    K = system.kern
    nc, n_p, ncl = K.n_cells, system.n_p, len(system.clusters)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    rng = np.random.default_rng(3)
    y = np.zeros(n_p)
    for ch in system.channels:                       # partly wet channels
        sl = system.cells_of(ch)
        y[sl] = np.linspace(2e4, 0.0, sl.stop - sl.start) * rng.uniform(0.2, 1.0)
    for c, members in enumerate(system.clusters):    # members at one pressure each
        y[nc + np.asarray(members)] = 1e4 * (c + 1)

    def run(K, y, slots):
        P = np.concatenate([y, system.bc_pressures(0.0)])
        R = np.zeros(n_p + slots)
        z = np.zeros(K.n_cells)
        assemble_step(K, act, P, np.zeros(0), False, 1e-3, 1e-3, np.zeros(n_p), R,
                      np.zeros(system.nnz), np.zeros(n_p), np.zeros(system.n_bnd),
                      z.copy(), z.copy(), z.copy(), z.copy())
        return R

    R0, R1 = run(K, y, 0), run(K, y, ncl)
    np.testing.assert_array_equal(R1[:n_p], R0)
    for c, members in enumerate(system.clusters):
        assert R1[n_p + c] == pytest.approx(R1[nc + np.asarray(members)].sum(), rel=1e-13)
        assert R1[n_p + c] != 0.0
    # members apart by up to 50 Pa: their manifolds carry ~1e-7 m^3/s
    y2 = y.copy()
    for members in system.clusters:
        y2[nc + np.asarray(members)] += rng.uniform(-50, 50, len(members))
    clu = K.face_clu == 1
    stiff = K._replace(face_cond=np.where(clu, K.face_cond * 1e6, K.face_cond))
    Ra, Rb = run(K, y2, ncl), run(stiff, y2, ncl)
    np.testing.assert_array_equal(Ra[n_p:], Rb[n_p:])
    assert np.abs(Ra[nc:n_p] - Rb[nc:n_p]).max() > 1e3 * np.abs(Ra[n_p:]).max()


@pytest.mark.parametrize("method", ["sparse", "band"])
def test_cluster_row_from_the_net_residual_solves_the_same_system(method):
    """``linalg.solve_nodes`` given the clusters' net residuals (``b[n_p + c]``) solves
    the same linear system as given the members' entries alone (which it sums): in a wet
    state, where no cancellation matters, the two agree to round-off."""
    from peelnet.kernels import assemble_step

    system = discretise(ladder(stages=3, n=4), cells=4)
    K = system.kern
    n_p, ncl = system.n_p, len(system.clusters)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    rng = np.random.default_rng(5)
    y = rng.uniform(5e3, 2.5e4, n_p)
    P = np.concatenate([y, system.bc_pressures(0.0)])
    R = np.zeros(n_p + ncl)
    Jd = np.zeros(system.nnz)
    z = np.zeros(K.n_cells)
    hb = 1e-4
    Vh = np.zeros(n_p)
    assemble_step(K, act, P, np.zeros(0), True, hb, hb, Vh, R, Jd, np.zeros(n_p),
                  np.zeros(system.n_bnd), z.copy(), z.copy(), z.copy(), z.copy())
    plan = linalg.make_plan_for(system, method=method)
    work = linalg.make_work(plan)
    assert linalg.factor(plan, work, Jd, act, hb) == 0
    x_sum, x_net = np.zeros(n_p), np.zeros(n_p)
    linalg.solve(plan, work, Jd, -R[:n_p].copy(), x_sum, act)
    linalg.solve(plan, work, Jd, -R.copy(), x_net, act)
    np.testing.assert_allclose(x_net, x_sum, rtol=1e-9, atol=1e-9 * np.abs(x_sum).max())
    assert np.abs(x_sum).max() > 0.0
