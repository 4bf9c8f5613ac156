"""Build peeling networks over a ``networkx.MultiDiGraph``.

Nodes are boundaries (pressure or flow inlets, outlets) and junctions; edges are peeling
channels, hollow manifolds and check valves, keyed by their unique name. Every ``add_*`` call checks
its own arguments at once and raises :class:`~peelnet.errors.NetworkError` naming the
item; :meth:`Network.validate` checks the whole graph (connectivity to a pressure
boundary) before a solve. Quantities are SI floats, pint quantities or strings with units.

The graph is never mutated by a solve: ``steady`` and ``simulate`` read it.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import networkx as nx

from .elements import EDGE_ELEMENTS, NODE_ELEMENTS
from .errors import NetworkError
from .gap import DEFAULT_CONTACT_GAP, UC_MAX, GapLaw, area_from_gap
from .schedules import Function, Schedule, as_schedule
from .units import check_number, to_si

__all__ = ["Network", "NODE_KINDS", "EDGE_KINDS"]

NODE_KINDS = ("inlet", "outlet", "junction", *NODE_ELEMENTS)
EDGE_KINDS = ("channel", *EDGE_ELEMENTS)


def _err(msg):
    return NetworkError(msg)


class Network:
    """A network of peeling channels, manifolds, valves and boundaries.

    Parameters
    ----------
    viscosity : float or quantity
        Fluid viscosity (Pa s), the same everywhere.
    contact_gap : float or quantity
        Default contact-floor gap of channels (m), see
        :data:`peelnet.gap.DEFAULT_CONTACT_GAP`.

    Examples
    --------
    >>> import peelnet as pn
    >>> net = pn.Network(viscosity=1e-3)
    >>> net.add_inlet("in", pressure=30e3)
    >>> net.add_outlet("out")
    >>> net.add_channel("c1", "in", "out", length=20e-3, radius=0.25e-3,
    ...                 compliance=2.11e-12)
    """

    def __init__(self, viscosity=1e-3, contact_gap=DEFAULT_CONTACT_GAP):
        self._g = nx.MultiDiGraph()
        self._g.graph["viscosity"] = check_number(
            to_si(viscosity, "viscosity", "network viscosity", _err), "network viscosity",
            _err, positive=True, unit="Pa s")
        self._g.graph["contact_gap"] = check_number(
            to_si(contact_gap, "length", "network contact_gap", _err), "network contact_gap",
            _err, positive=True, unit="m")
        self._edges: dict[str, tuple[str, str]] = {}
        self.valves: dict[str, dict[str, Any]] = {}
        self.beams: dict[str, dict[str, Any]] = {}

    # ---------------------------------------------------------------------------------
    # properties
    # ---------------------------------------------------------------------------------
    @property
    def graph(self) -> nx.MultiDiGraph:
        """The ``networkx.MultiDiGraph`` underneath (edges keyed by name)."""
        return self._g

    @property
    def viscosity(self) -> float:
        return self._g.graph["viscosity"]

    @property
    def contact_gap(self) -> float:
        return self._g.graph["contact_gap"]

    @property
    def nodes(self) -> list[str]:
        return list(self._g.nodes)

    @property
    def edges(self) -> list[str]:
        return list(self._edges)

    @property
    def channels(self) -> list[str]:
        return [e for e in self._edges if self.edge(e)["kind"] == "channel"]

    @property
    def manifolds(self) -> list[str]:
        return [e for e in self._edges if self.edge(e)["kind"] == "manifold"]

    @property
    def check_valves(self) -> list[str]:
        return [e for e in self._edges if self.edge(e)["kind"] == "check_valve"]

    def node(self, name: str) -> dict:
        """Attributes of node ``name``."""
        if name not in self._g.nodes:
            raise NetworkError(f"unknown node {name!r}{self._suggest(name, self._g.nodes)}")
        return self._g.nodes[name]

    def edge(self, name: str) -> dict:
        """Attributes of edge ``name`` (includes ``u`` and ``v``)."""
        try:
            u, v = self._edges[name]
        except KeyError:
            raise NetworkError(f"unknown edge {name!r}{self._suggest(name, self._edges)}") from None
        return self._g.edges[u, v, name]

    def ends(self, name: str) -> tuple[str, str]:
        """``(start, end)`` nodes of edge ``name``."""
        self.edge(name)
        return self._edges[name]

    def law(self, channel: str) -> GapLaw:
        """The :class:`~peelnet.gap.GapLaw` of a channel."""
        d = self.edge(channel)
        if d["kind"] != "channel":
            raise NetworkError(f"edge {channel!r} is a {d['kind']}, not a peeling channel")
        return GapLaw(d["radius"], d["compliance"], self.viscosity, d["prewet"],
                      d["contact_gap"], d.get("law", "full") == "thin")

    def __contains__(self, name):
        return name in self._g.nodes or name in self._edges or name in self.valves \
            or name in self.beams

    def __repr__(self):
        kinds = {}
        for _, d in self._g.nodes(data=True):
            kinds[d["kind"]] = kinds.get(d["kind"], 0) + 1
        ek = {}
        for e in self._edges:
            k = self.edge(e)["kind"]
            ek[k] = ek.get(k, 0) + 1
        parts = [f"{n} {k}s" for k, n in {**kinds, **ek}.items()]
        if self.valves:
            parts.append(f"{len(self.valves)} valves")
        return f"<Network: {', '.join(parts) or 'empty'}; viscosity {self.viscosity:g} Pa s>"

    # ---------------------------------------------------------------------------------
    # building
    # ---------------------------------------------------------------------------------
    @staticmethod
    def _suggest(name, names):
        import difflib

        close = difflib.get_close_matches(str(name), [str(n) for n in names], n=1)
        return f" (did you mean {close[0]!r}?)" if close else ""

    def _new_name(self, name, what):
        if not isinstance(name, str) or not name:
            raise NetworkError(f"{what} name must be a non-empty string, got {name!r}")
        if name in self:
            raise NetworkError(f"duplicate name {name!r}: names of nodes, edges, valves and "
                               f"beams must be unique")
        return name

    def _pos(self, pos, what):
        if pos is None:
            return None
        try:
            x, y = (float(c) for c in pos)
        except (TypeError, ValueError):
            raise NetworkError(f"{what}: pos must be a pair of numbers, got {pos!r}") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise NetworkError(f"{what}: pos must be finite, got {pos!r}")
        return (x, y)

    def _schedule(self, value, quantity, what):
        try:
            return as_schedule(value, quantity, what)
        except (TypeError, ValueError) as exc:
            raise NetworkError(str(exc)) from None

    def add_inlet(self, name: str, pressure=None, *, flow=None, pos=None) -> None:
        """Add a boundary node with a prescribed pressure **or** flow rate.

        Parameters
        ----------
        name : str
        pressure : float, quantity, callable ``t -> Pa`` or Schedule
            Gauge pressure (Pa).
        flow : float, quantity, callable or Schedule
            Volume flow rate into the network (m^3/s), a syringe pump.
        pos : (x, y), optional
            Drawing position.
        """
        what = f"inlet {name!r}"
        self._new_name(name, "inlet")
        if (pressure is None) == (flow is None):
            raise NetworkError(f"{what}: give exactly one of pressure= or flow=")
        if pressure is not None:
            sched = self._schedule(pressure, "pressure", f"{what}.pressure")
            attrs = dict(kind="inlet", control="pressure", schedule=sched)
        else:
            sched = self._schedule(flow, "flow", f"{what}.flow")
            attrs = dict(kind="inlet", control="flow", schedule=sched)
        self._g.add_node(name, pos=self._pos(pos, what), **attrs)

    def add_outlet(self, name: str, pressure=0.0, *, pos=None) -> None:
        """Add an outlet: a boundary at prescribed pressure (gauge 0 by default)."""
        what = f"outlet {name!r}"
        self._new_name(name, "outlet")
        sched = self._schedule(pressure, "pressure", f"{what}.pressure")
        self._g.add_node(name, kind="outlet", control="pressure", schedule=sched,
                         pos=self._pos(pos, what))

    def add_junction(self, name: str, *, pos=None) -> None:
        """Add a junction: mass balance, no storage. With one edge it is a sealed end."""
        self._new_name(name, "junction")
        self._g.add_node(name, kind="junction", control=None, schedule=None,
                         pos=self._pos(pos, f"junction {name!r}"))

    def add_chamber(self, name: str, *, compliance, pos=None) -> None:
        """Add a compliant chamber: a node that stores ``V = C p`` (``compliance`` C in
        m^3/Pa, e.g. ``"0.5 uL/kPa"``); edges attach to it as to a junction. Its volume
        counts in ``res.volume()`` and the mass balance; ``res.node_volume(name)``."""
        NODE_ELEMENTS["chamber"].add(self, name, compliance, pos=pos)

    def _ends(self, what, u, v):
        for n in (u, v):
            if n not in self._g.nodes:
                raise NetworkError(f"{what}: unknown node {n!r}{self._suggest(n, self._g.nodes)}")
        if u == v:
            raise NetworkError(f"{what}: an edge from node {u!r} to itself is not allowed")

    def _size(self, value, quantity, what, unit, positive=True):
        v = to_si(value, quantity, what, _err)
        return check_number(v, what, _err, positive=positive, nonnegative=not positive,
                            unit=unit)

    def add_channel(self, name: str, u: str, v: str, *, length, radius, compliance,
                    prewet=0.0, contact_gap=None, law="full") -> None:
        """Add a peeling channel from node ``u`` to node ``v``.

        Parameters
        ----------
        length, radius : float or quantity
            Core length ``L`` and radius ``r`` (m).
        compliance : float or quantity
            ``a`` in the area law ``A = A0 + a p`` (m^2/Pa).
        prewet : float or quantity
            Gap at zero pressure ``h0`` (m); 0 is a dry channel (a sharp front).
        contact_gap : float or quantity, optional
            Contact-floor gap (m); the network default when omitted.
        law : {"full", "thin"}
            The full annulus law (default) or its thin-gap limit (the source paper's
            ``K = a^3 p^3 / (48 pi^2 mu r^2)``, about 12% too conductive at 30 kPa).
        """
        what = f"channel {name!r}"
        self._new_name(name, "channel")
        self._ends(what, u, v)
        L = self._size(length, "length", f"{what}.length", "m")
        r = self._size(radius, "length", f"{what}.radius", "m")
        a = self._size(compliance, "compliance", f"{what}.compliance", "m^2/Pa")
        h0 = self._size(prewet, "length", f"{what}.prewet", "m", positive=False)
        hc = self.contact_gap if contact_gap is None else self._size(
            contact_gap, "length", f"{what}.contact_gap", "m")
        if law not in ("full", "thin"):
            raise NetworkError(f"{what}.law: must be 'full' or 'thin', got {law!r}")
        if area_from_gap(hc, r) / (math.pi * r * r) > UC_MAX:
            raise NetworkError(f"{what}.contact_gap: {hc:g} m is too large for radius {r:g} m "
                               f"(contact area ratio must be <= {UC_MAX})")
        self._g.add_edge(u, v, key=name, kind="channel", length=L, radius=r, compliance=a,
                         prewet=h0, contact_gap=hc, law=law)
        self._edges[name] = (u, v)

    def add_manifold(self, name: str, u: str, v: str, *, length, radius) -> None:
        """Add a hollow manifold (rigid tube, Poiseuille flow, no storage)."""
        EDGE_ELEMENTS["manifold"].add(self, name, u, v, length=length, radius=radius)

    def add_check_valve(self, name: str, u: str, v: str, *, conductance,
                        cracking_pressure=0.0, band=None) -> None:
        """Add a check valve from node ``u`` to node ``v``: one-way flow, no storage.

        The flow from ``u`` to ``v`` is ``G max(p_u - p_v - p_crack, 0)``: exactly so
        outside ``0 < p_u - p_v - p_crack < band``, C1-smoothed (a cubic, at most
        ``4 G band / 27`` below) inside it; a valve passes nothing below its cracking
        pressure but a leak of ``1e-12 G (p_u - p_v)`` (see :mod:`peelnet.faces`).

        Parameters
        ----------
        conductance : float or quantity
            ``G``, the open conductance (m^3/(Pa s); e.g. ``"1e-12 m^3/(Pa*s)"``).
        cracking_pressure : float or quantity
            Pressure drop at which the valve opens (Pa, >= 0).
        band : float or quantity, optional
            Width of the smoothing band above the cracking pressure (Pa); default
            :data:`peelnet.elements.check_valve.DEFAULT_BAND` (1 Pa); 0 is the bare ramp.
        """
        EDGE_ELEMENTS["check_valve"].add(self, name, u, v, conductance=conductance,
                                         cracking_pressure=cracking_pressure, band=band)

    def add_valve(self, name: str, channel: str, span, control: str, coupling,
                  leak_gap=None, footprint: str = "cosine") -> None:
        """Add a pressure-coupled valve on a span of a peeling channel.

        Inside the span the gap area is ``A0 + a p - coupling * a * p_c * chi(z)`` with
        ``p_c`` the pressure of node ``control`` and ``chi`` a raised-cosine footprint.

        Parameters
        ----------
        channel : str
            The peeling channel squeezed by the valve.
        span : (float, float)
            Start and end of the footprint as fractions of the channel length.
        control : str
            Node whose pressure drives the valve (an inlet with a schedule, or a junction
            on a control line). A pressure inlet that only drives valves needs no edges.
        coupling : float
            ``b / a``: area squeezed per control pascal relative to the channel's
            compliance. The valve closes at about ``p_line / coupling``.
        leak_gap : float or quantity, optional
            Gap left when fully closed (m); default
            :data:`peelnet.valves.DEFAULT_LEAK_GAP` (20 nm).
        """
        from .elements.valve import add_valve

        add_valve(self, name, channel, span, control, coupling, leak_gap, footprint)

    def add_beam(self, name: str, *, length, height, width, modulus, density,
                 damping_ratio=0.0, slope_per_pressure=None, segments=(), offset=None,
                 elements: int = 40, load=0.0) -> None:
        """Add a clamped-free Euler-Bernoulli beam driven by channel pressures.

        Each ``(edge, x)`` in ``segments`` is a peeling channel whose mean pressure ``p``
        puts a slope kink ``slope_per_pressure * p`` into the beam at ``x`` from the clamp
        (one-way coupling: the fluid drives the beam). Positive deflection is the
        direction a positive pressure bends the beam. See :mod:`peelnet.beam`.

        Parameters
        ----------
        length, height, width : float or quantity
            Beam size (m); ``height`` is the bending thickness.
        modulus, density : float or quantity
            Young's modulus (Pa) and density (kg/m^3).
        damping_ratio : float
            Viscous damping ratio of the first mode (mass-proportional damping).
        slope_per_pressure : float, optional
            ``lambda`` (rad/Pa per segment); ``None`` uses the geometric estimate
            ``a / (pi r offset)`` of each segment's channel (needs ``offset``).
        segments : list of (str, float)
            Channel edges and their positions along the beam (m).
        offset : float, optional
            Channel offset from the neutral plane (m), for the default ``lambda``.
        elements : int
            Hermite finite elements along the beam.
        load : float
            Uniform external transverse load (N/m), positive along positive deflection.
        """
        from .beam import add_beam

        add_beam(self, name, length=length, height=height, width=width, modulus=modulus,
                 density=density, damping_ratio=damping_ratio,
                 slope_per_pressure=slope_per_pressure, segments=segments, offset=offset,
                 elements=elements, load=load)

    def manifold_conductance(self, name: str) -> float:
        """Poiseuille conductance ``pi R^4 / (8 mu L)`` (m^3/(Pa s)) of a manifold."""
        return EDGE_ELEMENTS["manifold"].conductance(self, self.edge(name))

    def conductance(self, name: str) -> float:
        """Conductance (m^3/(Pa s)) of a manifold, or the open one of a check valve."""
        d = self.edge(name)
        if d["kind"] in EDGE_ELEMENTS:
            return EDGE_ELEMENTS[d["kind"]].conductance(self, d)
        raise NetworkError(f"edge {name!r} is a peeling channel: its conductance follows "
                           f"its pressure (see Network.law)")

    # ---------------------------------------------------------------------------------
    # checks
    # ---------------------------------------------------------------------------------
    def pressure_nodes(self) -> list[str]:
        """Nodes whose pressure is prescribed (pressure inlets and outlets)."""
        return [n for n, d in self._g.nodes(data=True) if d["control"] == "pressure"]

    def validate(self, steady: bool = False) -> "Network":
        """Check the whole network; raise :class:`NetworkError` naming what is wrong.

        A connected part without a prescribed-pressure node (fed by flow inlets only, or
        sealed) is fine for a transient run as long as it stores fluid (a peeling
        channel): its pressure follows from the volume pumped in. It has no steady
        state, so ``steady=True`` refuses it, naming its nodes.
        """
        if not self._edges:
            raise NetworkError("the network has no edges")
        controls = {v["control"] for v in self.valves.values()}
        lonely = [n for n in self._g.nodes if self._g.degree(n) == 0
                  and not (n in controls and self._g.nodes[n]["control"] == "pressure")]
        if lonely:
            raise NetworkError(f"node(s) {', '.join(map(repr, lonely))} have no edges")
        for part in self.flow_only_parts():
            names = sorted(part)
            shown = ", ".join(map(repr, names[:6])) + (" ..." if len(names) > 6 else "")
            pumps = [n for n in names if self._g.nodes[n]["control"] == "flow"]
            if not pumps:
                raise NetworkError(f"the part of the network with nodes {shown} has no "
                                   f"pressure boundary and no flow inlet: nothing drives it "
                                   f"(connect it, or add an inlet)")
            if steady:
                why = (f"it is fed by flow inlets only ({', '.join(map(repr, pumps))}), so "
                       f"its pressure grows without bound")
                raise NetworkError(f"no steady state: the part of the network with nodes "
                                   f"{shown} has no prescribed-pressure boundary (inlet with "
                                   f"pressure= or outlet); {why}. A transient run "
                                   f"(simulate) handles it.")
            stores = any(d["kind"] == "channel" for _, _, d in
                         self._g.subgraph(part).edges(data=True)) or \
                any(self._g.nodes[n]["kind"] == "chamber" for n in part)
            if not stores:
                raise NetworkError(f"the part of the network with nodes {shown} has no "
                                   f"prescribed-pressure boundary and no peeling channel or "
                                   f"chamber to store fluid: its pressure is undetermined")
        for name, valve in self.valves.items():
            self._validate_valve(name, valve)
        return self

    def _validate_valve(self, name, valve):
        if valve["channel"] not in self._edges or self.edge(valve["channel"])["kind"] != \
                "channel":
            raise NetworkError(f"valve {name!r}: channel {valve['channel']!r} is not a "
                               f"peeling channel of the network")
        if valve["control"] not in self._g.nodes:
            raise NetworkError(f"valve {name!r}: control node {valve['control']!r} is gone")

    # ---------------------------------------------------------------------------------
    # networkx round trip
    # ---------------------------------------------------------------------------------
    def to_networkx(self) -> nx.MultiDiGraph:
        """A copy of the graph with all attributes (schedules as Schedule objects)."""
        g = self._g.copy()
        g.graph["edge_order"] = list(self._edges)
        g.graph["valves"] = {k: dict(v) for k, v in self.valves.items()}
        g.graph["beams"] = {k: dict(v) for k, v in self.beams.items()}
        return g

    @classmethod
    def from_networkx(cls, g: nx.MultiDiGraph) -> "Network":
        """Build (and check) a Network from a graph with peelnet attributes.

        Node attributes: ``kind`` (inlet/outlet/junction), ``control`` (pressure/flow),
        ``schedule`` (a number, quantity, callable or Schedule), ``pos``. Edge attributes:
        ``kind`` (channel/manifold/check_valve) and its sizes; the edge key is its name (or a ``name``
        attribute). Graph attributes: ``viscosity``, ``contact_gap``, ``valves``.
        """
        if not isinstance(g, (nx.MultiDiGraph, nx.DiGraph)):
            raise NetworkError(f"from_networkx needs a networkx DiGraph or MultiDiGraph, "
                               f"got {type(g).__name__}")
        net = cls(viscosity=g.graph.get("viscosity", 1e-3),
                  contact_gap=g.graph.get("contact_gap", DEFAULT_CONTACT_GAP))
        for n, d in g.nodes(data=True):
            kind = d.get("kind")
            if kind == "inlet":
                if d.get("control", "pressure") == "flow":
                    net.add_inlet(n, flow=d["schedule"], pos=d.get("pos"))
                else:
                    net.add_inlet(n, pressure=d.get("schedule", d.get("pressure")),
                                  pos=d.get("pos"))
            elif kind == "outlet":
                net.add_outlet(n, pressure=d.get("schedule", d.get("pressure", 0.0)),
                               pos=d.get("pos"))
            elif kind == "junction":
                net.add_junction(n, pos=d.get("pos"))
            elif kind in NODE_ELEMENTS:
                NODE_ELEMENTS[kind].from_attrs(net, n, d)
            else:
                raise NetworkError(f"node {n!r}: kind must be one of {NODE_KINDS}, got {kind!r}")
        edges: Iterable
        if g.is_multigraph():
            edges = list(g.edges(keys=True, data=True))
        else:
            edges = [(u, v, d.get("name"), d) for u, v, d in g.edges(data=True)]
        order = {name: i for i, name in enumerate(g.graph.get("edge_order", []))}
        edges.sort(key=lambda e: order.get(e[3].get("name", e[2]), len(order)))
        for u, v, k, d in edges:
            name = d.get("name", k)
            kind = d.get("kind")
            if kind == "channel":
                net.add_channel(name, u, v, length=d["length"], radius=d["radius"],
                                compliance=d["compliance"], prewet=d.get("prewet", 0.0),
                                contact_gap=d.get("contact_gap"), law=d.get("law", "full"))
            elif kind in EDGE_ELEMENTS:
                EDGE_ELEMENTS[kind].from_attrs(net, name, u, v, d)
            else:
                raise NetworkError(f"edge {name!r}: kind must be one of {EDGE_KINDS}, "
                                   f"got {kind!r}")
        for name, vd in g.graph.get("valves", {}).items():
            net.add_valve(name, **{k: v for k, v in vd.items() if k != "kind"})
        for name, bd in g.graph.get("beams", {}).items():
            net.add_beam(name, **{k: v for k, v in bd.items() if k != "kind"})
        return net

    def __getstate__(self):
        # discretisations kept for repeated runs are not part of the network
        state = dict(self.__dict__)
        state.pop("_systems", None)
        return state

    def copy(self) -> "Network":
        return Network.from_networkx(self.to_networkx())

    def boundary_schedules(self) -> dict[str, Schedule]:
        return {n: d["schedule"] for n, d in self._g.nodes(data=True) if d["schedule"] is not None}

    def has_callables(self) -> bool:
        return any(isinstance(s, Function) for s in self.boundary_schedules().values())

    def flow_only_parts(self) -> list:
        """Connected parts (sets of node names) with no prescribed-pressure node."""
        return [comp for comp in nx.weakly_connected_components(self._g)
                if not any(self._g.nodes[n]["control"] == "pressure" for n in comp)]

    def dead_end_parts(self) -> dict[str, str]:
        """Nodes that carry no steady flow, each mapped to the node it hangs from.

        A part of the network that is attached to the rest through a single node (its
        *root*) and holds no boundary (no pressure or flow node) carries no flow in a
        steady state, so its pressure is the root's. So is every node of a connected part
        with a single boundary node (the root). Found in linear time from the block-cut
        tree: blocks and cut nodes that do not lie between two boundary nodes are pruned
        leaf by leaf.
        """
        g = nx.Graph()
        g.add_nodes_from(self._g.nodes)
        g.add_edges_from((u, v) for u, v in self._g.edges())
        terminal = {n for n, d in self._g.nodes(data=True) if d["control"] in ("pressure", "flow")}
        root = {}
        single = set()                        # nodes of parts with one boundary node
        for comp in nx.connected_components(g):
            t = terminal & comp
            if len(t) <= 1:
                single |= comp
            if len(t) == 1:
                r = next(iter(t))
                root.update({n: r for n in comp if n != r})
        blocks = [b for b in nx.biconnected_components(g) if not b & single]
        seen = set()
        cuts = set()
        for b in blocks:
            cuts |= b & seen
            seen |= b
        # the block-cut tree: blocks ("b", k) and cut nodes ("c", n), as adjacency lists
        adj = {("b", k): [("c", c) for c in b & cuts] for k, b in enumerate(blocks)}
        for c in cuts:
            adj[("c", c)] = []
        for k, b in enumerate(blocks):
            for c in b & cuts:
                adj[("c", c)].append(("b", k))
        # a block counts through its own boundary nodes (cut nodes stand apart)
        term = {x: bool((blocks[x[1]] - cuts) & terminal) if x[0] == "b" else x[1] in terminal
                for x in adj}
        deg = {x: len(ys) for x, ys in adj.items()}
        alive = {x: True for x in adj}
        leaves = [x for x in adj if deg[x] <= 1 and not term[x]]
        while leaves:
            x = leaves.pop()
            if not alive[x]:
                continue
            alive[x] = False
            for y in adj[x]:
                if alive[y]:
                    deg[y] -= 1
                    if deg[y] <= 1 and not term[y]:
                        leaves.append(y)
        live = set()
        for x, on in alive.items():
            if on:
                live |= blocks[x[1]] if x[0] == "b" else {x[1]}
        live |= terminal - single
        for r in live:                        # each dead part touches the live set once
            stack = [m for m in g[r] if m not in live and m not in root]
            while stack:
                m = stack.pop()
                if m in root:
                    continue
                root[m] = r
                stack += [k for k in g[m] if k not in live and k not in root]
        return root

    def pressure_scale(self, t_end=None) -> float:
        """A pressure scale (Pa): the largest prescribed boundary pressure magnitude (over
        ``[0, t_end]`` for callables, sampled; see :meth:`peelnet.Function.max_abs`)."""
        vals = [d["schedule"].max_abs(t_end) for _, d in self._g.nodes(data=True)
                if d["control"] == "pressure"]
        return max(vals + [0.0])
