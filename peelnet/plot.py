"""Pictures of a :class:`~peelnet.results.Result` (matplotlib, written as PNG / GIF).

* :func:`plot_profiles`  -- pressure and gap along channels at several times;
* :func:`plot_fronts`    -- front positions versus time, each with its fitted
  ``c sqrt(t - t0)`` from its own filling start, front arrivals marked;
* :func:`plot_boundary_flows` -- flow through every boundary node versus time;
* :func:`plot_pressures` -- pressure of inlets and junctions versus time;
* :func:`plot_network`   -- the network at one time, channels coloured by gap, nodes
  labelled, a legend of node kinds and valves, a scale bar;
* :func:`animate_network` -- the same as an animated GIF (valves drawn open or closed);
* :func:`plot_valves`    -- valved channels' flows and valve closures, closing times marked;
* :func:`make_all`       -- everything above into a folder.

Each ``plot_*`` function writes to ``path`` and returns it, or returns the
:class:`~matplotlib.figure.Figure` when ``path`` is None.

Units: every axis takes the SI prefix that suits its data (:func:`peelnet.units.axis_unit`;
flows in L/s and its prefixes, like the inputs). Figures are
:class:`matplotlib.figure.Figure` objects on their own Agg canvas: nothing here touches
pyplot's global state or the user's backend.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .units import axis_unit, format_si

__all__ = ["plot_profiles", "plot_fronts", "plot_boundary_flows", "plot_pressures",
           "plot_network", "animate_network", "plot_valves", "plot_beam", "animate_beam",
           "plot_tip_comparison", "make_all", "network_layout", "front_fit", "pick"]

DPI = 110


def _figure(figsize, layout="constrained"):
    """A figure on its own Agg canvas (no pyplot, no global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path, dpi=DPI):
    """Write ``fig`` to ``path`` and return the path; with ``path=None`` return the
    figure itself (to inspect or to save elsewhere)."""
    if path is None:
        return fig
    fig.savefig(path, dpi=dpi)
    return path


def _cmap(name):
    from matplotlib import colormaps

    return colormaps[name]


def _write_gif(fig, draw, n, path, fps):
    """Render frame ``k`` with ``draw(k)`` for ``k < n`` and write them as a GIF."""
    from PIL import Image

    frames = []
    for k in range(n):
        draw(k)
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
    frames[0].save(path, save_all=True, append_images=frames[1:],
                   duration=max(int(round(1000 / fps)), 20), loop=0)
    return path


def pick(items, k=4, first=()):
    """Up to ``k`` of ``items``, deterministically, in their own order: the members of
    ``first`` (say the channels leaving an inlet: the root of a tree) come first, the
    rest are spread evenly over the list (its first and last included)."""
    items = list(items)
    if len(items) <= k:
        return items
    firsts = [i for i in items if i in set(first)][:k]
    rest = [i for i in items if i not in set(firsts)]
    m = k - len(firsts)
    chosen = set(firsts)
    if m > 0 and rest:
        idx = np.unique(np.round(np.linspace(0, len(rest) - 1, min(m, len(rest)))).astype(int))
        chosen |= {rest[i] for i in idx}
    return [i for i in items if i in chosen]


def _roots(res):
    """Channels with an end at an inlet (the roots of the network's trees)."""
    inlets = {n for n, d in res.meta["nodes"].items() if d["kind"] == "inlet"}
    return [c for c, d in res.meta["channels"].items() if d["u"] in inlets or d["v"] in inlets]


def _stored(res):
    return [c for c, d in res.meta["channels"].items() if d.get("stored", True)
            and res.p_cells is not None]


def _time_indices(res, k=6):
    n = res.t.size
    if n <= k:
        return list(range(n))
    return list(np.unique(np.round(np.linspace(0, n - 1, k)).astype(int)))


