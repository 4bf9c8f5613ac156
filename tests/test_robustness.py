"""Day-one inputs that used to break the solver (issue 12): valve slams, jumps in
callables, internal manifolds from dry, pumps into sealed networks, huge meshes, scenes
straight into ``simulate``, and the paths that used to accept a failure silently."""

import math
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn

ROOT = Path(__file__).resolve().parent.parent
CH = dict(radius=0.25e-3, compliance=2.11e-12)


# ---------------------------------------------------------------------- valve slams
def valve_line(control):
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("ctl", pressure=control)
    net.add_channel("c1", "in", "out", length=20e-3, **CH)
    net.add_valve("v1", channel="c1", span=(0.45, 0.55), control="ctl", coupling=0.3)
    return net


def test_readme_valve_step_to_200_kPa_runs():
    """The README's valve part: the control stepped 0 -> 200 kPa at 0.05 s (2x the
    closing pressure p/coupling), with every method."""
    for method in ("bdf", "bdf2", "euler"):
        res = pn.simulate(valve_line(pn.Step(0.05, "200 kPa")), 0.2, cells=32,
                          method=method)
        assert res.status == "complete"
        assert res.closure("v1")[-1] > 0.99
        assert res.mass_balance_error() < 1e-9
        assert res.stats["reinitialisations"] >= 2       # the start and the slam


def test_valve_slammed_to_ten_times_closing_and_released():
    """Open steady flow, then the control jumps to 10x the closing pressure (1 MPa) and
    back to 0: the flow through the valve falls below 5% of the open flow while shut,
    and after the release the outlet flow recovers the open steady flow to 1e-3; mass
    balance stays exact."""
    ctl = pn.Piecewise([0.0, 0.5, 1.0], [0.0, 1e6, 0.0], interpolation="previous")
    net = valve_line(ctl)
    res = pn.simulate(net, 2.0, cells=32, initial="steady",
                      save_at=np.linspace(0.0, 2.0, 201))
    q_open = pn.steady(valve_line(0.0), cells=32).flow("c1")
    q_out = res.flow("c1", "end")
    # the flow through the valve: what leaves at the outlet plus what the part
    # downstream of the valve gains (while shut it drains its store through the outlet,
    # so the outlet flow alone falls only as that store empties)
    down = res.z("c1") > 0.55 * 20e-3
    v_down = (res.area("c1") * res.widths("c1"))[:, down].sum(axis=1)
    q_valve = q_out + np.gradient(v_down, res.t)
    shut = (res.t > 0.7) & (res.t < 1.0)
    assert np.all(np.abs(q_valve[shut]) < 0.05 * q_open)
    assert q_out[-1] == pytest.approx(q_open, rel=1e-3)
    assert res.mass_balance_error() < 1e-9
    p = res.p_cells
    assert np.all(np.isfinite(p)) and np.all(res.a_cells > 0)
    # pressures stay inside the prescribed range (suction below the valve when it is
    # released is bounded by the squeeze it held: p - coupling * p_c)
    assert p.max() <= 30e3 + 0.3 * 1e6 + 1e-4 * 30e3


def test_slam_keeps_the_volume_across_the_jump():
    """Consistent re-initialisation: just after the jump the cells hold the volume they
    held just before (pressures jump, volumes do not)."""
    tj = 0.3
    net = valve_line(pn.Step(tj, 1e6))
    changes = []
    for dt in (1e-9, 1e-11):
        res = pn.simulate(net, tj + 1e-6, cells=32, initial="steady",
                          save_at=[tj, tj + dt], first_step=dt / 10)
        k0, k1 = np.searchsorted(res.t, [tj, tj + dt])
        v0 = res.area("c1")[k0] * res.widths("c1")
        v1 = res.area("c1")[k1] * res.widths("c1")
        changes.append(np.abs(v1 - v0).sum() / v0.sum())
    # what moves in dt is the flow the squeeze drives (1.8e-4 of the volume in 1 ns,
    # measured): it vanishes with dt, so nothing moved at the jump itself
    assert changes[1] < 0.03 * changes[0] and changes[1] < 1e-5
    assert res.pressure("c1")[k1].max() > res.pressure("c1")[k0].max() + 1e5


