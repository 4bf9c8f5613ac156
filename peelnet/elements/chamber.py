"""The compliant chamber: a node that stores ``V = C p``.

``net.add_chamber(name, compliance=C)`` adds a node (C in m^3/Pa; ``"0.5 uL/kPa"`` is
accepted) to which edges attach as to a junction. Its volume is part of the network's
(``res.volume()``, the mass balance) and is reported by ``res.node_volume(name)``; in a
steady state it stores nothing more and balances like a junction. In the stepper a
chamber's row is a storage row like a cell's -- ``C p - V_hist - h_b F`` -- with the
node's pressure as its unknown (see :mod:`peelnet.stepper`): its volume is booked,
interpolated and re-initialised (kept across a jump) exactly as the cells' are.
Scene files: ``[[chamber]]`` with ``name``, ``compliance`` and ``pos``.
"""

from __future__ import annotations

from ..errors import NetworkError
from ..units import check_number, to_si

__all__ = ["Chamber"]


class Chamber:
    """The node element with storage (see the module docstring)."""

    kind = "chamber"
    label = "chambers"
    attrs = ("compliance",)
    schema = {"name": ("str", True, None), "compliance": ("volume_compliance", True, None),
              "pos": ("pos", False, None)}

    def add(self, net, name, compliance, pos=None):
        what = f"chamber {name!r}"
        net._new_name(name, "chamber")
        c = check_number(to_si(compliance, "volume_compliance", f"{what}.compliance",
                               NetworkError), f"{what}.compliance", NetworkError,
                         positive=True, unit="m^3/Pa")
        net.graph.add_node(name, kind="chamber", control=None, schedule=None,
                           compliance=c, pos=net._pos(pos, what))

    def scene_entry(self, d) -> dict:
        return {"compliance": d["compliance"]}

    def from_attrs(self, net, name, d):
        self.add(net, name, d["compliance"], pos=d.get("pos"))
