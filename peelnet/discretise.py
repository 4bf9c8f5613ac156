"""Network -> System: cells, faces, node unknowns, couplings and one fixed CSR pattern.

Unknowns, in this order: the cell pressures of every channel (channel by channel, from
its start node to its end node), then the node pressures that are not prescribed
(junctions and flow-controlled inlets).

Every pressure the kernels read is addressed by a *slot* in the extended vector
``P = [pressure unknowns | prescribed boundary pressures]``. A face joins two slots and
has a kind (:mod:`peelnet.faces`): a peeling-channel law (Kirchhoff flux), a linear
conductance (manifold) or a one-way ramp (check valve). A sealed channel end (a junction with only that channel) has no unknown and
no face: its flux is exactly zero and its pressure is that of the end cell.

A :class:`System` is plain, immutable data; it holds no state of a run.
"""

from __future__ import annotations

import functools
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import NetworkError
from .elements import EDGE_ELEMENTS
from .faces import CHECK, LINEAR, PEEL
from .gap import GapLaw
from .schedules import Function, Schedule

__all__ = ["System", "discretise", "Kern", "memory_estimate", "check_memory", "cell_counts"]

#: Arrays the compiled kernels read (all 1-D unless noted).
Kern = namedtuple("Kern", [
    "n_p",          # number of pressure unknowns (cells + free nodes)
    "n_cells",
    # laws (one per channel)
    "law_U0", "law_alpha", "law_Uc", "law_Jc", "law_Ic", "law_k", "law_pir2", "law_thin",
    "law_Ul", "law_fc", "law_PD",   # leak floor (valve spans): area floor, series, P(D)
    # cells
    "cell_law", "cell_w", "cell_beta", "cell_ctrl",
    # faces
    "face_L", "face_R", "face_d", "face_law", "face_cond", "face_beta", "face_ctrl",
    "face_cL", "face_cR", "face_bL", "face_bR",
    # face kind (faces.PEEL / LINEAR / CHECK; face_law >= 0 exactly for PEEL) and the
    # check valves' cracking pressure and smoothing band (Pa)
    "face_kind", "face_crack", "face_band",
    # sources (flow-controlled inlets): row of the node unknown, index into q values
    "src_row",
    # Jacobian positions in the CSR data array
    "cell_pos", "face_pos",  # (n_cells, 2): diag, ctrl ; (n_faces, 6): LL LR RL RR Lc Rc
    # free nodes: Kirchhoff-transformed Newton update (node_law -1: plain update), the
    # summed conductance of each one's manifolds (m^3/(Pa s), inf on a check valve; the
    # update of a node with both is transformed only where a peeling face conducts more), and
    # the peeling faces at each node (CSR-like: node_face[node_face_off[j]:...[j+1]])
    "node_law", "node_glin", "node_face_off", "node_face",
    # chambers: compliance (m^3/Pa; 0 for a junction) of each free node, and the CSR
    # position of its diagonal
    "node_C", "node_dpos",
    # free nodes whose Newton iterates are kept between their neighbours' pressures
    # (joined by peeling channels and check valves only; see stepper._clip_nodes): their
    # faces, CSR-like
    "node_clip_off", "node_clip",
    # channel structure for the active set: cell offsets, first face, whether the start /
    # end has a node face, channels that stay fully active (valves, pre-wet), the P slots
    # of the end nodes (-1: sealed) and their free-node index (-1: prescribed or sealed)
    "ch_off", "ch_face0", "ch_hasu", "ch_hasv", "ch_fixed", "ch_uslot", "ch_vslot",
    "ch_ujn", "ch_vjn", "lin_faces", "node_lin", "cell_Vdry",
    # manifolds inside a floating manifold cluster (see floating_clusters): their
    # Jacobian entries are left to the linear solver, which keeps the cluster's common
    # mode apart (1) or not (0)
    "face_clu",
    # booking of a free node's residual imbalance (exact mass balance under inexact
    # Newton): into the cell of one of its peeling faces (``node_face``) when active,
    # else out through the prescribed-pressure boundary reached over manifolds
    # and check valves (``node_bk_dir``, -1: none), else into the cell of a node reached
    # over them that has peeling faces (``node_bk_node``, -1: none); ``node_src`` marks
    # flow inlets, ``node_fed`` the free nodes a flow inlet reaches over manifolds and
    # check valves (itself included): they can push fluid into dry channels
    "node_bk_dir", "node_bk_node", "node_src", "node_fed",
    # floating manifold clusters: each free node's cluster (-1: none), and every face of
    # each free node (CSR-like; each cluster's common pressure is balanced exactly)
    "node_clu", "node_all_off", "node_all",
])

#: A cluster of nodes joined by manifolds counts as *floating* when its manifold
#: conductance to prescribed-pressure nodes is below this fraction of its largest
#: internal one: its common pressure is then set by the (possibly ~1e-19 times weaker)
#: peeling channels around it, and the node solve keeps that common mode apart.
FLOATING_ANCHOR = 1e-6


