"""The ``peelnet`` command line: ``run``, ``steady``, ``info``, ``plot`` (and ``sweep``).

Exit status: 0 success, 2 bad input (scene, arguments or files; one message, no
traceback), 3 solver failure (the partial result is saved), 130 interrupted (the results
file keeps every time saved so far).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from .errors import PeelnetError, SceneError, SolverError

EXIT_OK, EXIT_INPUT, EXIT_SOLVER, EXIT_INTERRUPT = 0, 2, 3, 130


def _fmt_time(s):
    return f"{s * 1e3:.1f} ms" if s < 1 else f"{s:.2f} s"


def _out_dir(args, scene_path) -> Path:
    d = Path(args.out) if args.out else Path("out") / Path(scene_path).stem
    d.mkdir(parents=True, exist_ok=True)
    return d


def _overrides(args):
    out = {}
    for item in getattr(args, "set", None) or []:
        if "=" not in item:
            raise SceneError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            v = json.loads(v)
        except json.JSONDecodeError:
            pass
        out[k.strip()] = v
    return out


def _load(args):
    from .scene import load_scene

    return load_scene(args.scene, overrides=_overrides(args) or None)


# ---------------------------------------------------------------------------------------

def _table(rows, header=None, indent="  ", left=1) -> list:
    """Lines of a text table: the first ``left`` columns (names) left-aligned, the
    values right-aligned."""
    rows = [list(map(str, r)) for r in rows]
    allr = ([list(header)] if header else []) + rows
    if not allr:
        return []
    widths = [max(len(r[k]) for r in allr) for k in range(len(allr[0]))]
    fmt = lambda r: indent + "  ".join(  # noqa: E731
        c.ljust(w) if k < left else c.rjust(w) for k, (c, w) in enumerate(zip(r, widths)))
    return [fmt(r) for r in allr]


def final_table(res, limit=20) -> list:
    """Lines of the end-of-run summary: every boundary node with its final pressure,
    flow into the network and volume taken in, then the final pressures of the other
    nodes (the first ``limit`` of them)."""
    from .units import format_si

    t = res.t[-1]
    kinds = {n: d["kind"] for n, d in res.meta["nodes"].items()}
    lines = [f"boundaries at t = {format_si(t, 's')} (flow into the network, positive in):"]
    lines += _table([[b, kinds.get(b, ""), format_si(res.node_pressure(b)[-1], "Pa"),
                      format_si(res.boundary_flow(b)[-1], "m^3/s"),
                      format_si(res.boundary_volume(b)[-1], "m^3")]
                     for b in res.meta["boundaries"]],
                    header=["node", "kind", "pressure", "flow in", "volume in"], left=2)
    inner = [n for n in res.nodes if n not in set(res.meta["boundaries"])]
    if inner:
        lines.append(f"node pressures at t = {format_si(t, 's')}:")
        lines += _table([[n, format_si(res.node_pressure(n)[-1], "Pa")]
                         for n in inner[:limit]])
        if len(inner) > limit:
            lines.append(f"  ... and {len(inner) - limit} more nodes (--limit N to show "
                         f"more; all values in result.h5)")
    return lines


def _n_saves(run):
    """Saved times of a scene's run; None for ``save = "steps"`` (not known before)."""
    from .scene import save_times

    spec = run.get("save")
    if spec == "steps":
        return None
    return 101 if spec is None else len(save_times(spec, run["t_end"]))


def _saves_text(n):
    return "every step saved" if n is None else f"{n} saved times"


#: ``peelnet info`` builds the discretisation (for its band and nonzeros) only below this
#: estimated size (bytes); above, it prints the counts and the estimate
INFO_DISCRETISE_LIMIT = 256 * 2 ** 20


