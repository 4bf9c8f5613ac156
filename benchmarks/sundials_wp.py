"""Work-precision: SUNDIALS (CVODE, IDA) peers against peelnet, in one process.

Two problems, the same finite-volume discretisation for every solver:

* **single channel** (issue 13): dry full-law channel, L = 50 mm, r = 0.25 mm,
  a = 2.11 mm^2/MPa, water, 30 kPa inlet step at t = 0, sealed end, contact gap 1e-13 m,
  run until the exact front is at 0.8 L. Error: L1 of the cell pressures against cell
  averages of the similarity solution, relative to ``p0 * front``. Cells 16..512 and
  several rtols per solver.
* **120-channel array** (``networks/array120.toml``, 32 cells per channel, fill to
  0.5 s): a DAE (cells store, manifold junctions do not). Errors: max relative error of
  the channel end flows at t = 0.1, 0.15, 0.2, 0.3, 0.5 s against a tight reference (IDA
  with the structured direct solve at rtol 1e-10 (``--quick``: 1e-9), checked against
  peelnet bdf at rtol 1e-8 (1e-7): same discretisation), and of the front arrival times (peers: root functions
  ``p(last cell) = 0.03 p0`` against the same tight IDA run; peelnet: its
  ``front_reached`` events against its own tight run -- the two definitions differ by a
  fixed offset, reported).

Solvers (``benchmarks/sundials.py``): CVODE and IDA, each with numba ``cfunc`` callbacks
through ctypes ("C") and through scikit-sundae's Python callbacks ("py"); for the array
several linear solvers; peelnet ``simulate`` (whole call) with its default 101 saved
times and with the final state only (array: the five check times only); scipy LSODA
(``peers.py``) with ``--lsoda`` or in the full run. Every solver is warmed up first
(compile and cache load timed apart), then timed as a whole call (set-up included),
solvers interleaved, median of ``--repeat`` runs. Time at equal error: log-log
interpolation along each solver's Pareto front (``_common.time_at_error``).

    python benchmarks/sundials_wp.py --quick     # ~2 minutes
    python benchmarks/sundials_wp.py             # full sweep

Writes ``benchmarks/results/sundials_wp.json`` and ``sundials_wp.png``.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
from pathlib import Path

# One thread for every BLAS / OpenMP user (scipy's OpenBLAS under LSODA's LINPACK,
# SuperLU_MT's OpenBLAS and OpenMP): all solvers here are single-threaded, and on a
# shared 2-core machine a threaded OpenBLAS made LSODA's band solves ~10x slower.
THREADS = {k: os.environ.setdefault(k, "1") for k in ("OPENBLAS_NUM_THREADS",
                                                       "OMP_NUM_THREADS", "MKL_NUM_THREADS")}

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
SCENE = HERE.parent / "networks" / "array120.toml"


def _reexec_with_commit(rev, argv):
    """Run this script again with peelnet exported from commit ``rev`` (``git archive``:
    a working tree that is mid-edit stays out of it). The export goes to a fixed folder
    per commit, so numba's cache (keyed on the source paths) is reused by later runs."""
    import tempfile

    root = HERE.parent
    full = subprocess.run(["git", "rev-parse", rev], cwd=root, capture_output=True,
                          text=True, check=True).stdout.strip()
    d = Path(tempfile.gettempdir()) / f"peelnet-export-{full[:12]}"
    if not (d / "peelnet" / "__init__.py").exists():
        d.mkdir(parents=True, exist_ok=True)
        arch = subprocess.run(["git", "archive", full, "peelnet"], cwd=root,
                              capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(d)], input=arch, check=True)
    env = dict(os.environ, PYTHONPATH=str(d) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               SUNDIALS_WP_PEELNET_COMMIT=full)
    return subprocess.run([sys.executable, __file__, *argv], env=env).returncode


def _peelnet_commit_arg(argv):
    for i, a in enumerate(argv):
        if a.startswith("--peelnet-commit"):
            if "=" in a:
                return a.split("=", 1)[1], argv[:i] + argv[i + 1:]
            return argv[i + 1], argv[:i] + argv[i + 2:]
    return None, argv


