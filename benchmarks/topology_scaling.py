"""Any topology at scale: the node solve on ladder arrays, square lattices and binary
trees from 10^2 to 3 x 10^4 channels, old (band) against new (sparse) side by side.

Every point: fill from dry at 30 kPa to ``--t-end`` (0.02 s) at rtol 1e-3, 8 and 32
cells per channel, active set off (every cell in every Newton iteration), in its own
process (a fresh heap; the numba cache warm; ~3 x 10^4 channels at 8 cells only unless
``--largest-cells 8 32``): wall time, solve time, steps, Newton
iterations, ns per cell per Newton iteration (``solve_time / (cells * iterations)``),
factorisations, traced peak memory of the run (tracemalloc: the arrays allocated from
Python -- the system, plan, work, results), peak RSS, the plan time and the node factor's
size (``peelnet.linalg.factor_stats``); and the steady solve (median of 3 after one
warm-up) on the same network. The two node solvers of a point run one after the other
(same load); the band solver is skipped where its storage exceeds ``--band-cap``
entries or ``--band-work-cap`` multiply-adds per factorisation (a tree's band holds its
widest level: ~n^2/4 entries). A plain microbenchmark also
factors the same Schur complement with SuperLU (scipy ``splu``, its own MMD order) to
compare a well-kept sparse library with the compiled factor.

Networks: ``tests/netgen.py`` (``ladder_array``, ``square_lattice``, ``binary_tree``
with outlet leaves); channel 20 mm, r 0.25 mm, a 2.11 mm^2/MPa, water.

    python benchmarks/topology_scaling.py                  # everything (~40 min)
    python benchmarks/topology_scaling.py --quick          # 10^2-10^3 only
    python benchmarks/topology_scaling.py --part linear    # factor + solve alone
    python benchmarks/topology_scaling.py --part paired    # 10^4 x 32, alternated
    python benchmarks/topology_scaling.py --part threads   # Options.threads off vs on
    python benchmarks/topology_scaling.py --plot-only

Writes ``benchmarks/results/topology_scaling.json`` and ``topology_scaling.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

import peelnet as pn  # noqa: E402
from peelnet import linalg  # noqa: E402

from _common import RESULTS, footer, write  # noqa: E402
from netgen import binary_tree, ladder_array, square_lattice  # noqa: E402

#: topology -> (builder, size parameters giving ~10^2, 10^3, 10^4, 3 x 10^4 channels)
TOPOLOGIES = {
    "ladder": (ladder_array, [128, 1024, 10000, 30000]),
    "lattice": (square_lattice, [8, 23, 71, 123]),
    "tree": (binary_tree, [7, 10, 13, 14, 15]),
}


def build(topo, size):
    return TOPOLOGIES[topo][0](size)


def one(topo, size, cells, method, t_end, steady):
    """One point, in this process; prints one JSON line."""
    pn.simulate(ladder_array(2), 1e-3, cells=4)                  # kernels loaded
    linalg.NODE_SOLVER = method
    net = build(topo, size)
    from peelnet.discretise import discretise

    t0 = time.perf_counter()
    sysm = discretise(net, cells)
    t_disc = time.perf_counter() - t0
    t0 = time.perf_counter()
    plan = linalg.make_plan_for(sysm)
    t_plan = time.perf_counter() - t0
    fst = linalg.factor_stats(plan)
    del sysm, plan
    tracemalloc.start()
    res = pn.simulate(net, t_end, cells=cells, rtol=1e-3, save_at=[0.0, t_end],
                      fields=False, active_set=False)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    st = res.stats
    # short runs repeated (median solve time of up to 7 runs within ~3 s)
    solves, total = [st["solve_time"]], st["wall_time"]
    while total < 3.0 and len(solves) < 7:
        r2 = pn.simulate(net, t_end, cells=cells, rtol=1e-3, save_at=[0.0, t_end],
                         fields=False, active_set=False)
        solves.append(r2.stats["solve_time"])
        total += r2.stats["wall_time"]
    st = dict(st, solve_time=statistics.median(solves))
    out = dict(topology=topo, size=size, channels=len(net.channels), cells_per_channel=cells,
               method=method, wall=st["wall_time"], solve=st["solve_time"],
               setup=st.get("setup_time", 0.0), steps=st["steps"],
               newton=st["newton_iterations"], cells=st["cells"],
               factorisations=st.get("factorisations", st.get("jacobians")),
               ns_per_cell_iter=1e9 * st["solve_time"] / (st["cells"] *
                                                           st["newton_iterations"]),
               traced_peak_MB=peak / 2**20, discretise_s=t_disc, plan_s=t_plan,
               runs=len(solves), factor=fst, mass_balance=st.get("mass_balance_error"),
               volume=float(res.volume()[-1]),
               peak_rss_MB=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    out["linear"] = linear_costs(net, cells, method)
    out["linear"]["share_of_solve"] = (
        1e-6 * (out["linear"]["factor_us"] * out["factorisations"] +
                out["linear"]["solve_us"] * out["newton"]) / st["solve_time"])
    if steady:
        for tol in (1e-13, 1e-12, 1e-11, 1e-10):
            try:
                pn.steady(net, tol=tol)
                break
            except pn.SolverError as e:             # recorded; timed at a looser tol
                out.setdefault("steady_error", str(e)[:200])
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            sol = pn.steady(net, tol=tol)
            ts.append(time.perf_counter() - t0)
        out["steady_s"] = statistics.median(ts)
        out["steady_iterations"] = sol.iterations
        out["steady_tol"] = tol
        out["splu"] = splu_compare(net, cells)
    print(json.dumps(out, default=float))


def _wet_jacobian(net, cells, method):
    from peelnet.discretise import discretise
    from peelnet.kernels import assemble

    sysm = discretise(net, cells)
    K = sysm.kern
    P = np.concatenate([np.full(sysm.n_p, 2e4), sysm.bc_pressures(0.0)])
    o = [np.zeros(sysm.n_p), np.zeros(sysm.nnz), np.zeros(K.n_cells), np.zeros(sysm.nnz),
         np.zeros(sysm.n_bnd)]
    assemble(K, P, sysm.bc_flows(0.0), True, *o, *[np.zeros(K.n_cells) for _ in range(3)])
    plan = linalg.make_plan_for(sysm, method=method)
    act = linalg.full_active(sysm.cell_offset, len(sysm.free_nodes), sysm.n_faces)
    return sysm, plan, linalg.make_work(plan), act, o[3] - 1e-3 * o[1]


def linear_costs(net, cells, method):
    """Microseconds per call of the structured factorisation (cells and node factor),
    of its cell part alone, and of one solve, at a wet state (median of repeats)."""
    sysm, plan, W, act, Jd = _wet_jacobian(net, cells, method)
    b = np.ones(sysm.n_p)
    x = np.zeros(sysm.n_p)
    calls = {"factor_us": lambda: linalg.factor(plan, W, Jd, act, 1e-3),
             "cells_us": lambda: linalg._channels(plan, W, Jd, act),
             "solve_us": lambda: linalg.solve(plan, W, Jd, b, x, act)}
    out = {}
    linalg.factor(plan, W, Jd, act, 1e-3)
    for name, fn in calls.items():
        fn()
        n_rep = 1 + int(5e-2 / max(_t(fn), 1e-7))
        out[name] = 1e6 * statistics.median(_t(fn) for _ in range(min(n_rep, 300)))
    linalg.factor(plan, W, Jd, act, 1e-3)
    out["node_factor_us"] = out["factor_us"] - out["cells_us"]
    return out


def part_linear(args):
    """The node solve alone, old against new interleaved in one process: factor (cells
    and nodes) and solve of the same wet-state Jacobian, sparse and band in turn,
    median of 5 rounds; every size and cell count (band where within its caps)."""
    out = []
    for topo, (_, sizes) in TOPOLOGIES.items():
        for size in sizes:
            for cells in args.cells:
                net = build(topo, size)
                r = dict(topology=topo, size=size, channels=len(net.channels),
                         cells_per_channel=cells)
                entries, work = band_size(topo, size)
                methods = ["sparse"] + (["band"] if entries <= args.band_cap and
                                        work <= args.band_work_cap else [])
                setups = {m: _wet_jacobian(net, cells, m) for m in methods}
                t = {m: {"factor": [], "solve": []} for m in methods}
                for _ in range(5):
                    for m in methods:
                        sysm, plan, W, act, Jd = setups[m]
                        b = np.ones(sysm.n_p)
                        x = np.zeros(sysm.n_p)
                        t[m]["factor"].append(_t(lambda: linalg.factor(plan, W, Jd, act,
                                                                       1e-3)))
                        t[m]["solve"].append(_t(lambda: linalg.solve(plan, W, Jd, b, x,
                                                                     act)))
                for m in methods:
                    n_cells = setups[m][0].n_cells
                    r[m] = {k: 1e9 * statistics.median(v) / n_cells for k, v in t[m].items()}
                    r[m]["stats"] = linalg.factor_stats(setups[m][1])
                if "band" in methods:
                    xs = np.zeros(setups["sparse"][0].n_p)
                    xb = np.zeros_like(xs)
                    for m, xx in (("sparse", xs), ("band", xb)):
                        sysm, plan, W, act, Jd = setups[m]
                        linalg.factor(plan, W, Jd, act, 1e-3)
                        linalg.solve(plan, W, Jd, np.ones(sysm.n_p), xx, act)
                    r["max_rel_diff"] = float(np.max(np.abs(xs - xb)) / np.max(np.abs(xb)))
                out.append(r)
                print(f"{topo:7s} {r['channels']:6d} ch x {cells:2d}: ns/cell factor+solve "
                      + ", ".join(f"{m} {r[m]['factor']:.1f}+{r[m]['solve']:.1f}"
                                  for m in methods), flush=True)
                del setups
    return out


def part_paired(args):
    """Whole runs at ~10^4 channels x 32 cells, sparse and band alternated (each in its
    own process), ``--rounds`` rounds: the old-vs-new comparison with the drift of the
    machine's load shared by both."""
    out = []
    for topo, size in (("ladder", 10000), ("lattice", 71)):
        for rnd in range(args.rounds):
            for method in ("sparse", "band"):
                o = subprocess.run([sys.executable, __file__, "--one", topo, str(size), "32",
                                    method, "--t-end", str(args.t_end)], capture_output=True,
                                   text=True, timeout=args.timeout)
                r = json.loads(o.stdout.strip().splitlines()[-1])
                r["round"] = rnd
                out.append(r)
                print(f"{topo} {size} x 32 {method} round {rnd}: solve {r['solve']:.2f} s, "
                      f"{r['ns_per_cell_iter']:.0f} ns/cell/it", flush=True)
    return out


