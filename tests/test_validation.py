"""Transient runs against independent references, with fitted convergence orders.

* dry channel filled at constant pressure (full law) vs the similarity solution,
  computed here by shooting on the Boltzmann-variable ODE;
* instantaneous release at a sealed end (thin-gap law) vs the Barenblatt solution.

Every tolerance below comes from the convergence study in the same test: the order is
fitted over a mesh sequence and asserted, and the finest-mesh error is held to its
measured value with a margin of about 2 (measured values are quoted in the comments).
"""

import math

import numpy as np
import pytest

import peelnet as pn
from peelnet.reference import Similarity, barenblatt, barenblatt_front

R, A, MU, P0 = 0.25e-3, 2.11e-12, 1e-3, 30e3
L_SIM = 40e-3          # long enough that the front stays inside up to t = 0.2 s


def order(ns, errs):
    return -np.polyfit(np.log(ns), np.log(errs), 1)[0]


@pytest.fixture(scope="module")
def similarity():
    return Similarity(P0, R, A, MU)


def filling(cells, **kw):
    # contact gap 0.1 pm: its pre-wet bias (~h_c/2h) is then far below these errors
    net = pn.Network(viscosity=MU, contact_gap=1e-13)
    net.add_inlet("in", pressure=P0)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=L_SIM, radius=R, compliance=A)
    return net, pn.simulate(net, 0.2, cells=cells, **kw)


def test_similarity_reference_is_self_consistent(similarity):
    """The shooting solution: p(0) = p0, p -> 0 at the front, front constant stable."""
    assert similarity.pressure(0.0, 1.0) == pytest.approx(P0, rel=1e-9)
    t = 0.1
    zf = similarity.front(t)
    assert similarity.pressure(zf * 1.0001, t) == 0.0
    # p^3 ~ distance to the front: p(0.999 z_f) ~ 0.1 p0 (cube root of 1e-3)
    assert 0.05 * P0 < similarity.pressure(zf * 0.999, t) < 0.2 * P0
    thin = Similarity(P0, R, A, MU, thin=True)
    assert thin.eta_f > similarity.eta_f            # the thin law over-predicts flow


def test_front_and_profile_converge_to_similarity(similarity):
    """Spatial convergence: mean L1 error over 41 times in [0.1, 0.2] s.

    Measured (rtol 1e-6): N=32 1.15e-3, 64 4.2e-4, 128 1.5e-4, 256 6.8e-5 -> order ~1.4,
    the R1-like order a uniform mesh allows at a degenerate front (DESIGN 1.7).
    Front (relative, the volume-consistent rule of stepper._front_of): 9.8e-4, 4.2e-4,
    1.7e-4, 9.5e-5, order 1.14 (extrapolating p^3 through the last two wet cells gave
    9e-3, 4e-3, 2.1e-3, 7.8e-4).
    """
    ts = np.linspace(0.1, 0.2, 41)
    ns = [32, 64, 128, 256]
    l1, fr = [], []
    for n in ns:
        _, res = filling(n, rtol=1e-6, save_at=ts)
        w = res.widths("c")
        edges = np.concatenate([[0.0], np.cumsum(w)])
        e, f = [], []
        for k, t in enumerate(res.t):
            if t < 0.1:
                continue
            exact = similarity.cell_average(edges, t, sub=32)
            e.append(np.sum(np.abs(res.pressure("c")[k] - exact) * w) / (P0 * similarity.front(t)))
            f.append(abs(res.front("c")[k] / similarity.front(t) - 1))
        l1.append(np.mean(e))
        fr.append(np.mean(f))
    q = order(ns, l1)
    assert 1.2 < q < 1.7, (q, l1)
    assert l1[-1] < 1.4e-4
    assert order(ns, fr) > 0.9
    assert fr[0] < 1.5e-3 and fr[-1] < 1.5e-4


@pytest.mark.parametrize("method, expected", [("euler", 1.0), ("bdf2", 2.0)])
def test_time_order(method, expected):
    """Fixed steps against a tight adaptive reference on the same mesh.

    Measured: Euler 0.96-1.00, BDF2 2.0-2.3 between h = 4 ms and 0.5 ms.
    """
    _, ref = filling(64, rtol=1e-10, save_at=[0.1])
    hs = [4e-3, 2e-3, 1e-3, 5e-4]
    errs = []
    for h in hs:
        _, res = filling(64, method=method, fixed_step=h, save_at=[0.1])
        errs.append(np.abs(res.pressure("c")[-1] - ref.pressure("c")[-1]).mean() / P0)
    q = order(1 / np.array(hs), errs)
    assert abs(q - expected) < 0.3, (q, errs)


