"""Shared helpers of the benchmark scripts: timing, environment footer, JSON, plots."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"

#: the step-economics single channel (issue 13): L, r, a, mu, p0, contact gap (SI)
CHANNEL = dict(L=50e-3, r=0.25e-3, a=2.11e-12, mu=1e-3, p0=30e3, contact_gap=1e-13)


def channel_case():
    """``(network, t_end)`` of the dry full-law single channel of ``sundials_wp.py``,
    ``compare_commits.py`` and ``perf_profile.py`` (:data:`CHANNEL`, a sealed end), with
    ``t_end`` the time the exact front reaches 0.8 L. Public API only, so a child process
    timing an old commit can build it too."""
    import peelnet as pn
    from peelnet.reference import Similarity

    c = CHANNEL
    t_end = float((0.8 * c["L"] / Similarity(c["p0"], c["r"], c["a"], c["mu"]).eta_f) ** 2)
    net = pn.Network(viscosity=c["mu"], contact_gap=c["contact_gap"])
    net.add_inlet("in", pressure=c["p0"])
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=c["L"], radius=c["r"], compliance=c["a"])
    return net, t_end


def median_time(fn, repeat=5, min_time=0.0):
    """Median wall time of ``fn()`` over ``repeat`` calls (and its last return value)."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
        if min_time and sum(times) > min_time and len(times) >= 1:
            break
    return statistics.median(times), out


def environment() -> dict:
    import numba
    import scipy

    import peelnet

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = "?"
    return {
        "peelnet": peelnet.__version__, "commit": commit, "python": sys.version.split()[0],
        "numpy": np.__version__, "scipy": scipy.__version__, "numba": numba.__version__,
        "machine": platform.machine(), "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def write(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = dict(payload, environment=environment())
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=1, default=_default))
    return path


def _default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def footer(env=None) -> str:
    env = env or environment()
    return (f"peelnet {env['peelnet']} ({env['commit']}), Python {env['python']}, numpy "
            f"{env['numpy']}, scipy {env['scipy']}, numba {env['numba']}, {env['cpus']} CPUs, "
            f"{env['date']}")


def time_at_error(errors, times, target):
    """Wall time at which a method reaches ``target`` error: log-log interpolation along
    its Pareto front (fastest run achieving each error). ``nan`` if never reached."""
    e = np.asarray(errors, float)
    t = np.asarray(times, float)
    ok = np.isfinite(e) & np.isfinite(t)
    e, t = e[ok], t[ok]
    if e.size == 0 or e.min() > target:
        return float("nan")
    order = np.argsort(t)
    e, t = e[order], t[order]
    front_e, front_t = [], []
    best = np.inf
    for ei, ti in zip(e, t):
        if ei < best:
            best = ei
            front_e.append(ei)
            front_t.append(ti)
    fe, ft = np.log(front_e), np.log(front_t)
    k = int(np.argmax(np.array(front_e) <= target))
    if k == 0:
        return float(front_t[0])
    # interpolate between the last point above and the first point below the target
    w = (np.log(target) - fe[k - 1]) / (fe[k] - fe[k - 1])
    return float(np.exp(ft[k - 1] + w * (ft[k] - ft[k - 1])))


def cold_and_warm_import(code: str):
    """Wall time of ``python -c code`` with an empty numba cache, then with it filled."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        out = []
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", code], env=env, check=True,
                           capture_output=True)
            out.append(time.perf_counter() - t0)
    return out
