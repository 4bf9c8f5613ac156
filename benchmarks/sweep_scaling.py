"""Wall time of a 16-case sweep on 1 and 2 local Dask worker processes (and serial).

Cases: the 120-channel array fill to 0.3 s at 16 inlet pressures (20-35 kPa). Each
configuration runs once, side by side in one process, after a warm-up that fills the
numba cache; the cluster start-up is included (it is part of what a user waits for) and
also reported apart. Writes ``benchmarks/results/sweep_scaling.json``.

    python benchmarks/sweep_scaling.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import peelnet as pn  # noqa: E402

from _common import footer, write  # noqa: E402

SCENE = HERE.parent / "networks" / "array120.toml"


def main():
    pn.simulate(pn.load_scene(SCENE).network, 0.01, cells=32)      # numba cache filled
    params = {"inlet.in.pressure": [f"{p:.0f} kPa" for p in np.linspace(20, 35, 16)]}
    out = {}
    for label, kw in (("serial", dict(workers=0)), ("1 worker", dict(workers=1)),
                      ("2 workers", dict(workers=2))):
        t0 = time.perf_counter()
        res = pn.sweep(SCENE, params, t_end=0.3, **kw)
        wall = time.perf_counter() - t0
        task = float(np.sum(res.column("task_wall_s")))
        out[label] = dict(wall_s=wall, sum_task_s=task, failed=len(res.failed),
                          compile_or_cache_load_s=float(np.max(res.column("compile_time"))))
        print(f"{label:10s}: wall {wall:6.1f} s, sum of task times {task:6.1f} s, "
              f"failed {len(res.failed)}", flush=True)
    out["speedup_2_over_1"] = out["1 worker"]["wall_s"] / out["2 workers"]["wall_s"]
    print(f"2 workers / 1 worker speed-up: {out['speedup_2_over_1']:.2f}x")
    write("sweep_scaling", out)
    print(footer())


if __name__ == "__main__":
    main()
