"""Valves: builder checks, Jacobian coupling, closing, leak floor, cascade, calibration."""

from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from peelnet.discretise import discretise
from peelnet.errors import NetworkError
from peelnet.kernels import assemble, assemble_ref
from peelnet.valves import CLOSED_AT, closing_pressure, fit_valve

NETWORKS = Path(__file__).resolve().parent.parent / "networks"
CH = dict(length=20e-3, radius=0.25e-3, compliance=2.11e-12)


def ring(pc, coupling=0.3, outlet=True, **kw):
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    if outlet:
        net.add_outlet("out")
    else:
        net.add_junction("out")          # sealed: a static line
    net.add_inlet("ctl", pressure=pc)
    net.add_channel("c", "in", "out", **CH)
    net.add_valve("v", channel="c", span=(0.4, 0.6), control="ctl", coupling=coupling, **kw)
    return net


@pytest.mark.parametrize("call, match", [
    (lambda n: n.add_valve("v2", channel="zz", span=(0.1, 0.2), control="ctl", coupling=1),
     "valve 'v2'.channel: unknown edge 'zz'"),
    (lambda n: n.add_valve("v2", channel="c", span=(0.6, 0.5), control="ctl", coupling=1),
     r"valve 'v2'.span: must satisfy 0 <= start < end <= 1"),
    (lambda n: n.add_valve("v2", channel="c", span=(0.5, 0.7), control="ctl", coupling=1),
     "overlaps valve 'v'"),
    (lambda n: n.add_valve("v2", channel="c", span=(0.7, 0.8), control="nope", coupling=1),
     "valve 'v2'.control: unknown node 'nope'"),
    (lambda n: n.add_valve("v2", channel="c", span=(0.7, 0.8), control="ctl", coupling=-1),
     "valve 'v2'.coupling: must be > 0"),
    (lambda n: n.add_valve("v", channel="c", span=(0.7, 0.8), control="ctl", coupling=1),
     "duplicate name 'v'"),
])
def test_add_valve_checks(call, match):
    with pytest.raises(NetworkError, match=match):
        call(ring(0.0))


def test_valve_on_manifold_rejected():
    net = ring(0.0)
    net.add_junction("x")
    net.add_manifold("m", "out", "x", length=1e-2, radius=1e-3)
    with pytest.raises(NetworkError, match="needs a peeling channel; 'm' is a manifold"):
        net.add_valve("v2", channel="m", span=(0.1, 0.2), control="ctl", coupling=1)


def _jac_check(net, y, cells=12, hb=2e-3):
    s = discretise(net, cells)
    K = s.kern
    P = np.concatenate([y, s.bc_pressures(0.0)])
    q = s.bc_flows(0.0)
    bufs = [np.zeros(s.n_p), np.zeros(s.nnz), np.zeros(K.n_cells), np.zeros(s.nnz),
            np.zeros(s.n_bnd)] + [np.zeros(K.n_cells) for _ in range(3)]
    assemble(K, P, q, True, *bufs)
    F, dF, V, dV, _ = bufs[:5]
    Fr, dFr, Vr, dVr, _ = assemble_ref(K, P, q, s.nnz)
    np.testing.assert_allclose(F, Fr, rtol=1e-10, atol=1e-12 * np.abs(Fr).max())
    np.testing.assert_allclose(dF, dFr, rtol=1e-10, atol=1e-12 * np.abs(dFr).max())
    np.testing.assert_allclose(dV, dVr, rtol=1e-10, atol=1e-12 * np.abs(dVr).max())

    def R(yy):
        PP = np.concatenate([yy, s.bc_pressures(0.0)])
        b = [np.zeros(s.n_p), np.zeros(s.nnz), np.zeros(K.n_cells), np.zeros(s.nnz),
             np.zeros(s.n_bnd)] + [np.zeros(K.n_cells) for _ in range(3)]
        assemble(K, PP, q, False, *b)
        r = -hb * b[0]
        r[:K.n_cells] += b[2]
        return r

    J = s.csr(dV - hb * dF)[:s.n_p, :s.n_p].toarray()
    Jfd = np.zeros_like(J)
    for j in range(s.n_p):
        h = 1e-6 * max(abs(y[j]), 1.0)
        e = np.zeros(s.n_p)
        e[j] = h
        Jfd[:, j] = (R(y + e) - R(y - e)) / (2 * h)
    scale = np.maximum(np.abs(J).max(axis=1, keepdims=True), 1e-300)
    return float(np.max(np.abs(J - Jfd) / scale))