#: ~10^3 and ~10^4 channels of every topology (the threads comparison)
THREAD_POINTS = [("ladder", 1024), ("lattice", 23), ("tree", 10),
                 ("ladder", 10000), ("lattice", 71), ("tree", 13)]


def threads_one(topo, size, cells, pairs, t_end):
    """Threads off against on at one point, in this process: ``pairs`` alternated pairs
    of whole ``simulate`` calls (the order flipped every pair), then the linear solve
    alone (factor, cell loop, solve; serial and threaded works of one plan, interleaved).
    Prints one JSON line."""
    import numba

    kw = dict(cells=cells, rtol=1e-3, fields=False, active_set=False)
    for t in (False, True):       # both loops compiled (or loaded), threads started
        pn.simulate(ladder_array(70), 1e-3, save_at=[0.0, 1e-3], threads=t, **kw)
    net = build(topo, size)
    pn.simulate(net, 1e-6, save_at=[0.0, 1e-6], **kw)     # discretisation and plan kept
    runs, ref, identical = [], None, True
    for k in range(pairs):
        for t in ((False, True) if k % 2 == 0 else (True, False)):
            busy0, self0 = _busy(), _self_cpu()
            t0 = time.perf_counter()
            res = pn.simulate(net, t_end, save_at=[0.0, t_end], threads=t, **kw)
            wall = time.perf_counter() - t0
            # the cores the other processes kept busy during the run (of os.cpu_count())
            others = ((_busy() - busy0) - (_self_cpu() - self0)) / wall
            st = res.stats
            runs.append(dict(pair=k, threads=t, wall=wall, solve=st["solve_time"],
                             steps=st["steps"], newton=st["newton_iterations"],
                             factorisations=st.get("factorisations"),
                             other_cores=others, load1=os.getloadavg()[0],
                             ns_per_cell_iter=1e9 * st["solve_time"] /
                             (st["cells"] * st["newton_iterations"])))
            y = np.concatenate([res.node_p.ravel(), np.atleast_1d(res.volume())])
            if ref is None:
                ref = y
            else:                  # every run the same bits as the first
                identical &= bool(np.array_equal(y, ref))
    out = dict(topology=topo, size=size, channels=len(net.channels), cells_per_channel=cells,
               t_end=t_end, pairs=pairs, runs=runs, identical=identical,
               threading_layer=numba.threading_layer(), threads=numba.get_num_threads())
    for key in ("wall", "solve", "ns_per_cell_iter"):
        for t, name in ((False, "off"), (True, "on")):
            out[f"{key}_{name}"] = statistics.median(r[key] for r in runs if r["threads"] == t)
    ratios = [a["wall"] / b["wall"] for a in runs if not a["threads"] for b in runs
              if b["threads"] and b["pair"] == a["pair"]]
    out["speedup_wall"] = out["wall_off"] / out["wall_on"]
    # (per run: /proc/stat counts in 10 ms ticks, coarse for short runs)
    out["other_cores_mean"] = (sum(r["other_cores"] * r["wall"] for r in runs) /
                               sum(r["wall"] for r in runs))
    out["speedup_wall_pairs"] = dict(median=statistics.median(ratios), min=min(ratios),
                                     max=max(ratios))
    out["linear"] = threads_linear(net, cells)
    print(json.dumps(out, default=float))


