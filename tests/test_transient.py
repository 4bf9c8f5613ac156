"""Transient runs: mass balance, approach to steady state, bounds, schedules, results."""

import math
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn

NETWORKS = Path(__file__).resolve().parent.parent / "networks"
from peelnet import stepper as S
from peelnet.discretise import discretise
from peelnet.errors import NetworkError, PeelnetError, SolverError
from peelnet.transient import Options, Stepper

from netgen import random_network

CH = dict(radius=0.25e-3, compliance=2.11e-12)


def manifold_network():
    """Manifolds, a pressure inlet, a flow-controlled inlet, two outlets, dry channels."""
    net = pn.Network()
    net.add_inlet("in", pressure=pn.Step(0.02, 30e3, initial=10e3))
    net.add_inlet("pump", flow=pn.Ramp(0.0, 0.05, 5e-10))
    net.add_outlet("out")
    net.add_outlet("out2", pressure=1e3)
    for j in ("a", "b", "c", "d"):
        net.add_junction(j)
    net.add_manifold("m1", "in", "a", length=10e-3, radius=1e-3)
    net.add_channel("c1", "a", "b", length=15e-3, **CH)
    net.add_channel("c2", "a", "c", length=10e-3, **CH)
    net.add_channel("c3", "pump", "c", length=12e-3, **CH)
    net.add_manifold("m2", "b", "d", length=5e-3, radius=1e-3)
    net.add_channel("c4", "c", "d", length=8e-3, **CH)
    net.add_channel("c5", "d", "out", length=20e-3, **CH)
    net.add_channel("c6", "b", "out2", length=10e-3, prewet=2e-6, **CH)
    return net


@pytest.mark.parametrize("method", ["bdf", "bdf2", "euler"])
def test_mass_balance_exact(method):
    """V(t) - V(0) = sum of boundary volumes, to 1e-9 (measured ~1e-12): boundary
    volumes are integrated with the stepper's own formula."""
    net = manifold_network()
    res = pn.simulate(net, 0.1, cells=16, method=method)
    assert res.mass_balance_error() < 1e-9
    net_in = sum(res.boundary_volume(b) for b in ("in", "pump", "out", "out2"))
    np.testing.assert_allclose(res.volume() - res.volume()[0], net_in,
                               atol=1e-9 * res.volume().max())
    # the pump delivered its ramp: int_0^0.1 Q = 5e-10 * (0.025 + 0.05)
    assert res.boundary_volume("pump")[-1] == pytest.approx(5e-10 * 0.075, rel=1e-3)
    # the reported statistic is that defect, computed here from the saved arrays alone
    defect = np.abs(res.vol - res.vol[0] - res.bvol.sum(axis=1)).max()
    scale = max(res.vol.max(), np.abs(res.bvol).max())
    assert res.stats["mass_balance_error"] == pytest.approx(defect / scale, rel=1e-12,
                                                            abs=1e-300)


@pytest.mark.parametrize("seed", [0, 1])
def test_long_run_converges_to_steady(seed):
    net = random_network(seed)
    sol = pn.steady(net)
    res = pn.simulate(net, 30.0, cells=12, rtol=1e-6, save_at=[])
    for n in net.nodes:
        assert res.node_pressure(n)[-1] == pytest.approx(sol.pressure(n), rel=1e-4, abs=1e-3)
    qs = max(abs(q) for q in sol.flows.values())
    for e in net.edges:
        for where in ("start", "end"):
            assert res.flow(e, where)[-1] == pytest.approx(sol.flow(e), abs=1e-3 * qs)