@pytest.mark.parametrize("state", ["opening", "closing", "closed"])
def test_valve_jacobian_crosses_edges(state):
    """The control node (a junction on a control line) couples into the valve cells;
    checked against finite differences in three valve states."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("cin", pressure=60e3)
    net.add_junction("tap")
    net.add_junction("cend")
    net.add_channel("c", "in", "out", **CH)
    net.add_channel("l1", "cin", "tap", **CH)
    net.add_channel("l2", "tap", "cend", **CH)
    net.add_valve("v", channel="c", span=(0.3, 0.7), control="tap", coupling=1.0)
    s = discretise(net, 12)
    rng = np.random.default_rng(3)
    y = rng.uniform(1e3, 3e4, s.n_p)
    pc = {"opening": 5e3, "closing": 28e3, "closed": 2e5}[state]
    y[s.node_slot["tap"]] = pc
    assert s.kern.cell_ctrl.max() == s.node_slot["tap"]        # coupling to a free node
    assert _jac_check(net, y) < 1e-5


def test_ring_valve_sweep_monotone_to_leak_floor():
    """Steady flow falls monotonically with valve pressure and levels at the leak
    floor; no failure up to 10x the closing pressure."""
    p_close = closing_pressure(ring(0.0), "v", 30e3)
    assert p_close == pytest.approx(30e3 / 0.3, rel=2e-3)
    pcs = np.linspace(0.0, 10 * p_close, 41)
    q = np.array([pn.steady(ring(pc)).flow("c") for pc in pcs])
    assert np.all(np.diff(q) < 0)
    q0 = q[0]
    floor = q[pcs > 1.5 * p_close]
    assert np.all(floor < 1e-7 * q0) and np.all(floor > 0)   # a stated, tiny leak
    assert floor.max() / floor.min() < 3                      # a floor, not a collapse
    assert q[np.argmin(abs(pcs - 0.5 * p_close))] > 0.3 * q0


def test_leak_grows_with_leak_gap():
    a = pn.steady(ring(3e5, leak_gap=20e-9)).flow("c")
    b = pn.steady(ring(3e5, leak_gap=80e-9)).flow("c")
    # plane Poiseuille through the leak gap: q ~ h^3, so 4x the gap passes 64x. Measured
    # 63.83 / 64.02 / 64.24 / 64.42 at 32 / 64 / 128 / 256 cells (the footprint's edge,
    # resolved by the cells, adds or removes a little open length); bound 1%
    assert b / a == pytest.approx(64, rel=1e-2)


def test_static_closing_pressure_matches_closed_form():
    """Sealed line at 30 kPa (no flow): the centre cell reaches contact at
    p_c = (p + (A0 - A_contact)/a)/(coupling chi) -- crossing within 0.1% of it."""
    net = ring(0.0, outlet=False)
    s = discretise(net, 64)
    v = s.valves[0]
    pc = closing_pressure(net, "v", 30e3, chi_max=v["chi"])
    # closure of the centre cell exactly at contact, for the static line pressure
    a_open = v["A0"] + v["a"] * 30e3
    c_contact = (a_open - v["A_contact"]) / (a_open - v["A_leak"])
    got = []
    for factor in (0.999, 1.001):
        res = pn.simulate(ring(factor * pc, outlet=False), 0.2, cells=64, initial="steady",
                          save_at=[])
        np.testing.assert_allclose(res.node_pressure("out")[-1], 30e3, rtol=1e-6)
        got.append(res.closure("v")[-1])
    assert got[0] < c_contact < got[1], (got, c_contact)


def test_closing_and_reopening_conserves_mass():
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("ctl", pressure=pn.Piecewise([0.0, 0.2, 0.4, 0.6, 0.8],
                                                [0.0, 3e5, 0.0, 3e5, 0.0]))
    net.add_channel("c", "in", "out", **CH)
    net.add_valve("v", channel="c", span=(0.4, 0.6), control="ctl", coupling=0.3)
    res = pn.simulate(net, 1.2, cells=48, initial="steady", save_at=np.linspace(0, 1.2, 241))
    assert res.mass_balance_error() < 1e-9
    ev = res.events
    kinds = [e.kind for e in ev.where(element="v")]
    assert kinds == ["valve_closed", "valve_opened", "valve_closed", "valve_opened"]
    c = res.closure("v")
    assert c.min() >= 0 and c.max() <= 1 and c[0] == pytest.approx(0, abs=1e-9)
    # the event is interpolated inside the step: it agrees with the finely saved closure
    k = int(np.argmax(c >= CLOSED_AT))
    t_saved = res.t[k - 1] + (res.t[k] - res.t[k - 1]) * (CLOSED_AT - c[k - 1]) / (c[k] - c[k - 1])
    assert ev.first("valve_closed", "v") == pytest.approx(t_saved, abs=2 * (res.t[1] - res.t[0]))
    # closing pushes fluid out of the span: the stored volume drops while closing
    v = res.volume()
    assert v[np.argmin(abs(res.t - 0.2))] < v[0]


def test_saved_closure_follows_a_control_ramp_without_a_sawtooth():
    """Saved states inside a step take the prescribed control at their own time: with
    its value at the step's end, the saved closure under a ramp fell back by up to 0.023
    at every step (measured now: non-decreasing to 9e-9; bound 1e-6)."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("ctl", pressure=pn.Piecewise([0.0, 0.4, 0.6], [0.0, 0.0, 3e5]))
    net.add_channel("c", "in", "out", **CH)
    net.add_valve("v", channel="c", span=(0.4, 0.6), control="ctl", coupling=0.3)
    for method in ("bdf", "euler"):
        res = pn.simulate(net, 0.53, cells=48, initial="steady", method=method,
                          save_at=np.linspace(0.49, 0.53, 81))
        c = res.closure("v")[1:]
        assert c[-1] > 0.99 and np.diff(c).min() > -1e-6


