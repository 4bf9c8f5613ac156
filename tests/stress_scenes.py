"""Stress scenes shared by ``tests/test_stress.py`` (short) and ``benchmarks/stress.py``
(longer variants and the outcome table). Each builder returns ``(network, run kwargs,
checks)``; :func:`run_and_check` runs it and measures what the stress suite promises:
finite numbers, no negative gap area, the discrete maximum principle where it applies,
exact mass balance."""

from __future__ import annotations

import math
import time

import numpy as np

import peelnet as pn

L, R, A, MU = 20e-3, 0.25e-3, 2.11e-12, 1e-3


def _channel_net(pressure, prewet=0.0, sealed=True, length=L, radius=R, compliance=A):
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=pressure)
    if sealed:
        net.add_junction("end")
    else:
        net.add_outlet("end")
    net.add_channel("c", "in", "end", length=length, radius=radius, compliance=compliance,
                    prewet=prewet)
    return net


def dry_step(p):
    """A dry channel (prewet 0) hit by a sudden step of ``p``."""
    t_end = 0.05 * (30e3 / p) ** 3          # same front travel (diffusivity ~ p^3)
    return _channel_net(p), dict(t_end=min(t_end, 1e6), cells=48), dict(dmp=(0.0, p))


def dry_ramp():
    """1 Pa -> 1 MPa over 10 ms into a dry channel."""
    sched = pn.Piecewise([0.0, 1e-2], [1.0, 1e6], "linear")
    return _channel_net(sched), dict(t_end=2e-2, cells=48), dict(dmp=(0.0, 1e6))


def drain(p_after):
    """Fill at 30 kPa, then drop the inlet to ``p_after`` (0 or suction): the gap drains
    toward contact and never below."""
    sched = pn.Piecewise([0.0, 0.2, 0.2 + 1e-6], [30e3, 30e3, p_after], "linear")
    return _channel_net(sched), dict(t_end=1.0, cells=48), dict(dmp=(min(0.0, p_after), 30e3))


def stiff_manifold():
    """Manifold conductance 1e8 times a channel's (the steady-state one), in series."""
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=30e3)
    net.add_junction("j")
    net.add_outlet("out")
    net.add_channel("c", "in", "j", length=L, radius=R, compliance=A)
    g_ch = pn.steady(_channel_net(30e3, sealed=False)).flow("c") / 30e3
    # pi R^4 / (8 mu l) = 1e8 g_ch
    rm = 1e-3
    lm = math.pi * rm**4 / (8 * MU * 1e8 * g_ch)
    net.add_manifold("m", "j", "out", length=lm, radius=rm)
    return net, dict(t_end=0.3, cells=32), dict(dmp=(0.0, 30e3))


def mixed_scales():
    """Channels of 1 um and 1 m in one network; cells from ~1e-8 m to ~1e-2 m."""
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=30e3)
    net.add_junction("j")
    net.add_outlet("out")
    net.add_channel("short", "in", "j", length=1e-6, radius=R, compliance=A)
    net.add_channel("long", "j", "out", length=1.0, radius=R, compliance=A)
    return net, dict(t_end=1.0, cells={"short": 100, "long": 64}), dict(dmp=(0.0, 30e3))


def huge_dt_max():
    net = _channel_net(30e3)
    return net, dict(t_end=0.2, cells=32, dt_max=0.2), dict(dmp=(0.0, 30e3))


def tight_rtol():
    net = _channel_net(30e3)
    return net, dict(t_end=0.02, cells=32, rtol=1e-10), dict(dmp=(0.0, 30e3))


def thick_gap():
    """Pressure high enough that the gap is comparable to the core radius."""
    p = 0.3 * R * 2 * math.pi * R / A          # gap ~ a p / (2 pi r) ~ 0.3 r
    return _channel_net(p, prewet=1e-9), dict(t_end=2e-4, cells=48), dict(dmp=(0.0, p))


def tiny_u():
    """u = s - 1 near 1e-12: a 1e-16 m prewet gap and 1e-3 Pa of pressure."""
    net = _channel_net(1e-3, prewet=1e-16, sealed=False)
    return net, dict(t_end=1.0, cells=16), dict(dmp=(0.0, 1e-3))


def _valve_net(control):
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("ctl", pressure=control)
    net.add_channel("c", "in", "out", length=L, radius=R, compliance=A, prewet=2e-6)
    net.add_valve("v", channel="c", span=(0.4, 0.6), control="ctl", coupling=0.5)
    return net


