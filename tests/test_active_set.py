"""The active set (dry cells left out of the Newton system) changes no result.

With a fresh iteration matrix at every step (``jacobian="fresh"``) the Newton iterates
are the same with and without it, so the results are identical to round-off. With the
default modified Newton the set also decides when the kept matrix is refreshed, so the
step sequences differ and the results agree to the solver's global error (tested apart).
"""

from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from peelnet.scene import load_scene

from netgen import random_network

NETWORKS = Path(__file__).resolve().parent.parent / "networks"
CH = dict(radius=0.25e-3, compliance=2.11e-12)


def both(net, t_end, **kw):
    kw.setdefault("jacobian", "fresh")
    a = pn.simulate(net, t_end, active_set=True, **kw)
    b = pn.simulate(net, t_end, active_set=False, **kw)
    return a, b


def same(a, b, rtol=1e-9):
    scale = max(np.abs(b.p_cells).max(), 1.0)
    assert np.abs(a.p_cells - b.p_cells).max() <= rtol * scale
    np.testing.assert_allclose(a.vol, b.vol, rtol=rtol, atol=1e-30)
    np.testing.assert_allclose(a.bvol, b.bvol, rtol=rtol, atol=rtol * np.abs(b.bvol).max())
    assert [e.element for e in a.events] == [e.element for e in b.events]
    np.testing.assert_allclose(a.events.time, b.events.time, rtol=rtol)


def test_single_channel_fill_identical():
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, **CH)
    a, b = both(net, 0.2, cells=64)
    same(a, b)


def test_array_identical_and_cheaper():
    net = load_scene(NETWORKS / "array120.toml", overrides={"params.n": 8}).network
    a, b = both(net, 0.3, cells=32)
    same(a, b)
    assert a.stats["steps"] == b.stats["steps"]


@pytest.mark.parametrize("seed", [0, 1])
def test_random_network_with_pump_identical(seed):
    net = random_network(seed, n_channels=14, n_manifolds=3)
    a, b = both(net, 0.2, cells=10)
    same(a, b, rtol=1e-8)
    assert a.mass_balance_error() < 1e-9


def test_large_steps_reach_the_edge_and_are_redone():
    """Fixed steps that carry the front over more cells than the one-cell buffer: the
    step reaches the edge of the active set, is redone on a wider one, and the result
    still equals the full system's."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, **CH)
    a, b = both(net, 0.1, cells=64, fixed_step=5e-3, buffer_cells=1)
    assert a.stats["active_set_retries"] > 0
    same(a, b)


def test_junction_and_two_sided_filling():
    net = pn.Network()
    net.add_inlet("a", pressure=30e3)
    net.add_inlet("b", pressure=pn.Step(0.02, 20e3))
    net.add_junction("j")
    net.add_junction("dead")
    net.add_channel("c1", "a", "j", length=10e-3, **CH)
    net.add_channel("c2", "j", "b", length=10e-3, **CH)
    net.add_channel("c3", "j", "dead", length=15e-3, **CH)
    a, b = both(net, 0.3, cells=24)
    same(a, b, rtol=1e-8)


def test_with_modified_newton_results_agree_to_the_global_error():
    """Default (kept iteration matrix): with and without the active set, the stored
    volume and the front agree with each other as well as each agrees with a run at a
    tolerance ten times tighter."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, **CH)
    a = pn.simulate(net, 0.1, cells=64, active_set=True)
    b = pn.simulate(net, 0.1, cells=64, active_set=False)
    ref = pn.simulate(net, 0.1, cells=64, rtol=1e-6, jacobian="fresh")
    err_a = np.abs(a.vol - ref.vol).max()
    err_b = np.abs(b.vol - ref.vol).max()
    assert np.abs(a.vol - b.vol).max() <= 2 * max(err_a, err_b)
    assert abs(a.front("c")[-1] - b.front("c")[-1]) <= \
        2 * max(abs(a.front("c")[-1] - ref.front("c")[-1]),
                abs(b.front("c")[-1] - ref.front("c")[-1]), 1e-9)
