"""Results of a transient run: saved fields, time series, events, statistics, HDF5 files.

A :class:`Result` holds plain arrays (no reference to the solver), so a result loaded
from a file behaves exactly like the one returned by :func:`peelnet.simulate`. The
:class:`Recorder` collects snapshots during a run and, when given a file, appends each
one to HDF5 at once (resizable datasets, flushed), so an interrupted or failed run
leaves a readable file holding every time saved so far.
"""

from __future__ import annotations

import json
import math
import time
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np

from .errors import NetworkError, PeelnetError

__all__ = ["Result", "EventTable", "Event", "Recorder", "load", "front_positions"]

Event = namedtuple("Event", ["time", "kind", "element", "via"])


class EventTable:
    """Events of a run, sorted by time: ``time`` (s), ``kind``, ``element``, ``via``.

    Kinds: ``front_reached`` (``element`` is the node reached, ``via`` the channel),
    ``valve_closed`` / ``valve_opened`` (``element`` the valve).
    """

    def __init__(self, events=()):
        self._ev = sorted((Event(float(t), str(k), str(e), str(v)) for t, k, e, v in events),
                          key=lambda e: e.time)

    def __len__(self):
        return len(self._ev)

    def __iter__(self):
        return iter(self._ev)

    def __getitem__(self, i):
        return self._ev[i]

    @property
    def time(self) -> np.ndarray:
        return np.array([e.time for e in self._ev])

    @property
    def kind(self) -> list:
        return [e.kind for e in self._ev]

    @property
    def element(self) -> list:
        return [e.element for e in self._ev]

    def where(self, kind=None, element=None) -> "EventTable":
        """Events of a given kind and/or element."""
        return EventTable([e for e in self._ev if (kind is None or e.kind == kind)
                           and (element is None or e.element == element)])

    def first(self, kind, element):
        """Time of the first event of ``kind`` at ``element`` (nan if none)."""
        sel = self.where(kind, element)
        return sel[0].time if len(sel) else math.nan

    @property
    def via(self) -> list:
        return [e.via for e in self._ev]

    def to_pandas(self):
        """The events as a ``pandas.DataFrame`` with columns ``time`` (s), ``kind``,
        ``element`` and ``via`` (the channel a front came through; empty otherwise), one
        row per event in time order. Needs pandas (``pip install 'peelnet[pandas]'``)."""
        pd = _pandas()
        return pd.DataFrame({"time": pd.Series(self.time, dtype=float),
                             "kind": pd.Series(self.kind, dtype=object),
                             "element": pd.Series(self.element, dtype=object),
                             "via": pd.Series(self.via, dtype=object)})

    def to_csv(self, path) -> None:
        """The events as CSV: ``time_s, kind, element, via`` (a header line only when
        the run had none)."""
        import csv

        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["time_s", "kind", "element", "via"])
            for e in self._ev:
                w.writerow([repr(e.time), e.kind, e.element, e.via])

    def __repr__(self):
        if not self._ev:
            return "EventTable(empty)"
        lines = [f"{'time (s)':>14}  {'kind':<14}  {'element':<16}  via"]
        lines += [f"{e.time:14.6g}  {e.kind:<14}  {e.element:<16}  {e.via}" for e in self._ev]
        return "\n".join(lines)


def _pandas():
    """pandas, or an ImportError that says how to get it (it is an optional extra)."""
    try:
        import pandas
    except ImportError:
        raise ImportError("to_pandas() needs pandas, an optional dependency of peelnet: "
                          "pip install 'peelnet[pandas]' (or pip install pandas)") from None
    return pandas


