"""``simulate``: the front door of transient runs, and the :class:`Stepper` it drives.

``simulate(net, t_end, ...)`` discretises the network, builds the initial state, runs
the compiled loop (:func:`peelnet.stepper.advance`) and collects a
:class:`~peelnet.results.Result` from the interpolated outputs. The :class:`Stepper`
can also be driven by hand (``init`` then ``advance_to``). Options, work arrays and
loop state live apart: ``fo``/``io`` (options), :class:`~peelnet.stepper.Work`
(buffers), ``st``/``ist``/history (state) and ``cnt`` (statistics).
"""

from __future__ import annotations

import math
import os
import time as _time
from dataclasses import dataclass, fields as _dc_fields

import numpy as np

from . import stepper as S
from .discretise import System, breakpoints, check_memory, discretise, schedule_tables
from ._jit import call_kept, record
from .errors import SolverError
from .kernels import assemble, cell_areas, kern_record, snapshot_rows
from .linalg import check_threads, full_active, make_plan_for, make_work as make_lin_work
from .network import Network
from .results import EventTable, Recorder, Result
from .schedules import JUMP_FRACTION, Function

__all__ = ["simulate", "Stepper", "Options"]

FO, IO, ST, IST, CNT = S.FO, S.IO, S.ST, S.IST, S.CNT


#: points at which a step of a callable boundary value is sampled for jumps
JUMP_SAMPLES = 16