def test_long_run_with_two_floating_clusters_reaches_steady():
    """Two floating manifold clusters, no pump. One channel (c21, into the 0 Pa outlet)
    fills slowly: at 30 s its front has not reached the outlet, and the flows are 3e-3
    of the largest off the steady ones -- the same at rtol 1e-8 (to 2e-7: physics, not
    drift; this test once asserted steady at 30 s and was marked as a bug). Then it
    settles and stays: 3e-9 at 200 s, 7e-10 at 300 s in ~1600 steps (measured). It
    drifted off by 3e-3 in ~2e5 steps, half of them rejected, while the steps were
    booked from the iterate before the last update where a network had floating
    clusters (the node imbalances then carried h_b dF/dp times the last correction)."""
    net = random_network(0, flow_inlet=False)
    sol = pn.steady(net)
    qs = max(abs(q) for q in sol.flows.values())
    res = pn.simulate(net, 300.0, cells=12, rtol=1e-6, save_at=[30.0, 200.0, 300.0])
    ref = pn.simulate(net, 30.0, cells=12, rtol=1e-8, save_at=[30.0])

    def off(r, k, other=None):
        return max(abs(r.flow(e, w)[k] - (sol.flow(e) if other is None else
                                          other.flow(e, w)[k])) / qs
                   for e in net.edges for w in ("start", "end"))

    assert off(res, 1) > 1e-3                      # still filling at 30 s ...
    assert off(res, 1, ref) < 1e-5                 # ... as the tighter run says
    assert off(res, 2) < 1e-6 and off(res, 3) < 1e-6
    assert res.stats["steps"] < 5000               # (measured 1598; ~2e5 drifting)
    assert res.mass_balance_error() < 1e-9


def test_initial_steady_stays_steady():
    net = random_network(2, flow_inlet=False)
    sol = pn.steady(net)
    res = pn.simulate(net, 1.0, cells=10, initial="steady", save_at=[0.5])
    for e in net.edges:
        np.testing.assert_allclose(res.flow(e), sol.flow(e), rtol=1e-6,
                                   atol=1e-9 * max(abs(q) for q in sol.flows.values()))
    assert res.stats["steps"] < 60   # nothing happens, steps grow fast


def test_discrete_maximum_principle():
    """Dry start, non-negative boundary pressures: Euler keeps 0 <= p <= max BC (up to
    round-off); BDF2 and higher are not guaranteed to (their negative history weights)
    and are measured."""
    net = random_network(4, flow_inlet=False)
    pmax = net.pressure_scale()
    res = pn.simulate(net, 0.5, cells=12, method="euler", save_at=np.linspace(0, 0.5, 51))
    p = res.p_cells
    assert p.min() >= -1e-9 * pmax
    assert p.max() <= pmax * (1 + 1e-9)
    for method in ("bdf2", "bdf"):
        res2 = pn.simulate(net, 0.5, cells=12, method=method, save_at=np.linspace(0, 0.5, 51))
        over = max(-res2.p_cells.min(), res2.p_cells.max() - pmax) / pmax
        # measured: 1.8e-20 (BDF2), 1.0e-14 (BDF) of the scale here; the stress scenes'
        # bound for BDF is 1e-2 rtol (their worst, a ramp's kink, is 2.5e-3 rtol)
        assert over < 1e-2 * 1e-4


def test_area_never_negative_under_suction():
    net = pn.Network()
    net.add_inlet("in", pressure=pn.Piecewise([0.0, 0.05, 0.06], [30e3, 30e3, -20e3]))
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=10e-3, **CH)
    res = pn.simulate(net, 0.2, cells=20)
    assert np.all(res.area("c") > 0)
    assert np.all(np.isfinite(res.pressure("c")))
    assert res.mass_balance_error() < 1e-9


def test_breakpoints_are_landed_on():
    net = pn.Network()
    tb = 0.0123456
    net.add_inlet("in", pressure=pn.Step(tb, 30e3))
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=10e-3, **CH)
    system = discretise(net, 16)
    st = Stepper(system, Options(), 3e4, 0.1)
    st.init(np.zeros(system.n_p))
    st.advance_to(tb + 1e-7)
    k = list(st.hist.Tn).index(tb)           # a step ended exactly at the breakpoint...
    assert np.all(st.hist.Y[k] == 0.0)       # ...using the value before the jump
    # nothing entered before the step
    res = pn.simulate(net, 0.05, cells=16, save_at=[tb - 1e-6, tb])
    assert res.boundary_volume("in")[1] == 0.0 and res.boundary_volume("in")[2] == 0.0
    assert res.boundary_volume("in")[-1] > 0


