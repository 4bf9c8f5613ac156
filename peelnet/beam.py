"""Soft actuator: a clamped-free Euler-Bernoulli beam bent by its pressurised channels.

The beam (length ``L``, height ``h``, width ``b``, modulus ``E``, density ``rho``) obeys
(DESIGN section 1.5, one-way coupled: the fluid drives the beam)::

    EI d2/dx2 (d2w/dx2 - kappa0) + c dw/dt + rho A d2w/dt2 = f(x, t),
    kappa0(x, t) = sum_j lambda_j p_j(t) delta(x - x_j)

where channel segment ``j`` sits at ``x_j`` from the clamp, ``p_j`` is its mean pressure
and ``lambda_j`` its slope change per pascal: a pressurised segment puts a kink of
``lambda_j p_j`` into the beam. The sign is chosen so that a positive pressure gives a
positive deflection. With ``f = 0`` the static beam has ``w'' = kappa0`` (the bending
moment ``EI (w'' - kappa0)`` vanishes at the free end and, with no load, everywhere),
so the tip deflection is ``sum_j lambda_j p_j (L - x_j)``; for a uniform curvature
``kappa0`` it is ``kappa0 L^2 / 2``.

Space: Hermite cubic finite elements (deflection and slope at each node; consistent
mass). Nodal deflections are exact for static loads (the beam's Green's function is a
piecewise cubic), the field in between is accurate to ``O(h^4)``, and the first natural
frequency converges like ``h^4`` to ``1.8751^2 sqrt(EI / (rho A L^4))``.

Damping: ``c = 2 zeta omega_1 rho A`` (viscous, proportional to the mass: the damping
ratio is ``zeta`` on the first mode and every mode decays at the rate ``zeta omega_1``).

Time: the model is linear, so it is advanced exactly in its modal coordinates with the
load interpolated linearly between the sample times of the fluid run (a first-order
hold): no stability limit, and the only time error is the interpolation of the channel
pressures, controlled by ``beam_samples`` of :func:`peelnet.simulate`.

Default ``lambda`` (``slope_per_pressure=None``): a segment of core radius ``r`` and
compliance ``a`` opens an annular gap ``a p / (2 pi r)``; the beam's fibre through the
core, at ``offset`` ``e`` from the neutral plane, lengthens by the diametral growth
``a p / (pi r)``, which turns the beam by ``lambda p = a p / (pi r e)``. That is an order
of magnitude estimate; calibrate ``lambda`` from a static pressure-tip measurement with
:func:`fit_slope_per_pressure`.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import NetworkError

__all__ = ["Beam", "serpentine", "fit_slope_per_pressure", "BETA1", "add_beam",
           "geometric_slope_per_pressure", "SMALL_DEFLECTION", "check_deflection_range"]

BETA1 = 1.8751040687119611     # first root of cos(b) cosh(b) = -1

#: largest deflection, as a fraction of the beam length, inside the small-deflection
#: range of the model: at |w| = 0.1 L the slope of a uniformly bent cantilever is 0.2
#: rad at the tip, where the linear curvature w'' differs from the true curvature
#: w'' / (1 + w'^2)^(3/2) by 6%; the true (circular-arc) tip lies 0.7% of L lower and
#: 0.7% of L nearer the clamp than the linear model's. Beyond, the error grows fast.
SMALL_DEFLECTION = 0.1


def _hermite(xi, h):
    """Hermite cubic shape functions, slopes and curvatures at ``xi`` in [0, 1]
    for an element of length ``h`` (dofs: w0, th0, w1, th1)."""
    N = np.array([1 - 3 * xi**2 + 2 * xi**3, h * (xi - 2 * xi**2 + xi**3),
                  3 * xi**2 - 2 * xi**3, h * (-xi**2 + xi**3)])
    d2 = np.array([-6 + 12 * xi, h * (-4 + 6 * xi), 6 - 12 * xi, h * (-2 + 6 * xi)]) / h**2
    return N, d2


class Beam:
    """A clamped-free Euler-Bernoulli beam on Hermite cubic elements.

    Parameters
    ----------
    length, height, width : float
        m; ``height`` is the bending thickness (``I = width height^3 / 12``).
    modulus, density : float
        Pa, kg/m^3.
    damping_ratio : float
        ``zeta`` on the first mode (0 = undamped; above 1 the first mode is overdamped).
    elements : int
        Finite elements along the beam.
    """

    def __init__(self, length, height, width, modulus, density, damping_ratio=0.0,
                 elements=40):
        from scipy.linalg import eigh

        self.L, self.h, self.b = float(length), float(height), float(width)
        self.E, self.rho, self.zeta = float(modulus), float(density), float(damping_ratio)
        self.ne = int(elements)
        self.EI = self.E * self.b * self.h**3 / 12.0
        self.rhoA = self.rho * self.b * self.h
        self.x = np.linspace(0.0, self.L, self.ne + 1)
        he = self.L / self.ne
        k = self.EI / he**3 * np.array([[12, 6 * he, -12, 6 * he],
                                        [6 * he, 4 * he**2, -6 * he, 2 * he**2],
                                        [-12, -6 * he, 12, -6 * he],
                                        [6 * he, 2 * he**2, -6 * he, 4 * he**2]])
        m = self.rhoA * he / 420 * np.array([[156, 22 * he, 54, -13 * he],
                                             [22 * he, 4 * he**2, 13 * he, -3 * he**2],
                                             [54, 13 * he, 156, -22 * he],
                                             [-13 * he, -3 * he**2, -22 * he, 4 * he**2]])
        nd = 2 * (self.ne + 1)
        K = np.zeros((nd, nd))
        M = np.zeros((nd, nd))
        for e in range(self.ne):
            s = slice(2 * e, 2 * e + 4)
            K[s, s] += k
            M[s, s] += m
        self.K, self.M = K[2:, 2:], M[2:, 2:]            # clamp: w = w' = 0 at x = 0
        w2, phi = eigh(self.K, self.M)                   # mass-normalised modes
        self.omega = np.sqrt(np.maximum(w2, 0.0))
        self.modes = phi
        self.c_over_m = 2.0 * self.zeta * self.omega[0]  # c / (rho A)

    # -- reference values ----------------------------------------------------------------
    @property
    def omega1_exact(self) -> float:
        """First clamped-free natural frequency ``1.8751^2 sqrt(EI/(rho A L^4))`` (rad/s)."""
        return BETA1**2 * math.sqrt(self.EI / (self.rhoA * self.L**4))

    # -- loads -----------------------------------------------------------------------------
    def kink_matrix(self, x) -> np.ndarray:
        """``B`` with ``B @ s`` the load vector of slope kinks ``s_j`` (rad) at ``x_j``:
        the virtual work ``EI s_j v''(x_j)`` (at an element node, the mean of the two
        elements' curvatures)."""
        x = np.atleast_1d(np.asarray(x, float))
        B = np.zeros((2 * (self.ne + 1), x.size))
        he = self.L / self.ne
        for j, xj in enumerate(x):
            r = xj / he
            e_hi = min(int(math.floor(r)), self.ne - 1)
            on_node = abs(r - round(r)) < 1e-12 and 0 < round(r) < self.ne
            elems = [int(round(r)) - 1, int(round(r))] if on_node else [e_hi]
            for e in elems:
                _, d2 = _hermite(min(max(xj / he - e, 0.0), 1.0), he)
                B[2 * e:2 * e + 4, j] += self.EI * d2 / len(elems)
        return B[2:]

    def curvature_load(self, kappa, quad=6) -> np.ndarray:
        """Load vector of a distributed free curvature ``kappa(x)`` (1/m)."""
        g, wq = np.polynomial.legendre.leggauss(quad)
        he = self.L / self.ne
        F = np.zeros(2 * (self.ne + 1))
        for e in range(self.ne):
            for gi, wi in zip(g, wq):
                xi = 0.5 * (gi + 1)
                _, d2 = _hermite(xi, he)
                F[2 * e:2 * e + 4] += 0.5 * he * wi * self.EI * kappa(self.x[e] + xi * he) * d2
        return F[2:]

    def distributed_load(self, f=1.0) -> np.ndarray:
        """Load vector of a uniform transverse load ``f`` (N/m)."""
        he = self.L / self.ne
        F = np.zeros(2 * (self.ne + 1))
        fe = f * np.array([he / 2, he**2 / 12, he / 2, -he**2 / 12])
        for e in range(self.ne):
            F[2 * e:2 * e + 4] += fe
        return F[2:]

    # -- solutions -------------------------------------------------------------------------
    def static(self, F) -> np.ndarray:
        """Static dofs (w, w' at nodes 1..ne) under load vector ``F`` (Cholesky of the
        diagonally scaled stiffness: cond(K) ~ 3e9 at 40 elements, scaled ~1e7)."""
        from scipy.linalg import cho_factor, cho_solve

        d = 1.0 / np.sqrt(np.diag(self.K))
        return d * cho_solve(cho_factor(self.K * d[:, None] * d[None, :]), d * np.asarray(F))

    def nodal_deflection(self, u) -> np.ndarray:
        """Deflection at the element nodes (clamp included) from dofs ``u``."""
        u = np.asarray(u)
        return np.concatenate([np.zeros(u.shape[:-1] + (1,)), u[..., 0::2]], axis=-1)

    def field(self, u, x) -> np.ndarray:
        """Deflection at arbitrary points ``x`` (Hermite interpolation of dofs ``u``)."""
        full = np.concatenate([[0.0, 0.0], np.asarray(u, float)])
        he = self.L / self.ne
        x = np.atleast_1d(np.asarray(x, float))
        e = np.clip((x / he).astype(int), 0, self.ne - 1)
        out = np.empty(x.size)
        for k in range(x.size):
            N, _ = _hermite(x[k] / he - e[k], he)
            out[k] = N @ full[2 * e[k]:2 * e[k] + 4]
        return out

    # -- time ------------------------------------------------------------------------------
    def modal(self, F) -> np.ndarray:
        return self.modes.T @ F

    def advance(self, q, qd, f0, f1, dt):
        """Exact modal update over ``dt`` with modal forces linear from ``f0`` to ``f1``.

        Each mode obeys ``q'' + c q' + w^2 q = f(t)``. With the particular solution
        ``q_p = (f - c f') / w^2`` of a linear ``f``, ``x = q - q_p`` is free, and
        ``exp(A dt) = e^{-c dt/2} (cosh(s dt) I + sinh(s dt)/s B)`` with
        ``s^2 = c^2/4 - w^2`` (complex when underdamped).
        """
        if dt <= 0:
            return q, qd
        c = self.c_over_m
        w2 = self.omega**2
        slope = (f1 - f0) / dt
        qp0 = (f0 - c * slope / w2) / w2
        qp1 = (f1 - c * slope / w2) / w2
        vp = slope / w2
        x, v = q - qp0, qd - vp
        s = np.sqrt((0.25 * c * c - w2).astype(complex))
        ep = np.exp((s - 0.5 * c) * dt)
        em = np.exp((-s - 0.5 * c) * dt)
        ch = 0.5 * (ep + em)
        small = np.abs(s * dt) < 1e-8
        sh_s = np.where(small, dt * np.exp(-0.5 * c * dt),
                        0.5 * (ep - em) / np.where(small, 1.0, s))
        # B = [[c/2, 1], [-w^2, -c/2]]
        xn = ch * x + sh_s * (0.5 * c * x + v)
        vn = ch * v + sh_s * (-w2 * x - 0.5 * c * v)
        return xn.real + qp1, vn.real + vp

    def dofs(self, q) -> np.ndarray:
        return self.modes @ q


def check_deflection_range(res, limit: float = SMALL_DEFLECTION, stacklevel: int = 2) -> list:
    """Warn (:class:`peelnet.ModelRangeWarning`) for every beam of result ``res`` whose
    largest deflection ``max |w|`` over the run exceeds ``limit`` times its length.

    Returns the names of the beams out of range. ``simulate`` calls this at the end of
    every run with beams.
    """
    import warnings

    from .errors import ModelRangeWarning
    from .units import format_si

    out = []
    for name, d in res.meta.get("beams", {}).items():
        L = float(d["x"][-1])
        w = np.abs(res.series[f"beam/{name}"])
        if not w.size or not np.any(np.isfinite(w)):
            continue
        k = np.unravel_index(int(np.nanargmax(w)), w.shape)
        wmax = float(w[k])
        if wmax > limit * L:
            out.append(name)
            warnings.warn(ModelRangeWarning(
                f"beam {name!r}: deflection {format_si(wmax, 'm')} at t = "
                f"{format_si(res.t[k[0]], 's')} is {wmax / L:.2g} of its length "
                f"{format_si(L, 'm')}, beyond the small-deflection range of the "
                f"Euler-Bernoulli model (|w| <= {limit:g} L); the tip is overestimated. "
                f"Check slope_per_pressure (the geometric estimate a / (pi r offset) is "
                f"only an order of magnitude; calibrate it with pn.fit_slope_per_pressure) "
                f"or the pressures."), stacklevel=stacklevel + 1)
    return out


def geometric_slope_per_pressure(compliance, radius, offset) -> float:
    """Order-of-magnitude ``lambda = a / (pi r e)`` (rad/Pa); see the module docstring."""
    return compliance / (math.pi * radius * offset)


_BEAM_KEYS = ("length", "height", "width", "modulus", "density")


def add_beam(net, name, *, length, height, width, modulus, density, damping_ratio=0.0,
             slope_per_pressure=None, segments=(), offset=None, elements=40, load=0.0):
    """Implementation of :meth:`peelnet.Network.add_beam` (see there)."""
    from .units import check_number, to_si

    net._new_name(name, "beam")
    where = f"beam {name!r}"

    def err(msg):
        return NetworkError(msg)

    vals = {}
    units = {"length": ("length", "m"), "height": ("length", "m"), "width": ("length", "m"),
             "modulus": ("modulus", "Pa"), "density": ("density", "kg/m^3")}
    for key, v in zip(_BEAM_KEYS, (length, height, width, modulus, density)):
        q, unit = units[key]
        vals[key] = check_number(to_si(v, q, f"{where}.{key}", err), f"{where}.{key}", err,
                                 positive=True, unit=unit)
    zeta = check_number(to_si(damping_ratio, "dimensionless", f"{where}.damping_ratio", err),
                        f"{where}.damping_ratio", err, unit="")
    if zeta < 0:
        raise NetworkError(f"{where}.damping_ratio: must be >= 0, got {zeta:g}")
    lam = None
    if slope_per_pressure is not None:
        lam = check_number(to_si(slope_per_pressure, "slope_per_pressure",
                                 f"{where}.slope_per_pressure", err),
                           f"{where}.slope_per_pressure", err, unit="rad/Pa")
    off = None
    if offset is not None:
        off = check_number(to_si(offset, "length", f"{where}.offset", err), f"{where}.offset",
                           err, positive=True, unit="m")
    if lam is None and off is None:
        raise NetworkError(f"{where}: give slope_per_pressure (rad/Pa) or the channel "
                           f"offset from the neutral plane for the geometric estimate")
    f_ext = check_number(to_si(load, "force_per_length", f"{where}.load", err),
                         f"{where}.load", err, unit="N/m")
    if isinstance(elements, bool) or not isinstance(elements, (int, np.integer)) \
            or elements < 1:
        raise NetworkError(f"{where}.elements: must be a positive integer, got {elements!r}")
    segs = []
    try:
        seg_list = list(segments)
    except TypeError:
        raise NetworkError(f"{where}.segments: must be a list of (channel, x) pairs, got "
                           f"{segments!r}") from None
    for k, s in enumerate(seg_list):
        if isinstance(s, dict):
            s = (s.get("edge"), s.get("x"))
        if not isinstance(s, (tuple, list)) or len(s) != 2:
            raise NetworkError(f"{where}.segments[{k}]: must be a (channel, x) pair, got {s!r}")
        edge, x = s
        if edge not in net._edges:
            raise NetworkError(f"{where}.segments[{k}]: unknown edge {edge!r}"
                               f"{net._suggest(edge, net._edges)}")
        if net.edge(edge)["kind"] != "channel":
            raise NetworkError(f"{where}.segments[{k}]: edge {edge!r} is a "
                               f"{net.edge(edge)['kind']}, not a peeling channel")
        xs = check_number(to_si(x, "length", f"{where}.segments[{k}].x", err),
                          f"{where}.segments[{k}].x", err, unit="m")
        if not 0.0 <= xs <= vals["length"]:
            raise NetworkError(f"{where}.segments[{k}].x: must lie on the beam, 0 <= x <= "
                               f"{vals['length']:g} m, got {xs:g} m")
        segs.append((edge, xs))
    net.beams[name] = dict(vals, damping_ratio=zeta, slope_per_pressure=lam,
                           segments=tuple(segs), offset=off, elements=int(elements),
                           load=f_ext)


def beam_model(net, name) -> tuple[Beam, np.ndarray]:
    """The :class:`Beam` of ``net.beams[name]`` and the slope per pascal of each segment."""
    d = net.beams[name]
    beam = Beam(d["length"], d["height"], d["width"], d["modulus"], d["density"],
                d["damping_ratio"], d["elements"])
    lam = []
    for edge, _ in d["segments"]:
        if d["slope_per_pressure"] is not None:
            lam.append(d["slope_per_pressure"])
        else:
            e = net.edge(edge)
            lam.append(geometric_slope_per_pressure(e["compliance"], e["radius"], d["offset"]))
    return beam, np.array(lam, dtype=float)


class BeamRunner:
    """Advances every beam of a network alongside a fluid run (used by ``simulate``)."""

    def __init__(self, system):
        net = system.network
        self.items = []
        for name, d in net.beams.items():
            beam, lam = beam_model(net, name)
            idx = [system.channel_index(e) for e, _ in d["segments"]]
            x = np.array([x for _, x in d["segments"]])
            B = beam.kink_matrix(x) * lam[None, :] if len(idx) else \
                np.zeros((beam.K.shape[0], 0))
            Fext = beam.distributed_load(d["load"])
            self.items.append(dict(
                name=name, beam=beam, cells=[(int(system.cell_offset[c]),
                                              int(system.cell_offset[c + 1])) for c in idx],
                lengths=np.array([net.edge(e)["length"] for e, _ in d["segments"]]),
                PhiB=beam.modes.T @ B, fext=beam.modes.T @ Fext, q=None, qd=None, f=None))
        self.t = None
        self.w = system.w

    def _forces(self, it, P):
        pm = np.array([np.dot(P[a:b], self.w[a:b]) for a, b in it["cells"]]) / it["lengths"] \
            if it["cells"] else np.zeros(0)
        return it["PhiB"] @ pm + it["fext"], pm

    def start(self, t, P, static=True):
        """Initial beam state: at rest in static equilibrium with the pressures ``P``
        (so a run from a steady state starts deflected and still)."""
        self.t = t
        for it in self.items:
            f, _ = self._forces(it, P)
            it["f"] = f
            it["q"] = f / it["beam"].omega**2 if static else np.zeros_like(f)
            it["qd"] = np.zeros_like(f)

    def advance(self, t, P):
        dt = t - self.t
        for it in self.items:
            f, _ = self._forces(it, P)
            it["q"], it["qd"] = it["beam"].advance(it["q"], it["qd"], it["f"], f, dt)
            it["f"] = f
        self.t = t

    def snapshot(self) -> dict:
        """Deflection at the element nodes of each beam: ``{"beam/<name>": w}``."""
        return {f"beam/{it['name']}": it["beam"].nodal_deflection(it["beam"].dofs(it["q"]))
                for it in self.items}

    def meta(self) -> dict:
        return {it["name"]: {"x": it["beam"].x.tolist()} for it in self.items}


def serpentine(net, prefix, inlet, *, segments=26, total_length=1.35, segment_length=None,
               radius=1e-3, compliance, beam_length, prewet=0.0, start=None, end_node=None,
               law="full"):
    """Add a serpentine core: ``segments`` parallel peeling segments joined by turns.

    The chain runs ``inlet -> {prefix}s0 -> {prefix}t0 -> {prefix}s1 -> ... ->
    {prefix}s{n-1}`` and ends sealed (or at ``end_node``). Segment ``j`` crosses the beam
    at ``x_j = start + (j + 1/2) pitch`` with ``pitch = (beam_length - start) / segments``
    (``start = 0`` by default). Segments have ``segment_length`` (default: what is left of
    ``total_length`` after turns of one pitch times pi/2 each); the turns share the rest.

    Returns the ``[(segment_edge, x_j), ...]`` list for ``add_beam(segments=...)``.
    """
    from .units import to_si

    n = int(segments)
    if n < 1:
        raise NetworkError(f"serpentine {prefix!r}: segments must be >= 1, got {segments!r}")
    total = to_si(total_length, "length", f"serpentine {prefix!r}.total_length")
    Lb = to_si(beam_length, "length", f"serpentine {prefix!r}.beam_length")
    x0 = 0.0 if start is None else to_si(start, "length", f"serpentine {prefix!r}.start")
    pitch = (Lb - x0) / n
    if segment_length is None:
        turn = 0.5 * math.pi * pitch
        seg = (total - (n - 1) * turn) / n
    else:
        seg = to_si(segment_length, "length", f"serpentine {prefix!r}.segment_length")
        turn = (total - n * seg) / (n - 1) if n > 1 else 0.0
    if not (seg > 0 and (n == 1 or turn > 0)):
        raise NetworkError(f"serpentine {prefix!r}: total_length {total:g} m is too short for "
                           f"{n} segments of {seg:g} m")
    kw = dict(radius=radius, compliance=compliance, prewet=prewet, law=law)
    out = []
    prev = inlet
    for j in range(n):
        a = f"{prefix}a{j}"
        b = f"{prefix}b{j}" if j < n - 1 or end_node is None else end_node
        if j > 0:
            net.add_junction(a)
            net.add_channel(f"{prefix}t{j - 1}", prev, a, length=turn, **kw)
        else:
            a = inlet
        if b != end_node:
            net.add_junction(b)
        net.add_channel(f"{prefix}s{j}", a, b, length=seg, **kw)
        out.append((f"{prefix}s{j}", x0 + (j + 0.5) * pitch))
        prev = b
    return out


def fit_slope_per_pressure(pressures, tips, net, beam):
    """Least-squares ``lambda`` (rad/Pa) from a static pressure-tip table.

    In a static, uniformly pressurised actuator every segment carries the inlet
    pressure, so ``tip = lambda p sum_j (L - x_j)`` (plus the tip under the beam's own
    ``load``, which the fit removes). Returns ``(lambda, standard_error)``.
    """
    p = np.asarray(pressures, float)
    y = np.asarray(tips, float)
    if p.shape != y.shape or p.size < 2:
        raise ValueError("fit_slope_per_pressure: need two or more (pressure, tip) pairs of "
                         "the same length")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(y))):
        raise ValueError("fit_slope_per_pressure: pressures and tips must be finite")
    d = net.beams[beam]
    S = sum(d["length"] - x for _, x in d["segments"])
    b0 = Beam(d["length"], d["height"], d["width"], d["modulus"], d["density"], 0.0,
              d["elements"])
    y0 = b0.static(b0.distributed_load(d["load"]))[-2] if d["load"] else 0.0
    X = p * S
    lam = float(np.dot(X, y - y0) / np.dot(X, X))
    resid = y - y0 - lam * X
    se = float(math.sqrt(np.dot(resid, resid) / max(p.size - 1, 1) / np.dot(X, X)))
    return lam, se
