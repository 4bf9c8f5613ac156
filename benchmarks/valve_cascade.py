"""Work-precision of the valve cascade: run time versus error in the closing times.

Scene ``networks/valve_cascade.toml`` (six taps on a dry control line, six ring valves).
Reference: a refined run with a *different* stepper (implicit Euler, rtol 1e-7, twice the
cells). Error: the largest relative error of the six closing times. Every run is timed
after a warm-up (median of repeats; integration only, and the whole call).

    python benchmarks/valve_cascade.py [--quick]

Writes ``benchmarks/results/valve_cascade.json`` and ``valve_cascade.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import peelnet as pn  # noqa: E402
from peelnet.scene import load_scene  # noqa: E402

from _common import RESULTS, footer, median_time, write  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "networks" / "valve_cascade.toml"
N = 6


def closing_times(res):
    return np.array([res.events.first("valve_closed", f"v{i}") for i in range(1, N + 1)])


def run(cells, rtol, method, repeat=1):
    sc = load_scene(SCENE)
    kw = sc.simulate_kwargs(cells={"default": cells}, rtol=rtol, method=method)
    kw["save_at"] = []
    kw["fields"] = False

    def go():
        return pn.simulate(sc.network, **kw)

    total, res = median_time(go, repeat=repeat)
    return res, total


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    ref_cells = 128
    print("reference: implicit Euler, rtol 1e-7, 128 cells per segment ...", flush=True)
    ref, ref_wall = run(ref_cells, 1e-7, "euler")
    t_ref = closing_times(ref)
    print(f"  closing times {np.round(t_ref, 5)} ({ref_wall:.1f} s)")
    rows = []
    cells = [32, 64] if args.quick else [16, 32, 64]
    rtols = [1e-3, 1e-4] if args.quick else [1e-2, 1e-3, 1e-4, 1e-5]
    for n in cells:
        for rtol in rtols:
            for method in ("bdf", "bdf2", "euler"):
                res, total = run(n, rtol, method, repeat=1 if args.quick else 3)
                tc = closing_times(res)
                err = float(np.max(np.abs(tc / t_ref - 1)))
                rows.append(dict(method=method, cells=n, rtol=rtol, wall=res.stats["solve_time"],
                                 total=total, error=err, steps=res.stats["steps"],
                                 rejected=res.stats["rejected"], closing=tc.tolist()))
                print(f"{method:5s} cells {n:3d} rtol {rtol:.0e}: {res.stats['solve_time']:.3f} s "
                      f"(total {total:.3f} s), max closing-time error {err:.2e}, "
                      f"{res.stats['steps']} steps", flush=True)
    path = write("valve_cascade", {"rows": rows, "reference": {"closing": t_ref.tolist(),
                                                               "wall": ref_wall,
                                                               "method": "euler",
                                                               "rtol": 1e-7,
                                                               "cells": ref_cells}})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for method, st in (("bdf", "D-"), ("bdf2", "o-"), ("euler", "s--")):
        for n in cells:
            sel = [r for r in rows if r["method"] == method and r["cells"] == n]
            ax.loglog([r["wall"] for r in sel], [r["error"] for r in sel], st,
                      label=f"{method}, {n} cells/segment")
    ax.set_xlabel("wall time of the integration (s)")
    ax.set_ylabel("max relative error of the 6 closing times")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("valve cascade: work vs precision (ref.: Euler, rtol 1e-7, 128 cells)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(RESULTS / "valve_cascade.png", dpi=120)
    print(f"wrote {path}")
    print(footer())


if __name__ == "__main__":
    main()