if __name__ == "__main__" and not os.environ.get("SUNDIALS_WP_PEELNET_COMMIT"):
    _rev, _rest = _peelnet_commit_arg(sys.argv[1:])
    if _rev is not None:                  # before anything imports peelnet
        sys.exit(_reexec_with_commit(_rev, _rest))

T_IMPORT0 = time.perf_counter()
import sundials as S  # noqa: E402
T_IMPORT = time.perf_counter() - T_IMPORT0

import peelnet as pn  # noqa: E402
from peelnet.reference import Similarity  # noqa: E402

from _common import CHANNEL, RESULTS, channel_case, footer, time_at_error, write  # noqa: E402

L, R, A, MU, P0, CONTACT = (CHANNEL[k] for k in ("L", "r", "a", "mu", "p0", "contact_gap"))
T_CHECK = np.array([0.1, 0.15, 0.2, 0.3, 0.5])
T_ARRAY = 0.5
PEELNET = ("peelnet (default saves)", "peelnet (final state)")


def load():
    return list(os.getloadavg())


# ======================================================================================
# single channel
# ======================================================================================
class ChannelCase:
    def __init__(self):
        self.ref = Similarity(P0, R, A, MU)
        self.t_end = float((0.8 * L / self.ref.eta_f) ** 2)
        self._exact = {}

    def l1(self, p, n):
        if n not in self._exact:
            edges = np.linspace(0.0, L, n + 1)
            self._exact[n] = self.ref.cell_average(edges, self.t_end, sub=32)
        return float(np.sum(np.abs(p - self._exact[n])) * (L / n) /
                     (P0 * self.ref.front(self.t_end)))

    def network(self):
        return channel_case()[0]

    def runners(self, lsoda, quick=False):
        t_end = self.t_end
        t_out = [0.5 * t_end, t_end]   # the same output times for C and py: one trajectory
        net = self.network()

        def sun(kind, binding):
            def run(n, rtol):
                ch = S.Channel(n, L, R, A, MU, P0, CONTACT)
                if kind == "cvode":
                    Y, st = ch.cvode(t_end, rtol, binding, t_out=t_out)
                    return Y[-1], st
                if kind == "cvodeV":
                    Z, st = ch.cvode_volumes(t_end, rtol, t_out=t_out)
                    return ch.pressures(Z[-1]), dict(st, mass_balance=ch.mass_balance(Z[-1]))
                Z, st = ch.ida(t_end, rtol, binding, t_out=t_out)
                st = dict(st, mass_balance=ch.mass_balance(Z[-1]))
                return ch.pressures(Z[-1]), st
            return run

        def peel(save_at):
            def run(n, rtol):
                res = pn.simulate(net, t_end, cells=n, rtol=rtol, save_at=save_at, fields=True)
                st = res.stats
                return res.pressure("c")[-1], dict(
                    steps=st["steps"], rhs_evals=st["residuals"], jac_evals=st["jacobians"],
                    lin_setups=st["factorisations"], newton_iters=st["newton_iterations"],
                    rejected=st["rejected"], solve_time=st["solve_time"])
            return run

        out = {"CVODE C (band)": sun("cvode", "C"), "CVODE py (band)": sun("cvode", "py"),
               "IDA C (band)": sun("ida", "C"), "IDA py (band)": sun("ida", "py"),
               PEELNET[0]: peel(None), PEELNET[1]: peel([t_end])}
        if not quick:
            out["CVODE C (band, conservative V form)"] = sun("cvodeV", "C")
        if lsoda:
            from peers import ChannelODE, solve_peer

            def lsoda_run(n, rtol):
                ode = ChannelODE(n, L, R, A, MU, P0, CONTACT)
                p, _, st = solve_peer(ode, t_end, "LSODA", rtol, rtol * P0)
                return p, dict(rhs_evals=st["nfev"], jac_evals=st["njev"], steps=None)
            out["scipy LSODA (banded, compiled)"] = lsoda_run
        return out


