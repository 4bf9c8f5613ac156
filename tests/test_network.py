"""Network builder: validation messages name the item; networkx round trip; schedules."""

import math

import networkx as nx
import numpy as np
import pytest

import peelnet as pn
from peelnet.errors import NetworkError

from netgen import random_network

CH = dict(length=20e-3, radius=0.25e-3, compliance=2.11e-12)


def simple():
    net = pn.Network(viscosity=1e-3)
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_junction("j")
    net.add_channel("c1", "in", "j", **CH)
    net.add_manifold("m1", "j", "out", length=10e-3, radius=1e-3)
    return net


def test_graph_underneath():
    net = simple()
    g = net.graph
    assert isinstance(g, nx.MultiDiGraph)
    assert set(g.nodes) == {"in", "out", "j"}
    assert ("in", "j", "c1") in g.edges(keys=True)
    assert g.edges["j", "out", "m1"]["kind"] == "manifold"
    assert net.ends("c1") == ("in", "j")
    assert "c1" in net and "zz" not in net


@pytest.mark.parametrize("call, match", [
    (lambda n: n.add_junction("j"), "duplicate name 'j'"),
    (lambda n: n.add_junction("c1"), "duplicate name 'c1'"),
    (lambda n: n.add_channel("c2", "in", "nowhere", **CH), "channel 'c2': unknown node 'nowhere'"),
    (lambda n: n.add_channel("c2", "j", "j", **CH), "channel 'c2'.*from node 'j' to itself"),
    (lambda n: n.add_channel("c2", "in", "j", length=-2e-3, radius=1e-4, compliance=1e-12),
     r"channel 'c2'.length: must be > 0, got -0.002 m"),
    (lambda n: n.add_channel("c2", "in", "j", length=math.nan, radius=1e-4, compliance=1e-12),
     r"channel 'c2'.length: must be finite"),
    (lambda n: n.add_channel("c2", "in", "j", length=1e-3, radius=0.0, compliance=1e-12),
     r"channel 'c2'.radius: must be > 0"),
    (lambda n: n.add_channel("c2", "in", "j", length=1e-3, radius=1e-4, compliance=-1.0),
     r"channel 'c2'.compliance: must be > 0"),
    (lambda n: n.add_channel("c2", "in", "j", prewet=-1e-6, **CH),
     r"channel 'c2'.prewet: must be >= 0"),
    (lambda n: n.add_channel("c2", "in", "j", law="cubic", **CH), r"channel 'c2'.law"),
    (lambda n: n.add_manifold("m2", "in", "j", length=1e-3, radius=math.inf),
     r"manifold 'm2'.radius: must be finite"),
    (lambda n: n.add_inlet("i2"), "inlet 'i2': give exactly one of pressure= or flow="),
    (lambda n: n.add_inlet("i2", pressure=1.0, flow=1.0), "exactly one"),
    (lambda n: n.add_inlet("i2", pressure="20 mm"), r"inlet 'i2'.pressure: expected a pressure"),
    (lambda n: n.add_inlet("i2", pressure=math.nan), r"inlet 'i2'.pressure"),
    (lambda n: n.add_inlet("i2", pressure=lambda t: math.nan), r"returned nan"),
    (lambda n: n.add_inlet("i2", pressure=lambda t: 1 / 0), r"raised ZeroDivisionError"),
    (lambda n: n.add_inlet("i2", pressure=[1, 2]), r"inlet 'i2'.pressure: expected a number"),
    (lambda n: n.add_junction(""), "non-empty string"),
    (lambda n: n.add_junction(3), "non-empty string"),
    (lambda n: n.add_junction("k", pos=(0, "a")), "pos must be a pair"),
])
def test_builder_errors_name_the_item(call, match):
    net = simple()
    with pytest.raises(NetworkError, match=match):
        call(net)


def test_viscosity_checked():
    with pytest.raises(NetworkError, match="network viscosity: must be > 0"):
        pn.Network(viscosity=0)
    with pytest.raises(NetworkError, match="network viscosity: must be finite"):
        pn.Network(viscosity=math.nan)


def test_unknown_name_suggests():
    with pytest.raises(NetworkError, match="did you mean 'c1'"):
        simple().edge("c11")


def test_component_without_pressure_boundary():
    """A part fed by a flow inlet only is a valid transient problem (storage makes it
    well-posed) but has no steady state; a part with no inlet at all is refused."""
    net = simple()
    net.add_junction("a")
    net.add_junction("b")
    net.add_inlet("pump", flow=1e-9)
    net.add_channel("c9", "a", "b", **CH)
    net.add_channel("c10", "pump", "a", **CH)
    net.validate()
    with pytest.raises(NetworkError, match="no steady state.*'a'.*'b'.*'pump'.*flow inlets"):
        net.validate(steady=True)
    net2 = simple()
    net2.add_junction("x")
    net2.add_junction("y")
    net2.add_channel("island", "x", "y", **CH)
    with pytest.raises(NetworkError, match="'x', 'y' has no pressure boundary and no flow"):
        net2.validate()


def test_node_without_edges():
    net = simple()
    net.add_junction("lonely")
    with pytest.raises(NetworkError, match="'lonely' have no edges"):
        net.validate()


def test_empty_network():
    with pytest.raises(NetworkError, match="no edges"):
        pn.Network().validate()