def cmd_info(args) -> int:
    from .discretise import _fmt_bytes, default_memory_limit, discretise, memory_estimate
    from .linalg import make_plan

    sc = _load(args)
    net = sc.network
    kinds = {}
    for n in net.nodes:
        d = net.node(n)
        k = d["kind"] if d["kind"] != "inlet" else f"{d['control']}-controlled inlet"
        kinds[k] = kinds.get(k, 0) + 1
    print(f"scene: {sc.name}  ({args.scene})")
    if sc.description:
        print(f"  {sc.description}")
    print("nodes: " + ", ".join(f"{v} {k}{'s' if v > 1 else ''}" for k, v in kinds.items()))
    from .elements import EDGE_ELEMENTS

    chans = net.channels
    others = [(sum(net.edge(e)["kind"] == kind for e in net.edges), el.label)
              for kind, el in EDGE_ELEMENTS.items()]
    print(f"edges: {len(chans)} peeling channels (total length "
          f"{sum(net.edge(c)['length'] for c in chans) * 1e3:.4g} mm)" +
          "".join(f", {n} {label}" for n, label in others if n or label == "manifolds"))
    if net.valves:
        print(f"valves: {len(net.valves)} ({', '.join(list(net.valves)[:6])}"
              f"{' ...' if len(net.valves) > 6 else ''})")
    if net.beams:
        print(f"beams: {', '.join(net.beams)}")
    cells = args.cells or sc.run.get("cells", 64)
    n_saves = _n_saves(sc.run) if sc.run.get("t_end") else 1
    est = memory_estimate(net, cells, n_saved=101 if n_saves is None else n_saves)
    print(f"memory: about {_fmt_bytes(est['system'])} for the system, "
          f"{_fmt_bytes(est['results'])} for "
          f"{'101 saved times (every step is saved: more)' if n_saves is None else _saves_text(n_saves)} "
          f"(limit of a run: {_fmt_bytes(default_memory_limit())}, memory_limit= to change)")
    if est["system"] > INFO_DISCRETISE_LIMIT:
        # a mesh this large is only counted, never built (info must stay instant)
        print(f"discretisation: {est['cells']} cells (not built: above "
              f"{_fmt_bytes(INFO_DISCRETISE_LIMIT)})")
        bps = []
    else:
        sysm = discretise(net, cells)
        plan = make_plan(sysm.indptr, sysm.indices, sysm.n_cells, sysm.n_p, sysm.cell_offset)
        print(f"discretisation: {sysm.n_cells} cells, {len(sysm.free_nodes)} node unknowns, "
              f"{len(sysm.sealed)} sealed ends, {sysm.n} unknowns in all, Jacobian nnz "
              f"{sysm.nnz}, node Schur complement band {plan.kl}+{plan.ku}")
        bps = sorted({b for s in sysm.schedules.values() for b in s.breakpoints})
    if bps:
        print(f"schedule breakpoints (landed on): {', '.join(f'{b:g} s' for b in bps[:8])}"
              f"{' ...' if len(bps) > 8 else ''}")
    r = sc.run
    if r.get("t_end"):
        print(f"will compute: transient from t = 0 ({r.get('initial', 'dry')}) to "
              f"{r['t_end']:g} s, {r.get('method', 'bdf')}, rtol {r.get('rtol', 1e-4):g}, "
              f"{_saves_text(_n_saves(r))}")
    else:
        print("will compute: steady state only (no run.t_end)")
    o = sc.output
    print(f"outputs: fields {'all channels' if o.get('fields') is True else o.get('fields')}, "
          f"plots {o.get('plots')}, gif {o.get('gif')}, csv {o.get('csv')}")
    return EXIT_OK


def cmd_steady(args) -> int:
    from .steady_state import steady

    sc = _load(args)
    t0 = time.perf_counter()
    sol = steady(sc.network, t=args.time)
    wall = time.perf_counter() - t0
    out = _out_dir(args, args.scene)
    rows = [{"node": n, "pressure_Pa": sol.pressure(n)} for n in sc.network.nodes]
    erows = [{"edge": e, "flow_m3s": sol.flow(e)} for e in sc.network.edges]
    (out / "steady.json").write_text(json.dumps({"nodes": rows, "edges": erows,
                                                 "iterations": sol.iterations,
                                                 "residual": sol.residual, "wall_s": wall},
                                                indent=1))
    if not args.quiet:
        from .units import format_si

        print(f"steady state of {sc.name}: {sol.iterations} Newton iterations, relative "
              f"imbalance {sol.residual:.1e}, {_fmt_time(wall)}")
        for line in _table([[r["node"], format_si(r["pressure_Pa"], "Pa")]
                            for r in rows[: args.limit]] +
                           [[r["edge"], format_si(r["flow_m3s"], "m^3/s")]
                            for r in erows[: args.limit]]):
            print(line)
        if len(rows) + len(erows) > 2 * args.limit:
            print(f"  ... (all values in {out / 'steady.json'})")
    if args.plot:
        from .plot import plot_steady

        plot_steady(sol, out / "steady_network.png")
    print(f"wrote {out / 'steady.json'}")
    return EXIT_OK