def _busy():
    """CPU seconds all processes spent busy since boot (``/proc/stat``)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    return (sum(v) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")


def _self_cpu():
    t = os.times()
    return t.user + t.system


def threads_linear(net, cells, rounds=15):
    """ns per cell of factor, of its cell part (the channel eliminations) and of one
    solve, serial and threaded works of the same plan interleaved, medians."""
    sysm, plan, W, act, Jd = _wet_jacobian(net, cells, "sparse")
    WT = linalg.make_work(plan, threads=True)
    b = np.ones(sysm.n_p)
    x = np.zeros(sysm.n_p)
    calls = {}
    for name, w in (("off", W), ("on", WT)):
        cell = linalg._channels_par if name == "on" else linalg._channels
        calls[name] = {"factor": lambda w=w: linalg.factor(plan, w, Jd, act, 1e-3),
                       "cells": lambda w=w, cell=cell: cell(plan, w, Jd, act),
                       "solve": lambda w=w: linalg.solve(plan, w, Jd, b, x, act)}
    t = {n: {k: [] for k in calls[n]} for n in calls}
    for name in calls:
        for fn in calls[name].values():
            fn()
    for _ in range(rounds):
        for k in ("factor", "cells", "solve"):
            for name in ("off", "on"):
                t[name][k].append(_t(calls[name][k]))
    out = {n: {k: 1e9 * statistics.median(v) / sysm.n_cells for k, v in t[n].items()}
           for n in t}
    out["speedup"] = {k: out["off"][k] / out["on"][k] for k in out["off"]}
    return out


def part_threads(args):
    """``Options.threads`` off against on: per point its own process (a fresh heap),
    whole runs in alternated pairs and the linear solve alone."""
    out = []
    for topo, size in THREAD_POINTS:
        cmd = [sys.executable, __file__, "--threads-one", topo, str(size), str(args.cells[-1]),
               str(args.rounds), "--t-end", str(args.t_end)]
        o = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
        if o.returncode:
            print(f"{topo} {size}: FAILED\n{o.stderr[-800:]}", flush=True)
            out.append(dict(topology=topo, size=size, error=o.stderr[-800:]))
            continue
        r = json.loads(o.stdout.strip().splitlines()[-1])
        out.append(r)
        lin = r["linear"]
        sp = r["speedup_wall_pairs"]
        print(f"{topo:7s} {r['channels']:6d} ch x {r['cells_per_channel']}: whole call "
              f"{r['wall_off']:.2f} s off, {r['wall_on']:.2f} s on -> x{r['speedup_wall']:.2f} "
              f"(pairs {sp['min']:.2f}-{sp['max']:.2f}); ns/cell/it {r['ns_per_cell_iter_off']:.0f}"
              f" -> {r['ns_per_cell_iter_on']:.0f}; linear ns/cell factor "
              f"{lin['off']['factor']:.1f} -> {lin['on']['factor']:.1f}, cells "
              f"{lin['off']['cells']:.1f} -> {lin['on']['cells']:.1f}, solve "
              f"{lin['off']['solve']:.1f} -> {lin['on']['solve']:.1f}; identical "
              f"{r['identical']}, {r['threading_layer']} x{r['threads']}; other processes "
              f"kept {r['other_cores_mean']:.2f} cores busy", flush=True)
    return out


def splu_compare(net, cells):
    """Factor + solve of one Schur complement: compiled sparse LU against SuperLU."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    sysm, plan, W, act, Jd = _wet_jacobian(net, cells, "sparse")
    linalg._channels(plan, W, Jd, act)
    linalg._schur_values(plan, W, Jd, act)
    S = sp.csc_matrix((W.sv.copy(), (plan.s_row, plan.s_col)),
                      shape=(plan.n_nodes, plan.n_nodes))
    b = np.ones(plan.n_nodes)

    def ours():
        linalg._sparse_values(plan, W, 1e-3)
        linalg._sparse_lu(plan.lu_ptr, plan.lu_col, plan.lu_diag, W.lu, W.wv, plan.piv_tol)
        x = b.copy()
        linalg._sparse_solve(plan.lu_ptr, plan.lu_col, plan.lu_diag, W.lu, x)

    def superlu():
        splu(S, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
             options=dict(SymmetricMode=True)).solve(b)

    out = {}
    for name, fn in (("compiled_us", ours), ("superlu_us", superlu)):
        fn()
        n_rep = 1 + int(2e-2 / max(_t(fn), 1e-6))
        out[name] = 1e6 * statistics.median(_t(fn) for _ in range(min(n_rep, 200)))
    return out


