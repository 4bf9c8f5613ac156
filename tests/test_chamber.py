"""The compliant chamber (a node that stores V = C p): against closed forms and an
independent ODE solve, mass balance under both bookings, its volume through a jump,
steady states, scenes, pictures and errors."""

import networkx as nx
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import peelnet as pn
from peelnet import linalg
from peelnet.discretise import discretise
from peelnet.errors import NetworkError, SceneError
from peelnet.kernels import assemble_ref, assemble_step

from netgen import random_network
from test_kernels import _add_cluster_faces, _eval, _fd_check, _state

CH = dict(radius=0.25e-3, compliance=2.11e-12)
C = 0.5e-12                       # m^3/Pa: 0.5 uL/kPa
MU = 1e-3


def _rc(pressure=10e3, L=10e-3, r=0.1e-3):
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=pressure)
    net.add_chamber("ch", compliance="0.5 uL/kPa")
    net.add_manifold("m", "in", "ch", length=L, radius=r)
    tau = 8 * MU * L / (np.pi * r ** 4) * C
    return net, tau


def test_compliance_units_and_volume_accessor():
    net, _ = _rc()
    assert net.node("ch")["kind"] == "chamber"
    assert net.node("ch")["compliance"] == pytest.approx(C, rel=1e-15)


def test_rc_charging_through_a_manifold():
    """``p = P (1 - exp(-t / RC))``, R = 8 mu L / (pi r^4). The error follows the
    tolerance (measured max |p - exact| / P: 3.2e-4, 6.8e-6, 6.8e-8 at rtol 1e-4, 1e-6,
    1e-8), so the bounds are 3x those at 1e-6 and 1e-8 and the study's ratio must hold;
    the chamber's volume is the network's and it balances to round-off."""
    P = 10e3
    net, tau = _rc(P)
    t = np.linspace(0, 5 * tau, 51)
    errs = {}
    for rtol in (1e-6, 1e-8):
        res = pn.simulate(net, 5 * tau, save_at=t, rtol=rtol)
        exact = P * (1 - np.exp(-res.t / tau))
        errs[rtol] = np.abs(res.node_pressure("ch") - exact).max() / P
        assert res.mass_balance_error() < 1e-12
        np.testing.assert_allclose(res.node_volume("ch"), C * res.node_pressure("ch"),
                                   rtol=1e-15)
        np.testing.assert_allclose(res.volume(), res.node_volume("ch"), rtol=1e-15)
        np.testing.assert_allclose(res.boundary_volume("in")[-1], res.volume()[-1],
                                   rtol=1e-12)
    assert errs[1e-6] < 2e-5 and errs[1e-8] < 2e-7
    assert errs[1e-6] / errs[1e-8] > 30


def test_chamber_filled_through_a_peeling_channel_from_dry():
    """A dry channel between a 30 kPa inlet and a chamber: the front crosses, the
    chamber charges to the inlet pressure (the steady state: it stores nothing more),
    the network's volume is the channel's plus the chamber's, and mass balances."""
    P = 30e3
    net = pn.Network()
    net.add_inlet("in", pressure=P)
    net.add_chamber("ch", compliance=C)
    net.add_channel("c", "in", "ch", length=20e-3, **CH)
    res = pn.simulate(net, 60.0, cells=16, save_at=np.linspace(0, 60, 61))
    assert res.mass_balance_error() < 1e-12
    p = res.node_pressure("ch")
    # it charges monotonically to P: the stepper's overshoot is within its tolerance
    # (measured 30000.22 Pa, 7e-6 of P, at rtol 1e-4)
    assert p[0] == 0.0 and np.all(np.diff(p) > -1e-4 * P) and p.max() < (1 + 1e-4) * P
    # measured 29999.998 Pa at 60 s
    assert p[-1] == pytest.approx(P, rel=1e-5)
    # (res.volume() interpolates the booked volumes, res.volume("c") applies the area
    # law to interpolated pressures: they agree to the tolerance -- measured 2.6e-5)
    np.testing.assert_allclose(res.volume(), res.volume("c") + res.node_volume("ch"),
                               rtol=1e-4)
    assert res.node_volume("ch")[-1] == pytest.approx(C * P, rel=1e-5)
    assert pn.steady(net).pressure("ch") == pytest.approx(P, rel=1e-12)


def _with_chambers(seed):
    """A random network with half its junctions turned into chambers."""
    g = random_network(seed, prewet_fraction=0.5).to_networkx()
    rng = np.random.default_rng(seed)
    js = [n for n, d in g.nodes(data=True) if d["kind"] == "junction" and g.degree(n) > 1]
    for n in js[::2]:
        g.nodes[n].update(kind="chamber", compliance=float(rng.uniform(0.1, 2)) * C)
    return pn.Network.from_networkx(g)