@pytest.mark.parametrize("end, tol", [("sealed", 5e-4), ("outlet", 2.5e-3)])
def test_front_arrival_event_matches_similarity(similarity, end, tol):
    """The front reaches the channel end at t = (L/eta_f)^2 (self-similar until then);
    the event time is the root of ``front - L`` on the step's polynomial. Measured
    relative error (late; the same at rtol 1e-5 and 1e-7: it is the mesh's),
    first order in the cell size: sealed end 9.3e-4 / 4.4e-4 / 2.1e-4 / 9.0e-5 and
    outlet 6.2e-3 / 3.1e-3 / 1.6e-3 / 7.6e-4 for 32 / 64 / 128 / 256 cells (the outlet
    pulls the last cells' profile off ``p ~ d^(1/3)``); extrapolating p^3 through the
    last two wet cells gave 3.9e-3 / 1.9e-3 / 8.9e-4 / 4.0e-4 and 7.8e-3 / 3.9e-3 /
    2.0e-3 / 9.6e-4."""
    L = 20e-3
    net = pn.Network(viscosity=MU, contact_gap=1e-13)
    net.add_inlet("in", pressure=P0)
    if end == "sealed":
        net.add_junction("end")
    else:
        net.add_outlet("end")
    net.add_channel("c", "in", "end", length=L, radius=R, compliance=A)
    t_arr = (L / similarity.eta_f) ** 2
    res = pn.simulate(net, 1.5 * t_arr, cells=128, rtol=1e-5)
    ev = res.events.where("front_reached", "end")
    assert len(ev) == 1 and ev[0].via == "c"
    assert ev[0].time == pytest.approx(t_arr, rel=tol)
    # and no spurious arrival reported at the inlet
    assert len(res.events.where("front_reached", "in")) == 0


@pytest.mark.parametrize("reversed_", [False, True])
@pytest.mark.parametrize("cells", [1, 2])
def test_front_arrival_of_a_one_or_two_cell_channel_is_at_the_far_node(cells, reversed_):
    """Whichever way the channel is oriented, the front reaches the node away from the
    inlet. With one cell the cells cannot say which end fills (the first and last cell
    are one): the end nodes do (a 1-cell channel drawn outlet -> inlet reported its
    arrival at the inlet)."""
    net = pn.Network(viscosity=MU, contact_gap=1e-13)
    net.add_inlet("in", pressure=P0)
    net.add_outlet("end")
    ends = ("end", "in") if reversed_ else ("in", "end")
    net.add_channel("c", *ends, length=20e-3, radius=R, compliance=A)
    res = pn.simulate(net, 0.2, cells=cells, save_at=[])
    assert [e.element for e in res.events.where("front_reached")] == ["end"]


@pytest.mark.parametrize("cells", [16, 32])
def test_front_arrival_time_converges_with_the_tolerance(cells):
    """On one mesh the arrival time converges to its tight-tolerance value as the
    state does: the root of ``front - L`` on the step's BDF polynomial. Measured against
    rtol 1e-11, outlet end, relative, at rtol 1e-6 / 1e-7 / 1e-8: 1.1e-5 / 4.8e-7 /
    2.7e-8 (16 cells), 6.7e-7 / 5.0e-7 / 8.4e-9 (32). Interpolating ``front^2``
    linearly in time within the step stalled at the step's size: 2.8e-6 / 7.4e-6 /
    8.8e-6 and 1.9e-5 / 5.8e-6 / 3.3e-6 (on the 120-array: 6.3e-5 at rtol 1e-6, now
    8.0e-6). The bound at 1e-8 is 100x the tolerance."""
    L = 20e-3
    net = pn.Network(viscosity=MU, contact_gap=1e-13)
    net.add_inlet("in", pressure=P0)
    net.add_outlet("end")
    net.add_channel("c", "in", "end", length=L, radius=R, compliance=A)
    t_arr = (L / Similarity(P0, R, A, MU).eta_f) ** 2

    def arrival(rtol):
        res = pn.simulate(net, 1.2 * t_arr, cells=cells, rtol=rtol, save_at=[])
        (ev,) = res.events.where("front_reached", "end")
        return ev.time

    ref = arrival(1e-11)
    assert abs(arrival(1e-8) / ref - 1) < 1e-6


def _barenblatt_run(n, t0=0.05, t1=0.5, mass=9e1):
    L = 30e-3
    net = pn.Network(viscosity=MU, contact_gap=1e-13)
    net.add_junction("sealed")
    net.add_outlet("far")
    net.add_channel("c", "sealed", "far", length=L, radius=R, compliance=A, law="thin")
    edges = np.linspace(0, L, n + 1)
    x, wq = np.polynomial.legendre.leggauss(16)
    mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * (edges[1:] - edges[:-1])
    pts = mid[:, None] + half[:, None] * x[None, :]
    avg = lambda t, m: (barenblatt(pts, t, m, A, R, MU) * wq).sum(1) / 2  # noqa: E731
    y0 = avg(t0, mass)
    res = pn.simulate(net, t1 - t0, cells=n, initial=y0, rtol=1e-7, save_at=[])
    m_disc = y0.sum() * L / n            # the discrete mass defines the reference
    exact = avg(t1, m_disc)
    err = np.sum(np.abs(res.pressure("c")[-1] - exact)) * (L / n) / m_disc
    front = res.front("c")[-1] / barenblatt_front(t1, m_disc, A, R, MU) - 1
    return err, front, res


