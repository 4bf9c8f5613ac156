"""Threads across channels (``Options.threads``, ``linalg.make_work(plan, threads=True)``):
the threaded channel loops give the serial results to the bit, are compiled only when
asked for, and the switch is validated."""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from peelnet import linalg
from peelnet.discretise import discretise
from peelnet.transient import Options

from netgen import binary_tree, ladder_array, random_network, square_lattice
from test_linalg import _jacobian, valved_lattice

#: above linalg.PAR_MIN_CELLS cells (smaller systems run the threaded loops serially)
NETS = {
    "ladder": (lambda: ladder_array(80), 32),          # 2560 cells
    "lattice": (lambda: square_lattice(8), 24),        # 114 channels, 2736 cells
    "tree": (lambda: binary_tree(7), 20),              # 127 channels, 2540 cells
    "valves": (lambda: valved_lattice(8), 24),         # band fallback storage
    "random": (lambda: random_network(2, n_channels=120, n_manifolds=10), 24),
    "check_valves": (lambda: _with_check_valves(3), 24),
}


def _with_check_valves(seed):
    """A random network with check valves between junctions and behind an inlet (their
    faces are node-to-node terms of the Schur complement, like manifolds)."""
    net = random_network(seed, n_channels=120, n_manifolds=6, prewet_fraction=0.5)
    rng = np.random.default_rng(100 + seed)
    js = [n for n in net.nodes if n.startswith("j")]
    for k in range(4):
        u, v = rng.choice(js, 2, replace=False)
        net.add_check_valve(f"cv{k}", str(u), str(v), conductance=float(rng.uniform(0.5, 5)) * 1e-12,
                            cracking_pressure=float(rng.uniform(0, 3e3)), band=2e3)
    net.add_check_valve("cv_in", "in0", js[0], conductance=1e-12)
    return net


def _both(system, Jd, act, method=None):
    """Factor and solve with the serial and the threaded work; (status, x, work) each."""
    plan = linalg.make_plan_for(system, method=method)
    assert system.n_cells >= linalg.PAR_MIN_CELLS
    b = np.random.default_rng(1).normal(size=system.n_p) * 1e3
    out = []
    for threads in (False, True):
        W = linalg.make_work(plan, threads=threads)
        assert isinstance(W, linalg.LinWorkThreads) == threads
        code = linalg.factor(plan, W, Jd, act, 1e-2)
        x = np.full(system.n_p, np.nan)
        if code == 0:
            linalg.solve(plan, W, Jd, b, x, act)
        out.append((code, x, W))
    return out


def _same_bits(serial, threaded):
    (c0, x0, W0), (c1, x1, W1) = serial, threaded
    assert c0 == c1
    for f in linalg.LinWork._fields:
        assert np.array_equal(getattr(W0, f), getattr(W1, f), equal_nan=True), f
    assert np.array_equal(x0.view(np.int64), x1.view(np.int64))   # bits, signed zeros too


@pytest.mark.parametrize("name", sorted(NETS))
def test_threaded_factor_and_solve_are_bitwise_serial(name):
    build, cells = NETS[name]
    system = discretise(build(), cells=cells)
    Jd = _jacobian(system, 7)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    serial, threaded = _both(system, Jd, act)
    assert serial[0] == 0
    _same_bits(serial, threaded)


