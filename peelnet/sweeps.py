"""Parameter sweeps of a scene (or a network builder), serially or on Dask.

A sweep is a list of *cases*, each a mapping from scene keys (dotted, as in
``load_scene(overrides=...)``: ``"params.p_in"``, ``"channel.c1.length"``) to values
(numbers in SI or strings with units, ``"40 kPa"``). Cases come from a grid (every
combination of the listed values) or from random samples (``uniform:lo:hi``,
``normal:mean:sd``, with units allowed on the numbers). Each case runs as one task: the
steady state, or a transient run, reduced to a row of numbers (boundary flows, front
arrival times, run statistics, plus any ``metrics`` you pass).

Execution: serially for a single case (or ``workers=0``), else on a local Dask cluster
of worker processes (``dask.distributed.LocalCluster``), or on an existing cluster given
its scheduler address. Each worker process loads the numba kernels from the on-disk cache
once (``cache=True``) and keeps them for all its tasks; the table's ``compile_time``
column shows it. Rows are written to ``<out>/sweep.csv`` and one JSON file per case as
they arrive, so an interrupted sweep loses no finished case, and a rerun with the same
``out`` skips the cases already done. A failed case is a row with ``status = failed`` and
its error message.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import PeelnetError

__all__ = ["sweep", "SweepResult", "make_cases", "run_case", "cli_sweep"]


# --------------------------------------------------------------------------------------
# cases
# --------------------------------------------------------------------------------------
def _parse_dist(spec):
    """("uniform", lo, hi) / ("normal", mean, sd) from a tuple or 'uniform:lo:hi'."""
    if isinstance(spec, str) and ":" in spec and spec.split(":")[0] in ("uniform", "normal"):
        parts = spec.split(":")
        if len(parts) != 3:
            raise ValueError(f"random parameter {spec!r}: expected kind:a:b")
        return parts[0], parts[1], parts[2]
    if isinstance(spec, tuple) and len(spec) == 3 and spec[0] in ("uniform", "normal"):
        return spec
    return None


def _num_and_unit(v):
    """Split '0.25 mm' -> (0.25, 'mm'); a number -> (v, '')."""
    if isinstance(v, (int, float, np.floating, np.integer)):
        return float(v), ""
    s = str(v).strip()
    num, _, unit = s.partition(" ")
    try:
        return float(num), unit.strip()
    except ValueError:
        raise ValueError(f"random parameter bound {v!r}: expected a number with an optional "
                         f"unit") from None


def make_cases(params: dict, samples: int | None = None, seed: int = 0) -> list[dict]:
    """Cases of a sweep: the grid of all listed values, or ``samples`` random draws
    (random parameters need ``samples``; listed values are then cycled through)."""
    if not params:
        raise ValueError("sweep: no parameters given")
    dists = {k: _parse_dist(v) for k, v in params.items()}
    if any(d is not None for d in dists.values()):
        if not samples or samples < 1:
            raise ValueError("sweep: random parameters (uniform/normal) need samples >= 1")
        rng = np.random.default_rng(seed)
        cases = [dict() for _ in range(samples)]
        for k, d in dists.items():
            if d is None:
                vals = list(np.atleast_1d(params[k]).tolist()) \
                    if not isinstance(params[k], (list, tuple)) else list(params[k])
                for i, c in enumerate(cases):
                    c[k] = vals[i % len(vals)]
                continue
            kind, a, b = d
            (a, ua), (b, ub) = _num_and_unit(a), _num_and_unit(b)
            if ua != ub and ua and ub:
                raise ValueError(f"sweep: {k}: bounds in different units ({ua!r}, {ub!r})")
            unit = ua or ub
            draws = rng.uniform(a, b, samples) if kind == "uniform" else \
                rng.normal(a, b, samples)
            for c, x in zip(cases, draws):
                c[k] = f"{float(x)!r} {unit}" if unit else float(x)
        return cases
    keys = list(params)
    lists = []
    for k in keys:
        v = params[k]
        vals = list(v) if isinstance(v, (list, tuple, range, np.ndarray)) else [v]
        if not vals:
            raise ValueError(f"sweep: parameter {k!r} has no values")
        lists.append([x.item() if hasattr(x, "item") else x for x in vals])
    return [dict(zip(keys, combo)) for combo in itertools.product(*lists)]


def _case_id(case: dict) -> str:
    return hashlib.sha1(json.dumps(case, sort_keys=True, default=str).encode()).hexdigest()[:12]


# --------------------------------------------------------------------------------------
# one case (runs in the worker)
# --------------------------------------------------------------------------------------
def run_case(spec: dict) -> dict:
    """Run one case; returns its row (never raises: failures become rows)."""
    t0 = time.perf_counter()
    row = {"case": spec["index"], "id": spec["id"], **{k: _plain(v) for k, v in
                                                       spec["case"].items()}}
    try:
        row.update(_evaluate(spec))
        row["status"] = "ok"
        row["error"] = ""
    except Exception as exc:  # a failed case is reported, never lost
        row["status"] = "failed"
        row["error"] = f"{type(exc).__name__}: {exc}".replace("\n", " ")[:500]
        if not isinstance(exc, PeelnetError):
            row["error"] += " | " + traceback.format_exc(limit=2).splitlines()[-1][:200]
    row["task_wall_s"] = time.perf_counter() - t0
    return row


def _evaluate(spec):
    import peelnet as pn

    src = spec["scene"]
    case = spec["case"]
    run = {}
    if callable(src):
        built = src(**case)
        net = built.network if hasattr(built, "network") else built
        run = built.simulate_kwargs() if hasattr(built, "simulate_kwargs") else {}
    else:
        sc = pn.load_scene(src, overrides=case)
        net, run = sc.network, sc.simulate_kwargs()
    out = {}
    if spec["mode"] == "steady":
        sol = pn.steady(net)
        for n in net.nodes:
            if net.node(n)["kind"] in ("inlet", "outlet"):
                out[f"p_{n}"] = sol.pressure(n)
        for e in net.channels:
            out[f"q_{e}"] = sol.flow(e)
        res = sol
    else:
        kw = {k: v for k, v in run.items()}
        if spec.get("t_end") is not None:
            kw["t_end"] = spec["t_end"]
        if kw.get("t_end") is None:
            raise PeelnetError("no end time: give t_end or set run.t_end in the scene")
        kw.update(fields=False, progress=False)
        kw.pop("save", None)
        if spec.get("h5"):
            Path(spec["h5"]).parent.mkdir(parents=True, exist_ok=True)
            kw["out"] = spec["h5"]
        res = pn.simulate(net, **kw)
        st = res.stats
        out.update(steps=st["steps"], rejected=st["rejected"],
                   newton_iterations=st["newton_iterations"], wall_time=st["wall_time"],
                   compile_time=st["compile_time"], mass_balance_error=st["mass_balance_error"])
        for e in net.channels:
            out[f"q_{e}"] = float(res.flow(e, "end")[-1])
        for n in net.nodes:
            if net.node(n)["kind"] == "junction":
                t_arr = res.events.first("front_reached", n)
                if math.isfinite(t_arr):
                    out[f"arrival_{n}"] = t_arr
    if spec.get("metrics") is not None:
        extra = spec["metrics"](res, net)
        out.update({f"m_{k}": _plain(v) for k, v in extra.items()})
    return out


def _plain(v):
    if hasattr(v, "item"):
        return v.item()
    return v


# --------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """Rows of a sweep (one per case, in case order); no pandas needed.

    ``rows``: list of dicts; ``column(name)`` gives a numpy array (``nan`` where a row
    lacks it); ``ok`` / ``failed``: the rows by status; ``path``: the CSV file.
    """

    rows: list = field(default_factory=list)
    path: Path | None = None
    skipped: int = 0

    @property
    def columns(self) -> list:
        cols = []
        for r in self.rows:
            cols += [k for k in r if k not in cols]
        return cols

    def column(self, name) -> np.ndarray:
        if name not in self.columns:
            raise KeyError(f"no column {name!r}; columns: {', '.join(self.columns)}")
        vals = [r.get(name, math.nan) for r in self.rows]
        try:
            return np.array(vals, dtype=float)
        except (TypeError, ValueError):
            return np.array(vals, dtype=object)

    @property
    def ok(self) -> list:
        return [r for r in self.rows if r.get("status") == "ok"]

    @property
    def failed(self) -> list:
        return [r for r in self.rows if r.get("status") != "ok"]

    def __len__(self):
        return len(self.rows)

    def __repr__(self):
        return (f"<SweepResult: {len(self.rows)} cases, {len(self.failed)} failed, "
                f"{self.skipped} reused from an earlier run>")


def _write_csv(path, rows):
    cols = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in cols})
    tmp.replace(path)


# --------------------------------------------------------------------------------------
# the driver
# --------------------------------------------------------------------------------------
def sweep(scene, params: dict, *, samples: int | None = None, seed: int = 0,
          mode: str = "transient", t_end=None, out=None, h5: bool = False,
          workers: int | None = None, scheduler: str | None = None, metrics=None,
          progress: bool = False) -> SweepResult:
    """Run ``scene`` (a scene file, or a callable ``builder(**case)`` returning a Network
    or Scene) over the cases of ``params`` (see :func:`make_cases`).

    Parameters
    ----------
    mode : {"transient", "steady"}
    t_end : float, optional
        End time of each transient case (default: the scene's ``run.t_end``).
    out : path, optional
        Folder for ``sweep.csv``, ``cases/<id>.json`` (and ``cases/<id>.h5`` with ``h5``).
        With ``out``, cases already finished there are not run again.
    workers : int, optional
        Local Dask worker processes; ``0`` runs serially. Default: serial for one case,
        2 processes otherwise.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``); overrides ``workers``.
    metrics : callable, optional
        ``metrics(result, network) -> dict`` of extra numbers per case (columns ``m_*``);
        must be picklable for Dask (a module-level function).
    """
    if mode not in ("transient", "steady"):
        raise ValueError(f"sweep: mode must be 'transient' or 'steady', got {mode!r}")
    if not callable(scene):
        scene = str(scene)
        from .scene import load_scene

        load_scene(scene)                        # a bad scene fails here, once
    cases = make_cases(params, samples, seed)
    outdir = Path(out) if out is not None else None
    done = {}
    if outdir is not None:
        (outdir / "cases").mkdir(parents=True, exist_ok=True)
        for f in (outdir / "cases").glob("*.json"):
            try:
                r = json.loads(f.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if r.get("status") == "ok":
                done[r["id"]] = r
    specs, rows = [], {}
    for i, c in enumerate(cases):
        source = scene if isinstance(scene, str) else \
            f"{getattr(scene, '__module__', '')}.{getattr(scene, '__qualname__', repr(scene))}"
        cid = _case_id({"case": c, "mode": mode, "t_end": t_end, "scene": source})
        if cid in done:
            rows[i] = dict(done[cid], case=i)
            continue
        specs.append(dict(index=i, id=cid, case=c, scene=scene, mode=mode, t_end=t_end,
                          metrics=metrics,
                          h5=str(outdir / "cases" / f"{cid}.h5") if (h5 and outdir) else None))
    skipped = len(rows)

    def finish(row):
        rows[row["case"]] = row
        if outdir is not None:
            (outdir / "cases" / f"{row['id']}.json").write_text(json.dumps(row, default=str))
            _write_csv(outdir / "sweep.csv", [rows[k] for k in sorted(rows)])

    serial = scheduler is None and (workers == 0 or (workers is None and len(specs) <= 1))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), unit="case", desc="sweep")
    try:
        if serial:
            for s in specs:
                finish(run_case(s))
                if bar is not None:
                    bar.update()
        elif specs:
            _run_dask(specs, finish, workers, scheduler, bar)
    finally:
        if bar is not None:
            bar.close()
    if outdir is not None:
        _write_csv(outdir / "sweep.csv", [rows[k] for k in sorted(rows)])
    return SweepResult([rows[k] for k in sorted(rows)],
                       outdir / "sweep.csv" if outdir is not None else None, skipped)


def _run_dask(specs, finish, workers, scheduler, bar):
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise PeelnetError("parallel sweeps need dask.distributed: pip install "
                           "'peelnet[dask]' (or pass workers=0 to run serially)") from None
    cluster = None
    if scheduler is not None:
        client = Client(scheduler, timeout=30)
    else:
        cluster = LocalCluster(n_workers=workers or 2, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    try:
        futures = client.map(run_case, specs, pure=False)
        for fut in as_completed(futures):
            try:
                row = fut.result()
            except Exception as exc:            # the worker itself died
                spec = specs[futures.index(fut)]
                row = {"case": spec["index"], "id": spec["id"], **spec["case"],
                       "status": "failed", "error": f"worker failure: {exc}"}
            finish(row)
            if bar is not None:
                bar.update()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------
def _cli_values(text):
    if text.startswith(("uniform:", "normal:")):
        return text
    vals = []
    for v in text.split(","):
        v = v.strip()
        try:
            vals.append(float(v) if any(ch in v for ch in ".eE") else int(v))
        except ValueError:
            vals.append(v)
    return vals


def cli_sweep(args) -> int:
    params = {}
    for p in args.param:
        key, sep, vals = p.partition("=")
        if not sep or not key or not vals:
            raise ValueError(f"--param {p!r}: expected KEY=v1,v2,... or KEY=uniform:lo:hi")
        params[key.strip()] = _cli_values(vals)
    scene = Path(args.scene)
    out = Path(args.out) if args.out else Path("out") / f"{scene.stem}-sweep"
    res = sweep(str(scene), params, samples=args.samples, seed=args.seed,
                mode="steady" if args.steady else "transient", t_end=args.t_end, out=out,
                h5=args.h5, workers=args.workers, scheduler=args.scheduler,
                progress=sys.stderr.isatty() and not getattr(args, "quiet", False))
    print(f"{len(res)} cases ({res.skipped} already done, {len(res.failed)} failed) -> "
          f"{res.path}")
    for r in res.failed[:10]:
        print(f"  case {r['case']}: {r['error']}")
    return 0 if not res.failed else 1