def sweep(runners, configs, error, repeat, time_limit, log):
    """Interleaved timing of every runner over ``configs`` [(cells, rtol)] (every runner
    was called once before: compile and cache load are not in these times). A runner
    whose run took longer than ``time_limit`` is not run on larger configurations; a
    failing run is recorded as such."""
    rows = []
    slow = {}
    for cfg in configs:
        active = {k: f for k, f in runners.items() if not (k in slow and cfg[0] >= slow[k])}
        results = {}
        walls = {k: [] for k in active}
        for _ in range(repeat):
            for name, f in active.items():
                if isinstance(results.get(name), Exception):
                    continue
                t0 = time.perf_counter()
                try:
                    results[name] = f(*cfg)
                except Exception as e:           # noqa: BLE001 -- a failing solver is a result
                    results[name] = e
                    continue
                walls[name].append(time.perf_counter() - t0)
                if walls[name][-1] > time_limit:
                    slow[name] = cfg[0]
        ld = load()
        done = []
        for name in active:
            r = results[name]
            if isinstance(r, Exception):
                rows.append(dict(solver=name, cells=cfg[0], rtol=cfg[1], failed=repr(r)[:300]))
                log(f"  {name} n={cfg[0]} rtol={cfg[1]:.0e}: FAILED {r!r}"[:170])
                continue
            out, st = r
            err = error(out, cfg)
            wall = float(np.median(walls[name]))
            rows.append(dict(solver=name, cells=cfg[0], rtol=cfg[1], wall=wall,
                             walls=walls[name], load=ld, **err, **st))
            done.append(rows[-1])
        log(f"n={cfg[0]:4d} rtol={cfg[1]:.0e}: " + "  ".join(
            f"{r['solver']}: {r['wall'] * 1e3:.1f} ms {list(error_keys(r).values())[0]:.1e}"
            for r in done))
    return rows


def first_calls(runners, cfg, log):
    """Call every runner once (compile, cache load, first allocations); times apart."""
    first = {}
    for name, f in runners.items():
        t0 = time.perf_counter()
        try:
            f(*cfg)
        except Exception as e:                   # noqa: BLE001
            log(f"  first call of {name} failed: {e!r}"[:170])
        first[name] = time.perf_counter() - t0
    return first


def error_keys(row):
    return {k: row[k] for k in ("l1", "flow_err", "arrival_err") if k in row}


def steps_from_c_twin(rows):
    """The scikit-sundae runs follow the very trajectory of their C twin (same library,
    options, kernels and output times; checked: equal right-hand-side and Jacobian
    counts): take steps and linear-solver set-ups from it."""
    idx = {(r["solver"], r["cells"], r["rtol"]): r for r in rows if "wall" in r}
    for r in rows:
        if " py " not in r["solver"] or "wall" not in r:
            continue
        twin = idx.get((r["solver"].replace(" py ", " C "), r["cells"], r["rtol"]))
        if twin is None:
            continue
        same = (twin["rhs_evals"] == r["rhs_evals"] and twin["jac_evals"] == r["jac_evals"])
        r["same_trajectory_as_C"] = bool(same)
        if same:
            for k in ("steps", "lin_setups", "newton_iters"):
                if twin.get(k) is not None:
                    r[k] = twin[k]


def at_error(rows, key, targets):
    solvers = sorted({r["solver"] for r in rows})
    return {str(t): {s: time_at_error([r[key] for r in rows if r["solver"] == s and key in r],
                                      [r["wall"] for r in rows if r["solver"] == s and key in r],
                                      t)
                     for s in solvers} for t in targets}


def upper_bounds(rows, key, targets):
    """Per target, the solvers whose fastest run already meets it: their time at the
    target is that run's, an upper bound (the sweep did not reach the target from above
    for them)."""
    out = {}
    for t in targets:
        out[str(t)] = []
        for s in sorted({r["solver"] for r in rows}):
            mine = [r for r in rows if r["solver"] == s and key in r and "wall" in r]
            if mine and min(mine, key=lambda r: r["wall"])[key] <= t:
                out[str(t)].append(s)
    return out


def per_step(rows, cells, rtol):
    out = {}
    for r in rows:
        if r["cells"] == cells and r["rtol"] == rtol and "wall" in r and r.get("steps"):
            out[r["solver"]] = dict(
                us_per_step=1e6 * r["wall"] / r["steps"], steps=r["steps"],
                rhs_per_step=r["rhs_evals"] / r["steps"] if r.get("rhs_evals") else None,
                jac_evals=r.get("jac_evals"), lin_setups=r.get("lin_setups"),
                wall_ms=1e3 * r["wall"])
    return out