@pytest.mark.parametrize("name", ["lattice", "tree", "valves", "check_valves"])
def test_threaded_active_subsets_are_bitwise_serial(name):
    """Part of the cells and nodes out (lopsided: the active channels bunched in the
    last third, as a tree filling its deepest level), sparse and band node solves."""
    build, cells = NETS[name]
    system = discretise(build(), cells=cells)
    Jd = _jacobian(system, 8)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    rng = np.random.default_rng(8)
    n_ch = act.hi.size
    act.hi[: 2 * n_ch // 3] = 0
    act.hi[2 * n_ch // 3:] = rng.integers(0, cells + 1, n_ch - 2 * n_ch // 3)
    act.node_on[rng.random(act.node_on.size) < 0.3] = 0
    for method in ("sparse", "band"):
        serial, threaded = _both(system, Jd, act, method)
        assert serial[0] == 0
        _same_bits(serial, threaded)


def test_threaded_singular_cell_status():
    system = discretise(ladder_array(80), cells=32)
    Jd = _jacobian(system, 9)
    plan = linalg.make_plan_for(system)
    Jd[plan.pos_d[plan.ch_off[57] + 3]] = np.nan       # one bad pivot in channel 57
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    for threads in (False, True):
        W = linalg.make_work(plan, threads=threads)
        assert linalg.factor(plan, W, Jd, act, 1e-2) == linalg.SINGULAR_CELL


def test_blocks_cover_the_channels_with_equal_work():
    system = discretise(binary_tree(9), cells=16)
    plan = linalg.make_plan_for(system)
    act = linalg.full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    act.hi[: act.hi.size // 2] = 0                     # only the deepest level active
    blk = np.zeros(linalg.N_BLOCKS + 1, np.int64)
    linalg._split(plan, act, blk)
    assert blk[0] == 0 and blk[-1] == act.hi.size and np.all(np.diff(blk) >= 0)
    w = np.maximum(act.hi - act.lo, 0) + 4
    per = np.add.reduceat(np.append(w, 0), blk[:-1])[: linalg.N_BLOCKS]
    per[np.diff(blk) == 0] = 0
    half = linalg.N_BLOCKS // 2                        # two threads: a half each
    assert abs(per[:half].sum() - per[half:].sum()) <= 2 * w.max()


def test_simulate_with_threads_gives_the_same_run():
    net = ladder_array(70)                             # 2240 cells
    runs = [pn.simulate(net, 0.02, cells=32, save_at=[0.004, 0.01, 0.02], threads=t)
            for t in (False, True)]
    a, b = runs
    assert a.stats["steps"] == b.stats["steps"]
    assert a.stats["newton_iterations"] == b.stats["newton_iterations"]
    for c in ("c0", "c35", "c69"):
        assert np.array_equal(a.pressure(c), b.pressure(c))
    assert np.array_equal(a.node_pressure("a1"), b.node_pressure("a1"))


def test_simulate_with_threads_and_check_valves_gives_the_same_run():
    net = _with_check_valves(5)                        # 120 channels x 24 cells: 2880 cells
    runs = [pn.simulate(net, 0.01, cells=24, save_at=[0.002, 0.01], threads=t)
            for t in (False, True)]
    a, b = runs
    assert a.stats["steps"] == b.stats["steps"] and a.stats["steps"] > 5
    assert a.stats["newton_iterations"] == b.stats["newton_iterations"]
    for e in ("cv0", "cv_in"):
        assert np.array_equal(a.flow(e), b.flow(e))
    for c in net.channels[:5]:
        assert np.array_equal(a.pressure(c), b.pressure(c))
    assert np.array_equal(a.volume(), b.volume())


@pytest.mark.parametrize("bad", [0, 1, 2, np.int64(1), "yes", "False", None, 1.0])
def test_threads_option_is_validated(bad):
    with pytest.raises(ValueError, match="threads must be True or False"):
        Options(threads=bad).check()
    with pytest.raises(ValueError, match="threads must be True or False"):
        pn.simulate(ladder_array(2), 1e-3, cells=4, threads=bad)
    with pytest.raises(ValueError, match="threads must be True or False"):
        linalg.make_work(linalg.make_plan_for(discretise(ladder_array(2), 4)), threads=bad)


def test_threads_option_is_a_bool_off_by_default():
    assert Options().threads is False
    assert Options().check().threads is False
    assert Options(threads=True).check().threads is True
    assert Options(threads=np.bool_(True)).check().threads      # numpy bools pass too
    assert linalg.check_threads(np.bool_(False)) is False       # ... as plain bools


def test_serial_runs_never_touch_the_threaded_kernels():
    """Cold start: a run with threads off compiles (or loads) no parallel kernel and
    starts no threading layer (a fresh process; the compiled cache is shared); a
    threaded run afterwards in the same process does start it (the check can fail)."""
    code = (
        "import numba, peelnet as pn\n"
        "from peelnet import linalg\n"
        "import sys; sys.path.insert(0, %r)\n"
        "from netgen import ladder_array\n"
        "pn.simulate(ladder_array(70), 2e-3, cells=32, save_at=[2e-3])\n"
        "assert not linalg._channels_par.overloads, 'compiled'\n"
        "assert not linalg._cells_forward_par.overloads, 'compiled'\n"
        "assert not linalg._cells_back_par.overloads, 'compiled'\n"
        "try:\n"
        "    numba.threading_layer()\n"
        "    raise SystemExit('threading layer started')\n"
        "except ValueError:\n"
        "    pass\n"
        "pn.simulate(ladder_array(70), 2e-3, cells=32, save_at=[2e-3], threads=True)\n"
        "print(numba.threading_layer())\n"      # the control: now it has started
    ) % str(Path(__file__).parent)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split()[-1] in ("omp", "tbb", "workqueue")


def test_threads_start_with_passive_waiting():
    """The first threaded work starts numba's threading layer with
    OMP_WAIT_POLICY=passive (spinning workers made runs several times slower on a
    shared 2-core machine) and leaves the environment as it was; libgomp reports the
    spin count it took from it (OMP_DISPLAY_ENV)."""
    code = (
        "import os, numba\n"
        "from peelnet import linalg\n"
        "from peelnet.discretise import discretise\n"
        "import sys; sys.path.insert(0, %r)\n"
        "from netgen import ladder_array\n"
        "linalg.make_work(linalg.make_plan_for(discretise(ladder_array(2), 4)), threads=True)\n"
        "print(numba.threading_layer(), os.environ.get('OMP_WAIT_POLICY'))\n"
    ) % str(Path(__file__).parent)
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env["OMP_DISPLAY_ENV"] = "verbose"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    layer, policy = r.stdout.split()
    assert policy == "None"                        # removed again
    if layer == "omp":
        assert re.search(r"GOMP_SPINCOUNT = '0'", r.stderr), r.stderr    # unset: 300000


def test_scene_run_table_takes_threads(tmp_path):
    """``[run] threads = true`` in a scene reaches the stepper (a bool only); same run
    to the bit as serial."""
    from peelnet.errors import SceneError
    from peelnet.transient import _options

    text = """
[[inlet]]
name = "in"
pressure = "30 kPa"
[[junction]]
name = "end"
[[channel]]
name = "c"
from = "in"
to = "end"
length = "20 mm"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
[run]
t_end = "0.05 s"
cells = 16
threads = true
"""
    f = tmp_path / "t.toml"
    f.write_text(text)
    sc = pn.load_scene(f)
    kw = sc.simulate_kwargs()
    assert kw["threads"] is True
    assert _options(None, kw, {}).threads is True
    a = pn.simulate(sc)
    b = pn.simulate(sc.network, **{**kw, "threads": False})
    np.testing.assert_array_equal(a.pressure("c"), b.pressure("c"))
    f.write_text(text.replace("threads = true", "threads = 2"))
    with pytest.raises(SceneError, match=r"run\.threads.*true or false"):
        pn.load_scene(f)