# ----------------------------------------------------------- internal manifolds, dry
def two_stage_ladder(n=20):
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    for i in range(n):
        for s in "abc":
            net.add_junction(f"{s}{i}")
    for i in range(n):
        if i:
            for s in "abc":
                net.add_manifold(f"m{s}{i}", f"{s}{i - 1}", f"{s}{i}", length=1e-3,
                                 radius=1e-3)
        net.add_channel(f"s1_{i}", f"a{i}", f"b{i}", length=10e-3, **CH)
        net.add_channel(f"s2_{i}", f"b{i}", f"c{i}", length=10e-3, **CH)
    net.add_manifold("min", "in", "a0", length=1e-3, radius=1e-3)
    net.add_manifold("mout", f"c{n - 1}", "out", length=1e-3, radius=1e-3)
    return net


def test_two_stage_ladder_fills_from_dry():
    """inlet manifold -> 20 channels -> floating middle manifold -> 20 channels ->
    outlet manifold, from dry: fills, balances mass, reaches the steady flows."""
    net = two_stage_ladder()
    res = pn.simulate(net, 1.0, cells=16, save_at=[0.05, 0.5])
    assert res.mass_balance_error() < 1e-9
    sol = pn.steady(net)
    qs = max(abs(sol.flow(e)) for e in net.edges)
    for e in ("s1_0", "s2_19", "mb5"):
        assert res.flow(e, "end")[-1] == pytest.approx(sol.flow(e), abs=1e-3 * qs)
    # the second stage starts when the middle manifold wets
    t_b = min(ev.time for ev in res.events if ev.kind == "front_reached"
              and ev.element.startswith("b"))
    assert 0.0 < t_b < 1.0


def test_consistent_start_of_a_long_chain_of_dry_channels():
    """2000 dry channels on 0.2 mm manifold chains: at the consistent start their
    entrance faces draw ~p^4 together, and from the inlet pressure the chain's far end
    closed only a quarter of its gap per Newton iteration; refused after 12 iterations,
    the run started from the dry state and failed at t = 0 (the same in a 30000-channel
    ladder of 1 mm manifolds, benchmarks/topology_scaling.py). The start now balances
    the chain: its pressures fall along it from the inlet, all positive."""
    from netgen import CHANNEL

    n = 2000
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    for i in range(n):
        net.add_junction(f"a{i}")
        net.add_junction(f"b{i}")
    kw = dict(length=1e-3, radius=0.2e-3)
    net.add_manifold("mi0", "in", "a0", **kw)
    net.add_manifold(f"mo{n - 1}", f"b{n - 1}", "out", **kw)
    for i in range(n):
        net.add_channel(f"c{i}", f"a{i}", f"b{i}", **CHANNEL)
        if i:
            net.add_manifold(f"mi{i}", f"a{i - 1}", f"a{i}", **kw)
        if i < n - 1:
            net.add_manifold(f"mo{i}", f"b{i}", f"b{i + 1}", **kw)
    res = pn.simulate(net, 0.01, cells=8, rtol=1e-3, save_at=[0.0, 0.01], fields=False)
    assert res.stats["reinitialisation_failures"] == 0
    a0 = np.array([res.node_pressure(f"a{i}")[0] for i in range(0, n, 100)])
    assert np.all(a0 > 0) and np.all(np.diff(a0) < 0) and a0[0] < 30e3
    assert res.mass_balance_error() < 1e-9