def part_channel(args, log):
    case = ChannelCase()
    runners = case.runners(args.lsoda or not args.quick, args.quick)
    if args.quick:
        cells, rtols = [16, 24, 32, 64, 128, 256], [1e-3, 1e-4, 1e-5]
    else:
        # from 16 cells: at 32 peelnet is already below L1 = 1e-3, so its time at 1e-3
        # was that of its fastest run, an upper bound (``upper_bounds``)
        cells = [16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512]
        rtols = [1e-3, 1e-4, 1e-5, 1e-6]
    configs = [(n, r) for n in cells for r in rtols]
    if args.quick:
        configs.append((512, 1e-4))          # for the per-step costs at 512 cells
    # first calls (compile or cache load of every kernel, sksundae set-up): timed apart
    first = first_calls(runners, (16, 1e-3), log)
    log(f"single channel: t_end = {case.t_end:.4f} s (front at 0.8 L); first calls: " +
        ", ".join(f"{k} {v:.2f} s" for k, v in first.items()))
    rows = sweep(runners, configs, lambda p, cfg: dict(l1=case.l1(p, cfg[0])),
                 args.repeat, args.time_limit, log)
    steps_from_c_twin(rows)
    at = at_error([r for r in rows if "wall" in r], "l1", (1e-3, 2e-4))
    steps = {f"{n} cells, rtol {rt:.0e}": per_step(rows, n, rt)
             for n in (64, 512) for rt in ((1e-4,) if args.quick else (1e-4, 1e-6))}
    return dict(t_end=case.t_end, first_call_s=first, rows=rows, time_at_l1=at,
                time_at_l1_upper_bound=upper_bounds(rows, "l1", (1e-3, 2e-4)),
                per_step=steps,
                setup=dict(L=L, r=R, a=A, mu=MU, p0=P0, contact_gap=CONTACT))


# ======================================================================================
# 120-channel array
# ======================================================================================
def arrivals_peelnet(res, net):
    return np.array([res.events.first("front_reached", net.ends(c)[1]) for c in net.channels])


def flows_peelnet(res, net):
    k = [int(np.argmin(np.abs(res.t - t))) for t in T_CHECK]
    if np.max(np.abs(res.t[k] - T_CHECK)) > 1e-9:
        raise RuntimeError("check times not saved")
    return np.array([res.flow(c, "end")[k] for c in net.channels]).T


