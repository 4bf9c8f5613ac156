r"""The valve element: a pressure-coupled constriction of a peeling channel.

Inside the valve's span the stored gap area is

.. math:: A = A_0 + a p - b\, p_c\, \chi(z), \qquad b = \text{coupling} \cdot a,

with ``p_c`` the pressure of the control node and ``chi`` a raised-cosine footprint
(``sin^2`` over the span, 0 outside: smooth, so the valve exit is not degenerate). The
elastomer cannot pass the core: the area tends to that of the valve's *leak gap* however
hard the valve is pressed (the leak floor of :func:`peelnet.gap.law_eval_leak`), so a
closed valve leaks a stated, tiny flow and never makes the solver fail. The stored
quantity is the area, so closing a valve pushes fluid out of its span and mass stays
exact. In the discretisation a valve sets, for every cell and face it covers, the
squeeze coefficient ``beta = coupling * alpha * chi`` (in the dimensionless area per
pascal of control pressure), the control node's slot and a law with the leak floor:
the control pressure enters the same global Jacobian as any other unknown.

The *closure* of a valve is ``(A_open - A) / (A_open - A_leak)`` at its most squeezed
cell (``A_open = A0 + a p`` the area the same pressure would open without the valve):
0 open, 1 at the leak floor. A valve is reported *closed* when its closure reaches
:data:`CLOSED_AT` (0.99: the gap is down to 1% of its open value, its conductance to
1e-6) and *opened* when it falls back to :data:`OPENED_AT` (0.9). Reaching the floor
itself is not a useful event: the last nanometres of a squeeze film drain slower and
slower. In a static, uniform line at pressure ``p`` the centre reaches contact at
``p_c = (p + (A_0 - A_contact)/a) / (coupling chi_max)`` (:func:`closing_pressure`).

This module holds its parameters, units and checks (:func:`add_valve`, called by
``Network.add_valve``), its law (:func:`valve_law`) and closed forms. What it adds to the
discrete system is :mod:`peelnet.valve_cells`; the steady solve of a channel with valves
is :mod:`peelnet.valve_steady`; fitting its coupling to measurements is
:func:`peelnet.calibrate.fit_valve`.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import NetworkError
from ..gap import GapLaw, area_from_gap

__all__ = ["CLOSED_AT", "OPENED_AT", "DEFAULT_LEAK_GAP", "footprint", "add_valve",
           "valve_law", "closing_pressure"]

#: A valve counts as closed (event ``valve_closed``) once its closure reaches this...
CLOSED_AT = 0.99
#: ...and as open again (``valve_opened``) once it falls back to this (hysteresis).
OPENED_AT = 0.9

#: Leak gap of a closed valve (m) when none is given: 20 nm, a roughness-scale leak. On
#: the paper's channel (r = 0.25 mm) a fully closed 2 mm span passes about 1e-8 of the
#: open flow.
DEFAULT_LEAK_GAP = 20e-9


def footprint(s, f0, f1):
    """Raised-cosine footprint ``sin^2(pi (s - f0) / (f1 - f0))`` on ``[f0, f1]``, else 0.

    ``s`` is the position as a fraction of the channel length.
    """
    s = np.asarray(s, float)
    x = (s - f0) / (f1 - f0)
    return np.where((x > 0) & (x < 1), np.sin(np.pi * x) ** 2, 0.0)


def _cell_average(f0, f1, lo, hi, n=8):
    x, w = np.polynomial.legendre.leggauss(n)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    pts = mid[:, None] + half[:, None] * x[None, :]
    return (footprint(pts, f0, f1) * w).sum(axis=1) / 2.0


def add_valve(net, name, channel, span, control, coupling, leak_gap=None, footprint="cosine"):
    """Implementation of :meth:`peelnet.Network.add_valve` (see there)."""
    from ..units import check_number, to_si

    err = NetworkError
    what = f"valve {name!r}"
    net._new_name(name, "valve")
    if channel not in net.edges:
        raise err(f"{what}.channel: unknown edge {channel!r}{net._suggest(channel, net.edges)}")
    if net.edge(channel)["kind"] != "channel":
        raise err(f"{what}.channel: a valve needs a peeling channel; {channel!r} is a "
                  f"{net.edge(channel)['kind']}")
    try:
        f0, f1 = (float(to_si(x, "dimensionless", f"{what}.span", err)) for x in span)
    except (TypeError, ValueError):
        raise err(f"{what}.span: must be a pair (start, end) of fractions of the channel "
                  f"length, got {span!r}") from None
    if not (0.0 <= f0 < f1 <= 1.0):
        raise err(f"{what}.span: must satisfy 0 <= start < end <= 1, got ({f0:g}, {f1:g})")
    if control not in net.graph.nodes:
        raise err(f"{what}.control: unknown node {control!r}"
                  f"{net._suggest(control, net.graph.nodes)}")
    c = check_number(to_si(coupling, "dimensionless", f"{what}.coupling", err),
                     f"{what}.coupling", err, positive=True)
    hl = DEFAULT_LEAK_GAP if leak_gap is None else check_number(
        to_si(leak_gap, "length", f"{what}.leak_gap", err), f"{what}.leak_gap", err,
        positive=True, unit="m")
    if footprint != "cosine":
        raise err(f"{what}.footprint: only 'cosine' is supported, got {footprint!r}")
    for other, v in net.valves.items():
        if v["channel"] == channel and not (f1 <= v["span"][0] or f0 >= v["span"][1]):
            raise err(f"{what}.span: overlaps valve {other!r} on channel {channel!r}")
    r = net.edge(channel)["radius"]
    law = net.law(channel)
    if area_from_gap(hl, r) / (math.pi * r * r) > 0.02:
        raise err(f"{what}.leak_gap: {hl:g} m is too large for a core of radius {r:g} m")
    del law
    net.valves[name] = dict(kind="valve", channel=channel, span=(f0, f1), control=control,
                            coupling=c, leak_gap=hl, footprint=footprint)


def valve_law(net, valve) -> GapLaw:
    """The channel's law with the valve's leak floor."""
    base = net.law(valve["channel"])
    return GapLaw(base.radius, base.compliance, base.viscosity, base.prewet, base.contact_gap,
                  base.thin, leak_gap=valve["leak_gap"])


def closing_pressure(net, valve_name, line_pressure, chi_max=1.0) -> float:
    """Control pressure that brings the valve centre to contact in a static line at
    ``line_pressure`` (the model's closed form)."""
    v = net.valves[valve_name]
    law = valve_law(net, v)
    a = law.compliance
    A_contact = law.Uc * law.pir2
    return (line_pressure + (law.A0 - A_contact) / a) / (v["coupling"] * chi_max)
