"""Stress suite: every scene of ``stress_scenes`` either runs to a correct answer or stops
with a typed error; never NaN, a negative gap, a broken mass balance or a hang.
(``benchmarks/stress.py`` runs longer variants and writes the outcome table.)"""

import math
import string

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import peelnet as pn
from netgen import BASE_SCENE, random_network
from stress_scenes import SCENES, long_run, pump_dead_end, run_and_check

# the slow scenes are covered by benchmarks/stress.py; here each gets a short variant
FAST = [k for k in SCENES if k not in ("valve slammed 10x", "channels 1 um and 1 m")]


@pytest.mark.parametrize("name", FAST)
def test_stress_scene(name):
    net, kw, checks = SCENES[name]()
    res, out = run_and_check(net, kw, checks)
    assert out["outcome"] == "ok", out
    assert out["min_area"] > 0.0
    assert out["mass_balance"] < 1e-9
    if "dmp" in checks:
        # BDF orders >= 2 do not keep the maximum principle: a local error within rtol
        # may overshoot. Measured on these scenes: round-off, except the 1 Pa -> 1 MPa
        # ramp's sealed end just after its kink, 2.5e-7 / 2.2e-7 / 4e-9 of the span at
        # rtol 1e-4 / 1e-5 / 1e-6 (integration error: 2.5e-3 rtol); bound 1e-2 rtol
        assert out["dmp_violation"] < 1e-2 * kw.get("rtol", 1e-4)


@pytest.mark.parametrize("name", ["dry ramp 1 Pa -> 1 MPa", "drain to suction -20 kPa",
                                  "dry step 1 MPa", "manifold 1e8 x channel"])
def test_stress_scene_keeps_the_maximum_principle_with_euler(name):
    net, kw, checks = SCENES[name]()
    res, out = run_and_check(net, kw, checks, method="euler")
    assert out["outcome"] == "ok" and out["dmp_violation"] <= 1e-12 and out["mass_balance"] < 1e-9


@pytest.mark.parametrize("name", ["dry step 1 Pa", "dry step 1 MPa", "drain to 0",
                                  "manifold 1e8 x channel", "valve closed at t=0"])
def test_stress_scene_agrees_with_a_refined_run(name):
    """Stored volume at the saved times against rtol 1e-7: within 3e-3 of its maximum at
    the default rtol 1e-4 (measured 0 .. 2.4e-4 on these scenes; the global error of an
    adaptive run is a few tens of local tolerances)."""
    net, kw, checks = SCENES[name]()
    res, _ = run_and_check(net, kw, checks)
    ref, _ = run_and_check(net, dict(kw, rtol=1e-7), checks)
    np.testing.assert_allclose(res.vol, ref.vol, atol=3e-3 * np.max(ref.vol))


@pytest.mark.parametrize("name", ["valve closed at t=0", "all valves closed"])
def test_shut_valve_started_at_its_steady_state_stays_there(name):
    """A shut valve started at its steady state stays there: its squeezed cells, whose
    volume hardly moves with pressure, used to wander to -27 kPa .. 53 kPa within 0.1 s
    (measured now: every cell within 4e-5 Pa of its start, 1.3e-9 of the span; saved
    pressures, interpolated inside ~10 long steps, within 3.9e-6 of the span outside
    [0, 30 kPa]; bounds 1e-7 and 0.1 rtol)."""
    net, kw, checks = SCENES[name]()
    res, out = run_and_check(net, kw, dict(dmp=(0.0, 30e3)))
    assert out["outcome"] == "ok" and out["mass_balance"] < 1e-9
    for c in net.channels:
        p = res.pressure(c)
        np.testing.assert_allclose(p[-1], p[0], rtol=0, atol=1e-7 * 30e3)
    assert out["dmp_violation"] < 0.1 * 1e-4


def test_slammed_valve_short():
    from stress_scenes import valve_slam

    net, kw, checks = valve_slam(slams=4, cells=24)
    res, out = run_and_check(net, kw, checks)
    assert out["outcome"] == "ok" and out["mass_balance"] < 1e-9 and out["min_area"] > 0
    c = res.closure("v")
    assert c.max() > 0.99 and c[-1] < 0.01        # shut, and open again at the end


