"""The check valve: its law (exact ramp outside the band, C1 inside, the leak), the kernels
against their numpy twin and finite differences, steady and transient runs against closed
forms and independent solves, scenes, errors."""

import numpy as np
import pytest
from scipy.optimize import brentq

import peelnet as pn
from peelnet.discretise import discretise
from peelnet.errors import NetworkError, SceneError
from peelnet.faces import CHECK, CHECK_LEAK, LINEAR, edge_flux, edge_flux_ref
from peelnet.kernels import assemble_ref

from netgen import random_network
from test_kernels import _eval, _fd_check, _state

CH = dict(radius=0.25e-3, compliance=2.11e-12)
G = 1e-12          # m^3/(Pa s): 30 kPa drives 30 nL/s, like a 20 mm wet channel


# --------------------------------------------------------------------------- the law
def test_ramp_is_exact_outside_the_band_and_c1_at_its_edges():
    """G max(x, 0) exactly outside 0 < x < band (x = dp - p_crack), plus the leak; the
    cubic inside meets it in value and slope, rises monotonically, stays below the ramp
    by at most 4 band / 27 and never passes fluid backwards."""
    band, crack = 50.0, 2e3
    for dp in (crack + band, crack + 1e3, 3e4):                   # open
        q, s = edge_flux(CHECK, G, dp, crack, band)
        assert q == pytest.approx(G * (dp - crack + CHECK_LEAK * dp), rel=1e-15)
        assert s == pytest.approx(G * (1 + CHECK_LEAK), rel=1e-15)
    for dp in (crack, crack - 1.0, 0.0, -3e4):                    # closed: the leak only
        q, s = edge_flux(CHECK, G, dp, crack, band)
        assert q == pytest.approx(G * CHECK_LEAK * dp, rel=1e-15, abs=0.0)
        assert s == pytest.approx(G * CHECK_LEAK, rel=1e-15)
    for edge in (crack, crack + band):                            # value and slope meet
        eps = 1e-9 * band
        lo, hi = edge_flux(CHECK, G, edge - eps, crack, band), edge_flux(CHECK, G, edge + eps,
                                                                          crack, band)
        assert abs(hi[0] - lo[0]) < 1e-8 * G * band
        assert abs(hi[1] - lo[1]) < 1e-7 * G
    x = np.linspace(crack, crack + band, 1001)
    q = np.array([edge_flux(CHECK, G, v, crack, band)[0] for v in x]) - G * CHECK_LEAK * x
    assert np.all(np.diff(q) > 0)
    gap = G * (x - crack) - q
    assert np.all(gap >= -1e-12 * G * band)
    assert gap.max() == pytest.approx(4 * G * band / 27, rel=1e-5)
    # a bare ramp with band 0, and a manifold is linear
    assert edge_flux(CHECK, G, crack + 1.0, crack, 0.0)[0] == pytest.approx(
        G * (1 + CHECK_LEAK * (crack + 1.0)), rel=1e-12)
    assert edge_flux(LINEAR, G, 5.0, 0.0, 0.0) == (5.0 * G, G)


def test_ramp_twin():
    rng = np.random.default_rng(0)
    dp = rng.uniform(-3e3, 3e3, 500)
    crack = rng.uniform(0, 1e3, 500)
    band = np.where(rng.random(500) < 0.2, 0.0, rng.uniform(0, 800, 500))
    kind = np.where(rng.random(500) < 0.5, CHECK, LINEAR)
    q, s = edge_flux_ref(kind, G, dp, crack, band)
    for k in range(500):
        a, b = edge_flux(int(kind[k]), G, dp[k], crack[k], band[k])
        assert a == pytest.approx(q[k], rel=1e-14, abs=1e-30)
        assert b == pytest.approx(s[k], rel=1e-14, abs=1e-30)


# ------------------------------------------------------------------------ kernels
def _with_check_valves(seed, band=2e3):
    net = random_network(seed, prewet_fraction=0.5)
    rng = np.random.default_rng(100 + seed)
    js = [n for n in net.nodes if n.startswith("j")]
    for k in range(3):
        u, v = rng.choice(js, 2, replace=False)
        net.add_check_valve(f"cv{k}", str(u), str(v), conductance=float(rng.uniform(0.5, 5)) * G,
                            cracking_pressure=float(rng.uniform(0, 3e3)), band=band)
    net.add_check_valve("cv_in", "in0", js[0], conductance=G)
    return net