@pytest.mark.parametrize("seed", range(4))
def test_kernels_with_chambers_match_numpy_twin_and_finite_differences(seed):
    net = _with_chambers(seed)
    assert any(net.node(n)["kind"] == "chamber" for n in net.nodes)
    system = discretise(net, cells=6)
    y = _state(system, seed)
    out, P, q = _eval(system, y)
    F, dF, V, dV, bflux = assemble_ref(system.kern, P, q, system.nnz)
    for name, ref in (("F", F), ("dF", dF), ("V", V), ("dV", dV), ("bflux", bflux)):
        scale = np.max(np.abs(ref)) or 1.0
        assert np.max(np.abs(out[name] - ref)) <= 1e-12 * scale, name
    assert _fd_check(system, y) < 1e-5
    # the fused step kernel: chambers are storage rows, V - Vhist - hb F
    K = system.kern
    hb = 3e-3
    vhist = np.random.default_rng(seed).uniform(0, 1e-12, system.n_p)
    R = np.zeros(system.n_p)
    Jd = np.zeros(system.nnz)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    z = lambda: np.zeros(K.n_cells)  # noqa: E731
    assemble_step(K, act, P, q, True, hb, hb, vhist, R, Jd, np.zeros(system.n_p),
                  np.zeros(system.n_bnd), z(), z(), z(), z())
    store = np.r_[np.ones(K.n_cells, bool), K.node_C > 0]
    ref_R = -hb * out["F"] + np.where(store, out["V"] - vhist, 0.0)
    np.testing.assert_allclose(R, ref_R, rtol=1e-12, atol=1e-12 * np.abs(ref_R).max())
    _add_cluster_faces(system, Jd, hb)
    ref_J = out["dV"] - hb * out["dF"]
    np.testing.assert_allclose(Jd, ref_J, rtol=1e-12, atol=1e-12 * np.abs(ref_J).max())


@pytest.mark.parametrize("seed", range(3))
def test_random_network_with_chambers_balances_and_active_set_agrees(seed):
    """A random network with chambers filled from dry: mass balances, the chambers'
    volumes are part of the network's, and the active set changes nothing beyond the
    tolerance (against every cell active)."""
    net = _with_chambers(seed)
    res = pn.simulate(net, 0.05, cells=8, rtol=1e-6, save_at=[0.02, 0.05])
    full = pn.simulate(net, 0.05, cells=8, rtol=1e-6, save_at=[0.02, 0.05], active_set=False)
    assert res.mass_balance_error() < 1e-12 and full.mass_balance_error() < 1e-12
    chambers = [n for n in net.nodes if net.node(n)["kind"] == "chamber"]
    for n in chambers:
        np.testing.assert_allclose(res.node_pressure(n), full.node_pressure(n), rtol=1e-3,
                                   atol=1e-3 * 30e3)
    np.testing.assert_allclose(res.volume(), full.volume(), rtol=1e-3)


@pytest.mark.parametrize("via", ["check_valve", "manifold"])
def test_pump_into_a_chamber_is_flux_booked_exactly(via):
    """A pump into a chamber (directly, or through a manifold -- a manifold cluster with
    a chamber stores, so it is not floating): no pressure boundary, so flux booking;
    the chamber holds exactly Q t, at p = Q t / C."""
    Q = 1e-9
    net = pn.Network()
    net.add_inlet("pump", flow=Q)
    net.add_chamber("ch", compliance=C)
    if via == "manifold":
        net.add_manifold("m", "pump", "ch", length=10e-3, radius=0.1e-3)
    else:
        net.add_check_valve("cv", "pump", "ch", conductance=1e-12)
    res = pn.simulate(net, 0.5, save_at=np.linspace(0, 0.5, 11))
    assert res.stats["booking"] == "flux"
    assert res.mass_balance_error() < 1e-12
    np.testing.assert_allclose(res.node_volume("ch"), Q * res.t, rtol=1e-9, atol=1e-24)
    np.testing.assert_allclose(res.node_pressure("ch"), Q * res.t / C, rtol=1e-9,
                               atol=1e-9)


def _sine_through_check_valve(rtol, max_step):
    G, P, T = 1e-12, 30e3, 0.2
    net = pn.Network()
    net.add_inlet("in", pressure=pn.Function(lambda t: P * np.sin(2 * np.pi * t / T),
                                             max_step=max_step))
    net.add_chamber("ch", compliance=C)
    net.add_check_valve("cv", "in", "ch", conductance=G, band=0.0)
    t = np.linspace(0, 1.0, 201)
    res = pn.simulate(net, 1.0, save_at=t, rtol=rtol)
    ref = solve_ivp(lambda t, p: [G / C * max(P * np.sin(2 * np.pi * t / T) - p[0], 0.0)],
                    (0, 1.0), [0.0], t_eval=t, rtol=1e-12, atol=1e-9, max_step=2e-4,
                    method="DOP853")
    return res, ref.y[0], P


