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
