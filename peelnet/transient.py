"""``simulate``: the front door of transient runs, and the :class:`Stepper` it drives.

``simulate(net, t_end, ...)`` discretises the network, builds the initial state, runs
the compiled loop (:func:`peelnet.stepper.advance`) save time by save time, and
collects a :class:`~peelnet.results.Result`. The :class:`Stepper` can also be driven by
hand (``init`` then ``advance_to``). Options, work arrays and loop state live apart:
``fo``/``io`` (options), :class:`~peelnet.stepper.Work` (buffers) and
``st``/``ist``/history (state).
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from . import stepper as S
from .discretise import System, breakpoints, discretise, schedule_tables
from .errors import NetworkError, SolverError
from .kernels import assemble, cell_areas, face_fluxes
from .linalg import make_plan_for, make_work as make_lin_work
from .results import EventTable, Recorder, Result
from .schedules import Function

__all__ = ["simulate", "Stepper", "Options"]


@dataclass(frozen=True)
class Options:
    """Step-control options (all have working defaults).

    Attributes
    ----------
    method : {"bdf", "bdf2", "euler"}
        Time integrator. ``"bdf"`` (default): variable-step, variable-order BDF (orders
        1-5 chosen each step from the local error estimates of the neighbouring orders,
        as in DASSL and CVODE) on the actual past times; the least work for a given error
        on every benchmark here. ``"bdf2"``: order 2, L-stable. ``"euler"``: implicit
        Euler, L-stable and the only one that keeps the discrete maximum principle.
        BDF3-5 are A(alpha)-stable (86, 73, 51 degrees), enough for the real spectrum of
        the peeling diffusion operator.
    rtol, atol : float
        Local error tolerances; ``atol`` in Pa (default ``rtol * pressure scale``).
    dt_max, dt_min, first_step : float
        Step bounds (s); ``first_step`` also caps the step after a boundary jump.
    jacobian : {"fresh", "reuse"}
        Full Newton (new Jacobian every iteration), or simplified Newton that keeps the
        Jacobian and its factors across iterations and steps until convergence slows.
    newton_tol : float
        Newton stops when the estimated remaining error is below this fraction of the
        local error tolerance.
    mass_tol : float
        ...and the step's global mass defect is below this fraction of the stored volume.
    max_newton : int
        Newton iterations per step attempt (12: the first step from dry into arrays of
        3000 or more channels needs 9-12, with the far channels' first cells converging
        slowly; 8 made those runs fail at t = 0).
    wet_fraction : float
        A cell is wet above ``wet_fraction * pressure scale`` (fronts and events).
    flush : float
        Pressures below ``flush * pressure scale`` in magnitude are set to zero (keeps
        subnormal floats out of an exponentially thin far tail).
    steps_per_call : int
        Steps between returns to Python (progress bar, budgets, Ctrl-C).
    fixed_step : float, optional
        Take steps of this size with no error control (convergence studies); steps
        still land on breakpoints and save times.
    active_set : bool
        Leave dry cells ahead of a front (zero pressure, no pre-wet, dry neighbours) out
        of the Newton system until the front comes within ``buffer_cells`` of them. A
        step whose solution reaches the edge of the set (above ``wet_fraction`` of the
        pressure scale) is redone on a wider set, so results equal those of the full
        system to solver tolerance (``tests/test_active_set.py``).
    buffer_cells : int
        Dry cells kept active beyond the last wet cell.
    """

    method: str = "bdf"
    rtol: float = 1e-4
    atol: float | None = None
    dt_max: float = math.inf
    dt_min: float = 0.0
    first_step: float | None = None
    jacobian: str = "fresh"
    newton_tol: float = 0.01
    mass_tol: float = 1e-12
    max_newton: int = 12
    wet_fraction: float = 1e-6
    flush: float = 1e-30
    steps_per_call: int = 2000
    fixed_step: float | None = None
    active_set: bool = True
    buffer_cells: int = 2

    def check(self):
        if self.method not in S.METHODS:
            raise ValueError(f"method must be one of {sorted(S.METHODS)}, got {self.method!r}")
        if self.jacobian not in ("fresh", "reuse"):
            raise ValueError(f"jacobian must be 'fresh' or 'reuse', got {self.jacobian!r}")
        for name in ("rtol", "newton_tol", "mass_tol", "wet_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if self.atol is not None and not (math.isfinite(self.atol) and self.atol > 0):
            raise ValueError(f"atol must be a positive finite number of Pa, got {self.atol!r}")
        if not self.dt_max > 0:
            raise ValueError(f"dt_max must be > 0, got {self.dt_max!r}")
        if not (isinstance(self.buffer_cells, int) and self.buffer_cells >= 1):
            raise ValueError(f"buffer_cells must be an integer >= 1, got {self.buffer_cells!r}")
        if self.first_step is not None and not self.first_step > 0:
            raise ValueError(f"first_step must be > 0, got {self.first_step!r}")
        if self.fixed_step is not None and not (math.isfinite(self.fixed_step)
                                                and self.fixed_step > 0):
            raise ValueError(f"fixed_step must be a positive time, got {self.fixed_step!r}")
        return self


def _valve_monitor(system):
    vals = system.extra.get("valves", [])
    K = system.kern
    arr = lambda key, dt=float: np.array([v[key] for v in vals], dtype=dt)  # noqa: E731
    laws = [v["law"] for v in vals]
    return dict(v_cell=arr("cell", np.int64), v_ctrl=arr("ctrl", np.int64), v_beta=arr("beta"),
                v_U0=np.array([K.law_U0[l] for l in laws], dtype=float),
                v_alpha=np.array([K.law_alpha[l] for l in laws], dtype=float),
                v_Uc=np.array([K.law_Uc[l] for l in laws], dtype=float),
                v_Ul=np.array([K.law_Ul[l] for l in laws], dtype=float),
                v_close=arr("closed_at"), v_open=arr("opened_at"),
                v_state=np.zeros(len(vals), np.int64), v_prev=np.zeros(len(vals)))


class Stepper:
    """Drives :func:`peelnet.stepper.advance` on one :class:`System`.

    Parameters
    ----------
    system : System
    options : Options
    p_scale : float
        Pressure scale (Pa) for default tolerances, wet threshold and flushing.
    t_end : float
        Planned end time (s): sets the first step when none is given.
    """

    def __init__(self, system: System, options: Options, p_scale: float, t_end: float):
        self.system = system
        self.options = options.check()
        self.p_scale = p_scale
        sysm = system
        self.plan = make_plan_for(sysm)
        self.lin = make_lin_work(self.plan)
        offs, times, left, right, is_fun = schedule_tables(sysm)
        self._funs = [(b, sysm.schedules[nm]) for b, nm in enumerate(sysm.boundaries)
                      if isinstance(sysm.schedules[nm], Function)]
        self.work = S.make_work(sysm, sysm.n_bnd)
        bps = breakpoints(sysm, -math.inf, math.inf)
        jump = np.array([any(self._jumps(s, b) for s in sysm.schedules.values())
                         for b in bps], dtype=np.bool_)
        self.sched = S.Sched(offs=offs, times=times, left=left, right=right, is_fun=is_fun,
                             n_dir=len(sysm.dirichlet), bps=bps, bp_jump=jump)
        n_p, nc, nb = sysm.n_p, sysm.n_cells, sysm.n_bnd
        self.hist = S.Hist(Y=np.zeros((S.N_HIST, n_p)), Tn=np.zeros(S.N_HIST),
                           Vh=np.zeros((S.N_HIST - 1, nc)), Bh=np.zeros((S.N_HIST - 1, nb)))
        n_ch = len(sysm.channels)
        co = sysm.cell_offset
        self.mon = S.Mon(
            ch_off=co.copy(), z_end=np.array([sysm.network.edge(c)["length"]
                                              for c in sysm.channels], dtype=float),
            w_first=np.array([sysm.w[co[c]] for c in range(n_ch)], dtype=float),
            w_last=np.array([sysm.w[co[c + 1] - 1] for c in range(n_ch)], dtype=float),
            cell_z=sysm.z.copy(), k_s=np.zeros(n_ch, np.int64), k_e=np.zeros(n_ch, np.int64),
            f_s=np.zeros(n_ch), f_e=np.zeros(n_ch), done_s=np.zeros(n_ch, np.int64),
            done_e=np.zeros(n_ch, np.int64),
            ev_t=np.zeros(max(16, 4 * n_ch + 8 * len(sysm.network.valves))),
            ev_kind=np.zeros(max(16, 4 * n_ch + 8 * len(sysm.network.valves)), np.int64),
            ev_elem=np.zeros(max(16, 4 * n_ch + 8 * len(sysm.network.valves)), np.int64),
            **_valve_monitor(sysm))
        o = self.options
        rtol = float(o.rtol)
        atol = float(o.atol) if o.atol is not None else rtol * p_scale
        first = o.first_step if o.first_step is not None else \
            (1e-6 * t_end if math.isfinite(t_end) and t_end > 0 else 1e-9)
        fo = np.zeros(S.N_FO)
        fo[S.RTOL], fo[S.ATOL] = rtol, atol
        fo[S.DT_MAX], fo[S.DT_MIN] = o.dt_max, o.dt_min
        # safety 0.8: fewest rejections for the least work on the single channel and the
        # 120-channel array (benchmarks/array.py, single_channel.py; 0.7-0.9 measured)
        fo[S.SAFETY], fo[S.FAC_MAX], fo[S.FAC_MIN] = 0.8, 5.0, 0.2
        fo[S.KAPPA], fo[S.MASS_TOL] = o.newton_tol, o.mass_tol
        fo[S.FLUSH] = o.flush * p_scale
        fo[S.H_RESTART] = first
        fo[S.P_WET] = o.wet_fraction * p_scale
        if o.fixed_step is not None:
            fo[S.FIXED] = o.fixed_step
            first = o.fixed_step
            fo[S.H_RESTART] = o.fixed_step
        io = np.zeros(S.N_IO, np.int64)
        io[S.METHOD] = S.METHODS[o.method]
        io[S.MAXIT] = o.max_newton
        io[S.REUSE] = 1 if o.jacobian == "reuse" else 0
        io[S.MAX_STEPS] = o.steps_per_call
        io[S.N_CH_MON] = n_ch
        io[S.ACTIVE] = 1 if o.active_set else 0
        io[S.BUFFER] = o.buffer_cells
        self.fo, self.io = fo, io
        from .linalg import full_active

        self.act = full_active(sysm.cell_offset, len(sysm.free_nodes), sysm.n_faces)
        self.st = np.zeros(S.N_ST)
        self.ist = np.zeros(S.N_IST, np.int64)
        self.st[S.ATOL_EFF] = atol
        self.st[S.H] = first
        self.st[S.FUN_T] = math.nan
        self.compile_time = 0.0
        self.solve_time = 0.0
        self._adaptive = True
        self.events_raw: list = []

    @staticmethod
    def _jumps(s, b):
        if isinstance(s, Function):
            return False
        k = np.flatnonzero(np.asarray(s.times) == b)
        return bool(k.size and s.left[k[0]] != s.right[k[0]])

    # -- state --------------------------------------------------------------------------
    def init(self, y0: np.ndarray, t0: float = 0.0) -> None:
        """Start from pressures ``y0`` (length ``n_p``) at time ``t0``."""
        sysm = self.system
        y0 = np.asarray(y0, dtype=float)
        if y0.shape != (sysm.n_p,):
            raise ValueError(f"initial state must have {sysm.n_p} values, got {y0.shape}")
        if not np.all(np.isfinite(y0)):
            raise ValueError("initial state has non-finite values")
        H = self.hist
        H.Y[:] = y0
        H.Tn[:] = t0
        self.st[S.T] = t0
        self.ist[S.NHIST] = 1
        self.ist[S.KORD] = 1
        self.ist[S.NSAME] = 0
        # stored volumes exactly as the kernel computes them (so a state at rest has a
        # residual of exactly zero)
        W = self.work
        W.P[:] = self.pressures_ext(y0, t0)
        W.q[:] = sysm.bc_flows(t0)
        assemble(sysm.kern, W.P, W.q, False, W.F, W.dF, W.V, W.dV, W.bflux, W.cu, W.cG, W.cJ)
        H.Vh[:] = W.V
        H.Bh[:] = 0.0
        # front monitors: channels wet everywhere (pre-wet) have no front to follow
        pwet = self.fo[S.P_WET]
        M = self.mon
        P0 = W.P
        for k in range(M.v_cell.size):
            c = S.valve_closure(P0[M.v_cell[k]], P0[M.v_ctrl[k]], M.v_U0[k], M.v_alpha[k],
                                M.v_beta[k], M.v_Uc[k], M.v_Ul[k])
            M.v_prev[k] = c
            M.v_state[k] = 1 if c >= M.v_close[k] else 0
        for c in range(len(sysm.channels)):
            o, e = sysm.cell_offset[c], sysm.cell_offset[c + 1]
            wet = y0[o:e] > pwet
            if wet.any():
                M.done_s[c] = M.done_e[c] = 1   # not dry at the start: no arrival to report
        self._compile()

    def pressures_ext(self, y, t):
        """Extended pressure vector (unknowns, then prescribed pressures at ``t``)."""
        sysm = self.system
        return np.concatenate([np.asarray(y[:sysm.n_p], float), sysm.bc_pressures(t)])

    @property
    def t(self) -> float:
        return float(self.st[S.T])

    @property
    def y(self) -> np.ndarray:
        return self.hist.Y[0]

    @property
    def boundary_volumes(self) -> np.ndarray:
        return self.hist.Bh[0]

    def _compile(self):
        if S.advance.signatures:
            return
        t0 = _time.perf_counter()
        self._call(self.t)
        self.compile_time = _time.perf_counter() - t0

    def _call(self, t_stop):
        return S.advance(self.system.kern, self.plan, self.lin, self.sched, self.work,
                         self.hist, self.mon, self.act, self.fo, self.io, self.st, self.ist,
                         float(t_stop))

    def advance_to(self, t_stop: float, on_budget=None) -> int:
        """Advance to ``t_stop``; returns the final status code (``stepper.DONE`` = 0).

        ``on_budget(stepper)`` is called every ``steps_per_call`` steps (progress bars,
        wall-time budgets); returning ``False`` stops the run with status ``BUDGET``.
        """
        while True:
            t0 = _time.perf_counter()
            status = self._call(t_stop)
            dt = _time.perf_counter() - t0
            self.solve_time += dt
            if status == S.BUDGET and self._adaptive:
                # keep each compiled call near 0.25 s, so Ctrl-C and progress stay prompt
                done = max(int(self.ist[S.CALL_STEPS]), 1)
                want = int(done * 0.25 / max(dt, 1e-6))
                self.io[S.MAX_STEPS] = int(min(max(want, 16), 200000))
            if status == S.NEED_BC:
                tr = float(self.st[S.T_REQ])
                for b, fun in self._funs:
                    self.work.funvals[b] = fun.evaluate(tr)
                self.st[S.FUN_T] = tr
                continue
            if status == S.EVENTS_FULL:
                self._drain_events()
                continue
            self._drain_events()
            if status == S.BUDGET:
                if on_budget is not None and on_budget(self) is False:
                    return status
                continue
            return status

    def _drain_events(self):
        n = int(self.ist[S.NEV])
        M = self.mon
        for k in range(n):
            self.events_raw.append((float(M.ev_t[k]), int(M.ev_kind[k]), int(M.ev_elem[k])))
        self.ist[S.NEV] = 0

    def stats(self) -> dict:
        i = self.ist
        return {"steps": int(i[S.STEPS]), "rejected": int(i[S.REJECTED]),
                "newton_iterations": int(i[S.NEWTON]), "jacobians": int(i[S.NJAC]),
                "factorisations": int(i[S.NFAC]), "residuals": int(i[S.NRES]),
                "newton_failures": int(i[S.NFAIL]), "compile_time": self.compile_time,
                "active_set_retries": int(i[S.NBREACH]),
                "steps_by_order": [int(v) for v in i[S.NORD:S.NORD + 5]],
                "solve_time": self.solve_time,
                "cells": self.system.n_cells, "unknowns": self.system.n_p,
                "method": self.options.method, "jacobian": self.options.jacobian,
                "rtol": float(self.fo[S.RTOL]), "atol": float(self.fo[S.ATOL])}

    def events(self) -> EventTable:
        sysm = self.system
        valves = sysm.extra.get("valves", [])
        rows = []
        for t, kind, c in self.events_raw:
            if kind in (S.EV_VALVE_CLOSED, S.EV_VALVE_OPENED):
                v = valves[c]
                rows.append((t, "valve_closed" if kind == S.EV_VALVE_CLOSED else
                             "valve_opened", v["name"], v["control"]))
                continue
            ch = sysm.channels[c]
            u, v = sysm.network.ends(ch)
            rows.append((t, "front_reached", v if kind == 0 else u, ch))
        return EventTable(rows)

    # -- diagnostics ------------------------------------------------------------------
    def describe_unknown(self, i: int) -> str:
        """Human-readable location of pressure unknown ``i``."""
        sysm = self.system
        if i < sysm.n_cells:
            c = int(np.searchsorted(sysm.cell_offset, i, side="right") - 1)
            return f"channel {sysm.channels[c]!r} at z = {sysm.z[i]:.4g} m"
        return f"node {sysm.free_nodes[i - sysm.n_cells]!r}"


def initial_state(system: System, initial, t0: float = 0.0, cells=64) -> np.ndarray:
    """Pressure unknowns for ``initial`` = "dry", "steady" or an array."""
    if isinstance(initial, str):
        if initial == "dry":
            return np.zeros(system.n_p)
        if initial == "steady":
            from .steady_state import steady

            sol = steady(system.network, t0, cells=cells)
            y = np.zeros(system.n_p)
            for c, ch in enumerate(system.channels):
                sl = system.cells_of(ch)
                if sol._profiles and ch in sol._profiles:
                    y[sl] = sol._profiles[ch][1]      # the column's own cells (valves)
                else:
                    y[sl] = sol.profile(ch, system.z[sl])
            for j, n in enumerate(system.free_nodes):
                y[system.n_cells + j] = sol.pressure(n)
            return y
        raise ValueError(f"initial must be 'dry', 'steady' or an array, got {initial!r}")
    y = np.asarray(initial, dtype=float)
    if y.shape != (system.n_p,):
        raise ValueError(f"initial array must have {system.n_p} values (cells then free "
                         f"nodes), got shape {y.shape}")
    return y


def result_meta(system: System, stored: list, p_wet: float) -> dict:
    net = system.network
    channels = {}
    off = 0
    for c, ch in enumerate(system.channels):
        d = net.edge(ch)
        u, v = net.ends(ch)
        n = int(system.cell_offset[c + 1] - system.cell_offset[c])
        keep = ch in stored
        channels[ch] = dict(offset=int(system.cell_offset[c]), n=n, length=d["length"],
                            radius=d["radius"], u=u, v=v, stored=keep,
                            store_offset=off if keep else -1)
        off += n if keep else 0
    nodes = {n: dict(index=k, kind=net.node(n)["kind"], pos=net.node(n).get("pos"))
             for k, n in enumerate(net.nodes)}
    edges = {e: dict(index=k, kind=net.edge(e)["kind"], u=net.ends(e)[0], v=net.ends(e)[1])
             for k, e in enumerate(net.edges)}
    valves = {v["name"]: {k: v[k] for k in ("channel", "local_cell", "chi", "coupling",
                                             "control", "A0", "a", "A_leak", "A_contact")}
              for v in system.extra.get("valves", [])}
    for k, name in enumerate(valves):
        valves[name]["index"] = k
    return dict(channels=channels, nodes=nodes, edges=edges, boundaries=system.boundaries,
                z=system.z, w=system.w, p_wet=p_wet, n_stored_cells=off,
                viscosity=net.viscosity, valves=valves)


class _Snapshot:
    """Computes the saved quantities of one state (fields, node pressures, flows)."""

    def __init__(self, system: System, stored: list):
        self.s = system
        net = system.network
        self.slots = np.array([system.node_slot[n] for n in net.nodes], dtype=np.int64)
        first, last = [], []
        for e in net.edges:
            f0, f1 = system.edge_faces[e]
            u, v = net.ends(e)
            kind = net.edge(e)["kind"]
            first.append(-1 if (kind == "channel" and u in system.sealed) else f0)
            last.append(-1 if (kind == "channel" and v in system.sealed) else f1)
        self.first = np.array(first, dtype=np.int64)
        self.last = np.array(last, dtype=np.int64)
        self.store_idx = np.concatenate(
            [np.arange(system.cell_offset[c], system.cell_offset[c + 1])
             for c, ch in enumerate(system.channels) if ch in stored] or [np.zeros(0, int)])
        self.fq = np.zeros(system.n_faces)
        self.A = np.zeros(system.n_cells)
        vals = system.extra.get("valves", [])
        self.v_cell = np.array([v["cell"] for v in vals], dtype=np.int64)
        self.v_ctrl = np.array([v["ctrl"] for v in vals], dtype=np.int64)

    def __call__(self, P):
        s = self.s
        cell_areas(s.kern, P, self.A)
        face_fluxes(s.kern, P, self.fq)
        q = np.zeros((self.first.size, 2))
        m0, m1 = self.first >= 0, self.last >= 0
        q[m0, 0] = self.fq[self.first[m0]]
        q[m1, 1] = self.fq[self.last[m1]]
        vol = float(np.dot(self.A, s.w))
        valves = np.stack([P[self.v_cell], self.A[self.v_cell], P[self.v_ctrl]], axis=1) \
            if self.v_cell.size else np.zeros((0, 3))
        return (P[self.store_idx], self.A[self.store_idx], P[self.slots], q, vol, valves)


def _default_save_times(t0, t_end, n=101):
    return np.linspace(t0, t_end, n)


def simulate(net, t_end, *, cells=64, rtol=1e-4, atol=None, method="bdf", initial="dry",
             save_at=None, fields=True, out=None, progress=False, wall_time=None,
             max_steps=None, options: Options | None = None, scene_text=None,
             beam_samples: int = 1000, **option_overrides) -> Result:
    """Simulate the network from ``t = 0`` to ``t_end``.

    Parameters
    ----------
    net : Network
    t_end : float or quantity
        End time (s).
    cells : int or dict
        Cells per channel (see :func:`peelnet.discretise.discretise`).
    rtol, atol : float
        Local error tolerances (``atol`` in Pa; default ``rtol`` times the largest
        prescribed pressure).
    method : {"bdf", "bdf2", "euler"}
        Time integrator (see :class:`Options`; variable-order BDF by default).
    initial : {"dry", "steady"} or array
        Zero pressure everywhere, the steady state of the ``t = 0`` boundary values, or
        explicit pressure unknowns.
    save_at : array, optional
        Times to save; default 101 equally spaced times. 0 and ``t_end`` always saved.
        The stepper lands on each one (no interpolation), so saved states are solver
        states and mass balance holds at every saved time.
    fields : bool or list of str
        Store cell fields of all channels, none, or the listed ones.
    out : path, optional
        HDF5 file written as the run goes (readable after an interrupt or failure).
    progress : bool
        Show a tqdm progress bar.
    wall_time, max_steps : float, int, optional
        Stop cleanly (status ``"stopped"``) after this much wall time (s) or steps.
    beam_samples : int
        Networks with beams: the beams are advanced (exactly, see :mod:`peelnet.beam`)
        through at least this many equally spaced times besides the saved ones, with the
        channel pressures interpolated linearly in between.
    options : Options, optional
        Further step-control options; keyword arguments override its fields.

    Returns
    -------
    Result

    Raises
    ------
    SolverError
        The step size collapsed or the solution became non-finite; ``err.result`` holds
        everything saved before.
    """
    from .units import to_si

    t_end = to_si(t_end, "time", "t_end")
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive finite time, got {t_end!r}")
    base = options or Options()
    kw = dict(base.__dict__)
    kw.update(method=method, rtol=rtol, atol=atol)
    kw.update(option_overrides)
    if options is not None:   # explicit Options win over the front-door defaults
        for k in ("method", "rtol", "atol"):
            if k not in option_overrides and getattr(options, k) != getattr(Options(), k):
                kw[k] = getattr(options, k)
    opts = Options(**kw).check()

    t_setup0 = _time.perf_counter()
    system = discretise(net, cells)
    y0 = initial_state(system, initial, cells=cells)
    p_scale = max(net.pressure_scale(), float(np.max(np.abs(y0), initial=0.0)))
    if system.flows:
        try:
            from .steady_state import steady

            sol = steady(net, 0.0)
            p_scale = max(p_scale, max(abs(v) for v in sol.pressures.values()))
        except Exception:  # no steady state (e.g. a dead end fed by a pump): keep scale
            pass
    if p_scale <= 0:
        p_scale = 1.0

    if save_at is None:
        save = _default_save_times(0.0, t_end)
    else:
        save = np.asarray([to_si(x, "time", "save_at") for x in np.atleast_1d(save_at)],
                          dtype=float)
        if np.any(~np.isfinite(save)):
            raise ValueError("save_at: times must be finite")
        save = np.unique(np.concatenate([[0.0, t_end], save[(save > 0) & (save < t_end)]]))
    if fields is True:
        stored = list(system.channels)
    elif fields is False or fields is None:
        stored = []
    else:
        stored = list(fields)
        for ch in stored:
            system.channel_index(ch)

    stp = Stepper(system, opts, p_scale, t_end)
    t_wall0 = _time.perf_counter()
    stp.setup_time = t_wall0 - t_setup0
    stp.init(y0, 0.0)
    meta = result_meta(system, stored, float(stp.fo[S.P_WET]))
    beams = None
    targets = save
    if net.beams:
        from .beam import BeamRunner

        beams = BeamRunner(system)
        meta["beams"] = beams.meta()
        n_b = int(beam_samples)
        if n_b < 1:
            raise ValueError(f"beam_samples must be >= 1, got {beam_samples!r}")
        grid = np.linspace(0.0, t_end, n_b + 1)
        # beam times closer to a save time than a millionth of the spacing are that time
        near = np.abs(grid[:, None] - save[None, :]).min(axis=1) if save.size * grid.size \
            < 5e7 else np.full(grid.size, np.inf)
        targets = np.unique(np.concatenate([save, grid[near > 1e-6 * t_end / n_b]]))
    save_set = set(save.tolist())
    snap = _Snapshot(system, stored)
    rec = Recorder(meta, path=out, store_fields=bool(stored), scene_text=scene_text)

    def record(t):
        P = stp.pressures_ext(stp.y, t)
        p, a, nodep, q, vol, valves = snap(P)
        rec.append(t, p, a, nodep, q, stp.boundary_volumes.copy(), vol, valves,
                   beams.snapshot() if beams is not None else None)

    if beams is not None:
        beams.start(0.0, stp.pressures_ext(stp.y, 0.0))
    record(0.0)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=t_end, unit="s", unit_scale=True, desc="simulated time",
                   bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} s [{elapsed}<{remaining}, "
                              "{postfix}]")
    state = {"stopped": False, "last_t": 0.0, "t_wall_last": _time.perf_counter(),
             "steps_last": 0}

    def on_budget(s):
        if bar is not None:
            now = _time.perf_counter()
            steps = int(s.ist[S.STEPS])
            rate = (steps - state["steps_last"]) / max(now - state["t_wall_last"], 1e-9)
            bar.update(s.t - state["last_t"])
            bar.set_postfix_str(f"{rate:.0f} steps/s")
            state.update(last_t=s.t, t_wall_last=now, steps_last=steps)
        if wall_time is not None and _time.perf_counter() - t_wall0 > wall_time:
            state["stopped"] = True
            return False
        if max_steps is not None and s.ist[S.STEPS] >= max_steps:
            state["stopped"] = True
            return False
        return None

    if max_steps is not None:
        stp.io[S.MAX_STEPS] = max(1, min(int(stp.io[S.MAX_STEPS]), int(max_steps)))
        stp._adaptive = False
    status_text = "complete"
    try:
        for ts in targets[1:]:
            status = stp.advance_to(ts, on_budget)
            if status == S.BUDGET:
                status_text = "stopped"
                break
            if status != S.DONE:
                raise _Failure(status)
            if beams is not None:
                beams.advance(ts, stp.pressures_ext(stp.y, ts))
            if ts not in save_set:
                continue
            record(ts)
            if bar is not None:
                bar.update(ts - state["last_t"])
                state["last_t"] = ts
    except _Failure as fail:
        status_text = "failed"
        res = _finish(stp, rec, "failed", t_wall0)
        if bar is not None:
            bar.close()
        raise _solver_error(stp, fail.status, res) from None
    except KeyboardInterrupt as exc:
        res = _finish(stp, rec, "interrupted", t_wall0)
        if bar is not None:
            bar.close()
        exc.result = res
        raise
    except Exception:
        rec.close("failed")
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    return _finish(stp, rec, status_text, t_wall0)


class _Failure(Exception):
    def __init__(self, status):
        self.status = status


def _finish(stp: Stepper, rec: Recorder, status: str, t_wall0: float) -> Result:
    stats = stp.stats()
    stats["setup_time"] = getattr(stp, "setup_time", 0.0)
    stats["wall_time"] = _time.perf_counter() - t_wall0
    stats["run_time"] = stats["wall_time"] - stats["compile_time"]
    stats["t_reached"] = stp.t
    res = rec.result(status, stp.events(), stats)
    stats["mass_balance_error"] = res.mass_balance_error() if res.t.size else math.nan
    return rec.finish(status, stp.events(), stats)


def _solver_error(stp: Stepper, status: int, res: Result) -> SolverError:
    wk = stp.work
    scale = np.where(wk.scale > 0, wk.scale, 1.0)
    worst_i = int(np.argmax(np.abs(wk.err / scale))) if np.any(wk.err) else \
        int(np.argmax(np.abs(wk.R)))
    where = stp.describe_unknown(worst_i)
    h = float(stp.st[S.H])
    msg = (f"simulation failed at t = {stp.t:.6g} s: {S.STATUS_TEXT.get(status, status)}; "
           f"last step size {h:.3g} s, worst unknown {where}, last Newton increment "
           f"{stp.st[S.LAST_DX]:.3g} (error-norm units), largest residual "
           f"{float(np.max(np.abs(wk.R))) if wk.R.size else 0.0:.3g} m^3. The result up to t = "
           f"{res.t[-1] if res.t.size else 0:.6g} s is attached as .result. Try a smaller "
           f"first_step, a looser rtol, or method='euler'.")
    if int(stp.ist[S.FAIL_WHERE]) == 1 or stp.t == 0.0:
        hint = _singular_hint(stp.system.network)
        if hint:
            msg += " " + hint
    return SolverError(msg, result=res, time=stp.t, step=h, worst=where,
                       residual=float(np.max(np.abs(wk.R))) if wk.R.size else None)


def _singular_hint(net) -> str:
    """Explain a failed start: nodes tied together by manifolds that reach the rest of
    the network only through peeling channels. From dry, their common pressure is set
    by the channels' contact-floor conductance, ~1e-19 of a manifold's, which the node
    elimination loses to round-off (barely wet channels: Newton cannot start). A fix
    would eliminate each manifold cluster's common mode apart (summed rows, or
    GTH-style pivots that keep row excesses); not done yet."""
    import networkx as nx

    from .discretise import dead_end_manifolds

    g = net.graph
    dead, _ = dead_end_manifolds(g)
    edges = [(u, v, k, d) for u, v, k, d in g.edges(keys=True, data=True)
             if u not in dead and v not in dead]
    free = {n for n, d in g.nodes(data=True) if d["control"] != "pressure"} - set(dead)
    man = nx.Graph()
    man.add_nodes_from(free)
    man.add_edges_from((u, v) for u, v, _, d in edges
                       if d["kind"] == "manifold" and u in free and v in free)
    for comp in nx.connected_components(man):
        if len(comp) < 2:
            continue
        touching = [(k, d) for u, v, k, d in edges if (u in comp) != (v in comp)
                    or (u in comp and v in comp and d["kind"] == "channel")]
        if touching and all(d["kind"] == "channel" for _, d in touching):
            names = sorted(k for k, _ in touching)
            return (f"Likely cause (a known limitation): nodes "
                    f"{', '.join(map(repr, sorted(comp)))} are joined by manifolds and reach "
                    f"the rest only through peeling channels ({', '.join(map(repr, names[:6]))}"
                    f"{' ...' if len(names) > 6 else ''}), whose conductance at a dry or "
                    f"barely wet start is 1e-19..1e-12 of a manifold's: the node system is "
                    f"singular to round-off or Newton cannot start. Start from "
                    f"initial='steady' (the steady solver handles this network).")
    return ""
