"""Monte Carlo: the 120-channel array with fabrication tolerance on every channel.

Each case draws every channel's core radius and compliance independently, uniform
within +-5% of the paper's values (seeded per case), and runs the fill to 0.3 s (front
arrival times at the channel ends) and the steady state (channel flows), as one task of
``pn.sweep`` on a local Dask cluster. Writes ``benchmarks/results/monte_carlo.json`` and
``monte_carlo.png`` (distributions of channel flows and arrival times).

    python benchmarks/monte_carlo.py --cases 32 --workers 2
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import peelnet as pn  # noqa: E402

from _common import RESULTS, footer, write  # noqa: E402

SCENE = HERE.parent / "networks" / "array120.toml"
TOL = 0.05


def build(seed, tol=TOL):
    """The array scene with each channel's radius and compliance scaled by U(1-tol, 1+tol)."""
    sc = pn.load_scene(SCENE)
    g = sc.network.to_networkx()
    rng = np.random.default_rng(seed)
    for _, _, d in g.edges(data=True):
        if d["kind"] == "channel":
            d["radius"] *= rng.uniform(1 - tol, 1 + tol)
            d["compliance"] *= rng.uniform(1 - tol, 1 + tol)
    sc.network = pn.Network.from_networkx(g)
    return sc


def metrics(res, net):
    sol = pn.steady(net)
    return {"steady_q_" + c: sol.flow(c) for c in net.channels}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = pn.sweep(build, {"seed": list(range(args.cases))}, t_end=0.3, workers=args.workers,
                   metrics=metrics)
    wall = time.perf_counter() - t0
    ok = res.ok
    chans = pn.load_scene(SCENE).network.channels
    q = np.array([[r[f"m_steady_q_{c}"] for c in chans] for r in ok])
    arr = np.array([[r.get(f"arrival_b{i}", np.nan) for i in range(len(chans))] for r in ok])
    q0 = np.array([pn.steady(pn.load_scene(SCENE).network).flow(c) for c in chans])
    out = {
        "cases": args.cases, "failed": len(res.failed), "workers": args.workers, "wall_s": wall,
        "tolerance": TOL,
        "flow_rel_sd": float(np.std(q / q0.mean()) ), "flow_rel_range": [
            float(np.min(q) / q0.mean() - 1), float(np.max(q) / q0.mean() - 1)],
        "arrival_mean_s": float(np.nanmean(arr)), "arrival_rel_sd": float(
            np.nanstd(arr) / np.nanmean(arr)),
        "arrival_range_s": [float(np.nanmin(arr)), float(np.nanmax(arr))],
        "nominal_flow_unevenness": float((q0.max() - q0.min()) / q0.mean()),
    }
    print({k: v for k, v in out.items()})
    write("monte_carlo", out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].hist((q / q0.mean()).ravel(), bins=40, color="C0")
    ax[0].set_xlabel("steady channel flow / nominal mean")
    ax[0].set_ylabel("channels")
    ax[1].hist(arr.ravel() * 1e3, bins=40, color="C1")
    ax[1].set_xlabel("front arrival at channel end (ms)")
    fig.suptitle(f"120-channel array, radius and compliance +-{TOL:.0%} per channel, "
                 f"{len(ok)} cases x 120 channels", fontsize=10)
    fig.tight_layout()
    fig.savefig(RESULTS / "monte_carlo.png", dpi=120)
    print(f"wall {wall:.1f} s on {args.workers} workers")
    print(footer())


if __name__ == "__main__":
    main()
