"""The check valve: a one-way edge with no storage.

``net.add_check_valve(name, u, v, conductance=G, cracking_pressure=p_c)`` joins nodes ``u``
and ``v``; the flow from ``u`` to ``v`` is ``G max(p_u - p_v - p_c, 0)`` (C1-smoothed
over the first ``band`` of the opening and with a ``1e-12 G`` leak when closed: see
:mod:`peelnet.faces`, which holds its compiled law). It works in steady and transient
runs and in scenes (``[[check_valve]]``). Everything particular to the element is here:
its parameters and units, its scene schema, and its face (kind ``faces.CHECK``). A node
on a check valve is balanced exactly given its neighbours inside each Newton iterate
(:func:`peelnet.stepper._node_root`): behind a closed valve into a dry channel its
balance is flat.
"""

from __future__ import annotations

from ..errors import NetworkError
from ..faces import CHECK
from ..units import check_number, to_si
from .base import EdgeElement

__all__ = ["CheckValve", "DEFAULT_BAND"]

#: width (Pa) of the pressure band above the cracking pressure where the check valve's
#: flow is smoothed (exact ``G max(x, 0)`` outside it)
DEFAULT_BAND = 1.0


class CheckValve(EdgeElement):
    kind = "check_valve"
    face_kind = CHECK
    label = "check valves"
    draw = "arrow"
    attrs = ("conductance", "cracking_pressure", "band")
    schema = {"name": ("str", True, None), "from": ("str", True, None),
              "to": ("str", True, None), "conductance": ("conductance", True, None),
              "cracking_pressure": ("pressure", False, 0.0),
              "band": ("pressure", False, DEFAULT_BAND)}

    def add(self, net, name, u, v, conductance, cracking_pressure=0.0, band=None):
        err = NetworkError
        what = f"check_valve {name!r}"
        net._new_name(name, "check_valve")
        net._ends(what, u, v)
        g = check_number(to_si(conductance, "conductance", f"{what}.conductance", err),
                         f"{what}.conductance", err, positive=True, unit="m^3/(Pa s)")
        pc = check_number(to_si(cracking_pressure, "pressure", f"{what}.cracking_pressure",
                                err), f"{what}.cracking_pressure", err, nonnegative=True,
                          unit="Pa")
        b = check_number(to_si(DEFAULT_BAND if band is None else band, "pressure",
                               f"{what}.band", err), f"{what}.band", err, nonnegative=True,
                         unit="Pa")
        self._edge(net, name, u, v, conductance=g, cracking_pressure=pc, band=b)

    def conductance(self, net, d):
        return d["conductance"]

    def face(self, net, d):
        return d["conductance"], 1.0, d["cracking_pressure"], d["band"]