def front_positions(p, z, w, length, pwet, p_start=None, p_end=None, rel=None):
    """Front position from the channel start (m) for each row of ``p`` (sub-cell).

    The wet region attached to the start (or, if the start is dry, to the end) is
    followed to its first dry cell; a cell is wet above ``pwet`` and above ``rel`` times
    the pressure of the first cell on that side, which leaves out the partly filled front
    cell and its precursor. The front is then placed by ``stepper._front_of`` (compiled;
    the front monitor's rule near a channel's far end): so that ``p = c d^(1/3)`` -- the
    profile at a porous-medium front -- holds the cell two behind the last wet one and
    the fluid beyond it (``p^3`` extrapolated through the last two wet cells when there
    are fewer than three). Rows with no dry cell give ``nan``; rows with no wet cell give
    0 (or ``length`` when the end node is the one at higher pressure).
    """
    from .stepper import FRONT_REL, _front_of

    rel = FRONT_REL if rel is None else rel
    p = np.atleast_2d(np.asarray(p, float))
    z = np.ascontiguousarray(z, dtype=float)
    w = np.ascontiguousarray(w, dtype=float)
    n_s, n = p.shape
    if z.shape != (n,) or w.shape != (n,):
        raise ValueError(f"front_positions: z and w must have one value per cell ({n}), "
                         f"got shapes {z.shape} and {w.shape}")
    out = np.full(n_s, np.nan)
    for s in range(n_s):
        row = np.ascontiguousarray(p[s])
        if np.all(row > pwet):
            continue
        if row[0] > pwet:
            wet = row > max(pwet, rel * row[0])
            k = int(np.argmin(wet)) if not wet.all() else n
            out[s] = _front_of(row, 0, n, z, w, min(k, n - 1), True, float(pwet),
                                 True)
        elif row[-1] > pwet:
            wet = (row > max(pwet, rel * row[-1]))[::-1]
            k = int(np.argmin(wet)) if not wet.all() else n
            out[s] = _front_of(row, 0, n, z, w, min(k, n - 1), False, float(pwet),
                                 True)
        else:
            hi_end = (p_end is not None and p_start is not None and p_end[s] > p_start[s])
            out[s] = length if hi_end else 0.0
    return np.clip(out, 0.0, length)