def _t(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def run_all(args):
    path = RESULTS / "topology_scaling.json"
    base = json.loads(path.read_text()) if (path.exists() and args.resume) else {}
    base.pop("environment", None)
    rows = base.pop("rows", [])
    done = {(r["topology"], r["size"], r["cells_per_channel"], r["method"]) for r in rows}
    points = []                       # smallest sizes of every topology first
    for level in range(2 if args.quick else 5):
        for topo, (builder, sizes) in TOPOLOGIES.items():
            if level < len(sizes):
                size = sizes[level]
                big = TOPOLOGIES[topo][0] is not binary_tree and level == 3 or \
                    TOPOLOGIES[topo][0] is binary_tree and level == 4
                for cells in (args.largest_cells if big else args.cells):
                    for method in ("sparse", "band"):
                        points.append((topo, size, cells, method))
    for topo, size, cells, method in points:
        key = (topo, size, cells, method)
        if key in done:
            continue
        if method == "band":
            entries, work = band_size(topo, size)
            if entries > args.band_cap or work > args.band_work_cap:
                rows.append(dict(topology=topo, size=size,
                                 cells_per_channel=cells, method=method,
                                 skipped=f"band storage {entries:.1e} entries, "
                                 f"{work:.1e} multiply-adds per factorisation"))
                write("topology_scaling", dict(base, t_end=args.t_end, rtol=1e-3, rows=rows))
                continue
        cmd = [sys.executable, __file__, "--one", topo, str(size), str(cells),
               method, "--t-end", str(args.t_end)]
        if cells == min(args.cells) and method == "sparse":
            cmd.append("--steady")
        t0 = time.perf_counter()
        try:
            o = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            rows.append(dict(topology=topo, size=size, cells_per_channel=cells,
                             method=method, error=f"timeout {args.timeout} s"))
            print(f"{topo} {size} {cells} {method}: timeout", flush=True)
            continue
        if o.returncode:
            rows.append(dict(topology=topo, size=size, cells_per_channel=cells,
                             method=method, error=o.stderr[-800:]))
            print(f"{topo} {size} {cells} {method}: FAILED\n{o.stderr[-800:]}",
                  flush=True)
        else:
            r = json.loads(o.stdout.strip().splitlines()[-1])
            rows.append(r)
            print(f"{topo:7s} {r['channels']:6d} ch x {cells:2d} {method:6s}: "
                  f"wall {r['wall']:7.2f} s solve {r['solve']:7.2f} s steps "
                  f"{r['steps']:4d} newton {r['newton']:4d} -> "
                  f"{r['ns_per_cell_iter']:6.0f} ns/cell/it, traced "
                  f"{r['traced_peak_MB']:7.1f} MB, plan {r['plan_s']:.2f} s"
                  + (f", steady {1e3 * r['steady_s']:.0f} ms" if "steady_s" in r
                     else "") + f"  [{time.perf_counter() - t0:.0f} s]",
                  flush=True)
        write("topology_scaling", dict(base, t_end=args.t_end, rtol=1e-3, rows=rows))
    return rows


def band_size(topo, size):
    """Storage (entries) and multiply-adds of one band factorisation."""
    from peelnet.discretise import discretise

    plan = linalg.make_plan_for(discretise(build(topo, size), 1), method="band")
    return (plan.n_nodes * (2 * plan.kl + plan.ku + 1),
            plan.n_nodes * plan.kl * (plan.kl + plan.ku + 1))


def plot(rows, linear=()):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(17, 4.2))
    axes = list(fig.subplots(1, 4))
    lin_ax = axes.pop(1)
    for topo, col in {"ladder": "C0", "lattice": "C1", "tree": "C2"}.items():
        for method, ls in (("sparse", "-"), ("band", "--")):
            for cells, mk in ((8, "o"), (32, "s")):
                sel = sorted((r for r in linear if r["topology"] == topo and method in r
                              and r["cells_per_channel"] == cells), key=lambda r: r["channels"])
                if sel:
                    lin_ax.loglog([r["channels"] for r in sel],
                                  [r[method]["factor"] + r[method]["solve"] for r in sel],
                                  mk + ls, color=col, ms=4,
                                  label=f"{topo} {method} {cells} cells")
    lin_ax.set_xlabel("peeling channels")
    lin_ax.set_ylabel("factor + solve, ns per cell")
    lin_ax.set_title("node solve alone, interleaved (median of 5)", fontsize=9)
    lin_ax.grid(True, which="both", alpha=0.3)
    lin_ax.legend(fontsize=6, ncol=2)
    colours = {"ladder": "C0", "lattice": "C1", "tree": "C2"}
    ok = [r for r in rows if "ns_per_cell_iter" in r]
    for topo, col in colours.items():
        for method, ls in (("sparse", "-"), ("band", "--")):
            for cells, mk in ((8, "o"), (32, "s")):
                sel = sorted((r for r in ok if r["topology"] == topo and r["method"] == method
                              and r["cells_per_channel"] == cells), key=lambda r: r["channels"])
                if not sel:
                    continue
                n = [r["channels"] for r in sel]
                lab = f"{topo} {method} {cells} cells"
                axes[0].loglog(n, [r["ns_per_cell_iter"] for r in sel], mk + ls, color=col,
                               label=lab, ms=4)
                axes[1].loglog(n, [r["traced_peak_MB"] for r in sel], mk + ls, color=col,
                               ms=4)
                st = [r for r in sel if "steady_s" in r]
                if st and method == "sparse":
                    axes[2].loglog([r["channels"] for r in st], [r["steady_s"] for r in st],
                                   mk + "-", color=col, label=topo, ms=4)
    axes[0].axhline(100, color="grey", lw=0.6, ls=":")
    axes[0].set_ylabel("ns per cell per Newton iteration")
    axes[1].set_ylabel("traced peak memory of a run (MB)")
    axes[2].set_ylabel("steady solve (s)")
    axes[2].axhline(1.0, color="grey", lw=0.6, ls=":")
    for ax in axes:
        ax.set_xlabel("peeling channels")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=6, ncol=2)
    axes[2].legend(fontsize=7)
    axes[0].set_title("whole run: sparse (solid) vs band (dashed), one run each", fontsize=9)
    axes[1].set_title("memory (8 o / 32 s cells per channel)", fontsize=9)
    axes[2].set_title("pn.steady", fontsize=9)
    fig.tight_layout()
    fig.savefig(RESULTS / "topology_scaling.png", dpi=120)


