r"""The annular-gap law of a peeling channel.

A rigid core of radius ``r`` in an elastomer; the interface opens to an annular gap of
cross-sectional area ``A``. Everything here works in the dimensionless area
``u = A / (pi r^2) = s - 1`` with ``s = ((r + h) / r)^2``:

* conductance ``K = pi r^4 G(u) / (8 mu)``, ``G(u) = (1+u)^2 - 1 - 2 u^2 / ln(1+u)``;
* its integral ``I(u) = int_0^u G``;
* the elastic area ``X = U0 + alpha p - beta p_c`` (``U0 = A0/(pi r^2)``,
  ``alpha = a/(pi r^2)``, ``beta p_c`` the valve squeeze), and the stored area
  ``u = X`` above the contact floor ``Uc``, ``u = Uc^2 / (2 Uc - X)`` below it — positive,
  strictly increasing and C1, so a closed gap still has a (tiny) storage and conductance
  and the implicit solver never meets a singular row;
* the Kirchhoff potential ``Phi(p) = int K dp = (kcoef/alpha) J(X)`` with
  ``J(X) = int_{-inf}^X G(u(X')) dX'``, so ``dPhi/dp = K`` exactly.

Accuracy: ``G`` and ``I`` are evaluated from a Chebyshev economisation of their Taylor
series (Gregory coefficients, exact rationals) for ``u < U_SERIES``. Above, ``G`` uses its
formula with ``log1p`` and ``I`` a Chebyshev fit in ``t = ln(1+u)`` (an entire function of
``t``) up to ``U_BIG``; beyond, the closed form ``I = u^2 + u^3/3 - 2 E(t)`` with the
positive series ``E(t) = sum_{k>=2} (3^k - 2^{k+1} + 1) t^k / (k k!)`` -- the
exponential-integral form ``Ei(3t) - 2Ei(2t) + Ei(t) - ln(3/4)`` without its cancellation.
Both are within 1e-13 relative of high-precision mpmath for ``1e-12 <= u <= 1000``
(``tests/test_gap.py``). Polynomials are evaluated with Estrin's scheme (short
dependency chains: about 10 ns per call).

Each compiled scalar kernel has a slow numpy twin (``*_ref``) written straight from the
formulas, and the tests compare them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ._jit import jit
from ._gapcoef import FIT_H, FIT_HI, FIT_IT, TAYLOR_G, U_BIG, U_SERIES

__all__ = ["G", "G_u", "I_u", "GapLaw", "law_eval", "DEFAULT_CONTACT_GAP", "thin_gap_flux",
           "gap_from_area", "area_from_gap"]

#: Contact floor gap (m) used when none is given: a roughness-scale leak that keeps a
#: closed gap's storage and conductance positive. Its effect on a dry front is a
#: relative ``h_c / (2 h)`` of the wet gap ``h`` (about 1e-5 at the paper's 30 kPa).
DEFAULT_CONTACT_GAP = 1e-9

# Floor-region series: J = Uc^2 u^2 sum_k g_{k+3} u^k / (k + 2), u <= Uc <= 0.05.
_FLOOR_J = np.array([TAYLOR_G[k] / (k + 2) for k in range(20)])
#: Largest dimensionless contact area the floor series supports (checked by GapLaw).
UC_MAX = 0.05


# ---------------------------------------------------------------------------------------
# compiled scalar kernels
# ---------------------------------------------------------------------------------------

@jit
def _E_series(t):
    """E(t) = sum_{k>=2} (3^k - 2^{k+1} + 1) t^k / (k k!)  (all terms positive)."""
    a = 3.0 * t
    b = 2.0 * t
    c = t
    s = 0.0
    for k in range(2, 400):
        a *= 3.0 * t / k
        b *= 2.0 * t / k
        c *= t / k
        term = (a - 2.0 * b + c) / k
        s += term
        if term <= 1e-17 * s:
            break
    return s


@jit(inline="always")
def _estrin15(c, x):
    """Polynomial with 15 coefficients (Estrin's scheme: short dependency chains)."""
    x2 = x * x
    x4 = x2 * x2
    x8 = x4 * x4
    b0 = (c[0] + c[1] * x) + (c[2] + c[3] * x) * x2
    b1 = (c[4] + c[5] * x) + (c[6] + c[7] * x) * x2
    b2 = (c[8] + c[9] * x) + (c[10] + c[11] * x) * x2
    b3 = (c[12] + c[13] * x) + c[14] * x2
    return (b0 + b1 * x4) + (b2 + b3 * x4) * x8


@jit(inline="always")
def _estrin19(c, x):
    """Polynomial with 19 coefficients (Estrin's scheme)."""
    x2 = x * x
    x4 = x2 * x2
    x8 = x4 * x4
    x16 = x8 * x8
    b0 = (c[0] + c[1] * x) + (c[2] + c[3] * x) * x2
    b1 = (c[4] + c[5] * x) + (c[6] + c[7] * x) * x2
    b2 = (c[8] + c[9] * x) + (c[10] + c[11] * x) * x2
    b3 = (c[12] + c[13] * x) + (c[14] + c[15] * x) * x2
    b4 = (c[16] + c[17] * x) + c[18] * x2
    return ((b0 + b1 * x4) + (b2 + b3 * x4) * x8) + b4 * x16


@jit
def GI(u):
    """Return ``(G(u), I(u))`` for ``u >= 0``."""
    if u < U_SERIES:
        u2 = u * u
        return u2 * u * _estrin15(FIT_H, u), u2 * u2 * _estrin15(FIT_HI, u)
    t = math.log1p(u)
    u2 = u * u
    g = 2.0 * u + u2 - 2.0 * u2 / t
    if u <= U_BIG:
        t2 = t * t
        return g, t2 * t2 * _estrin19(FIT_IT, t)
    return g, u2 + u2 * u / 3.0 - 2.0 * _E_series(t)


# Short series for the contact floor (u < 1e-4: four terms give full precision).
_G3, _G4, _G5, _G6 = TAYLOR_G[0], TAYLOR_G[1], TAYLOR_G[2], TAYLOR_G[3]
_J0, _J1, _J2, _J3 = _FLOOR_J[0], _FLOOR_J[1], _FLOOR_J[2], _FLOOR_J[3]


@jit
def law_eval(p, pc, U0, alpha, beta, Uc, Jc, Ic, thin):
    """Gap law at pressure ``p`` under control pressure ``pc``.

    Returns ``(u, dudp, dudpc, G, J)``: dimensionless stored area and its derivatives,
    ``G(u)`` (conductance / kcoef) and the Kirchhoff integral ``J`` (potential times
    ``alpha / kcoef``). ``thin`` selects the thin-gap law ``G = u^3/6``.
    """
    X = U0 + alpha * p - beta * pc
    if X >= Uc:
        if thin:
            X2 = X * X
            return X, alpha, -beta, X2 * X / 6.0, Jc + X2 * X2 / 24.0 - Ic
        g, i = GI(X)
        return X, alpha, -beta, g, Jc + i - Ic
    d = 2.0 * Uc - X
    u = Uc * Uc / d
    fp = (Uc / d) * (Uc / d)
    if thin:
        return u, alpha * fp, -beta * fp, u * u * u / 6.0, Uc * Uc * u * u / 12.0
    if u < 1e-4:
        ph = _G3 + u * (_G4 + u * (_G5 + u * _G6))
        pj = _J0 + u * (_J1 + u * (_J2 + u * _J3))
    else:
        ph = _estrin15(FIT_H, u)
        pj = _FLOOR_J[-1]
        for k in range(_FLOOR_J.size - 2, -1, -1):
            pj = pj * u + _FLOOR_J[k]
    return u, alpha * fp, -beta * fp, u * u * u * ph, Uc * Uc * u * u * pj


#: Terms of the leak-floor series G(Ul + w) = sum_k c_k w^k kept by the kernels (passed
#: as scalars: an array argument in the hot path costs ~300 ns a call). Good to w^8 <
#: 3e-14 relative for the largest leak gap allowed (Ul <= 0.02).
N_LEAK = 8


def leak_coefficients(Ul, thin=False):
    """Taylor coefficients ``c_k`` of ``G(Ul + w)`` in ``w`` (exact series of G at Ul)."""
    from math import comb

    c = np.zeros(N_LEAK)
    if thin:
        c[:4] = [Ul ** 3 / 6.0, Ul ** 2 / 2.0, Ul / 2.0, 1.0 / 6.0]
        return c
    for k in range(N_LEAK):
        s = 0.0
        for j in range(TAYLOR_G.size):
            m = j + 3
            if m < k:
                continue
            term = TAYLOR_G[j] * comb(m, k) * Ul ** (m - k)
            s += term
            if m > k + 3 and abs(term) < 1e-20 * abs(s):
                break
        c[k] = s
    return c


def leak_P(c, x):
    """``P(x) = sum_{k>=2} c_k x^(k-1) / (k-1)`` (the regular part of the floor integral)."""
    s = 0.0
    for k in range(N_LEAK - 1, 1, -1):
        s = s * x + c[k] / (k - 1)
    return s * x


@jit
def law_eval_leak(p, pc, U0, alpha, beta, Uc, Ul, Jc, Ic, thin, c0, c1, c2, c3, c4, c5, c6,
                  c7, PD):
    """Gap law with a leak floor: below the transition ``Uc = Ul + D`` the stored area is
    ``u = Ul + D^2 / (2 D - (X - Ul))`` (C1 at ``Uc``, tending to the leak area ``Ul``
    however hard the gap is squeezed). ``J`` has its reference at ``Uc`` and, below, the
    exact integral of the series ``G(Ul + w) = sum c_k w^k``:
    ``J = Jc - D^2 [c0 (1/w - 1/D) + c1 ln(D/w) + P(D) - P(w)]``,
    ``P(x) = sum_{k>=2} c_k x^(k-1)/(k-1)``, ``PD = P(D)``.
    """
    X = U0 + alpha * p - beta * pc
    if X >= Uc:
        if thin:
            X2 = X * X
            return X, alpha, -beta, X2 * X / 6.0, Jc + X2 * X2 / 24.0 - Ic
        g, i = GI(X)
        return X, alpha, -beta, g, Jc + i - Ic
    D = Uc - Ul
    w = D * D / (2.0 * D - (X - Ul))
    u = Ul + w
    fp = (w / D) * (w / D)
    g = c0 + w * (c1 + w * (c2 + w * (c3 + w * (c4 + w * (c5 + w * (c6 + w * c7))))))
    P = w * (c2 + w * (c3 / 2.0 + w * (c4 / 3.0 + w * (c5 / 4.0 + w * (c6 / 5.0
                                                                     + w * c7 / 6.0)))))
    F = c0 * (1.0 / w - 1.0 / D) + c1 * math.log(D / w) + PD - P
    return u, alpha * fp, -beta * fp, g, Jc - D * D * F


# ---------------------------------------------------------------------------------------
# numpy twins, written straight from the formulas (slow, for tests and small jobs)
# ---------------------------------------------------------------------------------------

def _taylor(coef, u, shift):
    """sum_k coef[k] u^(k + shift), Horner in numpy."""
    r = np.zeros_like(u)
    for c in coef[::-1]:
        r = r * u + c
    return r * u ** shift


def G_ref(u):
    """``G(u)`` from its Taylor series below ``U_SERIES`` and the formula above (numpy)."""
    u = np.asarray(u, dtype=float)
    small = _taylor(TAYLOR_G, np.minimum(u, U_SERIES), 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        big = 2 * u + u * u - 2 * u * u / np.log1p(u)
    return np.where(u < U_SERIES, small, big)


def _E_ref(t):
    t = np.asarray(t, dtype=float)
    s = np.zeros_like(t)
    lf = 0.0  # log k!
    for k in range(2, 400):
        lf += math.log(k)
        with np.errstate(divide="ignore", invalid="ignore", under="ignore"):
            lt = np.log(t)
            term = (np.exp(k * (math.log(3) + lt) - lf) - 2 * np.exp(k * (math.log(2) + lt) - lf)
                    + np.exp(k * lt - lf)) / k
        s = s + np.where(t > 0, term, 0.0)
    return s


def I_ref(u):
    """``I(u) = int_0^u G`` from its Taylor series / the Ei closed form (numpy)."""
    u = np.asarray(u, dtype=float)
    coef = np.array([TAYLOR_G[k] / (k + 4) for k in range(TAYLOR_G.size)])
    small = _taylor(coef, np.minimum(u, U_SERIES), 4)
    big = u * u + u ** 3 / 3 - 2 * _E_ref(np.log1p(np.maximum(u, U_SERIES)))
    return np.where(u < U_SERIES, small, big)


def law_eval_ref(p, pc, U0, alpha, beta, Uc, thin=False, Ul=0.0, fc=None, PD=0.0):
    """Numpy twin of :func:`law_eval` / :func:`law_eval_leak` (vectorised); returns the same
    five arrays. ``Ul``, ``fc`` (rows of leak coefficients) and ``PD`` select the leak
    floor where ``Ul > 0``."""
    p, pc = np.broadcast_arrays(np.asarray(p, float), np.asarray(pc, float))
    X = U0 + alpha * p - beta * pc
    Ul = np.broadcast_to(np.asarray(Ul, float), X.shape)
    Ucf = np.broadcast_to(np.asarray(Uc, float), X.shape)
    thin = np.broadcast_to(np.asarray(thin, dtype=bool), X.shape)
    leak = Ul > 0
    wet = X >= Ucf
    D = Ucf - Ul
    with np.errstate(divide="ignore", invalid="ignore"):
        w = D * D / (2 * D - (X - Ul))
        u = np.where(wet, X, Ul + w)
        fp = np.where(wet, 1.0, (w / D) ** 2)
    floorJ = np.array([TAYLOR_G[k] / (k + 2) for k in range(TAYLOR_G.size)])
    g = np.where(thin, u ** 3 / 6, G_ref(u))
    Jc_plain = np.where(thin, Ucf ** 4 / 12, Ucf ** 2 * _taylor(floorJ, Ucf, 2))
    Jc = np.where(leak, 0.0, Jc_plain)
    Ic = np.where(thin, Ucf ** 4 / 24, I_ref(Ucf))
    Iu = np.where(thin, u ** 4 / 24, I_ref(u))
    Jfl = np.where(thin, Ucf ** 2 * u ** 2 / 12, Ucf ** 2 * _taylor(floorJ, u, 2))
    if np.any(leak):
        fcb = np.broadcast_to(np.asarray(fc, float), X.shape + (np.shape(fc)[-1],))
        with np.errstate(divide="ignore", invalid="ignore"):
            P = np.zeros(X.shape)
            for k in range(fcb.shape[-1] - 1, 1, -1):
                P = P * w + fcb[..., k] / (k - 1)
            P = P * w
            F = fcb[..., 0] * (1 / w - 1 / D) + fcb[..., 1] * np.log(D / w) + PD - P
        Jfl = np.where(leak, -D * D * F, Jfl)
    J = np.where(wet, Jc + Iu - Ic, Jfl)
    return u, alpha * fp, -beta * fp, g, J


def G_u(u):
    """``G`` as a function of ``u = s - 1`` (vectorised, compiled)."""
    return _vec_G(np.atleast_1d(np.asarray(u, dtype=float))).reshape(np.shape(u))


def I_u(u):
    """``I(u) = int_0^u G(u') du'`` (vectorised, compiled)."""
    return _vec_I(np.atleast_1d(np.asarray(u, dtype=float))).reshape(np.shape(u))


def G(s):
    """The annulus flux function ``G(s) = s^2 - 1 - 2 (s - 1)^2 / ln s`` for ``s >= 1``."""
    return G_u(np.asarray(s, dtype=float) - 1.0)


@jit
def _vec_G(u):
    out = np.empty_like(u)
    for i in range(u.size):
        out[i] = GI(u[i])[0]
    return out


@jit
def _vec_I(u):
    out = np.empty_like(u)
    for i in range(u.size):
        out[i] = GI(u[i])[1]
    return out


@jit
def _vec_law(p, pc, U0, alpha, beta, Uc, Jc, Ic, thin, u, dudp, g, J):
    for i in range(p.size):
        r = law_eval(p[i], pc[i], U0, alpha, beta, Uc, Jc, Ic, thin)
        u[i] = r[0]
        dudp[i] = r[1]
        g[i] = r[3]
        J[i] = r[4]


@jit
def _vec_law_leak(p, pc, U0, alpha, beta, Uc, Ul, Jc, Ic, thin, fc, PD, u, dudp, g, J):
    for i in range(p.size):
        r = law_eval_leak(p[i], pc[i], U0, alpha, beta, Uc, Ul, Jc, Ic, thin, fc[0, 0],
                          fc[0, 1], fc[0, 2], fc[0, 3], fc[0, 4], fc[0, 5], fc[0, 6], fc[0, 7],
                          PD)
        u[i] = r[0]
        dudp[i] = r[1]
        g[i] = r[3]
        J[i] = r[4]


def gap_from_area(A, radius):
    """Gap ``h`` (m) of an annulus of area ``A`` around a core of radius ``radius``."""
    u = np.asarray(A, dtype=float) / (math.pi * radius * radius)
    return radius * u / (np.sqrt(1.0 + u) + 1.0)


def area_from_gap(h, radius):
    """Area of the annulus of width ``h`` around a core of radius ``radius``."""
    h = np.asarray(h, dtype=float)
    return math.pi * h * (2.0 * radius + h)


def thin_gap_flux(p_u, p_v, length, radius, compliance, viscosity):
    """Steady thin-gap flux ``a^3 (p_u^4 - p_v^4) / (192 pi^2 r^2 mu L)`` (paper formula)."""
    return compliance ** 3 * (p_u ** 4 - p_v ** 4) / (
        192.0 * math.pi ** 2 * radius ** 2 * viscosity * length)


@functools.lru_cache(maxsize=4096)
def _I_u_cached(uc: float) -> float:
    """``I_u`` at a contact floor (one value per distinct law: arrays of 10^4 identical
    channels ask for it 2 x 10^4 times while discretising)."""
    return float(I_u(uc))


@dataclass(frozen=True)
class GapLaw:
    """The gap law of one channel (SI units).

    Parameters
    ----------
    radius : float
        Core radius ``r`` (m).
    compliance : float
        ``a`` in ``A = A0 + a p`` (m^2/Pa).
    viscosity : float
        Fluid viscosity ``mu`` (Pa s).
    prewet : float
        Gap ``h0`` at zero pressure (m).
    contact_gap : float
        Contact floor gap ``h_c`` (m); see :data:`DEFAULT_CONTACT_GAP`.
    thin : bool
        Use the thin-gap limit ``G = u^3/6`` (the source paper's law) instead of the
        full annulus law.
    leak_gap : float
        A floor that the gap approaches however hard it is squeezed (m; valve spans):
        the stored area tends to that of this gap instead of 0. 0: no leak.
    """

    radius: float
    compliance: float
    viscosity: float
    prewet: float = 0.0
    contact_gap: float = DEFAULT_CONTACT_GAP
    thin: bool = False
    leak_gap: float = 0.0

    def __post_init__(self):
        if self.Uc > UC_MAX:
            raise ValueError(f"contact gap {self.contact_gap:g} m is too large for a core of "
                             f"radius {self.radius:g} m (area ratio {self.Uc:.3g} > {UC_MAX})")

    # -- constants ---------------------------------------------------------------------
    @property
    def pir2(self):
        return math.pi * self.radius ** 2

    @property
    def A0(self):
        return float(area_from_gap(self.prewet, self.radius))

    @property
    def Ac(self):
        return float(area_from_gap(self.contact_gap, self.radius))

    @property
    def U0(self):
        return self.A0 / self.pir2

    @property
    def alpha(self):
        return self.compliance / self.pir2

    @property
    def Ul(self):
        """Dimensionless leak area (0 without a leak floor)."""
        return float(area_from_gap(self.leak_gap, self.radius)) / self.pir2

    @property
    def Uc(self):
        """Contact transition: below it the floor takes over."""
        c = self.Ac / self.pir2
        if self.leak_gap > 0:
            return self.Ul + max(self.Ul, c)
        return c

    @property
    def kcoef(self):
        return math.pi * self.radius ** 4 / (8.0 * self.viscosity)

    @property
    def Jc(self):
        if self.leak_gap > 0:
            return 0.0            # reference of the potential at the transition
        if self.thin:
            return self.Uc ** 4 / 12.0
        return self.Uc ** 4 * float(np.polyval(_FLOOR_J[::-1], self.Uc))

    @property
    def Ic(self):
        if self.thin:
            return self.Uc ** 4 / 24.0
        return _I_u_cached(float(self.Uc))

    def constants(self):
        """``(U0, alpha, Uc, Jc, Ic, kcoef, pir2, thin)`` as the compiled kernels use them."""
        return (self.U0, self.alpha, self.Uc, self.Jc, self.Ic, self.kcoef, self.pir2,
                float(self.thin))

    def leak_constants(self):
        """``(Ul, c_k, P(D))`` of the leak floor (zeros without one)."""
        if self.leak_gap <= 0:
            return 0.0, np.zeros(N_LEAK), 0.0
        c = leak_coefficients(self.Ul, self.thin)
        return self.Ul, c, leak_P(c, self.Uc - self.Ul)

    # -- vectorised evaluation (compiled) ----------------------------------------------
    def _eval(self, p, pc=0.0, beta=0.0):
        p = np.asarray(p, dtype=float)
        shape = p.shape
        pf = np.ascontiguousarray(p.ravel())
        pcf = np.ascontiguousarray(np.broadcast_to(np.asarray(pc, float), shape).ravel())
        u, dudp, g, J = (np.empty_like(pf) for _ in range(4))
        if self.leak_gap > 0:
            Ul, c, PD = self.leak_constants()
            _vec_law_leak(pf, pcf, self.U0, self.alpha, beta, self.Uc, Ul, self.Jc, self.Ic,
                          self.thin, c.reshape(1, -1), PD, u, dudp, g, J)
        else:
            _vec_law(pf, pcf, self.U0, self.alpha, beta, self.Uc, self.Jc, self.Ic, self.thin,
                     u, dudp, g, J)
        return (u.reshape(shape), dudp.reshape(shape), g.reshape(shape), J.reshape(shape))

    def area(self, p, pc=0.0, beta=0.0):
        """Stored gap area (m^2) at pressure ``p`` (Pa)."""
        return self._eval(p, pc, beta)[0] * self.pir2

    def gap(self, p, pc=0.0, beta=0.0):
        """Gap width ``h`` (m) at pressure ``p``."""
        return gap_from_area(self.area(p, pc, beta), self.radius)

    def conductance(self, p, pc=0.0, beta=0.0):
        """``K(p)`` (m^4/(Pa s)): flux per unit pressure gradient."""
        return self.kcoef * self._eval(p, pc, beta)[2]

    def potential(self, p, pc=0.0, beta=0.0):
        """Kirchhoff potential ``Phi(p) = int_{-inf}^p K`` (m^4/s)."""
        return self.kcoef / self.alpha * self._eval(p, pc, beta)[3]

    def inverse_potential(self, phi, p_hi=None):
        """Pressure ``p`` with ``Phi(p) = phi`` (vectorised, compiled bracketing Newton)."""
        phi = np.asarray(phi, dtype=float)
        flat = np.ascontiguousarray(phi.ravel())
        n = flat.size
        c = self.constants()
        arr = lambda v, dt=float: np.full(n, v, dtype=dt)  # noqa: E731
        out = np.empty(n)
        _vec_inverse(flat, arr(c[0]), arr(c[1]), arr(c[2]), arr(c[3]), arr(c[4]),
                     arr(self.thin, np.bool_), arr(c[5]),
                     arr(1.0 if p_hi is None else float(p_hi)), out)
        return out.reshape(phi.shape)

    def steady_flux(self, p_u, p_v, length):
        """Exact steady flux (m^3/s) through a uniform channel: ``(Phi(p_u)-Phi(p_v))/L``."""
        return (self.potential(p_u) - self.potential(p_v)) / length


@jit
def inverse_potential_kernel(phi, U0, alpha, Uc, Jc, Ic, thin, kcoef, guess):
    """Pressure with ``Phi(p) = phi`` (bracketing Newton; Phi is strictly increasing)."""
    kphi = kcoef / alpha
    target = phi / kphi            # in J units
    if not target > 0.0:
        # below Phi(-inf) = 0: no pressure reaches it; return a deep suction value
        return -1e300
    lo = -1.0
    for _ in range(400):
        if law_eval(lo, 0.0, U0, alpha, 0.0, Uc, Jc, Ic, thin)[4] < target:
            break
        lo *= 4.0
    hi = max(guess, 1.0)
    for _ in range(400):
        if law_eval(hi, 0.0, U0, alpha, 0.0, Uc, Jc, Ic, thin)[4] > target:
            break
        hi *= 4.0
    p = guess if lo < guess < hi else 0.5 * (lo + hi)
    for _ in range(300):
        r = law_eval(p, 0.0, U0, alpha, 0.0, Uc, Jc, Ic, thin)
        f = r[4] - target
        if f == 0.0:
            return p
        if f < 0.0:
            lo = p
        else:
            hi = p
        dfdp = r[3] * alpha     # dJ/dp = G alpha
        pn = p - f / dfdp if dfdp > 0.0 else 0.5 * (lo + hi)
        if not (lo < pn < hi):
            pn = 0.5 * (lo + hi)
        if abs(pn - p) <= 2e-16 * abs(pn) or hi - lo <= 2e-16 * max(abs(lo), abs(hi)):
            return pn
        p = pn
    return p


@jit
def _vec_inverse(phi, U0, alpha, Uc, Jc, Ic, thin, kcoef, guess, out):
    for i in range(phi.size):
        out[i] = inverse_potential_kernel(phi[i], U0[i], alpha[i], Uc[i], Jc[i], Ic[i], thin[i],
                                          kcoef[i], guess[i])


@jit
def _vec_potential(p, U0, alpha, Uc, Jc, Ic, thin, kcoef, phi, K):
    for i in range(p.size):
        r = law_eval(p[i], 0.0, U0[i], alpha[i], 0.0, Uc[i], Jc[i], Ic[i], thin[i])
        phi[i] = kcoef[i] / alpha[i] * r[4]
        K[i] = kcoef[i] * r[3]
