"""The paper's 120-channel array: work-precision against scipy, scaling, skipped work.

Parts (all by default; ``--part`` picks one):

``wp``       Fill from dry to t = 0.5 s (``networks/array120.toml``, 32 cells per
             channel). Error of the channel end flows at t = 0.1, 0.15, 0.2, 0.3, 0.5 s
             (max over channels and times, relative to the largest reference flow) against
             a refined run with a different stepper: scipy LSODA at rtol 1e-9 on the same
             finite-volume discretisation (``peers.NetworkODE``; it agrees with Radau at
             1e-10 to ~1e-8). Error of the front arrival times at the channel ends against
             peelnet BDF2 at rtol 1e-8. peelnet (bdf, bdf2, euler) and the scipy LSODA peer
             (banded Jacobian after reverse Cuthill-McKee) side by side; the sparse-BDF peer
             on a 10-channel array (it is far slower). Ratio of wall times at equal error.
             Also: final flows against ``pn.steady``; unevenness of flows and arrival times.
``skip``     Speed-ups from work skipped: the active set (on/off, the array and the valve
             cascade), steady-only runs not importing the stepper, memory of unrequested
             outputs (fields on/off).
``scaling``  Arrays of 1, 10, 120, 1000 and 10 000 channels filled to 0.2 s, each in its own
             process: wall, solve time, steps, Newton iterations, ns per cell per Newton
             iteration (active set off, so every cell is in every iteration), peak RSS.
``start``    Cold (empty numba cache) and warm start of ``peelnet run`` on the array scene.

    python benchmarks/array_fill.py                 # everything (~10 minutes)
    python benchmarks/array_fill.py --part scaling

Writes ``benchmarks/results/array_fill.json`` (merged per part) and ``array_fill.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
ROOT = HERE.parent
SCENE = ROOT / "networks" / "array120.toml"

import peelnet as pn  # noqa: E402

from _common import RESULTS, environment, footer, median_time, time_at_error, write  # noqa: E402

T_END = 0.5
T_CHECK = np.array([0.1, 0.15, 0.2, 0.3, 0.5])


def array_net(n=120):
    return pn.load_scene(SCENE, overrides={"params.n": n}).network


def peelnet_run(net, rtol, method, t_end=T_END, save_at=T_CHECK, **kw):
    return pn.simulate(net, t_end, cells=32, rtol=rtol, method=method, save_at=save_at,
                       fields=False, **kw)


def end_flows(res, chans):
    """End flows at the check times T_CHECK: (times, channels)."""
    k = np.searchsorted(res.t, T_CHECK)
    return np.array([res.flow(c, "end")[k] for c in chans]).T


def arrivals(res, net, chans):
    return np.array([res.events.first("front_reached", net.ends(c)[1]) for c in chans])


# --------------------------------------------------------------------------- wp
def part_wp(args):
    from peers import NetworkODE, solve_network_peer

    net = array_net()
    chans = net.channels
    ode = NetworkODE(net, 32)
    solve_network_peer(ode, 1e-3, None, "LSODA", 1e-3, 1e-3 * 30e3)   # compile
    t0 = time.perf_counter()
    sol, _, _ = solve_network_peer(ode, T_END, T_CHECK, "LSODA", 1e-9, 1e-9 * 30e3)
    print(f"reference: LSODA rtol 1e-9 in {time.perf_counter() - t0:.1f} s", flush=True)
    q_ref = np.array([ode.end_flows(sol.y[:, k], chans) for k in range(T_CHECK.size)])
    qscale = np.abs(q_ref).max()
    ref_arr = arrivals(peelnet_run(net, 1e-8, "bdf2"), net, chans)

    rows = []
    rtols = [1e-3, 1e-4, 1e-5, 1e-6]
    for method in ("bdf", "bdf2", "euler"):
        for rtol in rtols:
            if method == "euler" and rtol < 1e-5:
                continue
            peelnet_run(net, rtol, method)                              # warm
            wall, res = median_time(lambda: peelnet_run(net, rtol, method), repeat=args.repeat)
            st = res.stats
            err = float(np.abs(end_flows(res, chans) - q_ref).max() / qscale)
            aerr = float(np.nanmax(np.abs(arrivals(res, net, chans) - ref_arr)) / ref_arr.max())
            rows.append(dict(solver=f"peelnet {method}", rtol=rtol, wall=wall,
                             solve=st["solve_time"], err=err, arrival_err=aerr,
                             steps=st["steps"], newton=st["newton_iterations"],
                             rejected=st["rejected"]))
            print(f"peelnet {method:5s} rtol={rtol:.0e}: {wall:6.3f} s  flow err {err:.1e}  "
                  f"arrival err {aerr:.1e}  steps {st['steps']}  newton "
                  f"{st['newton_iterations']}", flush=True)
    for rtol in rtols:
        walls = []
        for _ in range(max(1, args.repeat // 2)):
            sol, wall, st = solve_network_peer(ode, T_END, T_CHECK, "LSODA", rtol, rtol * 30e3)
            walls.append(wall)
        q = np.array([ode.end_flows(sol.y[:, k], chans) for k in range(T_CHECK.size)])
        err = float(np.abs(q - q_ref).max() / qscale)
        rows.append(dict(solver="scipy LSODA (banded, compiled)", rtol=rtol,
                         wall=float(np.median(walls)), err=err, nfev=st["nfev"],
                         njev=st["njev"]))
        print(f"LSODA rtol={rtol:.0e}: {np.median(walls):6.3f} s  flow err {err:.1e}", flush=True)

    at = {}
    for target in (1e-3, 3e-4, 1e-4):
        at[target] = {s: time_at_error([r["err"] for r in rows if r["solver"] == s],
                                       [r["wall"] for r in rows if r["solver"] == s], target)
                      for s in sorted({r["solver"] for r in rows})}
    ratio = {str(t): v["scipy LSODA (banded, compiled)"] / v["peelnet bdf"] for t, v in at.items()}

    # the 10-channel array with every peer (sparse BDF is the slow one)
    net10 = array_net(10)
    ode10 = NetworkODE(net10, 32)
    small = []
    for rtol in (1e-3, 1e-4):
        peelnet_run(net10, rtol, "bdf")
        w, _ = median_time(lambda: peelnet_run(net10, rtol, "bdf"), repeat=args.repeat)
        small.append(dict(solver="peelnet bdf", rtol=rtol, wall=w))
        for m in ("LSODA", "BDF"):
            if m == "BDF" and rtol < 1e-3 and args.bdf_limit < 1e9 and small[-1].get("slow"):
                continue
            _, w, st = solve_network_peer(ode10, T_END, T_CHECK, m, rtol, rtol * 30e3)
            small.append(dict(solver=f"scipy {m}", rtol=rtol, wall=w, nfev=st["nfev"],
                              success=st["success"], slow=w > args.bdf_limit))
        print("10 channels rtol %.0e: " % rtol + ", ".join(
            f"{r['solver']} {r['wall']:.3f} s" for r in small if r["rtol"] == rtol), flush=True)

    # physics: transient end state against steady; manifold unevenness
    res = peelnet_run(net, 1e-6, "bdf")
    ss = pn.steady(net)
    q_end = np.array([res.flow(c, "end")[-1] for c in chans])
    q_ss = np.array([ss.flow(c) for c in chans])
    arr = arrivals(res, net, chans)
    phys = dict(
        flow_vs_steady_at_0p5s=float(np.abs(q_end - q_ss).max() / np.abs(q_ss).max()),
        steady_flow_min=float(q_ss.min()), steady_flow_max=float(q_ss.max()),
        steady_flow_unevenness=float((q_ss.max() - q_ss.min()) / q_ss.mean()),
        arrival_min=float(np.nanmin(arr)), arrival_max=float(np.nanmax(arr)),
        arrival_unevenness=float((np.nanmax(arr) - np.nanmin(arr)) / np.nanmean(arr)))
    print(json.dumps(phys, indent=1))
    for t, v in at.items():
        print(f"flow error {t:.0e}: " + ", ".join(f"{s} {x:.3f} s" for s, x in v.items())
              + f"  -> LSODA / peelnet bdf = {ratio[str(t)]:.1f}x")
    return dict(rows=rows, time_at_error={str(t): v for t, v in at.items()},
                ratio_lsoda_over_peelnet_bdf=ratio, ten_channels=small, physics=phys)


# --------------------------------------------------------------------------- skip
def part_skip(args):
    out = {}
    net = array_net()
    for scene, n_rep in ((SCENE, args.repeat), (ROOT / "networks" / "valve_cascade.toml",
                                                 args.repeat)):
        sc = pn.load_scene(scene)
        kw = sc.simulate_kwargs()
        kw.update(save_at=[], fields=False)
        t_end = kw.pop("t_end")
        r = {}
        walls = {True: [], False: []}
        last = {}
        for active in (True, False):
            pn.simulate(sc.network, t_end, active_set=active, **kw)       # warm
        for _ in range(2 * n_rep + 1):          # interleaved: drift hits both alike
            for active in (True, False):
                w, last[active] = median_time(lambda: pn.simulate(
                    sc.network, t_end, active_set=active, **kw), repeat=1)
                walls[active].append(w)
        for active in (True, False):
            res = last[active]
            r["on" if active else "off"] = dict(
                wall=float(np.median(walls[active])), solve=res.stats["solve_time"],
                steps=res.stats["steps"], newton=res.stats["newton_iterations"],
                active_cells_mean=res.stats.get("active_cells_mean"))
        r["speedup"] = r["off"]["wall"] / r["on"]["wall"]
        r["speedup_pairs_median"] = float(np.median(np.array(walls[False]) /
                                                    np.array(walls[True])))
        out[f"active_set {scene.stem}"] = r
        print(f"active set {scene.stem}: on {r['on']['wall']:.3f} s, off "
              f"{r['off']['wall']:.3f} s -> {r['speedup']:.2f}x", flush=True)
    # steady-only: no stepper import, and its time
    code = ("import sys, time, peelnet as pn; sc = pn.load_scene(%r); pn.steady(sc.network); "
            "t0 = time.perf_counter(); [pn.steady(sc.network) for _ in range(20)]; "
            "print(sorted(m for m in sys.modules if m.startswith('peelnet.')), "
            "(time.perf_counter() - t0) / 20)" % str(SCENE))
    o = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       check=True).stdout
    mods = o.rsplit(" ", 1)[0]
    out["steady_only"] = dict(modules=mods, imports_stepper="peelnet.stepper" in mods,
                              steady_mean_s=float(o.rsplit(" ", 1)[1]))
    times = [median_time(lambda: pn.steady(net), repeat=1)[0] for _ in range(21)]
    out["steady_array_median_s"] = float(np.median(times))
    print(f"steady 120 array: median {np.median(times) * 1e3:.1f} ms; steady-only imports "
          f"stepper: {out['steady_only']['imports_stepper']}", flush=True)
    # memory of requested outputs
    import tracemalloc

    for fields in (True, False):
        tracemalloc.start()
        res = pn.simulate(net, T_END, cells=32, fields=fields,
                          save_at=np.linspace(0, T_END, 101))
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        out[f"fields_{fields}"] = dict(peak_traced_MB=peak / 2**20,
                                       result_arrays_MB=res_bytes(res) / 2**20)
        print(f"fields={fields}: result arrays {res_bytes(res) / 2**20:.2f} MB, traced peak "
              f"{peak / 2**20:.1f} MB (101 saved times)", flush=True)
    return out


def res_bytes(res):
    return sum(v.nbytes for v in vars(res).values() if isinstance(v, np.ndarray))


# --------------------------------------------------------------------------- scaling
def one(n, t_end):
    """One scaling point (run in its own process); prints a JSON line."""
    t0 = time.perf_counter()
    net = array_net(n)
    t_build = time.perf_counter() - t0
    pn.simulate(array_net(1), 1e-3, cells=32)                        # load the kernels
    out = {}
    for active in (False, True):
        res = pn.simulate(net, t_end, cells=32, rtol=1e-4, save_at=[0.0, t_end],
                          fields=False, active_set=active)
        st = res.stats
        out["on" if active else "off"] = dict(
            wall=st["wall_time"], solve=st["solve_time"], setup=st.get("setup_time", 0.0),
            steps=st["steps"], newton=st["newton_iterations"], cells=st["cells"],
            ns_per_cell_iter=1e9 * st["solve_time"] / (st["cells"] * st["newton_iterations"]),
            mass_balance=st["mass_balance_error"])
    out["build_s"] = t_build
    out["peak_rss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


def part_scaling(args):
    rows = {}
    for n in args.sizes:
        o = subprocess.run([sys.executable, __file__, "--one", str(n), "--t-end",
                            str(args.scaling_t_end)], capture_output=True, text=True)
        if o.returncode:
            print(o.stderr[-2000:])
            rows[n] = dict(error=o.stderr[-500:])
            continue
        r = json.loads(o.stdout.strip().splitlines()[-1])
        rows[n] = r
        print(f"{n:6d} channels: build {r['build_s']:.2f} s, active set off: wall "
              f"{r['off']['wall']:.2f} s solve {r['off']['solve']:.2f} s steps "
              f"{r['off']['steps']} newton {r['off']['newton']} -> "
              f"{r['off']['ns_per_cell_iter']:.0f} ns/cell/iter; on: wall {r['on']['wall']:.2f}"
              f" s; peak RSS {r['peak_rss_MB']:.0f} MB", flush=True)
    return {"t_end": args.scaling_t_end, "sizes": rows}


# --------------------------------------------------------------------------- start
def part_start(args):
    out = {}
    with tempfile.TemporaryDirectory() as d, tempfile.TemporaryDirectory() as o:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        for label in ("cold", "warm", "warm2"):
            t0 = time.perf_counter()
            p = subprocess.run(["peelnet", "run", str(SCENE), "--out", o, "--quiet",
                                "--no-plot"], env=env, capture_output=True, text=True)
            out[label] = time.perf_counter() - t0
            if p.returncode:
                raise RuntimeError(p.stderr)
    print(f"peelnet run array120 --no-plot: cold cache {out['cold']:.1f} s, warm "
          f"{out['warm']:.1f} s / {out['warm2']:.1f} s", flush=True)
    return out


def plot(data):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    if "wp" in data:
        rows = data["wp"]["rows"]
        for s, st in (("peelnet bdf", "D-"), ("peelnet bdf2", "o-"), ("peelnet euler", "s--"),
                      ("scipy LSODA (banded, compiled)", "^-")):
            sel = [r for r in rows if r["solver"] == s]
            axes[0].loglog([r["wall"] for r in sel], [r["err"] for r in sel], st, label=s)
        axes[0].set_xlabel("wall time (s)")
        axes[0].set_ylabel("max channel-flow error / max flow")
        axes[0].set_title("120-channel fill to 0.5 s", fontsize=10)
        axes[0].grid(True, which="both", alpha=0.3)
        axes[0].legend(fontsize=8)
    if "scaling" in data:
        sz = {int(k): v for k, v in data["scaling"]["sizes"].items() if "off" in v}
        n = sorted(sz)
        ax = axes[1]
        ax.semilogx(n, [sz[k]["off"]["ns_per_cell_iter"] for k in n], "o-",
                    label="ns / cell / Newton iteration")
        ax.axhline(100, color="grey", lw=0.6, ls="--")
        ax2 = ax.twinx()
        ax2.loglog(n, [sz[k]["peak_rss_MB"] for k in n], "s:", color="C1", label="peak RSS (MB)")
        ax.set_xlabel("channels (32 cells each)")
        ax.set_ylabel("ns per cell per Newton iteration")
        ax2.set_ylabel("peak RSS (MB)")
        ax.set_ylim(0, None)
        ax.set_title("Scaling (active set off)", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        fig.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / "array_fill.png", dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=["wp", "skip", "scaling", "start", "all"], default="all")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 120, 1000, 10000])
    ap.add_argument("--scaling-t-end", type=float, default=0.2)
    ap.add_argument("--bdf-limit", type=float, default=120.0,
                    help="skip further sparse-BDF peer runs after one took this long (s)")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--t-end", type=float, default=0.2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        return one(args.one, args.t_end)
    path = RESULTS / "array_fill.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    # each part keeps the environment (commit) it was measured at: a run of one part
    # does not relabel the others
    old_env = data.pop("environment", None)
    for v in data.values():
        if isinstance(v, dict) and "environment" not in v and old_env is not None:
            v["environment"] = old_env
    parts = ["wp", "skip", "scaling", "start"] if args.part == "all" else [args.part]
    for part in parts:
        data[part] = dict(globals()[f"part_{part}"](args), environment=environment())
        write("array_fill", data)
    plot(data)
    print(f"wrote {path}")
    print(footer())


if __name__ == "__main__":
    main()