def table(rows) -> str:
    """The markdown table of the README: per topology, size and cells, the sparse and
    band node solvers side by side."""
    by = {}
    for r in rows:
        by.setdefault((r["topology"], r["size"], r["cells_per_channel"]), {})[r["method"]] = r
    out = ["| network | channels | cells/ch | ns/cell/it sparse (band) | node solve share "
           "sparse (band) | steps / Newton | traced peak MB | steady ms |",
           "|---|---|---|---|---|---|---|---|"]
    order = {t: i for i, t in enumerate(TOPOLOGIES)}
    for (topo, size, cells), d in sorted(by.items(), key=lambda kv: (order[kv[0][0]],
                                                                      kv[0][1], kv[0][2])):
        s, b = d.get("sparse", {}), d.get("band", {})
        if "ns_per_cell_iter" not in s:
            why = s.get("error", "").strip().splitlines()[-1:] or ["not run"]
            out.append(f"| {topo} | {build_channels(topo, size)} | {cells} | failed: "
                       f"{why[0][:90]} | | | | |")
            continue

        def band(key, fmt):
            if key(b) is None:
                return " (skipped)" if "skipped" in b else " (failed)" if "error" in b \
                    else ""
            return f" ({fmt.format(key(b))})"

        ns = lambda r: r.get("ns_per_cell_iter")  # noqa: E731
        sh = lambda r: 100 * r["linear"]["share_of_solve"] if "linear" in r else None  # noqa
        st = f"{1e3 * s['steady_s']:.0f}" if "steady_s" in s else ""
        if "steady_error" in s:
            st += f" (tol {s['steady_tol']:g})"
        out.append(f"| {topo} | {s['channels']} | {cells} | {ns(s):.0f}{band(ns, '{:.0f}')} | "
                   f"{sh(s):.0f}%{band(sh, '{:.0f}%')} | {s['steps']} / {s['newton']} | "
                   f"{s['traced_peak_MB']:.0f} | {st} |")
    return "\n".join(out)


