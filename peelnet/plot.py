"""Pictures of a :class:`~peelnet.results.Result` (matplotlib, written as PNG / GIF).

* :func:`plot_profiles`  -- pressure and gap along channels at several times;
* :func:`plot_fronts`    -- front position versus time with the fitted sqrt(t) law;
* :func:`plot_boundary_flows` -- flow through every boundary node versus time;
* :func:`plot_network`   -- the network at one time, channels coloured by gap;
* :func:`animate_network` -- the same as an animated GIF (valves drawn open or closed);
* :func:`plot_valves`    -- valved channels' flows and valve closures, closing times marked;
* :func:`make_all`       -- everything above into a folder.

matplotlib is imported on first use with the non-interactive Agg backend.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["plot_profiles", "plot_fronts", "plot_boundary_flows", "plot_network",
           "animate_network", "make_all", "network_layout"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _pick(items, k=4):
    items = list(items)
    if len(items) <= k:
        return items
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, k)).astype(int))
    return [items[i] for i in idx]


def _stored(res):
    return [c for c, d in res.meta["channels"].items() if d.get("stored", True)
            and res.p_cells is not None]


def _time_indices(res, k=6):
    n = res.t.size
    if n <= k:
        return list(range(n))
    return list(np.unique(np.round(np.linspace(0, n - 1, k)).astype(int)))


def plot_profiles(res, path, channels=None):
    """Pressure (kPa) and gap (um) along up to four channels at six saved times."""
    plt = _plt()
    chans = _pick(channels or _stored(res))
    if not chans:
        return None
    fig, axes = plt.subplots(2, len(chans), figsize=(3.6 * len(chans) + 1, 6), squeeze=False,
                             sharex="col")
    ks = _time_indices(res)
    cmap = plt.get_cmap("viridis")
    for j, ch in enumerate(chans):
        z = res.z(ch) * 1e3
        p = res.pressure(ch)
        h = res.gap(ch)
        for n, k in enumerate(ks):
            col = cmap(n / max(len(ks) - 1, 1))
            axes[0, j].plot(z, p[k] / 1e3, color=col, label=f"t = {res.t[k]:.3g} s")
            axes[1, j].plot(z, h[k] * 1e6, color=col)
        axes[0, j].set_title(ch)
        axes[1, j].set_xlabel("z (mm)")
    axes[0, 0].set_ylabel("pressure (kPa)")
    axes[1, 0].set_ylabel("gap (um)")
    axes[0, -1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sqrt_fit(t, front, length=None):
    """Least-squares ``c`` in ``front = c sqrt(t)`` over times before arrival."""
    t = np.asarray(t, float)
    f = np.asarray(front, float)
    ok = np.isfinite(f) & (t > 0) & (f > 0)
    if length is not None:
        ok &= f < 0.95 * length
    if ok.sum() < 2:
        return math.nan
    s = np.sqrt(t[ok])
    return float(np.dot(s, f[ok]) / np.dot(s, s))


def plot_fronts(res, path, channels=None):
    """Front positions versus time, each with its fitted ``c sqrt(t)`` (dashed)."""
    plt = _plt()
    fronts = {}
    for ch in channels or _stored(res):
        f = res.front(ch)
        if np.any(np.isfinite(f) & (f > 0)):
            fronts[ch] = f
    chans = _pick(list(fronts), 6)
    fig, ax = plt.subplots(figsize=(6, 4))
    drawn = False
    for ch in chans:
        f = fronts[ch]
        L = res.meta["channels"][ch]["length"]
        line, = ax.plot(res.t, f * 1e3, label=ch)
        c = sqrt_fit(res.t, f, L)
        if math.isfinite(c):
            tt = np.linspace(0, res.t[-1], 200)
            ax.plot(tt, np.minimum(c * np.sqrt(tt), L) * 1e3, "--", color=line.get_color(),
                    lw=1, label=f"{c * 1e3:.3g} mm/sqrt(s) sqrt(t)")
        drawn = True
    if not drawn:
        ax.text(0.5, 0.5, "no dry front in this run", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("front position (mm)")
    if drawn:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def boundary_flows(res):
    """Flow into the network through every boundary node, at the saved times."""
    return {b: res.boundary_flow(b) for b in res.meta["boundaries"]}


def plot_boundary_flows(res, path):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for b, q in boundary_flows(res).items():
        ax.plot(res.t, q * 1e9 * 60, label=b)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("flow into the network (uL/min)")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def network_layout(meta) -> dict:
    """Node positions: from the scene when every node has one, else a networkx layout."""
    pos = {n: d.get("pos") for n, d in meta["nodes"].items()}
    if all(p is not None for p in pos.values()):
        return {n: tuple(p) for n, p in pos.items()}
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(meta["nodes"])
    g.add_edges_from((d["u"], d["v"]) for d in meta["edges"].values())
    return nx.kamada_kawai_layout(g) if len(g) <= 400 else nx.spring_layout(g, seed=1)


def _draw_network(ax, res, k, layout, norm, cmap):
    from matplotlib.collections import LineCollection

    segs, vals, mans = [], [], []
    stored = set(_stored(res))
    for e, d in res.meta["edges"].items():
        a, b = np.array(layout[d["u"]], float), np.array(layout[d["v"]], float)
        if d["kind"] == "channel" and e in stored:
            L = res.meta["channels"][e]["length"]
            zc = res.z(e) / L
            w = res.widths(e) / L
            h = res.gap(e)[k]
            for i in range(zc.size):
                s0, s1 = zc[i] - 0.5 * w[i], zc[i] + 0.5 * w[i]
                segs.append([a + s0 * (b - a), a + s1 * (b - a)])
                vals.append(h[i] * 1e6)
        else:
            mans.append([a, b])
    if mans:
        ax.add_collection(LineCollection(mans, colors="0.6", linewidths=3, zorder=1))
    lc = LineCollection(segs, cmap=cmap, norm=norm, linewidths=2.5, zorder=2)
    lc.set_array(np.array(vals))
    ax.add_collection(lc)
    _draw_valves(ax, res, k, layout)
    xy = np.array([layout[n] for n in res.meta["nodes"]], float)
    kinds = [d["kind"] for d in res.meta["nodes"].values()]
    colors = {"inlet": "tab:red", "outlet": "tab:blue", "junction": "k"}
    ax.scatter(xy[:, 0], xy[:, 1], s=[18 if kk != "junction" else 4 for kk in kinds],
               c=[colors[kk] for kk in kinds], zorder=3)
    _frame(ax, xy)
    ax.set_xticks([])
    ax.set_yticks([])
    return lc


def _draw_valves(ax, res, k, layout):
    """Valves as rings on their channels: filled when closed (closure >= 0.99)."""
    from .valves import CLOSED_AT

    for name, v in res.meta.get("valves", {}).items():
        d = res.meta["edges"][v["channel"]]
        a, b = np.array(layout[d["u"]], float), np.array(layout[d["v"]], float)
        L = res.meta["channels"][v["channel"]]["length"]
        o = res.meta["channels"][v["channel"]]["offset"]
        s = res.meta["z"][o + v["local_cell"]] / L
        xy = a + s * (b - a)
        closed = res.closure(name)[k] >= CLOSED_AT
        ax.scatter([xy[0]], [xy[1]], s=70, marker="o", zorder=4, linewidths=1.5,
                   edgecolors="tab:red", facecolors="tab:red" if closed else "white")


def plot_valves(res, path):
    """Flow through each valved channel and each valve's closure versus time, with the
    closing (and reopening) times marked."""
    plt = _plt()
    valves = res.valves
    if not valves:
        return None
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for name in valves:
        ch = res.meta["valves"][name]["channel"]
        line, = ax1.plot(res.t, res.flow(ch, "start") * 1e9 * 60, label=f"{ch} ({name})")
        ax2.plot(res.t, res.closure(name), color=line.get_color(), label=name)
        for ev in res.events.where(element=name):
            style = "--" if ev.kind == "valve_closed" else ":"
            for ax in (ax1, ax2):
                ax.axvline(ev.time, color=line.get_color(), ls=style, lw=0.8)
    ax1.set_ylabel("flow (uL/min)")
    ax2.set_ylabel("closure")
    ax2.set_xlabel("time (s)")
    ax2.set_ylim(-0.02, 1.02)
    ax1.legend(fontsize=7, ncol=2)
    ax1.set_title("valved channels (dashed: closed, dotted: reopened)", fontsize=9)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _figsize(layout, width=8.0):
    xy = np.array(list(layout.values()), float)
    w, h = max(np.ptp(xy[:, 0]), 1e-9), max(np.ptp(xy[:, 1]), 1e-9)
    ratio = min(max(h / w, 0.3), 1.2)
    return (width, max(2.6, width * ratio * 0.85 + 0.8))


def _frame(ax, xy):
    """Equal-aspect limits around the nodes (a straight line gets some height)."""
    w = max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1e-9)
    cx, cy = 0.5 * (xy[:, 0].max() + xy[:, 0].min()), 0.5 * (xy[:, 1].max() + xy[:, 1].min())
    hx = 0.5 * max(np.ptp(xy[:, 0]), 0.3 * w) * 1.08
    hy = 0.5 * max(np.ptp(xy[:, 1]), 0.3 * w) * 1.08
    ax.set_xlim(cx - hx, cx + hx)
    ax.set_ylim(cy - hy, cy + hy)
    ax.set_aspect("equal", adjustable="box")


def _gap_norm(res):
    import matplotlib.colors as mcolors

    hmax = 0.0
    for ch in _stored(res):
        hmax = max(hmax, float(np.nanmax(res.gap(ch))))
    return mcolors.Normalize(0.0, max(hmax * 1e6, 1e-3))


def plot_network(res, path, k=-1):
    """The network at saved time index ``k``, channels coloured by gap (um)."""
    plt = _plt()
    layout = network_layout(res.meta)
    norm = _gap_norm(res)
    fig, ax = plt.subplots(figsize=_figsize(layout))
    lc = _draw_network(ax, res, k, layout, norm, plt.get_cmap("magma"))
    fig.colorbar(lc, ax=ax, label="gap (um)", shrink=0.8)
    ax.set_title(f"t = {res.t[k]:.4g} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def animate_network(res, path, frames=40, fps=10):
    """Animated GIF of the network over the saved times (PillowWriter)."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    layout = network_layout(res.meta)
    norm = _gap_norm(res)
    ks = np.unique(np.round(np.linspace(0, res.t.size - 1, min(frames, res.t.size))).astype(int))
    fig, ax = plt.subplots(figsize=_figsize(layout, 6.5))
    cmap = plt.get_cmap("magma")
    lc = _draw_network(ax, res, int(ks[0]), layout, norm, cmap)
    fig.colorbar(lc, ax=ax, label="gap (um)", shrink=0.8)
    title = ax.set_title("")

    def update(frame):
        for c in list(ax.collections):
            c.remove()
        _draw_network(ax, res, int(ks[frame]), layout, norm, cmap)
        title.set_text(f"t = {res.t[ks[frame]]:.4g} s")
        return ax.collections

    anim = FuncAnimation(fig, update, frames=len(ks), blit=False)
    anim.save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def plot_beam(res, path, name=None):
    """Deflection of a beam at several times and its tip displacement versus time."""
    plt = _plt()
    t, x, w = res.deflection(name)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    cmap = plt.get_cmap("viridis")
    ks = _time_indices(res, 7)
    for j, k in enumerate(ks):
        ax1.plot(x * 1e3, w[k] * 1e3, color=cmap(j / max(len(ks) - 1, 1)),
                 label=f"t = {t[k]:.3g} s")
    ax1.set_xlabel("distance from the clamp (mm)")
    ax1.set_ylabel("deflection (mm)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(t, w[:, -1] * 1e3, "k-")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("tip displacement (mm)")
    ax2.grid(alpha=0.3)
    fig.suptitle(f"beam {name or next(iter(res.meta['beams']))}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_tip_comparison(results: dict, path):
    """Tip displacement versus time of several runs (label -> Result), with each run's
    half-rise time marked (the paper's dry versus pre-pressurised actuator)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, res in results.items():
        tip = res.tip()
        th = half_rise_time(res.t, tip)
        ax.plot(res.t, tip * 1e3, label=f"{label} (half rise {th:.3g} s)")
        ax.axvline(th, color=ax.lines[-1].get_color(), lw=0.7, ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tip displacement (mm)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def half_rise_time(t, y):
    """Time at which ``y`` first covers half its change from ``y[0]`` to ``y[-1]``
    (linear interpolation between saved times)."""
    half = y[0] + 0.5 * (y[-1] - y[0])
    up = y[-1] >= y[0]
    hit = np.nonzero(y >= half if up else y <= half)[0]
    if hit.size == 0 or hit[0] == 0:
        return float(t[0])
    k = hit[0]
    return float(t[k - 1] + (half - y[k - 1]) * (t[k] - t[k - 1]) / (y[k] - y[k - 1]))


def animate_beam(res, path, name=None, frames=40, fps=10):
    """Animated GIF of the beam's deflection."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    t, x, w = res.deflection(name)
    ks = np.unique(np.round(np.linspace(0, t.size - 1, min(frames, t.size))).astype(int))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    lim = max(float(np.max(np.abs(w))), 1e-12) * 1.1e3
    (line,) = ax.plot(x * 1e3, w[0] * 1e3, "C0-", lw=3)
    ax.set_xlim(0, x[-1] * 1e3)
    ax.set_ylim(-0.1 * lim, lim)
    ax.set_xlabel("distance from the clamp (mm)")
    ax.set_ylabel("deflection (mm)")
    ax.grid(alpha=0.3)
    title = ax.set_title("")

    def update(frame):
        line.set_ydata(w[ks[frame]] * 1e3)
        title.set_text(f"t = {t[ks[frame]]:.4g} s")
        return (line,)

    anim = FuncAnimation(fig, update, frames=len(ks), blit=False)
    anim.save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def make_all(res, outdir, gif=True, which=True) -> list:
    """Write the standard pictures of ``res`` into ``outdir``; returns the paths."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    names = {"profiles", "fronts", "flows", "network", "valves"} if which is True else \
        set(which or [])
    files = []
    if "profiles" in names and _stored(res):
        files.append(plot_profiles(res, outdir / "profiles.png"))
    if "fronts" in names and _stored(res):
        files.append(plot_fronts(res, outdir / "fronts.png"))
    if "flows" in names:
        files.append(plot_boundary_flows(res, outdir / "boundary_flows.png"))
    if "network" in names and _stored(res):
        files.append(plot_network(res, outdir / "network.png"))
    if res.valves and ("valves" in names or which is True):
        files.append(plot_valves(res, outdir / "valves.png"))
    for b in res.meta.get("beams", {}):
        files.append(plot_beam(res, outdir / f"beam_{b}.png", b))
        if gif and res.t.size > 2:
            files.append(animate_beam(res, outdir / f"beam_{b}.gif", b))
    if gif and _stored(res) and res.t.size > 2:
        files.append(animate_network(res, outdir / "network.gif"))
    for extra in res.extra.get("plots", []):
        files.append(extra)
    return [f for f in files if f is not None]


def plot_steady(sol, path):
    """Steady state: the network with channels coloured by mean gap and labelled flows."""
    plt = _plt()
    import matplotlib.colors as mcolors
    from matplotlib.collections import LineCollection

    net = sol.network
    meta = {"nodes": {n: {"pos": net.node(n).get("pos")} for n in net.nodes},
            "edges": {e: {"u": net.ends(e)[0], "v": net.ends(e)[1]} for e in net.edges}}
    layout = network_layout(meta)
    segs, vals, mans = [], [], []
    for e in net.edges:
        a, b = np.array(layout[net.ends(e)[0]], float), np.array(layout[net.ends(e)[1]], float)
        if net.edge(e)["kind"] == "channel":
            s = np.linspace(0, 1, 21)
            h = sol.gap(e, s * net.edge(e)["length"]) * 1e6
            for i in range(20):
                segs.append([a + s[i] * (b - a), a + s[i + 1] * (b - a)])
                vals.append(0.5 * (h[i] + h[i + 1]))
        else:
            mans.append([a, b])
    fig, ax = plt.subplots(figsize=(7, 5))
    if mans:
        ax.add_collection(LineCollection(mans, colors="0.6", linewidths=3))
    lc = LineCollection(segs, cmap="magma", norm=mcolors.Normalize(0, max(vals + [1e-3])),
                        linewidths=2.5)
    lc.set_array(np.array(vals))
    ax.add_collection(lc)
    xy = np.array([layout[n] for n in net.nodes], float)
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c="k")
    _frame(ax, xy)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(lc, ax=ax, label="steady gap (um)")
    ax.set_title("steady state")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