def part_array(args, log):
    net = pn.load_scene(SCENE).network
    rt_ida, rt_pn = (1e-9, 1e-7) if args.quick else (1e-10, 1e-8)
    t0 = time.perf_counter()
    ref_p = S.Net(net, 32, "ida", "schur")
    Yr, a_ref, st_ref = ref_p.solve(T_CHECK, rt_ida, "C")
    t_ref = time.perf_counter() - t0
    q_ref = np.array([ref_p.end_flows(y) for y in Yr])
    qs = float(np.abs(q_ref).max())
    t0 = time.perf_counter()
    res = pn.simulate(net, T_ARRAY, cells=32, rtol=rt_pn, method="bdf", save_at=T_CHECK,
                      fields=False)
    t_pref = time.perf_counter() - t0
    q_pn = flows_peelnet(res, net)
    a_pn = arrivals_peelnet(res, net)
    refs = dict(
        ida_reference=dict(rtol=rt_ida, wall=t_ref, steps=st_ref["steps"]),
        peelnet_reference=dict(rtol=rt_pn, method="bdf", wall=t_pref,
                               steps=res.stats["steps"]),
        flows_peelnet_tight_vs_ida_tight=float(np.abs(q_pn - q_ref).max() / qs),
        arrival_definition_offset=dict(
            mean_s=float(np.nanmean(a_pn - a_ref)),
            max_abs_rel=float(np.nanmax(np.abs(a_pn - a_ref)) / np.nanmax(a_ref))),
        arrival_range_s=[float(np.nanmin(a_ref)), float(np.nanmax(a_ref))])
    log(f"array references: IDA rtol {rt_ida:.0e} {t_ref:.1f} s, peelnet bdf rtol {rt_pn:.0e} "
        f"{t_pref:.1f} s;"
        f" their flows differ by {refs['flows_peelnet_tight_vs_ida_tight']:.1e} (relative)")

    def errs(out, cfg, peel=False):
        q, arr = out
        e = dict(flow_err=float(np.abs(q - q_ref).max() / qs))
        if arr is not None:
            ar = a_pn if peel else a_ref
            e["arrival_err"] = float(np.nanmax(np.abs(arr - ar)) / np.nanmax(ar))
            e["arrivals_missing"] = int(np.isnan(arr).sum())
        return e

    def sun(mode, lin, binding, roots=True):
        def run(_, rtol):
            P = S.Net(net, 32, mode, lin)
            Y, arr, st = P.solve(T_CHECK, rtol, binding, roots=roots)
            q = np.array([P.end_flows(y) for y in Y])
            return ("sun", q, arr), dict(st, ordering=P.ordering, bandwidth=P.bandwidth)
        return run

    def peel(save_at):
        def run(_, rtol):
            r = pn.simulate(net, T_ARRAY, cells=32, rtol=rtol, save_at=save_at, fields=False)
            st = r.stats
            return ("peel", flows_peelnet(r, net), arrivals_peelnet(r, net)), dict(
                steps=st["steps"], rhs_evals=st["residuals"], jac_evals=st["jacobians"],
                lin_setups=st["factorisations"], newton_iters=st["newton_iterations"],
                rejected=st["rejected"], solve_time=st["solve_time"])
        return run

    runners = {
        "IDA C (structured direct solve, custom SUNLinearSolver)": sun("ida", "schur", "C"),
        "IDA py (SuperLU_MT)": sun("ida", "sparse", "py"),
        "CVODE C (SuperLU_MT)": sun("cvode", "sparse", "C"),
        "CVODE py (SuperLU_MT)": sun("cvode", "sparse", "py"),
        PEELNET[0]: peel(None),
        "peelnet (5 check times saved)": peel(T_CHECK),
    }
    if not args.quick:
        runners.update({
            "IDA C (SuperLU_MT)": sun("ida", "sparse", "C"),
            "IDA C (SPGMR + structured preconditioner)": sun("ida", "spgmr-schur", "C"),
            "IDA py (SPGMR + structured preconditioner)": sun("ida", "gmres-schur", "py"),
            "IDA C (band, renumbered)": sun("ida", "band", "C"),
            "CVODE C (band, renumbered)": sun("cvode", "band", "C"),
        })
    if args.lsoda or not args.quick:
        from peers import NetworkODE, solve_network_peer

        def lsoda(_, rtol):
            ode = NetworkODE(net, 32)
            sol, _, st = solve_network_peer(ode, T_ARRAY, T_CHECK, "LSODA", rtol, rtol * P0)
            q = np.array([ode.end_flows(sol.y[:, k], net.channels)
                          for k in range(T_CHECK.size)])
            return ("lsoda", q, None), dict(rhs_evals=st["nfev"], jac_evals=st["njev"],
                                            steps=None)
        runners["scipy LSODA (banded, compiled)"] = lsoda
    rtols = [1e-4, 1e-5] if args.quick else [1e-3, 1e-4, 1e-5, 1e-6]
    repeat = min(args.repeat, 3) if args.quick else args.repeat
    first = first_calls(runners, (32, 1e-3), log)
    log("array first calls: " + ", ".join(f"{k} {v:.2f} s" for k, v in first.items()))
    rows = sweep(runners, [(32, r) for r in rtols],
                 lambda out, cfg: errs(out[1:], cfg, peel=out[0] == "peel"), repeat,
                 args.time_limit * 10, log)
    steps_from_c_twin(rows)
    at_f = at_error(rows, "flow_err", (1e-3, 1e-4))
    at_a = at_error(rows, "arrival_err", (1e-4, 1e-5))

    # what an IDA core would pay for events and boundary jumps (best C configuration)
    P = S.Net(net, 32, "ida", "schur")
    extra = {}
    walls = {True: [], False: []}
    for _ in range(2 if args.quick else repeat + 2):
        for roots in (True, False):
            t0 = time.perf_counter()
            P.solve(T_CHECK, 1e-4, "C", roots=roots)
            walls[roots].append(time.perf_counter() - t0)
    extra["root_finding"] = dict(
        n_roots=int(P.rslot.size), wall_with=float(np.median(walls[True])),
        wall_without=float(np.median(walls[False])),
        overhead=float(np.median(walls[True]) / np.median(walls[False]) - 1.0))
    p_in = float(P.pd[0])

    def jump():
        P.pd[0] = 0.5 * p_in

    def same():
        P.pd[0] = p_in

    rein = {}
    for label, change in (("restart, no change", same), ("inlet 30 -> 15 kPa", jump)):
        ws, st = [], None
        for _ in range(2 if args.quick else repeat):
            P.pd[0] = p_in
            t0 = time.perf_counter()
            _, _, st = P.solve(T_CHECK, 1e-4, "C", breaks=[(0.25, change)])
            ws.append(time.perf_counter() - t0)
        P.pd[0] = p_in
        rein[label] = dict(wall=float(np.median(ws)), steps=st["steps"],
                           steps_after=st["steps"] - st["reinit"][0]["steps_before"],
                           **{k: v for k, v in st["reinit"][0].items() if k != "steps_before"})
    _, _, st0 = P.solve(T_CHECK, 1e-4, "C")
    rein["no restart"] = dict(steps=st0["steps"], calc_ic_s_at_t0=st0["calc_ic_time"],
                              calc_ic_res_evals_at_t0=st0["calc_ic_res_evals"])
    extra["reinit_at_boundary_jump"] = rein
    return dict(first_call_s=first, references=refs, rows=rows, time_at_flow_err=at_f,
                time_at_arrival_err=at_a, ida_core_costs=extra,
                setup=dict(scene=str(SCENE.relative_to(HERE.parent)), cells=32, t_end=T_ARRAY,
                           t_check=T_CHECK, front_rel=0.03))


