"""Calibration from flow-pressure curves, as the source paper calibrates its channels.

1. Single channel (L = 20 mm, r = 0.25 mm, a = 2.11 mm^2/MPa, water): flows from the
   exact steady flux at 12 inlet pressures 5-50 kPa with 2% Gaussian noise, fitted by
   ``pn.fit_flow_curve`` over ``--draws`` seeds: bias, scatter of the recovered
   compliance against the mean reported standard error, and the coverage of the 95%
   Student intervals; the same with the pre-wet gap (h0 = 2 um) fitted too.
2. The 120-channel array (``networks/array120.toml``): its inlet flow and the flow of
   channel c60 at 10, 20, 30, 40 kPa with 2% noise, fitted by ``pn.fit_steady_flows`` for
   ``defaults.channel.compliance`` from a start 15% low.

Writes ``benchmarks/results/calibration.json``.

    python benchmarks/calibration.py [--draws 200]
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
from peelnet.gap import GapLaw  # noqa: E402

from _common import footer, write  # noqa: E402

R, L, MU, A, H0 = 0.25e-3, 20e-3, 1e-3, 2.11e-12, 2e-6


def single(draws, fit_prewet):
    from scipy.stats import t as student

    p = np.linspace(5e3, 50e3, 12)
    h0 = H0 if fit_prewet else 0.0
    q = GapLaw(R, A, MU, prewet=h0).steady_flux(p, 0 * p, L)
    fits, t0 = [], time.perf_counter()
    for s in range(draws):
        rng = np.random.default_rng(s)
        fits.append(pn.fit_flow_curve(p, q * (1 + 0.02 * rng.standard_normal(p.size)), L, R,
                                      MU, fit_prewet=fit_prewet))
    wall = (time.perf_counter() - t0) / draws
    k = 2 if fit_prewet else 1
    tq = student.ppf(0.975, p.size - k)
    out = {"points": p.size, "noise": 0.02, "draws": draws, "fit_s": wall}
    for name, truth in (("compliance", A), ("prewet", h0))[:k]:
        v = np.array([getattr(f, name) for f in fits])
        se = np.array([getattr(f, f"{name}_err") for f in fits])
        out[name] = {"truth": truth, "mean": float(v.mean()),
                     "bias_over_se": float((v.mean() - truth) / (v.std(ddof=1) /
                                                                  np.sqrt(draws))),
                     "scatter_rel": float(v.std(ddof=1) / truth),
                     "mean_se_rel": float(se.mean() / truth),
                     "scatter_over_mean_se": float(v.std(ddof=1) / se.mean()),
                     "coverage_95": float(np.mean(np.abs(v - truth) < tq * se))}
    return out


def array():
    from peelnet.scene import load_scene

    scene = HERE.parent / "networks" / "array120.toml"
    rng = np.random.default_rng(2)
    meas = []
    for p in (10e3, 20e3, 30e3, 40e3):
        sol = pn.steady(load_scene(scene, overrides={"inlet.in.pressure": p}).network)
        flows = {"in": sol.flow("mi0"), "c60": sol.flow("c60")}
        meas.append(({"inlet.in.pressure": p},
                     {k: v * (1 + 0.02 * rng.standard_normal()) for k, v in flows.items()}))
    t0 = time.perf_counter()
    fit = pn.fit_steady_flows(scene, {"defaults.channel.compliance": 0.85 * A}, meas)
    key = "defaults.channel.compliance"
    return {"truth": A, "start": 0.85 * A, "value": fit.values[key], "se": fit.errors[key],
            "error_over_se": (fit.values[key] - A) / fit.errors[key], "flows": fit.n,
            "rms": fit.rms, "wall_s": time.perf_counter() - t0}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=200)
    args = ap.parse_args()
    out = {"single": single(args.draws, False), "single_prewet": single(args.draws, True),
           "array120": array()}
    for k, v in out.items():
        print(k, v, flush=True)
    write("calibration", out)
    print(footer())


if __name__ == "__main__":
    main()
