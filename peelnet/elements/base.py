"""The element protocol for edges that store nothing (manifolds, check valves).

Such an edge joins two nodes with one face of the discrete system; everything about it
is declared by one :class:`EdgeElement` in its own module and registered in
:data:`peelnet.elements.EDGE_ELEMENTS`:

* ``kind`` -- its edge kind in the graph (and its ``[[kind]]`` table in scene files);
* ``face_kind`` -- its face kind in :mod:`peelnet.faces`, whose ``edge_flux`` holds its
  compiled law (the one dispatcher every kernel and the steady solver use);
* ``schema`` -- its scene-file entries ``{key: (value kind, required, default)}``;
* :meth:`add` -- its parameters, units and checks (``Network.add_<kind>`` calls it);
* :meth:`face` -- what it adds to the discrete system: ``(conductance, d, p_crack, band)``;
* :meth:`scene_entry` -- its attributes written back to a scene file;
* ``label`` and ``draw`` -- its name in ``peelnet info`` and its look in pictures.

Peeling channels (storage, a gap law, cells) are not edge elements of this kind: they
are discretised by :mod:`peelnet.discretise` itself.
"""

from __future__ import annotations

__all__ = ["EdgeElement"]


class EdgeElement:
    """Base of the edge elements without storage (see the module docstring)."""

    kind: str = ""
    face_kind: int = -1
    schema: dict = {}
    label: str = ""
    #: "line" (a grey tube) or "arrow" (a one-way element)
    draw: str = "line"
    #: graph attributes of the edge besides its kind
    attrs: tuple = ()

    def add(self, net, name, u, v, **params):  # pragma: no cover - abstract
        raise NotImplementedError

    def conductance(self, net, d) -> float:  # pragma: no cover - abstract
        """Its (open) conductance, m^3/(Pa s), from the edge attributes ``d``."""
        raise NotImplementedError

    def face(self, net, d) -> tuple:
        """``(conductance, d, p_crack, band)`` of its face."""
        return self.conductance(net, d), 1.0, 0.0, 0.0

    def scene_entry(self, d) -> dict:
        """Its attributes as a scene-file table writes them."""
        return {k: d[k] for k in self.attrs}

    def from_attrs(self, net, name, u, v, d):
        """Add it to ``net`` from graph attributes ``d`` (the networkx round trip)."""
        self.add(net, name, u, v, **{k: d[k] for k in self.attrs if k in d})

    def _edge(self, net, name, u, v, **attrs):
        net.graph.add_edge(u, v, key=name, kind=self.kind, **attrs)
        net._edges[name] = (u, v)