def test_oscillating_source_through_a_check_valve_never_lets_the_chamber_fall():
    """``C dp/dt = G max(P sin(w t) - p, 0)`` solved independently (DOP853, 1e-12). The
    chamber charges on the rising part of each wave and holds between. Convergence
    study (max |p - ref| / P, the callable's max_step T/40): 5.0e-4, 4.3e-5, 3.8e-7 at
    rtol 1e-4, 1e-6, 1e-8 (with max_step T/200: 1.2e-4, 1.2e-5, 4.5e-7) -- bound 1e-6 at
    rtol 1e-8. Saved pressures come from the BDF polynomial, which dips across the
    valve's closing kink by at most 3.5e-5 Pa at rtol 1e-8 (6 Pa at 1e-4): the bound on
    a fall is rtol P."""
    res, ref, P = _sine_through_check_valve(1e-8, 0.2 / 40)
    p = res.node_pressure("ch")
    assert np.abs(p - ref).max() < 1e-6 * P
    assert np.diff(p).min() > -1e-8 * P
    assert res.mass_balance_error() < 1e-12
    # it holds once the falling source is below it (0.1 -> 0.2 s: negative) and
    # charges further on the next rise
    t = res.t
    k = np.searchsorted(t, [0.11, 0.19, 0.3])
    assert p[k[1]] == pytest.approx(p[k[0]], rel=1e-9)
    assert p[k[2]] > 1.2 * p[k[1]]


def test_chamber_keeps_its_volume_through_a_jump():
    """A step of the inlet pressure (declared): the consistent re-initialisation keeps
    the chamber's volume, so its pressure is continuous, then it relaxes to the new
    inlet pressure like an RC circuit."""
    net, tau = _rc(pn.Step(2 * tau_of_rc(), 0.0, initial=10e3))
    t_j = 2 * tau
    res = pn.simulate(net, 6 * tau, save_at=np.linspace(0, 6 * tau, 61), rtol=1e-8)
    p = res.node_pressure("ch")
    k = np.searchsorted(res.t, t_j)
    p_j = 10e3 * (1 - np.exp(-2.0))
    assert p[k] == pytest.approx(p_j, rel=1e-6)
    late = res.t > t_j
    np.testing.assert_allclose(p[late], p_j * np.exp(-(res.t[late] - t_j) / tau),
                               rtol=1e-4, atol=1e-6 * 10e3)
    assert res.mass_balance_error() < 1e-12


def tau_of_rc():
    return _rc()[1]


def test_bad_input_names_the_chamber():
    net = pn.Network()
    with pytest.raises(NetworkError, match="chamber 'ch'.*compliance.*> 0"):
        net.add_chamber("ch", compliance=0.0)
    with pytest.raises(NetworkError, match="chamber 'ch'.*compliance"):
        net.add_chamber("ch", compliance="3 mm")
    net.add_chamber("ch", compliance=C)
    with pytest.raises(NetworkError, match="'ch'"):
        net.add_junction("ch")
    net.add_inlet("in", pressure=1e3)
    net.add_junction("j")
    net.add_manifold("m", "in", "j", length=1e-3, radius=1e-4)
    net.add_manifold("m2", "j", "ch", length=1e-3, radius=1e-4)
    res = pn.simulate(net, 1e-3, save_at=[1e-3])
    with pytest.raises(NetworkError, match="'j' is a junction, not a chamber.*chambers: ch"):
        res.node_volume("j")
    with pytest.raises(NetworkError, match="no node 'chh'"):
        res.node_volume("chh")


def test_scene_networkx_round_trip_info_and_picture(tmp_path, capsys):
    from peelnet.cli import main
    from peelnet.plot import plot_network

    f = tmp_path / "chamber.toml"
    f.write_text("""
[[inlet]]
name = "in"
pressure = "10 kPa"
pos = [0, 0]
[[chamber]]
name = "ch"
compliance = "0.5 uL/kPa"
pos = [0.01, 0]
[[manifold]]
name = "m"
from = "in"
to = "ch"
length = "10 mm"
radius = "0.1 mm"
[run]
t_end = "0.5 s"
""")
    net = pn.load_scene(f).network
    assert net.node("ch")["compliance"] == pytest.approx(C, rel=1e-15)
    out = tmp_path / "again.toml"
    pn.save_scene(net, out)
    again = pn.load_scene(out).network
    assert again.node("ch") == net.node("ch")
    back = pn.Network.from_networkx(net.to_networkx())
    assert back.node("ch")["compliance"] == net.node("ch")["compliance"]
    assert isinstance(net.to_networkx(), nx.MultiDiGraph)
    main(["info", str(f)])
    assert "1 chamber" in capsys.readouterr().out
    res = pn.simulate(net, 0.05)
    plot_network(res, tmp_path / "net.png")
    assert (tmp_path / "net.png").stat().st_size > 0


def test_scene_errors_name_the_chamber(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("""
[[inlet]]
name = "in"
pressure = 1e3
[[chamber]]
name = "ch"
compliance = -1e-12
[[manifold]]
name = "m"
from = "in"
to = "ch"
length = 1e-3
radius = 1e-4
""")
    with pytest.raises(SceneError, match=r"chamber 'ch'.*compliance"):
        pn.load_scene(f)
    f.write_text(f.read_text().replace("compliance = -1e-12", "volume = 1e-12"))
    with pytest.raises(SceneError, match=r"chamber 'ch'.*(volume|compliance)"):
        pn.load_scene(f)