def cmd_run(args) -> int:
    from .transient import simulate

    sc = _load(args)
    kw = sc.simulate_kwargs(t_end=args.t_end, cells=args.cells, rtol=args.rtol,
                            method=args.method)
    t_end = kw.pop("t_end", None)
    if t_end is None:
        raise SceneError("no end time: give run.t_end in the scene or --t-end", args.scene)
    out = _out_dir(args, args.scene)
    h5 = out / "result.h5"
    quiet = args.quiet or not sys.stderr.isatty()
    if not args.quiet:
        print(f"running {sc.name}: {len(sc.network.channels)} channels to t = {t_end:g} s; "
              f"results -> {h5}", flush=True)
    try:
        res = simulate(sc.network, t_end, out=h5, progress=not quiet, scene_text=sc.text,
                       wall_time=args.wall_time, max_steps=args.max_steps, **kw)
    except SolverError as exc:
        print(f"peelnet: {exc}", file=sys.stderr)
        r = exc.result
        if r is not None:
            print(f"peelnet: {r.t.size} saved times up to t = {r.t[-1]:g} s kept in {h5}",
                  file=sys.stderr)
        return EXIT_SOLVER
    except KeyboardInterrupt as exc:
        r = getattr(exc, "result", None)
        n = r.t.size if r is not None else 0
        tt = r.t[-1] if r is not None and n else 0.0
        print(f"\npeelnet: interrupted; {n} saved times up to t = {tt:g} s kept in {h5}",
              file=sys.stderr)
        return EXIT_INTERRUPT
    from .units import format_si

    st = res.stats
    files = [h5]
    if args.csv or sc.output.get("csv"):
        res.to_csv(out / "series.csv", events_path=out / "events.csv")
        files += [out / "series.csv", out / "events.csv"]
    plots = sc.output.get("plots", True) if args.plot is None else args.plot
    if plots:
        from .plot import make_all

        files += make_all(res, out, gif=sc.output.get("gif", True) and not args.no_gif,
                          which=plots)
    if not args.quiet:
        print(f"done ({res.status}): t = {res.t[-1]:g} s, {st['steps']} steps "
              f"({st['rejected']} rejected), {st['newton_iterations']} Newton iterations, "
              f"{st['jacobians']} Jacobians; wall {_fmt_time(st['wall_time'])} "
              f"(compile/cache load {_fmt_time(st['compile_time'])}); mass-balance error "
              f"{st['mass_balance_error']:.1e}")
        for b in res.meta.get("beams", {}):
            tip = res.tip(b)
            print(f"beam {b!r}: tip {format_si(tip[0], 'm')} -> {format_si(tip[-1], 'm')}")
        if len(res.events):
            print(f"events: {len(res.events)} (first: {res.events[0].kind} "
                  f"{res.events[0].element} at {format_si(res.events[0].time, 's')})")
        print("wrote " + ", ".join(str(f) for f in files))
        for line in final_table(res, args.limit):
            print(line)
    return EXIT_OK


def cmd_plot(args) -> int:
    from .plot import make_all
    from .results import load

    res = load(args.result)
    out = Path(args.out) if args.out else Path(args.result).parent
    files = make_all(res, out, gif=not args.no_gif)
    print(f"{res!r}\nwrote " + ", ".join(str(f) for f in files))
    return EXIT_OK


def cmd_sweep(args) -> int:
    from .sweeps import cli_sweep

    return cli_sweep(args)


