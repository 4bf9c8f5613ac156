"""Compiled kernels against their numpy twins; Jacobian against finite differences;
the structured direct solver against SuperLU."""

import numpy as np
import pytest

import peelnet as pn
from peelnet import linalg
from peelnet.discretise import discretise
from peelnet.kernels import assemble, assemble_ref, boundary_flux

from netgen import random_network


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
    out = dict(F=np.zeros(system.n_p), dF=np.zeros(system.nnz), V=np.zeros(K.n_cells),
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
    r[:system.n_cells] += out["V"]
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
    assert linalg.factor(plan, work, Jd, act) == 0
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
    assert linalg.factor(plan, work, np.zeros(system.nnz), act) != 0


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
    assemble_step(K, act, P, q, True, hb, vhist, R, Jd, V, bf, np.zeros(K.n_cells),
                  np.zeros(K.n_cells))
    ref_R = -hb * out["F"]
    ref_R[:K.n_cells] += out["V"] - vhist
    np.testing.assert_allclose(R, ref_R, rtol=1e-12, atol=1e-12 * np.abs(ref_R).max())
    ref_J = out["dV"] - hb * out["dF"]
    np.testing.assert_allclose(Jd, ref_J, rtol=1e-12, atol=1e-12 * np.abs(ref_J).max())
    np.testing.assert_allclose(bf, out["bflux"], rtol=1e-12, atol=1e-30)