# ======================================================================================
# reporting
# ======================================================================================
def ratio_table(at, names_ref):
    """Per target: for every solver its time and peelnet's time / its time."""
    out = {}
    for t, d in at.items():
        out[t] = {}
        for s, v in d.items():
            out[t][s] = {"time": v}
            for ref in names_ref:
                if ref in d and math.isfinite(d[ref]) and math.isfinite(v):
                    out[t][s][f"{ref} / this"] = d[ref] / v
    return out


def print_table(title, at, refs, unit=1e3, unit_name="ms"):
    print(f"\n{title}")
    targets = list(at)
    head = f"{'solver':58s}" + "".join(f"{'@ ' + t:>14s}" for t in targets)
    for ref in refs:
        head += "".join(f"{'÷ ' + ref.split('(')[1][:-1][:10] + ' @' + t:>22s}"
                        for t in targets)
    print(head)
    def key(s):
        v = at[targets[-1]].get(s, math.nan)
        return v if math.isfinite(v) else math.inf

    solvers = sorted(at[targets[0]], key=key)
    for s in solvers:
        line = f"{s:58s}" + "".join(
            f"{at[t][s] * unit:11.2f} {unit_name}" if math.isfinite(at[t][s]) else f"{'-':>14s}"
            for t in targets)
        for ref in refs:
            for t in targets:
                a, b = at[t].get(ref, math.nan), at[t][s]
                line += (f"{a / b:21.2f}x" if math.isfinite(a) and math.isfinite(b)
                         else f"{'-':>22s}")
        print(line)


