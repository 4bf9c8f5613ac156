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
        [--name compare_commits] [--in-process]

``--in-process``: both trees in one process instead (each commit's ``peelnet/`` copied out
as a package of its own name, ``peelnet_<sha>``), their calls alternated in blocks of
>= 0.2 s (the order swapped every pair) and the ratio the median of the ``--pairs``
per-pair ratios: the same heap, caches and load for both. A commit against itself measured within 3% in every case (11 pairs;
``results/compare_inprocess_null.json``), where alternating processes gave pair ratios of
0.83-1.74 for the same code. A kernel timed alone can mislead: the gap law inlined into
``kernels.assemble_step`` made that kernel 17% faster called from Python at 32 000 cells;
inlined at every call site, whole calls took 0.96-0.98x
(``results/compare_inprocess_inline_law.json``).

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

#: the cases, as a function of the peelnet package to time (a child imports its tree's
#: ``peelnet``; the in-process run passes each copied package)
CASES = r'''
def build(pn, case, root):
    if case in ("channel", "small"):
        from _common import CHANNEL as c
        from importlib import import_module
        sim = import_module(pn.__name__ + ".reference").Similarity
        t_end = float((0.8 * c["L"] / sim(c["p0"], c["r"], c["a"], c["mu"]).eta_f) ** 2)
        net = pn.Network(viscosity=c["mu"], contact_gap=c["contact_gap"])
        net.add_inlet("in", pressure=c["p0"])
        net.add_junction("end")
        net.add_channel("c", "in", "end", length=c["L"], radius=c["r"], compliance=c["a"])
        n, rtol = (64, 1e-4) if case == "channel" else (24, 1e-3)
        return lambda: pn.simulate(net, t_end, cells=n, rtol=rtol, save_at=[t_end])
    if case == "array":
        sc = pn.load_scene(root + "/networks/array120.toml")
        t = [0.1, 0.15, 0.2, 0.3, 0.5]
        return lambda: pn.simulate(sc.network, 0.5, cells=32, rtol=1e-4, save_at=t,
                                   fields=False)
    sc = pn.load_scene(root + "/networks/valve_cascade.toml")
    kw = sc.simulate_kwargs()
    kw.update(save_at=[], fields=False)
    return lambda: pn.simulate(sc.network, **kw)
'''

CHILD = CASES + r'''
import json, statistics, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
import peelnet as pn
case, inner, root = sys.argv[2], int(sys.argv[3]), sys.argv[4]
sys.path.append(sys.argv[5])       # this checkout's benchmarks/ (after the tree)
go = build(pn, case, root)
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


def package_copy(rev, where):
    """``rev``'s ``peelnet/`` copied out as package ``peelnet_<sha>`` (its imports are
    relative, so the copy is a package of its own beside any other); returns the
    imported module."""
    import importlib

    sha = subprocess.check_output(["git", "-C", str(ROOT), "rev-parse", rev], text=True).strip()
    name = f"peelnet_{sha[:10]}"
    base = Path(where) / "inproc"
    if not (base / name).exists():
        tmp = base / f"tmp_{sha[:10]}"
        tmp.mkdir(parents=True, exist_ok=True)
        tar = subprocess.run(["git", "-C", str(ROOT), "archive", sha, "peelnet"],
                             check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
        (tmp / "peelnet").rename(base / name)
        tmp.rmdir()
    if str(base) not in sys.path:
        sys.path.insert(0, str(base))
    return sha, importlib.import_module(name)


def in_process(args, scratch):
    """Both commits in this process, alternated block by block (see the module doc)."""
    sys.path.append(str(ROOT / "benchmarks"))
    ns = {}
    exec(CASES, ns)      # noqa: S102 - the case table above
    pk = {k: package_copy(r, scratch) for k, r in (("old", args.old), ("new", args.new))}
    out = dict(old=pk["old"][0], new=pk["new"][0], mode="in-process", pairs=args.pairs,
               inner=args.inner, load_start=list(os.getloadavg()), cases={})
    for case in args.cases:
        go = {k: ns["build"](pk[k][1], case, str(ROOT)) for k in pk}
        res = {k: [go[k](), go[k]()][-1] for k in go}          # (compiles, warms)
        t0 = time.perf_counter()
        go["old"]()
        # a sample is the mean of a block of calls of >= 0.2 s (and >= --inner calls)
        reps = max(args.inner, int(0.2 / max(time.perf_counter() - t0, 1e-6)) + 1)
        t = {"old": [], "new": []}
        for i in range(args.pairs):
            for k in (("old", "new") if i % 2 == 0 else ("new", "old")):
                t0 = time.perf_counter()
                for _ in range(reps):
                    go[k]()
                t[k].append((time.perf_counter() - t0) / reps)
        ratios = sorted(b / a for a, b in zip(t["old"], t["new"]))
        c = dict(old_s=statistics.median(t["old"]), new_s=statistics.median(t["new"]),
                 ratio=statistics.median(ratios), pair_ratio_range=[ratios[0], ratios[-1]],
                 steps_old=res["old"].stats["steps"], steps_new=res["new"].stats["steps"],
                 calls_per_sample=reps)
        out["cases"][case] = c
        print(f"{case:8s} old {1e3 * c['old_s']:8.2f} ms  new {1e3 * c['new_s']:8.2f} ms  "
              f"new/old {c['ratio']:.3f} (median of pairs; {ratios[0]:.3f}..{ratios[-1]:.3f}); "
              f"steps {c['steps_old']} / {c['steps_new']}", flush=True)
    out["load_end"] = list(os.getloadavg())
    return out


def in_children(args, scratch):
    """The two trees in alternating child processes (see the module doc)."""
    trees = {k: worktree(r, scratch) for k, r in (("old", args.old), ("new", args.new))}
    out = dict(old=trees["old"][0], new=trees["new"][0], pairs=args.pairs, inner=args.inner,
               load_start=list(os.getloadavg()), cases={})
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
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--pairs", type=int, default=7)
    ap.add_argument("--inner", type=int, default=5)
    ap.add_argument("--cases", nargs="+", default=["channel", "array", "cascade"])
    ap.add_argument("--name", default="compare_commits",
                    help="JSON written: benchmarks/results/NAME.json (keep earlier runs)")
    ap.add_argument("--in-process", action="store_true",
                    help="both commits in one process, their calls alternated")
    args = ap.parse_args(argv)
    scratch = Path(tempfile.gettempdir()) / "peelnet_compare"
    scratch.mkdir(exist_ok=True)
    t_run = time.perf_counter()
    out = (in_process if args.in_process else in_children)(args, scratch)
    out["run_time_s"] = time.perf_counter() - t_run
    dest = ROOT / "benchmarks" / "results" / f"{args.name}.json"
    dest.write_text(json.dumps(out, indent=1))
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