# -------------------------------------------------------------------- syringe pumps
def test_syringe_pump_into_sealed_channel_similarity_exponents():
    """Constant flux Q into a dry sealed channel, thin-gap law: the inlet pressure grows
    like t^(1/5) and the front like t^(4/5) while the front is far from the end (the
    constant-flux similarity solution). Fitted on the front between 5% and 40% of the
    length."""
    net = pn.Network()
    net.add_inlet("pump", flow="0.5 uL/s")
    net.add_junction("end")
    net.add_channel("c", "pump", "end", length=50e-3, law="thin", contact_gap=1e-13, **CH)
    t = np.geomspace(1e-3, 1.0, 61)
    res = pn.simulate(net, 1.0, cells=128, save_at=t, rtol=1e-6)
    front = res.front("c")
    sel = (front > 0.05 * 50e-3) & (front < 0.4 * 50e-3) & (res.t > 0)
    assert sel.sum() >= 10
    lt = np.log(res.t[sel])
    a_p = np.polyfit(lt, np.log(res.node_pressure("pump")[sel]), 1)[0]
    a_f = np.polyfit(lt, np.log(front[sel]), 1)[0]
    assert a_p == pytest.approx(0.2, abs=0.01)
    assert a_f == pytest.approx(0.8, abs=0.01)
    np.testing.assert_allclose(res.boundary_volume("pump"), 5e-10 * res.t, rtol=1e-9)


def test_pump_with_a_leak_starts_at_t0():
    """A constant-flow pump into a dry channel with a leak manifold to an outlet."""
    net = pn.Network()
    net.add_inlet("pump", flow="0.5 uL/s")
    net.add_junction("j")
    net.add_outlet("out")
    net.add_channel("c", "pump", "j", length=50e-3, **CH)
    net.add_manifold("leak", "j", "out", length=10e-3, radius=0.05e-3)
    res = pn.simulate(net, 1.0, cells=32)
    assert res.mass_balance_error() < 1e-9
    assert res.node_pressure("pump")[0] > 0          # consistent start: pushes Q at once


def test_info_and_steady_on_a_flow_only_network(tmp_path):
    scene = tmp_path / "syringe.toml"
    scene.write_text('[[inlet]]\nname = "pump"\nflow = "0.5 uL/s"\n[[junction]]\n'
                     'name = "end"\n[[channel]]\nname = "c"\nfrom = "pump"\nto = "end"\n'
                     'length = "50 mm"\nradius = "0.25 mm"\ncompliance = "2.11 mm^2/MPa"\n'
                     '[run]\nt_end = "0.2 s"\ncells = 16\n')
    info = subprocess.run([sys.executable, "-m", "peelnet", "info", str(scene)],
                          capture_output=True, text=True, timeout=600)
    assert info.returncode == 0, info.stderr
    assert "flow inlet" in info.stdout or "flow-controlled" in info.stdout
    st = subprocess.run([sys.executable, "-m", "peelnet", "steady", str(scene),
                         "--out", str(tmp_path / "o")], capture_output=True, text=True,
                        timeout=600)
    assert st.returncode == 2 and "no steady state" in st.stderr and "'pump'" in st.stderr


# ---------------------------------------------------------------- callables with jumps
def one_channel(pressure):
    net = pn.Network()
    net.add_inlet("in", pressure=pressure)
    net.add_outlet("out")
    net.add_channel("c", "in", "out", length=20e-3, **CH)
    return net


@pytest.mark.parametrize("initial", ["dry", "steady"])
def test_lambda_with_a_jump_matches_the_step(initial):
    """``lambda t: 30e3 if t > 0.01 else 0``: the jump is located by bisection, landed on
    and restarted like the equivalent Step -- same answer, at most 1.5x the steps."""
    f = pn.simulate(one_channel(lambda t: 30e3 if t > 0.01 else 0.0), 0.2, cells=64,
                    initial=initial)
    s = pn.simulate(one_channel(pn.Step(0.01, 30e3)), 0.2, cells=64, initial=initial)
    assert f.stats["steps"] <= 1.5 * s.stats["steps"]
    (tj, where), = f.stats["jumps_located"]
    assert where == "in" and tj == pytest.approx(0.01, abs=1e-15)
    assert f.stats["pressure_scale"] == 30e3
    np.testing.assert_allclose(f.vol, s.vol, rtol=1e-3, atol=1e-3 * s.vol.max())