def build_channels(topo, size):
    return {"ladder": size, "lattice": 2 * size * (size - 1) + 2,
            "tree": 2 ** size - 1}[topo]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--part", choices=["runs", "linear", "paired", "threads"], default="runs",
                    help="runs: the filling runs and steady; linear: the node solve alone, "
                         "sparse and band interleaved; paired: whole runs at 10^4 x 32, "
                         "sparse and band alternated; threads: Options.threads off against "
                         "on, whole runs in --rounds alternated pairs at 10^3 and 10^4 "
                         "channels x the last --cells, and the linear solve alone (all "
                         "added to the same JSON)")
    ap.add_argument("--rounds", type=int, default=2, help="alternated pairs (paired, threads)")
    ap.add_argument("--key", default="threads",
                    help="JSON key of --part threads (e.g. one per OMP_WAIT_POLICY)")
    ap.add_argument("--cells", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--largest-cells", type=int, nargs="+", default=[8],
                    help="cells per channel at ~3 x 10^4 channels")
    ap.add_argument("--t-end", type=float, default=0.02)
    ap.add_argument("--band-cap", type=float, default=2e7)
    ap.add_argument("--band-work-cap", type=float, default=3e8)
    ap.add_argument("--timeout", type=float, default=900)
    ap.add_argument("--resume", action="store_true", help="keep the rows already written")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--one", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--threads-one", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--steady", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        topo, size, cells, method = args.one
        return one(topo, int(size), int(cells), method, args.t_end, args.steady)
    if args.threads_one:
        topo, size, cells, pairs = args.threads_one
        return threads_one(topo, int(size), int(cells), int(pairs), args.t_end)
    if args.part == "threads":
        # its own environment; the file's (that of the runs and linear parts) kept
        from _common import _default, environment

        path = RESULTS / "topology_scaling.json"
        points = part_threads(args)
        data = json.loads(path.read_text())
        env = {k: os.environ[k] for k in ("OMP_WAIT_POLICY", "NUMBA_THREADING_LAYER",
                                          "NUMBA_NUM_THREADS") if k in os.environ}
        data[args.key] = dict(environment=dict(environment(), **env), t_end=args.t_end,
                              rtol=1e-3, pairs=args.rounds, cells_per_channel=args.cells[-1],
                              command=" ".join([Path(sys.argv[0]).name] + sys.argv[1:]),
                              points=points)
        path.write_text(json.dumps(data, indent=1, default=_default))
        return
    if args.part in ("linear", "paired"):
        path = RESULTS / "topology_scaling.json"
        data = json.loads(path.read_text())
        data.pop("environment", None)
        data[args.part] = globals()[f"part_{args.part}"](args)
        write("topology_scaling", data)
        return
    if not args.plot_only:
        run_all(args)
    data = json.loads((RESULTS / "topology_scaling.json").read_text())
    rows = data["rows"]
    plot(rows, data.get("linear", ()))
    print(table(rows))
    print(f"wrote {RESULTS / 'topology_scaling.json'}")
    print(footer())


if __name__ == "__main__":
    main()
