"""The discretisation's structure against brute-force rebuilds: channel faces follow the
cells, the CSR pattern and the entry positions of every cell and face, the node face
lists, the boundary index of each face end, per-law constants, dead-end manifold trees,
and the linear-solver plan's check of the pattern. (discretise builds these with array
operations; the loops here are the rules written out once, element by element.)"""

import numpy as np
import pytest

import peelnet as pn
from peelnet.discretise import dead_end_manifolds, discretise
from peelnet.faces import CHECK, LINEAR, PEEL
from peelnet.linalg import make_plan

from netgen import ladder_array, random_network

CH = dict(radius=0.25e-3, compliance=2.11e-12)


def _mixed():
    """Channels of two laws (one thin, one prewet), a sealed channel, a valve, a check
    valve, a chamber, non-uniform cell widths, a dead-end manifold chain."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    for n in ("a", "b", "c", "d1", "d2"):
        net.add_junction(n)
    net.add_chamber("ch", compliance=1e-15)
    net.add_channel("c1", "in", "a", length=20e-3, **CH)
    net.add_channel("c2", "a", "b", length=10e-3, radius=0.3e-3, compliance=1e-12, law="thin")
    net.add_channel("c3", "b", "out", length=15e-3, prewet=1e-6, **CH)
    net.add_channel("c5", "b", "out", length=15e-3, prewet=-0.0, **CH)   # (U0 = -0.0)
    net.add_channel("dead", "a", "c", length=5e-3, **CH)          # sealed at c
    net.add_channel("c4", "b", "ch", length=8e-3, **CH)
    net.add_check_valve("cv", "ch", "out", conductance=1e-12, cracking_pressure=1e3)
    net.add_manifold("m1", "b", "d1", length=5e-3, radius=0.5e-3)  # dead-end chain
    net.add_manifold("m2", "d1", "d2", length=5e-3, radius=0.5e-3)
    net.add_valve("v", "c3", span=(0.3, 0.6), control="a", coupling=0.5)
    return net, {"default": 6, "c1": [1.0, 2.0, 3.0, 1.0, 0.5], "dead": 1}


def _manifolds_only():
    net = pn.Network()
    net.add_inlet("in", pressure=1e4)
    net.add_outlet("out")
    net.add_junction("j")
    net.add_manifold("m1", "in", "j", length=1e-2, radius=1e-3)
    net.add_manifold("m2", "j", "out", length=1e-2, radius=1e-3)
    return net, 4


CASES = {
    "mixed": _mixed,
    "manifolds_only": _manifolds_only,
    "random": lambda: (random_network(3, n_channels=12, n_manifolds=5), 5),
    "random_pressure": lambda: (random_network(8, n_channels=9, n_manifolds=3,
                                               flow_inlet=False), 3),
    "ladder": lambda: (ladder_array(6), 4),
}


@pytest.fixture(params=sorted(CASES))
def case(request):
    net, cells = CASES[request.param]()
    return net, discretise(net, cells)


def _free_index(s, slot):
    j = slot - s.n_cells
    return j if 0 <= j < len(s.free_nodes) else -1


def test_channel_faces_follow_the_cells(case):
    net, s = case
    K = s.kern
    for c, ch in enumerate(s.channels):
        o, e = int(s.cell_offset[c]), int(s.cell_offset[c + 1])
        u, v = net.ends(ch)
        want = []            # (L, R, d, cL, cR)
        if u not in s.sealed:
            want.append((s.node_slot[u], o, 0.5 * s.w[o], -1, o))
        for i in range(o + 1, e):
            want.append((i - 1, i, 0.5 * (s.w[i - 1] + s.w[i]), i - 1, i))
        if v not in s.sealed:
            want.append((e - 1, s.node_slot[v], 0.5 * s.w[e - 1], e - 1, -1))
        f0, f1 = s.edge_faces[ch]
        assert f1 - f0 + 1 == len(want)
        for f, (L, R, d, cL, cR) in zip(range(f0, f1 + 1), want):
            assert (K.face_L[f], K.face_R[f], K.face_d[f]) == (L, R, d)
            assert K.face_kind[f] == PEEL
            # a cell's cached law values serve the face only when both laws are the same
            for got, cell in ((K.face_cL[f], cL), (K.face_cR[f], cR)):
                same = cell >= 0 and (K.face_law[f] == K.cell_law[cell]
                                      and K.face_beta[f] == K.cell_beta[cell]
                                      and K.face_ctrl[f] == K.cell_ctrl[cell])
                assert got == (cell if same else -1)
    # every other edge: one face between its nodes' slots, or none when lumped
    for e in net.edges:
        if e in s.channels:
            continue
        f0, f1 = s.edge_faces[e]
        if f0 < 0:
            continue
        u, v = net.ends(e)
        assert f0 == f1 and (K.face_L[f0], K.face_R[f0]) == (s.node_slot[u], s.node_slot[v])
        assert K.face_law[f0] == -1 and K.face_kind[f0] != PEEL


def test_pattern_and_entry_positions(case):
    _, s = case
    K, n = s.kern, s.n
    want = {(i, i) for i in range(n)}
    for i in range(s.n_cells):
        if 0 <= K.cell_ctrl[i] < s.n_p:
            want.add((i, int(K.cell_ctrl[i])))
    for f in range(K.face_L.size):
        L, R, c = int(K.face_L[f]), int(K.face_R[f]), int(K.face_ctrl[f])
        for r, col in ((L, L), (L, R), (R, L), (R, R), (L, c), (R, c)):
            if r < s.n_p and 0 <= col < s.n_p:
                want.add((r, col))
    got = {(r, int(col)) for r in range(n) for col in s.indices[s.indptr[r]:s.indptr[r + 1]]}
    assert got == want
    assert all(np.all(np.diff(s.indices[s.indptr[r]:s.indptr[r + 1]]) > 0) for r in range(n))

    def entry(p):
        r = int(np.searchsorted(s.indptr, p, side="right") - 1)
        return r, int(s.indices[p])

    for i in range(s.n_cells):
        assert entry(K.cell_pos[i, 0]) == (i, i)
        ctl = int(K.cell_ctrl[i])
        assert (entry(K.cell_pos[i, 1]) == (i, ctl)) if 0 <= ctl < s.n_p else \
            K.cell_pos[i, 1] == -1
    for f in range(K.face_L.size):
        L, R, c = int(K.face_L[f]), int(K.face_R[f]), int(K.face_ctrl[f])
        for which, (r, col) in enumerate(((L, L), (L, R), (R, L), (R, R), (L, c), (R, c))):
            if r < s.n_p and 0 <= col < s.n_p:
                assert entry(K.face_pos[f, which]) == (r, col)
            else:
                assert K.face_pos[f, which] == -1
    for j in range(len(s.free_nodes)):
        assert entry(K.node_dpos[j]) == (s.n_cells + j, s.n_cells + j)


def test_node_lists_and_boundary_indices(case):
    net, s = case
    K = s.kern
    nfn = len(s.free_nodes)
    peel, every, clip = ([[] for _ in range(nfn)] for _ in range(3))
    law, glin, clip_ok = [-1] * nfn, [0.0] * nfn, [True] * nfn
    for f in range(K.face_L.size):
        ends = (int(K.face_L[f]), int(K.face_R[f]))
        for slot in ends:
            j = _free_index(s, slot)
            if j < 0:
                continue
            if K.face_law[f] >= 0:
                peel[j].append(f)
                law[j] = law[j] if law[j] >= 0 else int(K.face_law[f])
            else:
                glin[j] += np.inf if K.face_kind[f] == CHECK else K.face_cond[f]
            clip[j].append(f)
            clip_ok[j] = clip_ok[j] and K.face_kind[f] != LINEAR
        for slot in set(ends):
            if _free_index(s, slot) >= 0:
                every[_free_index(s, slot)].append(f)
    for j in range(nfn):
        assert list(K.node_face[K.node_face_off[j]:K.node_face_off[j + 1]]) == peel[j]
        assert list(K.node_all[K.node_all_off[j]:K.node_all_off[j + 1]]) == every[j]
        want_clip = clip[j] if clip_ok[j] and K.node_C[j] == 0 else []
        assert list(K.node_clip[K.node_clip_off[j]:K.node_clip_off[j + 1]]) == want_clip
        assert K.node_law[j] == (-1 if K.node_C[j] > 0 else law[j])
        assert K.node_glin[j] == glin[j]
    assert list(K.lin_faces) == [f for f in range(K.face_L.size) if K.face_law[f] < 0]
    # boundary index of each face end: prescribed pressures and flow inlets, in order
    bnd = s.dirichlet + s.flows
    for f in range(K.face_L.size):
        for slot, b in ((K.face_L[f], K.face_bL[f]), (K.face_R[f], K.face_bR[f])):
            names = [nm for nm in bnd if s.node_slot[nm] == slot and nm not in s.sealed]
            assert b == (bnd.index(names[0]) if names else -1)


def test_law_constants_per_channel_and_valve(case):
    """Each channel's and each valve's law constants, to the bit (equal laws share their
    evaluation: 0.0 and -0.0 are not equal here)."""
    net, s = case
    K = s.kern
    assert len(s.laws) == len(s.channels) + len(s.valves) == K.law_U0.size
    for li, law in enumerate(s.laws):
        got = np.array([K.law_U0[li], K.law_alpha[li], K.law_Uc[li], K.law_Jc[li],
                        K.law_Ic[li], K.law_k[li], K.law_pir2[li], float(K.law_thin[li])])
        assert got.tobytes() == np.array(law.constants(), dtype=float).tobytes()
        Ul, fc, PD = law.leak_constants()
        assert (K.law_Ul[li], K.law_PD[li]) == (Ul, PD) and np.array_equal(K.law_fc[li], fc)
    for c, ch in enumerate(s.channels):
        law = net.law(ch)
        assert s.laws[c] == law
        assert np.array(law.constants()).tobytes() == np.array(s.laws[c].constants()).tobytes()
        o, e = s.cell_offset[c], s.cell_offset[c + 1]
        dry = s.w[o:e] * law.pir2 * float(law._eval(np.array([0.0]))[0][0])
        assert np.array_equal(K.cell_Vdry[o:e][K.cell_law[o:e] == c],
                              dry[K.cell_law[o:e] == c])


def test_kernel_tables_are_contiguous_int64_float64_or_bool(case):
    _, s = case
    for name, v in zip(s.kern._fields, s.kern):
        if isinstance(v, np.ndarray):
            assert v.dtype in (np.int64, np.float64, np.bool_), name
            assert v.flags.c_contiguous, name
    assert s.kern.law_thin.dtype == np.bool_ and s.kern.face_kind.dtype == np.int64


def test_dead_end_manifold_trees_hang_from_their_root_in_any_node_order():
    """A chain hub -> x1 -> x2 -> x3 and a branch x1 -> y of manifolds (no flow) is lumped
    into the hub whatever order the graph lists the nodes in; a manifold between two
    live nodes is not."""
    orders = [["x3", "x2", "y", "x1"], ["x1", "x2", "x3", "y"], ["y", "x3", "x1", "x2"]]
    for order in orders:
        net = pn.Network()
        net.add_inlet("in", pressure=1e4)
        net.add_outlet("out")
        net.add_junction("hub")
        for nm in order:
            net.add_junction(nm)
        net.add_channel("c", "in", "hub", length=1e-2, **CH)
        net.add_manifold("live", "hub", "out", length=1e-2, radius=1e-3)
        for nm, (u, v) in {"m1": ("hub", "x1"), "m2": ("x1", "x2"), "m3": ("x3", "x2"),
                           "m4": ("x1", "y")}.items():
            net.add_manifold(nm, u, v, length=1e-2, radius=1e-3)
        pruned, edges = dead_end_manifolds(net.graph)
        assert edges == {"m1", "m2", "m3", "m4"}
        root = {}
        for n in pruned:
            r = n
            while r in pruned:
                r = pruned[r]
            root[n] = r
        assert root == {"x1": "hub", "x2": "hub", "x3": "hub", "y": "hub"}
        s = discretise(net, 3)
        assert s.edge_faces["live"][0] >= 0
        assert all(s.edge_faces[m] == (-1, -1) for m in ("m1", "m2", "m3", "m4"))
        assert {s.node_slot[n] for n in ("x1", "x2", "x3", "y")} == {s.node_slot["hub"]}


def test_plan_rejects_a_cell_coupled_across_channels():
    """The plan's check of the pattern names the offending cell (two channels of two
    cells; cell 1 of the first coupled to cell 2 of the second)."""
    rows = {0: [0, 1], 1: [0, 1, 2], 2: [1, 2, 3], 3: [2, 3]}
    indptr = np.cumsum([0] + [len(rows[r]) for r in range(4)]).astype(np.int64)
    indices = np.array([c for r in range(4) for c in rows[r]], dtype=np.int64)
    with pytest.raises(ValueError, match="cell 1 couples to cell 2 outside its channel"):
        make_plan(indptr, indices, 4, 4, np.array([0, 2, 4], dtype=np.int64))


def test_plan_takes_lists_as_arrays():
    indptr, indices, offs = [0, 2, 4, 6, 8], [0, 1, 0, 1, 2, 3, 2, 3], [0, 2, 4]
    a = make_plan(indptr, indices, 4, 4, offs)
    b = make_plan(np.array(indptr), np.array(indices), 4, 4, np.array(offs))
    for x, y in zip(a, b):
        assert np.array_equal(np.asarray(x), np.asarray(y))
