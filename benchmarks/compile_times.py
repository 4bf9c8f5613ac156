"""Compile time per compiled function of one cold-cache run (numba's event API).

Run it with a fresh cache folder (a fresh folder is a cold start):

    NUMBA_CACHE_DIR=/tmp/cold_$RANDOM PYTHONPATH=. python benchmarks/compile_times.py \
        [networks/single_channel.toml]

Times are the compiling thread's CPU time (less sensitive to a shared machine than wall
time). ``self`` is a function's compile minus the compiles nested in it (its callees
compile while it is typed); ``llvm`` is the time it held numba's LLVM lock (optimising
and emitting its module, with every callee linked in); ``incl`` counts the nested
compiles too. ``n`` is the number of specialisations compiled.
"""
import sys, time, json, os
from collections import defaultdict
from numba.core import event as ev

recs = []   # (t, kind, status, name)

class L(ev.Listener):
    def on_start(self, e):
        recs.append((time.thread_time(), e.kind, 0, _name(e)))
    def on_end(self, e):
        recs.append((time.thread_time(), e.kind, 1, _name(e)))

def _name(e):
    d = e.data or {}
    disp = d.get("dispatcher")
    if disp is not None:
        f = disp.py_func
        return f"{(f.__module__ or '?').split('.')[-1]}.{f.__name__}"
    return ""

lis = L()
for k in ("numba:compile", "numba:llvm_lock"):
    ev.register(k, lis)

t0 = time.perf_counter()
import peelnet as pn
t_imp = time.perf_counter() - t0
from pathlib import Path
sc = pn.load_scene(sys.argv[1] if len(sys.argv) > 1 else
                  str(Path(__file__).resolve().parent.parent / "networks" / "single_channel.toml"))
kw = sc.simulate_kwargs()
t1 = time.perf_counter(); c1 = time.process_time()
res = pn.simulate(sc.network, **kw)
t_sim = time.perf_counter() - t1; c_sim = time.process_time() - c1
print(f"import {t_imp:.2f} s, simulate {t_sim:.2f} s wall {c_sim:.2f} s cpu, compile_time stat {res.stats['compile_time']:.2f}, steps {res.stats['steps']}")

# per-function inclusive / exclusive (compile), and exclusive llvm time
stack = []
incl = defaultdict(float); excl = defaultdict(float); llvm = defaultdict(float); ncomp = defaultdict(int)
child_time = []
llvm_stack = []
cur = []  # compile stack names
for t, kind, st, name in recs:
    if kind == "numba:compile":
        if st == 0:
            stack.append([name, t, 0.0, 0.0])   # name, start, child compile time, child llvm (not used)
        else:
            nm, ts, ch, _ = stack.pop()
            dt = t - ts
            incl[nm] += dt; excl[nm] += dt - ch; ncomp[nm] += 1
            if stack:
                stack[-1][2] += dt
    elif kind == "numba:llvm_lock":
        if st == 0:
            llvm_stack.append((t, stack[-1][0] if stack else "?", ))
        else:
            ts, nm = llvm_stack.pop()
            if not llvm_stack:
                llvm[nm] += t - ts
tot = sum(excl.values())
print(f"total compile (sum of exclusive) {tot:.2f} s; llvm (outermost lock, by compiling fn) {sum(llvm.values()):.2f} s")
rows = sorted(excl, key=lambda n: -excl[n])
print(f"{'function':40s} {'n':>3s} {'self s':>8s} {'llvm s':>8s} {'incl s':>8s}")
for n in rows[:30]:
    print(f"{n:40s} {ncomp[n]:3d} {excl[n]:8.2f} {llvm[n]:8.2f} {incl[n]:8.2f}")
if os.environ.get("PROF_OUT"):
    with open(os.environ["PROF_OUT"], "w") as fh:
        json.dump(dict(excl=excl, llvm=llvm, incl=incl, n=ncomp, sim=t_sim), fh)
