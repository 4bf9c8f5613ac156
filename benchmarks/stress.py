"""Stress suite, long variants, and the outcome table of issue 6.

Runs every scene of ``tests/stress_scenes.py`` (the tests run short variants) plus a
syringe pump into a sealed dry channel and the 1e6-step long run; prints and writes
the table: outcome, steps, worst mass-balance
error, worst bound violation (discrete maximum principle, relative to the pressure
span; with method bdf, which does not guarantee it, and with euler, which does), the
smallest gap area, and the run time; then a sealed serpentine (3-6 segments) filled from
dry for 10 s at rtol 1e-3..1e-5. Writes ``benchmarks/results/stress.json``.

    python benchmarks/stress.py            # ~2 minutes
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from stress_scenes import SCENES, long_run, pump_dead_end, run_and_check  # noqa: E402
from test_stress import _serpentine  # noqa: E402

from _common import footer, write  # noqa: E402


def fmt(v, spec=".2g"):
    return "-" if v is None else (format(v, spec) if isinstance(v, float) else str(v))


def main():
    rows = []
    scenes = dict(SCENES)
    scenes["pump into sealed channel"] = pump_dead_end
    scenes["long run 1e6 steps"] = lambda: long_run(1_000_000)
    for name, build in scenes.items():
        net, kw, checks = build()
        row = {"scene": name}
        for method in ("bdf", "euler"):
            if method == "euler" and name.startswith("long run"):
                continue
            _, out = run_and_check(net, kw, checks, method=kw.get("method", method))
            row[method] = out
        rows.append(row)
        b = row["bdf"]
        e = row.get("euler", {})
        print(f"{name:28s} {b['outcome']:11s} steps {fmt(b.get('steps'))}  mass "
              f"{fmt(b.get('mass_balance'))}  dmp(bdf) "
              f"{fmt(b.get('dmp_violation'))}  dmp(euler) {fmt(e.get('dmp_violation'))}  "
              f"min A {fmt(b.get('min_area'))}  {fmt(b['wall'], '.2f')} s", flush=True)
    serp = []
    for segments in (3, 4, 5, 6):
        for rtol in (1e-3, 1e-4, 1e-5):
            net = _serpentine(segments)
            _, out = run_and_check(net, dict(t_end=10.0, rtol=rtol, fields=False,
                                             save_at=np.linspace(0, 10, 11)), {})
            serp.append(dict(segments=segments, rtol=rtol, **out))
            print(f"serpentine {segments} segments, rtol {rtol:g}: {out['outcome']}, steps "
                  f"{fmt(out.get('steps'))}, mass {fmt(out.get('mass_balance'))}", flush=True)
    write("stress", {"rows": rows, "serpentine_dry_fill": serp})
    print(footer())


if __name__ == "__main__":
    main()