def test_quantities_and_strings():
    import pint

    ureg = pint.UnitRegistry()
    net = pn.Network(viscosity="1 mPa*s")
    net.add_inlet("in", pressure=30 * ureg.kPa)
    net.add_outlet("out")
    net.add_channel("c", "in", "out", length="20 mm", radius=0.25 * ureg.mm,
                    compliance="2.11 mm^2/MPa")
    d = net.edge("c")
    assert d["length"] == pytest.approx(0.02)
    assert d["radius"] == pytest.approx(0.25e-3)
    assert d["compliance"] == pytest.approx(2.11e-12)
    assert net.viscosity == pytest.approx(1e-3)
    assert net.node("in")["schedule"](0.0) == pytest.approx(3e4)
    with pytest.raises(NetworkError, match="expected a length.*20 kPa"):
        net.add_channel("c2", "in", "out", length=20 * ureg.kPa, radius=1e-4, compliance=1e-12)


def test_networkx_round_trip():
    net = random_network(3)
    net.add_inlet("ramp", pressure=pn.Ramp(0.1, 0.2, 5e3))
    net.add_channel("cx", "ramp", "j0", **CH)
    g = net.to_networkx()
    back = pn.Network.from_networkx(g)
    assert back.nodes == net.nodes
    assert back.edges == net.edges
    for e in net.edges:
        assert back.edge(e) == net.edge(e)
        assert back.ends(e) == net.ends(e)
    for n in net.nodes:
        assert back.node(n) == net.node(n)
    assert back.viscosity == net.viscosity
    # and it is a copy: changing it leaves the original alone
    back.add_junction("new")
    assert "new" not in net


def test_from_networkx_plain_digraph():
    g = nx.DiGraph(viscosity=2e-3)
    g.add_node("a", kind="inlet", schedule=1e4)
    g.add_node("b", kind="outlet")
    g.add_edge("a", "b", name="c", kind="channel", **CH)
    net = pn.Network.from_networkx(g)
    assert net.edges == ["c"] and net.viscosity == 2e-3
    g.nodes["a"]["kind"] = "pump"
    with pytest.raises(NetworkError, match="node 'a': kind must be one of"):
        pn.Network.from_networkx(g)


def test_schedules():
    s = pn.Step(0.1, 5.0, initial=1.0)
    assert s(0.05) == 1.0 and s(0.1) == 5.0 and s(0.1, "left") == 1.0 and s(0.2) == 5.0
    assert s.breakpoints == (0.1,)
    r = pn.Ramp(1.0, 3.0, 10.0)
    assert r(0.0) == 0.0 and r(2.0) == pytest.approx(5.0) and r(4.0) == 10.0
    assert r.breakpoints == (1.0, 3.0)
    pw = pn.Piecewise([0.0, 1.0, 2.0], [0.0, 2.0, 1.0])
    assert pw(0.5) == pytest.approx(1.0) and pw(1.5) == pytest.approx(1.5)
    hold = pn.Piecewise([0.0, 1.0, 2.0], [0.0, 2.0, 1.0], interpolation="previous")
    assert hold(0.5) == 0.0 and hold(1.5) == 2.0 and hold(1.0, "left") == 0.0
    with pytest.raises(ValueError, match="strictly increasing"):
        pn.Piecewise([0.0, 0.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="end .* must be after start"):
        pn.Ramp(2.0, 1.0, 3.0)
    f = pn.Function(lambda t: 2 * t, breakpoints=[0.5])
    assert f(3.0) == 6.0 and f.breakpoints == (0.5,)


def test_schedule_kernel_matches_python():
    from peelnet.kernels import schedule_value
    from peelnet.schedules import table_value

    scheds = [pn.Step(0.1, 5.0, initial=1.0), pn.Ramp(1.0, 3.0, 10.0, initial=-1.0),
              pn.Piecewise([0.0, 1.0, 2.0], [0.0, 2.0, 1.0]),
              pn.Piecewise([0.5, 1.0, 2.0], [3.0, 2.0, 1.0], interpolation="previous"),
              pn.Constant(7.0)]
    ts = np.concatenate([np.linspace(-1, 4, 101), [0.1, 1.0, 2.0, 3.0, 0.5]])
    for s in scheds:
        offs = np.array([0, len(s.times)])
        for t in ts:
            for left in (True, False):
                assert schedule_value(offs, s.times, s.left, s.right, 0, t, left) == \
                    pytest.approx(table_value(s.times, s.left, s.right, t, left), rel=1e-15)


def test_unit_strings_parsed_once_but_errors_name_each_caller():
    from peelnet.units import _STR_CACHE, to_si

    assert to_si("20 mm", "length", "a") == pytest.approx(0.02)
    assert ("20 mm", "length") in _STR_CACHE
    assert to_si("20 mm", "length", "b") == pytest.approx(0.02)
    for what in ("x.length", "y.length"):          # a bad string is never cached
        with pytest.raises(ValueError, match=rf"^{what}: expected a length"):
            to_si("20 kPa", "length", what)
    with pytest.raises(ValueError, match=r"^z: expected a pressure"):
        to_si("20 mm", "pressure", "z")              # same string, other quantity
    # junk that makes pint's parser raise other exceptions is still a named ValueError
    for junk in ("0/0", "/", "(", "mm mm /", "2**100000 m"):
        with pytest.raises(ValueError, match=r"^w: cannot (read|use)"):
            to_si(junk, "length", "w")