def test_callable_schedule_matches_table():
    def ramp(t):
        return 30e3 * min(t / 0.02, 1.0)

    out = []
    for sched in (pn.Ramp(0.0, 0.02, 30e3), pn.Function(ramp, breakpoints=[0.02]),
                  pn.Ramp(0.0, 0.02, 30e3)):
        net = pn.Network()
        net.add_inlet("in", pressure=sched)
        net.add_junction("end")
        net.add_channel("c", "in", "end", length=10e-3, **CH)
        out.append(pn.simulate(net, 0.05, cells=16, rtol=1e-6 if len(out) < 2 else 1e-9))
    # the callable restarts at its declared breakpoint (it cannot know the kink is
    # continuous), so its steps differ from the table's; both must be as accurate
    # against the rtol 1e-9 run (measured 1.0458 Pa for both, 0.55 Pa apart)
    err = [np.abs(r.pressure("c") - out[2].pressure("c")).max() for r in out[:2]]
    assert err[1] <= 1.05 * err[0]
    assert np.abs(out[1].pressure("c") - out[0].pressure("c")).max() <= err[0]


def test_callable_that_fails_mid_run_names_the_node():
    def bad(t):
        if t > 0.01:
            return float("nan")
        return 1e4

    net = pn.Network()
    net.add_inlet("in", pressure=bad)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=10e-3, **CH)
    with pytest.raises(ValueError, match="inlet 'in'.pressure.*returned nan"):
        pn.simulate(net, 0.05, cells=8)


def test_jacobian_reuse_same_answer_fewer_jacobians():
    net = manifold_network()
    a = pn.simulate(net, 0.1, cells=16, jacobian="fresh", rtol=1e-5)
    b = pn.simulate(net, 0.1, cells=16, jacobian="reuse", rtol=1e-5)
    scale = np.abs(a.p_cells).max()
    assert np.abs(a.p_cells - b.p_cells).max() < 2e-3 * scale
    assert b.stats["jacobians"] < a.stats["jacobians"]
    assert b.mass_balance_error() < 1e-9


def test_results_accessors_and_hdf5_round_trip(tmp_path):
    net = manifold_network()
    path = tmp_path / "run.h5"
    res = pn.simulate(net, 0.05, cells=8, out=path)
    back = pn.load(path)
    assert back.status == "complete"
    np.testing.assert_array_equal(back.t, res.t)
    for ch in net.channels:
        np.testing.assert_array_equal(back.pressure(ch), res.pressure(ch))
        np.testing.assert_array_equal(back.gap(ch), res.gap(ch))
        np.testing.assert_array_equal(back.z(ch), res.z(ch))
        np.testing.assert_array_equal(back.front(ch), res.front(ch))
    for n in net.nodes:
        np.testing.assert_array_equal(back.node_pressure(n), res.node_pressure(n))
    for e in net.edges:
        np.testing.assert_array_equal(back.flow(e), res.flow(e))
    assert back.stats == res.stats
    assert len(back.events) == len(res.events)
    res.save(tmp_path / "copy.h5")
    again = pn.load(tmp_path / "copy.h5")
    np.testing.assert_array_equal(again.volume(), res.volume())
    # shapes and bad lookups
    assert res.pressure("c1").shape == (res.t.size, 8)
    assert res.node_pressure("in")[-1] == pytest.approx(30e3)
    with pytest.raises(NetworkError, match="manifold, not a peeling channel"):
        res.pressure("m1")
    with pytest.raises(NetworkError, match="not a boundary"):
        res.boundary_volume("a")
    with pytest.raises(ValueError, match="where must be"):
        res.flow("c1", where="middle")


def test_save_times_and_selected_fields():
    net = manifold_network()
    res = pn.simulate(net, 0.05, cells=8, save_at=[0.01, 0.02], fields=["c1"])
    np.testing.assert_array_equal(res.t, [0.0, 0.01, 0.02, 0.05])
    assert res.pressure("c1").shape == (4, 8)
    with pytest.raises(PeelnetError, match="not stored"):
        res.pressure("c2")
    assert res.volume().shape == (4,)       # volume and series are always kept