def plot_profiles(res, path, channels=None):
    """Pressure and gap along up to four channels at six saved times."""
    chans = pick(channels or _stored(res), 4, first=_roots(res))
    if not chans:
        return None
    fig = _figure((3.6 * len(chans) + 1, 6))
    axes = fig.subplots(2, len(chans), squeeze=False, sharex="col")
    ks = _time_indices(res)
    cmap = _cmap("viridis")
    pm, pu = axis_unit([res.pressure(c) for c in chans], "Pa")
    hm, hu = axis_unit([res.gap(c) for c in chans], "m")
    for j, ch in enumerate(chans):
        zm, zu = axis_unit(res.meta["channels"][ch]["length"], "m")
        z = res.z(ch) * zm
        p = res.pressure(ch)
        h = res.gap(ch)
        for n, k in enumerate(ks):
            col = cmap(n / max(len(ks) - 1, 1))
            axes[0, j].plot(z, p[k] * pm, color=col, label=f"t = {format_si(res.t[k], 's')}")
            axes[1, j].plot(z, h[k] * hm, color=col)
        axes[0, j].set_title(ch)
        axes[1, j].set_xlabel(f"distance from {res.meta['channels'][ch]['u']} ({zu})")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(f"pressure ({pu})")
    axes[1, 0].set_ylabel(f"gap ({hu})")
    axes[0, -1].legend(fontsize=7)
    return _save(fig, path)


def front_fit(t, front, length=None):
    """``(c, t0)`` of the law ``front = c sqrt(t - t0)``, fitted as the straight line
    ``front^2 = c^2 (t - t0)`` (linear least squares) over the saves where the front is
    inside the channel (``0 < front < 0.95 length``): ``t0`` is the channel's own filling
    start, not 0 for a channel that starts to fill when an upstream front reaches it.
    ``(nan, nan)`` with fewer than two such saves."""
    t = np.asarray(t, float)
    f = np.asarray(front, float)
    ok = np.isfinite(f) & (f > 0)
    if length is not None:
        ok &= f < 0.95 * length
    if ok.sum() < 2 or np.ptp(t[ok]) == 0:
        return math.nan, math.nan
    X = np.column_stack([t[ok], np.ones(int(ok.sum()))])
    (alpha, beta), *_ = np.linalg.lstsq(X, f[ok] ** 2, rcond=None)
    if not alpha > 0:
        return math.nan, math.nan
    return float(math.sqrt(alpha)), float(-beta / alpha)


def _arrivals(res, channel):
    """Times at which the front in ``channel`` reached one of its end nodes."""
    return [e.time for e in res.events.where(kind="front_reached") if e.via == channel]


def plot_fronts(res, path, channels=None):
    """Front positions versus time (solid), each with its fitted ``c sqrt(t - t0)``
    (dashed) from its own filling start ``t0``, and the front-arrival events (crosses at
    the channel's length): the fits run into the crosses."""
    fronts = {}
    for ch in channels or _stored(res):
        f = res.front(ch)
        if np.any(np.isfinite(f) & (f > 0) & (f < res.meta["channels"][ch]["length"])) \
                or _arrivals(res, ch):
            fronts[ch] = f
    chans = pick(list(fronts), 6, first=_roots(res))
    fig = _figure((6.5, 4.2))
    ax = fig.subplots()
    Lmax = max([res.meta["channels"][c]["length"] for c in chans] or [1.0])
    zm, zu = axis_unit(Lmax, "m")
    unfit = {"seen at fewer than two saves (save more often: run.save)": [],
             "not advancing like sqrt(t)": []}
    for ch in chans:
        f = fronts[ch]
        L = res.meta["channels"][ch]["length"]
        line, = ax.plot(res.t, f * zm, label=ch)
        col = line.get_color()
        c, t0 = front_fit(res.t, f, L)
        if math.isfinite(c):
            t_hit = t0 + (L / c) ** 2
            tt = np.linspace(max(t0, 0.0), min(res.t[-1], t_hit), 200)
            ax.plot(tt, c * np.sqrt(np.maximum(tt - t0, 0.0)) * zm, "--", color=col, lw=1,
                    label=f"{format_si(c, 'm')}/sqrt(s) sqrt(t - {format_si(t0, 's')})")
        else:
            seen = np.isfinite(f) & (f > 0) & (f < 0.95 * L)
            unfit[list(unfit)[0] if seen.sum() < 2 else list(unfit)[1]].append(ch)
        arr = _arrivals(res, ch)
        if arr:
            ax.plot(arr, [L * zm] * len(arr), "x", color=col, ms=7, mew=1.5)
    if not chans:
        ax.text(0.5, 0.5, "no front inside a channel at any saved time\nand no front arrival "
                "among the events", ha="center", va="center", transform=ax.transAxes)
    notes = [f"no fit for {', '.join(v[:3])}{' ...' if len(v) > 3 else ''}: {why}"
             for why, v in unfit.items() if v]
    if notes:
        ax.set_title("\n".join(notes), fontsize=8)
    ax.set_xlim(0.0, float(res.t[-1]))
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"front position from the channel start ({zu})")
    if chans:
        ax.legend(fontsize=7, title="x: front reached a node", title_fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def boundary_flows(res):
    """Flow into the network through every boundary node, at the saved times."""
    return {b: res.boundary_flow(b) for b in res.meta["boundaries"]}


def _range_after_start(res, series):
    """y-limits covering every series at the saved times after t = 0 (a fill from dry
    starts with an infinite inflow, whose first saved value would flatten the rest)."""
    later = np.concatenate([np.asarray(v)[1:] for v in series] or [np.zeros(1)])
    later = later[np.isfinite(later)]
    if not later.size:
        return None
    lo, hi = float(min(later.min(), 0.0)), float(max(later.max(), 0.0))
    pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1e-300)
    return lo - pad, hi + pad