# ---------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="peelnet", description="Viscous peeling in networks of "
                                "soft microchannels: steady and transient simulation.")
    p.add_argument("--version", action="version", version=f"peelnet {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def scene_args(sp):
        sp.add_argument("scene", help="scene file (TOML)")
        sp.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a scene value, e.g. --set params.p_in='\"40 kPa\"' "
                             "or --set run.t_end=0.1 (repeatable)")

    sp = sub.add_parser("run", help="run the transient simulation of a scene",
                        description="Run the transient simulation; writes result.h5 (as the "
                        "run goes), pictures and optionally CSV into --out.")
    scene_args(sp)
    sp.add_argument("--out", help="output folder (default out/<scene>)")
    sp.add_argument("--t-end", type=float, help="end time (s), overrides the scene")
    sp.add_argument("--cells", type=int, help="cells per channel, overrides the scene")
    sp.add_argument("--rtol", type=float, help="relative tolerance, overrides the scene")
    sp.add_argument("--method", choices=["bdf", "bdf2", "euler"], help="time integrator")
    sp.add_argument("--plot", dest="plot", action="store_true", default=None,
                    help="write pictures (default: as the scene asks)")
    sp.add_argument("--no-plot", dest="plot", action="store_false", help="no pictures")
    sp.add_argument("--no-gif", action="store_true", help="no animation")
    sp.add_argument("--csv", action="store_true",
                    help="also write series.csv (time series) and events.csv")
    sp.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    sp.add_argument("--wall-time", type=float, help="stop cleanly after this many seconds")
    sp.add_argument("--max-steps", type=int, help="stop cleanly after this many steps")
    sp.add_argument("--limit", type=int, default=20,
                    help="node pressures listed in the final table (default 20)")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("steady", help="solve the steady state of a scene",
                        description="Solve the steady state (boundary values at --time).")
    scene_args(sp)
    sp.add_argument("--out", help="output folder (default out/<scene>)")
    sp.add_argument("--time", type=float, default=0.0, help="time of the boundary values (s)")
    sp.add_argument("--plot", action="store_true", help="write a picture of the network")
    sp.add_argument("--limit", type=int, default=20, help="rows printed per table")
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(func=cmd_steady)

    sp = sub.add_parser("info", help="what a scene contains and what will be computed",
                        description="Describe a scene: elements, cells, unknowns, settings.")
    scene_args(sp)
    sp.add_argument("--cells", type=int, help="cells per channel")
    sp.set_defaults(func=cmd_info)

    sp = sub.add_parser("plot", help="pictures from a result file",
                        description="Write the standard pictures of a result file.")
    sp.add_argument("result", help="result file (HDF5) written by 'peelnet run'")
    sp.add_argument("--out", help="folder (default: next to the result)")
    sp.add_argument("--no-gif", action="store_true", help="no animation")
    sp.set_defaults(func=cmd_plot)

    sp = sub.add_parser("sweep", help="parameter sweep of a scene (serial or on Dask)",
                        description="Run a scene over a grid or random sample of parameters.")
    scene_args(sp)
    sp.add_argument("--param", action="append", required=True, metavar="KEY=VALUES",
                    help="KEY=v1,v2,... (grid) or KEY=uniform:lo:hi / normal:mean:sd "
                         "(random); repeatable")
    sp.add_argument("--samples", type=int, help="random samples (with uniform/normal params)")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--out", help="output folder (default out/<scene>-sweep)")
    sp.add_argument("--steady", action="store_true", help="steady state per case")
    sp.add_argument("--t-end", type=float, help="end time (s) per case")
    sp.add_argument("--workers", type=int, default=None,
                    help="local Dask worker processes (default: serial for one case, "
                         "2 for more)")
    sp.add_argument("--scheduler", help="address of an existing Dask scheduler")
    sp.add_argument("--h5", action="store_true", help="keep a result file per case")
    sp.set_defaults(func=cmd_sweep)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except SceneError as exc:
        print(f"peelnet: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except PeelnetError as exc:
        print(f"peelnet: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except (OSError, ValueError) as exc:
        print(f"peelnet: {exc}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
