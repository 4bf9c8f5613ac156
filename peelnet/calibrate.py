"""Calibration from measurements.

* :func:`fit_compliance` -- the area law of a channel from a pressure-volume table;
* :func:`fit_flow_curve` -- the compliance (and pre-wet gap) of a channel from its
  measured steady flow against inlet pressure, through the exact steady flux;
* :func:`fit_steady_flows` -- any named scene parameters from measured steady flows of
  any network (the 120-channel array's compliance from its total flow, say).

(The valve coupling fit is :func:`peelnet.valves.fit_valve`; the actuator's slope per
pressure is :func:`peelnet.beam.fit_slope_per_pressure`.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["fit_compliance", "ComplianceFit", "fit_flow_curve", "FlowCurveFit",
           "fit_steady_flows", "SteadyFit"]


def _si_array(values, quantity, what) -> np.ndarray:
    """1-D float array in SI of numbers, strings or pint quantities (arrays too)."""
    from .units import UNITS, to_si

    if hasattr(values, "to") and hasattr(values, "magnitude") and \
            np.ndim(values.magnitude) > 0:
        import pint

        try:
            return np.asarray(values.to(UNITS[quantity]).magnitude, float).ravel()
        except pint.errors.DimensionalityError:
            raise ValueError(f"{what}: expected a {quantity} (in {UNITS[quantity]}), got "
                             f"{values.units}") from None
    return np.asarray([to_si(x, quantity, f"{what}[{k}]")
                       for k, x in enumerate(np.atleast_1d(np.asarray(values, object)))],
                      float)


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

    p = _si_array(pressure, "pressure", "fit_compliance pressure")
    V = _si_array(volume, "volume", "fit_compliance volume")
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


def _covariance(jac, fun, n_par):
    """Parameter covariance ``s^2 (J^T J)^-1`` of a least-squares fit, with the residual
    variance ``s^2`` on ``n - n_par`` degrees of freedom (nan where singular)."""
    dof = fun.size - n_par
    s2 = float(fun @ fun) / dof
    try:
        return s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full((n_par, n_par), np.nan)


@dataclass(frozen=True)
class FlowCurveFit:
    """A channel's compliance (and pre-wet gap) fitted to a flow-pressure curve.

    ``compliance`` (m^2/Pa) and ``prewet`` (m), each with its standard error
    (``*_err``, from the Jacobian at the solution and the residual variance; 0 for a
    value held fixed); ``cov`` their covariance (in that order; only the fitted ones);
    ``rms``: root mean square of the residuals ``log(q_model / q)`` (about the relative
    scatter of the flows); ``n``: number of points. :meth:`flow` is the fitted curve.
    """

    compliance: float
    compliance_err: float
    prewet: float
    prewet_err: float
    cov: np.ndarray
    rms: float
    n: int
    length: float
    radius: float
    viscosity: float
    outlet_pressure: float
    thin: bool = False

    def law(self):
        from .gap import GapLaw

        return GapLaw(self.radius, self.compliance, self.viscosity, prewet=self.prewet,
                      thin=self.thin)

    def flow(self, pressure) -> np.ndarray:
        """Steady flow (m^3/s) of the fitted channel at inlet ``pressure`` (Pa)."""
        p = np.asarray(pressure, float)
        return self.law().steady_flux(p, np.full_like(p, self.outlet_pressure), self.length)

    def __str__(self):
        from .units import format_si

        a, da = self.compliance * 1e12, self.compliance_err * 1e12
        out = f"compliance {a:.4g} +- {da:.2g} mm^2/MPa"
        if self.prewet_err > 0 or self.prewet > 0:
            out += (f", prewet gap {format_si(self.prewet, 'm')} +- "
                    f"{format_si(self.prewet_err, 'm', sig=2)}")
        return out + f" ({self.n} points, rms {self.rms:.2g} in log flow)"


def fit_flow_curve(pressure, flow, length, radius, viscosity, outlet_pressure=0.0,
                   fit_prewet=False, *, prewet=0.0, law="full") -> FlowCurveFit:
    """Fit a peeling channel's compliance ``a`` (and pre-wet gap ``h0`` when
    ``fit_prewet``) to its measured steady flow ``Q`` at inlet pressures ``p``.

    The model is the exact steady flux of the area law, ``Q = (Phi(p) - Phi(p_out)) / L``
    with ``Phi`` the Kirchhoff potential of the full annulus law (``law="thin"``: the
    thin-gap limit, ``Q = a^3 (p^4 - p_out^4) / (192 pi^2 r^2 mu L)`` for ``h0 = 0``,
    the source paper's formula). Least squares (:func:`scipy.optimize.least_squares`) on
    ``log Q`` -- the scatter of measured flows is relative, and they span decades --
    started from the thin-gap estimate of ``a``. Standard errors: ``s^2 (J^T J)^-1`` with
    ``J`` the Jacobian at the solution and ``s^2`` the residual variance on ``n - k``
    degrees of freedom (``k`` fitted parameters).

    Parameters
    ----------
    pressure, flow : array_like
        Inlet gauge pressures (Pa) and flows (m^3/s, > 0 from inlet to outlet); numbers
        in SI, strings or pint quantities.
    length, radius, viscosity : float
        Channel length ``L`` (m), core radius ``r`` (m), fluid viscosity (Pa s).
    outlet_pressure : float
        Pressure at the channel's far end (Pa); each ``p`` must exceed it.
    fit_prewet : bool
        Also fit the pre-wet gap ``h0`` (m, >= 0); otherwise it is held at ``prewet``.

    Returns
    -------
    FlowCurveFit
    """
    from scipy.optimize import least_squares

    from .gap import GapLaw
    from .units import to_si

    p = _si_array(pressure, "pressure", "fit_flow_curve pressure")
    q = _si_array(flow, "flow", "fit_flow_curve flow")
    L = to_si(length, "length", "fit_flow_curve length")
    r = to_si(radius, "length", "fit_flow_curve radius")
    mu = to_si(viscosity, "viscosity", "fit_flow_curve viscosity")
    p_out = to_si(outlet_pressure, "pressure", "fit_flow_curve outlet_pressure")
    h0 = to_si(prewet, "length", "fit_flow_curve prewet")
    if law not in ("full", "thin"):
        raise ValueError(f"fit_flow_curve: law must be 'full' or 'thin', got {law!r}")
    for name, v in (("length", L), ("radius", r), ("viscosity", mu)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"fit_flow_curve: {name} must be > 0, got {v!r}")
    if not (math.isfinite(h0) and h0 >= 0):
        raise ValueError(f"fit_flow_curve: prewet must be >= 0, got {h0!r}")
    if p.shape != q.shape:
        raise ValueError(f"fit_flow_curve: {p.size} pressures but {q.size} flows")
    k = 2 if fit_prewet else 1
    if p.size < k + 1:
        raise ValueError(f"fit_flow_curve: need at least {k + 1} (pressure, flow) points "
                         f"to fit {k} parameter{'s' if k > 1 else ''} with standard errors, "
                         f"got {p.size}")
    for i in range(p.size):
        if not (math.isfinite(p[i]) and math.isfinite(q[i])):
            raise ValueError(f"fit_flow_curve: point {i} is not finite (pressure {p[i]!r}, "
                             f"flow {q[i]!r})")
        if not p[i] > p_out:
            raise ValueError(f"fit_flow_curve: pressure[{i}] = {p[i]:g} Pa must exceed the "
                             f"outlet pressure {p_out:g} Pa")
        if not q[i] > 0:
            raise ValueError(f"fit_flow_curve: flow[{i}] = {q[i]:g} m^3/s must be > 0 "
                             f"(flow from the inlet to the outlet)")
    thin = law == "thin"
    # start: the thin-gap flux inverted point by point (the full law's flux is lower at
    # the same a, by ~12% at the paper's 30 kPa: a start within ~5% of the answer)
    a0 = float(np.median((192 * math.pi ** 2 * r * r * mu * L * q
                          / (p ** 4 - p_out ** 4)) ** (1 / 3)))
    h_scale = 0.1 * a0 * float(p.max()) / (2 * math.pi * r)   # a tenth of the largest gap
    scale = np.array([a0, h_scale][:k])
    logq = np.log(q)
    pv = np.full_like(p, p_out)

    def unpack(x):
        return x[0] * a0, (x[1] * h_scale if fit_prewet else h0)

    def resid(x):
        a, h = unpack(x)
        model = GapLaw(r, a, mu, prewet=h, thin=thin).steady_flux(p, pv, L)
        with np.errstate(divide="ignore"):
            return np.log(np.maximum(model, 1e-300)) - logq

    x0 = [1.0] + ([0.1] if fit_prewet else [])
    lb = [1e-6] + ([0.0] if fit_prewet else [])
    sol = least_squares(resid, x0, bounds=(lb, [np.inf] * k), jac="3-point", x_scale=1.0,
                        xtol=1e-14, ftol=1e-14, gtol=1e-14)
    cov_x = _covariance(sol.jac, sol.fun, k)
    cov = cov_x * np.outer(scale, scale)
    err = np.sqrt(np.diag(cov))
    a, h = unpack(sol.x)
    return FlowCurveFit(compliance=float(a), compliance_err=float(err[0]), prewet=float(h),
                        prewet_err=float(err[1]) if fit_prewet else 0.0, cov=cov,
                        rms=float(np.sqrt(np.mean(sol.fun ** 2))), n=int(p.size), length=L,
                        radius=r, viscosity=mu, outlet_pressure=p_out, thin=thin)


@dataclass(frozen=True)
class SteadyFit:
    """Scene parameters fitted to measured steady flows (:func:`fit_steady_flows`).

    ``values`` and ``errors``: the fitted value (SI) and standard error of each key;
    ``cov``: their covariance in the order of ``keys``; ``rms``: root mean square of the
    relative flow residuals ``(q_model - q) / |q|``; ``n``: number of measured flows;
    ``flows``: the fitted model's flow at every measurement (same layout as the input).
    """

    keys: tuple
    values: dict
    errors: dict
    cov: np.ndarray
    rms: float
    n: int
    flows: list

    def __str__(self):
        return "; ".join(f"{k} = {self.values[k]:.5g} +- {self.errors[k]:.2g}"
                         for k in self.keys) + f" ({self.n} flows, rms {self.rms:.2g})"


def _start_value(key, v) -> float:
    """A starting value as an SI float (numbers are SI; strings carry units)."""
    if isinstance(v, str):
        from .units import parse_quantity

        try:
            v = parse_quantity(v)
        except Exception as exc:  # noqa: BLE001 - pint's parser raises many kinds
            raise ValueError(f"fit_steady_flows: {key}: cannot read {v!r} ({exc})") from None
    if hasattr(v, "to_base_units"):
        v = v.to_base_units().magnitude
    v = float(v)
    if not (math.isfinite(v) and v != 0):
        raise ValueError(f"fit_steady_flows: {key}: the start value must be finite and "
                         f"nonzero (the fit is scaled by it), got {v!r}")
    return v


def _measured_flow(sol, net, name):
    """Steady flow of edge ``name`` (start -> end) or, for a boundary node, the flow
    into the network through it."""
    if name in net.edges:
        return sol.flow(name)
    if name in net.nodes and net.node(name)["kind"] in ("inlet", "outlet"):
        q = 0.0
        for e in net.edges:
            u, v = net.ends(e)
            q += sol.flow(e) if u == name else 0.0
            q -= sol.flow(e) if v == name else 0.0
        return q
    from .errors import NetworkError

    raise NetworkError(f"fit_steady_flows: {name!r} is neither an edge nor a boundary node "
                       f"of the scene")


def fit_steady_flows(scene, params: dict, measurements, *, positive=True) -> SteadyFit:
    """Fit named scene parameters to measured steady flows of any network.

    Parameters
    ----------
    scene : path or Scene
        The scene file (or a loaded :class:`peelnet.scene.Scene`): the model is its
        steady state (:func:`peelnet.steady`).
    params : dict
        Dotted scene keys to fit, as in ``load_scene(overrides=...)``
        (``"defaults.channel.compliance"``, ``"channel.c1.radius"``,
        ``"params.pitch"``), each with its start value (SI number, or a string with
        units). The fit is scaled by the start values.
    measurements : dict or list of (dict, dict)
        Measured flows (m^3/s) keyed by edge (flow start -> end) or by boundary node
        (flow into the network through it); or a list of ``(conditions, flows)`` pairs,
        ``conditions`` being further overrides of each experiment
        (``{"inlet.in.pressure": "10 kPa"}``).
    positive : bool
        Keep every parameter on the side of zero of its start value.

    Least squares (:func:`scipy.optimize.least_squares`) on the relative residuals
    ``(q_model - q) / |q|``; standard errors from the Jacobian at the solution and the
    residual variance on ``n - k`` degrees of freedom.
    """
    from pathlib import Path

    from scipy.optimize import least_squares

    from .scene import Scene, parse_scene
    from .steady_state import steady

    if isinstance(scene, Scene):
        text, path = scene.text, (str(scene.path) if scene.path else None)
    else:
        path = str(scene)
        text = Path(scene).read_text()
    if not params:
        raise ValueError("fit_steady_flows: no parameters to fit")
    keys = tuple(params)
    start = np.array([_start_value(k, params[k]) for k in keys])
    if isinstance(measurements, dict):
        measurements = [({}, measurements)]
    cases = []
    for i, m in enumerate(measurements):
        try:
            cond, flows = m
        except (TypeError, ValueError):
            raise ValueError(f"fit_steady_flows: measurements[{i}] must be a (conditions, "
                             f"flows) pair") from None
        flows = {str(k): float(v) for k, v in flows.items()}
        for name, q in flows.items():
            if not (math.isfinite(q) and q != 0):
                raise ValueError(f"fit_steady_flows: measurements[{i}] flow {name!r} = "
                                 f"{q!r}: must be finite and nonzero (residuals are "
                                 f"relative)")
        cases.append((dict(cond), flows))
    meas = np.array([q for _, flows in cases for q in flows.values()])
    if meas.size < len(keys) + 1:
        raise ValueError(f"fit_steady_flows: {meas.size} measured flows cannot give "
                         f"{len(keys)} parameters with standard errors (need at least "
                         f"{len(keys) + 1})")

    def model(x):
        out = []
        over = {k: float(v) for k, v in zip(keys, x * start)}
        for cond, flows in cases:
            sc = parse_scene(text, path=path, overrides={**over, **cond})
            sol = steady(sc.network)
            out.append({name: _measured_flow(sol, sc.network, name) for name in flows})
        return out

    def resid(x):
        got = model(x)
        return np.array([g[name] for g, (_, flows) in zip(got, cases) for name in flows]) \
            / np.abs(meas) - np.sign(meas)

    k = len(keys)
    lb = np.full(k, 1e-9 if positive else -np.inf)
    sol = least_squares(resid, np.ones(k), bounds=(lb, np.full(k, np.inf)), jac="3-point",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    cov = _covariance(sol.jac, sol.fun, k) * np.outer(start, start)
    err = np.sqrt(np.diag(cov))
    vals = sol.x * start
    return SteadyFit(keys=keys, values={kk: float(v) for kk, v in zip(keys, vals)},
                     errors={kk: float(e) for kk, e in zip(keys, err)}, cov=cov,
                     rms=float(np.sqrt(np.mean(sol.fun ** 2))), n=int(meas.size),
                     flows=model(sol.x))


def fit_valve(valve_pressures, flows, *, line_pressure, length, radius, compliance,
              span=(0.4, 0.6), outlet_pressure=0.0, viscosity=1e-3, prewet=0.0,
              leak_gap=None, fit_width=False, coupling0=0.5, cells=64):
    """Fit a valve's ``coupling`` (and, with ``fit_width``, its span width about a fixed
    centre) to a measured flow-versus-valve-pressure curve at a fixed line pressure.

    Least squares on ``log(flow)`` (flows span decades as the valve closes) with the
    steady model of one channel ``inlet -> channel with the valve -> outlet``, started
    from ``coupling0`` and from the data's own estimate (the valve shuts near
    ``p_line / coupling``); the better fit is kept.

    Returns
    -------
    dict
        ``coupling``, ``width`` (span width, fraction of the length), their standard
        errors from the Jacobian, ``residual_rms`` (of log flow) and ``model`` (a callable
        giving the fitted flow at any valve pressure).
    """
    from scipy.optimize import least_squares

    from .elements.valve import add_valve
    from .network import Network
    from .valve_steady import ValveColumn

    from .elements.valve import DEFAULT_LEAK_GAP

    leak_gap = DEFAULT_LEAK_GAP if leak_gap is None else leak_gap
    pcs = np.asarray(valve_pressures, float)
    qs = np.asarray(flows, float)
    if pcs.shape != qs.shape or pcs.ndim != 1 or pcs.size < 2:
        raise ValueError("fit_valve: valve_pressures and flows must be 1-D of equal length "
                         ">= 2")
    if np.any(qs <= 0):
        raise ValueError("fit_valve: flows must be positive (flow from inlet to outlet)")
    centre = 0.5 * (span[0] + span[1])
    w0 = span[1] - span[0]

    def model(params, pc_values):
        c = params[0]
        w = params[1] if fit_width else w0
        net = Network(viscosity=viscosity)
        net.add_inlet("in", pressure=line_pressure)
        net.add_outlet("out", pressure=outlet_pressure)
        net.add_inlet("ctl", pressure=0.0)
        net.add_channel("c", "in", "out", length=length, radius=radius,
                        compliance=compliance, prewet=prewet)
        lo, hi = max(centre - w / 2, 0.0), min(centre + w / 2, 1.0)
        add_valve(net, "v", "c", (lo, hi), "ctl", c, leak_gap)
        col = ValveColumn(net, "c", cells)
        return np.array([col._solve_q(line_pressure, outlet_pressure, pc) for pc in pc_values])

    def resid(params):
        return np.log(model(params, pcs)) - np.log(qs)

    lb = [1e-6] + ([1e-3] if fit_width else [])
    ub = [1e3] + ([1.0] if fit_width else [])
    # starts: the given coupling, and the data's own estimate -- the valve shuts near
    # p_c = p_line / coupling, so the pressure where the flow is down to 1% gives one
    starts = [coupling0]
    low = np.flatnonzero(qs <= 1e-2 * qs.max())
    if low.size and pcs[low[0]] > 0:
        starts.append(float(line_pressure - outlet_pressure) / pcs[low[0]])
    else:
        half = np.flatnonzero(qs <= 0.5 * qs.max())
        if half.size and pcs[half[0]] > 0:
            starts.append(0.5 * float(line_pressure - outlet_pressure) / pcs[half[0]])
    sol = None
    for c0 in starts:
        x0 = [min(max(c0, lb[0] * 10), ub[0] / 10)] + ([w0] if fit_width else [])
        trial = least_squares(resid, x0, bounds=(lb, ub), x_scale="jac", xtol=1e-12,
                              ftol=1e-12)
        if sol is None or trial.cost < sol.cost:
            sol = trial
    J = sol.jac
    dof = max(pcs.size - len(x0), 1)
    s2 = float(np.sum(sol.fun ** 2) / dof)
    try:
        cov = np.linalg.inv(J.T @ J) * s2
        err = np.sqrt(np.diag(cov))
    except np.linalg.LinAlgError:
        err = np.full(len(x0), np.nan)
    return {"coupling": float(sol.x[0]), "coupling_error": float(err[0]),
            "width": float(sol.x[1]) if fit_width else w0,
            "width_error": float(err[1]) if fit_width else 0.0,
            "residual_rms": float(np.sqrt(np.mean(sol.fun ** 2))),
            "model": lambda pc: model(sol.x, np.atleast_1d(pc))}