def valve_slam(slams=10, cells=48):
    """A valve slammed shut and reopened ``slams`` times (control steps 0 <-> 10x the
    closing pressure every 20 ms)."""
    times, vals = [0.0], [0.0]
    for k in range(slams):
        t0 = 0.02 + 0.02 * k
        times += [t0, t0 + 1e-6]
        vals += [vals[-1], 600e3 if k % 2 == 0 else 0.0]
    sched = pn.Piecewise(times, vals, "linear")
    return _valve_net(sched), dict(t_end=0.02 * slams + 0.05, cells=cells,
                                   initial="steady"), dict()


def valve_closed_at_start():
    return _valve_net(600e3), dict(t_end=0.1, cells=48, initial="steady"), dict()


def all_valves_closed():
    """Two parallel channels, both valved shut: no open path from inlet to outlet."""
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("ctl", pressure=600e3)
    for k in range(2):
        net.add_channel(f"c{k}", "in", "out", length=L, radius=R, compliance=A, prewet=2e-6)
        net.add_valve(f"v{k}", channel=f"c{k}", span=(0.4, 0.6), control="ctl", coupling=0.5)
    return net, dict(t_end=0.1, cells=32, initial="steady"), dict()


def pump_dead_end():
    """A flow inlet into a sealed dry channel: the pressure grows without bound (the
    front reaches the end at ~1.1 s; the run stops at 30 kPa-ish times 3)."""
    net = pn.Network(viscosity=MU)
    net.add_inlet("pump", flow=1e-9)
    net.add_junction("end")
    net.add_channel("c", "pump", "end", length=L, radius=R, compliance=A)
    return net, dict(t_end=3.0, cells=16), dict()


def long_run(steps):
    """A small network stepped ``steps`` times with a fixed step (mass drift)."""
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=pn.Piecewise([0.0, 1.0], [30e3, 5e3], "linear"))
    net.add_junction("j")
    net.add_outlet("out")
    net.add_channel("a", "in", "j", length=L, radius=R, compliance=A, prewet=1e-6)
    net.add_channel("b", "j", "out", length=L, radius=R, compliance=A, prewet=1e-6)
    dt = 1.0 / steps
    return net, dict(t_end=1.0, cells=8, fixed_step=dt, save_at=np.linspace(0, 1, 11),
                     fields=True, method="bdf2"), dict(dmp=(0.0, 30e3))


SCENES = {
    "dry step 1 Pa": lambda: dry_step(1.0),
    "dry step 1 MPa": lambda: dry_step(1e6),
    "dry ramp 1 Pa -> 1 MPa": dry_ramp,
    "drain to 0": lambda: drain(0.0),
    "drain to suction -20 kPa": lambda: drain(-20e3),
    "manifold 1e8 x channel": stiff_manifold,
    "channels 1 um and 1 m": mixed_scales,
    "dt_max = whole run": huge_dt_max,
    "rtol 1e-10": tight_rtol,
    "gap ~ 0.3 core radius": thick_gap,
    "u ~ 1e-12": tiny_u,
    "valve slammed 10x": valve_slam,
    "valve closed at t=0": valve_closed_at_start,
    "all valves closed": all_valves_closed,
}


def run_and_check(net, kw, checks, method="bdf"):
    """Run a scene; returns (result or None, outcome dict)."""
    kw = dict(kw)
    t_end = kw.pop("t_end")
    kw.setdefault("method", method)
    kw.setdefault("fields", True)
    t0 = time.perf_counter()
    try:
        res = pn.simulate(net, t_end, **kw)
    except pn.SolverError as exc:
        return exc.result, dict(outcome="SolverError", message=str(exc)[:200],
                                wall=time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    arrays = [res.node_p, res.edge_q, res.vol, res.bvol]
    if res.p_cells is not None:
        arrays += [res.p_cells, res.a_cells]
    finite = all(np.all(np.isfinite(a)) for a in arrays)
    min_area = float(np.min(res.a_cells)) if res.a_cells is not None else math.nan
    out = dict(outcome="ok" if finite else "NON-FINITE", wall=wall,
               mass_balance=res.mass_balance_error(), min_area=min_area,
               steps=res.stats["steps"], rejected=res.stats["rejected"])
    if "dmp" in checks and res.p_cells is not None:
        lo, hi = checks["dmp"]
        span = hi - lo
        out["dmp_violation"] = float(max(lo - res.p_cells.min(), res.p_cells.max() - hi,
                                         0.0) / span)
    return res, out