def test_mixed_scales_short():
    """1 um and 1 m channels in one network (cells 1e-8 m .. 1.6e-2 m)."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("j")
    net.add_outlet("out")
    net.add_channel("short", "in", "j", length=1e-6, radius=2.5e-4, compliance=2.11e-12)
    net.add_channel("long", "j", "out", length=1.0, radius=2.5e-4, compliance=2.11e-12)
    res, out = run_and_check(net, dict(t_end=0.05, cells={"short": 20, "long": 32}),
                             dict(dmp=(0.0, 30e3)))
    assert out["outcome"] == "ok" and out["mass_balance"] < 1e-9
    # the junction between the two stays inside its neighbours' range (it used to be
    # pushed tens of kPa out with a residual of 1e-29 m^3); the stiff 5e-8 m cells, whose
    # saved pressures overshot by 4.7e-6 of the span (8.5e-3 on the 1 s variant of
    # benchmarks/stress.py) while a degree-5 polynomial interpolated their scattered
    # Newton pressures, stay in range to round-off (measured 1e-20)
    assert out["dmp_violation"] < 1e-12
    assert 0.0 <= res.node_pressure("j").min() and res.node_pressure("j").max() <= 30e3


def test_pump_manifold_cluster_fills_from_dry():
    """A pump tied by a manifold to a node that reaches the rest only through dry
    channels (a floating manifold cluster, exchanging ~1e-19 of a manifold's conductance
    with the rest at the start): it starts from dry, and settles to the steady state.
    (The dead-end manifold is lumped and carries no flow.)"""
    net = pn.Network()
    net.add_inlet("pump", flow=1e-10)
    net.add_outlet("out")
    net.add_channel("c", "pump", "out", length=0.02, radius=2.5e-4, compliance=2.11e-12)
    net.add_junction("j1")
    net.add_manifold("m2", "pump", "j1", length=1e-3, radius=1e-3)
    net.add_channel("c2", "j1", "pump", length=0.02, radius=2.5e-4, compliance=2.11e-12)
    net.add_junction("dead")
    net.add_manifold("m3", "pump", "dead", length=1e-3, radius=1e-3)
    res = pn.simulate(net, 0.05, cells=8)
    assert res.mass_balance_error() < 1e-9
    np.testing.assert_allclose(res.node_pressure("dead"), res.node_pressure("pump"))
    assert np.all(res.flow("m3") == 0.0)
    # the same consistent start with and without the active set
    full = pn.simulate(net, 0.05, cells=8, active_set=False)
    assert res.node_pressure("pump")[0] == pytest.approx(full.node_pressure("pump")[0],
                                                         rel=1e-9)
    # filled (~270 nL at 0.1 nL/ms) it settles to the steady state
    sol = pn.steady(net, cells=8)
    late = pn.simulate(net, 60.0, cells=8, save_at=[30.0])
    assert late.node_pressure("pump")[-1] == pytest.approx(sol.pressure("pump"), rel=1e-3)


@pytest.mark.parametrize("edge", ["manifold", "check_valve"])
def test_pump_through_a_node_edge_into_a_dry_sealed_channel(edge):
    """A pump into a manifold, or a check valve (1 kPa), into a dry sealed channel: the
    pump's node reaches the channel only through another node. The channel was left
    dry -- the manifold run lost every pumped microlitre and reported a mass balance
    error of 1, the check valve's had a singular matrix at t = 0. Now all the pumped
    volume is stored, and the pump stands above the channel (by the cracking
    pressure, through the valve). (The manifold with a 1e-13 m contact gap is the named
    bug below.)"""
    Q = 1e-9
    net = pn.Network(contact_gap=1e-13) if edge == "check_valve" else pn.Network()
    net.add_inlet("in", flow=Q)
    net.add_junction("j")
    net.add_junction("end")
    if edge == "manifold":
        net.add_manifold("e", "in", "j", length=10e-3, radius=0.1e-3)
    else:
        net.add_check_valve("e", "in", "j", conductance=1e-12, cracking_pressure=1e3)
    net.add_channel("c", "j", "end", length=20e-3, radius=2.5e-4, compliance=2.11e-12)
    res = pn.simulate(net, 2.0, cells=16, save_at=np.linspace(0, 2, 11))
    assert res.mass_balance_error() < 1e-12
    np.testing.assert_allclose(res.volume() - res.volume()[0], Q * res.t, rtol=1e-9,
                               atol=1e-20)
    drop = res.node_pressure("in")[1:] - res.node_pressure("j")[1:]
    assert np.all(drop > (1e3 if edge == "check_valve" else 0.0))
    assert np.all(res.node_pressure("j")[1:] > 0)


def _pump_manifold_channel(**net_kw):
    net = pn.Network(**net_kw)
    net.add_inlet("in", flow=1e-9)
    net.add_junction("j")
    net.add_junction("end")
    net.add_manifold("e", "in", "j", length=10e-3, radius=0.1e-3)
    net.add_channel("c", "j", "end", length=20e-3, radius=2.5e-4, compliance=2.11e-12)
    return net


def test_pump_through_a_manifold_behind_a_sealing_contact_gap():
    """Bug 'pump cluster behind a sealing contact gap': a pump and a junction joined by
    a manifold (3.9e-12 m^3/(Pa s)) reach the channel only through its dry end face
    (2.6e-38 at a 1e-13 m contact gap), a ratio beyond double precision. Newton left
    the cluster's common pressure at 0 while the pumped volume was booked into the cells
    (268 steps, 170 rejected); the fed cluster is now balanced exactly
    (stepper._cluster_roots), and the run agrees with the one at the default
    contact gap (measured: pump pressure within 2e-4 -- the gap changes the dry law)."""
    t = np.linspace(0, 0.2, 5)
    res = pn.simulate(_pump_manifold_channel(contact_gap=1e-13), 0.2, cells=16, save_at=t)
    assert res.mass_balance_error() < 1e-12
    # the junction drives the fluid in, so it stands above the cells next to it
    assert np.all(res.node_pressure("j")[1:] > res.pressure("c")[1:, 0])
    ref = pn.simulate(_pump_manifold_channel(), 0.2, cells=16, save_at=t)
    np.testing.assert_allclose(res.node_pressure("in")[1:], ref.node_pressure("in")[1:],
                               rtol=1e-3)
    assert res.stats["steps"] < 2 * ref.stats["steps"]


def test_leaky_pump_through_a_manifold_behind_a_sealing_contact_gap():
    """Bug 'leaky pump node over a sealing contact gap': the same, with a 10 um leak from
    the pump to an outlet. Leak-only, the pump would stand at 2.5 MPa; the flux into the
    dry channel grows like p^4 from there, and the plain Newton update of the junction
    (on a manifold, so it was not transformed) closed only a quarter of the gap per
    iteration: the start failed after 12 iterations, the first step with a singular
    matrix. The junction's update is now taken in its channel's potential while that
    channel conducts more than its manifold (stepper._kirchhoff_update): the start lands
    at 9.8 kPa, and at rtol 1e-6 the run agrees with the default contact gap to 3.5e-4
    (1e-5 at rtol 1e-8: measured; the gap changes the dry law)."""
    def leaky(**kw):
        net = _pump_manifold_channel(**kw)
        net.add_outlet("o")
        net.add_manifold("leak", "in", "o", length=10e-3, radius=1e-5)
        return net

    t = np.linspace(0, 0.2, 5)
    res = pn.simulate(leaky(contact_gap=1e-13), 0.2, cells=16, save_at=t, rtol=1e-6)
    assert res.mass_balance_error() < 1e-12
    np.testing.assert_allclose(res.boundary_volume("in"), 1e-9 * res.t, rtol=1e-9,
                               atol=1e-20)
    assert np.all(res.node_pressure("j")[1:] > res.pressure("c")[1:, 0])
    assert res.node_pressure("in")[0] < 0.1 * 2.5e6       # not the leak-only start
    ref = pn.simulate(leaky(), 0.2, cells=16, save_at=t, rtol=1e-6)
    np.testing.assert_allclose(res.node_pressure("in"), ref.node_pressure("in"), rtol=1e-3)


def test_pump_into_a_sealed_channel_runs_and_has_no_steady_state():
    """A syringe pump into a sealed dry channel: the transient is well-posed (the volume
    pumped in is stored), the steady state is not -- refused naming the nodes."""
    net, kw, _ = pump_dead_end()
    res = pn.simulate(net, kw["t_end"], cells=kw["cells"])
    assert res.mass_balance_error() < 1e-9
    np.testing.assert_allclose(res.boundary_volume("pump"), 1e-9 * res.t, rtol=1e-9,
                               atol=1e-20)
    assert np.all(np.diff(res.node_pressure("pump")[1:]) > 0)
    with pytest.raises(pn.NetworkError, match="no steady state.*'end', 'pump'.*flow inlets "
                                              "only.*'pump'"):
        pn.steady(net)


def test_long_run_has_no_mass_drift():
    """1e5 fixed steps (the benchmark runs 1e6): the mass defect stays at round-off."""
    net, kw, checks = long_run(100_000)
    res, out = run_and_check(net, kw, checks)
    assert out["outcome"] == "ok" and out["steps"] >= 100_000
    defect = np.abs(res.vol - res.vol[0] - res.bvol.sum(axis=1)) / res.vol.max()
    assert defect.max() < 1e-9
    assert out["dmp_violation"] < 1e-7


def test_solver_failure_saves_the_partial_result(tmp_path):
    net = pn.Network()
    net.add_inlet("in", pressure=3e4)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=0.02, radius=2.5e-4, compliance=2.11e-12)
    path = tmp_path / "r.h5"
    with pytest.raises(pn.SolverError) as err:
        pn.simulate(net, 0.1, cells=16, dt_min=1e-3, first_step=1e-6, out=path,
                    save_at=[0.05])
    msg = str(err.value)
    for part in ("t = ", "last step size", "worst unknown channel 'c' at z =",
                 "largest residual"):
        assert part in msg
    back = pn.load(path)
    assert back.status == "failed" and back.t[0] == 0.0


def test_wall_time_budget_stops_cleanly(tmp_path):
    net, kw, _ = long_run(10_000_000)
    res = pn.simulate(net, 1.0, cells=8, fixed_step=1e-7, wall_time=0.5, method="bdf2",
                      out=tmp_path / "w.h5")
    assert res.status == "stopped" and 0 < res.stats["t_reached"] < 1.0
    assert pn.load(tmp_path / "w.h5").status == "stopped"


def test_steady_with_dead_end_parts_found_by_hypothesis():
    """A dead-end junction fed by two parallel channels, and a dead-end loop behind a
    manifold hanging off a 0 Pa outlet (dry: a singular Jacobian if solved for), found
    by hypothesis (seed 5977): the parts carry no flow and sit at their root's pressure."""
    net = random_network(5977, n_channels=8, n_manifolds=2, flow_inlet=False)
    dead = net.dead_end_parts()
    assert set(dead) == set().union(*_dead_end_parts(net)) and dead
    sol = pn.steady(net)
    assert sol.converged
    for n, r in dead.items():
        assert sol.pressure(n) == sol.pressure(r)
    for e in net.edges:
        if any(n in dead for n in net.ends(e)):
            assert sol.flow(e) == 0.0


