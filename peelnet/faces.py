"""Face kinds, and the one flux law of the faces that join two node slots.

Every face of a discretised network joins two slots of the extended pressure vector and
has a *kind* (``Kern.face_kind``):

* ``PEEL`` -- a face of a peeling channel: Kirchhoff flux ``(Phi(p_L) - Phi(p_R)) / d``
  of the channel's gap law (evaluated with the cells' cached law values, in
  :mod:`peelnet.kernels`);
* ``LINEAR`` -- a hollow manifold: ``q = g (p_L - p_R)``;
* ``CHECK`` -- a check valve: ``q = g ramp(p_L - p_R - p_crack)``, one way from ``L`` to
  ``R``.

The last two have no storage and no law table; :func:`edge_flux` gives their flux and its
derivative in the pressure drop for every compiled kernel, and :func:`edge_flux_ref` is its
numpy twin (the steady solver and the tests use it).

**Check-valve ramp.** ``ramp(x) = max(x, 0)`` exactly outside the band ``0 < x < band``;
inside it, the cubic ``x^2 (2 band - x) / band^2``, equal in value and slope to the ramp at
both ends (C1, monotone, below the ramp by at most ``4 band / 27``). The smoothing lies on
the open side only, so a valve passes nothing while ``p_L - p_R <= p_crack`` and every
face flux still has the sign of its pressure drop when ``p_crack = 0`` (the junctions'
discrete maximum principle, which the stepper's exact junction balance relies on). A closed
valve leaks ``CHECK_LEAK`` of its open conductance (``q = g CHECK_LEAK (p_L - p_R)`` added
everywhere): a junction between two closed check valves keeps a non-singular row, and the
flow is strictly monotone in the pressure drop (a unique steady state). ``band = 0`` is
the bare ramp.
"""

from __future__ import annotations

import numpy as np

from ._jit import jit

__all__ = ["PEEL", "LINEAR", "CHECK", "KIND_OF_EDGE", "CHECK_LEAK", "edge_flux",
           "edge_flux_ref"]

PEEL, LINEAR, CHECK = 0, 1, 2

#: face kind of each edge kind of :class:`peelnet.Network`
KIND_OF_EDGE = {"channel": PEEL, "manifold": LINEAR, "check_valve": CHECK}

#: conductance of a closed check valve, relative to its open one
CHECK_LEAK = 1e-12


@jit
def edge_flux(kind, cond, dp, crack, band):
    """Flux (m^3/s) of a non-peeling face of ``kind`` with conductance ``cond`` under the
    pressure drop ``dp = p_L - p_R``, and its derivative in ``dp``."""
    if kind == CHECK:
        x = dp - crack
        if x >= band:
            r, s = x, 1.0
        elif x <= 0.0:
            r, s = 0.0, 0.0
        else:
            u = x / band
            r = x * u * (2.0 - u)
            s = u * (4.0 - 3.0 * u)
        return cond * (r + CHECK_LEAK * dp), cond * (s + CHECK_LEAK)
    return cond * dp, cond


def edge_flux_ref(kind, cond, dp, crack, band):
    """Numpy twin of :func:`edge_flux` (arrays of equal shape, or scalars)."""
    kind, cond, dp, crack, band = np.broadcast_arrays(*(np.asarray(a, float) for a in
                                                        (kind, cond, dp, crack, band)))
    x = dp - crack
    with np.errstate(divide="ignore", invalid="ignore"):
        u = x / band
        r = np.where(x >= band, x, np.where(x <= 0.0, 0.0, x * u * (2.0 - u)))
        s = np.where(x >= band, 1.0, np.where(x <= 0.0, 0.0, u * (4.0 - 3.0 * u)))
    chk = kind == CHECK
    flux = np.where(chk, cond * (r + CHECK_LEAK * dp), cond * dp)
    slope = np.where(chk, cond * (s + CHECK_LEAK), cond)
    return flux, slope
