"""Speed of two commits side by side: the same whole calls, alternated, one run.

For each case the two source trees (git worktrees of ``OLD`` and ``NEW``, made in a
scratch folder) are timed in alternating child processes -- old, new, old, new, ... --
so the machine's load falls on both alike; each child imports its own tree, warms the
numba cache with one call (not timed), then times ``--inner`` whole calls and reports
their median. The figure per commit is the median over ``--pairs`` children; the ratio
is new / old of those medians, with the spread of the per-pair ratios.

Cases (whole ``simulate`` calls, warm cache):

* ``channel`` -- dry full-law channel (50 mm, r 0.25 mm, a 2.11 mm^2/MPa, 30 kPa), 64
  cells, rtol 1e-4, to front 0.8 L, final state saved;
* ``small`` -- the same channel at 24 cells, rtol 1e-3 (L1 ~ 1e-3 against the similarity
  solution; ~100 steps, so the call's fixed cost is a large part);
* ``array`` -- ``networks/array120.toml`` (32 cells, to 0.5 s), 5 saved times, no fields;
* ``cascade`` -- ``networks/valve_cascade.toml`` (64 cells, 4.5 s), no saves.

    python benchmarks/compare_commits.py OLD NEW [--pairs 7] [--cases channel array cascade]
        [--name compare_commits]

Writes ``benchmarks/results/compare_commits.json`` (or ``NAME.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

CHILD = r'''
import json, statistics, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
import peelnet as pn
case, inner, root = sys.argv[2], int(sys.argv[3]), sys.argv[4]
if case in ("channel", "small"):
    sys.path.append(sys.argv[5])       # this checkout's benchmarks/ (after the tree)
    from _common import channel_case
    net, t_end = channel_case()
    n, rtol = (64, 1e-4) if case == "channel" else (24, 1e-3)
    go = lambda: pn.simulate(net, t_end, cells=n, rtol=rtol, save_at=[t_end])
elif case == "array":
    sc = pn.load_scene(root + "/networks/array120.toml")
    t = [0.1, 0.15, 0.2, 0.3, 0.5]
    go = lambda: pn.simulate(sc.network, 0.5, cells=32, rtol=1e-4, save_at=t, fields=False)
else:
    sc = pn.load_scene(root + "/networks/valve_cascade.toml")
    kw = sc.simulate_kwargs()
    kw.update(save_at=[], fields=False)
    go = lambda: pn.simulate(sc.network, **kw)
res = go()
ts = []
for _ in range(inner):
    t0 = time.perf_counter(); res = go(); ts.append(time.perf_counter() - t0)
print(json.dumps(dict(t=statistics.median(ts), steps=res.stats["steps"],
                      file=pn.__file__)))
'''


def worktree(rev, where):
    sha = subprocess.check_output(["git", "-C", str(ROOT), "rev-parse", rev], text=True).strip()
    path = Path(where) / sha[:10]
    if not path.exists():
        subprocess.check_call(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path),
                               sha], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return sha, path


def child(tree, case, inner):
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.check_output([sys.executable, "-c", CHILD, str(tree), case, str(inner),
                                   str(tree), str(ROOT / "benchmarks")], env=env, text=True)
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--pairs", type=int, default=7)
    ap.add_argument("--inner", type=int, default=5)
    ap.add_argument("--cases", nargs="+", default=["channel", "array", "cascade"])
    ap.add_argument("--name", default="compare_commits",
                    help="JSON written: benchmarks/results/NAME.json (keep earlier runs)")
    args = ap.parse_args(argv)
    scratch = Path(tempfile.gettempdir()) / "peelnet_compare"
    scratch.mkdir(exist_ok=True)
    trees = {k: worktree(r, scratch) for k, r in (("old", args.old), ("new", args.new))}
    out = dict(old=trees["old"][0], new=trees["new"][0], pairs=args.pairs, inner=args.inner,
               load_start=list(os.getloadavg()), cases={})
    t_run = time.perf_counter()
    for case in args.cases:
        for k in ("old", "new"):                 # warm both caches (compiles)
            child(trees[k][1], case, 1)
        rows = {"old": [], "new": []}
        for _ in range(args.pairs):
            for k in ("old", "new"):
                rows[k].append(child(trees[k][1], case, args.inner))
        t_old = [r["t"] for r in rows["old"]]
        t_new = [r["t"] for r in rows["new"]]
        ratios = sorted(b / a for a, b in zip(t_old, t_new))
        c = dict(old_s=statistics.median(t_old), new_s=statistics.median(t_new),
                 ratio=statistics.median(t_new) / statistics.median(t_old),
                 pair_ratio_range=[ratios[0], ratios[-1]],
                 steps_old=rows["old"][0]["steps"], steps_new=rows["new"][0]["steps"])
        out["cases"][case] = c
        print(f"{case:8s} old {1e3 * c['old_s']:8.2f} ms  new {1e3 * c['new_s']:8.2f} ms  "
              f"new/old {c['ratio']:.3f} (pairs {ratios[0]:.3f}..{ratios[-1]:.3f}); steps "
              f"{c['steps_old']} / {c['steps_new']}", flush=True)
    out["load_end"] = list(os.getloadavg())
    out["run_time_s"] = time.perf_counter() - t_run
    dest = ROOT / "benchmarks" / "results" / f"{args.name}.json"
    dest.write_text(json.dumps(out, indent=1))
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