def test_square_wave_edges_are_located():
    period, hi, lo = 0.05, 30e3, 10e3
    wave = lambda t: hi if (t % period) < period / 2 else lo  # noqa: E731
    f = pn.simulate(one_channel(wave), 0.2, cells=32, initial="steady")
    times = [0.0]
    vals = [hi]
    for k in range(1, 8):
        times.append(k * period / 2)
        vals.append(lo if k % 2 else hi)
    p = pn.simulate(one_channel(pn.Piecewise(times, vals, "previous")), 0.2, cells=32,
                    initial="steady")
    edges = sorted(t for t, _ in f.stats["jumps_located"])
    # every edge, the one at t_end (lo -> hi at exactly 0.2) included
    np.testing.assert_allclose(edges, times[1:] + [0.2], atol=1e-12)
    assert f.stats["steps"] <= 1.5 * p.stats["steps"]
    np.testing.assert_allclose(f.vol, p.vol, rtol=1e-3, atol=1e-3 * p.vol.max())


def test_declared_breakpoints_take_one_sided_values():
    fun = pn.Function(lambda t: 30e3 if t > 0.01 else 0.0, breakpoints=[0.01])
    assert fun(0.01, "left") == 0.0 and fun(0.01, "right") == 30e3
    fun2 = pn.Function(lambda t: 30e3 if t >= 0.01 else 0.0, breakpoints=[0.01])
    assert fun2(0.01, "left") == 0.0 and fun2(0.01, "right") == 30e3
    assert fun.max_abs() == 30e3                 # both sides of the breakpoint probed


def test_short_pulse_is_seen_with_max_step():
    """A 2 ms pulse inside a run whose steps grow to ~10 ms: with ``max_step`` shorter
    than the pulse it is sampled (guaranteed), located and delivered like the
    equivalent Piecewise; without, it can pass unseen between two step ends."""
    t1, t2 = 0.100, 0.102
    pulse = lambda t: 30e3 if t1 <= t < t2 else 0.0  # noqa: E731
    ref = pn.simulate(one_channel(pn.Piecewise([0.0, t1, t2], [0.0, 30e3, 0.0],
                                               "previous")), 0.3, cells=32)
    seen = pn.simulate(one_channel(pn.Function(pulse, max_step=1e-3)), 0.3, cells=32)
    assert ref.boundary_volume("in")[-1] > 0
    assert seen.boundary_volume("in")[-1] == pytest.approx(ref.boundary_volume("in")[-1],
                                                           rel=1e-3)
    assert len(seen.stats["jumps_located"]) == 2
    declared = pn.simulate(one_channel(pn.Function(pulse, breakpoints=[t1, t2])), 0.3,
                           cells=32)
    assert declared.boundary_volume("in")[-1] == pytest.approx(
        ref.boundary_volume("in")[-1], rel=1e-3)


def test_pressure_scale_comes_from_the_run_not_t0():
    """A callable that is 0 at t = 0: its scale is sampled over the run (not 1 Pa, which
    would tighten every tolerance ~3e4x); ``pressure_scale=`` overrides."""
    res = pn.simulate(one_channel(lambda t: 30e3 if t > 0.01 else 0.0), 0.05, cells=16)
    assert res.stats["pressure_scale"] == 30e3
    res2 = pn.simulate(one_channel(lambda t: 30e3 if t > 0.01 else 0.0), 0.05, cells=16,
                       pressure_scale=1e4)
    assert res2.stats["pressure_scale"] == 1e4 and res2.stats["atol"] >= 1e-4 * 1e4


# ---------------------------------------------------------------------- guards
def test_a_billion_cells_is_refused_before_allocating():
    import tracemalloc

    net = one_channel(30e3)
    tracemalloc.start()
    try:
        with pytest.raises(pn.NetworkError, match=r"cells = 1000000000.*GiB.*memory_limit"):
            pn.simulate(net, 0.1, cells=10 ** 9)
        with pytest.raises(pn.NetworkError, match="cells = 10000000"):
            pn.simulate(net, 0.1, cells=10 ** 7, memory_limit="1 GiB")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # nothing of the system was allocated: 10^7 cells would take ~15 GB (1500 B/cell)
    assert peak < 100e6