@dataclass
class Result:
    """Saved state of a transient run.

    Attributes
    ----------
    t : ndarray, shape (n_saved,)
        Saved times (s); 0 and the end time are always included.
    events : EventTable
    stats : dict
        ``steps``, ``rejected``, ``newton_iterations``, ``jacobians``,
        ``factorisations``, ``residuals``, ``wall_time``, ``compile_time``, ...
    status : str
        ``"complete"``, ``"interrupted"`` or ``"failed"``.
    """

    t: np.ndarray
    meta: dict
    p_cells: np.ndarray | None
    a_cells: np.ndarray | None
    node_p: np.ndarray
    edge_q: np.ndarray
    bvol: np.ndarray
    vol: np.ndarray
    events: EventTable = field(default_factory=EventTable)
    stats: dict = field(default_factory=dict)
    status: str = "complete"
    extra: dict = field(default_factory=dict)
    valve_c: np.ndarray | None = None   # (n_saved, n_valves, 3): centre p, A, control p
    series: dict = field(default_factory=dict)   # extra time series, e.g. "beam/<name>"

    # -- beams -------------------------------------------------------------------------
    def _beam(self, name):
        beams = self.meta.get("beams", {})
        if name is None:
            if len(beams) != 1:
                raise PeelnetError(f"name the beam: this run has {len(beams)} beams "
                                   f"({', '.join(beams) or 'none'})")
            name = next(iter(beams))
        if name not in beams:
            raise NetworkError(f"unknown beam {name!r}{_suggest(name, beams)}")
        return name, np.asarray(beams[name]["x"], float)

    def deflection(self, name: str | None = None):
        """Deflection field of beam ``name``: ``(t, x, w)`` with ``w[i, j]`` the deflection
        (m) at time ``t[i]`` and position ``x[j]`` from the clamp (the element nodes)."""
        name, x = self._beam(name)
        return self.t, x, self.series[f"beam/{name}"]

    def tip(self, name: str | None = None) -> np.ndarray:
        """Tip deflection of beam ``name`` at the saved times (m)."""
        name, _ = self._beam(name)
        return self.series[f"beam/{name}"][:, -1]

    # -- lookup ------------------------------------------------------------------------
    def _channel(self, edge):
        ch = self.meta["channels"]
        if edge not in ch:
            kind = self.meta["edges"].get(edge, {}).get("kind")
            if kind:
                raise NetworkError(f"edge {edge!r} is a {kind}, not a peeling channel")
            raise NetworkError(f"unknown channel {edge!r}")
        return ch[edge]

    def _field(self, arr, edge, what):
        c = self._channel(edge)
        if arr is None or c.get("stored") is False:
            raise PeelnetError(f"{what} of channel {edge!r} was not stored in this run "
                               f"(see simulate(..., outputs=...))")
        col = c["store_offset"]
        return arr[:, col:col + c["n"]]

    @property
    def channels(self) -> list:
        return list(self.meta["channels"])

    @property
    def nodes(self) -> list:
        return list(self.meta["nodes"])

    @property
    def edges(self) -> list:
        return list(self.meta["edges"])

    # -- fields ------------------------------------------------------------------------
    def z(self, edge: str) -> np.ndarray:
        """Cell-centre positions of channel ``edge`` from its start node (m)."""
        c = self._channel(edge)
        return np.asarray(self.meta["z"][c["offset"]:c["offset"] + c["n"]])

    def widths(self, edge: str) -> np.ndarray:
        c = self._channel(edge)
        return np.asarray(self.meta["w"][c["offset"]:c["offset"] + c["n"]])

    def pressure(self, edge: str) -> np.ndarray:
        """Cell pressures of channel ``edge``, shape (n_saved, n_cells) (Pa)."""
        return self._field(self.p_cells, edge, "pressure")

    def area(self, edge: str) -> np.ndarray:
        """Stored gap area of channel ``edge``, shape (n_saved, n_cells) (m^2)."""
        return self._field(self.a_cells, edge, "area")

    def gap(self, edge: str) -> np.ndarray:
        """Gap width of channel ``edge``, shape (n_saved, n_cells) (m)."""
        r = self._channel(edge)["radius"]
        u = self.area(edge) / (math.pi * r * r)
        return r * u / (np.sqrt(1.0 + u) + 1.0)

    # -- series ------------------------------------------------------------------------
    def node_pressure(self, node: str) -> np.ndarray:
        """Pressure at ``node`` at the saved times (Pa)."""
        try:
            j = self.meta["nodes"][node]["index"]
        except KeyError:
            raise NetworkError(f"unknown node {node!r}") from None
        return self.node_p[:, j]

    def flow(self, edge: str, where: str = "start") -> np.ndarray:
        """Volume flow in ``edge`` at the saved times (m^3/s), positive start -> end.

        ``where``: ``"start"`` or ``"end"`` of the edge (they differ while a channel
        fills), or ``"mean"``.
        """
        try:
            j = self.meta["edges"][edge]["index"]
        except KeyError:
            raise NetworkError(f"unknown edge {edge!r}") from None
        if where == "start":
            return self.edge_q[:, j, 0]
        if where == "end":
            return self.edge_q[:, j, 1]
        if where == "mean":
            return self.edge_q[:, j, :].mean(axis=1)
        raise ValueError(f"flow: where must be 'start', 'end' or 'mean', got {where!r}")

    def front(self, edge: str) -> np.ndarray:
        """Front position of channel ``edge`` from its start node (m), sub-cell accurate.

        ``nan`` at times when the channel has no dry part.
        """
        c = self._channel(edge)
        p = self.pressure(edge)
        return front_positions(p, self.z(edge), self.widths(edge), c["length"],
                               self.meta["p_wet"], self.node_pressure(c["u"]),
                               self.node_pressure(c["v"]))

    def volume(self, edge: str | None = None) -> np.ndarray:
        """Fluid volume stored in all gaps (or in channel ``edge``) at saved times (m^3)."""
        if edge is None:
            return self.vol
        return (self.area(edge) * self.widths(edge)).sum(axis=1)

    def node_volume(self, node: str) -> np.ndarray:
        """Volume stored in chamber ``node`` at saved times, ``C p`` (m^3; part of
        :meth:`volume`)."""
        d = self.meta["nodes"].get(node)
        if d is None:
            raise NetworkError(f"no node {node!r}{_suggest(node, self.meta['nodes'])}")
        if d["kind"] != "chamber":
            chambers = [n for n, e in self.meta["nodes"].items() if e["kind"] == "chamber"]
            raise NetworkError(f"node {node!r} is a {d['kind']}, not a chamber: it stores "
                               f"nothing (chambers: {', '.join(chambers) or 'none'})")
        return d["compliance"] * self.node_pressure(node)

    def boundary_volume(self, node: str) -> np.ndarray:
        """Cumulative volume that entered the network through boundary ``node`` (m^3)."""
        b = self.meta["boundaries"]
        if node not in b:
            raise NetworkError(f"{node!r} is not a boundary node (boundaries: {', '.join(b)})")
        return self.bvol[:, b.index(node)]

    def boundary_flow(self, node: str) -> np.ndarray:
        """Flow into the network through boundary ``node`` at the saved times (m^3/s),
        positive into the network: the time derivative of :meth:`boundary_volume` (of
        the stepper's polynomial that the saved volumes come from). Where there is none
        (the start, the last reached state, files of older versions) the flows of its
        edges, from the saved pressures, which near a wet inlet carry the pressures'
        error over a half cell (tens of per cent at rtol 1e-4, see :meth:`flow`)."""
        b = self.meta["boundaries"]
        if node not in b:
            raise NetworkError(f"{node!r} is not a boundary node (boundaries: {', '.join(b)})")
        q = np.zeros(self.t.size)
        for e, d in self.meta["edges"].items():
            if d["u"] == node:
                q += self.flow(e, "start")
            if d["v"] == node:
                q -= self.flow(e, "end")
        dbdt = self.series.get("boundary/flow") if self.series else None
        if dbdt is not None and dbdt.shape[0] == q.size:
            col = dbdt[:, b.index(node)]
            q = np.where(np.isfinite(col), col, q)
        return q

    @property
    def valves(self) -> list:
        return list(self.meta.get("valves", {}))

    def closure(self, valve: str) -> np.ndarray:
        """Closure of ``valve`` at the saved times: 0 open, 1 at the leak floor.

        ``(A_open - A) / (A_open - A_leak)`` at the valve's most squeezed cell, with
        ``A_open = A0 + a p`` the area the same pressure would open without the valve;
        1 wherever that cell's area is at or below the leak area, or the fluid pressure
        is too low to open any gap wider than the leak while the control squeezes.
        """
        vm = self.meta.get("valves", {})
        if valve not in vm:
            raise NetworkError(f"unknown valve {valve!r}{_suggest(valve, vm)}")
        d = vm[valve]
        c = self.valve_c[:, d["index"], :]
        p, A = c[:, 0], c[:, 1]
        A_open = np.maximum(d["A0"] + d["a"] * p, d["A_leak"])
        span = A_open - d["A_leak"]
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(span > 0, (A_open - A) / span, 0.0)
        # where the fluid pressure is so low that the unvalved gap would itself be no
        # wider than the leak (p below ~A_leak / a), the ratio says nothing: a valve
        # whose control squeezes (p_c > 0) is then shut; so is any cell at the leak area
        out = np.where((span <= 0) & (c[:, 2] > 0), 1.0, out)
        out = np.where(A <= d["A_leak"], 1.0, out)
        return np.clip(out, 0.0, 1.0)

    def control_pressure(self, valve: str) -> np.ndarray:
        """Pressure driving ``valve`` at the saved times (Pa)."""
        d = self.meta.get("valves", {}).get(valve)
        if d is None:
            raise NetworkError(f"unknown valve {valve!r}")
        return self.valve_c[:, d["index"], 2]

    def mass_balance_error(self) -> float:
        """max_t |V(t) - V(0) - sum_b B_b(t)| / max(max_t V, max_t sum |B|)."""
        return mass_balance_error(self.vol, self.bvol)

    def final(self) -> dict:
        """Node pressures and edge flows at the last saved time."""
        return {"pressures": {n: float(self.node_pressure(n)[-1]) for n in self.nodes},
                "flows": {e: float(self.flow(e)[-1]) for e in self.edges}}

    def __repr__(self):
        return (f"<Result {self.status}: {self.t.size} saved times to t = {self.t[-1]:g} s, "
                f"{len(self.channels)} channels, {self.stats.get('steps', '?')} steps>")

    # -- files -------------------------------------------------------------------------
    #: columns of :meth:`to_pandas` and :meth:`to_csv`: quantity -> (SI unit, CSV name)
    SERIES = {"pressure": ("Pa", "p_{}_Pa"), "flow_start": ("m^3/s", "q_{}_start_m3s"),
              "flow_end": ("m^3/s", "q_{}_end_m3s"), "front": ("m", "front_{}_m"),
              "closure": ("", "closure_{}"), "tip": ("m", "tip_{}_m"),
              "boundary_flow": ("m^3/s", "q_in_{}_m3s"),
              "boundary_volume": ("m^3", "volume_in_{}_m3"),
              "volume": ("m^3", "stored_volume_m3")}

    def series_columns(self) -> list:
        """Every time series of the run as ``(quantity, element, values)`` in a fixed
        order: node pressures, edge flows at start and end, fronts of the channels whose
        fields were stored, valve closures, beam tips, boundary flows and volumes, the stored
        volume (element ``"network"``). Units are those of :attr:`SERIES` (SI)."""
        cols = [("pressure", n, self.node_pressure(n)) for n in self.nodes]
        for e in self.edges:
            cols.append(("flow_start", e, self.flow(e, "start")))
        for e in self.edges:
            cols.append(("flow_end", e, self.flow(e, "end")))
        if self.p_cells is not None:
            cols += [("front", c, self.front(c)) for c in self.channels
                     if self.meta["channels"][c].get("stored", True)]
        cols += [("closure", v, self.closure(v)) for v in self.valves]
        cols += [("tip", b, self.tip(b)) for b in self.meta.get("beams", {})]
        cols += [("boundary_flow", b, self.boundary_flow(b)) for b in self.meta["boundaries"]]
        cols += [("boundary_volume", b, self.boundary_volume(b))
                 for b in self.meta["boundaries"]]
        cols.append(("volume", "network", self.vol))
        return cols

    def to_pandas(self):
        """Time series as a ``pandas.DataFrame`` indexed by saved time (s, index name
        ``"time"``), with ``MultiIndex`` columns ``(quantity, element)``:
        ``("pressure", node)`` (Pa), ``("flow_start", edge)`` and ``("flow_end", edge)``
        (m^3/s, positive start -> end), ``("front", channel)`` (m, nan once wet),
        ``("closure", valve)`` (0 open .. 1 shut), ``("tip", beam)`` (m),
        ``("boundary_flow", node)`` (m^3/s into the network through a boundary),
        ``("boundary_volume", node)`` (m^3 in through a boundary) and
        ``("volume", "network")`` (m^3 stored). ``df["pressure"]`` is then a table of
        node pressures, ``df.xs("c1", axis=1, level="element")`` everything about
        ``c1``. Needs pandas (``pip install 'peelnet[pandas]'``)."""
        pd = _pandas()
        cols = self.series_columns()
        index = pd.MultiIndex.from_tuples([(q, e) for q, e, _ in cols],
                                          names=["quantity", "element"])
        data = np.column_stack([v for _, _, v in cols]) if cols else \
            np.zeros((self.t.size, 0))
        return pd.DataFrame(data, index=pd.Index(self.t, name="time"), columns=index)

    def to_csv(self, path, events_path="auto") -> None:
        """Time series as CSV (the columns of :meth:`series_columns`, SI units in the
        header names: ``t_s, p_in_Pa, q_c1_start_m3s, front_c1_m, ...``) and the events
        as a second CSV (``time_s, kind, element, via``): ``events_path``, by default
        ``<stem>_events.csv`` next to ``path``; ``None`` writes no events file."""
        import csv
        from pathlib import Path

        cols = {"t_s": self.t}
        for q, e, v in self.series_columns():
            cols[self.SERIES[q][1].format(e)] = v
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(list(cols))
            for k in range(self.t.size):
                w.writerow([repr(float(v[k])) for v in cols.values()])
        if events_path == "auto":
            path = Path(path)
            events_path = path.with_name(f"{path.stem}_events.csv")
        if events_path is not None:
            self.events.to_csv(events_path)

    def save(self, path) -> None:
        """Write the result to an HDF5 file (read it back with :func:`peelnet.load`)."""
        rec = Recorder(self.meta, path=path, store_fields=self.p_cells is not None,
                       scene_text=self.extra.get("scene_text"))
        rec.extend(self.t, self.p_cells, self.a_cells, self.node_p, self.edge_q, self.bvol,
                   self.vol, self.valve_c, self.series)
        rec.finish(self.status, self.events, self.stats, self.extra)