@dataclass(frozen=True, eq=False)
class System:
    """The discretised network (immutable).

    Attributes
    ----------
    n : int
        Number of unknowns.
    kern : Kern
        Flat arrays read by the compiled kernels.
    indptr, indices : ndarray
        The fixed CSR pattern of the Jacobian (``n x n``).
    channels : list of str
        Channel names in unknown order; ``cell_offset[c]:cell_offset[c+1]`` are its cells.
    z, w : ndarray
        Cell-centre positions from the channel start (m) and cell widths (m).
    node_slot : dict
        Node name -> slot in ``P`` (a sealed end points at its end cell).
    dirichlet, flows : list of str
        Prescribed-pressure nodes (slot ``n_p + k``) and flow-controlled inlets.
    """

    network: object
    n: int
    n_p: int
    n_cells: int
    kern: Kern
    indptr: np.ndarray
    indices: np.ndarray
    channels: list
    cell_offset: np.ndarray
    z: np.ndarray
    w: np.ndarray
    laws: list
    node_slot: dict
    free_nodes: list
    dirichlet: list
    flows: list
    schedules: dict
    manifolds: list
    edge_faces: dict            # edge name -> (first face, last face) indices
    sealed: dict                # sealed node -> (channel, "start"|"end")
    clusters: list = field(default_factory=list)   # floating manifold clusters (node idx)
    #: the valves' monitors (:func:`peelnet.valve_cells.apply_valves`), one dict each
    valves: list = field(default_factory=list)
    #: derived data reused by runs of this system (the linear solver's plan, ...)
    memo: dict = field(default_factory=dict, compare=False, repr=False)

    # -- convenience -------------------------------------------------------------------
    @property
    def nnz(self) -> int:
        return int(self.indptr[-1])

    @property
    def n_faces(self) -> int:
        return int(self.kern.face_L.size)

    @property
    def n_bnd(self) -> int:
        return len(self.dirichlet) + len(self.flows)

    @property
    def boundaries(self) -> list:
        """Boundary node names, in the order of boundary-flux arrays."""
        return list(self.dirichlet) + list(self.flows)

    def cells_of(self, channel: str) -> slice:
        c = self.channels.index(channel)
        return slice(int(self.cell_offset[c]), int(self.cell_offset[c + 1]))

    def channel_index(self, channel: str) -> int:
        try:
            return self.channels.index(channel)
        except ValueError:
            raise NetworkError(f"{channel!r} is not a peeling channel of this network") from None

    def bc_pressures(self, t: float, from_left: bool = False) -> np.ndarray:
        """Prescribed pressures at time ``t`` (Python evaluation of every schedule)."""
        side = "left" if from_left else "right"
        return np.array([self.schedules[n](t, side) for n in self.dirichlet], dtype=float)

    def bc_pressures_at(self, ts, from_left: bool = False) -> np.ndarray:
        """:meth:`bc_pressures` at each time of ``ts``: shape ``(len(ts), n_dirichlet)``."""
        side = "left" if from_left else "right"
        ts = np.asarray(ts, float)
        if not self.dirichlet:
            return np.zeros((ts.size, 0))
        if ts.size <= 4:        # (a start, a final state: the scalar path, one array)
            sch = [self.schedules[n] for n in self.dirichlet]
            return np.array([[f(t, side) for f in sch] for t in ts.ravel().tolist()],
                            dtype=float).reshape(ts.size, len(sch))
        return np.stack([self.schedules[n].values(ts, side) for n in self.dirichlet], axis=1)

    def bc_flows(self, t: float, from_left: bool = False) -> np.ndarray:
        side = "left" if from_left else "right"
        return np.array([self.schedules[n](t, side) for n in self.flows], dtype=float)

    def csr(self, data: np.ndarray) -> sp.csr_matrix:
        """The Jacobian as a scipy CSR matrix, given its data array."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def pressure_scale(self) -> float:
        return self.network.pressure_scale()


def _cell_widths(length: float, spec, name: str) -> np.ndarray:
    if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        if spec < 1:
            raise NetworkError(f"channel {name!r}: cells must be >= 1, got {spec}")
        return np.full(int(spec), length / int(spec))
    w = np.asarray(spec, dtype=float)
    if w.ndim != 1 or w.size < 1 or np.any(~np.isfinite(w)) or np.any(w <= 0):
        raise NetworkError(f"channel {name!r}: cell widths must be a non-empty sequence of "
                           f"positive numbers")
    return w * (length / w.sum())


#: Bytes a run needs per cell and per free node (the system, the stepper's history and
#: work arrays, the linear solver), and per saved value (two fields per stored cell,
#: node pressures, two flows per edge). Measured: the tracemalloc peak of a whole
#: ``simulate`` of one channel of 2e5 cells saving 2 times is 296 MB, 1480 B per cell
#: (results included); rounded up. BYTES_PER_NODE is a provisional bound.
BYTES_PER_CELL = 1500
BYTES_PER_NODE = 2500
BYTES_PER_SAVED_VALUE = 8


def cell_counts(net, cells) -> dict:
    """Cells of every channel for the ``cells`` argument of :func:`discretise`, without
    allocating anything."""
    out = {}
    for name in net.channels:
        spec = cells
        if isinstance(cells, dict):
            if name in cells:
                spec = cells[name]
            elif "default" in cells:
                spec = cells["default"]
            else:
                raise NetworkError(f"cells: no entry for channel {name!r} and no 'default'")
        if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
            if spec < 1:
                raise NetworkError(f"channel {name!r}: cells must be >= 1, got {spec}")
            out[name] = int(spec)
        else:
            try:
                out[name] = len(spec)
            except TypeError:
                raise NetworkError(f"channel {name!r}: cells must be a positive integer or "
                                   f"a sequence of widths, got {spec!r}") from None
    return out


@functools.lru_cache(maxsize=1)
def default_memory_limit() -> float:
    """Half the physical memory (bytes), or 8 GiB when it cannot be read (read once)."""
    import os

    try:
        return 0.5 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return 8.0 * 2 ** 30


def memory_estimate(net, cells, n_saved=101, stored_channels=None) -> dict:
    """Estimated memory of a run (bytes): ``system`` (discretisation, stepper, solver),
    ``results`` (saved fields and series) and their ``total``; ``cells`` is the total
    cell count. ``stored_channels``: number of channels whose fields are saved (all by
    default)."""
    counts = cell_counts(net, cells)
    n_cells = sum(counts.values())
    n_nodes = len(net.nodes)
    n_edges = len(net.edges)
    if stored_channels is None:
        stored = n_cells
    else:
        stored = sum(sorted(counts.values(), reverse=True)[:int(stored_channels)])
    system = BYTES_PER_CELL * n_cells + BYTES_PER_NODE * (n_nodes + n_edges)
    results = BYTES_PER_SAVED_VALUE * int(n_saved) * (2 * stored + n_nodes + 2 * n_edges + 4)
    return {"cells": n_cells, "system": float(system), "results": float(results),
            "total": float(system + results)}


def _fmt_bytes(b: float) -> str:
    for unit, f in (("TiB", 2 ** 40), ("GiB", 2 ** 30), ("MiB", 2 ** 20), ("KiB", 2 ** 10)):
        if b >= f:
            return f"{b / f:.3g} {unit}"
    return f"{b:.0f} B"


def check_memory(net, cells, n_saved=101, stored_channels=None, limit=None) -> dict:
    """Refuse (``NetworkError`` naming ``cells`` and the estimate) a run that would need
    more than ``limit`` bytes (default :func:`default_memory_limit`; a string such as
    ``"8 GiB"`` works). Returns the estimate."""
    from .units import to_si

    est = memory_estimate(net, cells, n_saved, stored_channels)
    lim = default_memory_limit() if limit is None else to_si(limit, "memory", "memory_limit",
                                                            NetworkError)
    if est["total"] > lim:
        raise NetworkError(
            f"cells = {cells!r} gives {est['cells']:.4g} cells: the run would need about "
            f"{_fmt_bytes(est['total'])} ({_fmt_bytes(est['system'])} for the system, "
            f"{_fmt_bytes(est['results'])} for {n_saved} saved times), above the limit of "
            f"{_fmt_bytes(lim)}. Use fewer cells, fewer saved times or fields=False, or raise "
            f"memory_limit.")
    return est


def dead_end_manifolds(g, skip=()):
    """Junctions reached by one manifold only, and repeatedly trees of them:
    ``({node: node it hangs from}, {manifold names})``.

    They carry no flow (manifolds store nothing), so :func:`discretise` lumps each into
    the node it hangs from (same unknown). Kept apart, the pair of rows
    ``[g, -g; -g, g + eps]`` would leave a pivot ``eps``, lost to round-off when ``eps``
    is a dry channel's conductance (~1e-19 g).
    """
    pruned, pruned_edges = {}, set()
    # the junctions that may hang, with their edges (a self-loop twice, as a node's in-
    # and out-edges list it), in one pass over the edges; each pass below reads these
    inc = {n: [] for n, d in g.nodes(data=True) if d["kind"] == "junction" and n not in skip}
    kind = {}
    for u, v, k, d in g.edges(keys=True, data=True):
        kind[u, v, k] = d["kind"]
        for n in (u, v):
            if n in inc:
                inc[n].append((u, v, k))
    cand = list(inc.items())
    changed = True
    while changed:
        changed = False
        for n, edges in cand:
            if n in pruned:
                continue
            live = [e for e in edges if e[2] not in pruned_edges]
            if len(live) == 1 and kind[live[0]] == "manifold":
                u, v, k = live[0]
                pruned[n] = v if u == n else u
                pruned_edges.add(k)
                changed = True
    return pruned, pruned_edges


def floating_clusters(face_L, face_R, face_law, face_cond, n_cells, n_p, node_C=None):
    """Clusters of free nodes joined by manifolds whose common pressure is not pinned
    by a manifold to a prescribed-pressure node.

    Such a cluster's rows are ``g (p_i - p_j) + eps_i`` with ``eps`` the conductance of
    the peeling channels around it -- ~1e-19 g when they are dry. Assembled as
    ``g + eps`` the diagonal loses ``eps`` to round-off and the common mode becomes
    singular; :mod:`peelnet.linalg` therefore sums the cluster's rows (where the
    manifold terms cancel exactly) and solves for the common pressure apart.

    A cluster with a chamber (``node_C > 0``) is not floating: its common mode stores
    ``C / h`` per step.

    Returns ``(clusters, faces)``: a list of member lists (free-node indices, sorted) and
    the boolean mask of the manifold faces inside them.
    """
    n_nodes = n_p - n_cells
    parent = list(range(n_nodes))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    lin = np.flatnonzero(face_law < 0)
    internal = np.zeros(face_L.size, dtype=bool)
    for f in lin:
        a, b = int(face_L[f]) - n_cells, int(face_R[f]) - n_cells
        if 0 <= a < n_nodes and 0 <= b < n_nodes:
            internal[f] = True
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[ra] = rb
    g_in, g_anchor, members = {}, {}, {}
    for f in lin:
        a, b = int(face_L[f]) - n_cells, int(face_R[f]) - n_cells
        if internal[f]:
            r = find(a)
            g_in[r] = max(g_in.get(r, 0.0), float(face_cond[f]))
        else:
            for x, y in ((a, b), (b, a)):
                if 0 <= x < n_nodes and not 0 <= y < n_nodes and y + n_cells >= n_p:
                    r = find(x)
                    g_anchor[r] = g_anchor.get(r, 0.0) + float(face_cond[f])
    for j in range(n_nodes):
        members.setdefault(find(j), []).append(j)
    stores = (lambda m: False) if node_C is None else (lambda m: bool(np.any(node_C[m] > 0)))
    clusters = [sorted(m) for r, m in members.items()
                if len(m) > 1 and g_anchor.get(r, 0.0) < FLOATING_ANCHOR * g_in.get(r, 0.0)
                and not stores(m)]
    in_cluster = np.zeros(n_nodes, dtype=bool)
    for m in clusters:
        in_cluster[m] = True
    faces = np.zeros(face_L.size, dtype=bool)
    for f in np.flatnonzero(internal):
        faces[f] = in_cluster[int(face_L[f]) - n_cells]
    return clusters, faces


def _node_graph(face_L, face_R, face_law, n_cells, n_p):
    """Adjacency lists of the free nodes over the faces with ``face_law < 0`` that join
    two of them (manifolds and check valves)."""
    n_nodes = n_p - n_cells
    nbr = [[] for _ in range(n_nodes)]
    for f in np.flatnonzero(face_law < 0):
        a, b = int(face_L[f]) - n_cells, int(face_R[f]) - n_cells
        if 0 <= a < n_nodes and 0 <= b < n_nodes:
            nbr[a].append(b)
            nbr[b].append(a)
    return nbr


def _peeling_neighbours(face_L, face_R, face_law, n_cells, n_p, node_face_off):
    """For every free node without peeling faces, the nearest free node it reaches over
    the faces with ``face_law < 0`` that has some (breadth first; -1: none, or it has
    its own)."""
    n_nodes = n_p - n_cells
    nbr = _node_graph(face_L, face_R, face_law, n_cells, n_p)
    has = np.diff(node_face_off) > 0
    out = np.full(n_nodes, -1, dtype=np.int64)
    for j in range(n_nodes):
        if has[j]:
            continue
        seen, frontier = {j}, [j]
        while frontier and out[j] < 0:
            nxt = []
            for a in frontier:
                for b in nbr[a]:
                    if b in seen:
                        continue
                    if has[b]:
                        out[j] = b
                        break
                    seen.add(b)
                    nxt.append(b)
                if out[j] >= 0:
                    break
            frontier = nxt
    return out


def _fed_nodes(face_L, face_R, face_law, n_cells, n_p, src):
    """1 for every free node reached from a flow inlet (``src``, node indices) over the
    faces with ``face_law < 0`` (the inlet itself included), else 0."""
    n_nodes = n_p - n_cells
    nbr = _node_graph(face_L, face_R, face_law, n_cells, n_p)
    out = np.zeros(n_nodes, dtype=np.int64)
    frontier = [int(j) for j in src]
    out[frontier] = 1
    while frontier:
        nxt = []
        for a in frontier:
            for b in nbr[a]:
                if out[b] == 0:
                    out[b] = 1
                    nxt.append(b)
        frontier = nxt
    return out


def _manifold_drains(face_L, face_R, face_law, n_cells, n_p, face_bL, face_bR):
    """For every free node, the index of a prescribed-pressure boundary it reaches over
    the faces with ``face_law < 0`` (manifolds and check valves; breadth first; -1 when
    it reaches none)."""
    n_nodes = n_p - n_cells
    nbr = [[] for _ in range(n_nodes)]
    out = np.full(n_nodes, -1, dtype=np.int64)
    for f in np.flatnonzero(face_law < 0):
        a, b = int(face_L[f]) - n_cells, int(face_R[f]) - n_cells
        if 0 <= a < n_nodes and 0 <= b < n_nodes:
            nbr[a].append(b)
            nbr[b].append(a)
        elif 0 <= a < n_nodes and face_bR[f] >= 0 and face_R[f] >= n_p:
            out[a] = face_bR[f]
        elif 0 <= b < n_nodes and face_bL[f] >= 0 and face_L[f] >= n_p:
            out[b] = face_bL[f]
    frontier = [j for j in range(n_nodes) if out[j] >= 0]
    while frontier:
        nxt = []
        for j in frontier:
            for k in nbr[j]:
                if out[k] < 0:
                    out[k] = out[j]
                    nxt.append(k)
        frontier = nxt
    return out


def _freeze(x):
    """A hashable, comparable image of network attributes (dicts, lists, arrays,
    schedules and numbers)."""
    t = type(x)
    if t is str or t is float or t is int or x is None or t is bool:
        return x                 # (most attributes: the cheap test first)
    if t is dict:
        return tuple(sorted((k if type(k) is str else str(k), _freeze(v))
                            for k, v in x.items()))
    if isinstance(x, dict):
        return tuple(sorted((str(k), _freeze(v)) for k, v in x.items()))
    if isinstance(x, (list, tuple)):
        return tuple(_freeze(v) for v in x)
    if isinstance(x, np.ndarray):
        return ("array", x.dtype.str, x.shape, x.tobytes())
    if isinstance(x, (float, np.floating)):
        return float(x)
    if isinstance(x, Schedule):
        return x        # (compared by value; its hash formats its whole table)
    try:
        hash(x)
    except TypeError:
        return ("id", id(x))
    return x


def fingerprint(net, cells) -> tuple:
    """Everything a discretisation depends on: the graph (nodes, edges and their
    attributes, in order), valves, beams, the fluid and the cell specification."""
    g = net.graph
    return (_freeze(dict(g.graph)),
            tuple((n, _freeze(d)) for n, d in g.nodes(data=True)),
            tuple((u, v, k, _freeze(d)) for u, v, k, d in g.edges(keys=True, data=True)),
            tuple(net.edges), _freeze(net.valves), _freeze(net.beams), _freeze(cells))


#: Systems kept per network for repeated runs (most recent first).
_CACHE_SIZE = 2


def discretise(net, cells=64) -> System:
    """Discretise ``net`` (validated first).

    Parameters
    ----------
    net : Network
    cells : int or dict
        Cells per channel: one count for all, or ``{channel: count or widths}`` with a
        ``"default"`` entry (widths are relative and rescaled to the channel length).

    A network run again with the same content and cells gets the same (immutable)
    :class:`System` back: the last few are kept on the network, keyed on a fingerprint
    of everything they depend on (so an edit of ``net.graph`` itself is seen too). A
    kept system of at most ~16 MB of work tables also keeps those of its last finished
    run, reset for the next (:mod:`peelnet.transient`: a repeated short run then skips
    making them).
    """
    key = fingerprint(net, cells)
    cache = net.__dict__.setdefault("_systems", [])
    for k, sysm in cache:
        if k == key:
            return sysm
    sysm = _discretise(net, cells)
    cache.insert(0, (key, sysm))
    del cache[_CACHE_SIZE:]
    return sysm


def _law_key(law) -> tuple:
    """A law's identity for sharing and for its constants: its fields with their types
    and exact bits (``==`` takes 0.0 for -0.0 and a float32 for the float64 it equals)."""
    return (type(law),) + tuple((type(v), v.hex() if type(v) is float else v)
                                for v in (getattr(law, f) for f in law.__dataclass_fields__))


class _LawValues(namedtuple("_LawValues", "constants leak u_dry pir2 open_at_rest")):
    """What a discretisation takes from one law: its kernel constants, its leak-floor
    constants, the stored area at zero pressure (dry), pi r^2, and whether its prewet
    gap is already past the contact transition (U0 >= Uc)."""

    @classmethod
    def of(cls, law):
        return cls(law.constants(), law.leak_constants(),
                   float(law._eval(np.array([0.0]))[0][0]), law.pir2, law.U0 >= law.Uc)


def _discretise(net, cells) -> System:
    net.validate()
    check_memory(net, cells, n_saved=0)
    g = net.graph
    chans = net.channels
    mans = net.manifolds

    def cell_spec(name):
        if isinstance(cells, dict):
            if name in cells:
                return cells[name]
            if "default" in cells:
                return cells["default"]
            raise NetworkError(f"cells: no entry for channel {name!r} and no 'default'")
        return cells

    # every edge's attributes and ends, looked up once (Network.edge checks the name)
    E = {e: net.edge(e) for e in net.edges}
    ends = {e: net.ends(e) for e in net.edges}
    chan_index = {ch: c for c, ch in enumerate(chans)}

    # ---- control references (valves) --------------------------------------------------
    control_nodes = {v["control"] for v in net.valves.values()}

    # ---- sealed channel ends ----------------------------------------------------------
    sealed = {}
    for n, d in g.nodes(data=True):
        if d["kind"] == "junction" and g.degree(n) == 1 and n not in control_nodes:
            (u, v, k), = list(g.in_edges(n, keys=True)) + list(g.out_edges(n, keys=True))
            if g.edges[u, v, k]["kind"] == "channel":
                sealed[n] = (k, "end" if v == n else "start")
    for ch in chans:
        u, v = ends[ch]
        if u in sealed and v in sealed:
            raise NetworkError(f"channel {ch!r} is sealed at both ends and has no boundary")

    # ---- dead-end manifold trees (lumped into the node they hang from) ---------------
    pruned, pruned_edges = dead_end_manifolds(g, skip=sealed)

    def _root(n):
        while n in pruned:
            n = pruned[n]
        return n

    # ---- cells ------------------------------------------------------------------------
    widths = [_cell_widths(E[c]["length"], cell_spec(c), c) for c in chans]
    cell_offset = np.zeros(len(chans) + 1, dtype=np.int64)
    cell_offset[1:] = np.cumsum([w.size for w in widths])
    n_cells = int(cell_offset[-1])
    w_all = np.concatenate(widths) if widths else np.zeros(0)
    z_all = np.concatenate([np.cumsum(w) - 0.5 * w for w in widths]) if widths else np.zeros(0)

    # ---- nodes --------------------------------------------------------------------------
    dirichlet = [n for n, d in g.nodes(data=True) if d["control"] == "pressure"]
    flows = [n for n, d in g.nodes(data=True) if d["control"] == "flow"]
    free_nodes = [n for n, d in g.nodes(data=True)
                  if d["control"] != "pressure" and n not in sealed and n not in pruned]
    n_p = n_cells + len(free_nodes)
    node_slot = {}
    for j, n in enumerate(free_nodes):
        node_slot[n] = n_cells + j
    for k, n in enumerate(dirichlet):
        node_slot[n] = n_p + k
    for n, (ch, side) in sealed.items():
        c = chan_index[ch]
        node_slot[n] = int(cell_offset[c + 1] - 1 if side == "end" else cell_offset[c])
    for n in pruned:
        node_slot[n] = node_slot[_root(n)]
    bnd_index = {n: k for k, n in enumerate(dirichlet + flows)}

    # ---- laws (one per channel; valves append their own) -------------------------------
    # (equal laws -- a frozen dataclass, compared by value -- share one object, and their
    # constants are evaluated once: an array's 10^4 identical channels have one law)
    shared = {}
    laws = []
    for c in chans:
        law = net.law(c)
        laws.append(shared.setdefault(_law_key(law), law))

    cell_ch = np.repeat(np.arange(len(chans), dtype=np.int64), np.diff(cell_offset))
    cell_law = cell_ch.copy()       # (valves point their spans at laws of their own)
    cell_beta = np.zeros(n_cells)
    cell_ctrl = np.full(n_cells, -1, dtype=np.int64)

    # ---- faces ----------------------------------------------------------------------------
    # each channel's faces in order: its entrance (unless sealed), one between each pair
    # of neighbouring cells, its exit (unless sealed); then one face per edge that stores
    # nothing. Built as arrays: a network of 10^4 channels x 32 cells has 3.3 x 10^5.
    n_ch = len(chans)
    n_cell_c = np.diff(cell_offset)
    ch_hasu = np.array([0 if ends[ch][0] in sealed else 1 for ch in chans], dtype=np.int64)
    ch_hasv = np.array([0 if ends[ch][1] in sealed else 1 for ch in chans], dtype=np.int64)
    ch_first = np.zeros(n_ch + 1, dtype=np.int64)
    ch_first[1:] = np.cumsum(n_cell_c - 1 + ch_hasu + ch_hasv)
    n_chf = int(ch_first[-1])
    cfL, cfR = np.empty(n_chf, dtype=np.int64), np.empty(n_chf, dtype=np.int64)
    cfcL, cfcR = np.empty(n_chf, dtype=np.int64), np.empty(n_chf, dtype=np.int64)
    cfd = np.empty(n_chf)
    inner = np.ones(n_cells, dtype=bool)
    inner[cell_offset[:-1]] = False            # (every channel has a cell)
    j = np.flatnonzero(inner)                  # cells with a cell before them
    cj = cell_ch[j]
    f = ch_first[cj] + ch_hasu[cj] + (j - cell_offset[cj] - 1)
    cfL[f], cfR[f], cfcL[f], cfcR[f] = j - 1, j, j - 1, j
    cfd[f] = 0.5 * (w_all[j - 1] + w_all[j])
    cu = np.flatnonzero(ch_hasu)               # entrances
    f, o = ch_first[cu], cell_offset[cu]
    cfL[f] = [node_slot[ends[chans[c]][0]] for c in cu.tolist()]
    cfR[f], cfcL[f], cfcR[f], cfd[f] = o, -1, o, 0.5 * w_all[o]
    cv = np.flatnonzero(ch_hasv)               # exits
    f, o = ch_first[cv + 1] - 1, cell_offset[cv + 1] - 1
    cfR[f] = [node_slot[ends[chans[c]][1]] for c in cv.tolist()]
    cfL[f], cfcL[f], cfcR[f], cfd[f] = o, o, -1, 0.5 * w_all[o]
    edge_faces = {ch: (int(ch_first[c]), int(ch_first[c + 1]) - 1)
                  for c, ch in enumerate(chans)}
    # edges that store nothing (the registered edge elements): one face each, of their
    # face kind, between their nodes' slots
    xL, xR, xd, xcond, xkind, xcrack, xband = [], [], [], [], [], [], []
    for kind, el in EDGE_ELEMENTS.items():
        for e in (mans if kind == "manifold" else [e for e in E if E[e]["kind"] == kind]):
            if e in pruned_edges:
                edge_faces[e] = (-1, -1)           # lumped dead end: no face, no flow
                continue
            u, v = ends[e]
            cond, d, crack, band = el.face(net, E[e])
            edge_faces[e] = (n_chf + len(xL), n_chf + len(xL))
            xL.append(node_slot[u]); xR.append(node_slot[v]); xd.append(d)
            xcond.append(cond); xkind.append(el.face_kind); xcrack.append(crack)
            xband.append(band)
    n_x = len(xL)
    n_faces = n_chf + n_x
    face_L = np.concatenate([cfL, np.array(xL, dtype=np.int64)])
    face_R = np.concatenate([cfR, np.array(xR, dtype=np.int64)])
    face_d = np.concatenate([cfd, np.array(xd, dtype=float)])
    flaw = np.concatenate([np.repeat(np.arange(n_ch, dtype=np.int64), np.diff(ch_first)),
                           np.full(n_x, -1, dtype=np.int64)])
    face_cond_a = np.concatenate([np.zeros(n_chf), np.array(xcond, dtype=float)])
    fcL_a = np.concatenate([cfcL, np.full(n_x, -1, dtype=np.int64)])
    fcR_a = np.concatenate([cfcR, np.full(n_x, -1, dtype=np.int64)])
    face_kind = np.concatenate([np.full(n_chf, PEEL, dtype=np.int64),
                                np.array(xkind, dtype=np.int64)])
    face_crack = np.concatenate([np.zeros(n_chf), np.array(xcrack, dtype=float)])
    face_band = np.concatenate([np.zeros(n_chf), np.array(xband, dtype=float)])
    # (the node-to-node analyses below are those of linear manifolds only)
    lin_mark = np.where(face_kind == LINEAR, -1, 0).astype(np.int64)
    face_beta = np.zeros(n_faces)
    face_ctrl = np.full(n_faces, -1, dtype=np.int64)

    # boundary index of each slot (-1: a cell, a plain free node)
    slot_b = np.full(n_p + len(dirichlet), -1, dtype=np.int64)
    for nd, sl in node_slot.items():
        if nd not in sealed and nd not in pruned:
            slot_b[sl] = bnd_index.get(nd, -1)
    face_bL = slot_b[face_L]
    face_bR = slot_b[face_R]

    # Valve couplings fill cell_beta / cell_ctrl / face_beta / face_ctrl in place.
    valves = []
    if net.valves:
        from .valve_cells import apply_valves

        valves = apply_valves(net, chans, cell_offset, z_all, w_all, laws, node_slot, face_L,
                              face_R, flaw, edge_faces, cell_law, cell_beta, cell_ctrl,
                              face_beta, face_ctrl)
    # A cached cell value may be reused for a face only when the face law is the cell law.
    for arr in (fcL_a, fcR_a):
        has = np.flatnonzero(arr >= 0)
        ci = arr[has]
        other = ((face_beta[has] != cell_beta[ci]) | (face_ctrl[has] != cell_ctrl[ci])
                 | (flaw[has] != cell_law[ci]))
        arr[has[other]] = -1
    # constants once per distinct law (valve laws included)
    per_law, lawk = {}, []
    for law in laws:
        key = _law_key(law)
        if key not in per_law:
            per_law[key] = _LawValues.of(law)
        lawk.append(per_law[key])
    lawc = np.array([x.constants for x in lawk], dtype=float).reshape(len(laws), 8)
    law_Ul = np.array([x.leak[0] for x in lawk], dtype=float)
    law_fc = (np.array([x.leak[1] for x in lawk], dtype=float).reshape(len(laws), -1) if laws
              else np.zeros((0, 8)))       # (a network of manifolds and chambers only)
    law_PD = np.array([x.leak[2] for x in lawk], dtype=float)

    # ---- sources ------------------------------------------------------------------------
    src_row = np.array([node_slot[n] for n in flows], dtype=np.int64)
    for n in flows:
        if node_slot[n] >= n_p:
            raise NetworkError(f"flow inlet {n!r} has no unknown")  # cannot happen

    # beams are one-way coupled (the fluid drives them) and advanced outside the Newton
    # system (peelnet.beam.BeamRunner): no unknowns here
    n = n_p

    # ---- CSR pattern --------------------------------------------------------------------
    # entries: each cell's diagonal (which 0) and its control column (which 1, where in
    # range); each face's (L, L), (L, R), (R, L), (R, R), (L, ctrl), (R, ctrl) (which 0..5)
    ci = np.arange(n_cells, dtype=np.int64)
    ctl = np.flatnonzero((cell_ctrl >= 0) & (cell_ctrl < n_p))
    c_elem = np.concatenate([ci, ctl])
    c_which = np.repeat(np.array([0, 1], dtype=np.int64), [n_cells, ctl.size])
    c_row, c_col = c_elem, np.concatenate([ci, cell_ctrl[ctl]])
    f_elem, f_which, f_row, f_col = [], [], [], []
    for which, (r, col) in enumerate([(face_L, face_L), (face_L, face_R), (face_R, face_L),
                                      (face_R, face_R), (face_L, face_ctrl),
                                      (face_R, face_ctrl)]):
        ok = np.flatnonzero((r < n_p) & (col >= 0) & (col < n_p))
        f_elem.append(ok)
        f_which.append(np.full(ok.size, which, dtype=np.int64))
        f_row.append(r[ok])
        f_col.append(col[ok])
    f_elem, f_which, f_row, f_col = map(np.concatenate, (f_elem, f_which, f_row, f_col))
    # every unknown gets a diagonal entry (nodes without storage still have one)
    rows = np.concatenate([c_row, f_row, np.arange(n)])
    cols = np.concatenate([c_col, f_col, np.arange(n)])
    # the sorted distinct keys (np.unique, hash-based in numpy 2.4, took 1.6 s for the
    # 2.3e6 keys of 10^4 channels x 32 cells; sort and compare neighbours, 0.04 s)
    key = np.sort(rows * n + cols)
    ukey = key[np.r_[True, key[1:] != key[:-1]]] if key.size else key
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(indptr, (ukey // n) + 1, 1)
    indptr = np.cumsum(indptr)
    indices = (ukey % n).astype(np.int64)

    cell_pos = np.full((n_cells, 2), -1, dtype=np.int64)
    cell_pos[c_elem, c_which] = np.searchsorted(ukey, c_row * n + c_col)
    face_pos = np.full((n_faces, 6), -1, dtype=np.int64)
    face_pos[f_elem, f_which] = np.searchsorted(ukey, f_row * n + f_col)

    # A free node with peeling channels takes its Newton update in the potential of its
    # most conductive channel (see stepper._kirchhoff_update); one also on manifolds only
    # while that channel conducts more than they do together, one on a check valve not.
    # Its faces (peeling ones, all, and those it is clipped between, below), from the
    # faces that touch a free node, in face order.
    n_fn = len(free_nodes)
    node_law = [-1] * n_fn
    node_glin = [0.0] * n_fn
    has_linear = np.zeros(n_fn, dtype=bool)
    nf_lists = [[] for _ in free_nodes]
    clip_lists = [[] for _ in free_nodes]
    clip_ok = [True] * n_fn
    all_lists = [[] for _ in free_nodes]
    at_node = ((face_L >= n_cells) & (face_L < n_p)) | ((face_R >= n_cells) & (face_R < n_p))
    fL_l, fR_l, flaw_l = face_L.tolist(), face_R.tolist(), flaw.tolist()
    fkind_l, fcond_l = face_kind.tolist(), face_cond_a.tolist()
    for f in np.flatnonzero(at_node).tolist():
        a, b, lw, kd = fL_l[f] - n_cells, fR_l[f] - n_cells, flaw_l[f], fkind_l[f]
        for j in (a, b):
            if 0 <= j < n_fn:
                if lw < 0:
                    has_linear[j] = True           # (always in the active set)
                    # (a node on a check valve keeps the plain update)
                    node_glin[j] += np.inf if kd == CHECK else fcond_l[f]
                else:
                    if node_law[j] < 0:
                        node_law[j] = lw
                    nf_lists[j].append(f)
                clip_ok[j] = clip_ok[j] and kd != LINEAR
                clip_lists[j].append(f)
        for j in ((a, b) if a != b else (a,)):
            if 0 <= j < n_fn:
                all_lists[j].append(f)
    node_law = np.array(node_law, dtype=np.int64)
    node_glin = np.array(node_glin, dtype=float)
    # a chamber takes the plain update (its storage is linear in its pressure)
    node_C = np.array([float(g.nodes[n].get("compliance", 0.0) or 0.0)
                       if g.nodes[n]["kind"] == "chamber" else 0.0 for n in free_nodes],
                      dtype=float)
    node_law[node_C > 0] = -1
    node_dpos = np.searchsorted(ukey, np.arange(n_cells, n_p) * (n + 1)).astype(np.int64)

    def _csr(lists):
        off = np.zeros(len(lists) + 1, dtype=np.int64)
        off[1:] = np.cumsum([len(x) for x in lists])
        return off, np.array([f for x in lists for f in x], dtype=np.int64)

    node_face_off, node_face = _csr(nf_lists)
    # free nodes joined only by peeling channels and check valves: every face flux has
    # the sign of its pressure drop (and vanishes with it), so the balanced pressure lies
    # between the neighbours' (the stepper balances Newton iterates that leave that range
    # exactly in it); their faces (a chamber stores: it is not balanced so)
    node_clip_off, node_clip = _csr([x if ok and node_C[j] == 0.0 else [] for j, (x, ok) in
                                     enumerate(zip(clip_lists, clip_ok))])

    # ---- channel structure (active set) ---------------------------------------------
    ch_face0 = ch_first[:-1].copy()
    valved = {v["channel"] for v in net.valves.values()}
    ch_fixed = np.array([1 if (ch in valved or lawk[c].open_at_rest) else 0
                         for c, ch in enumerate(chans)], dtype=np.int64)

    def end_slot(ch, end):
        n = ends[ch][end]
        return -1 if n in sealed else node_slot[n]

    ch_uslot = np.array([end_slot(ch, 0) for ch in chans], dtype=np.int64)
    ch_vslot = np.array([end_slot(ch, 1) for ch in chans], dtype=np.int64)
    ch_ujn = np.where((ch_uslot >= n_cells) & (ch_uslot < n_p), ch_uslot - n_cells, -1)
    ch_vjn = np.where((ch_vslot >= n_cells) & (ch_vslot < n_p), ch_vslot - n_cells, -1)
    lin_faces = np.flatnonzero(flaw < 0).astype(np.int64)
    node_lin = has_linear.astype(np.int64)
    # the kernel's own arithmetic, (w pir2) u, so a cell leaving the active set keeps
    # exactly the volume it had
    u_dry = np.array([x.u_dry for x in lawk], dtype=float)
    pir2 = np.array([x.pir2 for x in lawk], dtype=float)
    cell_Vdry = (w_all * pir2[cell_law]) * u_dry[cell_law] if n_cells else np.zeros(0)

    # (over every face between two nodes: manifolds and check valves)
    nn_mark = np.where(face_kind != PEEL, -1, 0).astype(np.int64)
    node_bk_dir = _manifold_drains(face_L, face_R, nn_mark, n_cells, n_p, face_bL, face_bR)
    node_bk_node = _peeling_neighbours(face_L, face_R, nn_mark, n_cells, n_p, node_face_off)
    node_src = np.zeros(len(free_nodes), dtype=np.int64)
    node_src[src_row - n_cells] = 1
    node_fed = _fed_nodes(face_L, face_R, nn_mark, n_cells, n_p, src_row - n_cells)
    clusters, clu_faces = floating_clusters(face_L, face_R, lin_mark, face_cond_a, n_cells,
                                            n_p, node_C)
    node_clu = np.full(len(free_nodes), -1, dtype=np.int64)
    for c, members in enumerate(clusters):
        node_clu[members] = c
    node_all_off, node_all = _csr(all_lists)

    kern = Kern(
        n_p=n_p, n_cells=n_cells,
        law_U0=lawc[:, 0].copy(), law_alpha=lawc[:, 1].copy(), law_Uc=lawc[:, 2].copy(),
        law_Jc=lawc[:, 3].copy(), law_Ic=lawc[:, 4].copy(), law_k=lawc[:, 5].copy(),
        law_pir2=lawc[:, 6].copy(), law_thin=lawc[:, 7].astype(np.bool_),
        law_Ul=law_Ul, law_fc=np.ascontiguousarray(law_fc), law_PD=law_PD,
        cell_law=cell_law, cell_w=w_all.copy(), cell_beta=cell_beta, cell_ctrl=cell_ctrl,
        face_L=face_L, face_R=face_R, face_d=face_d, face_law=flaw, face_cond=face_cond_a,
        face_beta=face_beta, face_ctrl=face_ctrl, face_cL=fcL_a, face_cR=fcR_a,
        face_bL=face_bL, face_bR=face_bR, face_kind=face_kind,
        face_crack=face_crack, face_band=face_band,
        src_row=src_row,
        cell_pos=cell_pos, face_pos=face_pos, node_law=node_law, node_glin=node_glin,
        node_face_off=node_face_off, node_face=node_face, node_clip_off=node_clip_off,
        node_clip=node_clip, node_C=node_C, node_dpos=node_dpos,
        ch_off=np.asarray(cell_offset, dtype=np.int64), ch_face0=ch_face0, ch_hasu=ch_hasu,
        ch_hasv=ch_hasv, ch_fixed=ch_fixed, ch_uslot=ch_uslot, ch_vslot=ch_vslot,
        ch_ujn=ch_ujn, ch_vjn=ch_vjn, lin_faces=lin_faces, node_lin=node_lin,
        cell_Vdry=cell_Vdry, face_clu=clu_faces.astype(np.int64),
        node_bk_dir=node_bk_dir, node_bk_node=node_bk_node, node_src=node_src,
        node_fed=node_fed, node_clu=node_clu, node_all_off=node_all_off, node_all=node_all,
    )
    schedules = {n: g.nodes[n]["schedule"] for n in dirichlet + flows}
    return System(network=net, n=n, n_p=n_p, n_cells=n_cells, kern=kern, indptr=indptr,
                  indices=indices, channels=chans, cell_offset=cell_offset, z=z_all, w=w_all,
                  laws=laws, node_slot=node_slot, free_nodes=free_nodes, dirichlet=dirichlet,
                  flows=flows, schedules=schedules, manifolds=mans, edge_faces=edge_faces,
                  sealed=sealed, clusters=clusters, valves=valves)


def has_callable_schedules(system: System) -> bool:
    return any(isinstance(s, Function) for s in system.schedules.values())


def schedule_tables(system: System):
    """Knot tables of all table schedules, packed for the compiled stepper.

    Returns ``(offsets, times, left, right)`` with the knots of boundary ``b`` (in the
    order ``dirichlet + flows``) at ``offsets[b]:offsets[b+1]``; callables get no knots
    and are flagged in the returned mask.
    """
    names = system.boundaries
    times, left, right, offs, is_fun = [], [], [], [0], []
    for nm in names:
        s: Schedule = system.schedules[nm]
        if isinstance(s, Function):
            is_fun.append(True)
            offs.append(offs[-1])
            continue
        is_fun.append(False)
        times.append(np.asarray(s.times, float))
        left.append(np.asarray(s.left, float))
        right.append(np.asarray(s.right, float))
        offs.append(offs[-1] + len(s.times))
    cat = (lambda xs: np.concatenate(xs) if xs else np.zeros(0))
    return (np.array(offs, dtype=np.int64), cat(times), cat(left), cat(right),
            np.array(is_fun, dtype=np.bool_))


def breakpoints(system: System, t0: float, t1: float) -> np.ndarray:
    """Sorted schedule breakpoints strictly inside ``(t0, t1]``."""
    bps = set()
    for s in system.schedules.values():
        for b in s.breakpoints:
            if t0 < b <= t1:
                bps.add(float(b))
    return np.array(sorted(bps), dtype=float)