def test_info_never_allocates_the_system(tmp_path):
    src = (ROOT / "networks" / "single_channel.toml").read_text()
    out = subprocess.run([sys.executable, "-m", "peelnet", "info",
                          str(ROOT / "networks" / "single_channel.toml"), "--cells",
                          str(10 ** 9)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "1e+09 cells" in out.stdout or "1000000000 cells" in out.stdout
    assert "memory" in out.stdout
    del src


# ------------------------------------------------------------- scenes into simulate
def test_simulate_takes_a_scene():
    sc = pn.load_scene(ROOT / "networks" / "single_channel.toml")
    res = pn.simulate(sc, t_end=0.05, cells=16)
    assert res.t[-1] == 0.05 and res.stats["cells"] == 16
    res2 = pn.simulate(sc, t_end=0.02)                 # the scene's cells, saves
    assert res2.stats["cells"] == sum(res2.meta["channels"][c]["n"] for c in res2.channels)


def test_simulate_of_a_scene_runs_as_peelnet_run_does(tmp_path):
    """Every [run] setting of a scene that is a solver option reaches simulate(scene):
    it took only method, rtol and atol, so the scene's Newton policy (jacobian = "fresh"
    by the scene schema) was lost and the same scene took 490 steps in Python and 379
    in `peelnet run`."""
    from peelnet.cli import main

    sc = pn.load_scene(ROOT / "networks" / "single_channel.toml", overrides={
        "run.t_end": "0.05 s", "run.jacobian": "fresh", "run.first_step": "1 us"})
    res = pn.simulate(sc)
    assert res.stats["jacobian"] == "fresh"
    kw = sc.simulate_kwargs()
    ref = pn.simulate(sc.network, kw.pop("t_end"), **kw)
    assert res.stats["steps"] == ref.stats["steps"]
    assert main(["run", str(ROOT / "networks" / "single_channel.toml"), "--quiet", "--no-plot",
                 "--set", "run.t_end=0.05", "--set", 'run.first_step="1 us"',
                 "--out", str(tmp_path)]) == 0
    np.testing.assert_array_equal(pn.load(tmp_path / "result.h5").node_pressure("end"),
                                  res.node_pressure("end"))


# ---------------------------------------------------------- no silent acceptance
def test_events_are_never_dropped():
    """The 120-channel array: every channel reports its arrival (the buffer is drained
    before a step could overflow it)."""
    sc = pn.load_scene(ROOT / "networks" / "array120.toml")
    res = pn.simulate(sc.network, 0.5, cells=8, fields=False, save_at=[0.5])
    arrivals = [e for e in res.events if e.kind == "front_reached"]
    assert len({e.via for e in arrivals}) == 120


def test_active_set_widens_instead_of_accepting_a_breach():
    """Steps that carry the front over many cells are redone on a wider set (after
    MAX_BREACH widenings, on the full set), never accepted with fluid at its edge."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=20e-3, **CH)
    a = pn.simulate(net, 0.1, cells=64, fixed_step=1e-1, buffer_cells=1, jacobian="fresh")
    b = pn.simulate(net, 0.1, cells=64, fixed_step=1e-1, active_set=False,
                    jacobian="fresh")
    # one step carries the front over most of the channel: the set is widened (a
    # single widening to the breach suffices here, so the fallback after MAX_BREACH
    # tries is not reached) and the answer is that of the full set
    assert a.stats["active_set_retries"] > 0
    np.testing.assert_allclose(a.p_cells, b.p_cells, rtol=1e-9, atol=1e-9 * 30e3)


def test_steady_raises_instead_of_accepting_an_unconverged_residual():
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_junction("j")
    net.add_channel("c1", "in", "j", length=20e-3, **CH)
    net.add_channel("c2", "j", "out", length=10e-3, **CH)
    sol = pn.steady(net)
    assert sol.converged and sol.residual <= sol.tol
    # the imbalance is measured beyond the rounding of the flows, so even tol = 1e-30
    # is met exactly; one Newton iteration is not enough, and says so
    assert pn.steady(net, tol=1e-30).residual == 0.0
    with pytest.raises(pn.SolverError, match="did not converge in 1 iterations.*'j'"):
        pn.steady(net, max_iter=1)


def test_valve_column_reports_its_failures():
    """The steady valve column's status codes reach the user as a named SolverError."""
    from peelnet.valves import ValveColumn

    net = valve_line(0.0)
    col = ValveColumn(net, "c1", cells=16)
    with pytest.raises(pn.SolverError, match="channel 'c1'.*valves"):
        col.flux(np.nan, 0.0, 0.0)


def test_numba_cache_dir_keeps_the_source_hash(tmp_path):
    code = "import peelnet._jit as j; print(j.cache_dir)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**__import__("os").environ, "NUMBA_CACHE_DIR": str(tmp_path)},
                         timeout=120)
    path = out.stdout.strip()
    assert path.startswith(str(tmp_path)) and path != str(tmp_path)
    from peelnet import __version__
    from peelnet._jit import _source_hash

    assert path.endswith(f"{__version__}-{_source_hash()}")


def test_every_module_with_compiled_code_is_in_the_cache_key():
    """The cache folder's hash covers every module that defines a compiled function (a
    stale inlined kernel would otherwise run), and leaves out those that only call them."""
    import importlib
    import pkgutil
    from pathlib import Path

    import numba

    import peelnet
    from peelnet._jit import _compiled_sources

    here = Path(peelnet.__file__).resolve().parent
    hashed = {p.resolve() for p in _compiled_sources(here)}
    defining = set()
    for m in pkgutil.walk_packages(peelnet.__path__, "peelnet."):
        if m.name.endswith("__main__"):
            continue
        mod = importlib.import_module(m.name)
        for obj in vars(mod).values():
            disp = obj if isinstance(obj, numba.core.dispatcher.Dispatcher) else None
            if disp is not None and disp.py_func.__module__ == m.name:
                defining.add(Path(mod.__file__).resolve())
    assert defining and defining <= hashed
    assert here / "transient.py" not in hashed       # (calls compiled code only)


def test_unit_registry_is_created_once_across_threads(monkeypatch):
    from peelnet import units

    monkeypatch.setattr(units, "_UREG", None)
    regs = []
    threads = [threading.Thread(target=lambda: regs.append(units.ureg())) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(regs) == 8 and all(r is regs[0] for r in regs)


def test_template_with_a_huge_power_is_refused_quickly():
    from peelnet.scene import parse_scene

    text = ('[params]\nn = "{9**9**9}"\n[[inlet]]\nname = "in"\npressure = "30 kPa"\n'
            '[[outlet]]\nname = "out"\n[[channel]]\nname = "c"\nfrom = "in"\nto = "out"\n'
            'length = "20 mm"\nradius = "0.25 mm"\ncompliance = "2.11 mm^2/MPa"\n')
    with pytest.raises(pn.SceneError, match="too large"):
        parse_scene(text, path="huge.toml")


def test_interrupt_saves_the_reached_state(tmp_path):
    """Ctrl-C during a run: the file holds every saved time and the state reached at the
    moment of the stop, with its statistics."""
    import _thread

    import signal

    net = one_channel(30e3)
    path = tmp_path / "r.h5"
    # Python's own Ctrl-C handler, whatever this process inherited: a job started in the
    # background by a non-interactive shell has SIGINT ignored, and interrupt_main then
    # does nothing (the run below went on for good); wall_time bounds it if that recurs
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(1.0, _thread.interrupt_main)
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt) as exc:
            pn.simulate(net, 1e6, cells=64, out=path, save_at=[], first_step=1e-9,
                        dt_max=1e-6, method="euler", wall_time=60.0)
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, handler)
    res = exc.value.result
    back = pn.load(path)
    assert back.status == "interrupted"
    assert back.stats["t_reached"] == res.t[-1] > 0
    assert math.isfinite(back.stats["mass_balance_error"])