def test_failure_raises_with_partial_result():
    net = manifold_network()
    with pytest.raises(SolverError) as err:
        pn.simulate(net, 0.1, cells=8, first_step=1e-6, dt_min=1e-3)
    e = err.value
    assert e.result is not None and e.result.status == "failed"
    assert e.result.t[0] == 0.0
    assert "t = " in str(e) and "worst unknown" in str(e)


def test_failure_report_with_a_floating_cluster():
    """The report's worst unknown and largest residual are taken over the unknowns (the
    work array of residuals also holds the floating clusters' net residuals), and the
    consistent start is mentioned only when it failed."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_junction("j1")
    net.add_junction("j2")
    net.add_channel("c1", "in", "j1", length=10e-3, **CH)
    net.add_manifold("m", "j1", "j2", length=5e-3, radius=0.5e-3)
    net.add_channel("c2", "j2", "out", length=10e-3, **CH)
    with pytest.raises(SolverError) as err:
        pn.simulate(net, 0.1, cells=8, first_step=1e-6, dt_min=1e-3)
    msg = str(err.value)
    assert "worst unknown" in msg and "consistent start" not in msg
    assert err.value.worst.startswith(("channel", "node"))


def test_step_budget_stops_cleanly():
    net = manifold_network()
    res = pn.simulate(net, 10.0, cells=8, max_steps=20)
    assert res.status == "stopped"
    assert res.stats["steps"] <= 40 and res.t[-1] < 10.0


def test_bad_arguments():
    net = manifold_network()
    with pytest.raises(ValueError, match="t_end"):
        pn.simulate(net, -1.0)
    with pytest.raises(ValueError, match="method"):
        pn.simulate(net, 1.0, method="rk4")
    with pytest.raises(ValueError, match="rtol"):
        pn.simulate(net, 1.0, rtol=0.0)
    with pytest.raises(ValueError, match="initial"):
        pn.simulate(net, 1.0, initial="wet")
    with pytest.raises(ValueError, match="initial array must have"):
        pn.simulate(net, 1.0, initial=np.zeros(3))
    with pytest.raises(NetworkError, match="cells must be >= 1"):
        pn.simulate(net, 1.0, cells=0)
    res = pn.simulate(net, "20 ms", cells=4)
    assert res.t[-1] == pytest.approx(0.02)


def test_non_uniform_cells():
    net = pn.Network(contact_gap=1e-13)
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, **CH)
    widths = np.geomspace(1, 20, 40)           # fine at the inlet, coarse downstream
    res = pn.simulate(net, 0.05, cells={"c": widths})
    w = res.widths("c")
    assert w.sum() == pytest.approx(20e-3) and w[-1] / w[0] == pytest.approx(20)
    assert res.mass_balance_error() < 1e-9
    uni = pn.simulate(net, 0.05, cells=160)
    assert res.front("c")[-1] == pytest.approx(uni.front("c")[-1], rel=3e-2)


@pytest.mark.parametrize("method", ["bdf", "bdf2"])
def test_nearly_equal_save_times_keep_mass_exact(method):
    """Two requested times a few ulps apart used to force a ~1e-18 s step whose history
    node made the next BDF coefficients ~1e14 (mass error 1e-3); the stepper now moves the
    clock instead of taking such a step."""
    net = pn.Network()
    net.add_inlet("in", pressure=3e4)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=0.02, radius=2.5e-4, compliance=2.11e-12)
    t = np.linspace(0, 0.02, 41)[1:-1]
    save = np.sort(np.r_[t, np.nextafter(t, 1.0), t * (1 + 1e-12)])
    res = pn.simulate(net, 0.02, cells=32, method=method, save_at=save)
    assert res.mass_balance_error() < 1e-10
    ref = pn.simulate(net, 0.02, cells=32, method=method, save_at=t)
    k = np.searchsorted(res.t, t)
    np.testing.assert_allclose(res.pressure("c")[k], ref.pressure("c")[1:-1],
                               atol=1e-6 * 3e4)


# ------------------------------------------------------------------------ bookings
def _dry_channel():
    net = pn.Network(viscosity=1e-3, contact_gap=1e-13)
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=50e-3, **CH)
    return net


@pytest.mark.parametrize("rtol", [1e-3, 1e-5])
def test_storage_and_flux_booking_agree(rtol):
    """The two ways of keeping the books exact under inexact Newton give the same run to
    its tolerance. Their inflow volumes differ by the Newton defects they book (of order
    rtol): measured 3.8e-5, 2.1e-6, 6.1e-7, 9.5e-8 of the final inflow at rtol 1e-3 ..
    1e-6 (64 cells, 30 kPa into the dry 50 mm channel), so 0.1 rtol bounds it with room.
    Storage booking needs no residual beyond Newton's (measured 1.3-2.7 residuals per
    step against 3.0-4.3)."""
    net = _dry_channel()
    st = pn.simulate(net, 0.3, cells=64, rtol=rtol, booking="storage")
    fx = pn.simulate(net, 0.3, cells=64, rtol=rtol, booking="flux")
    assert st.stats["booking"] == "storage" and fx.stats["booking"] == "flux"
    assert st.stats["storage_booked_steps"] > 0.9 * st.stats["steps"]
    assert fx.stats["storage_booked_steps"] == 0
    for r in (st, fx):
        assert r.mass_balance_error() < 1e-12
    a, b = st.boundary_volume("in"), fx.boundary_volume("in")
    assert np.max(np.abs(a - b)) < 0.1 * rtol * b[-1]
    # the cells sit on the volumes of their own pressures
    assert st.stats["volume_defect"] < 1e-14
    per_step = {k: r.stats["residuals"] / r.stats["steps"] for k, r in (("s", st), ("f", fx))}
    assert per_step["s"] < per_step["f"] - 1.0


def test_storage_booking_only_where_a_pressure_boundary_takes_the_defect():
    """A pump into a sealed channel has no prescribed pressure to take a step's defect,
    a floating manifold cluster none it reaches from every part: both flux-book."""
    net = pn.Network()
    net.add_inlet("pump", flow="0.5 uL/s")
    net.add_junction("end")
    net.add_channel("c", "pump", "end", length=50e-3, **CH)
    res = pn.simulate(net, 0.2, cells=16, booking="storage")
    assert res.stats["booking"] == "flux" and res.stats["storage_booked_steps"] == 0
    np.testing.assert_allclose(res.boundary_volume("pump"), 5e-10 * res.t, rtol=1e-12)
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    for j in ("a0", "a1"):
        net.add_junction(j)
    net.add_channel("c0", "in", "a0", length=10e-3, **CH)
    net.add_channel("c1", "in", "a1", length=10e-3, **CH)
    net.add_manifold("m", "a0", "a1", length=1e-3, radius=1e-3)
    net.add_channel("d0", "a0", "out", length=10e-3, **CH)
    net.add_channel("d1", "a1", "out", length=10e-3, **CH)
    res = pn.simulate(net, 0.05, cells=8)
    assert res.stats["booking"] == "flux"
    assert res.mass_balance_error() < 1e-9


def test_booking_option_is_checked():
    with pytest.raises(ValueError, match="booking must be 'storage' or 'flux', got 'volume'"):
        pn.simulate(_dry_channel(), 0.01, booking="volume")


def test_repeated_runs_call_the_compiled_overload_directly():
    """After the first run of a system, its stepper calls the compiled overload of
    ``advance`` without numba's per-call type dispatch: same numbers either way, and an
    argument of another type falls back to the dispatcher instead of misreading it."""
    import peelnet.stepper as S
    from peelnet.discretise import discretise

    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, radius=0.25e-3, compliance=2.11e-12)
    first = pn.simulate(net, 0.05, cells=16)
    kept = discretise(net, 16).memo[("advance", False)]
    ep = kept[S.advance]
    assert ep is not S.advance
    again = pn.simulate(net, 0.05, cells=16)
    kept[S.advance] = S.advance                 # the dispatcher itself
    ref = pn.simulate(net, 0.05, cells=16)
    for r in (first, again):
        np.testing.assert_array_equal(r.pressure("c"), ref.pressure("c"))
        assert r.stats["steps"] == ref.stats["steps"]
    kept[S.advance] = lambda *a: (_ for _ in ()).throw(TypeError("other types"))
    fallback = pn.simulate(net, 0.05, cells=16)
    np.testing.assert_array_equal(fallback.pressure("c"), ref.pressure("c"))
    assert kept[S.advance] is not S.advance


def test_large_work_tables_are_not_kept(monkeypatch):
    """Only small systems keep a finished run's tables (there they are a large part of a
    short run's cost); a large set is freed with its run."""
    from peelnet.discretise import discretise
    from peelnet.transient import _StepperTemplate

    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, radius=0.25e-3, compliance=2.11e-12)
    pn.simulate(net, 0.01, cells=16)
    tpl = discretise(net, 16).memo["stepper"]
    assert sum(len(v) for v in tpl._pool.values()) == 1
    tpl._pool.clear()
    monkeypatch.setattr(_StepperTemplate, "_KEEP_BYTES", 1000)
    pn.simulate(net, 0.01, cells=16)
    assert not any(tpl._pool.values())