def mass_balance_error(vol, bvol) -> float:
    """``max_t |V(t) - V(0) - sum_b B_b(t)| / max(max_t V, max_t sum |B|)`` of stored
    volumes ``vol`` ``(n,)`` and boundary volumes ``bvol`` ``(n, n_boundaries)``; NaN
    with no saved time."""
    if not len(vol):
        return math.nan
    if len(vol) <= 8 and bvol.ndim == 2:
        # (a few saved times, as in a final-state run: plain Python, ~5x cheaper here)
        v, b = vol.tolist(), bvol.tolist()
        defect = max(abs(vi - v[0] - sum(bi)) for vi, bi in zip(v, b))
        scale = max(max(map(abs, v)), max((abs(x) for bi in b for x in bi), default=0.0),
                    1e-300)
        return float(defect / scale)
    net_in = bvol.sum(axis=1) if bvol.size else np.zeros_like(vol)
    defect = np.abs(vol - vol[0] - net_in)
    scale = max(float(np.max(np.abs(vol))), float(np.max(np.abs(bvol), initial=0)), 1e-300)
    return float(defect.max() / scale)


class Recorder:
    """Collects snapshots of a run in memory and, optionally, appends them to HDF5."""

    def __init__(self, meta: dict, path=None, store_fields: bool = True, scene_text=None,
                 flush_every: float = 1.0):
        self.meta = meta
        self.flush_every = flush_every
        self._flushed = time.monotonic()
        self.store_fields = store_fields
        self.t, self.p, self.a, self.node_p, self.edge_q, self.bvol, self.vol = \
            [], [], [], [], [], [], []
        self.valve_c = []
        self.n_valves = len(meta.get("valves", {}))
        self.series_shapes = {f"beam/{k}": (len(v["x"]),) for k, v in meta.get("beams", {}).items()}
        self.series_shapes["boundary/flow"] = (len(meta["boundaries"]),)
        self.series = {k: [] for k in self.series_shapes}
        self.path = path
        self._h5 = None
        if path is not None:
            import h5py

            from . import __version__

            f = h5py.File(path, "w")
            f.attrs["peelnet_version"] = __version__
            f.attrs["format"] = "peelnet-result-1"
            f.attrs["status"] = "running"
            small = {k: v for k, v in meta.items() if k not in ("z", "w")}
            f.create_dataset("meta", data=json.dumps(_jsonable(small)))
            f.create_dataset("mesh/z", data=np.asarray(meta["z"], dtype=float))
            f.create_dataset("mesh/w", data=np.asarray(meta["w"], dtype=float))
            if scene_text is not None:
                f.create_dataset("scene", data=scene_text)
            nc = meta["n_stored_cells"]
            nn, ne, nb = len(meta["nodes"]), len(meta["edges"]), len(meta["boundaries"])
            mk = lambda name, shape: f.create_dataset(  # noqa: E731
                name, shape=(0,) + shape, maxshape=(None,) + shape, dtype="f8",
                chunks=(max(1, min(64, 2 ** 20 // max(8 * int(np.prod(shape or (1,))), 1))),)
                + shape)
            mk("t", ())
            if store_fields:
                mk("fields/pressure", (nc,))
                mk("fields/area", (nc,))
            mk("nodes/pressure", (nn,))
            mk("edges/flow", (ne, 2))
            mk("boundary/volume", (nb,))
            mk("volume", ())
            if meta.get("valves"):
                mk("valves/centre", (len(meta["valves"]), 3))
            for k, shape in self.series_shapes.items():
                mk(f"series/{k}", shape)
            f.flush()
            self._h5 = f

    def append(self, t, p, a, node_p, edge_q, bvol, vol, valves=None, series=None):
        """Append one saved state (see :meth:`extend`)."""
        one = lambda x: None if x is None else np.asarray(x, dtype=float)[None]  # noqa: E731
        self.extend([t], one(p), one(a), one(node_p), one(edge_q), one(bvol), [vol],
                    one(valves), None if series is None else
                    {k: one(v) for k, v in series.items()})

    def extend(self, t, p, a, node_p, edge_q, bvol, vol, valves=None, series=None):
        """Append saved states, one row per time of ``t`` (arrays with a leading row
        axis; ``series`` maps names to such arrays, missing ones are NaN). One HDF5
        write per dataset per call."""
        t = np.asarray(t, dtype=float).reshape(-1)
        n = t.size
        if n == 0:
            return
        rows = lambda x, shape: np.array(x, dtype=float).reshape((n,) + shape)  # noqa: E731
        m = self.meta
        valves = np.zeros((n, self.n_valves, 3)) if valves is None else \
            rows(valves, (self.n_valves, 3))
        series = {k: rows(series[k], shape) if series and k in series else
                  np.full((n,) + shape, np.nan) for k, shape in self.series_shapes.items()}
        blocks = dict(node_p=rows(node_p, (len(m["nodes"]),)),
                      edge_q=rows(edge_q, (len(m["edges"]), 2)),
                      bvol=rows(bvol, (len(m["boundaries"]),)), vol=rows(vol, ()),
                      valve_c=valves)
        if self.store_fields:
            blocks["p"] = rows(p, (m["n_stored_cells"],))
            blocks["a"] = rows(a, (m["n_stored_cells"],))
        for k, v in blocks.items():
            getattr(self, k).append(v)
        for k in self.series_shapes:
            self.series[k].append(series[k])
        self.t.extend(t.tolist())
        f = self._h5
        if f is not None:
            k = len(self.t)
            items = [("t", t), ("nodes/pressure", blocks["node_p"]),
                     ("edges/flow", blocks["edge_q"]), ("boundary/volume", blocks["bvol"]),
                     ("volume", blocks["vol"])]
            if self.n_valves:
                items.append(("valves/centre", valves))
            items += [(f"series/{key}", series[key]) for key in self.series_shapes]
            if self.store_fields:
                items += [("fields/pressure", blocks["p"]), ("fields/area", blocks["a"])]
            for name, val in items:
                ds = f[name]
                ds.resize(k, axis=0)
                ds[k - n:k] = val
            # flushing costs milliseconds: at most once a second (an interrupt or a
            # failure closes the file, which flushes everything)
            now = time.monotonic()
            if now - self._flushed > self.flush_every:
                f.flush()
                self._flushed = now

    def result(self, status="complete", events=None, stats=None, extra=None) -> Result:
        n = len(self.t)
        m = self.meta

        def stack(blocks, shape):
            # (one block -- a short run, or the ones mass_balance_error joined -- is
            # taken as it is: blocks are never written after they are appended)
            if len(blocks) == 1:
                return blocks[0]
            return np.concatenate(blocks, axis=0) if blocks else np.zeros((0,) + shape)

        return Result(
            t=np.array(self.t, dtype=float), meta=m,
            p_cells=stack(self.p, (m["n_stored_cells"],)) if self.store_fields else None,
            a_cells=stack(self.a, (m["n_stored_cells"],)) if self.store_fields else None,
            node_p=stack(self.node_p, (len(m["nodes"]),)),
            edge_q=stack(self.edge_q, (len(m["edges"]), 2)),
            bvol=stack(self.bvol, (len(m["boundaries"]),)),
            vol=stack(self.vol, ()),
            events=events if events is not None else EventTable(),
            stats=stats or {}, status=status, extra=extra or {},
            valve_c=stack(self.valve_c, (self.n_valves, 3)).reshape(n, self.n_valves, 3),
            series={k: stack(v, self.series_shapes[k]) for k, v in self.series.items()})

    def mass_balance_error(self) -> float:
        """:func:`mass_balance_error` of the states recorded so far."""
        if not self.t:
            return math.nan
        # (the joined blocks replace the lists: result() then joins one block each)
        self.vol = [np.concatenate(self.vol)]
        self.bvol = [np.concatenate(self.bvol)]
        return mass_balance_error(self.vol[0], self.bvol[0])

    def finish(self, status="complete", events=None, stats=None, extra=None) -> Result:
        res = self.result(status, events, stats, extra)
        f = self._h5
        if f is not None:
            ev = list(res.events)
            dt = np.dtype([("time", "f8"), ("kind", "S32"), ("element", "S128"),
                           ("via", "S128")])
            arr = np.array([(e.time, e.kind.encode(), e.element.encode(), e.via.encode())
                            for e in ev], dtype=dt)
            if "events" in f:
                del f["events"]
            f.create_dataset("events", data=arr, dtype=dt)
            for key, val in (("stats", res.stats), ("extra", res.extra)):
                if key in f:
                    del f[key]
                f.create_dataset(key, data=json.dumps(_jsonable(val)))
            f.attrs["status"] = status
            f.flush()
            f.close()
            self._h5 = None
        return res

    def close(self, status):
        """Mark the file with ``status`` and close it (after a failure or interrupt)."""
        if self._h5 is not None:
            self._h5.attrs["status"] = status
            self._h5.flush()
            self._h5.close()
            self._h5 = None


def _suggest(name, names):
    import difflib

    close = difflib.get_close_matches(str(name), [str(n) for n in names], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    return x


def load(path) -> Result:
    """Read a result written by :meth:`Result.save` or a run with an output file.

    A file from an interrupted or failed run loads with the times saved before it
    stopped (``result.status`` says which).
    """
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise PeelnetError(f"{path}: cannot open as a peelnet result file ({exc})") from None
    with f:
        if f.attrs.get("format") != "peelnet-result-1":
            raise PeelnetError(f"{path}: not a peelnet result file")
        meta = json.loads(f["meta"][()])
        meta["z"] = np.array(f["mesh/z"][:])
        meta["w"] = np.array(f["mesh/w"][:])
        n = f["t"].shape[0]
        # datasets are resized one after the other: keep the prefix all of them hold
        names = ["t", "nodes/pressure", "edges/flow", "boundary/volume", "volume"]
        if "valves/centre" in f:
            names.append("valves/centre")
        has_fields = "fields/pressure" in f
        if has_fields:
            names += ["fields/pressure", "fields/area"]
        series_names = []
        if "series" in f:
            f["series"].visititems(lambda k, obj: series_names.append(k)
                                   if hasattr(obj, "shape") else None)
        names += [f"series/{k}" for k in series_names]
        n = min(f[k].shape[0] for k in names)
        get = lambda k: np.array(f[k][:n])  # noqa: E731
        events = EventTable()
        if "events" in f:
            events = EventTable([(r["time"], r["kind"].decode(), r["element"].decode(),
                                  r["via"].decode()) for r in f["events"][:]])
        stats = json.loads(f["stats"][()]) if "stats" in f else {}
        extra = json.loads(f["extra"][()]) if "extra" in f else {}
        status = str(f.attrs.get("status", "unknown"))
        if status == "running":
            status = "interrupted"
        return Result(t=get("t"), meta=meta,
                      p_cells=get("fields/pressure") if has_fields else None,
                      a_cells=get("fields/area") if has_fields else None,
                      node_p=get("nodes/pressure"), edge_q=get("edges/flow"),
                      bvol=get("boundary/volume"), vol=get("volume"), events=events,
                      stats=stats, status=status, extra=extra,
                      valve_c=get("valves/centre") if "valves/centre" in f else
                      np.zeros((n, 0, 3)),
                      series={k: get(f"series/{k}") for k in series_names})