def test_barenblatt_release():
    """Thin-gap law, mass released at a sealed end. Measured L1: N=50 1.3e-3,
    100 4.5e-4, 200 1.8e-4 (order ~1.4); front within 3e-3 at N=200."""
    ns = [50, 100, 200]
    out = [_barenblatt_run(n) for n in ns]
    errs = [o[0] for o in out]
    assert order(ns, errs) > 1.1, errs
    assert errs[-1] < 4e-4
    assert abs(out[-1][1]) < 5e-3
    # volume released stays in the channel (sealed end, front far from the outlet)
    res = out[-1][2]
    assert np.max(np.abs(res.volume() / res.volume()[0] - 1)) < 1e-12


def test_variable_order_bdf_converges_with_tolerance():
    """Variable-order BDF (the default) against a tight BDF2 reference on the same mesh:
    the error falls with rtol, orders above 2 are used, and at equal rtol it beats BDF2.

    Measured (64 cells, t = 0.1 s, mean |dp|/p0): rtol 1e-4 8.0e-6, 1e-5 2.6e-6,
    1e-6 3.0e-7 (223, 360, 530 steps, ~90% at order 4-5); BDF2 at 1e-5: 4.9e-6 in
    673 steps.
    """
    _, ref = filling(64, method="bdf2", rtol=1e-10, save_at=[0.1])
    pr = ref.pressure("c")[-1]
    errs = []
    for rtol in (1e-4, 1e-5, 1e-6):
        _, res = filling(64, rtol=rtol, save_at=[0.1])
        errs.append(np.abs(res.pressure("c")[-1] - pr).mean() / P0)
        assert res.stats["method"] == "bdf"
        assert sum(res.stats["steps_by_order"][2:]) > 0.2 * res.stats["steps"]
        assert res.mass_balance_error() < 1e-9
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-6
    _, b2 = filling(64, method="bdf2", rtol=1e-5, save_at=[0.1])
    assert errs[1] < np.abs(b2.pressure("c")[-1] - pr).mean() / P0


def test_front_rule_is_exact_on_the_front_profile():
    """stepper._front_of places the front exactly (1e-12) on cell averages of the
    porous-medium front profile p = c d^(1/3), from either end and on uneven cells; its
    root h^-1 inverts h to 1e-13 over twelve decades."""
    from peelnet.results import front_positions
    from peelnet.stepper import _front_h_inverse

    for x in np.geomspace(1e-4, 1e8, 37):
        # (x + 1)^(4/3) - x^(4/3) without cancellation, as the kernel takes it
        ca, cb = np.cbrt(x), np.cbrt(x + 1)
        r = x * ca / (cb + x / (ca * ca + ca * cb + cb * cb))
        assert _front_h_inverse(r) == pytest.approx(x, rel=1e-13)
    assert _front_h_inverse(0.0) == 0.0
    rng = np.random.default_rng(4)
    L, c = 20e-3, 3e4 / (20e-3) ** (1 / 3)
    for widths in (np.full(40, 1.0), rng.uniform(0.5, 2.0, 40)):
        w = widths * L / widths.sum()
        edges = np.concatenate([[0.0], np.cumsum(w)])
        z = 0.5 * (edges[1:] + edges[:-1])
        for s in (0.31 * L, 0.5 * L, 0.77 * L):
            d0, d1 = np.maximum(s - edges[:-1], 0), np.maximum(s - edges[1:], 0)
            p = c * 0.75 * (d0 ** (4 / 3) - d1 ** (4 / 3)) / w       # exact cell averages
            got = front_positions(p, z, w, L, 1.0)[0]
            assert got == pytest.approx(s, rel=1e-12)
            # the same channel filled from its end
            got = front_positions(p[::-1].copy(), L - z[::-1], w[::-1].copy(), L, 1.0)[0]
            assert got == pytest.approx(L - s, rel=1e-12)


def test_an_inflated_valve_span_is_no_arrival():
    """A dry channel with a valve half way: while the front crosses the squeezed span two
    wet cells have nearly equal pressure, and extrapolating p^3 through them put the
    front at 1.18 L -- a false arrival at 0.043 s, the real one (at ~0.21 s) then lost.
    One arrival, when the front (res.front) has reached the end."""
    from peelnet.results import front_positions

    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_inlet("ctl", pressure=15e3)
    net.add_channel("c", "in", "end", length=20e-3, radius=0.25e-3, compliance=2.11e-12)
    net.add_valve("v", "c", (0.5, 0.7), "ctl", 1.0)
    ts = np.linspace(0.0, 0.3, 61)
    res = pn.simulate(net, 0.3, cells=40, save_at=ts)
    ev = res.events.where("front_reached", "end")
    assert len(ev) == 1
    front = res.front("c")
    before = res.t < ev[0].time
    assert np.nanmax(front[before]) < 20e-3 and np.nanmax(front[before]) > 0.9 * 20e-3
    assert ev[0].time > 0.15
    with pytest.raises(ValueError, match="one value per cell"):
        front_positions(res.pressure("c"), res.z("c")[:6], res.widths("c")[:6], 20e-3, 1.0)