@pytest.mark.parametrize("seed", range(4))
def test_kernels_match_numpy_twin_and_finite_differences(seed):
    system = discretise(_with_check_valves(seed), cells=6)
    y = _state(system, seed)
    out, P, q = _eval(system, y)
    F, dF, V, dV, bflux = assemble_ref(system.kern, P, q, system.nnz)
    for name, ref in (("F", F), ("dF", dF), ("V", V), ("dV", dV), ("bflux", bflux)):
        scale = np.max(np.abs(ref)) or 1.0
        assert np.max(np.abs(out[name] - ref)) <= 1e-12 * scale, name
    assert _fd_check(system, y) < 1e-5


# ------------------------------------------------------------------------- steady
def _line(crack=0.0, reverse=False, band=1.0):
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out", pressure=2e3)
    u, v = ("out", "in") if reverse else ("in", "out")
    net.add_check_valve("cv", u, v, conductance=G, cracking_pressure=crack, band=band)
    return net


def test_steady_forward_flow_is_the_ramp():
    for crack in (0.0, 5e3):
        sol = pn.steady(_line(crack))
        dp = 28e3
        assert sol.flow("cv") == pytest.approx(G * (dp - crack + CHECK_LEAK * dp), rel=1e-13)


def test_reversed_check_valve_blocks_steady_flow():
    """28 kPa against the valve: only the leak, 1e-12 of the open flow."""
    sol = pn.steady(_line(reverse=True))
    assert sol.flow("cv") == pytest.approx(-G * CHECK_LEAK * 28e3, rel=1e-12)
    # cracking pressure above the drop: closed too
    sol = pn.steady(_line(crack=40e3))
    assert abs(sol.flow("cv")) <= G * CHECK_LEAK * 28e3 * (1 + 1e-12)


def test_steady_check_valve_feeding_a_channel_against_a_scalar_solve():
    """inlet -> check valve (5 kPa cracking) -> junction -> peeling channel -> outlet: the
    junction pressure solves G (P - p_j - p_c) = (Phi(p_j) - Phi(0)) / L (brentq)."""
    P, pc, L = 30e3, 5e3, 20e-3
    net = pn.Network()
    net.add_inlet("in", pressure=P)
    net.add_junction("j")
    net.add_outlet("out")
    net.add_check_valve("cv", "in", "j", conductance=G, cracking_pressure=pc, band=0.0)
    net.add_channel("c", "j", "out", length=L, **CH)
    sol = pn.steady(net)
    law = net.law("c")
    phi0 = float(law.potential(np.array([0.0]))[0])

    def f(p):
        dp = P - p
        return G * (dp - pc + CHECK_LEAK * dp) - (float(law.potential(np.array([p]))[0]) -
                                                    phi0) / L
    pj = brentq(f, 0.0, P - pc, xtol=1e-12, rtol=1e-15)
    assert sol.pressure("j") == pytest.approx(pj, rel=1e-10)
    assert sol.flow("cv") == pytest.approx(sol.flow("c"), rel=1e-12)


def test_check_valves_in_series_with_a_closed_one_between():
    """A junction between two check valves that both close keeps a pressure (the leak
    gives its row a diagonal): no singular matrix, flows ~ the leak."""
    net = pn.Network()
    net.add_inlet("in", pressure=1e3)
    net.add_junction("j")
    net.add_outlet("out", pressure=30e3)
    net.add_check_valve("a", "in", "j", conductance=G)
    net.add_check_valve("b", "j", "out", conductance=G)
    sol = pn.steady(net)
    assert 1e3 < sol.pressure("j") < 30e3
    assert abs(sol.flow("a")) < 1e-10 * G * 29e3


# ---------------------------------------------------------------------- transient
def _pumped_channel(inlet, crack=0.0, manifold=False):
    net = pn.Network(contact_gap=1e-13)
    net.add_inlet("in", pressure=inlet)
    net.add_junction("j")
    net.add_junction("end")
    if manifold:
        net.add_manifold("cv", "in", "j", length=10e-3, radius=0.05e-3)
    else:
        net.add_check_valve("cv", "in", "j", conductance=G, cracking_pressure=crack)
    net.add_channel("c", "j", "end", length=20e-3, **CH)
    return net


def test_sealed_channel_behind_a_check_valve_fills_to_inlet_minus_cracking():
    """A sealed channel fills until the drop across the valve is its cracking pressure:
    its pressure ends within the band (1 Pa, where the flow vanishes like x^2) above
    P - p_c, and mass balances."""
    res = pn.simulate(_pumped_channel(30e3, crack=5e3), 20.0, cells=16, save_at=[20.0])
    assert res.mass_balance_error() < 1e-12
    p = np.append(res.pressure("c")[-1], res.node_pressure("j")[-1])
    assert np.all(p > 25e3 - 1.0 - 1e-6 * 25e3) and np.all(p <= 25e3 + 1e-6 * 25e3)


