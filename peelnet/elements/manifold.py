"""The hollow manifold: a rigid tube between two nodes, Poiseuille flow, no storage.

``net.add_manifold(name, u, v, length=L, radius=R)``: flow ``g (p_u - p_v)`` with
``g = pi R^4 / (8 mu L)``; one face of kind ``faces.LINEAR``. Dead-end trees of manifolds
are lumped into the node they hang from, and clusters of manifolds that no pressure
boundary pins are kept exact by the node solve (:mod:`peelnet.discretise`,
:mod:`peelnet.linalg`).
"""

from __future__ import annotations

import math

from ..faces import LINEAR
from .base import EdgeElement

__all__ = ["Manifold"]


class Manifold(EdgeElement):
    kind = "manifold"
    face_kind = LINEAR
    label = "manifolds"
    draw = "line"
    attrs = ("length", "radius")
    schema = {"name": ("str", True, None), "from": ("str", True, None),
              "to": ("str", True, None), "length": ("length", True, None),
              "radius": ("length", True, None)}

    def add(self, net, name, u, v, length, radius):
        what = f"manifold {name!r}"
        net._new_name(name, "manifold")
        net._ends(what, u, v)
        L = net._size(length, "length", f"{what}.length", "m")
        R = net._size(radius, "length", f"{what}.radius", "m")
        self._edge(net, name, u, v, length=L, radius=R)

    def conductance(self, net, d):
        return math.pi * d["radius"] ** 4 / (8.0 * net.viscosity * d["length"])

    def face(self, net, d):
        return self.conductance(net, d), d["length"], 0.0, 0.0