def plot_boundary_flows(res, path):
    """Flow into the network through each boundary node versus time. The y-range is set
    by the saves after t = 0; a t = 0 value beyond it (the singular start of a fill from
    dry) is clipped, and noted."""
    flows = boundary_flows(res)
    fig = _figure((6.5, 4.2))
    ax = fig.subplots()
    rng = _range_after_start(res, flows.values()) if res.t.size > 2 else None
    mult, unit = axis_unit([rng] if rng else list(flows.values()), "m^3/s")
    for b, q in flows.items():
        ax.plot(res.t, q * mult, label=f"{b} ({res.meta['nodes'][b]['kind']})")
    clipped = []
    if rng is not None:
        ax.set_ylim(rng[0] * mult, rng[1] * mult)
        clipped = [f"{b}: {format_si(q[0], 'm^3/s')}" for b, q in flows.items()
                   if not rng[0] <= q[0] <= rng[1]]
    if clipped:
        ax.set_title("off scale at t = 0 (singular start): " + ", ".join(clipped[:3]) +
                     (" ..." if len(clipped) > 3 else ""), fontsize=8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"flow into the network ({unit})")
    ax.axhline(0, color="k", lw=0.5)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_pressures(res, path, k=8):
    """Pressure versus time at the inlets (a pump's pressure is the key curve of an
    actuator) and at up to ``k`` junctions (sealed ends included), picked evenly."""
    kinds = {n: d["kind"] for n, d in res.meta["nodes"].items()}
    inlets = [n for n in res.nodes if kinds[n] == "inlet"]
    junctions = pick([n for n in res.nodes if kinds[n] in ("junction", "chamber")], k)
    nodes = inlets + junctions
    if not nodes:
        return None
    fig = _figure((6.5, 4.2))
    ax = fig.subplots()
    mult, unit = axis_unit([res.node_pressure(n) for n in nodes], "Pa")
    for n in nodes:
        ls = "-" if kinds[n] == "inlet" else "--"
        ax.plot(res.t, res.node_pressure(n) * mult, ls, label=f"{n} ({kinds[n]})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"pressure ({unit})")
    ax.legend(fontsize=7, ncol=2 if len(nodes) > 5 else 1)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def network_layout(meta) -> dict:
    """Node positions: from the scene when every node has one (m), else a networkx layout
    (no physical scale)."""
    pos = {n: d.get("pos") for n, d in meta["nodes"].items()}
    if all(p is not None for p in pos.values()):
        return {n: tuple(p) for n, p in pos.items()}
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(meta["nodes"])
    g.add_edges_from((d["u"], d["v"]) for d in meta["edges"].values())
    return nx.kamada_kawai_layout(g) if len(g) <= 400 else nx.spring_layout(g, seed=1)


def _has_scale(meta) -> bool:
    return all(d.get("pos") is not None for d in meta["nodes"].values())


#: how each kind of node is drawn: (label, marker, colour, size)
NODE_STYLE = {"pressure inlet": ("pressure inlet", "^", "tab:red", 46),
              "flow inlet": ("flow inlet (pump)", "v", "tab:orange", 46),
              "outlet": ("outlet", "s", "tab:blue", 36),
              "junction": ("junction", "o", "k", 8),
              "sealed": ("sealed end", "o", "0.45", 20),
              "chamber": ("chamber", "H", "tab:green", 90)}
VALVE_STYLE = dict(marker="D", edgecolor="tab:purple", size=60)

#: nodes are labelled by name up to this many nodes; above, only the boundary nodes
LABEL_ALL_BELOW = 30


def _node_kind(res, n):
    d = res.meta["nodes"][n]
    if d["kind"] == "inlet":
        return "flow inlet" if d.get("control") == "flow" else "pressure inlet"
    if d["kind"] == "junction":
        deg = sum((e["u"] == n) + (e["v"] == n) for e in res.meta["edges"].values())
        return "sealed" if deg == 1 else "junction"
    return d["kind"]


def _nice_length(span):
    """A round length (1, 2 or 5 times a power of ten) near a fifth of ``span``."""
    target = span / 5
    e = 10 ** math.floor(math.log10(target))
    return min((m * e for m in (1, 2, 5, 10)), key=lambda v: abs(math.log(v / target)))


def _arrow(kind):
    """Whether edges of ``kind`` are drawn as one-way elements (check valves)."""
    from .elements import EDGE_ELEMENTS

    el = EDGE_ELEMENTS.get(kind)
    return el is not None and el.draw == "arrow"


def _draw_check_valves(ax, pairs):
    """Check valves: a thin dark line with an arrowhead at its middle, pointing the way
    the valve lets fluid through."""
    from matplotlib.collections import LineCollection

    if not pairs:
        return
    ax.add_collection(LineCollection([[a, b] for a, b in pairs], colors="0.25",
                                     linewidths=1.5, zorder=1))
    for a, b in pairs:
        m = 0.5 * (a + b)
        ax.annotate("", xy=m + 0.05 * (b - a), xytext=m - 0.05 * (b - a), zorder=4,
                    arrowprops=dict(arrowstyle="-|>", color="0.25", lw=1.5,
                                    mutation_scale=14))


def _draw_network(ax, res, k, layout, norm, cmap, decorate=True):
    from matplotlib.collections import LineCollection

    segs, vals, mans, cvs = [], [], [], []
    stored = set(_stored(res))
    for e, d in res.meta["edges"].items():
        a, b = np.array(layout[d["u"]], float), np.array(layout[d["v"]], float)
        if _arrow(d["kind"]):
            cvs.append((a, b))
        elif d["kind"] == "channel" and e in stored:
            L = res.meta["channels"][e]["length"]
            zc = res.z(e) / L
            w = res.widths(e) / L
            h = res.gap(e)[k]
            for i in range(zc.size):
                s0, s1 = zc[i] - 0.5 * w[i], zc[i] + 0.5 * w[i]
                segs.append([a + s0 * (b - a), a + s1 * (b - a)])
                vals.append(h[i])
        else:
            mans.append([a, b])
    if mans:
        ax.add_collection(LineCollection(mans, colors="0.6", linewidths=3, zorder=1))
    _draw_check_valves(ax, cvs)
    lc = LineCollection(segs, cmap=cmap, norm=norm, linewidths=2.5, zorder=2)
    lc.set_array(np.array(vals) * norm.mult)
    ax.add_collection(lc)
    _draw_valves(ax, res, k, layout)
    kinds = {n: _node_kind(res, n) for n in res.meta["nodes"]}
    for kind, (label, marker, colour, size) in NODE_STYLE.items():
        names = [n for n in res.meta["nodes"] if kinds[n] == kind]
        if names:
            xy = np.array([layout[n] for n in names], float)
            ax.scatter(xy[:, 0], xy[:, 1], s=size, marker=marker, c=colour, zorder=3,
                       label=label)
    if res.meta.get("valves"):
        ax.scatter([], [], s=VALVE_STYLE["size"], marker=VALVE_STYLE["marker"],
                   facecolors="white", edgecolors=VALVE_STYLE["edgecolor"], linewidths=1.5,
                   label="valve (filled: closed;\ndotted to its control)")
    xy = np.array([layout[n] for n in res.meta["nodes"]], float)
    _frame(ax, xy)
    ax.set_xticks([])
    ax.set_yticks([])
    if decorate:
        _decorate(ax, res, layout, kinds, xy)
    return lc


def _decorate(ax, res, layout, kinds, xy):
    """Node labels, the legend and (for scene positions in metres) a scale bar."""
    many = len(kinds) > LABEL_ALL_BELOW
    span = max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1e-12)
    for n, kind in kinds.items():
        if many and kind in ("junction", "sealed"):
            continue
        x, y = layout[n]
        ax.annotate(n, (x, y), xytext=(3, 3), textcoords="offset points", fontsize=7,
                    zorder=5, color="0.15")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0), framealpha=0.9)
    if _has_scale(res.meta):
        from matplotlib.offsetbox import AnchoredOffsetbox, AuxTransformBox, TextArea, VPacker
        from matplotlib.patches import Rectangle

        length = _nice_length(span)
        bar = AuxTransformBox(ax.transData)
        bar.add_artist(Rectangle((0, 0), length, 0, ec="k", lw=2))
        box = VPacker(children=[bar, TextArea(format_si(length, "m"),
                                              textprops=dict(fontsize=7))],
                      align="center", pad=0, sep=3)
        ax.add_artist(AnchoredOffsetbox(loc="lower right", child=box, frameon=False,
                                        pad=0.3, borderpad=0.3))