@settings(max_examples=200, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), n=st.integers(4, 20), flow_inlet=st.booleans())
def test_dead_end_parts_against_articulation_points(seed, n, flow_inlet):
    """The linear-time block-cut-tree search finds the same nodes as the quadratic
    definition (remove each articulation node, keep components without boundaries), and
    each root is a live node whose removal cuts its part off every boundary."""
    import networkx as nx

    net = random_network(seed, n_channels=n, n_manifolds=2, flow_inlet=flow_inlet)
    dead = net.dead_end_parts()
    assert set(dead) == set().union(set(), *_dead_end_parts(net))
    g = nx.Graph()
    g.add_edges_from(net.ends(e) for e in net.edges)
    bound = [b for b in net.nodes if net.node(b)["kind"] != "junction"]
    for d, r in dead.items():
        assert r not in dead and r in g
        h = g.copy()
        h.remove_node(r)
        assert not any(nx.has_path(h, d, b) for b in bound if b != r)


def _dead_end_parts(net):
    """Sets of nodes that hang off a single node of the network and hold no inlet or
    outlet (they carry no steady flow)."""
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(net.nodes)
    g.add_edges_from(net.ends(e) for e in net.edges)
    parts = []
    for v in nx.articulation_points(g):
        h = g.copy()
        h.remove_node(v)
        for comp in nx.connected_components(h):
            if all(net.node(n)["kind"] == "junction" for n in comp):
                parts.append(comp)
    return parts


