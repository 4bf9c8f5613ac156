"""Work-precision: a dry channel filled at constant pressure (the paper's channel).

L = 20 mm, r = 0.25 mm, a = 2.11 mm^2/MPa, water, 30 kPa inlet, sealed far end,
filled to t = 0.1 s (front at 83% of the channel, still self-similar). Error against
the similarity solution (``peelnet.reference.Similarity``, shooting, ~1e-11):

* profile: L1 of the cell pressures against cell averages of the exact profile,
  relative to ``p0 * z_f``;
* front: relative error of the sub-cell front position.

Runs peelnet (variable-order BDF, the default; BDF2; implicit Euler) and scipy's ``solve_ivp`` on the same
finite-volume discretisation (``peers.py``) in two configurations: "compiled" (numba
right-hand side, exact Jacobian: banded for LSODA, sparse for BDF) and "numpy" (numpy
right-hand side calling peelnet's compiled gap law, finite-difference Jacobian with
``lband/uband`` for LSODA and ``jac_sparsity`` for BDF). Every run is warmed up and
timed (median of repeats); the ratio of wall times at equal error comes from log-log
interpolation along each method's Pareto front. peelnet is timed twice: its
integration alone (``solve``; the peers' setup is not timed either) and the whole
``simulate`` call (``total``: discretisation, set-up, recording). Compile time is
measured apart: a cold process with an empty numba cache, then a warm one.

    python benchmarks/single_channel.py            # full sweep (a few minutes)
    python benchmarks/single_channel.py --quick    # smaller sweep

Writes ``benchmarks/results/single_channel.json`` and ``single_channel.png``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import peelnet as pn  # noqa: E402
from peelnet.reference import Similarity  # noqa: E402

from _common import (RESULTS, cold_and_warm_import, footer, median_time,  # noqa: E402
                     time_at_error, write)
from peers import ChannelODE, ChannelODENumpy, solve_peer, solve_peer_fd  # noqa: E402

L, R, A, MU, P0, T_END = 20e-3, 0.25e-3, 2.11e-12, 1e-3, 30e3, 0.1
CONTACT = 1e-13   # keeps the floor's pre-wet bias (h_c / 2h) far below every error here


def errors(p, n, ref):
    edges = np.linspace(0.0, L, n + 1)
    w = np.diff(edges)
    exact = ref.cell_average(edges, T_END, sub=32)
    l1 = float(np.sum(np.abs(p - exact) * w) / (P0 * ref.front(T_END)))
    from peelnet.results import front_positions

    zc = 0.5 * (edges[1:] + edges[:-1])
    fr = float(front_positions(p[None, :], zc, w, L, 1e-6 * P0)[0])
    return l1, abs(fr / ref.front(T_END) - 1)


def network():
    net = pn.Network(viscosity=MU, contact_gap=CONTACT)
    net.add_inlet("in", pressure=P0)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=L, radius=R, compliance=A)
    return net


def run_peelnet(n, rtol, method, repeat):
    net = network()

    def go():
        return pn.simulate(net, T_END, cells=n, rtol=rtol, method=method, save_at=[],
                           fields=True)

    go()  # warm
    total, res = median_time(go, repeat=repeat)
    solves = [go().stats["solve_time"] for _ in range(repeat)]
    solve = float(np.median(solves))
    st = res.stats
    return res.pressure("c")[-1], solve, {
        "total": total, "steps": st["steps"], "rejected": st["rejected"],
        "newton": st["newton_iterations"], "jacobians": st["jacobians"],
        "ns_per_cell_iteration": 1e9 * solve / (n * max(st["newton_iterations"], 1))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer cells and tolerances")
    ap.add_argument("--bdf-limit", type=float, default=30.0,
                    help="skip scipy BDF runs once one took longer than this (s)")
    args = ap.parse_args(argv)

    ref = Similarity(P0, R, A, MU)
    cells = [16, 32, 64, 128] if args.quick else [16, 32, 64, 128, 256, 512]
    rtols = [1e-2, 1e-3, 1e-4] if args.quick else [1e-2, 1e-3, 1e-4, 1e-5, 1e-6]
    rows = []
    bdf_too_slow = {}
    for n in cells:
        ode = ChannelODE(n, L, R, A, MU, P0, CONTACT)
        ode_np = ChannelODENumpy(n, L, R, A, MU, P0, CONTACT)
        solve_peer(ode, 1e-4, "LSODA", 1e-3, 30.0)   # compile the peer's numba kernel
        for rtol in rtols:
            for method in ("bdf", "bdf2", "euler"):
                p, wall, st = run_peelnet(n, rtol, method, repeat=5 if n <= 128 else 3)
                l1, fe = errors(p, n, ref)
                rows.append(dict(solver=f"peelnet {method}", cells=n, rtol=rtol, wall=wall,
                                 l1=l1, front=fe, **st))
                rows.append(dict(solver=f"peelnet {method} (total)", cells=n, rtol=rtol,
                                 wall=st["total"], l1=l1, front=fe))
            for kind, obj, fn in (("compiled", ode, solve_peer), ("numpy", ode_np, solve_peer_fd)):
                for method in ("LSODA", "BDF"):
                    if method == "BDF" and bdf_too_slow.get(kind):
                        continue
                    atol = rtol * P0
                    walls = []
                    for _ in range(3):
                        p, wall, st = fn(obj, T_END, method, rtol, atol)
                        walls.append(wall)
                        if wall > 2.0:
                            break
                    wall = float(np.median(walls))
                    if method == "BDF" and wall > args.bdf_limit:
                        bdf_too_slow[kind] = True
                    l1, fe = errors(p, n, ref) if st["success"] else (math.nan, math.nan)
                    rows.append(dict(solver=f"scipy {method} ({kind})", cells=n, rtol=rtol,
                                     wall=wall, l1=l1, front=fe,
                                     **{k: v for k, v in st.items() if k != "message"}))
            last = [r for r in rows if r["cells"] == n and r["rtol"] == rtol
                    and "total" not in r["solver"]]
            print(f"N={n:4d} rtol={rtol:.0e}  " + "  ".join(
                f"{r['solver'].replace('peelnet ', '').replace('scipy ', '')}: "
                f"{r['wall'] * 1e3:7.2f} ms {r['l1']:.1e}" for r in last), flush=True)

    solvers = sorted({r["solver"] for r in rows})
    at = {}
    for target in (1e-3, 1e-4):
        at[target] = {s: time_at_error([r["l1"] for r in rows if r["solver"] == s],
                                       [r["wall"] for r in rows if r["solver"] == s], target)
                      for s in solvers}
    def best(pred, t):
        vals = [v for k, v in at[t].items() if pred(k) and math.isfinite(v)]
        return min(vals) if vals else math.nan

    best_peer = {t: best(lambda k: k.startswith("scipy"), t) for t in at}
    ours = {t: best(lambda k: k.startswith("peelnet") and "total" not in k, t) for t in at}
    ours_total = {t: best(lambda k: k.startswith("peelnet") and "total" in k, t) for t in at}
    ratios = {t: best_peer[t] / ours[t] for t in at}
    ratios_total = {t: best_peer[t] / ours_total[t] for t in at}

    # compile time: a cold process (empty numba cache), then a warm one
    code = ("import peelnet as pn, sys; sys.path.insert(0, %r); "
            "from single_channel import network; pn.simulate(network(), 0.01, cells=16)"
            % str(Path(__file__).parent))
    cold, warm = cold_and_warm_import(code)
    res = pn.simulate(network(), T_END, cells=64, save_at=[])
    fine = [r for r in rows if r["solver"] == "peelnet bdf"]
    ns = {r["cells"]: r["ns_per_cell_iteration"] for r in fine if r["rtol"] == 1e-4}

    summary = {
        "time_at_error": {str(t): v for t, v in at.items()},
        "ratio_best_scipy_over_peelnet": {str(t): v for t, v in ratios.items()},
        "ratio_best_scipy_over_peelnet_total": {str(t): v for t, v in ratios_total.items()},
        "ns_per_cell_newton_iteration_bdf_rtol1e-4": ns,
        "process_start_cold_s": cold, "process_start_warm_s": warm,
        "in_process_compile_or_cache_load_s": res.stats["compile_time"],
    }
    path = write("single_channel", {"rows": rows, "summary": summary,
                                     "setup": dict(L=L, r=R, a=A, mu=MU, p0=P0, t_end=T_END)})
    print()
    for t in (1e-3, 1e-4):
        print(f"L1 error {t:.0e}: " + ", ".join(f"{s} {at[t][s] * 1e3:.2f} ms" for s in solvers))
        print(f"   -> best scipy / peelnet = {ratios[t]:.1f}x (integration), "
              f"{ratios_total[t]:.1f}x (whole simulate call)")
    print("ns per cell per Newton iteration (bdf, rtol 1e-4): " +
          ", ".join(f"N={k}: {v:.0f}" for k, v in ns.items()))
    print(f"process start with a cold numba cache {cold:.1f} s, warm {warm:.1f} s")
    print(f"wrote {path}")
    plot(rows, at, ratios)
    print(footer())


def plot(rows, at, ratios):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {"peelnet bdf": "D-", "peelnet bdf (total)": "D:", "peelnet bdf2": "o-", "peelnet euler": "s--", "peelnet bdf2 (total)": "o:",
              "scipy LSODA (compiled)": "^-", "scipy BDF (compiled)": "v-",
              "scipy LSODA (numpy)": "^:", "scipy BDF (numpy)": "v:"}
    for s, st in styles.items():
        sel = [r for r in rows if r["solver"] == s]
        if not sel:
            continue
        for ax, key in zip(axes, ("l1", "front")):
            ax.loglog([r["wall"] for r in sel], [r[key] for r in sel], st, label=s, ms=4,
                      alpha=0.8)
    axes[0].set_ylabel("L1 profile error / (p0 z_f)")
    axes[1].set_ylabel("relative front error")
    for ax in axes:
        ax.set_xlabel("wall time (s)")
        ax.grid(True, which="both", alpha=0.3)
    for t in (1e-3, 1e-4):
        axes[0].axhline(t, color="grey", lw=0.5)
    axes[0].legend(fontsize=8)
    fig.suptitle("Dry channel filling: work vs precision (best scipy / peelnet at equal "
                 f"error: {ratios[1e-3]:.0f}x at 1e-3, {ratios[1e-4]:.0f}x at 1e-4)", fontsize=10)
    fig.tight_layout()
    fig.savefig(RESULTS / "single_channel.png", dpi=120)


if __name__ == "__main__":
    main()