@dataclass(frozen=True)
class Options:
    """Step-control options (all have working defaults).

    Attributes
    ----------
    method : {"bdf", "bdf2", "euler"}
        Time integrator. ``"bdf"`` (default): variable-step, variable-order BDF (orders
        1-5 chosen each step from the local error estimates of the neighbouring orders,
        as in DASSL and CVODE) on the actual past times. ``"bdf2"``: order 2, L-stable.
        ``"euler"``: implicit Euler, L-stable and the only one that keeps the discrete
        maximum principle. BDF3-5 are A(alpha)-stable (86, 73, 51 degrees), enough for
        the real spectrum of the peeling diffusion operator.
    rtol, atol : float
        Local error tolerances; ``atol`` in Pa (default ``rtol`` times the pressure
        scale, which follows the largest pressure of the run so far). The error of a
        cell is measured on its stored volume (the conserved quantity; ``atol`` as the
        volume of ``atol`` pascals in the open area law), that of a node on its
        pressure. A cell squeezed to its contact floor, whose pressure the volume
        hardly fixes, then does not hold the step back.
    dt_max, dt_min, first_step : float
        Step bounds (s); ``first_step`` also caps the step after a boundary jump.
    jacobian : {"reuse", "fresh"}
        ``"reuse"`` (default): modified Newton -- the iteration matrix and its factors
        are kept across iterations and steps until ``h_b`` changes by more than
        ``dgmax``, ``msbp`` steps have passed, the active set changes or the iteration
        fails with it (as CVODE and IDA do). ``"fresh"``: a new matrix at every step.
    newton_tol : float
        Newton stops when the remaining error it would leave in the local error
        estimate is below this fraction of the tolerance (CVODE's 0.1 by default).
        Mass balance does not depend on it (volumes are booked from fluxes).
    max_newton : int
        Newton iterations per attempt with a fresh matrix (12: the first step from dry
        into arrays of 3000 or more channels needs 9-12); a kept matrix gets 4, the
        consistent start (at the start and after a jump) at least 60.
    dgmax, msbp : float, int
        Refresh the kept matrix when ``h_b`` changed by more than ``dgmax`` (relative)
        or after ``msbp`` steps.
    wet_fraction : float
        A cell is wet above ``wet_fraction * pressure scale`` (fronts and events).
    flush : float
        Pressures below ``flush * pressure scale`` in magnitude are set to zero (keeps
        subnormal floats out of an exponentially thin far tail).
    steps_per_call : int
        Steps between returns to Python (progress bar, budgets, Ctrl-C).
    fixed_step : float, optional
        Take steps of this size with no error control (convergence studies); steps
        still land on breakpoints.
    active_set : bool
        Leave dry cells ahead of a front (zero pressure, no pre-wet, dry neighbours) out
        of the Newton system until the front comes within ``buffer_cells`` of them. A
        step whose solution reaches the edge of the set (above ``wet_fraction`` of the
        pressure scale) is redone on a wider set (after four tries on the full set).
    buffer_cells : int
        Dry cells kept active beyond the last wet cell.
    jump_fraction : float
        A callable boundary value that changes by more than this fraction of its scale
        across a step is searched for a jump (bisection on the callable).
    booking : {"storage", "flux"}
        How a step keeps the mass balance exact under an inexact Newton (see
        :mod:`peelnet.stepper`). ``"storage"`` (default, where a prescribed pressure
        drives an edge and no manifold cluster floats): cells keep the volumes of their
        pressures and the step's small global defect goes into the prescribed-pressure
        boundaries; Newton then runs as CVODE's (rate kept across steps, no extra
        residual per step). ``"flux"``: volumes booked from the fluxes of the converged
        iterate (one more residual per step, a tight Newton); also used for 20 steps
        after a storage-booked step fails, and for steps whose boundary flows are zero.
    threads : bool
        A plain switch, off by default: ``True`` runs the per-channel loops of the
        linear solve (the channels' Thomas eliminations, their cell sweeps) on numba
        threads (``prange``). Only ``True`` or ``False`` (or a numpy bool) is accepted:
        anything else, a thread count included, is a ValueError naming ``threads``. The
        thread count is numba's (``NUMBA_NUM_THREADS``, default all CPUs, or
        ``numba.set_num_threads``). Same results to the bit. Systems below 2048 cells
        run the loops serially anyway; the rest of a Newton iteration stays serial, so a
        whole run gains much less than the solve: measured on 2 cores at 10^3-10^4
        channels, whole runs 1.05-1.13x faster with the second core free, 0.99-1.04x
        with another process on it (the linear solve alone 1.1-2.1x; see the README,
        "Threads across channels"). The first run with threads compiles
        (then caches) a second copy of the loop and starts numba's threading layer.
    """

    method: str = "bdf"
    rtol: float = 1e-4
    atol: float | None = None
    dt_max: float = math.inf
    dt_min: float = 0.0
    first_step: float | None = None
    jacobian: str = "reuse"
    newton_tol: float = 0.1
    max_newton: int = 12
    dgmax: float = 0.3
    msbp: int = 20
    wet_fraction: float = 1e-6
    flush: float = 1e-30
    steps_per_call: int = 2000
    fixed_step: float | None = None
    active_set: bool = True
    buffer_cells: int = 2
    jump_fraction: float = JUMP_FRACTION
    booking: str = "storage"
    threads: bool = False

    def check(self):
        if self.method not in S.METHODS:
            raise ValueError(f"method must be one of {sorted(S.METHODS)}, got {self.method!r}")
        if self.booking not in ("storage", "flux"):
            raise ValueError(f"booking must be 'storage' or 'flux', got {self.booking!r}")
        if self.jacobian not in ("fresh", "reuse"):
            raise ValueError(f"jacobian must be 'fresh' or 'reuse', got {self.jacobian!r}")
        for name in ("rtol", "newton_tol", "wet_fraction", "dgmax", "jump_fraction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if self.atol is not None and not (math.isfinite(self.atol) and self.atol > 0):
            raise ValueError(f"atol must be a positive finite number of Pa, got {self.atol!r}")
        if not self.dt_max > 0:
            raise ValueError(f"dt_max must be > 0, got {self.dt_max!r}")
        for name in ("buffer_cells", "msbp", "max_newton", "steps_per_call"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.first_step is not None and not self.first_step > 0:
            raise ValueError(f"first_step must be > 0, got {self.first_step!r}")
        if self.fixed_step is not None and not (math.isfinite(self.fixed_step)
                                                and self.fixed_step > 0):
            raise ValueError(f"fixed_step must be a positive time, got {self.fixed_step!r}")
        check_threads(self.threads)
        return self


def _valve_monitor(system):
    vals = system.valves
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


def empty_active(system) -> "object":
    """An active set with nothing in it (the stepper grows it from the state)."""
    act = full_active(system.cell_offset, len(system.free_nodes), system.n_faces)
    act.lo[:] = 0
    act.hi[:] = 0
    act.node_on[:] = 0
    act.nf[0] = 0
    return act


#: monitor fields every stepper of a system shares (read-only geometry)
_MON_SHARED = frozenset(("ch_off", "z_end", "cell_z", "end_s", "end_e", "v_cell", "v_ctrl",
                         "v_beta", "v_U0", "v_alpha", "v_Uc", "v_Ul", "v_close", "v_open"))


class _StepperTemplate:
    """What every :class:`Stepper` of one system starts from, computed once per system
    (kept in ``System.memo``): schedule tables, breakpoints, the front and valve monitor,
    the active-set layouts. A stepper takes copies of the arrays it changes."""

    def __init__(self, sysm: System):
        self.system = sysm
        self.sched0 = self.sched0_record = None    # the schedule table without located jumps
        self.fio: dict = {}        # (fo, io, first step) per options and t_end (Stepper)
        self._sizes: dict = {}     # bytes of a set of work tables, per pool key
        self._out = None           # the last output table handed back, and its record
        offs, times, left, right, is_fun = schedule_tables(sysm)
        self.sched_parts = (offs, times, left, right, is_fun)
        self.funs = [(b, sysm.schedules[nm]) for b, nm in enumerate(sysm.boundaries)
                     if isinstance(sysm.schedules[nm], Function)]
        K = sysm.kern
        self.dVJ = K.law_alpha[K.cell_law] * K.cell_w * K.law_pir2[K.cell_law]
        n_ch = len(sysm.channels)
        co = sysm.cell_offset
        n_ev = max(16, 4 * n_ch + 8 * len(sysm.network.valves))
        self.mon = S.Mon(
            ch_off=co.copy(), z_end=np.array([sysm.network.edge(c)["length"]
                                              for c in sysm.channels], dtype=float),
            cell_z=sysm.z.copy(), k_s=np.zeros(n_ch, np.int64), k_e=np.zeros(n_ch, np.int64),
            f_s=np.zeros(n_ch), f_e=np.zeros(n_ch), done_s=np.zeros(n_ch, np.int64),
            done_e=np.zeros(n_ch, np.int64), ev_t=np.zeros(n_ev),
            end_s=np.array([sysm.node_slot[sysm.network.ends(c)[0]] for c in sysm.channels],
                           dtype=np.int64),
            end_e=np.array([sysm.node_slot[sysm.network.ends(c)[1]] for c in sysm.channels],
                           dtype=np.int64),
            ev_kind=np.zeros(n_ev, np.int64), ev_elem=np.zeros(n_ev, np.int64),
            **_valve_monitor(sysm))
        # boundaries that can take a step's Newton defect: prescribed pressures with an
        # edge (a pure valve control drives no flow)
        g = sysm.network.graph
        self.bk_ok = np.array([1 if (b < len(sysm.dirichlet) and g.degree(nm) > 0) else 0
                               for b, nm in enumerate(sysm.boundaries)], dtype=np.int64)
        self._empty = empty_active(sysm)
        self._full = full_active(sysm.cell_offset, len(sysm.free_nodes), sysm.n_faces)
        # breakpoints and their jumps (a stepper that locates jumps of a callable
        # rebuilds its own)
        probe = Stepper.__new__(Stepper)
        probe.system, probe._found = sysm, {}
        bps = np.array(sorted(set(float(b) for b in breakpoints(sysm, -math.inf, math.inf))),
                       dtype=float)
        self.bps = (bps, np.array([probe._jumps_at(t) for t in bps], dtype=np.bool_))

    def monitor(self):
        """A fresh monitor (the read-only geometry shared, the state copied)."""
        return self.mon._replace(**{k: v.copy() for k, v in self.mon._asdict().items()
                                    if k not in _MON_SHARED})

    def active(self, active_set: bool):
        src = self._empty if active_set else self._full
        return type(src)(*(a.copy() for a in src))

    # -- work tables kept for the next run ------------------------------------------------
    # A run's mutable tables (linear-algebra work, step work, history, monitor, active
    # set) and their records (``_jit.record``: ~9 us each to make) are handed back by
    # simulate when it ends and reset for the next run of the same system, instead of
    # being made afresh (~0.15 ms of a 1 ms fixed cost per call, benchmarks/sundials_wp.py).
    _POOL_SIZE = 2
    #: tables larger than this are not kept (making them is then a negligible part of a
    #: run, and a kept set would hold its memory for as long as the network keeps the
    #: system: 12.5 MB measured for a 10^3-channel ladder at 32 cells, ~125 MB at 10^4)
    _KEEP_BYTES = 16 * 2 ** 20

    def tables(self, plan, threads: bool, active_set: bool, n_fun_vals: int):
        """``(key, tables, records)`` for one run: ``tables = (lin, work, hist, mon,
        act)`` in the state a fresh stepper starts from (a kept set is reset to it)."""
        key = (bool(threads), bool(active_set))
        pool = self.__dict__.setdefault("_pool", {}).get(key)
        if pool:
            try:
                tabs, recs, zl = pool.pop()
            except IndexError:      # (another thread took it)
                tabs = None
            if tabs is not None:
                zl = self._reset(tabs, active_set, zl)
                return key, tabs, (recs, zl)
        sysm = self.system
        n_p = sysm.n_p
        lin = make_lin_work(plan, threads=threads)
        work = S.make_work(sysm, n_fun_vals)
        work.dVJ[:] = self.dVJ      # storage derivatives until the first iteration matrix
        hist = S.Hist(Y=np.zeros((S.N_HIST, n_p)), Tn=np.zeros(S.N_HIST),
                      Vh=np.zeros((S.N_HIST - 1, n_p)), Bh=np.zeros((S.N_HIST - 1, sysm.n_bnd)))
        tabs = (lin, work, hist, self.monitor(), self.active(active_set))
        return key, tabs, (None, None)

    def _reset(self, tabs, active_set, zl):
        """Reset a kept set of tables to a fresh stepper's start; returns the typed lists
        of their float64 and int64 arrays (made at the first reset, kept with the set:
        zeroing them is one compiled call instead of ~40 numpy calls)."""
        lin, work, hist, mon, act = tabs
        if zl is None:
            # the copies: storage derivatives, the monitor's state, the active set
            pairs = [(work.dVJ, self.dVJ)]
            pairs += [(getattr(mon, k), v) for k, v in zip(mon._fields, self.mon)
                      if k not in _MON_SHARED]
            pairs += list(zip(act, self._empty if active_set else self._full))
            zl = _reset_lists([a for t in (lin, work, hist) for a in t], pairs)
        call_kept(self.system.memo, S.reset_tables, *zl[:6])
        for a in zl[6]:
            a.fill(0)
        for a, b in zl[7]:
            np.copyto(a, b)
        return zl

    def out_table(self, out_times, steps=False):
        """``(table, record or None)``: an output table for these output times (and with
        ``steps`` room for every step's state), the one handed back by the last run
        (with its record) when it had the same times and use, else a new one."""
        kept, self._out = self._out, None
        if kept is not None and kept[2] == steps and \
                kept[0].times.shape == out_times.shape and \
                kept[0].times.tobytes() == out_times.tobytes():
            return kept[:2]
        sysm = self.system
        if steps:
            return S.make_out(out_times, sysm.n_p, sysm.n_cells, sysm.n_bnd,
                              steps=True), None
        return S.make_out(out_times, sysm.n_p, sysm.n_cells, sysm.n_bnd), None

    def give_back_out(self, out, rec, steps=False):
        """Keep a finished run's output table (its rows are copied out by then)."""
        if out.Y.nbytes <= self._KEEP_BYTES:
            self._out = (out, rec, steps)

    def give_back(self, key, tabs, kept):
        """Keep a finished run's tables (and ``kept = (records, zero lists)``) for the
        next run, unless they are large."""
        size = self._sizes.get(key)     # (every set under one key has the same shapes)
        if size is None:
            size = self._sizes[key] = sum(a.nbytes for t in tabs for a in t)
        if size > self._KEEP_BYTES:
            return
        pool = self.__dict__.setdefault("_pool", {}).setdefault(key, [])
        if len(pool) < self._POOL_SIZE:
            pool.append((tabs, *kept))


def _reset_lists(zero, pairs):
    """The arguments of :func:`stepper.reset_tables` for arrays to ``zero`` and
    ``(destination, source)`` pairs to copy: numba typed lists of flat views of the
    non-empty C-ordered float64 and int64 arrays (zeros; float copies, destinations then
    sources; int copies), then plain lists of the others (done by numpy)."""
    # (made and filled in compiled code: see stepper.float_views)
    fz, fd, fs = S.float_views(), S.float_views(), S.float_views()
    iz, id_, is_ = S.int_views(), S.int_views(), S.int_views()
    push = S.push_view
    rest_z, rest_c = [], []
    flat = lambda a, t: a.flags.c_contiguous and a.dtype == t  # noqa: E731
    for a in zero:
        if a.size:
            if flat(a, np.float64):
                push(fz, a.reshape(-1))
            elif flat(a, np.int64):
                push(iz, a.reshape(-1))
            else:
                rest_z.append(a)
    for a, b in pairs:
        if not a.size:
            continue
        if flat(a, np.float64) and flat(b, np.float64) and a.shape == b.shape:
            push(fd, a.reshape(-1))
            push(fs, b.reshape(-1))
        elif flat(a, np.int64) and flat(b, np.int64) and a.shape == b.shape:
            push(id_, a.reshape(-1))
            push(is_, b.reshape(-1))
        else:
            rest_c.append((a, b))
    return fz, iz, fd, fs, id_, is_, rest_z, rest_c


class Stepper:
    """Drives :func:`peelnet.stepper.advance` on one :class:`System`.

    Parameters
    ----------
    system : System
    options : Options
    p_scale : float
        Pressure scale (Pa) for default tolerances, wet threshold, flushing and the jump
        threshold of callables.
    t_end : float
        Planned end time (s): sets the first step when none is given.
    out_times : array, optional
        Times (> t0, sorted) at which interpolated states are delivered to the
        ``on_outputs`` callback of :meth:`advance_to`.
    save_steps : bool
        Also deliver the state of every accepted step (rows of kind ``OUT_STEP``).
    """

    def __init__(self, system: System, options: Options, p_scale: float, t_end: float,
                 out_times=(), save_steps: bool = False):
        self.system = system
        # (simulate's options are checked already: the kept ones are private and fixed)
        self.options = options if _options_kept(options) else options.check()
        self.t_end = t_end
        sysm = system
        if "plan" not in sysm.memo:
            sysm.memo["plan"] = make_plan_for(sysm)
        self.plan = sysm.memo["plan"]
        if "stepper" not in sysm.memo:
            sysm.memo["stepper"] = _StepperTemplate(sysm)
        tpl = self._tpl = sysm.memo["stepper"]
        self._funs = tpl.funs
        self._found: dict = {b: set() for b, _ in self._funs}   # located jumps
        # work tables (fresh, or kept from a finished run of this system and reset)
        self._pool_key, tabs, (self._kept_recs, self._zero_lists) = tpl.tables(
            self.plan, self.options.threads, self.options.active_set, sysm.n_bnd)
        self.lin, self.work, self.hist, self.mon, self.act = tabs
        self._sched_parts = tpl.sched_parts
        self._bps0 = tpl.bps
        self._bk_ok = tpl.bk_ok
        self._rebuild_sched()
        n_p, nc, nb = sysm.n_p, sysm.n_cells, sysm.n_bnd
        self.save_steps = bool(save_steps)
        self.out, self._out_rec = tpl.out_table(np.asarray(out_times, float),
                                                self.save_steps)
        o = self.options
        key = (t_end, o)        # (frozen, compared by value: equal options, equal tables)
        fio = tpl.fio.get(key)
        if fio is None:
            if len(tpl.fio) >= 8:
                tpl.fio.clear()
            fio = tpl.fio[key] = self._step_options(t_end)
        fo, io, first = fio
        self.fo, self.io = fo.copy(), io.copy()
        self.io[IO.SAVE_STEPS] = 1 if self.save_steps else 0
        self.st = np.zeros(len(ST))
        self.ist = np.zeros(len(IST), np.int64)
        self.cnt = np.zeros(len(CNT), np.int64)
        self.st[ST.H] = first
        self.st[ST.FUN_T] = math.nan
        self.set_pressure_scale(p_scale)
        self.compile_time = 0.0
        self.solve_time = 0.0
        self._adaptive = True
        self.events_raw: list = []
        self.jumps_located: list = []

    def _step_options(self, t_end):
        """``(fo, io, first step)`` of the compiled loop for these options and ``t_end``
        (the same for every run of a system with them: kept on its template)."""
        sysm = self.system
        n_ch = len(sysm.channels)
        o = self.options
        first = o.first_step if o.first_step is not None else \
            (1e-6 * t_end if math.isfinite(t_end) and t_end > 0 else 1e-9)
        fo = np.zeros(len(FO))
        fo[FO.RTOL] = float(o.rtol)
        dt_max = o.dt_max
        for _, fun in self._funs:           # sampled callables bound the step
            if fun.max_step is not None:
                dt_max = min(dt_max, fun.max_step)
        fo[FO.DT_MAX], fo[FO.DT_MIN] = dt_max, o.dt_min
        # safety 0.8: fewest rejections for the least work on the single channel and the
        # 120-channel array (benchmarks/array_fill.py, single_channel.py; 0.7-0.9 measured)
        fo[FO.SAFETY], fo[FO.FAC_MAX], fo[FO.FAC_MIN] = 0.8, 5.0, 0.2
        fo[FO.KAPPA] = o.newton_tol
        fo[FO.REINIT_TOL] = 1e-4
        fo[FO.DGMAX] = o.dgmax
        fo[FO.H_RESTART] = first
        if o.fixed_step is not None:
            fo[FO.FIXED] = o.fixed_step
            first = o.fixed_step
            fo[FO.H_RESTART] = o.fixed_step
        io = np.zeros(len(IO), np.int64)
        io[IO.METHOD] = S.METHODS[o.method]
        io[IO.MAXIT] = o.max_newton
        io[IO.REUSE] = 1 if o.jacobian == "reuse" else 0
        io[IO.MAX_STEPS] = o.steps_per_call
        io[IO.N_CH_MON] = n_ch
        io[IO.ACTIVE] = 1 if o.active_set else 0
        io[IO.BUFFER] = o.buffer_cells
        io[IO.MSBP] = o.msbp
        io[IO.ATOL_AUTO] = 1 if o.atol is None else 0
        io[IO.DEBUG] = int(os.environ.get("PEELNET_DEBUG_NEWTON", "0") or 0)
        # storage booking (stepper._book_storage) where a prescribed pressure on an edge
        # can take the steps' Newton defect; not with floating manifold clusters (there
        # the two-stage ladder from dry failed with it, tests/test_robustness.py)
        if o.booking == "storage" and self._bk_ok.any() and not len(self.system.clusters):
            io[IO.STORE_BOOK] = 1
        return fo, io, first

    # -- schedules ----------------------------------------------------------------------
    def _rebuild_sched(self):
        sysm = self.system
        offs, times, left, right, is_fun = self._sched_parts
        if any(self._found.values()):
            bps = set(self._bps0[0].tolist())
            for b in self._found.values():
                bps |= b
            bps = np.array(sorted(bps), dtype=float)
            jump = np.array([self._jumps_at(t) for t in bps], dtype=np.bool_)
        else:                       # the system's own breakpoints (kept per system)
            tpl = self._tpl
            if tpl.sched0 is None:
                bps, jump = self._bps0
                tpl.sched0 = S.Sched(offs=offs, times=times, left=left, right=right,
                                     is_fun=is_fun, n_dir=len(sysm.dirichlet), bps=bps,
                                     bp_jump=jump, bk_ok=self._bk_ok)
            self.sched = tpl.sched0
            return
        self.sched = S.Sched(offs=offs, times=times, left=left, right=right, is_fun=is_fun,
                             n_dir=len(sysm.dirichlet), bps=bps, bp_jump=jump,
                             bk_ok=self._bk_ok)

    def _jumps_at(self, t):
        for b, nm in enumerate(self.system.boundaries):
            s = self.system.schedules[nm]
            if isinstance(s, Function):
                if t in s.breakpoints or t in self._found.get(b, ()):
                    if s.limit(t, "left") != s.limit(t, "right"):
                        return True
                continue
            k = np.flatnonzero(np.asarray(s.times) == t)
            if k.size and s.left[k[0]] != s.right[k[0]]:
                return True
        return False

    def _value(self, b, fun, t, side):
        """A callable's value at ``t``: one-sided at its declared or located jumps."""
        if t in fun.breakpoints or t in self._found[b]:
            return fun.limit(t, "left" if side == S.LEFT else "right")
        return fun.evaluate(t)

    def _locate_jump(self, fun, a, b, va, vb, thr):
        """Bisect ``(a, b]`` for a jump of ``fun`` larger than ``thr``: keep the half with
        the larger change until the bracket is one float wide (a jump: return its right
        end) or the larger change falls below ``thr / 2`` (a steep but continuous
        change: return None)."""
        for _ in range(200):
            m = 0.5 * (a + b)
            if not (a < m < b):
                return b
            vm = fun.evaluate(m)
            if abs(vm - va) >= abs(vb - vm):
                if abs(vm - va) < 0.5 * thr:
                    return None
                b, vb = m, vm
            else:
                if abs(vb - vm) < 0.5 * thr:
                    return None
                a, va = m, vm
        return b

    def _supply_bc(self):
        """Answer a NEED_BC request; returns False when a jump was located instead (the
        compiled loop then lands on it)."""
        tr = float(self.st[ST.T_REQ])
        side = int(self.ist[IST.SIDE_REQ])
        t = self.t
        vals = {}
        for b, fun in self._funs:
            vals[b] = self._value(b, fun, tr, side)
        if side == S.LEFT and tr > t:
            added = False
            for b, fun in self._funs:
                v0 = self._value(b, fun, t, S.RIGHT)
                thr = self.options.jump_fraction * self._bc_scale[b]
                thr = thr if thr > 0 else self.options.jump_fraction * max(abs(v0), 1e-300)
                # the step is sampled at JUMP_SAMPLES points, so an edge pair that leaves
                # the end values equal (a square wave across one step) is still seen;
                # only a pulse shorter than h / JUMP_SAMPLES can pass unseen (max_step
                # bounds h: the guarantee)
                a, va = t, v0
                for k in range(1, JUMP_SAMPLES + 1):
                    tb = tr if k == JUMP_SAMPLES else t + (tr - t) * k / JUMP_SAMPLES
                    vb = vals[b] if k == JUMP_SAMPLES else fun.evaluate(tb)
                    if abs(vb - va) > thr:
                        tj = self._locate_jump(fun, a, tb, va, vb, thr)
                        if tj is not None and t < tj <= tr and tj not in self._found[b]:
                            self._found[b].add(tj)
                            self.jumps_located.append((tj, self.system.boundaries[b]))
                            added = True
                            break
                    a, va = tb, vb
            if added:
                self._rebuild_sched()
                return False
        for b, v in vals.items():
            self.work.funvals[b] = v
        self.st[ST.FUN_T] = tr
        self.ist[IST.FUN_SIDE] = side
        return True

    def set_pressure_scale(self, p_scale: float) -> None:
        """Set the pressure scale: default atol, wet threshold, flushing and the jump
        thresholds of callable boundaries."""
        o = self.options
        self.p_scale = float(p_scale)
        atol = float(o.atol) if o.atol is not None else float(o.rtol) * self.p_scale
        self.fo[FO.ATOL] = atol
        self.st[ST.ATOL_EFF] = max(atol, self.st[ST.ATOL_EFF]) if o.atol is None else atol
        self.st[ST.P_SCALE] = self.p_scale
        self.fo[FO.FLUSH] = o.flush * self.p_scale
        self.fo[FO.P_WET] = o.wet_fraction * self.p_scale
        sysm = self.system
        self._bc_scale = {}
        for b, fun in self._funs:
            if b < len(sysm.dirichlet):
                self._bc_scale[b] = self.p_scale
            else:
                self._bc_scale[b] = fun.max_abs(self.t_end if math.isfinite(self.t_end)
                                                else None)

    # -- state --------------------------------------------------------------------------
    def init(self, y0: np.ndarray, t0: float = 0.0) -> None:
        """Start from pressures ``y0`` (length ``n_p``) at time ``t0``: the cell volumes
        of ``y0`` are kept and the node pressures made consistent with them (the same
        re-initialisation as after a jump)."""
        sysm = self.system
        y0 = np.asarray(y0, dtype=float)
        if y0.shape != (sysm.n_p,):
            raise ValueError(f"initial state must have {sysm.n_p} values, got {y0.shape}")
        if not np.all(np.isfinite(y0)):
            raise ValueError("initial state has non-finite values")
        H = self.hist
        H.Y[:] = y0
        H.Tn[:] = t0
        self.st[ST.T] = t0
        self.ist[IST.NHIST] = 1
        self.ist[IST.KORD] = 1
        self.ist[IST.NSAME] = 0
        self.ist[IST.NEED_REINIT] = 1
        # stored volumes exactly as the kernel computes them (so a state at rest has a
        # residual of exactly zero)
        W = self.work
        W.P[:] = self.pressures_ext(y0, t0)
        W.q[:] = sysm.bc_flows(t0)
        call_kept(sysm.memo, assemble, kern_record(sysm), W.P, W.q, False, W.F, W.dF, W.V,
                  W.dV, W.bflux, W.cu, W.cG, W.cJ)
        H.Vh[:] = W.V
        H.Bh[:] = 0.0
        # front monitors: channels wet everywhere (pre-wet) have no front to follow
        pwet = self.fo[FO.P_WET]
        M = self.mon
        if sysm.n_cells and y0[:sysm.n_cells].max() > pwet:     # (else all dry)
            for c in range(len(sysm.channels)):
                o, e = sysm.cell_offset[c], sysm.cell_offset[c + 1]
                if (y0[o:e] > pwet).any():
                    M.done_s[c] = M.done_e[c] = 1   # not dry at the start: no arrival
        t_c = _time.perf_counter()
        compiled = len(S.advance.overloads)    # (``signatures`` hashes every type: 0.1 ms)
        status = self.advance_to(t0)            # the consistent start (compiles once)
        if len(S.advance.overloads) != compiled:    # (once more for threads=True)
            self.compile_time = _time.perf_counter() - t_c
            self.solve_time = 0.0
        if status != S.DONE:
            raise SolverError(f"could not start: {S.STATUS_TEXT.get(status, status)}")
        P0 = self.pressures_ext(self.y, t0) if M.v_cell.size else None
        for k in range(M.v_cell.size):
            c = S.valve_closure(P0[M.v_cell[k]], P0[M.v_ctrl[k]], M.v_U0[k], M.v_alpha[k],
                                M.v_beta[k], M.v_Uc[k], M.v_Ul[k])
            M.v_prev[k] = c
            M.v_state[k] = 1 if c >= M.v_close[k] else 0

    def pressures_ext(self, y, t, from_left=False):
        """Extended pressure vector (unknowns, then prescribed pressures at ``t``; their
        limits from the left at a knot when ``from_left``)."""
        sysm = self.system
        return np.concatenate([np.asarray(y[:sysm.n_p], float),
                               sysm.bc_pressures(t, from_left)])

    @property
    def t(self) -> float:
        return float(self.st[ST.T])

    @property
    def y(self) -> np.ndarray:
        return self.hist.Y[0]

    @property
    def volumes(self) -> np.ndarray:
        """Booked volumes of the current state (m^3): one per cell, then one per free
        node (zero but for chambers)."""
        return self.hist.Vh[0]

    @property
    def boundary_volumes(self) -> np.ndarray:
        return self.hist.Bh[0]

    def _records(self):
        """The tables as records (``_jit.record``; remade when a table is replaced):
        the compiled loop then unboxes one reference per table, not every array."""
        tabs = (self.plan, self.lin, self.sched, self.work, self.hist, self.mon, self.act,
                self.out)
        kept = getattr(self, "_recs", None)
        if kept is None or any(a is not b for a, b in zip(kept[0], tabs)):
            # records made once and kept: the plan's and the unchanged schedule's on the
            # system, the work tables' with the tables (``_StepperTemplate.tables``)
            memo, tpl = self.system.memo, self._tpl
            if "plan_record" not in memo:
                memo["plan_record"] = record(self.plan)
            if tpl.sched0_record is None and self.sched is tpl.sched0:
                tpl.sched0_record = record(self.sched)
            own = self._kept_recs
            recs = (memo["plan_record"],
                    own[0] if own else record(self.lin),
                    tpl.sched0_record if self.sched is tpl.sched0 else record(self.sched),
                    *(own[1:] if own else (record(t) for t in tabs[3:7])),
                    self._out_rec if self._out_rec is not None else record(self.out))
            self._kept_recs = (recs[1], *recs[3:7])
            self._out_rec = recs[7]
            kept = self._recs = (tabs, recs)
        return kept[1]

    def give_back(self):
        """Hand this run's work tables to the next run of the system (the stepper must
        not be advanced again)."""
        if getattr(self, "_kept_recs", None) is not None:
            self._tpl.give_back(self._pool_key, (self.lin, self.work, self.hist, self.mon,
                                                 self.act),
                                (self._kept_recs, self._zero_lists))
            self._tpl.give_back_out(self.out, self._out_rec, self.save_steps)
        self._kept_recs = None
        self.lin = self.work = self.hist = self.mon = self.act = None

    def _call(self, t_stop):
        # the argument types are fixed by the system and the threads choice (which
        # picks the linear-algebra work type): one kept entry point for each
        memo = self.system.memo.setdefault(("advance", bool(self.options.threads)), {})
        return call_kept(memo, S.advance, kern_record(self.system), *self._records(),
                         self.fo, self.io, self.st, self.ist, self.cnt, float(t_stop))

    def advance_to(self, t_stop: float, on_budget=None, on_outputs=None) -> int:
        """Advance to ``t_stop``; returns the final status code (``stepper.DONE`` = 0).

        ``on_budget(stepper)`` is called every ``steps_per_call`` steps (progress bars,
        wall-time budgets); returning ``False`` stops the run with status ``BUDGET``.
        ``on_outputs(T, Y, V, B, Q)`` receives the interpolated outputs in batches, in
        time order, each batch after the events found up to the reached time, one row
        per output: times, pressures, booked cell volumes, boundary
        volumes and boundary flows (the time derivative of the boundary volumes'
        interpolant, m^3/s; NaN where there is none). A batch interrupted inside the
        callback is delivered again (whole) by the next :meth:`_drain_outputs`, so the
        callback skips the times it already has. With ``save_steps`` the steps' own
        states come in the same batches, and the callback gets a sixth argument: which
        rows they are (a bool array).
        """
        while True:
            t0 = _time.perf_counter()
            status = self._call(t_stop)
            dt = _time.perf_counter() - t0
            self.solve_time += dt
            if status == S.BUDGET and self._adaptive:
                # keep each compiled call near 0.25 s, so Ctrl-C and progress stay prompt
                done = max(int(self.ist[IST.CALL_STEPS]), 1)
                want = int(done * 0.25 / max(dt, 1e-6))
                self.io[IO.MAX_STEPS] = int(min(max(want, 16), 200000))
            if status == S.NEED_BC:
                self._supply_bc()
                continue
            # events first: a batch's outputs are delivered with every event up to the
            # reached time known (the event saver decides its rows at once)
            self._drain_events()
            self._drain_outputs(on_outputs)
            if status in (S.EVENTS_FULL, S.OUT_FULL):
                continue
            if status == S.BUDGET:
                if on_budget is not None and on_budget(self) is False:
                    return status
                continue
            return status

    def _drain_outputs(self, on_outputs):
        """Deliver the interpolated outputs buffered by the compiled loop, as one batch.
        Safe to call again after an interruption (Ctrl-C inside ``on_outputs``, or
        between the compiled call and this one): the batch is kept until the callback
        has returned, so no saved time is lost."""
        n = int(self.ist[IST.OUT_N])
        O = self.out
        if on_outputs is not None and n:
            if self.save_steps:
                on_outputs(O.T[:n].copy(), O.Y[:n], O.V[:n], O.B[:n], O.Q[:n],
                           O.kind[:n] == S.OUT_STEP)
            else:
                on_outputs(O.T[:n].copy(), O.Y[:n], O.V[:n], O.B[:n], O.Q[:n])
        self.ist[IST.OUT_N] = 0

    def _drain_events(self):
        n = int(self.ist[IST.NEV])
        M = self.mon
        for k in range(n):
            self.events_raw.append((float(M.ev_t[k]), int(M.ev_kind[k]), int(M.ev_elem[k])))
        self.ist[IST.NEV] = 0

    def stats(self) -> dict:
        c = self.cnt.tolist()       # (Python ints: one conversion, not one per entry)
        return {"steps": c[CNT.STEPS], "rejected": c[CNT.REJECTED],
                "newton_iterations": c[CNT.NEWTON], "jacobians": c[CNT.NJAC],
                "factorisations": c[CNT.NFAC], "residuals": c[CNT.NRES],
                "newton_failures": c[CNT.NFAIL], "compile_time": self.compile_time,
                "active_set_retries": c[CNT.NBREACH],
                "active_set_full_fallbacks": c[CNT.FULL_SET],
                "reinitialisations": c[CNT.NREINIT],
                "reinitialisation_failures": c[CNT.REINIT_FAIL],
                "jumps_located": [(float(t), b) for t, b in self.jumps_located],
                "interpolated_outputs": c[CNT.NINTERP],
                "steps_by_order": c[CNT.ORD1:CNT.ORD1 + 5],
                "solve_time": self.solve_time,
                "cells": self.system.n_cells, "unknowns": self.system.n_p,
                "method": self.options.method, "jacobian": self.options.jacobian,
                "booking": "storage" if self.io[IO.STORE_BOOK] else "flux",
                "storage_booked_steps": c[CNT.NSTORE],
                "rtol": float(self.fo[FO.RTOL]), "atol": float(self.st[ST.ATOL_EFF]),
                "pressure_scale": float(self.p_scale),
                "unbooked_volume": float(self.st[ST.UNBOOKED])}

    def events(self) -> EventTable:
        sysm = self.system
        valves = sysm.valves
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
    """The ``meta`` of a result (a new dict each call; its entries, made once per
    system, stored channels and wet threshold, are shared and read-only)."""
    kept = system.memo.setdefault("result_meta", {})
    key = (tuple(stored), p_wet)
    if key not in kept:
        if len(kept) >= 8:
            kept.clear()
        kept[key] = _result_meta(system, stored, p_wet)
    return dict(kept[key])


def _result_meta(system: System, stored: list, p_wet: float) -> dict:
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
    nodes = {n: dict(index=k, kind=net.node(n)["kind"], pos=net.node(n).get("pos"),
                     control=net.node(n).get("control"))
             for k, n in enumerate(net.nodes)}
    for n in nodes:
        if nodes[n]["kind"] == "chamber":
            nodes[n]["compliance"] = net.node(n)["compliance"]
    edges = {e: dict(index=k, kind=net.edge(e)["kind"], u=net.ends(e)[0], v=net.ends(e)[1])
             for k, e in enumerate(net.edges)}
    valves = {v["name"]: {k: v[k] for k in ("channel", "local_cell", "chi", "coupling",
                                             "control", "A0", "a", "A_leak", "A_contact")}
              for v in system.valves}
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
        self._m0, self._m1 = self.first >= 0, self.last >= 0
        self._f0, self._f1 = self.first[self._m0], self.last[self._m1]
        self.store_idx = np.concatenate(
            [np.arange(system.cell_offset[c], system.cell_offset[c + 1])
             for c, ch in enumerate(system.channels) if ch in stored] or [np.zeros(0, int)])
        vals = system.valves
        self.v_cell = np.array([v["cell"] for v in vals], dtype=np.int64)
        self.v_ctrl = np.array([v["ctrl"] for v in vals], dtype=np.int64)
        # every cell stored (the default): slices instead of an index array; every edge
        # end a face (no sealed channel end): one gather per end
        nc = system.n_cells
        self._all_cells = self.store_idx.size == nc and \
            np.array_equal(self.store_idx, np.arange(nc))
        self._all_ends = bool(self._m0.all() and self._m1.all())

    def __call__(self, P):
        """The saved quantities of one extended pressure vector ``P``."""
        return tuple(x[0] for x in self.rows(np.asarray(P, float)[None, :]))

    def rows(self, P):
        """The saved quantities of each row of ``P`` (states, extended pressures): cell
        pressures and areas of the stored channels, node pressures, edge end flows
        ``(n, n_edges, 2)`` and valve centres ``(n, n_valves, 3)``; one compiled call."""
        s = self.s
        P = np.ascontiguousarray(P, dtype=float)
        n = P.shape[0]
        A = np.zeros((n, s.n_cells))
        fq = np.zeros((n, s.n_faces))
        call_kept(s.memo, snapshot_rows, kern_record(s), P, A, fq)
        if self._all_ends:
            q = np.stack([fq[:, self._f0], fq[:, self._f1]], axis=2)
        else:
            q = np.zeros((n, self.first.size, 2))
            q[:, self._m0, 0] = fq[:, self._f0]
            q[:, self._m1, 1] = fq[:, self._f1]
        valves = np.stack([P[:, self.v_cell], A[:, self.v_cell], P[:, self.v_ctrl]], axis=2) \
            if self.v_cell.size else np.zeros((n, 0, 3))
        if self._all_cells:
            return P[:, :s.n_cells], A, P[:, self.slots], q, valves
        return (P[:, self.store_idx], A[:, self.store_idx], P[:, self.slots], q, valves)


def run_pressure_scale(system: System, t_end: float, y0, given=None) -> float:
    """The pressure scale of a run (Pa): ``given``, else the largest of the prescribed
    pressures over ``[0, t_end]`` (callables sampled; pure valve controls, nodes with no
    edges, left out), the initial pressures and, for
    each flow inlet, the pressure that drives its largest flow through its edges in a
    steady state (``Phi^-1(Q L)`` for a peeling channel, ``Q / g`` for a manifold or an
    open check valve).
    Returns 0 when nothing drives the network."""
    if given is not None:
        return float(given)
    y_max = float(np.max(np.abs(y0), initial=0.0))
    kept = system.memo.setdefault("pressure_scale", {})   # (a system's schedules are fixed)
    if t_end not in kept:
        if len(kept) >= 8:
            kept.clear()
        kept[t_end] = _boundary_pressure_scale(system, t_end)
    return max(y_max, kept[t_end])


def _boundary_pressure_scale(system: System, t_end: float) -> float:
    """The boundary part of :func:`run_pressure_scale` (0 when nothing drives)."""
    net = system.network
    vals = [0.0]
    g = net.graph
    for n in system.dirichlet:
        if g.degree(n) == 0:
            # a pure valve control (no edges): its pressure squeezes, it drives no flow,
            # and as the scale it would loosen atol on the fluid (a 1 MPa control made
            # atol 100 Pa on a 30 kPa channel: outlet flows 50% off at saved times)
            continue
        vals.append(system.schedules[n].max_abs(t_end))
    for n in system.flows:
        q = system.schedules[n].max_abs(t_end)
        if q <= 0:
            continue
        for u, v, k, d in list(g.in_edges(n, keys=True, data=True)) + \
                list(g.out_edges(n, keys=True, data=True)):
            if d["kind"] == "channel":
                law = net.law(k)
                vals.append(float(law.inverse_potential(law.potential(0.0) + q * d["length"])))
            else:
                vals.append(q / net.conductance(k))
    return max(vals)


def _default_save_times(t0, t_end, n=101):
    return np.linspace(t0, t_end, n)


_RUN_KEYS = ("t_end", "cells", "rtol", "atol", "method", "initial", "save_at", "fields")


def _from_scene(scene, t_end, given: dict):
    """Network and run settings of a :class:`peelnet.scene.Scene`: its ``[run]`` values
    are the defaults, keywords given to :func:`simulate` override them."""
    kw = scene.simulate_kwargs(t_end=t_end)
    for k, v in given.items():
        if v is not None:
            kw[k] = v
    return scene.network, kw


def simulate(net, t_end=None, *, cells=None, rtol=None, atol=None, method=None,
             initial=None, save_at=None, fields=None, out=None, progress=False,
             wall_time=None, max_steps=None, options: Options | None = None,
             scene_text=None, beam_samples: int = 1000, pressure_scale=None,
             memory_limit=None, event_saves: bool | None = None,
             **option_overrides) -> Result:
    """Simulate the network from ``t = 0`` to ``t_end``.

    Parameters
    ----------
    net : Network or Scene
        A network, or a loaded scene (:func:`peelnet.load_scene`): its ``[run]``
        settings are the defaults and the keywords here override them.
    t_end : float or quantity
        End time (s).
    cells : int or dict
        Cells per channel (see :func:`peelnet.discretise.discretise`); default 64.
    rtol, atol : float
        Local error tolerances (default ``rtol = 1e-4``; ``atol`` in Pa, default ``rtol``
        times the pressure scale, which follows the largest pressure of the run).
    method : {"bdf", "bdf2", "euler"}
        Time integrator (see :class:`Options`; variable-order BDF by default).
    initial : {"dry", "steady"} or array
        Zero pressure everywhere (default), the steady state of the ``t = 0`` boundary
        values, or explicit pressure unknowns. In every case the node pressures are
        made consistent with the cell volumes first.
    save_at : array or "steps", optional
        Times to save; default 101 equally spaced times, plus extra saves around events
        (see ``event_saves``). 0 and ``t_end`` always saved.
        Saved states are interpolated from the integrator's polynomial (order 1-5),
        volumes with the same weights, so the mass balance holds exactly at every saved
        time; the pressures agree with the solver's to its local error.
        ``"steps"``: the state of every accepted step as the solver has it (no
        interpolation), and the start; the last step lands on ``t_end``. The memory
        check assumes 101 saves (the steps are not known in advance); ``out=`` writes
        them to the file as the run goes.
    fields : bool or list of str
        Store cell fields of all channels (default), none, or the listed ones.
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
    pressure_scale : float, optional
        Pressure scale (Pa) of default tolerances and thresholds; by default from the
        network over the run (:func:`run_pressure_scale`).
    event_saves : bool, optional
        Also save states on a 10x finer grid within two save intervals of every event
        (front reaching a node, valve closing or opening), at most 2 extra per save
        (:mod:`peelnet.saving`), when the memory limit allows 3x the saves. Default
        (None): for the default save grid and a scene's ``save = {count = N}``; explicit
        ``save_at`` times are kept as given unless ``event_saves=True``.
    memory_limit : float or str, optional
        Refuse a run whose estimated memory exceeds this (bytes, or ``"8 GiB"``);
        default half the physical memory (:func:`peelnet.discretise.check_memory`).
    options : Options, optional
        Further step-control options; keyword arguments override its fields.

    Returns
    -------
    Result

    Raises
    ------
    SolverError
        The step size collapsed or the solution became non-finite; ``err.result`` holds
        everything computed before (the last reached state included).
    """
    from .units import to_si

    given = dict(t_end=t_end, cells=cells, rtol=rtol, atol=atol, method=method,
                 initial=initial, save_at=save_at, fields=fields)
    if not isinstance(net, Network) and _is_scene(net):
        if scene_text is None:
            scene_text = net.text
        net, run = _from_scene(net, t_end, given)
    else:
        run = {k: v for k, v in given.items() if v is not None}
    if run.get("t_end") is None:
        raise ValueError("simulate: give t_end (or a scene with run.t_end)")
    t_end = to_si(run.pop("t_end"), "time", "t_end")
    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be a positive finite time, got {t_end!r}")
    cells = run.get("cells", 64)
    initial = run.get("initial", "dry")
    fields = run.get("fields", True)
    opts = _options(options, run, option_overrides)

    t_setup0 = _time.perf_counter()
    save_at = run.get("save_at")
    steps = isinstance(save_at, str) and save_at.strip().lower() == "steps"
    if isinstance(save_at, str) and not steps:
        try:
            save_at = [to_si(save_at, "time", "save_at")]       # one time, with its unit
        except ValueError as exc:
            raise ValueError(f"{exc}; save_at takes times (s, or text with a unit) or "
                             f"'steps'") from None
    save = np.array([0.0, t_end]) if steps else _save_grid(save_at, t_end, to_si)
    n_stored = None if fields is True else (0 if not fields else len(list(fields)))
    if event_saves is None:
        event_saves = run.get("event_saves")
    if event_saves is None:
        event_saves = save_at is None
    if steps and event_saves:
        raise ValueError("event_saves: save_at='steps' saves the state of every step "
                         "already; leave event_saves unset or False")
    fine = _fine_times(net, cells, save, bool(event_saves), n_stored, memory_limit)
    # (a run saving its steps is checked for the default 101 saves: its steps are not
    # known before it runs)
    check_memory(net, cells, n_saved=101 if steps else save.size, stored_channels=n_stored,
                 limit=memory_limit)
    system = discretise(net, cells)
    y0 = initial_state(system, initial, cells=cells)
    stored = _stored_channels(system, fields)
    targets, beams = _targets(system, np.union1d(save, fine) if fine.size else save, t_end,
                              beam_samples)
    p_scale = run_pressure_scale(system, t_end, y0, pressure_scale)
    out_times = targets[(targets > 0.0) & (targets < t_end)] if steps else targets[1:]
    stp = Stepper(system, opts, p_scale if p_scale > 0 else 1.0, t_end, out_times=out_times,
                  save_steps=steps)
    t_wall0 = _time.perf_counter()
    stp.setup_time = t_wall0 - t_setup0
    stp.init(y0, 0.0)
    if pressure_scale is None:
        # the consistent start may reveal the scale (a pump's pressure into a dry channel)
        p_run = max(p_scale, float(np.max(np.abs(stp.y), initial=0.0)))
        if p_run > 0 and p_run != stp.p_scale:
            stp.set_pressure_scale(p_run)
    meta = result_meta(system, stored, float(stp.fo[FO.P_WET]))
    if beams is not None:
        meta["beams"] = beams.meta()
    snaps = system.memo.setdefault("snapshot", {})      # (read-only: kept per system)
    snap = snaps.get(tuple(stored))
    if snap is None:
        snap = snaps[tuple(stored)] = _Snapshot(system, stored)
    rec = Recorder(meta, path=out, store_fields=bool(stored), scene_text=scene_text)

    recording = _Recording(system, stp, rec, snap, beams, save, fine, t_end)
    record, on_outputs, saves_done = recording.record, recording.on_outputs, recording.done

    if beams is not None:
        beams.start(0.0, stp.pressures_ext(stp.y, 0.0))
    record(0.0, stp.y, stp.volumes, stp.boundary_volumes, from_left=False)
    watch = _Watch(stp, progress, t_end, wall_time, max_steps, t_wall0)
    status_text = "complete"
    try:
        status = stp.advance_to(t_end, watch.on_budget, on_outputs)
        saves_done()
        if status == S.BUDGET:
            status_text = "stopped"
            _record_reached(stp, rec, record)
        elif status != S.DONE:
            _record_reached(stp, rec, record)
            res = _finish(stp, rec, "failed", t_wall0)
            raise _solver_error(stp, status, res) from None
        res = _finish(stp, rec, status_text, t_wall0)
    except KeyboardInterrupt as exc:
        try:
            stp._drain_events()
            stp._drain_outputs(on_outputs)      # saves already interpolated, not yet kept
        finally:
            saves_done()
            _record_reached(stp, rec, record)
        exc.result = _finish(stp, rec, "interrupted", t_wall0)
        raise
    except SolverError:
        raise
    except Exception:
        rec.close("failed")
        raise
    finally:
        watch.close()
        stp.give_back()         # (everything kept is copied out of its tables by now)
    if beams is not None:
        from .beam import check_deflection_range

        check_deflection_range(res, stacklevel=2)
    return res


_DEFAULT_OPTIONS = Options().check()
_OPTION_NAMES = frozenset(f.name for f in _dc_fields(Options))


#: checked options of recent runs without an explicit Options, keyed on their settings
_OPTIONS_SEEN: dict = {}


def _options(options, run, overrides) -> Options:
    """Options from an explicit :class:`Options`, the run settings and keywords."""
    if options is None and not overrides and not (run.keys() & _OPTION_NAMES):
        return _DEFAULT_OPTIONS
    if options is None:
        # (the types too: 0 == False and 1 == 1.0 == True, but only a bool is a switch)
        key = tuple(sorted((k, type(v).__name__, v) for k, v in run.items()
                           if k in _OPTION_NAMES)) + \
            tuple(sorted((k, type(v).__name__, v) for k, v in overrides.items()))
        try:
            return _OPTIONS_SEEN[key]
        except TypeError:          # (an unhashable value: no cache)
            return _make_options(options, run, overrides)
        except KeyError:
            if len(_OPTIONS_SEEN) >= 64:
                _OPTIONS_SEEN.clear()
            opts = _OPTIONS_SEEN[key] = _make_options(options, run, overrides)
            return opts
    return _make_options(options, run, overrides)


def _options_kept(o) -> bool:
    """Is ``o`` one of the checked options :func:`_options` keeps (never changed)?"""
    return o is _DEFAULT_OPTIONS or any(o is v for v in _OPTIONS_SEEN.values())


def _make_options(options, run, overrides) -> Options:
    base = options or _DEFAULT_OPTIONS
    kw = {f.name: getattr(base, f.name) for f in _dc_fields(Options)}
    # every run setting that is an option (a scene's jacobian, first_step, ...: with
    # only method, rtol and atol taken, simulate(scene) ran another Newton policy than
    # `peelnet run` of the same scene)
    for k in run:
        if k in kw and (options is None or getattr(options, k) == getattr(_DEFAULT_OPTIONS, k)):
            kw[k] = run[k]
    unknown = set(overrides) - set(kw)
    if unknown:
        raise TypeError(f"simulate: unknown option(s) {', '.join(sorted(unknown))}")
    kw.update(overrides)
    return Options(**kw).check()


def _fine_times(net, cells, save, wanted, n_stored, memory_limit) -> np.ndarray:
    """The fine output grid of event saves (:mod:`peelnet.saving`), or none when not
    ``wanted`` or when the memory limit would not hold the extra saves."""
    from .errors import NetworkError
    from .saving import MAX_EXTRA, fine_times

    if not wanted:
        return np.zeros(0)
    try:
        check_memory(net, cells, n_saved=save.size * (1 + MAX_EXTRA), stored_channels=n_stored,
                     limit=memory_limit)
    except NetworkError:
        return np.zeros(0)
    return fine_times(save)


def _is_scene(x) -> bool:
    from .scene import Scene

    return isinstance(x, Scene)


def _save_grid(save_at, t_end, to_si) -> np.ndarray:
    if save_at is None:
        return _default_save_times(0.0, t_end)
    arr = np.asarray(save_at) if isinstance(save_at, (np.ndarray, list, tuple)) else None
    if arr is not None and arr.dtype.kind in "fiu" and arr.size <= 16:
        # a few plain times (a final state, a handful of saves): the same grid in plain
        # Python, ~10x cheaper than numpy's at this size
        ts = [float(x) for x in arr.reshape(-1)]
        if not all(map(math.isfinite, ts)):
            raise ValueError("save_at: times must be finite")
        return np.array(sorted({0.0, t_end, *(x for x in ts if 0.0 < x < t_end)}))
    if arr is not None and arr.dtype.kind in "fiu":     # plain numbers are seconds
        save = arr.astype(float).reshape(-1)
    else:
        save = np.asarray([to_si(x, "time", "save_at") for x in np.atleast_1d(save_at)],
                          dtype=float)
    if np.any(~np.isfinite(save)):
        raise ValueError("save_at: times must be finite")
    return np.unique(np.concatenate([[0.0, t_end], save[(save > 0) & (save < t_end)]]))


def _stored_channels(system, fields) -> list:
    if fields is True:
        return list(system.channels)
    if fields is False or fields is None:
        return []
    stored = list(fields)
    for ch in stored:
        system.channel_index(ch)
    return stored


def _targets(system, save, t_end, beam_samples):
    """Output times (saves, plus the beams' sample grid) and the beam runner."""
    if not system.network.beams:
        return save, None
    from .beam import BeamRunner

    beams = BeamRunner(system)
    n_b = int(beam_samples)
    if n_b < 1:
        raise ValueError(f"beam_samples must be >= 1, got {beam_samples!r}")
    grid = np.linspace(0.0, t_end, n_b + 1)
    # beam times closer to a save time than a millionth of the spacing are that time
    idx = np.clip(np.searchsorted(save, grid), 1, save.size - 1)
    near = np.minimum(np.abs(grid - save[idx - 1]), np.abs(grid - save[idx]))
    return np.unique(np.concatenate([save, grid[near > 1e-6 * t_end / n_b]])), beams


class _Watch:
    """Progress bar and wall-time / step budgets of a run."""

    def __init__(self, stp, progress, t_end, wall_time, max_steps, t_wall0):
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=t_end, unit="s", unit_scale=True, desc="simulated time",
                            bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} s [{elapsed}<"
                                       "{remaining}, {postfix}]")
        self.wall_time, self.max_steps, self.t_wall0 = wall_time, max_steps, t_wall0
        self.last_t, self.t_last, self.steps_last = 0.0, _time.perf_counter(), 0
        if max_steps is not None:
            self.quota = max(1, min(int(stp.io[IO.MAX_STEPS]), int(max_steps)))
            stp.io[IO.MAX_STEPS] = self.quota
            stp._adaptive = False

    def on_budget(self, s):
        if self.bar is not None:
            now = _time.perf_counter()
            steps = int(s.cnt[CNT.STEPS])
            rate = (steps - self.steps_last) / max(now - self.t_last, 1e-9)
            self.bar.update(s.t - self.last_t)
            self.bar.set_postfix_str(f"{rate:.0f} steps/s")
            self.last_t, self.t_last, self.steps_last = s.t, now, steps
        if self.wall_time is not None and _time.perf_counter() - self.t_wall0 > self.wall_time:
            return False
        if self.max_steps is not None:
            done = int(s.cnt[CNT.STEPS])
            if done >= self.max_steps:
                return False
            # a call's quota counts step attempts (rejected ones too): the next one may
            # take no more than the steps left, so the run stops at max_steps exactly
            # (it took 64 for max_steps=37)
            s.io[IO.MAX_STEPS] = max(1, min(self.quota, int(self.max_steps) - done))
        return None

    def close(self):
        if self.bar is not None:
            self.bar.close()


class _Recording:
    """Where a run's states go: the start and the reached state (:meth:`record`), the
    interpolated outputs delivered by the stepper (:meth:`on_outputs`: the wanted ones
    kept, beams advanced through all of them), event saves (:mod:`peelnet.saving`)."""

    def __init__(self, system, stp, rec, snap, beams, save, fine, t_end):
        from .saving import is_member

        self.system, self.rec, self.snap, self.beams = system, rec, snap, beams
        self.stp = stp
        self._is_member = is_member
        self.saver = None
        if fine.size:
            from .saving import EVENT_WINDOW, MAX_EXTRA, EventSaver

            self.saver = EventSaver(stp, self.record_rows, save, fine,
                                    EVENT_WINDOW * t_end / max(save.size - 1, 1),
                                    MAX_EXTRA * save.size)
        self.save_arr = save            # (sorted, unique: _save_grid)
        # The start's row is held back to go in with the first batch of outputs (one
        # snapshot and one append for both: ~50 us of a 1 ms run) when nothing reads
        # the record before: no file written as the run goes, no event saver, no beams.
        # :meth:`done` (called on every way out of a run) puts it in if no batch came.
        self._hold = rec.path is None and self.saver is None and beams is None
        self._held = None

    def record_rows(self, T, Y, V, B, series, from_left=True):
        # a state saved at a jump is the one just before it: boundary values from the
        # left (the start is the consistent state after its jump: from the right)
        rec, system = self.rec, self.system
        if rec.t and T[0] <= rec.t[-1]:                 # a batch delivered again
            new = T > rec.t[-1]
            if not np.any(new):
                return
            T, Y, V, B = T[new], Y[new], V[new], B[new]
            series = {k: v[new] for k, v in series.items()}
        P = np.concatenate([Y[:, :system.n_p], system.bc_pressures_at(T, from_left)], axis=1)
        self._extend(T, P, V, B, series)

    def _extend(self, T, P, V, B, series):
        held, self._held = self._held, None
        if held is not None:
            if held[4].keys() == series.keys():
                T, P, V, B = (np.concatenate([h, x]) for h, x in zip(held, (T, P, V, B)))
                series = {k: np.concatenate([held[4][k], v]) for k, v in series.items()}
            else:
                self._extend(*held)
        p, a, nodep, q, valves = self.snap.rows(P)
        self.rec.extend(T, p, a, nodep, q, B, V.sum(axis=1), valves, series)

    def record(self, t, y, V, B, from_left=True):
        # a state that is not an interpolated output (the start, the reached state):
        # its boundary flows come from the edge flows (NaN here)
        series = self.beams.snapshot() if self.beams is not None else {}
        series["boundary/flow"] = np.full(B.size, np.nan)
        series = {k: np.asarray(v)[None] for k, v in series.items()}
        if self._hold:
            self._hold = False
            # (copies: the stepper's tables move on)
            self._held = (np.array([float(t)]), self.stp.pressures_ext(y, t, from_left)[None],
                          np.array(V, float)[None], np.array(B, float)[None], series)
            return
        self.record_rows(np.array([t]), np.asarray(y)[None], np.asarray(V)[None],
                         np.asarray(B)[None], series, from_left=from_left)

    def on_outputs(self, T, Y, V, B, Q, steps=None):
        # (steps: with save_at="steps", which rows are the steps' own states -- the
        # others are the beams' sample times)
        saver, beams = self.saver, self.beams
        if steps is not None:
            wanted = steps
        else:
            wanted = saver.wants(T) if saver is not None else \
                self._is_member(self.save_arr, T)
        series = {"boundary/flow": Q}
        if beams is not None:
            # the beams are advanced through every output (saves and beam samples); the
            # deflections are kept at the wanted ones
            snaps = []
            for r in range(T.size):
                if T[r] > beams.t:
                    beams.advance(float(T[r]), self.stp.pressures_ext(Y[r], float(T[r])))
                if wanted[r]:
                    snaps.append(beams.snapshot())
            if snaps:
                series.update({k: np.array([d[k] for d in snaps]) for k in snaps[0]})
            series = {k: (v if k.startswith("beam/") else v[wanted]) for k, v in series.items()}
        if not np.any(wanted):
            return
        if not wanted.all():        # (every output a save: the batch as it is)
            if beams is None:
                series = {k: v[wanted] for k, v in series.items()}
            T, Y, V, B = T[wanted], Y[wanted], V[wanted], B[wanted]
        if saver is not None:
            saver.on_outputs(T, Y, V, B, series)
        else:
            self.record_rows(T, Y, V, B, series)

    def done(self):
        if self.saver is not None:
            self.saver.finish()
        held, self._held = self._held, None
        if held is not None:
            self._extend(*held)


def _record_reached(stp, rec, record):
    """Save the last reached state when the run ends early (stop, failure, Ctrl-C)."""
    if rec.t and stp.t > rec.t[-1]:
        record(stp.t, stp.y, stp.volumes, stp.boundary_volumes)


def _finish(stp: Stepper, rec: Recorder, status: str, t_wall0: float) -> Result:
    stats = stp.stats()
    stats["setup_time"] = getattr(stp, "setup_time", 0.0)
    stats["wall_time"] = _time.perf_counter() - t_wall0
    stats["run_time"] = stats["wall_time"] - stats["compile_time"]
    stats["t_reached"] = stp.t
    stats["mass_balance_error"] = rec.mass_balance_error()
    stats["volume_defect"] = _volume_defect(stp)
    return rec.finish(status, stp.events(), stats)


def _volume_defect(stp: Stepper) -> float:
    """Relative difference between the booked volumes and those of the pressures at the
    last reached state (the Newton tolerance's trace)."""
    sysm = stp.system
    A = np.zeros(sysm.n_cells)
    call_kept(sysm.memo, cell_areas, kern_record(sysm), stp.pressures_ext(stp.y, stp.t), A)
    V = A * sysm.w
    Vb = stp.volumes[:sysm.n_cells]          # (chambers hold V = C p exactly)
    scale = max(float(np.abs(Vb).sum()), 1e-300)
    return float(np.abs(V - Vb).sum() / scale)


def _solver_error(stp: Stepper, status: int, res: Result) -> SolverError:
    wk = stp.work
    R = wk.R[:stp.system.n_p]          # (past n_p: the floating clusters' net residuals)
    scale = np.where(wk.scale > 0, wk.scale, 1.0)
    worst_i = int(np.argmax(np.abs(wk.err / scale))) if np.any(wk.err) else \
        int(np.argmax(np.abs(R)))
    where = stp.describe_unknown(worst_i)
    h = float(stp.st[ST.H])
    why = S.FAIL_TEXT.get(int(stp.ist[IST.FAIL_WHERE]), "")
    start = ""
    if stp.cnt[S.CNT.REINIT_FAIL] > 0 and stp.cnt[S.CNT.NREINIT] == 0:
        limit = max(int(stp.io[IO.MAXIT]), S.REINIT_MAXIT)
        start = (f" The consistent start (node pressures balanced against the cells) "
                 f"failed (Newton, at most {limit} iterations); the run went on from the "
                 f"initial state as given.")
    msg = (f"simulation failed at t = {stp.t:.6g} s: {S.STATUS_TEXT.get(status, status)}"
           f"{' (last: ' + why + ')' if why else ''}; last step size {h:.3g} s, worst "
           f"unknown {where}, last Newton increment {stp.st[ST.LAST_DX]:.3g} (error-norm "
           f"units), largest residual "
           f"{float(np.max(np.abs(R))) if R.size else 0.0:.3g} m^3.{start} The result up to "
           f"t = {res.t[-1] if res.t.size else 0:.6g} s (the last reached state included) "
           f"is attached as .result. Try a smaller first_step, a looser rtol, or "
           f"method='euler'.")
    return SolverError(msg, result=res, time=stp.t, step=h, worst=where,
                       residual=float(np.max(np.abs(R))) if R.size else None)
