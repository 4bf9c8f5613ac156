r"""Independent reference solutions used by the tests and benchmarks.

* :class:`Similarity` -- a dry semi-infinite channel filled at constant inlet pressure
  is self-similar in ``eta = z / sqrt(t)`` for *any* conductance law ``K(p)`` (Boltzmann
  variable). With ``w = K dp/deta`` the similarity ODE ``-(a eta / 2) p' = (K p')'``
  becomes, with the pressure ``f`` as the independent variable,
  ``d eta/df = K(f) / w``, ``dw/df = -a eta / 2``, regular at the front
  (``f = 0``, ``eta = eta_f``, ``w = 0``). We shoot on ``eta_f`` so that ``eta = 0`` at
  ``f = p0`` (DOP853 at rtol 1e-13; the front constant is good to about 1e-11).
* :func:`barenblatt` -- the instantaneous-release solution of the thin-gap law
  ``p_t = D (p^3 p_z)_z``, ``D = a^2 / (48 pi^2 mu r^2)``, on a half-line with a sealed end
  (the reflection of the whole-line solution).
* :func:`thin_gap_flux` (in :mod:`peelnet.gap`) and the exact Kirchhoff steady flux.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp, trapezoid
from scipy.optimize import brentq
from scipy.special import beta as beta_fn

from .gap import G_u

__all__ = ["Similarity", "barenblatt", "barenblatt_front", "barenblatt_constant"]


@dataclass
class Similarity:
    """Self-similar filling of a dry channel (full or thin-gap law) at pressure ``p0``.

    Parameters
    ----------
    p0 : float
        Inlet pressure (Pa).
    radius, compliance, viscosity : float
        Core radius (m), compliance a (m^2/Pa), viscosity (Pa s).
    thin : bool
        Thin-gap law instead of the full annulus law.
    """

    p0: float
    radius: float
    compliance: float
    viscosity: float
    thin: bool = False

    def K(self, f):
        r, a, mu = self.radius, self.compliance, self.viscosity
        u = a * np.asarray(f, float) / (math.pi * r * r)
        g = u ** 3 / 6.0 if self.thin else G_u(np.maximum(u, 0.0))
        return math.pi * r ** 4 * g / (8.0 * mu)

    def __post_init__(self):
        a = self.compliance
        p0 = self.p0
        f0 = 1e-5 * p0

        def rhs(f, y):
            eta, w = y
            return [self.K(f) / w, -0.5 * a * eta]

        def start(eta_f):
            # small-f expansion: w = -(a eta_f / 2) f, eta = eta_f - 2/(a eta_f) int K/f
            fs = np.linspace(0, f0, 201)[1:]
            integral = trapezoid(self.K(fs) / fs, fs)
            return [eta_f - 2.0 / (a * eta_f) * integral, -0.5 * a * eta_f * f0]

        def shoot(eta_f, dense=False):
            sol = solve_ivp(rhs, (f0, p0), start(eta_f), method="DOP853", rtol=1e-13,
                            atol=[1e-16 * eta_f, 1e-30], dense_output=dense)
            return sol

        def miss(eta_f):
            return shoot(eta_f).y[0, -1]

        # bracket the front constant around the thin-gap estimate
        guess = math.sqrt(self.K(p0) / a)
        lo, hi = 0.1 * guess, 10.0 * guess
        self.eta_f = brentq(miss, lo, hi, xtol=1e-15 * guess, rtol=1e-14, maxiter=200)
        sol = shoot(self.eta_f, dense=True)
        s = np.linspace(0.0, 1.0, 40001)
        fgrid = np.concatenate([np.linspace(0, f0, 50)[:-1], f0 + (p0 - f0) * s])
        eta = np.empty_like(fgrid)
        small = fgrid < f0
        eta[~small] = sol.sol(fgrid[~small])[0]
        # below f0 use the front expansion eta ~ eta_f - c f^3 (thin limit of K ~ f^3)
        e0 = start(self.eta_f)[0]
        eta[small] = self.eta_f - (self.eta_f - e0) * (fgrid[small] / f0) ** 3
        self._f = fgrid
        self._eta = eta

    def front(self, t):
        """Front position (m) at time(s) ``t``: ``eta_f sqrt(t)``."""
        return self.eta_f * np.sqrt(np.asarray(t, float))

    def pressure(self, z, t):
        """Pressure (Pa) at positions ``z`` (m) and time ``t`` (s)."""
        eta = np.asarray(z, float) / math.sqrt(t)
        # eta decreases with f: interpolate f(eta) on the reversed table
        return np.where(eta >= self.eta_f, 0.0,
                        np.interp(eta, self._eta[::-1], self._f[::-1]))

    def cell_average(self, edges, t, sub=16):
        """Cell averages of the pressure for cell edges ``edges`` (Gauss-Legendre)."""
        x, wq = np.polynomial.legendre.leggauss(sub)
        e = np.asarray(edges, float)
        mid, half = 0.5 * (e[1:] + e[:-1]), 0.5 * (e[1:] - e[:-1])
        pts = mid[:, None] + half[:, None] * x[None, :]
        return (self.pressure(pts, t) * wq[None, :]).sum(axis=1) / 2.0


def _pme(compliance, radius, viscosity):
    D = compliance ** 2 / (48.0 * math.pi ** 2 * viscosity * radius ** 2)
    return D / 4.0  # p_t = (D/4) (p^4)_zz


def barenblatt_constant(mass_line, m=4):
    """Barenblatt constant ``C`` for a whole-line integral ``mass_line`` of ``p`` (Pa m)."""
    alpha = 1.0 / (m + 1)
    k = alpha * (m - 1) / (2.0 * m)
    bexp = 1.0 / (m - 1)
    integral = beta_fn(0.5, bexp + 1.0)   # int_{-1}^{1} (1 - s^2)^bexp ds
    # mass = C^(bexp + 1/2) k^(-1/2) integral
    return (mass_line * math.sqrt(k) / integral) ** (1.0 / (bexp + 0.5))


def barenblatt(z, t, mass_half, compliance, radius, viscosity):
    """Thin-gap Barenblatt pressure (Pa) at ``z`` (m, from a sealed end) and time ``t`` (s).

    ``mass_half`` is ``int_0^inf p dz`` (Pa m) = stored volume / compliance.
    """
    m = 4
    c = _pme(compliance, radius, viscosity)
    tau = c * np.asarray(t, float)
    alpha = 1.0 / (m + 1)
    k = alpha * (m - 1) / (2.0 * m)
    C = barenblatt_constant(2.0 * mass_half, m)
    xi = np.asarray(z, float) * tau ** (-alpha)
    return tau ** (-alpha) * np.maximum(C - k * xi ** 2, 0.0) ** (1.0 / (m - 1))


def barenblatt_front(t, mass_half, compliance, radius, viscosity):
    """Front position (m) of :func:`barenblatt` at time ``t``."""
    m = 4
    c = _pme(compliance, radius, viscosity)
    alpha = 1.0 / (m + 1)
    k = alpha * (m - 1) / (2.0 * m)
    C = barenblatt_constant(2.0 * mass_half, m)
    return math.sqrt(C / k) * (c * np.asarray(t, float)) ** alpha