def test_kept_work_tables_start_every_run_afresh():
    """A run's work tables are kept for the next run of the same system and reset:
    after a run stopped half way, a run on the full active set and a run with
    threads, a run gives the very numbers of the first (valves, fronts and events
    included: the monitor's state is reset too), and two live steppers of one system
    never share tables."""
    from peelnet.discretise import discretise
    from peelnet.transient import Stepper, _DEFAULT_OPTIONS

    sc = pn.load_scene(NETWORKS / "valve_cascade.toml")
    kw = dict(cells=16, t_end=sc.simulate_kwargs()["t_end"])
    first = pn.simulate(sc.network, **kw)
    assert len(first.events.where("valve_closed"))    # (the case exercises the valves)
    pn.simulate(sc.network, **dict(kw, max_steps=7))  # left half way
    pn.simulate(sc.network, **kw, active_set=False)
    pn.simulate(sc.network, **kw, threads=True)
    for _ in range(2):
        again = pn.simulate(sc.network, **kw)
        assert again.stats["steps"] == first.stats["steps"]
        np.testing.assert_array_equal(again.node_p, first.node_p)
        np.testing.assert_array_equal(again.p_cells, first.p_cells)
        assert list(again.events) == list(first.events)
    sysm = discretise(sc.network, 16)
    a = Stepper(sysm, _DEFAULT_OPTIONS, 30e3, 1.0)
    b = Stepper(sysm, _DEFAULT_OPTIONS, 30e3, 1.0)
    assert all(x is not y for x, y in zip((a.work, a.hist, a.mon, a.act, a.lin),
                                          (b.work, b.hist, b.mon, b.act, b.lin)))