def plot(data, name="sundials_wp"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    panels = [("channel", "l1", "L1 error / (p0 z_f)", (1e-3, 2e-4),
               "single channel (50 mm, front to 0.8 L)"),
              ("array", "flow_err", "max channel-flow error / max flow", (1e-3, 1e-4),
               "120-channel array, 32 cells, to 0.5 s")]
    for ax, (part, key, ylabel, targets, title) in zip(axes, panels):
        if part not in data:
            continue
        rows = [r for r in data[part]["rows"] if "wall" in r and key in r]
        for i, s in enumerate(sorted({r["solver"] for r in rows})):
            sel = sorted([r for r in rows if r["solver"] == s], key=lambda r: r["wall"])
            t = np.array([r["wall"] for r in sel])
            e = np.array([r[key] for r in sel])
            front = np.minimum.accumulate(e)
            keep = np.r_[True, front[1:] < front[:-1]]
            style = "--" if s.startswith("peelnet") else ("-" if " C " in s else ":")
            mk = "os^vD<>p*hx+"[i % 12]
            line, = ax.loglog(t[keep], e[keep], style, marker=mk, ms=4, label=s)
            ax.loglog(t, e, mk, ms=2.5, alpha=0.35, color=line.get_color())
        for tg in targets:
            ax.axhline(tg, color="grey", lw=0.6)
        ax.set_xlabel("wall time of the whole call (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6.5)
    fig.suptitle("Work-precision, SUNDIALS 7.9 peers and peelnet (Pareto fronts; faint: all "
                 "runs; solid C callbacks, dotted scikit-sundae Python callbacks, dashed "
                 "peelnet)", fontsize=9)
    fig.tight_layout()
    fig.savefig(RESULTS / f"{name}.png", dpi=120)


def cold_compile():
    """Import of benchmarks/sundials.py (all kernels and callbacks) with an empty numba
    cache, then with the cache filled (subprocesses)."""
    import tempfile

    code = f"import sys; sys.path.insert(0, {str(HERE)!r}); import sundials"
    out = []
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], env=env, check=True,
                           capture_output=True)
            out.append(time.perf_counter() - t0)
    return dict(cold_s=out[0], warm_s=out[1])


