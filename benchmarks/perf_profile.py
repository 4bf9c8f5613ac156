"""Where a repeated whole ``simulate`` call spends its time: Python, numpy, and each compiled
function, from Linux ``perf`` samples (a profiler for numba code, which has no symbols
perf can see).

The case runs in a child under ``perf record`` with an empty numba cache, so every function
is compiled in that process and its LLVM module (with every callee linked in) is at hand:
the child writes the start address of each compiled function
(``library.get_pointer_to_function``), and the samples' instruction pointers are attributed
to the nearest function start below them. Only samples from the timed loop are counted
(perf stamps them with the monotonic clock the child reads around the loop). Functions
inlined into another count as that one.

    python benchmarks/perf_profile.py [--cells 24] [--rtol 1e-3] [--calls 30000]
        [--ladder N]

Case: the dry full-law single channel of ``sundials_wp.py`` (50 mm, 30 kPa, to front
0.8 L), final state saved; with ``--ladder N`` the point of ``topology_scaling.py``
instead (a ladder array of N channels filled from dry to 0.02 s at rtol 1e-3, active set
off, ``--cells`` per channel). A share says where samples fall, not what a change would
save: reference counting had 11% of a 24-cell call's samples, yet 29% fewer of those
operations (counted in a 16-cell run) changed the calls by 0.998x / 1.016x side by side
(``compare_commits.py --in-process``, ``results/compare_inprocess_*.json``). Needs
``perf`` (``perf_event_paranoid`` <= 2); the compile takes ~1 min. Prints the shares and
writes ``benchmarks/results/perf_profile.json``.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

CHILD = r'''
import gc, json, sys, time
import peelnet as pn
from numba.core.registry import CPUDispatcher
n, rtol, calls, out = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
sys.path.append(sys.argv[5])
ladder = int(sys.argv[6])
if ladder:
    # topology_scaling's point: a dry ladder array filled to 0.02 s, active set off
    sys.path.append(sys.argv[5] + "/../tests")
    from netgen import ladder_array
    net, t_end = ladder_array(ladder), 0.02
    go = lambda: pn.simulate(net, t_end, cells=n, rtol=rtol, save_at=[0.0, t_end],
                             fields=False, active_set=False)
else:
    from _common import channel_case
    net, t_end = channel_case()
    go = lambda: pn.simulate(net, t_end, cells=n, rtol=rtol, save_at=[t_end])
go()
addrs = set()
for obj in gc.get_objects():
    if isinstance(obj, CPUDispatcher):
        for cres in obj.overloads.values():
            mod = getattr(cres.library, "_final_module", None)
            for f in (mod.functions if mod is not None else ()):
                if not f.is_declaration:
                    try:
                        a = cres.library.get_pointer_to_function(f.name)
                    except Exception:           # noqa: BLE001 -- not every symbol is exported
                        a = 0
                    if a:
                        addrs.add((a, f.name))
t0 = time.clock_gettime(time.CLOCK_MONOTONIC)     # (perf's sample clock, see -k)
for _ in range(calls):
    go()
t1 = time.clock_gettime(time.CLOCK_MONOTONIC)
json.dump(dict(addrs=sorted(addrs), per_call_s=(t1 - t0) / calls, loop=[t0, t1]),
          open(out, "w"))
'''


def short(name: str) -> str:
    """``peelnet.stepper.advance`` from a mangled numba symbol (other names as they are)."""
    if not name.startswith("_ZN"):
        return name
    rest, out = name[3:], []
    while rest[:1].isdigit():
        k = re.match(r"\d+", rest).group(0)
        ln = int(k)
        out.append(rest[len(k):len(k) + ln])
        rest = rest[len(k) + ln:]
    return ".".join(o for o in out if o != "cpython") or name


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", type=int, default=24)
    ap.add_argument("--rtol", type=float, default=1e-3)
    ap.add_argument("--calls", type=int, default=30000)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--ladder", type=int, default=0, metavar="N",
                    help="profile topology_scaling's ladder array of N channels instead "
                         "(fill to 0.02 s, active set off)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        info = Path(tmp) / "addrs.json"
        data = Path(tmp) / "perf.data"
        env = dict(__import__("os").environ, NUMBA_CACHE_DIR=str(Path(tmp) / "cache"),
                   PYTHONPATH=str(HERE.parent))
        subprocess.run(["perf", "record", "-q", "-k", "CLOCK_MONOTONIC", "-F", "2000", "-o",
                        str(data), "--",
                        sys.executable, "-c", CHILD, str(args.cells), str(args.rtol),
                        str(args.calls), str(info), str(HERE), str(args.ladder)],
                       env=env, check=True)
        child = json.loads(info.read_text())
        script = subprocess.run(["perf", "script", "-i", str(data), "-F", "time,ip,sym,dso"],
                                capture_output=True, text=True, check=True).stdout
    starts = [a for a, _ in child["addrs"]]
    names = [n for _, n in child["addrs"]]
    recs = []
    for line in script.splitlines():
        p = line.split()
        if len(p) >= 2:
            recs.append((float(p[0].rstrip(":")), int(p[1], 16), " ".join(p[2:])))
    t0, t1 = child["loop"]                       # the timed loop only
    where = collections.Counter()
    total = 0
    for t, ip, rest in recs:
        if not t0 <= t <= t1:
            continue
        total += 1
        if "unknown" in rest or not rest.strip():
            k = bisect.bisect_right(starts, ip) - 1
            where["compiled"] += 1
            where["compiled: " + (short(names[k]) if k >= 0 else "?")] += 1
        elif "libpython" in rest:
            where["python"] += 1
        elif "numpy" in rest:
            where["numpy"] += 1
        elif "libc" in rest or "libm" in rest:
            where["libc/libm"] += 1
        else:
            where["other"] += 1
    shares = {k: v / max(total, 1) for k, v in where.most_common()}
    print(f"{args.cells} cells, rtol {args.rtol:g}: {1e3 * child['per_call_s']:.3f} ms per "
          f"call, {total} samples in the timed loop")
    for k, v in list(shares.items())[:args.top]:
        print(f"{100 * v:6.1f}%  {k}")
    out = HERE / "results" / "perf_profile.json"
    out.write_text(json.dumps(dict(cells=args.cells, rtol=args.rtol, calls=args.calls,
                                   per_call_s=child["per_call_s"], samples=total,
                                   shares=shares), indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
