"""Steady state of a channel with valves: the finite-volume column marched from the
inlet (a compiled shooting solve on the flow), used by :func:`peelnet.steady` for every
channel that carries a valve and by :func:`peelnet.calibrate.fit_valve`."""

from __future__ import annotations

import numpy as np

from ._jit import as_struct, jit
from .elements.valve import add_valve
from .errors import NetworkError
from .kernels import law_at

__all__ = ["ValveColumn", "steady_columns"]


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
