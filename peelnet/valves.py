r"""Valves: pressure-coupled constrictions of a peeling channel.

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
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import as_struct, jit
from .errors import NetworkError
from .gap import GapLaw, area_from_gap
from .kernels import law_at

__all__ = ["DEFAULT_LEAK_GAP", "footprint", "closing_pressure", "steady_columns",
           "ValveColumn", "fit_valve"]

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
    from .units import check_number, to_si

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


def apply_valves(net, chans, cell_offset, z_all, w_all, laws, node_slot, fL, fR, flaw,
                 edge_faces, cell_law, cell_beta, cell_ctrl, face_beta, face_ctrl, extra):
    """Set the valve couplings of a discretisation in place (see the module docstring).

    Appends one law per valve to ``laws`` and points the span's cells and faces at it.
    Records the valves' monitors in ``extra["valves"]``.
    """
    info = []
    for vname, v in net.valves.items():
        ch = v["channel"]
        c = chans.index(ch)
        L = net.edge(ch)["length"]
        o, e = int(cell_offset[c]), int(cell_offset[c + 1])
        f0, f1 = v["span"]
        lo = (z_all[o:e] - 0.5 * w_all[o:e]) / L
        hi = (z_all[o:e] + 0.5 * w_all[o:e]) / L
        chi_cell = _cell_average(f0, f1, lo, hi)
        law = valve_law(net, v)
        li = len(laws)
        laws.append(law)
        ctrl = node_slot[v["control"]]
        bcoef = v["coupling"] * law.alpha
        in_span = chi_cell > 0
        for k in np.flatnonzero(in_span):
            i = o + int(k)
            cell_law[i] = li
            cell_beta[i] = bcoef * chi_cell[k]
            cell_ctrl[i] = ctrl
        first, last = edge_faces[ch]
        for f in range(first, last + 1):
            # the face position from its neighbouring cells
            L_, R_ = fL[f], fR[f]
            left_cell = L_ if o <= L_ < e else None
            right_cell = R_ if o <= R_ < e else None
            if left_cell is not None:
                zf = (z_all[left_cell] + 0.5 * w_all[left_cell]) / L
            else:
                zf = (z_all[right_cell] - 0.5 * w_all[right_cell]) / L
            chi_f = float(footprint(zf, f0, f1))
            touches = chi_f > 0 or (left_cell is not None and in_span[left_cell - o]) or \
                (right_cell is not None and in_span[right_cell - o])
            if touches:
                flaw[f] = li
                face_beta[f] = bcoef * chi_f
                face_ctrl[f] = ctrl
        k_c = int(np.argmax(chi_cell))
        info.append(dict(name=vname, channel=ch, cell=o + k_c, local_cell=k_c,
                         chi=float(chi_cell[k_c]), beta=float(bcoef * chi_cell[k_c]),
                         ctrl=int(ctrl), law=li, threshold=float(law.Uc),
                         A0=law.A0, a=law.compliance, A_leak=law.Ul * law.pir2,
                         A_contact=law.Uc * law.pir2, coupling=v["coupling"],
                         control=v["control"], closed_at=CLOSED_AT, opened_at=OPENED_AT))
    extra["valves"] = info


# ---------------------------------------------------------------------------------------
# steady state of a channel with valves: march the finite-volume column
# ---------------------------------------------------------------------------------------

@jit
def _invert(K, l, target, pc, beta, guess):
    """Pressure at which face law ``l`` has Kirchhoff integral ``target`` (J units).

    Bracketing Newton on the monotone ``J(p)``; returns nan when ``target`` is below the
    law's range (a law without a leak floor is bounded below).
    """
    lo = -1.0
    ok = False
    for _ in range(200):
        if law_at(K, l, lo, pc, beta)[4] < target:
            ok = True
            break
        lo *= 4.0
    if not ok:
        return np.nan
    hi = max(abs(guess), 1.0)
    for _ in range(200):
        if law_at(K, l, hi, pc, beta)[4] > target:
            break
        hi *= 4.0
    p = guess if lo < guess < hi else 0.5 * (lo + hi)
    for _ in range(200):
        r = law_at(K, l, p, pc, beta)
        f = r[4] - target
        if f == 0.0:
            return p
        if f < 0.0:
            lo = p
        else:
            hi = p
        d = r[3] * K.law_alpha[l]
        pn = p - f / d if d > 0.0 else 0.5 * (lo + hi)
        if not (lo < pn < hi):
            pn = 0.5 * (lo + hi)
        if abs(pn - p) <= 4e-16 * abs(pn) or hi - lo <= 4e-16 * max(abs(lo), abs(hi)):
            return pn
        p = pn
    return p


@jit
def _march_d(K, pu, pv, pc, q, p_out, dm):
    """March a steady flux ``q`` through the column's faces from ``pu``.

    Fills the cell pressures ``p_out`` and returns the mismatch ``m`` at the far node in
    Kirchhoff units (decreasing in ``q``), with its derivatives with respect to
    ``(pu, q, pc, pv)`` in ``dm`` (chain rule along the faces). When a face cannot carry
    ``q`` (its law's potential is bounded below and the target falls beneath it), the
    rest is continued in potential space, ``m = target - sum q/kd - J(pv)``: still
    continuous and decreasing, with ``dm[1] = 0`` flagging that derivatives are void.
    """
    n = K.face_L.size
    p = pu
    dpu, dq, dpc = 1.0, 0.0, 0.0            # derivatives of the running pressure
    for f in range(n - 1):
        l = K.face_law[f]
        beta = K.face_beta[f]
        alpha = K.law_alpha[l]
        kd = K.law_k[l] / (alpha * K.face_d[f])
        r0 = law_at(K, l, p, pc, beta)
        target = r0[4] - q / kd
        p_new = _invert(K, l, target, pc, beta, p)
        g1 = law_at(K, l, p_new, pc, beta)[3] if np.isfinite(p_new) else 0.0
        if not (np.isfinite(p_new) and g1 > 0.0):
            rest = 0.0
            for g in range(f + 1, n):
                lg = K.face_law[g]
                rest += q * K.law_alpha[lg] * K.face_d[g] / K.law_k[lg]
            lN = K.face_law[n - 1]
            for k in range(f, n - 1):
                p_out[k] = -np.inf
            dm[0] = 0.0
            dm[1] = 0.0
            dm[2] = 0.0
            dm[3] = 0.0
            return target - rest - law_at(K, lN, pv, pc, K.face_beta[n - 1])[4]
        ratio = r0[3] / g1
        dpu = ratio * dpu
        dq = ratio * dq - 1.0 / (kd * alpha * g1)
        dpc = ratio * dpc + (beta / alpha) * (1.0 - ratio)
        p_out[f] = p_new
        p = p_new
    f = n - 1
    l = K.face_law[f]
    beta = K.face_beta[f]
    alpha = K.law_alpha[l]
    kd = K.law_k[l] / (alpha * K.face_d[f])
    a = law_at(K, l, p, pc, beta)
    b = law_at(K, l, pv, pc, beta)
    dm[0] = alpha * a[3] * dpu
    dm[1] = alpha * a[3] * dq - 1.0 / kd
    dm[2] = alpha * a[3] * dpc - beta * a[3] + beta * b[3]
    dm[3] = -alpha * b[3]
    return (a[4] - q / kd) - b[4]


@jit
def _march(K, pu, pv, pc, q, p_out):
    dm = np.zeros(4)
    return _march_d(K, pu, pv, pc, q, p_out, dm)


@jit
def _column_solve(K, pu, pv, pc, q0, qscale, p_out, out):
    """Steady flux of the column (bracketed Newton on the monotone mismatch) and its
    derivatives ``(q, dq/dpu, dq/dpv, dq/dpc)`` into ``out``. Returns 0 on success, 1 when
    no flux up to 4^300 times ``qscale`` brackets the root, 2 when the bracket does not
    close in 300 iterations, 3 when the march at zero flux is not finite."""
    K = as_struct(K)              # one reference per call of the march
    dm = np.zeros(4)
    m0 = _march_d(K, pu, pv, pc, 0.0, p_out, dm)
    if m0 == 0.0:
        out[0] = 0.0
        out[1] = -dm[0] / dm[1]
        out[2] = -dm[3] / dm[1]
        out[3] = -dm[2] / dm[1]
        return 0
    if not np.isfinite(m0):
        return 3                              # the march itself failed
    sign = 1.0 if m0 > 0 else -1.0
    lo = 0.0                                  # sign * m(lo) > 0
    hi = sign * max(qscale, 1e-300)           # sign * m(hi) <= 0
    bracketed = False
    for _ in range(300):
        m = _march_d(K, pu, pv, pc, hi, p_out, dm)
        if not (sign * m > 0):
            bracketed = True
            break
        lo = hi
        hi *= 4.0
    if not bracketed:
        return 1                              # no flux up to 4^300 x the scale
    q = q0 if (min(lo, hi) < q0 < max(lo, hi)) else 0.5 * (lo + hi)
    converged = False
    for _ in range(300):
        m = _march_d(K, pu, pv, pc, q, p_out, dm)
        if m == 0.0:
            lo = q
            hi = q
            converged = True
            break
        if sign * m > 0:
            lo = q
        else:
            hi = q
        qn = q - m / dm[1] if dm[1] < 0 else 0.5 * (lo + hi)
        if not (min(lo, hi) < qn < max(lo, hi)):
            qn = 0.5 * (lo + hi)
        if abs(hi - lo) <= 4e-16 * max(abs(lo), abs(hi)):
            converged = True
            break
        q = qn
    if not converged:
        return 2                              # the bracket did not close
    # finish on the side that carries the flux all the way (exact derivatives there)
    m = _march_d(K, pu, pv, pc, lo, p_out, dm)
    out[0] = lo
    if dm[1] < 0:
        out[1] = -dm[0] / dm[1]
        out[2] = -dm[3] / dm[1]
        out[3] = -dm[2] / dm[1]
    else:
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
    return 0


class ValveColumn:
    """Steady state of one channel with valves, discretised exactly as in a run.

    The channel is discretised alone (same cells, laws and valve couplings as in
    :func:`peelnet.discretise.discretise`); a steady flux is the same through every
    face, so the face equations are marched from the start node and the flux is found
    by bracketing the mismatch at the end node (it is monotone in the flux).
    """

    def __init__(self, net, channel, cells=64):
        from .discretise import discretise
        from .network import Network

        self.channel = channel
        d = net.edge(channel)
        u, v = net.ends(channel)
        sub = Network(viscosity=net.viscosity, contact_gap=net.contact_gap)
        sub.add_inlet("__u", pressure=0.0)
        sub.add_inlet("__v", pressure=0.0)
        valves = {k: dict(vd) for k, vd in net.valves.items() if vd["channel"] == channel}
        controls = sorted({vd["control"] for vd in valves.values()})
        if len(controls) != 1:
            raise NetworkError(f"channel {channel!r}: steady state supports one control node "
                               f"per channel, got {controls}")
        self.control = controls[0]
        sub.add_inlet("__ctl", pressure=0.0)
        sub.add_channel("__c", "__u", "__v", length=d["length"], radius=d["radius"],
                        compliance=d["compliance"], prewet=d["prewet"],
                        contact_gap=d["contact_gap"], law=d.get("law", "full"))
        for k, (name, vd) in enumerate(valves.items()):
            add_valve(sub, f"__valve{k}", "__c", vd["span"], "__ctl", vd["coupling"],
                      vd["leak_gap"])
        self.system = discretise(sub, {"__c": cells} if not isinstance(cells, dict) else
                                 {"__c": cells.get(channel, cells.get("default", 64))})
        self.law = net.law(channel)
        self.K = self.system.kern
        self.n = self.system.n_cells
        self._p = np.zeros(self.n)
        self._q = 0.0
        # slots of u, v, ctl in the sub-system's P vector are prescribed pressures
        self.length = d["length"]

    def _solve(self, pu, pv, pc):
        # flux scale of the open channel: (Phi(pu) - Phi(pv)) / L
        ph = self.law.potential(np.array([pu, pv]))
        qscale = max(abs(ph[0] - ph[1]) / self.length, 1e-300)
        out = np.zeros(4)
        status = _column_solve(self.K, float(pu), float(pv), float(pc), self._q, qscale,
                               self._p, out)
        if status != 0:
            from .errors import SolverError

            why = {1: "no flux brackets the end pressure", 2: "the flux bracket did not "
                   "close", 3: "the pressures along the column are not finite"}[status]
            raise SolverError(f"channel {self.channel!r}: no steady flux through its valves "
                              f"at p = ({pu:g}, {pv:g}) Pa, control {pc:g} Pa ({why})")
        self._q = out[0]
        return out

    def _solve_q(self, pu, pv, pc):
        return float(self._solve(pu, pv, pc)[0])

    def flux(self, pu, pv, pc):
        """``(q, dq/dpu, dq/dpv, dq/dpc)`` of the steady column (exact derivatives)."""
        return tuple(float(x) for x in self._solve(pu, pv, pc))

    def profile(self, pu, pv, pc):
        """Cell centres (m from the start), steady cell pressures (Pa) and areas (m^2)."""
        from .kernels import cell_areas, kern_record

        q = self._solve_q(pu, pv, pc)
        _march(self.K, pu, pv, pc, q, self._p)
        sysm = self.system
        P = np.concatenate([self._p, [pu, pv, pc]])   # prescribed slots: u, v, ctl
        A = np.zeros(self.n)
        cell_areas(kern_record(sysm), P, A)
        return sysm.z.copy(), self._p.copy(), A


def steady_columns(net, cells=64) -> dict:
    """``{channel: ValveColumn}`` for every channel that carries a valve."""
    chans = sorted({v["channel"] for v in net.valves.values()}, key=net.edges.index)
    return {ch: ValveColumn(net, ch, cells) for ch in chans}


# ---------------------------------------------------------------------------------------
# calibration
# ---------------------------------------------------------------------------------------

def fit_valve(valve_pressures, flows, *, line_pressure, length, radius, compliance,
              span=(0.4, 0.6), outlet_pressure=0.0, viscosity=1e-3, prewet=0.0,
              leak_gap=DEFAULT_LEAK_GAP, fit_width=False, coupling0=0.5, cells=64):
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

    from .network import Network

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