def peelnet_source():
    """Where peelnet was imported from and whether that tree had uncommitted edits."""
    src = Path(pn.__file__).resolve().parent
    info = dict(path=str(src), commit=os.environ.get("SUNDIALS_WP_PEELNET_COMMIT"))
    if info["commit"] is None:
        try:
            st = subprocess.run(["git", "status", "--porcelain", "--", str(src)], cwd=src,
                                capture_output=True, text=True).stdout
            info["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=src,
                                            capture_output=True, text=True).stdout.strip()
            info["uncommitted_changes"] = bool(st.strip())
        except OSError:
            pass
    else:
        info["uncommitted_changes"] = False
    return info


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer points (~2 minutes)")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per point (median)")
    ap.add_argument("--time-limit", type=float, default=5.0,
                    help="single-channel runs slower than this (s) stop a solver's sweep")
    ap.add_argument("--lsoda", action="store_true", help="include scipy LSODA in --quick")
    ap.add_argument("--part", choices=["channel", "array", "all"], default="all")
    ap.add_argument("--cold-compile", action="store_true",
                    help="also time a cold-cache import in a subprocess (full run: always)")
    ap.add_argument("--name", default="sundials_wp",
                    help="results/NAME.json and NAME.png (default sundials_wp)")
    ap.add_argument("--peelnet-commit", metavar="REV",
                    help="measure peelnet as committed at REV (exported with git archive), "
                         "not the working tree")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731
    data = dict(load_start=load(), uptime_start=subprocess.run(
        ["uptime"], capture_output=True, text=True).stdout.strip(), quick=args.quick,
        repeat=args.repeat, import_sundials_s=T_IMPORT, peelnet_source=peelnet_source(),
        threads=THREADS)
    if data["peelnet_source"].get("uncommitted_changes"):
        log("WARNING: peelnet is imported from a tree with uncommitted edits "
            f"({data['peelnet_source']['path']}); use --peelnet-commit HEAD to measure a "
            "commit")
    data["callback_overhead"] = S.callback_overhead(repeat=9)
    data["one_step_return_overhead"] = S.one_step_overhead()
    log(f"returning to Python after every step (CV_ONE_STEP via ctypes): "
        f"{data['one_step_return_overhead']['us_per_step']:.2f} us per step")
    log(f"scikit-sundae Python callback: {data['callback_overhead']['us_per_callback']:.2f} "
        f"us per call (fixed cost of a solve call "
        f"{data['callback_overhead']['fixed_us']:.0f} us)")
    if args.part in ("channel", "all"):
        data["channel"] = part_channel(args, log)
    if args.part in ("array", "all"):
        data["array"] = part_array(args, log)
    if args.cold_compile or not args.quick:
        data["compile"] = cold_compile()
    data["load_end"] = load()
    data["uptime_end"] = subprocess.run(["uptime"], capture_output=True,
                                        text=True).stdout.strip()
    data["run_time_s"] = time.perf_counter() - t_start

    # summaries, ratios against peelnet
    if "channel" in data:
        ch = data["channel"]
        ch["ratios"] = ratio_table(ch["time_at_l1"], PEELNET)
        print_table("single channel: whole-call time at equal L1 error (and peelnet's time / "
                    "the solver's)", ch["time_at_l1"], PEELNET)
        # per-callback cost of the Python route, from the channel runs
        over = {}
        for r in ch["rows"]:
            if " py " in r["solver"] and "wall" in r:
                twin = [x for x in ch["rows"] if x["solver"] == r["solver"].replace(" py ", " C ")
                        and x["cells"] == r["cells"] and x["rtol"] == r["rtol"] and "wall" in x]
                if twin and r.get("same_trajectory_as_C"):
                    calls = r["rhs_evals"] + r["jac_evals"]
                    over.setdefault(f"{r['solver']} n={r['cells']}", []).append(
                        1e6 * (r["wall"] - twin[0]["wall"]) / calls)
        ch["py_minus_C_us_per_callback"] = {k: float(np.median(v)) for k, v in over.items()}
        print("\nper-step cost (whole call / steps):")
        for label, d in ch["per_step"].items():
            print(f"  {label}: " + ", ".join(
                f"{s} {v['us_per_step']:.1f} us ({v['steps']} steps, rhs/step "
                f"{v['rhs_per_step'] or float('nan'):.2f}, jac {v['jac_evals']}, "
                f"setups {v['lin_setups']})" for s, v in d.items()))
        print("\nscikit-sundae minus C, per callback (us), single channel: " + ", ".join(
            f"{k} {v:.1f}" for k, v in sorted(ch["py_minus_C_us_per_callback"].items())))
        mb = [r["mass_balance"] for r in ch["rows"] if "mass_balance" in r]
        if mb:
            ch["ida_mass_balance_max"] = float(np.max(np.abs(mb)))
            print(f"IDA (conservative V form) mass balance, worst run: "
                  f"{ch['ida_mass_balance_max']:.1e}")
    if "array" in data:
        ar = data["array"]
        refs = (PEELNET[0], "peelnet (5 check times saved)")
        ar["ratios_flow"] = ratio_table(ar["time_at_flow_err"], refs)
        ar["ratios_arrival"] = ratio_table(ar["time_at_arrival_err"], refs)
        print_table("120-channel array: whole-call time at equal end-flow error",
                    ar["time_at_flow_err"], refs, 1.0, "s")
        print_table("120-channel array: whole-call time at equal arrival-time error",
                    ar["time_at_arrival_err"], refs, 1.0, "s")
        print("\narray runs (median wall, errors, steps / residuals / Jacobians / set-ups):")
        for r in ar["rows"]:
            if "wall" in r:
                print(f"  {r['solver']:58s} rtol {r['rtol']:.0e}: {r['wall']:.3f} s  flow "
                      f"{r['flow_err']:.1e}  arrival {r.get('arrival_err', math.nan):.1e}  "
                      f"steps {r.get('steps')} res {r.get('rhs_evals')} jac {r.get('jac_evals')}"
                      f" setups {r.get('lin_setups')}")
        c = ar["ida_core_costs"]
        print(f"\nroot finding ({c['root_finding']['n_roots']} roots): "
              f"{100 * c['root_finding']['overhead']:.0f}% of the IDA run")
        for k, v in c["reinit_at_boundary_jump"].items():
            print(f"  {k}: {v}")
    print(f"\nload {data['load_start']} -> {data['load_end']}; run {data['run_time_s']:.0f} s")
    path = write(args.name, data)
    plot(data, args.name)
    print(f"wrote {path} and {RESULTS / (args.name + '.png')}")
    print(footer())


if __name__ == "__main__":
    main()