def _sealed_channel():
    net = pn.Network(viscosity=1e-3, contact_gap=1e-13)
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=0.05, **CH)
    return net


def _same_rows(a, b):
    for name in ("t", "p_cells", "a_cells", "node_p", "edge_q", "bvol", "vol"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_start_row_held_for_the_first_batch_gives_the_rows_of_a_file_run(tmp_path):
    """Without a file, the start's row waits to go in with the first batch of outputs
    (one snapshot for both); the rows are those of a run writing an HDF5 file, where it
    goes in at once. A run stopped before its first save still has it."""
    net = _sealed_channel()
    t_end = 0.2
    kw = dict(cells=16, rtol=1e-3, save_at=[0.05, t_end])
    held = pn.simulate(net, t_end, **kw)
    written = pn.simulate(net, t_end, out=tmp_path / "run.h5", **kw)
    _same_rows(held, written)
    assert held.t.tolist() == [0.0, 0.05, t_end]
    assert held.stats["mass_balance_error"] == written.stats["mass_balance_error"]
    stopped = pn.simulate(net, t_end, **kw, max_steps=3)
    assert stopped.status == "stopped" and stopped.t[0] == 0.0 and stopped.t.size == 2
    np.testing.assert_array_equal(stopped.p_cells[0], held.p_cells[0])
    np.testing.assert_array_equal(stopped.node_p[0], held.node_p[0])


def test_repeated_runs_with_other_saves_and_options_match_fresh_runs():
    """Kept per system between runs: the output table (when the output times repeat),
    the step options (per options and t_end), the result meta. Runs alternating save
    grids and tolerances give the rows of the same runs on a network built afresh."""
    net = _sealed_channel()
    t_end = 0.2
    plans = [dict(save_at=[t_end]), dict(save_at=[0.1, t_end]), dict(save_at=[t_end]),
             dict(save_at=[t_end], rtol=1e-5), dict(save_at=[0.1, t_end], dgmax=0.1),
             dict(save_at=[t_end])]
    for kw in plans:
        again = pn.simulate(net, t_end, cells=16, **kw)
        fresh = pn.simulate(_sealed_channel(), t_end, cells=16, **kw)
        _same_rows(again, fresh)
        assert again.stats["steps"] == fresh.stats["steps"]
        assert again.stats["jacobians"] == fresh.stats["jacobians"]
        assert again.stats["rtol"] == kw.get("rtol", 1e-4)
        assert again.meta["channels"] == fresh.meta["channels"]
        assert again.meta["nodes"] == fresh.meta["nodes"]
    a, b = (pn.simulate(net, t_end, cells=16, save_at=[t_end]) for _ in range(2))
    assert a.meta is not b.meta           # (a new dict each run)


def test_plain_python_paths_for_a_few_rows_equal_the_array_paths():
    """The short-cuts taken for a few saved times (mass balance, save-time membership,
    boundary pressures, the save grid) give the values of the general paths."""
    from peelnet.results import mass_balance_error
    from peelnet.saving import is_member
    from peelnet.transient import _save_grid
    from peelnet.units import to_si

    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 8):
        vol = rng.random(n)
        bvol = rng.standard_normal((n, 3))
        short = mass_balance_error(vol, bvol)
        ref = np.max(np.abs(vol - vol[0] - bvol.sum(axis=1))) / max(
            np.max(np.abs(vol)), np.max(np.abs(bvol)))
        assert short == pytest.approx(ref, rel=1e-15)
        assert mass_balance_error(vol, bvol[:, :0]) == pytest.approx(
            np.max(np.abs(vol - vol[0])) / np.max(np.abs(vol)), rel=1e-15)
    saves = np.array([0.0, 0.1, 0.25, 1.0])
    for T in ([1.0], [0.1, 0.2], [0.3, 0.25, 1.0, 2.0]):
        np.testing.assert_array_equal(is_member(saves, np.array(T)), np.isin(T, saves))
    net = pn.Network(viscosity=1e-3)
    net.add_inlet("a", pressure=pn.Step(0.5, 2e3, initial=1e3))
    net.add_inlet("b", pressure=pn.Ramp(0.0, 1.0, 4e3))
    net.add_outlet("o")
    net.add_manifold("m1", "a", "o", length=0.01, radius=1e-3)
    net.add_manifold("m2", "b", "o", length=0.01, radius=1e-3)
    sysm = discretise(net, 4)
    for side in (False, True):
        for ts in ([0.5], [0.0, 0.5, 0.7], [0.5] * 5):
            got = sysm.bc_pressures_at(ts, side)
            assert got.shape == (len(ts), len(sysm.dirichlet))
            np.testing.assert_array_equal(got, np.array([sysm.bc_pressures(t, side)
                                                         for t in ts]))
    for save_at in ([0.5], [0.7, 0.2, 0.2, 3.0, -1.0, 1.0], np.array([0.3, 0.1])):
        grid = _save_grid(save_at, 1.0, to_si)
        ref = np.unique(np.concatenate([[0.0, 1.0], [x for x in save_at if 0 < x < 1.0]]))
        np.testing.assert_array_equal(grid, ref)
    with pytest.raises(ValueError, match="finite"):
        _save_grid([0.5, math.nan], 1.0, to_si)