def _draw_valves(ax, res, k, layout):
    """Valves as diamonds on their channels: filled when closed (closure >= 0.99)."""
    from .elements.valve import CLOSED_AT

    for name, v in res.meta.get("valves", {}).items():
        d = res.meta["edges"][v["channel"]]
        a, b = np.array(layout[d["u"]], float), np.array(layout[d["v"]], float)
        L = res.meta["channels"][v["channel"]]["length"]
        o = res.meta["channels"][v["channel"]]["offset"]
        s = res.meta["z"][o + v["local_cell"]] / L
        xy = a + s * (b - a)
        closed = res.closure(name)[k] >= CLOSED_AT
        c = VALVE_STYLE["edgecolor"]
        if v.get("control") in layout:               # which node drives it
            cx, cy = layout[v["control"]]
            ax.plot([cx, xy[0]], [cy, xy[1]], ":", color=c, lw=0.8, zorder=1)
        ax.scatter([xy[0]], [xy[1]], s=VALVE_STYLE["size"], marker=VALVE_STYLE["marker"],
                   zorder=4, linewidths=1.5, edgecolors=c, facecolors=c if closed else "white")


def plot_valves(res, path):
    """Flow through each valved channel and each valve's closure versus time, with the
    closing (and reopening) times marked."""
    valves = res.valves
    if not valves:
        return None
    fig = _figure((7, 6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    chans = [res.meta["valves"][v]["channel"] for v in valves]
    mult, unit = axis_unit([res.flow(c, "start") for c in chans], "m^3/s")
    for name, ch in zip(valves, chans):
        line, = ax1.plot(res.t, res.flow(ch, "start") * mult, label=f"{ch} ({name})")
        ax2.plot(res.t, res.closure(name), color=line.get_color(), label=name)
        for ev in res.events.where(element=name):
            style = "--" if ev.kind == "valve_closed" else ":"
            for ax in (ax1, ax2):
                ax.axvline(ev.time, color=line.get_color(), ls=style, lw=0.8)
    ax1.set_ylabel(f"flow ({unit})")
    ax2.set_ylabel("closure")
    ax2.set_xlabel("time (s)")
    ax2.set_ylim(-0.02, 1.02)
    ax1.legend(fontsize=7, ncol=2)
    ax1.set_title("valved channels (dashed: closed, dotted: reopened)", fontsize=9)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    return _save(fig, path)


def _figsize(layout, width=8.0):
    xy = np.array(list(layout.values()), float)
    w, h = max(np.ptp(xy[:, 0]), 1e-9), max(np.ptp(xy[:, 1]), 1e-9)
    ratio = min(max(h / w, 0.3), 1.2)
    return (width + 1.6, max(3.0, width * ratio * 0.85 + 0.8))


def _frame(ax, xy):
    """Equal-aspect limits around the nodes (a straight line gets some height)."""
    w = max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1e-9)
    cx, cy = 0.5 * (xy[:, 0].max() + xy[:, 0].min()), 0.5 * (xy[:, 1].max() + xy[:, 1].min())
    hx = 0.5 * max(np.ptp(xy[:, 0]), 0.3 * w) * 1.12
    hy = 0.5 * max(np.ptp(xy[:, 1]), 0.3 * w) * 1.25
    ax.set_xlim(cx - hx, cx + hx)
    ax.set_ylim(cy - hy, cy + hy)
    ax.set_aspect("equal", adjustable="box")


def _gap_norm(res):
    """Colour scale of the gap over the whole run, in the unit that suits it; ``.mult``
    and ``.unit`` carry that unit."""
    import matplotlib.colors as mcolors

    hmax = 0.0
    for ch in _stored(res):
        hmax = max(hmax, float(np.nanmax(res.gap(ch))))
    mult, unit = axis_unit(hmax if hmax > 0 else 1e-9, "m")
    norm = mcolors.Normalize(0.0, max(hmax * mult, 1e-3))
    norm.mult, norm.unit = mult, unit
    return norm


def plot_network(res, path, k=-1):
    """The network at saved time index ``k``: channels coloured by gap, manifolds grey,
    nodes by kind (legend), valves as diamonds, node names, a scale bar."""
    layout = network_layout(res.meta)
    norm = _gap_norm(res)
    fig = _figure(_figsize(layout))
    ax = fig.subplots()
    lc = _draw_network(ax, res, k, layout, norm, _cmap("magma"))
    fig.colorbar(lc, ax=ax, label=f"gap ({norm.unit})", shrink=0.8, location="left")
    ax.set_title(f"t = {format_si(res.t[k], 's')}")
    return _save(fig, path)


def _frame_rows(t, frames):
    """Saved rows shown by an animation: the one nearest each of ``frames`` equally
    spaced times (saved times need not be: event saves, a geometric grid, or every
    step, which bunch near the start)."""
    t = np.asarray(t, float)
    want = np.linspace(t[0], t[-1], min(frames, t.size))
    k = np.clip(np.searchsorted(t, want), 1, t.size - 1)
    k -= (want - t[k - 1]) < (t[k] - want)
    return np.unique(k)


def animate_network(res, path, frames=40, fps=10):
    """Animated GIF of the network over the saved times (the picture of
    :func:`plot_network` at each frame)."""
    layout = network_layout(res.meta)
    norm = _gap_norm(res)
    ks = _frame_rows(res.t, frames)
    fig = _figure(_figsize(layout, 6.5), layout=None)
    ax = fig.add_axes([0.14, 0.05, 0.62, 0.85])
    cax = fig.add_axes([0.04, 0.15, 0.02, 0.65])
    cmap = _cmap("magma")
    lc = _draw_network(ax, res, int(ks[0]), layout, norm, cmap)
    fig.colorbar(lc, cax=cax, label=f"gap ({norm.unit})")

    def draw(frame):
        for c in list(ax.collections):
            c.remove()
        for t in list(ax.texts) + list(ax.artists) + list(ax.lines):
            t.remove()
        if ax.get_legend() is not None:
            ax.get_legend().remove()
        _draw_network(ax, res, int(ks[frame]), layout, norm, cmap)
        ax.set_title(f"t = {format_si(res.t[ks[frame]], 's')}")

    return _write_gif(fig, draw, len(ks), path, fps)


def plot_beam(res, path, name=None):
    """Deflection of a beam at several times and its tip displacement versus time."""
    t, x, w = res.deflection(name)
    fig = _figure((11, 4))
    ax1, ax2 = fig.subplots(1, 2)
    cmap = _cmap("viridis")
    ks = _time_indices(res, 7)
    xm, xu = axis_unit(x, "m")
    wm, wu = axis_unit(w, "m")
    for j, k in enumerate(ks):
        ax1.plot(x * xm, w[k] * wm, color=cmap(j / max(len(ks) - 1, 1)),
                 label=f"t = {format_si(t[k], 's')}")
    ax1.set_xlabel(f"distance from the clamp ({xu})")
    ax1.set_ylabel(f"deflection ({wu})")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(t, w[:, -1] * wm, "k-")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel(f"tip displacement ({wu})")
    ax2.grid(alpha=0.3)
    fig.suptitle(f"beam {name or next(iter(res.meta['beams']))}", fontsize=10)
    return _save(fig, path, dpi=120)


def plot_tip_comparison(results: dict, path):
    """Tip displacement versus time of several runs (label -> Result), with each run's
    half-rise time marked (the paper's dry versus pre-pressurised actuator)."""
    fig = _figure((6.5, 4))
    ax = fig.subplots()
    wm, wu = axis_unit([r.tip() for r in results.values()], "m")
    for label, res in results.items():
        tip = res.tip()
        th = half_rise_time(res.t, tip)
        line, = ax.plot(res.t, tip * wm, label=f"{label} (half rise {format_si(th, 's')})")
        ax.axvline(th, color=line.get_color(), lw=0.7, ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"tip displacement ({wu})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path, dpi=120)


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
    t, x, w = res.deflection(name)
    ks = _frame_rows(t, frames)
    fig = _figure((6, 3.5))
    ax = fig.subplots()
    xm, xu = axis_unit(x, "m")
    wm, wu = axis_unit(w, "m")
    lim = max(float(np.max(np.abs(w))), 1e-12) * 1.1 * wm
    (line,) = ax.plot(x * xm, w[0] * wm, "C0-", lw=3)
    ax.set_xlim(0, x[-1] * xm)
    ax.set_ylim(-0.1 * lim, lim)
    ax.set_xlabel(f"distance from the clamp ({xu})")
    ax.set_ylabel(f"deflection ({wu})")
    ax.grid(alpha=0.3)
    title = ax.set_title("")

    def draw(frame):
        line.set_ydata(w[ks[frame]] * wm)
        title.set_text(f"t = {format_si(t[ks[frame]], 's')}")

    return _write_gif(fig, draw, len(ks), path, fps)


def make_all(res, outdir, gif=True, which=True) -> list:
    """Write the standard pictures of ``res`` into ``outdir``; returns the paths."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    names = {"profiles", "fronts", "flows", "pressures", "network", "valves"} \
        if which is True else set(which or [])
    files = []
    if "profiles" in names and _stored(res):
        files.append(plot_profiles(res, outdir / "profiles.png"))
    if "fronts" in names and _stored(res):
        files.append(plot_fronts(res, outdir / "fronts.png"))
    if "flows" in names:
        files.append(plot_boundary_flows(res, outdir / "boundary_flows.png"))
    if "pressures" in names:
        files.append(plot_pressures(res, outdir / "pressures.png"))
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
    """Steady state: the network with channels coloured by their gap."""
    import matplotlib.colors as mcolors
    from matplotlib.collections import LineCollection

    net = sol.network
    meta = {"nodes": {n: {"pos": net.node(n).get("pos")} for n in net.nodes},
            "edges": {e: {"u": net.ends(e)[0], "v": net.ends(e)[1]} for e in net.edges}}
    layout = network_layout(meta)
    segs, vals, mans, cvs = [], [], [], []
    for e in net.edges:
        a, b = np.array(layout[net.ends(e)[0]], float), np.array(layout[net.ends(e)[1]], float)
        if _arrow(net.edge(e)["kind"]):
            cvs.append((a, b))
        elif net.edge(e)["kind"] == "channel":
            s = np.linspace(0, 1, 21)
            h = sol.gap(e, s * net.edge(e)["length"])
            for i in range(20):
                segs.append([a + s[i] * (b - a), a + s[i + 1] * (b - a)])
                vals.append(0.5 * (h[i] + h[i + 1]))
        else:
            mans.append([a, b])
    mult, unit = axis_unit(vals or [0.0], "m")
    fig = _figure((7, 5))
    ax = fig.subplots()
    if mans:
        ax.add_collection(LineCollection(mans, colors="0.6", linewidths=3))
    _draw_check_valves(ax, cvs)
    vals = np.array(vals) * mult
    lc = LineCollection(segs, cmap="magma", linewidths=2.5,
                        norm=mcolors.Normalize(0, max(list(vals) + [1e-3])))
    lc.set_array(vals)
    ax.add_collection(lc)
    xy = np.array([layout[n] for n in net.nodes], float)
    ax.scatter(xy[:, 0], xy[:, 1], s=6, c="k")
    _frame(ax, xy)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(lc, ax=ax, label=f"steady gap ({unit})")
    ax.set_title("steady state")
    return _save(fig, path)