def test_oscillating_source_through_a_check_valve_never_drains():
    """P sin(2 pi t / T) into a sealed channel: through the check valve the stored volume
    never falls, and it is kept through the negative half waves; through a manifold it
    falls again (the test can fail). The saved volumes are interpolated from the BDF
    polynomial, good to the local error tolerance: at rtol 1e-4 they dip by up to 2.2e-4
    of the volume between saves (either booking), at rtol 1e-6 by 7e-11 -- so rtol 1e-6
    and a bound of 1e-8. The leak (1e-12 G) loses ~5e-12 of it over the run."""
    src = pn.Function(lambda t: 30e3 * np.sin(2 * np.pi * t / 0.2))
    t = np.linspace(0, 1.0, 401)
    res = pn.simulate(_pumped_channel(src), 1.0, cells=16, save_at=t, rtol=1e-6)
    V = res.volume()
    assert res.mass_balance_error() < 1e-12
    assert np.all(np.diff(V) >= -1e-8 * V.max())
    assert V[-1] == pytest.approx(V.max(), rel=1e-9)
    # a positive half wave fills, the negative one after it keeps, the next fills more
    k = np.searchsorted(t, [0.1, 0.2, 0.3])
    assert V[k[0]] > 0.1 * V[-1] and V[k[1]] == pytest.approx(V[k[0]], rel=1e-6)
    assert V[k[2]] > 1.05 * V[k[1]]
    back = pn.simulate(_pumped_channel(src, manifold=True), 1.0, cells=16, save_at=t)
    Vm = back.volume()
    assert np.min(np.diff(Vm)) < -1e-3 * Vm.max()


def test_transient_reaches_the_steady_flows():
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("j")
    net.add_outlet("out")
    net.add_check_valve("cv", "in", "j", conductance=G, cracking_pressure="5 kPa")
    net.add_channel("c", "j", "out", length=20e-3, **CH)
    sol = pn.steady(net)
    res = pn.simulate(net, 30.0, cells=24, rtol=1e-6, save_at=[30.0])
    assert res.flow("cv")[-1] == pytest.approx(sol.flow("cv"), rel=1e-4)
    assert res.node_pressure("j")[-1] == pytest.approx(sol.pressure("j"), rel=1e-4)


# --------------------------------------------------------------------- input, scenes
def test_bad_input_names_the_check_valve():
    net = pn.Network()
    net.add_inlet("in", pressure=1e3)
    net.add_outlet("out")
    with pytest.raises(NetworkError, match=r"check_valve 'cv'.conductance: must be > 0"):
        net.add_check_valve("cv", "in", "out", conductance=-1e-12)
    with pytest.raises(NetworkError, match=r"check_valve 'cv'.cracking_pressure: must be >= 0"):
        net.add_check_valve("cv", "in", "out", conductance=G, cracking_pressure=-5)
    with pytest.raises(NetworkError, match=r"check_valve 'cv': unknown node 'ot'.*'out'"):
        net.add_check_valve("cv", "in", "ot", conductance=G)
    net.add_check_valve("cv", "in", "out", conductance="1e-12 m^3/(Pa*s)")
    assert net.conductance("cv") == pytest.approx(G)
    net.add_junction("j")
    net.add_channel("c", "out", "j", length=1e-2, **CH)
    with pytest.raises(NetworkError, match="'c' is a peeling channel"):
        net.conductance("c")


SCENE = """
[network]
viscosity = "1 mPa*s"
[[inlet]]
name = "in"
pressure = "30 kPa"
[[junction]]
name = "j"
[[outlet]]
name = "out"
[[check_valve]]
name = "cv"
from = "in"
to = "j"
conductance = "1e-12 m^3/(Pa*s)"
cracking_pressure = "5 kPa"
[[channel]]
name = "c"
from = "j"
to = "out"
length = "20 mm"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
"""


def test_scene_round_trip(tmp_path):
    f = tmp_path / "cv.toml"
    f.write_text(SCENE)
    sc = pn.load_scene(f)
    d = sc.network.edge("cv")
    assert d["kind"] == "check_valve" and d["conductance"] == pytest.approx(G)
    assert d["cracking_pressure"] == pytest.approx(5e3) and d["band"] == 1.0
    out = tmp_path / "again.toml"
    pn.save_scene(sc.network, out)
    d2 = pn.load_scene(out).network.edge("cv")
    assert {k: d2[k] for k in ("conductance", "cracking_pressure", "band")} == \
        {k: d[k] for k in ("conductance", "cracking_pressure", "band")}
    again = pn.Network.from_networkx(sc.network.to_networkx())
    assert again.edge("cv")["cracking_pressure"] == pytest.approx(5e3)