# ------------------------------------------------------------------ property-based tests
@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n=st.integers(8, 16), flow_inlet=st.booleans())
def test_random_networks_steady_and_short_transient(seed, n, flow_inlet):
    """Every random network solves steadily with balanced nodes, and its short transient
    from dry satisfies mass balance and bounds (floating manifold clusters included)."""
    net = random_network(seed, n_channels=n, n_manifolds=2, flow_inlet=flow_inlet)
    sol = pn.steady(net)
    qmax = max(abs(sol.flow(e)) for e in net.edges)
    for j in net.nodes:
        if net.node(j)["kind"] != "junction":
            continue
        qin = sum(sol.flow(e) for e in net.edges if net.ends(e)[1] == j)
        qout = sum(sol.flow(e) for e in net.edges if net.ends(e)[0] == j)
        assert abs(qin - qout) <= 1e-12 * qmax
    res = pn.simulate(net, 2e-3, cells=6, save_at=[1e-3])
    assert np.all(np.isfinite(res.p_cells)) and np.all(res.a_cells > 0)
    assert res.mass_balance_error() < 1e-9


SCENE_TEXT = BASE_SCENE.replace('pressure = "30 kPa"', 'pressure = "{p}"') + """
[params]
p = "30 kPa"

[[valve]]
name = "v1"
channel = "c1"
span = [0.4, 0.6]
control = "in"
coupling = 0.3
"""

