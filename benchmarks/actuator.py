"""The soft actuator's two experiments (the source paper's figure) and their convergence.

Runs ``networks/soft_actuator.toml`` (dry core, inlet step 0 -> 0.5 bar) and
``networks/soft_actuator_prepressurised.toml`` (steady state at 0.5 bar, step to 1 bar)
to 3000 s, reports each tip's half-rise time and their ratio, and checks them against
refined runs (twice the cells per channel, twice the beam samples, a tighter rtol).
Writes ``benchmarks/results/actuator.json``, ``actuator_tip.png`` and the pictures of
both runs (deflection snapshots, tip versus time, animations) into
``networks/figures/soft_actuator*/``.

    python benchmarks/actuator.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
ROOT = HERE.parent

import peelnet as pn  # noqa: E402
from peelnet.plot import animate_beam, half_rise_time, plot_beam, plot_tip_comparison  # noqa: E402

from _common import RESULTS, footer, write  # noqa: E402

T_END = 3000.0
SCENES = {"dry, 0 -> 0.5 bar": "soft_actuator",
          "pre-pressurised, 0.5 -> 1 bar": "soft_actuator_prepressurised"}


def run(scene, **over):
    sc = pn.load_scene(ROOT / "networks" / f"{scene}.toml")
    kw = sc.simulate_kwargs(t_end=T_END)
    kw.update(fields=False, save_at=np.linspace(0, T_END, 601))
    kw.update(over)
    t0 = time.perf_counter()
    res = pn.simulate(sc.network, **kw)
    return res, time.perf_counter() - t0


def main():
    out, results = {}, {}
    for label, scene in SCENES.items():
        res, wall = run(scene)
        results[label] = res
        th = half_rise_time(res.t, res.tip())
        row = dict(scene=scene, wall_s=wall, steps=res.stats["steps"],
                   tip_start_mm=1e3 * res.tip()[0], tip_end_mm=1e3 * res.tip()[-1],
                   half_rise_s=th, mass_balance_error=res.mass_balance_error())
        for name, over in (("cells x2", dict(cells=32)), ("beam samples x2",
                                                          dict(beam_samples=2000)),
                           ("rtol 1e-6", dict(rtol=1e-6))):
            r2, _ = run(scene, **over)
            row[f"half_rise_change_{name}"] = half_rise_time(r2.t, r2.tip()) / th - 1
        out[label] = row
        print(label, {k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()},
              flush=True)
        fig_dir = ROOT / "networks" / "figures" / scene
        fig_dir.mkdir(parents=True, exist_ok=True)
        plot_beam(res, fig_dir / "beam.png")
        animate_beam(res, fig_dir / "beam.gif", frames=30)
    labels = list(SCENES)
    out["ratio_half_rise_dry_over_pre"] = out[labels[0]]["half_rise_s"] / \
        out[labels[1]]["half_rise_s"]
    print(f"half-rise time: dry {out[labels[0]]['half_rise_s']:.1f} s, pre-pressurised "
          f"{out[labels[1]]['half_rise_s']:.2f} s, ratio {out['ratio_half_rise_dry_over_pre']:.1f}")
    plot_tip_comparison(results, RESULTS / "actuator_tip.png")
    plot_tip_comparison(results, ROOT / "networks" / "figures" / "soft_actuator" /
                        "tip_both.png")
    write("actuator", out)
    print(footer())


if __name__ == "__main__":
    main()