def test_monitor_closure_of_a_cell_below_the_leak_is_shut_while_squeezed():
    """A squeezed cell whose fluid pressure opens no gap wider than the leak is shut
    (as Result.closure says); it used to read 0 (open) and emit a false valve_opened."""
    from peelnet.stepper import valve_closure

    U0, alpha, beta, Uc, Ul = 1.0, 1e-5, 1e-5, 0.01, 1e-3
    p = -(U0 - Ul) / alpha - 1.0           # u_open below the leak
    assert valve_closure(p, 3e5, U0, alpha, beta, Uc, Ul) == 1.0
    assert valve_closure(p, 0.0, U0, alpha, beta, Uc, Ul) == 0.0
    assert valve_closure(0.0, 0.0, U0, alpha, beta, Uc, Ul) == 0.0


def test_steady_with_valves_balances_and_initial_steady_stays():
    net = ring(50e3)
    sol = pn.steady(net, cells=32)
    res = pn.simulate(net, 0.5, cells=32, initial="steady", save_at=[0.25])
    np.testing.assert_allclose(res.flow("c", "start"), sol.flow("c"), rtol=1e-6)
    np.testing.assert_allclose(res.flow("c", "end"), sol.flow("c"), rtol=1e-6)
    z, p = sol.cell_pressures("c")
    np.testing.assert_allclose(res.pressure("c")[-1], p, rtol=1e-6, atol=1e-3)


def test_cascade_closing_times_scale_like_distance_squared():
    """Identical taps and valves on one dry control line: closing times are ordered by
    distance and follow t ~ x^2 (the line's similarity solution) within 2%.
    Measured: deviations 1.5%, 0.37%, 0.13%, 0.03%, 0.007% against the last tap."""
    from peelnet.scene import load_scene

    sc = load_scene(NETWORKS / "valve_cascade.toml")
    kw = sc.simulate_kwargs()
    res = pn.simulate(sc.network, **kw)
    n = 6
    x = 40e-3 * np.arange(1, n + 1)
    t0 = 1e-3                                            # the control step
    tc = np.array([res.events.first("valve_closed", f"v{i}") for i in range(1, n + 1)])
    assert np.all(np.isfinite(tc)) and np.all(np.diff(tc) > 0)
    c = (tc - t0) / x ** 2
    assert np.max(np.abs(c / c[-1] - 1)) < 0.02
    # the control front itself: t ~ x^2 to 0.5%. The worst tap is the first (fewest
    # cells behind its front): 0.64, 0.31, 0.19% at 32, 64, 128 cells per channel, and
    # 0.29-0.31% at 64 cells for rtol 1e-4..1e-6 with BDF2 and variable-order BDF, so
    # the deviation is spatial error and 0.5% bounds it at the scene's 64 cells
    ta = np.array([res.events.first("front_reached", f"tap{i}") for i in range(1, n + 1)])
    ca = (ta - t0) / x ** 2
    assert np.max(np.abs(ca / ca[-1] - 1)) < 5e-3
    assert res.mass_balance_error() < 1e-9


