"""Random valid networks for tests (deterministic given a seed)."""

from __future__ import annotations

import numpy as np

import peelnet as pn


def random_network(seed: int, n_channels: int = 20, n_manifolds: int = 4, flow_inlet=True,
                   prewet_fraction: float = 0.3, viscosity=1e-3, **channel_kw):
    """A connected random network: two inlets (one flow-controlled when asked), two
    outlets, junctions, ``n_channels`` peeling channels and ``n_manifolds`` manifolds.

    Built as a random spanning tree over the nodes plus extra edges, so every node
    reaches a pressure boundary.
    """
    rng = np.random.default_rng(seed)
    net = pn.Network(viscosity=viscosity)
    n_junctions = max(3, n_channels // 2)
    names = []
    net.add_inlet("in0", pressure=float(rng.uniform(10e3, 50e3)))
    names.append("in0")
    if flow_inlet:
        net.add_inlet("in1", flow=float(rng.uniform(0.5, 3.0)) * 1e-10)
    else:
        net.add_inlet("in1", pressure=float(rng.uniform(5e3, 30e3)))
    names.append("in1")
    net.add_outlet("out0")
    net.add_outlet("out1", pressure=float(rng.uniform(0, 3e3)))
    names += ["out0", "out1"]
    for j in range(n_junctions):
        net.add_junction(f"j{j}")
        names.append(f"j{j}")
    n_edges = n_channels + n_manifolds
    kinds = ["channel"] * n_channels + ["manifold"] * n_manifolds
    rng.shuffle(kinds)
    # spanning tree: attach every node to an earlier one
    order = list(rng.permutation(len(names)))
    pairs = []
    for k in range(1, len(order)):
        a = names[order[k]]
        b = names[order[int(rng.integers(0, k))]]
        pairs.append((b, a))
    while len(pairs) < n_edges:
        a, b = rng.choice(len(names), 2, replace=False)
        pairs.append((names[a], names[b]))
    pairs = pairs[:n_edges] if len(pairs) > n_edges else pairs
    # the tree may need more edges than asked: extra ones are channels
    kinds += ["channel"] * (len(pairs) - len(kinds))
    for e, ((u, v), kind) in enumerate(zip(pairs, kinds)):
        if kind == "channel":
            net.add_channel(f"c{e}", u, v, length=float(rng.uniform(5e-3, 30e-3)),
                            radius=float(rng.uniform(0.2e-3, 0.5e-3)),
                            compliance=float(rng.uniform(1.0, 3.0)) * 1e-12,
                            prewet=float(rng.uniform(1e-6, 5e-6))
                            if rng.random() < prewet_fraction else 0.0, **channel_kw)
        else:
            net.add_manifold(f"m{e}", u, v, length=float(rng.uniform(5e-3, 20e-3)),
                             radius=float(rng.uniform(0.5e-3, 1e-3)))
    return net


def add_cluster_faces(system, J, hb):
    """Add the floating clusters' internal manifolds (``hb`` times their conductance;
    not in the Jacobian data) to the matrix ``J`` (dense or LIL) in floating point."""
    K = system.kern
    for f in np.flatnonzero(K.face_clu):
        i, j = int(K.face_L[f]), int(K.face_R[f])
        g = hb * K.face_cond[f]
        J[i, i] += g
        J[j, j] += g
        J[i, j] -= g
        J[j, i] -= g


#: A small valid scene (inlet, channel, junction, manifold, outlet) for scene tests.
BASE_SCENE = """
[network]
viscosity = "1 mPa*s"

[[inlet]]
name = "in"
pressure = "30 kPa"

[[outlet]]
name = "out"

[[junction]]
name = "j"

[[channel]]
name = "c1"
from = "in"
to = "j"
length = "20 mm"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"

[[manifold]]
name = "m1"
from = "j"
to = "out"
length = "10 mm"
radius = "1 mm"

[run]
t_end = "0.1 s"
"""


# ---------------------------------------------------------------------------------------
# regular topologies (tests and benchmarks/topology_scaling.py)
# ---------------------------------------------------------------------------------------
CHANNEL = dict(length=20e-3, radius=0.25e-3, compliance=2.11e-12)


def ladder_array(n: int, pressure=30e3, **channel_kw):
    """The 120-channel array's topology with ``n`` channels: an inlet manifold chain
    ``a0..a{n-1}`` fed at one end, an outlet chain ``b0..b{n-1}`` drained at the other,
    channel ``c{i}`` from ``a{i}`` to ``b{i}`` (``n`` channels, ``2 n`` manifolds)."""
    kw = dict(CHANNEL, **channel_kw)
    net = pn.Network()
    net.add_inlet("in", pressure=pressure)
    net.add_outlet("out")
    for i in range(n):
        net.add_junction(f"a{i}")
        net.add_junction(f"b{i}")
    net.add_manifold("mi0", "in", "a0", length=1e-3, radius=1e-3)
    net.add_manifold(f"mo{n - 1}", f"b{n - 1}", "out", length=1e-3, radius=1e-3)
    for i in range(n):
        net.add_channel(f"c{i}", f"a{i}", f"b{i}", **kw)
        if i:
            net.add_manifold(f"mi{i}", f"a{i - 1}", f"a{i}", length=1e-3, radius=1e-3)
        if i < n - 1:
            net.add_manifold(f"mo{i}", f"b{i}", f"b{i + 1}", length=1e-3, radius=1e-3)
    return net


def square_lattice(k: int, pressure=30e3, **channel_kw):
    """A ``k x k`` grid of junctions joined by peeling channels along the grid lines, fed
    by a channel from the inlet at one corner and drained by one to the outlet at the
    opposite corner (``2 k (k - 1) + 2`` channels)."""
    kw = dict(CHANNEL, **channel_kw)
    net = pn.Network()
    net.add_inlet("in", pressure=pressure)
    net.add_outlet("out")
    for i in range(k):
        for j in range(k):
            net.add_junction(f"n{i}_{j}")
    for i in range(k):
        for j in range(k):
            if i + 1 < k:
                net.add_channel(f"v{i}_{j}", f"n{i}_{j}", f"n{i + 1}_{j}", **kw)
            if j + 1 < k:
                net.add_channel(f"h{i}_{j}", f"n{i}_{j}", f"n{i}_{j + 1}", **kw)
    net.add_channel("cin", "in", "n0_0", **kw)
    net.add_channel("cout", f"n{k - 1}_{k - 1}", "out", **kw)
    return net


def binary_tree(depth: int, pressure=30e3, leaves="outlet", **channel_kw):
    """A channel from the inlet to the root junction, then a binary tree of channels
    ``depth - 1`` levels deep (``2^depth - 1`` channels). ``leaves``: ``"outlet"`` (each
    leaf drains to gauge 0) or ``"sealed"`` (dead ends)."""
    kw = dict(CHANNEL, **channel_kw)
    net = pn.Network()
    net.add_inlet("in", pressure=pressure)
    level = ["t0"]
    net.add_junction("t0")
    net.add_channel("e0", "in", "t0", **kw)
    count = 1
    for d in range(1, depth):
        nxt = []
        last = d == depth - 1
        for parent in level:
            for s in (0, 1):
                name = f"{parent}{s}"
                if last and leaves == "outlet":
                    net.add_outlet(name)
                else:
                    net.add_junction(name)
                net.add_channel(f"e{count}", parent, name, **kw)
                count += 1
                nxt.append(name)
        level = nxt
    return net