def test_scene_errors_name_the_check_valve(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(SCENE.replace('conductance = "1e-12 m^3/(Pa*s)"', 'conductance = "1 kPa"'))
    with pytest.raises(SceneError, match=r"check_valve 'cv'.conductance"):
        pn.load_scene(f)
    f.write_text(SCENE.replace('to = "j"\nconductance', 'to = "k"\nconductance'))
    with pytest.raises(SceneError, match=r"check_valve 'cv'.to.*unknown node 'k'"):
        pn.load_scene(f)


def test_info_and_picture(tmp_path, capsys):
    f = tmp_path / "cv.toml"
    f.write_text(SCENE)
    from peelnet.cli import main

    assert main(["info", str(f)]) == 0
    assert "1 check valves" in capsys.readouterr().out
    from peelnet.plot import plot_network

    res = pn.simulate(pn.load_scene(f), 0.05, cells=8)
    plot_network(res, tmp_path / "net.png")
    assert (tmp_path / "net.png").stat().st_size > 0


@pytest.mark.parametrize("crack", [0.0, 1.0, 100.0, 1e3])
@pytest.mark.parametrize("rtol", [1e-4, 1e-6])
def test_valve_cracking_into_a_dry_channel(crack, rtol):
    """A sine source through a check valve into a dry sealed channel. Behind the closed
    valve the junction sees only the leak and the dry channel (flux ~1e-25 p^4): before
    its exact bracketed balance (stepper._node_root) Newton failed here for every
    cracking pressure above 1 Pa (steps of 1e10 error-norm units, or creeping at 0.998
    per iteration). Nothing enters before the source exceeds the cracking pressure."""
    T = 0.2
    src = pn.Function(lambda t: 30e3 * np.sin(2 * np.pi * t / T))
    net = _pumped_channel(src, crack=crack)
    t_c = np.arcsin(crack / 30e3) * T / (2 * np.pi)
    save = np.unique(np.concatenate([[0.999 * t_c] if t_c > 0 else [], np.linspace(0, 0.4, 41)]))
    res = pn.simulate(net, 0.4, cells=16, rtol=rtol, save_at=save)
    assert res.mass_balance_error() < 1e-12
    V = res.volume()
    assert V[-1] > 1e-10
    if t_c > 0:
        k = int(np.searchsorted(res.t, 0.999 * t_c))
        assert V[k] - V[0] < 1e-9 * V[-1]


def test_check_valves_in_series_into_a_dry_channel():
    """A sine source through two check valves in series into a dry sealed channel: the
    two valve nodes' exact balances are coupled, and one sweep of them per Newton
    iterate left the pair off by the valve's opening -- Newton diverged at the second
    node (t = 2.2 ms, both tolerances). Repeated sweeps converge; fluid passes only while
    the source exceeds both cracking pressures, and mass balances."""
    T, crack = 0.2, 1e3
    src = pn.Function(lambda t: 30e3 * np.sin(2 * np.pi * t / T))
    net = pn.Network(contact_gap=1e-13)
    net.add_inlet("in", pressure=src)
    for n in ("j", "k", "end"):
        net.add_junction(n)
    net.add_check_valve("cv1", "in", "j", conductance=G, cracking_pressure=crack)
    net.add_check_valve("cv2", "j", "k", conductance=G, cracking_pressure=crack)
    net.add_channel("c", "k", "end", length=20e-3, **CH)
    t_c = np.arcsin(2 * crack / 30e3) * T / (2 * np.pi)
    save = np.unique(np.concatenate([[0.99 * t_c], np.linspace(0, 0.4, 41)]))
    res = pn.simulate(net, 0.4, cells=16, rtol=1e-4, save_at=save)
    assert res.mass_balance_error() < 1e-12
    V = res.volume()
    assert V[-1] > 1e-10
    k = int(np.searchsorted(res.t, 0.99 * t_c))
    assert V[k] - V[0] < 1e-9 * V[-1]
    # the stored volume never falls by more than the interpolation of saved volumes
    # allows at rtol 1e-4 (2.2e-4 of the change between saves, measured in
    # test_oscillating_source_through_a_check_valve_never_drains)
    dV = np.diff(V)
    assert np.all(dV >= -2.2e-4 * np.abs(dV).max())
