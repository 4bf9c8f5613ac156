"""Calibration from measurements: channel compliance from a pressure-volume table.

(The valve coupling fit is :func:`peelnet.valves.fit_valve`; the actuator's slope per
pressure is :func:`peelnet.beam.fit_slope_per_pressure`.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["fit_compliance", "ComplianceFit"]


@dataclass(frozen=True)
class ComplianceFit:
    """Linear area law ``A = A0 + a p`` fitted to ``V = L A``.

    ``a`` (m^2/Pa) and the zero-pressure gap ``h0`` (m, from
    ``A0 = pi (2 r h0 + h0^2)``), each with its standard error; ``rms`` is the residual
    of the volumes (m^3). A negative ``h0`` means the data extrapolate to contact above
    zero pressure.
    """

    a: float
    a_err: float
    h0: float
    h0_err: float
    A0: float
    A0_err: float
    rms: float
    n: int


def fit_compliance(pressure, volume, length, radius) -> ComplianceFit:
    """Fit the compliance ``a`` and pre-wet gap ``h0`` of a channel (length ``L``, core
    radius ``r``) from its fluid volume ``V`` measured at gauge pressures ``p``:
    ordinary least squares of ``V = L (A0 + a p)``, standard errors from the residual
    variance (``n - 2`` degrees of freedom)."""
    from .units import to_si

    p = np.asarray([to_si(x, "pressure", "fit_compliance pressure") for x in
                    np.atleast_1d(pressure)], float)
    V = np.asarray([to_si(x, "volume", "fit_compliance volume") for x in
                    np.atleast_1d(volume)], float)
    L = to_si(length, "length", "fit_compliance length")
    r = to_si(radius, "length", "fit_compliance radius")
    if p.shape != V.shape:
        raise ValueError(f"fit_compliance: {p.size} pressures but {V.size} volumes")
    if p.size < 3:
        raise ValueError("fit_compliance: need at least 3 (pressure, volume) pairs for "
                         "values with uncertainties")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(V))):
        raise ValueError("fit_compliance: pressures and volumes must be finite")
    if not (L > 0 and r > 0 and math.isfinite(L) and math.isfinite(r)):
        raise ValueError(f"fit_compliance: length and radius must be > 0, got {L!r}, {r!r}")
    if np.ptp(p) == 0:
        raise ValueError("fit_compliance: all pressures are equal; the slope is undefined")
    X = np.column_stack([np.ones_like(p), p])
    coef, *_ = np.linalg.lstsq(X, V, rcond=None)
    resid = V - X @ coef
    dof = p.size - 2
    s2 = float(resid @ resid) / dof
    cov = s2 * np.linalg.inv(X.T @ X)
    A0, a = coef[0] / L, coef[1] / L
    A0_err, a_err = math.sqrt(cov[0, 0]) / L, math.sqrt(cov[1, 1]) / L
    disc = r * r + A0 / math.pi
    h0 = math.sqrt(disc) - r if disc > 0 else math.nan
    h0_err = A0_err / (2 * math.pi * (r + h0)) if disc > 0 else math.nan
    return ComplianceFit(a=float(a), a_err=a_err, h0=h0, h0_err=h0_err, A0=float(A0),
                         A0_err=A0_err, rms=math.sqrt(float(resid @ resid) / p.size),
                         n=int(p.size))