def test_cascade_closing_times_converge_with_the_tolerance():
    """On one mesh (16 cells) the valves' closing times converge to their tight
    tolerance values as the state does: each is the root of ``closure - threshold`` on
    the step's BDF polynomial. Measured, largest relative difference from rtol 1e-10,
    at rtol 1e-6 / 1e-7 / 1e-8: 2.9e-5 / 4.8e-7 / 8.3e-8; interpolating the closure
    linearly within the step stalled at 5.9e-5 / 6.6e-6 / 8.3e-6. The bound at 1e-8 is
    100x the tolerance."""
    from peelnet.scene import load_scene

    sc = load_scene(NETWORKS / "valve_cascade.toml")
    kw = dict(sc.simulate_kwargs(), cells=16, save_at=[])

    def closing(rtol):
        res = pn.simulate(sc.network, **dict(kw, rtol=rtol))
        return np.array([res.events.first("valve_closed", f"v{i}") for i in range(1, 7)])

    ref = closing(1e-10)
    assert np.all(np.isfinite(ref))
    assert np.max(np.abs(closing(1e-8) / ref - 1)) < 1e-6


@pytest.mark.parametrize("callable_control", [False, True])
def test_closing_time_under_a_control_ramp_converges(callable_control):
    """A valve closed by a prescribed control ramp: the event's root uses the control at
    each trial time (its schedule), so the closing time converges with the tolerance to
    where the saved closure (control at the output time) crosses ``CLOSED_AT``. A
    callable's value is known at step ends only; its closure is interpolated linearly
    within the step. Measured, 16 cells: Ramp 0.6786774 at rtol 1e-8 and 1e-10, callable
    0.6786779 / 0.6786775; the saved closure crosses in [0.678677, 0.678678]. Taking a
    Ramp's value at the step's end for every trial time put the event at 0.67863-0.67864
    at every rtol."""
    pcl = closing_pressure(ring(0.0), "v", 30e3)
    if callable_control:
        net = ring(pn.Function(lambda t: 2 * pcl * min(t, 1.0), breakpoints=[1.0]))
    else:
        net = ring(pn.Ramp(0.0, 1.0, 2 * pcl))
    kw = dict(cells=16, initial="steady")

    def closing(rtol):
        res = pn.simulate(net, 1.0, rtol=rtol, save_at=[], **kw)
        return res.events.first("valve_closed", "v")

    ref = closing(1e-10)
    # (a callable's closure interpolated linearly: an error of the step's size, 5.9e-7)
    assert abs(closing(1e-8) / ref - 1) < (2e-6 if callable_control else 1e-6)
    ts = np.linspace(0.6785, 0.6788, 301)
    res = pn.simulate(net, 1.0, rtol=1e-10, save_at=ts, **kw)
    k = int(np.argmax(res.closure("v") >= CLOSED_AT))
    assert k > 0 and res.t[k - 1] - 2e-7 <= ref <= res.t[k] + 2e-7


def test_fit_valve_round_trip():
    """Synthetic flow-vs-valve-pressure data from known parameters are fitted back."""
    geo = dict(line_pressure=30e3, length=20e-3, radius=0.25e-3, compliance=2.11e-12)
    pcs = np.linspace(0.0, 90e3, 10)
    q_true = np.array([pn.steady(ring(pc, coupling=0.3)).flow("c") for pc in pcs])
    fit = fit_valve(pcs, q_true, **geo, coupling0=0.6)
    assert fit["coupling"] == pytest.approx(0.3, rel=1e-6)
    assert fit["residual_rms"] < 1e-8
    # with 2% noise, the truth lies within 3 standard errors
    rng = np.random.default_rng(0)
    noisy = q_true * np.exp(rng.normal(0, 0.02, q_true.size))
    fit = fit_valve(pcs, noisy, **geo, coupling0=0.6)
    assert abs(fit["coupling"] - 0.3) < 3 * fit["coupling_error"] + 1e-3


def test_fit_valve_width():
    geo = dict(line_pressure=30e3, length=20e-3, radius=0.25e-3, compliance=2.11e-12)
    pcs = np.linspace(0.0, 90e3, 12)

    def flows(c, w):
        out = []
        for pc in pcs:
            net = pn.Network()
            net.add_inlet("in", pressure=30e3)
            net.add_outlet("out")
            net.add_inlet("ctl", pressure=pc)
            net.add_channel("c", "in", "out", **CH)
            net.add_valve("v", channel="c", span=(0.5 - w / 2, 0.5 + w / 2), control="ctl",
                          coupling=c)
            out.append(pn.steady(net).flow("c"))
        return np.array(out)

    q = flows(0.35, 0.3)
    fit = fit_valve(pcs, q, **geo, span=(0.4, 0.6), fit_width=True, coupling0=0.5)
    assert fit["coupling"] == pytest.approx(0.35, rel=1e-4)
    assert fit["width"] == pytest.approx(0.3, rel=1e-4)