JUNK = st.one_of(st.integers(-10, 10), st.floats(allow_nan=True, allow_infinity=True),
                 st.text(string.ascii_letters + string.digits + " ^*/.-", max_size=12),
                 st.sampled_from(["20 kPa", "-2 mm", "1 s", "nan mm", "inf Pa", "c1", "in",
                                  "{p}", "{p * 2}", "{q}", "", "[", "1e400 m", "0/0", "/",
                                  "(", "m**m", "2**100000 m", "mm mm /"]),
                 st.lists(st.integers(0, 3), max_size=3), st.booleans())


@settings(max_examples=150, deadline=None, derandomize=True)
@given(data=st.data())
def test_random_scene_mutations_give_a_scene_or_a_scene_error(data):
    import tomllib

    from peelnet.scene import parse_scene

    doc = tomllib.loads(SCENE_TEXT)
    for _ in range(data.draw(st.integers(1, 3))):
        section = data.draw(st.sampled_from(sorted(doc)))
        node = doc[section]
        if isinstance(node, list):
            node = node[data.draw(st.integers(0, len(node) - 1))]
        key = data.draw(st.sampled_from(sorted(node) + ["extra_key"]))
        if data.draw(st.booleans()) and key in node:
            del node[key]
        else:
            node[key] = data.draw(JUNK)
    import tomli_w

    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        return                                    # not representable as TOML
    try:
        sc = parse_scene(text, path="mutant.toml")
    except (pn.SceneError, pn.NetworkError) as exc:
        assert "mutant.toml" in str(exc)
        return
    assert isinstance(sc.network, pn.Network)


def _serpentine(segments):
    net = pn.Network(viscosity=1e-3)
    net.add_inlet("in", pressure=pn.Step(0.0, 30e3))
    pn.serpentine(net, "k", "in", segments=segments, total_length=0.2, radius=1e-3,
                  compliance=9.7e-12, beam_length=0.125)
    return net


@pytest.mark.parametrize("segments,rtol", [
    (4, 1e-4), (6, 1e-3), (6, 1e-5), (3, 1e-3), (5, 1e-4), (3, 1e-4), (5, 1e-3)])
def test_serpentine_fills_from_dry(segments, rtol):
    """A sealed serpentine (the actuator's core) filled from dry for 10 s: fronts pass
    every junction between dry segments. (3, 1e-3), (5, 1e-4), (3, 1e-4) and (5, 1e-3)
    failed (SolverError at 0.135, 9.28, 7.89 and 0.0195 s: a junction between a nearly
    dry segment end and the next, dry, segment was projected into its neighbours' range
    and its converged pressure landed anywhere in it) until the junctions were balanced
    exactly inside each Newton iterate (stepper._clip_nodes)."""
    net = _serpentine(segments)
    res = pn.simulate(net, 10.0, rtol=rtol, save_at=np.linspace(0, 10, 11))
    assert res.mass_balance_error() < 1e-9
    for n in net.nodes:
        # within the range to 1e-2 rtol, as the scenes above (measured: round-off)
        p = res.node_pressure(n)
        assert p.min() > -1e-2 * rtol * 30e3 and p.max() < 30e3 * (1 + 1e-2 * rtol)
