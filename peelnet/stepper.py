r"""The time loop: adaptive implicit steps with Newton, in compiled code.

The discrete network is a DAE in conservative form: ``d/dt V(y) = F(y, t)`` for cells
(``V`` the stored volume), ``0 = F(y, t)`` for nodes. Each step is a BDF formula of
order ``k`` (1-5; order 1 is implicit Euler) on the actual past times,

    ``V(y_{n+1}) - Vhist = h_b F(y_{n+1})``,   ``h_b = 1 / sum_j 1/(t_{n+1} - t_{n+1-j})``,

solved by Newton. ``"bdf"`` varies the order (as DASSL and CVODE do), ``"bdf2"`` and
``"euler"`` fix it. Implicit Euler keeps the discrete maximum principle for any step;
BDF2-5 do not guarantee it (measured instead, ``benchmarks/stress.py``).

**Economics** (as in CVODE and IDA): the iteration matrix ``dV/dy - h_b dF/dy`` and its
factors are kept across Newton iterations and steps -- refreshed when ``h_b`` has
changed by more than ``DGMAX``, after ``MSBP`` steps, when the active set changed, or
when the iteration fails to converge with it; a correction computed with an old
``h_b`` is scaled by ``2 / (1 + h_b / h_b,J)`` (contraction at most
``|r - 1| / (r + 1)``, ``r = h_b / h_b,J``: ``tests/test_newton.py``). Convergence is
judged from the increments and their contraction rate; under storage booking (below)
the rate is kept across steps as in CVODE, under flux booking it is measured within
each solve (the looser Newton a kept rate allows leaves a defect which booking from
fluxes amplifies by step / cell time: 542 steps with 119 rejected against 314 with 3 on
the 64-cell channel).

**Exact mass balance under inexact Newton**, two ways (``Options.booking``):

- *storage booking* (default where a prescribed pressure drives an edge and no manifold
  cluster floats): every cell keeps the volume of its own accepted pressure; the
  boundary flows are those of the last evaluated iterate moved along its Newton
  increment, and the step's defect -- stored change minus boundary inflow summed over
  the network, where the interior fluxes cancel -- is booked into the prescribed-
  pressure boundaries in proportion to their flows. No residual beyond Newton's own
  (CVODE's count: 646 residuals against 1065 on the 64-cell channel at rtol 1e-4).
  A step that fails under it hands the next ``FLUX_STEPS`` steps to flux booking.
- *flux booking*: the stored volumes are booked from the fluxes of the last evaluated
  iterate, ``V_{n+1} = Vhist + h_b F`` for every cell, and the residual imbalance of
  every junction is booked into the cell of one of its peeling faces (or out through
  the boundary its manifolds reach; a floating manifold cluster books its net residual,
  summed by the kernel over the faces leaving it, into one cell); the pressures then
  agree with the booked volumes to the Newton tolerance (reported as ``volume_defect``).

Boundary volumes are integrated with the same formula either way, so ``sum V - sum B``
is invariant to round-off whatever the Newton tolerance.

**Outputs** are interpolated from the BDF polynomial of the step that passes them
(volumes and boundary volumes with the same weights, so the mass balance holds exactly
at saved times); only schedule breakpoints are landed on.

**Consistent re-initialisation**: at the start and after every jump of a boundary value
(declared, or located by the driver on a callable), the cell volumes are conserved, the
cell pressures follow from the area law under the new control pressures and the node
pressures from their balance (Newton with ``h_b = 0`` on the cells), and the history
restarts at order 1 with a short step. A valve slammed shut by a pressure step keeps
its fluid at first and pushes it out in the following steps.

:func:`advance` runs steps until ``t_stop``, a boundary value it needs from Python, a
full output or event buffer, a step budget, or a failure, and returns a status. All
loop state lives in the ``st``/``ist`` arrays, the history and the active set, so a
call resumes where the previous one returned; statistics live in ``cnt``.
"""

from __future__ import annotations

import math
from collections import namedtuple
from enum import IntEnum

import numpy as np

from numba import types as _types
from numba.typed import List as _List

from ._jit import as_struct, jit
from .faces import CHECK, edge_flux
from .gap import law_eval
from .kernels import assemble, assemble_step, law_at, schedule_value
from .linalg import back_substitute, factor, solve_nodes


def _layout(name, names):
    """An IntEnum of array slots generated from one list of names (``len()`` gives the
    array size; numba reads the members as constants)."""
    return IntEnum(name, names, start=0, module=__name__)


#: float options
FO = _layout("FO", "RTOL ATOL DT_MAX DT_MIN SAFETY FAC_MAX FAC_MIN KAPPA FLUSH H_RESTART "
                   "P_WET FIXED DGMAX REINIT_TOL")
#: integer options
IO = _layout("IO", "METHOD MAXIT REUSE MAX_STEPS N_CH_MON ACTIVE BUFFER MSBP ATOL_AUTO DEBUG "
                   "STORE_BOOK SAVE_STEPS")
#: float loop state
ST = _layout("ST", "T H H_KEEP ATOL_EFF PMAX FUN_T T_REQ LAST_ERR JAC_HB LAST_DX CRATE "
                   "UNBOOKED P_SCALE")
#: integer loop state
IST = _layout("IST", "NHIST JAC_VALID NEV ORDER CALL_STEPS FAIL_WHERE ACTIVE_CELLS KORD NSAME "
                     "NREJ_ROW ACT_VER JAC_VER JAC_STEP FUN_SIDE SIDE_REQ NEED_REINIT "
                     "OUT_NEXT OUT_N STORE_NOW FLUX_LEFT STEP_PENDING")
#: statistics
CNT = _layout("CNT", "STEPS REJECTED NEWTON NJAC NFAC NRES NFAIL NBREACH ORD1 ORD2 ORD3 ORD4 "
                     "ORD5 NREINIT REINIT_FAIL FULL_SET NINTERP NSTORE")

#: status codes of :func:`advance`
Status = _layout("Status", "DONE NEED_BC BUDGET FAIL_STEP FAIL_NONFINITE EVENTS_FULL OUT_FULL")
DONE, NEED_BC, BUDGET, FAIL_STEP, FAIL_NONFINITE, EVENTS_FULL, OUT_FULL = (
    Status.DONE, Status.NEED_BC, Status.BUDGET, Status.FAIL_STEP, Status.FAIL_NONFINITE,
    Status.EVENTS_FULL, Status.OUT_FULL)
STATUS_TEXT = {
    DONE: "reached the stop time",
    NEED_BC: "needs callable boundary values",
    BUDGET: "step budget of this call used",
    FAIL_STEP: "step size fell below the minimum (Newton or error test kept failing)",
    FAIL_NONFINITE: "non-finite values in the solution",
    EVENTS_FULL: "event buffer full",
    OUT_FULL: "output buffer full",
}
#: sides of a boundary value at a breakpoint
LEFT, RIGHT = 1, 0

#: where the last Newton failure happened (``IST.FAIL_WHERE``)
FAIL_TEXT = {0: "", 1: "singular iteration matrix", 2: "non-finite Newton increment",
             3: "Newton diverged", 4: "Newton did not converge in the iteration limit"}

#: method name -> highest BDF order (BDF1 is implicit Euler; "bdf" varies the order)
METHODS = {"euler": 1, "bdf2": 2, "bdf": 5}
#: history rows kept: the order-(k+1) error estimate of BDF-5 needs 7 past states
N_HIST = 7
#: active-set retries of one step before it is redone on the full set
MAX_BREACH = 4

#: A cell counts as wet for front tracking above this fraction of the pressure at the
#: channel end being filled: it skips the partly filled front cell and its precursor,
#: whose p^3 lies below the linear front profile (:func:`_front_of` places the front
#: from the cell two behind the last wet one and the fluid beyond it;
#: ``benchmarks/front_estimate.py`` measured 0.03 and 0.1 alike, 0.3 worse at 32-64 cells).
FRONT_REL = 0.03
#: The front monitor places the front by its volume rule (:func:`_front_of`) once the
#: first dry cell is this many cells from the channel's other end, and by the cheaper
#: ``p^3`` rule before (the volume rule's Newton made the 120-array 7% slower when run
#: for every channel at every step). Before, the monitor only has to know that the
#: front has not arrived, and the ``p^3`` rule, capped at the first dry cell, cannot
#: say it has; the arrival time is then found by the volume rule alone, on the step's
#: polynomial (:func:`_event_time`).
FRONT_NEAR = 4

Work = namedtuple("Work", ["P", "q", "F", "dF", "V", "dV", "bflux", "cu", "cG", "cJ", "Jd",
                           "R", "dx", "y", "ypred", "err", "Vhist", "scale", "ydot",
                           "funvals", "bvals", "bnew", "dVJ", "dVcJ", "inc", "bq"])
Sched = namedtuple("Sched", ["offs", "times", "left", "right", "is_fun", "n_dir", "bps",
                             "bp_jump", "bk_ok"])
Hist = namedtuple("Hist", ["Y", "Tn", "Vh", "Bh"])
#: outputs: all requested times, and a buffer of rows (time, pressures, booked volumes,
#: boundary volumes, boundary flows, and the row's kind: OUT_INTERP for a requested time,
#: interpolated; OUT_STEP for an accepted step's own state, with ``IO.SAVE_STEPS``)
#: drained by the driver
Out = namedtuple("Out", ["times", "T", "Y", "V", "B", "Q", "kind"])
OUT_INTERP, OUT_STEP = 0, 1
Mon = namedtuple("Mon", ["ch_off", "z_end", "cell_z", "end_s", "end_e", "k_s", "k_e",
                         "f_s", "f_e", "done_s", "done_e", "ev_t", "ev_kind", "ev_elem",
                         # valves: centre cell, control slot, squeeze, law constants, floor,
                         # closure thresholds (closed at >= v_close, open again at <= v_open)
                         "v_cell", "v_ctrl", "v_beta", "v_U0", "v_alpha", "v_Uc", "v_Ul",
                         "v_close", "v_open", "v_state", "v_prev"])

#: event kinds written by the monitor
EV_FRONT_FROM_START, EV_FRONT_FROM_END, EV_VALVE_CLOSED, EV_VALVE_OPENED = range(4)


def make_work(system, n_fun_vals: int) -> Work:
    n_p = system.n_p
    K = system.kern
    nnz = system.nnz
    n_dir = len(system.dirichlet)
    z = lambda k: np.zeros(k)  # noqa: E731
    return Work(P=z(n_p + n_dir), q=z(len(system.flows)), F=z(n_p), dF=z(nnz),
                V=z(n_p), dV=z(nnz), bflux=z(system.n_bnd), cu=z(K.n_cells),
                cG=z(K.n_cells), cJ=z(K.n_cells), Jd=z(nnz), R=z(n_p + len(system.clusters)),
                dx=z(n_p), y=z(n_p),
                ypred=z(n_p), err=z(n_p), Vhist=z(n_p), scale=z(n_p), ydot=z(n_p),
                funvals=z(max(n_fun_vals, 0)), bvals=z(system.n_bnd), bnew=z(system.n_bnd),
                dVJ=z(K.n_cells), dVcJ=z(K.n_cells), inc=z(n_p), bq=z(system.n_bnd))


def make_out(times, n_p, n_cells, n_bnd, budget_floats=2_000_000, steps=False) -> Out:
    """Output buffer for the interpolated states at ``times`` (sorted), and with ``steps``
    for the state of every step (a buffer of up to 4096 rows either way, drained when
    full)."""
    row = 2 * n_p + n_bnd + 1
    want = 4096 if steps else (len(times) or 1)
    n_buf = int(max(1, min(4096, budget_floats // max(row, 1), want)))
    return Out(times=np.ascontiguousarray(times, dtype=float), T=np.zeros(n_buf),
               Y=np.zeros((n_buf, n_p)), V=np.zeros((n_buf, n_p)),
               B=np.zeros((n_buf, n_bnd)), Q=np.zeros((n_buf, n_bnd)),
               kind=np.zeros(n_buf, np.int64))


# ---------------------------------------------------------------------------------------
# small compiled helpers
# ---------------------------------------------------------------------------------------

# Typed lists for reset_tables, made and filled in compiled code: made from Python, a
# typed list compiles numba's own (uncached) list helpers in every new process -- 0.8 s
# in the second run of a system (the first reset of its kept tables), measured.

@jit
def float_views():
    """An empty typed list of flat float64 arrays."""
    return _List.empty_list(_types.float64[::1])


@jit
def int_views():
    """An empty typed list of flat int64 arrays."""
    return _List.empty_list(_types.int64[::1])


@jit
def push_view(views, a):
    """Append flat array ``a`` to typed list ``views``."""
    views.append(a)


@jit
def reset_tables(fz, iz, fd, fs, id_, is_):
    """Zero the arrays of ``fz`` (float64) and ``iz`` (int64), copy ``fs[k]`` into
    ``fd[k]`` and ``is_[k]`` into ``id_[k]`` (typed lists of flat views): the reset of a
    kept set of work tables in one call (``transient._StepperTemplate``)."""
    for a in fz:
        a[:] = 0.0
    for a in iz:
        a[:] = 0
    for k in range(len(fd)):
        fd[k][:] = fs[k]
    for k in range(len(id_)):
        id_[k][:] = is_[k]


@jit
def _fill_bc(S, Wk, n_p, t, from_left):
    """Boundary values at ``t`` (the limit from the left at a knot when ``from_left``);
    callables come from ``Wk.funvals``, filled by the driver for that time and side."""
    is_fun, bvals, P, q = S.is_fun, Wk.bvals, Wk.P, Wk.q
    n_dir = S.n_dir
    for b in range(is_fun.size):
        if is_fun[b]:
            v = Wk.funvals[b]
        else:
            v = schedule_value(S.offs, S.times, S.left, S.right, b, t, from_left)
        bvals[b] = v
        if b < n_dir:
            P[n_p + b] = v
        else:
            q[b - n_dir] = v


@jit
def _needs_bc(S, st, ist, t, side):
    """Do callables need evaluating at ``(t, side)``? Sets the request if so."""
    for b in range(S.is_fun.size):
        if S.is_fun[b]:
            if st[ST.FUN_T] == t and ist[IST.FUN_SIDE] == side:
                return False
            st[ST.T_REQ] = t
            ist[IST.SIDE_REQ] = side
            return True
    return False


@jit
def _wrms(x, scale, n):
    s = 0.0
    for i in range(n):
        r = x[i] / scale[i]
        s += r * r
    return math.sqrt(s / max(n, 1))


@jit
def _touch(K, A, c, end, B):
    """Make ``B`` cells at end ``end`` (0 start, 1 end) of channel ``c`` active; returns
    whether anything changed."""
    n = K.ch_off[c + 1] - K.ch_off[c]
    if K.ch_fixed[c] == 1:
        return False
    lo = A.lo[c]
    hi = A.hi[c]
    empty = hi <= lo
    if end == 0:
        if empty:
            A.lo[c] = 0
            A.hi[c] = min(n, B)
            return True
        if lo != 0:
            A.lo[c] = 0
            return True
        return False
    if empty:
        A.lo[c] = max(0, n - B)
        A.hi[c] = n
        return True
    if hi != n:
        A.hi[c] = n
        return True
    return False


@jit
def _nodes_follow(K, A, P, B):
    """Node activity from the channels, and channel ends from the nodes, until settled.

    A free node takes part when it is on a manifold, is fed by a source (a flow inlet,
    or a node a flow inlet reaches over manifolds and check valves, ``K.node_fed``), is
    under pressure, or an active channel range reaches it. A node under pressure, or
    fed, makes the ``B`` end cells of its channels active, since it can push fluid into
    them; a node at zero pressure cannot, and leaves dry channels alone. (Before
    ``node_fed``, a pump into a manifold into a dry channel left the channel dry: the
    pumped volume was lost and the run reported a mass balance error of 1.)
    """
    n_ch = K.ch_off.size - 1
    nc = K.n_cells
    for j in range(A.node_on.size):
        on = K.node_lin[j] == 1 or P[nc + j] != 0.0 or K.node_C[j] > 0.0
        A.node_on[j] = 1 if on else 0
        if K.node_fed[j] == 1:
            A.node_on[j] = 1
    for _ in range(n_ch + 2):
        changed = False
        for c in range(n_ch):
            n = K.ch_off[c + 1] - K.ch_off[c]
            ju = K.ch_ujn[c]
            jv = K.ch_vjn[c]
            if A.hi[c] > A.lo[c]:
                if A.lo[c] == 0 and ju >= 0 and A.node_on[ju] == 0:
                    A.node_on[ju] = 1
                    changed = True
                if A.hi[c] == n and jv >= 0 and A.node_on[jv] == 0:
                    A.node_on[jv] = 1
                    changed = True
            if ju >= 0 and (P[nc + ju] != 0.0 or K.node_fed[ju] == 1) and _touch(K, A, c, 0, B):
                changed = True
            if jv >= 0 and (P[nc + jv] != 0.0 or K.node_fed[jv] == 1) and _touch(K, A, c, 1, B):
                changed = True
        if not changed:
            break


@jit
def _set_active(K, A, P, io, ist):
    """Active set of the coming step from the current pressures ``P`` (and the boundary
    values at the step's end): the nonzero cells of each channel plus ``B`` dry cells on
    either side, the end cells next to a node under pressure, every node on a manifold,
    a source, or a channel that reaches it. Channels with valves or a pre-wet gap stay
    fully active. The set only grows (by ``2 B`` cells beyond what is needed, so that it
    changes every few cells the front moves, not every step: a changed set costs a new
    iteration matrix); ``IST.ACT_VER`` counts its changes. With the active set switched
    off, everything is active."""
    B = io[IO.BUFFER]
    n_ch = K.ch_off.size - 1
    for c in range(n_ch):
        A.lo0[c] = A.lo[c]
        A.hi0[c] = A.hi[c]
    for j in range(A.node_on.size):
        A.on0[j] = A.node_on[j]
    if io[IO.ACTIVE] == 0:
        for c in range(n_ch):
            A.lo[c] = 0
            A.hi[c] = K.ch_off[c + 1] - K.ch_off[c]
        for j in range(A.node_on.size):
            A.node_on[j] = 1
    else:
        for c in range(n_ch):
            o = K.ch_off[c]
            n = K.ch_off[c + 1] - o
            if K.ch_fixed[c] == 1:
                A.lo[c] = 0
                A.hi[c] = n
                continue
            i0 = -1
            for i in range(n):
                if P[o + i] != 0.0:
                    i0 = i
                    break
            lo = n
            hi = 0
            if i0 >= 0:
                i1 = i0
                for i in range(n - 1, i0 - 1, -1):
                    if P[o + i] != 0.0:
                        i1 = i
                        break
                lo = max(0, i0 - B)
                hi = min(n, i1 + 1 + B)
            us = K.ch_uslot[c]
            vs = K.ch_vslot[c]
            if us >= 0 and P[us] != 0.0:
                lo = 0
                hi = max(hi, min(n, B))
            if vs >= 0 and P[vs] != 0.0:
                hi = n
                lo = min(lo, max(0, n - B))
            lo0 = A.lo0[c]
            hi0 = A.hi0[c]
            if hi <= lo:
                lo = lo0
                hi = hi0
            elif hi0 > lo0:
                if lo < lo0:
                    lo = max(0, lo - 2 * B)
                else:
                    lo = lo0
                if hi > hi0:
                    hi = min(n, hi + 2 * B)
                else:
                    hi = hi0
            if hi <= lo:
                lo = 0
                hi = 0
            A.lo[c] = lo
            A.hi[c] = hi
        _nodes_follow(K, A, P, B)
    changed = False
    for c in range(n_ch):
        if A.lo[c] != A.lo0[c] or A.hi[c] != A.hi0[c]:
            changed = True
            break
    if not changed:
        for j in range(A.node_on.size):
            if A.node_on[j] != A.on0[j]:
                changed = True
                break
    if changed or ist[IST.ACT_VER] == 0:
        ist[IST.ACT_VER] += 1
        _build_faces(K, A)
    total = 0
    for c in range(n_ch):
        total += A.hi[c] - A.lo[c]
    return total


@jit
def _build_faces(K, A):
    """The list of active faces: faces inside each channel's active range, its node
    faces when the range reaches the channel ends, and every manifold."""
    n_ch = K.ch_off.size - 1
    k = 0
    for c in range(n_ch):
        n = K.ch_off[c + 1] - K.ch_off[c]
        lo = A.lo[c]
        hi = A.hi[c]
        if hi <= lo:
            continue
        f0 = K.ch_face0[c]
        hu = K.ch_hasu[c]
        if lo == 0 and hu == 1:
            A.faces[k] = f0
            k += 1
        for i in range(lo + 1, hi):
            A.faces[k] = f0 + hu + i - 1
            k += 1
        if hi == n and K.ch_hasv[c] == 1:
            A.faces[k] = f0 + hu + n - 1
            k += 1
    for j in range(K.lin_faces.size):
        A.faces[k] = K.lin_faces[j]
        k += 1
    A.nf[0] = k


@jit
def _breach(K, A, y, P, thr, B, ist):
    """After a step: is pressure above ``thr`` at the edge of the active set (where the
    sealed boundary of the set would have let fluid through)? Extends the set there and
    returns True, so the step is redone."""
    n_ch = K.ch_off.size - 1
    nc = K.n_cells
    any_ = False
    for c in range(n_ch):
        if K.ch_fixed[c] == 1:
            continue
        o = K.ch_off[c]
        n = K.ch_off[c + 1] - o
        lo = A.lo[c]
        hi = A.hi[c]
        if hi > lo:
            if lo > 0 and abs(y[o + lo]) > thr:
                A.lo[c] = max(0, lo - 2 * B)
                any_ = True
            if hi < n and abs(y[o + hi - 1]) > thr:
                A.hi[c] = min(n, hi + 2 * B)
                any_ = True
        us = K.ch_uslot[c]
        vs = K.ch_vslot[c]
        pu = 0.0 if us < 0 else (y[us] if us < K.n_p else P[us])
        pv = 0.0 if vs < 0 else (y[vs] if vs < K.n_p else P[vs])
        if us >= 0 and abs(pu) > thr and _touch(K, A, c, 0, B):
            any_ = True
        if vs >= 0 and abs(pv) > thr and _touch(K, A, c, 1, B):
            any_ = True
    if any_:
        for j in range(A.node_on.size):
            if y[nc + j] != 0.0:
                P[nc + j] = y[nc + j]
        _nodes_follow(K, A, P, B)
        _build_faces(K, A)
        ist[IST.ACT_VER] += 1
    return any_


@jit
def _inverse_J(target, U0, alpha, Uc, Jc, Ic, thin, guess):
    """Pressure whose Kirchhoff integral J equals ``target`` (bracketing Newton)."""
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
    for _ in range(200):
        r = law_eval(p, 0.0, U0, alpha, 0.0, Uc, Jc, Ic, thin)
        f = r[4] - target
        if f == 0.0:
            return p
        if f < 0.0:
            lo = p
        else:
            hi = p
        d = r[3] * alpha
        pn = p - f / d if d > 0.0 else 0.5 * (lo + hi)
        if not (lo < pn < hi):
            pn = 0.5 * (lo + hi)
        if abs(pn - p) <= 4e-16 * abs(pn) or hi - lo <= 4e-16 * max(abs(lo), abs(hi)):
            return pn
        p = pn
    return p


@jit
def _kirchhoff_target(K, j, p, dxi, gmin):
    """Potential-space increment at free node ``j`` for the linear step ``dxi``:
    ``Phi^-1(Phi(p) + K(p) dxi) - p`` in the law of the node's most conductive peeling
    face at ``p``, and that face's conductance; ``nan`` when the node has none (or only
    valve laws), or when it conducts no more than ``gmin`` (then nothing is inverted)."""
    best = -1.0
    l = -1
    for k in range(K.node_face_off[j], K.node_face_off[j + 1]):
        f = K.node_face[k]
        lf = K.face_law[f]
        if K.law_Ul[lf] > 0.0:
            continue            # valve laws: no plain potential to invert
        r = law_eval(p, 0.0, K.law_U0[lf], K.law_alpha[lf], 0.0, K.law_Uc[lf],
                     K.law_Jc[lf], K.law_Ic[lf], K.law_thin[lf])
        g = K.law_k[lf] * r[3] / K.face_d[f]
        if g > best:
            best = g
            l = lf
    if l < 0 or not best > gmin:
        return np.nan, best
    r = law_eval(p, 0.0, K.law_U0[l], K.law_alpha[l], 0.0, K.law_Uc[l], K.law_Jc[l],
                 K.law_Ic[l], K.law_thin[l])
    target = r[4] + r[3] * K.law_alpha[l] * dxi
    if not target > 0.0:
        return np.nan, best
    pn = _inverse_J(target, K.law_U0[l], K.law_alpha[l], K.law_Uc[l], K.law_Jc[l],
                    K.law_Ic[l], K.law_thin[l], p + dxi)
    return pn - p, best


@jit
def _kirchhoff_update(K, LP, A, y, dx):
    """Newton update of node pressures set by peeling channels, taken in potential space.

    The linear step ``dp`` becomes ``p_new = Phi^-1(Phi(p) + K(p) dp)`` in the law of
    the node's most conductive channel at ``p`` (same first order, so quadratic
    convergence is kept): a node fed into dry channels, where ``K(p) ~ 0`` and the
    plain update overshoots by orders of magnitude, lands near the right potential at
    once; from above, where the flux into a dry channel grows like ``p^4``, the plain
    update closed only a quarter of the way per iteration (a leaky pump's junction at
    2.5 MPa over a channel at a 1e-13 m contact gap failed to start). This applies to
    free nodes with peeling channels -- to one also on manifolds while its channel
    conducts more than they do together (``K.node_glin``; not on a check valve: a node
    joined only by channels and check valves is balanced exactly, see
    :func:`_clip_nodes`, one also on a manifold keeps the plain update) -- and to the common
    pressure of each floating manifold cluster (its manifolds cancel in the cluster's
    balance, so channels set it): the member with the most conductive channel gives the
    shift, which every member takes. ``dx`` is overwritten with the actual increments.
    """
    nc = K.n_cells
    for j in range(K.node_law.size):
        if K.node_law[j] < 0 or A.node_on[j] == 0 or K.node_clu[j] >= 0:
            continue
        i = nc + j
        d, _ = _kirchhoff_target(K, j, y[i], dx[i], K.node_glin[j])
        if np.isfinite(d):
            dx[i] = d
    for c in range(LP.cl_root.size):
        best = -1.0
        shift = 0.0
        for k in range(LP.cl_off[c], LP.cl_off[c + 1]):
            j = LP.cl_mem[k]
            i = nc + j
            d, g = _kirchhoff_target(K, j, y[i], dx[i], -1.0)
            if np.isfinite(d) and g > best:
                best = g
                shift = d - dx[i]
        if best > 0.0:
            for k in range(LP.cl_off[c], LP.cl_off[c + 1]):
                dx[nc + LP.cl_mem[k]] += shift


@jit
def _clip_nodes(K, LP, A, Wk, y, n_p):
    """Discrete maximum principle at free junctions joined only by peeling channels and
    check valves (``K.node_clip``), inside each Newton iterate.

    Such a node stores nothing and every face flux has the sign of its pressure
    difference, so its balanced pressure lies between the lowest and highest of its
    neighbours (flow inlets excepted), and its inflow falls with its pressure. Between
    nearly dry cells, or behind a closed check valve, the balance is flat
    (conductances ~1e-30, or the valve's leak): a Newton iterate can leave that range by
    tens of kPa with a residual of 1e-29 m^3 and look converged, or diverge, or creep
    (behind a valve: 1e10 error-norm units per step, measured). An iterate that leaves
    the range -- and every node on a check valve -- is balanced exactly in it, given its
    neighbours (bracketed, :func:`_node_root`); projecting it onto the bound instead
    held it there for many iterations (a serpentine of dry channels filling through its
    junctions failed at 4 of 12 segment/tolerance pairs). An iterate in range is kept:
    balancing every one exactly changed nothing in accuracy and took the valve cascade
    3142 steps instead of 2985 (each root ~20 inflow evaluations). The increment that
    counts for convergence is the one taken.
    """
    nc = K.n_cells
    n_valve = 0
    for j in range(K.node_law.size):
        if K.node_clip_off[j + 1] == K.node_clip_off[j] or A.node_on[j] == 0 or \
                K.node_src[j] != 0:
            continue
        i = nc + j
        lo, hi, valve = _clip_range(K, Wk, y, j, n_p)
        if not lo <= hi:
            continue
        n_valve += 1 if valve else 0
        if not valve and lo <= y[i] <= hi:
            continue                    # (Newton's iterate in range: kept)
        v = _node_root(K, A, LP, Wk, y, j, lo, hi, n_p)
        prev = y[i] - Wk.dx[i]
        Wk.inc[i] = v - prev
        Wk.dx[i] = v - prev              # (y - dx stays the previous iterate)
        y[i] = v
    if n_valve < 2:
        return
    # valve nodes next to each other (valves in series): their exact balances are
    # coupled, so the sweep is repeated over them (nonlinear Gauss-Seidel) until none
    # moves -- one sweep left the pair off by the valve's whole opening and Newton
    # diverged (measured: a source through two check valves into a dry channel)
    for sweep in range(50):
        moved = 0.0
        for j in range(K.node_law.size):
            if K.node_clip_off[j + 1] == K.node_clip_off[j] or A.node_on[j] == 0 or \
                    K.node_src[j] != 0:
                continue
            i = nc + j
            lo, hi, valve = _clip_range(K, Wk, y, j, n_p)
            if not (valve and lo <= hi):
                continue
            v = _node_root(K, A, LP, Wk, y, j, lo, hi, n_p)
            moved = max(moved, abs(v - y[i]) / max(abs(v), 1.0))
            Wk.inc[i] += v - y[i]        # (still measured from the previous iterate)
            Wk.dx[i] += v - y[i]
            y[i] = v
        if moved <= 1e-14:
            break


@jit
def _clip_range(K, Wk, y, j, n_p):
    """Lowest and highest neighbour of free node ``j`` over ``K.node_clip``, and whether
    one of those faces is a check valve."""
    i = K.n_cells + j
    lo = np.inf
    hi = -np.inf
    valve = False
    for k in range(K.node_clip_off[j], K.node_clip_off[j + 1]):
        f = K.node_clip[k]
        o = K.face_L[f] if K.face_R[f] == i else K.face_R[f]
        v = y[o] if o < n_p else Wk.P[o]
        lo = min(lo, v)
        hi = max(hi, v)
        valve = valve or K.face_kind[f] == CHECK
    return lo, hi, valve


@jit
def _node_inflow(K, Wk, y, j, p, n_p):
    """Net inflow (m^3/s) into free node ``j`` at pressure ``p`` through the faces of
    ``K.node_clip`` (peeling channels and check valves), its neighbours at ``y``."""
    i = K.n_cells + j
    tot = 0.0
    for k in range(K.node_clip_off[j], K.node_clip_off[j + 1]):
        tot += _face_inflow(K, Wk, y, K.node_clip[k], i, p, 0.0, -1, n_p)
    return tot


@jit
def _face_inflow(K, Wk, y, f, i, p, s, clu, n_p):
    """Inflow (m^3/s) into unknown ``i`` through face ``f`` with ``i`` at pressure
    ``p`` and the other side at ``y`` (plus ``s`` when it is a free node of cluster
    ``clu``)."""
    L = K.face_L[f]
    R = K.face_R[f]
    nc = K.n_cells
    if L == i:
        pL = p
        pR = y[R] if R < n_p else Wk.P[R]
        if clu >= 0 and nc <= R < n_p and K.node_clu[R - nc] == clu:
            pR += s
    else:
        pR = p
        pL = y[L] if L < n_p else Wk.P[L]
        if clu >= 0 and nc <= L < n_p and K.node_clu[L - nc] == clu:
            pL += s
    l = K.face_law[f]
    if l < 0:
        q = edge_flux(K.face_kind[f], K.face_cond[f], pL - pR, K.face_crack[f],
                      K.face_band[f])[0]
    else:
        c = K.face_ctrl[f]
        pc = 0.0
        if c >= 0:
            pc = y[c] if c < n_p else Wk.P[c]
        a = law_at(K, l, pL, pc, K.face_beta[f])
        b = law_at(K, l, pR, pc, K.face_beta[f])
        q = K.law_k[l] / K.law_alpha[l] * (a[4] - b[4]) / K.face_d[f]
    return q if R == i else -q


@jit
def _cluster_inflow(K, A, LP, Wk, y, c, s, n_p):
    """Net inflow (m^3/s) into floating cluster ``c`` with every member's pressure
    shifted by ``s``: its flow inlets plus its active faces to the rest (the manifolds
    inside cancel)."""
    nc = K.n_cells
    tot = 0.0
    for k in range(LP.cl_off[c], LP.cl_off[c + 1]):
        j = LP.cl_mem[k]
        i = nc + j
        for m in range(K.src_row.size):
            if K.src_row[m] == i:
                tot += Wk.q[m]
        for kk in range(K.node_all_off[j], K.node_all_off[j + 1]):
            f = K.node_all[kk]
            if K.face_clu[f] == 1:
                continue
            o = K.face_L[f] if K.face_R[f] == i else K.face_R[f]
            if o < nc:
                ch = LP.cell_ch[o]
                loc = o - K.ch_off[ch]
                if not A.lo[ch] <= loc < A.hi[ch]:
                    continue                  # (sealed: the cell is not active)
            tot += _face_inflow(K, Wk, y, f, i, y[i] + s, s, c, n_p)
    return tot


@jit
def _cluster_roots(K, LP, A, Wk, y, n_p):
    """The common pressure of each floating manifold cluster, balanced exactly given
    the rest (bracketed Illinois on the shift ``s`` of all its members; the inflow falls
    as ``s`` rises). Its balance against dry channels is flat: fed by a pump -- a
    3.9e-12 m^3/(Pa s) manifold against a dry end face of 2.6e-38 at a 1e-13 m contact
    gap -- Newton left the cluster at zero pressure while the pumped volume was booked
    into the cells; the middle manifold of a two-stage ladder filling from dry took
    common pressures of -2 kPa to -1e20 Pa between 30 kPa and 0 (1722 steps to 1 s,
    and stalled once the steps were booked from the converged iterate; 259 steps with
    this). The shift goes to ``Wk.inc``."""
    nc = K.n_cells
    for c in range(LP.cl_root.size):
        on = False
        ref = 0.0
        for k in range(LP.cl_off[c], LP.cl_off[c + 1]):
            j = LP.cl_mem[k]
            on = on or A.node_on[j] != 0
            ref = max(ref, abs(y[nc + j]))
        if not on:
            continue
        f0 = _cluster_inflow(K, A, LP, Wk, y, c, 0.0, n_p)
        if f0 == 0.0:
            continue
        # bracket: the inflow falls with s
        step = max(ref, Wk.scale[nc + LP.cl_root[c]], 1.0)
        lo = 0.0
        flo = f0
        hi = 0.0
        fhi = f0
        ok = False
        for it in range(80):
            if f0 > 0.0:
                hi = step
                fhi = _cluster_inflow(K, A, LP, Wk, y, c, hi, n_p)
                if fhi <= 0.0:
                    ok = True
                    break
                lo, flo = hi, fhi
            else:
                lo = -step
                flo = _cluster_inflow(K, A, LP, Wk, y, c, lo, n_p)
                if flo >= 0.0:
                    ok = True
                    break
                hi, fhi = lo, flo
            step *= 2.0
        if not ok:
            continue
        s = _illinois(K, A, LP, Wk, y, c, -1, lo, flo, hi, fhi, ref, n_p)
        for k in range(LP.cl_off[c], LP.cl_off[c + 1]):
            i = nc + LP.cl_mem[k]
            y[i] += s
            Wk.inc[i] += s
            Wk.dx[i] += s                # (y - dx stays the previous iterate)


@jit
def _node_root(K, A, LP, Wk, y, j, lo, hi, n_p):
    """The pressure in ``[lo, hi]`` that balances free node ``j`` (its inflow falls with
    its pressure): Illinois regula falsi, bisection where it stalls, to round-off."""
    flo = _node_inflow(K, Wk, y, j, lo, n_p)
    if flo <= 0.0:
        return lo
    fhi = _node_inflow(K, Wk, y, j, hi, n_p)
    if fhi >= 0.0:
        return hi
    return _illinois(K, A, LP, Wk, y, -1, j, lo, flo, hi, fhi, 0.0, n_p)


@jit
def _illinois(K, A, LP, Wk, y, c, j, lo, flo, hi, fhi, ref, n_p):
    """The root of a falling balance bracketed by ``lo`` (inflow ``flo > 0``) and ``hi``
    (``fhi < 0``): Illinois regula falsi, bisection every third step, to round-off (of
    ``max(|lo|, |hi|, ref)``). The balance is free node ``j``'s inflow at a pressure
    (``c < 0``, :func:`_node_inflow`) or floating cluster ``c``'s at a common shift
    (:func:`_cluster_inflow`)."""
    side = 0
    for it in range(200):
        if it % 3 == 2:
            m = 0.5 * (lo + hi)
        else:
            m = (lo * fhi - hi * flo) / (fhi - flo)
            if not (lo < m < hi):
                m = 0.5 * (lo + hi)
        if not (lo < m < hi):
            break
        if c >= 0:
            fm = _cluster_inflow(K, A, LP, Wk, y, c, m, n_p)
        else:
            fm = _node_inflow(K, Wk, y, j, m, n_p)
        if fm == 0.0:
            return m
        if fm > 0.0:
            lo, flo = m, fm
            if side == 1:
                fhi *= 0.5
            side = 1
        else:
            hi, fhi = m, fm
            if side == -1:
                flo *= 0.5
            side = -1
        if hi - lo <= 4e-16 * max(abs(lo), abs(hi), ref):
            break
    return lo if flo < -fhi else hi


@jit
def _zero_inactive(K, A, y):
    """Inactive cells hold exactly zero (the predictor may have left round-off)."""
    n_ch = K.ch_off.size - 1
    for c in range(n_ch):
        o = K.ch_off[c]
        n = K.ch_off[c + 1] - o
        for i in range(o, o + A.lo[c]):
            y[i] = 0.0
        for i in range(o + A.hi[c], o + n):
            y[i] = 0.0


@jit
def _ydot(K, LP, LW, Wk, cnt, n_p):
    """y' at the current P (cells: F / V'; nodes: 0) for the restart error estimate."""
    assemble(K, Wk.P, Wk.q, True, Wk.F, Wk.dF, Wk.V, Wk.dV, Wk.bflux, Wk.cu, Wk.cG, Wk.cJ)
    cnt[CNT.NRES] += 1
    for i in range(K.n_cells):
        Wk.ydot[i] = Wk.F[i] / Wk.dV[K.cell_pos[i, 0]]
    for i in range(K.n_cells, n_p):
        C = K.node_C[i - K.n_cells]
        Wk.ydot[i] = Wk.F[i] / C if C > 0.0 else 0.0


@jit
def _front_h_inverse(r):
    """The ``x >= 0`` with ``h(x) = x^(4/3) / ((x + 1)^(4/3) - x^(4/3)) = r``: the fluid
    beyond a cell, in units of the cell's own (pressure x width), as a function of the
    front's distance beyond that cell in cell widths, for ``p = c d^(1/3)``. ``h`` rises
    from 0 like ``x^(4/3)`` and like ``3x/4 - 1/8`` for large ``x``; Newton, kept inside
    its bracket by bisection."""
    if not r > 0.0:
        return 0.0
    lo, hi = 0.0, 4.0 * (r + 1.0)
    x = r ** 0.75 if r < 0.5 else (r + 0.125) / 0.75
    for _ in range(60):
        a = np.cbrt(x)
        b = np.cbrt(x + 1.0)
        ba = 1.0 / (a * a + a * b + b * b)       # b - a, without cancellation (b^3 - a^3 = 1)
        N = x * a
        D = b + x * ba                           # (x + 1) b - x a
        f = N / D - r
        if f > 0.0:
            hi = x
        else:
            lo = x
        df = (4.0 / 3.0) * (a * D - N * ba) / (D * D)
        xn = x - f / df if df > 0.0 else 0.5 * (lo + hi)
        if not (lo < xn < hi):
            xn = 0.5 * (lo + hi)
        if abs(xn - x) <= 1e-14 * x:
            return xn
        x = xn
    return x


@jit
def _front_of(P, o, e, z, W, k, from_start, pwet, volume):
    """Sub-cell front position from the channel start, given the first dry cell ``k``
    (counted from the filling end).

    Near a porous-medium front ``p = c d^(1/3)`` (``d`` the distance to the front; any
    law with ``K ~ p^3`` as ``p -> 0``). With three or more wet cells the front is placed
    so that this profile holds cell ``i`` -- two behind the last wet one -- at its (cell
    average) pressure and ``sum max(p_j, 0) w_j`` beyond it, up to the first cell at or
    below ``pwet``, exactly (:func:`_front_h_inverse`; that sum is the fluid beyond,
    over the area's slope, where the area is linear in ``p``: not inside a valve's
    span). Measured on the dry single channel (``benchmarks/front_estimate.py``) this is
    3-12x closer to the exact front than extrapolating ``p^3`` through the last two wet
    cells, which is kept for one or two wet cells and for ``volume=False`` (the
    monitor's choice while the front is far from the channel's other end), capped at
    the far face of the first dry cell: two wet cells of nearly equal pressure -- an
    inflated valve span -- extrapolate without bound (a false arrival at 0.57 L, and
    the real one lost). Beyond the channel when every cell is wet.
    """
    if from_start:
        if k == 0:
            return 0.0
        if k >= 3 and volume:
            i = o + k - 3
            vt = 0.0
            for j in range(i + 1, e):
                if j >= o + k and not P[j] > pwet:
                    break
                vt += max(P[j], 0.0) * W[j]
            return z[i] + 0.5 * W[i] + _front_h_inverse(vt / (P[i] * W[i])) * W[i]
        a = o + k - 1
        va = P[a] ** 3
        if k >= 2:
            vb = P[a - 1] ** 3
            if vb > va:
                f = z[a] + (z[a] - z[a - 1]) * va / (vb - va)
                if a + 1 < e:
                    f = min(f, z[a + 1] + 0.5 * W[a + 1])    # the first dry cell's far face
                return f
        return z[a] + 0.5 * W[a]
    if k == 0:
        return z[e - 1] + 0.5 * W[e - 1]
    if k >= 3 and volume:
        i = e - k + 2
        vt = 0.0
        for j in range(i - 1, o - 1, -1):
            if j < e - k and not P[j] > pwet:
                break
            vt += max(P[j], 0.0) * W[j]
        return z[i] - 0.5 * W[i] - _front_h_inverse(vt / (P[i] * W[i])) * W[i]
    a = e - k
    va = P[a] ** 3
    if k >= 2:
        vb = P[a + 1] ** 3
        if vb > va:
            f = z[a] - (z[a + 1] - z[a]) * va / (vb - va)
            if a - 1 >= o:
                f = max(f, z[a - 1] - 0.5 * W[a - 1])        # the first dry cell's far face
            return f
    return z[a] - 0.5 * W[a]


@jit
def _scan(P, first, step, n, k, pwet, rel):
    """First dry cell counted from ``first`` in direction ``step`` (incremental update).

    Wet means above ``pwet`` and above ``rel`` times the pressure of the first cell.
    """
    thr = max(pwet, rel * P[first])
    if not P[first] > pwet:
        return 0
    while k < n and P[first + step * k] > thr:
        k += 1
    while k > 0 and not P[first + step * (k - 1)] > thr:
        k -= 1
    return k


@jit
def _lagrange(Tn, m, tau, lw):
    """Weights ``lw[0..m]`` of the polynomial through the history times ``Tn[0..m]``
    at ``tau``."""
    for j in range(m + 1):
        w = 1.0
        for i in range(m + 1):
            if i != j:
                w *= (tau - Tn[i]) / (Tn[j] - Tn[i])
        lw[j] = w


@jit
def _interp(H, lw, m, i):
    """Column ``i`` of the history rows ``H[0..m]`` at the weights ``lw``, kept within
    the range of the values it interpolates (as the saved outputs are: a polynomial
    through a stiff cell's Newton values can overshoot them)."""
    acc = 0.0
    lo = H[0, i]
    hi = lo
    for j in range(m + 1):
        y = H[j, i]
        acc += lw[j] * y
        lo = min(lo, y)
        hi = max(hi, y)
    return min(max(acc, lo), hi)


@jit
def _event_value(K, S, Mo, Hi, m, tau, which, c, Ps, lw, pwet, rel):
    """At ``tau`` on the polynomial of the last step, a quantity that is negative before
    the event and not after: ``which`` 0 or 1, the front of channel ``c`` from its start
    or end (the volume rule of :func:`_front_of`) minus the channel's length; 2, the
    closure of valve ``c`` past its threshold (closing from the open state, opening
    from the closed one), its control pressure interpolated too, or taken from its
    schedule at ``tau`` where it is prescribed (not for a callable, whose value is known
    at the step's end only: :func:`_monitor` interpolates the closure linearly then).
    ``Ps`` is scratch for the channel's cells."""
    _lagrange(Hi.Tn, m, tau, lw)
    Y = Hi.Y
    if which < 2:
        o = Mo.ch_off[c]
        e = Mo.ch_off[c + 1]
        n = e - o
        L = Mo.z_end[c]
        for j in range(n):
            Ps[j] = _interp(Y, lw, m, o + j)
        z = Mo.cell_z[o:e]
        W = K.cell_w[o:e]
        if which == 0:
            k = _scan(Ps, 0, 1, n, 0, pwet, rel)
            f = 0.0 if k == 0 else _front_of(Ps, 0, n, z, W, min(k, n - 1), True, pwet, True)
        else:
            k = _scan(Ps, n - 1, -1, n, 0, pwet, rel)
            f = 0.0 if k == 0 else \
                L - _front_of(Ps, 0, n, z, W, min(k, n - 1), False, pwet, True)
        return f - L
    i = Mo.v_cell[c]
    j = Mo.v_ctrl[c]
    if j < K.n_p:
        pc = _interp(Y, lw, m, j)
    else:
        pc = schedule_value(S.offs, S.times, S.left, S.right, j - K.n_p, tau, True)
    pv = _pressure_of_volume(K, i, _interp(Hi.Vh, lw, m, i), pc)
    if not pv == pv:
        pv = _interp(Y, lw, m, i)
    cl = valve_closure(pv, pc, Mo.v_U0[c], Mo.v_alpha[c], Mo.v_beta[c], Mo.v_Uc[c],
                       Mo.v_Ul[c])
    if Mo.v_state[c] == 0:
        return cl - Mo.v_close[c]
    return Mo.v_open[c] - cl


@jit
def _event_time(K, S, Mo, Hi, m, t0, t1, which, c, pwet, rel):
    """The time in the last step ``[t0, t1]`` at which the event of :func:`_event_value`
    happens: its root on the step's BDF polynomial (as CVODE and IDA locate roots), by
    the Illinois variant of regula falsi -- the front moves smoothly but its estimate
    steps a little where the first dry cell changes, and a bracketing method finds
    either. Its error follows the state's: interpolating ``front^2`` (fronts move like
    sqrt(t)) or the closure linearly within the step left one of the step's size (the
    120-array's arrival times converged like rtol^0.5: 7.2e-4 / 1.9e-4 / 6.3e-5 at
    rtol 1e-4 / 1e-5 / 1e-6, now 7.4e-4 / 4.5e-5 / 8.0e-6; the valve cascade's closing
    times stalled at 7e-6)."""
    n = Mo.ch_off[c + 1] - Mo.ch_off[c] if which < 2 else 1
    Ps = np.empty(n)
    lw = np.empty(m + 1)
    a, b = t0, t1
    fa = _event_value(K, S, Mo, Hi, m, a, which, c, Ps, lw, pwet, rel)
    if fa >= 0.0:
        return t0
    fb = _event_value(K, S, Mo, Hi, m, b, which, c, Ps, lw, pwet, rel)
    if fb < 0.0:
        return t1       # the step end's own test said it happened: keep its time
    side = 0
    for _ in range(60):
        if b - a <= 1e-12 * abs(b):
            break
        x = b - fb * (b - a) / (fb - fa)
        if not (a < x < b):
            x = 0.5 * (a + b)
        fx = _event_value(K, S, Mo, Hi, m, x, which, c, Ps, lw, pwet, rel)
        if fx >= 0.0:
            b, fb = x, fx
            if side == 1:
                fa *= 0.5
            side = 1
        else:
            a, fa = x, fx
            if side == -1:
                fb *= 0.5
            side = -1
    return b


@jit
def _monitor(K, S, Mo, Hi, P, V, fo, io, t0, t1, ist):
    """Front-arrival events: the front from one end of a channel reaches the other end.

    The filling side is the end whose cell has the higher pressure; its front is
    followed (``_scan``) and, when no dry cell is left, the arrival is reported if the
    far-end cell is the lowest (one front crossed the channel; two fronts meeting leave
    their minimum inside). The time is the root of ``front - L`` on the polynomial of
    the step (:func:`_event_time`).
    """
    pwet = fo[FO.P_WET]
    rel = FRONT_REL
    m_ = min(ist[IST.ORDER], ist[IST.NHIST] - 1)      # degree of the step's polynomial
    for c in range(io[IO.N_CH_MON]):
        o = Mo.ch_off[c]
        e = Mo.ch_off[c + 1]
        n = e - o
        L = Mo.z_end[c]
        if P[o] != P[e - 1]:
            side = 0 if P[o] > P[e - 1] else 1
        else:
            # (one cell, or a tie: the end nodes say which end fills)
            side = 0 if P[Mo.end_s[c]] >= P[Mo.end_e[c]] else 1
        done = Mo.done_s if side == 0 else Mo.done_e
        if done[c] != 0:
            continue
        # the first dry cell from the filling end (incremental); the front from the cells
        # behind it and the fluid beyond them (_front_of)
        if side == 0:
            k = _scan(P, o, 1, n, Mo.k_s[c], pwet, rel)
            Mo.k_s[c] = k
            f = _front_of(P, o, e, Mo.cell_z, K.cell_w, min(k, n - 1), True, pwet,
                          k >= n - FRONT_NEAR)
            prev = Mo.f_s[c]
            far_low = n < 2 or P[e - 1] <= P[e - 2]
        else:
            k = _scan(P, e - 1, -1, n, Mo.k_e[c], pwet, rel)
            Mo.k_e[c] = k
            f = L - _front_of(P, o, e, Mo.cell_z, K.cell_w, min(k, n - 1), False, pwet,
                              k >= n - FRONT_NEAR)
            prev = Mo.f_e[c]
            far_low = n < 2 or P[o] <= P[o + 1]
        if k == 0:
            f = 0.0
        if f >= L or (k == n and n < 3):
            f = max(f, L)
            if far_low:
                tt = t1
                if n >= 3 and m_ >= 1 and Hi.Tn[1] == t0:
                    tt = _event_time(K, S, Mo, Hi, m_, t0, t1, side, c, pwet, rel)
                elif f > prev:
                    tt = t0 + (t1 - t0) * (L * L - prev * prev) / (f * f - prev * prev)
                    tt = min(max(tt, t0), t1)
                m = ist[IST.NEV]        # room for one event per channel and valve
                Mo.ev_t[m] = tt              # is kept by advance (EVENTS_FULL)
                Mo.ev_kind[m] = side
                Mo.ev_elem[m] = c
                ist[IST.NEV] = m + 1
            Mo.done_s[c] = 1
            Mo.done_e[c] = 1
        if side == 0:
            Mo.f_s[c] = max(f, 0.0)
        else:
            Mo.f_e[c] = max(f, 0.0)
    # valves: closure of the most squeezed cell, with hysteresis; the time of a flip
    # is the root of closure - threshold on the step's polynomial (_event_time)
    for v in range(Mo.v_cell.size):
        # the cell's pressure from its booked volume (as in the saved states): a stiff
        # squeezed cell keeps its Newton pressure, whose defect made the events chatter
        i = Mo.v_cell[v]
        pv = _pressure_of_volume(K, i, V[i], P[Mo.v_ctrl[v]])
        if not pv == pv:
            pv = P[i]
        c = valve_closure(pv, P[Mo.v_ctrl[v]], Mo.v_U0[v], Mo.v_alpha[v],
                          Mo.v_beta[v], Mo.v_Uc[v], Mo.v_Ul[v])
        st_ = Mo.v_state[v]
        thr = Mo.v_close[v] if st_ == 0 else Mo.v_open[v]
        flip = (st_ == 0 and c >= thr) or (st_ == 1 and c <= thr)
        if flip:
            c0 = Mo.v_prev[v]
            tt = t1
            j = Mo.v_ctrl[v]
            if m_ >= 1 and Hi.Tn[1] == t0 and (j < K.n_p or not S.is_fun[j - K.n_p]):
                tt = _event_time(K, S, Mo, Hi, m_, t0, t1, 2, v, pwet, rel)
            elif c != c0:
                # (a callable control: its value inside the step is not known)
                tt = t0 + (t1 - t0) * (thr - c0) / (c - c0)
                tt = min(max(tt, t0), t1)
            m = ist[IST.NEV]
            Mo.ev_t[m] = tt
            Mo.ev_kind[m] = EV_VALVE_CLOSED if st_ == 0 else EV_VALVE_OPENED
            Mo.ev_elem[m] = v
            ist[IST.NEV] = m + 1
            Mo.v_state[v] = 1 - st_
        Mo.v_prev[v] = c


@jit
def valve_closure(p, pc, U0, alpha, beta, Uc, Ul):
    """Closure of a valve cell: ``(u_open - u) / (u_open - Ul)`` in [0, 1], with ``u`` the
    stored (floored) area and ``u_open = U0 + alpha p`` the area without the squeeze."""
    X = U0 + alpha * p - beta * pc
    if X >= Uc:
        u = X
    else:
        D = Uc - Ul
        u = Ul + D * D / (2.0 * D - (X - Ul))
    uo = U0 + alpha * p
    if uo <= Ul:
        # the fluid pressure opens no gap wider than the leak: shut while the control
        # squeezes (as Result.closure says), open otherwise
        return 1.0 if beta * pc > 0.0 else 0.0
    c = (uo - u) / (uo - Ul)
    return min(max(c, 0.0), 1.0)


@jit
def _divided_difference(w, m, cur, H, i):
    """``w[0] cur + sum_j w[j] H[j - 1, i]`` for ``j = 1..m`` (a scaled divided
    difference of unknown ``i`` over the new value and its history)."""
    r = w[0] * cur
    for j in range(1, m + 1):
        r += w[j] * H[j - 1, i]
    return r


@jit
def _order_errors(Wk, Y, Vh, Tn, xs, wm, wp, t_new, k, nh, kmax, n_p, nc):
    """Normalised local errors the step just taken would have had at orders k-1 and k+1.

    The BDF-m local error is ``f[t_new, Tn[0..m]] prod_{j<m} (t_new - Tn[j]) / alpha_0(m)``
    with ``f[...]`` the divided difference of order m+1 through the new and past states
    (the same formula gives the order-k estimate used for step control). Returns -1 for
    an order that is not available. ``wm``, ``wp``: scratch of ``N_HIST + 1``.
    """
    M = k + 2 if (k < kmax and nh >= k + 2) else k
    xs[0] = t_new
    for m in range(1, M + 1):
        xs[m] = Tn[m - 1]
    am = 0.0
    for m in range(1, k):
        am += 1.0 / (t_new - xs[m])
    ap = 0.0
    for m in range(1, k + 2):
        ap += 1.0 / (t_new - xs[m])
    pm = 1.0
    for m in range(1, k):
        pm *= t_new - xs[m]
    pp = pm * (t_new - xs[k]) * (t_new - xs[k + 1])
    # the top divided differences are fixed combinations of the values:
    # f[x_0..x_m] = sum_j y_j / prod_{i != j} (x_j - x_i)
    wm[:] = 0.0
    wp[:] = 0.0
    for j in range(k + 1):
        d = 1.0
        for i in range(k + 1):
            if i != j:
                d *= xs[j] - xs[i]
        wm[j] = pm / am / d
    if M == k + 2:
        for j in range(M + 1):
            d = 1.0
            for i in range(M + 1):
                if i != j:
                    d *= xs[j] - xs[i]
            wp[j] = pp / ap / d
    sm = 0.0
    sp = 0.0
    scale = Wk.scale
    # cells on their volumes, nodes on pressure (two loops: choosing the history array
    # per element took and dropped a reference at every element)
    for part in range(2):
        H, cur, lo, hi = (Vh, Wk.V, 0, nc) if part == 0 else (Y, Wk.y, nc, n_p)
        for i in range(lo, hi):
            if k >= 2:
                r = _divided_difference(wm, k, cur[i], H, i) / scale[i]
                sm += r * r
            if M == k + 2:
                r = _divided_difference(wp, M, cur[i], H, i) / scale[i]
                sp += r * r
    em = math.sqrt(sm / max(n_p, 1)) if k >= 2 else -1.0
    ep = math.sqrt(sp / max(n_p, 1)) if M == k + 2 else -1.0
    return em, ep


# a falling cell volume may close at most this fraction of its sliver above a floor per
# Newton iteration (see _storage_update)
FLOOR_STEP = 0.1



@jit
def _storage_update(K, A, Wk, y, dx, n_p):
    """Newton update of the cells in storage space (Newton on the cell volumes; their
    volume increments go to ``Wk.inc``).

    The linear step gives each cell the volume ``V + dV/dp dp + dV/dpc dpc`` with the
    storage derivatives of the iteration matrix (so this is Newton -- or, with a kept
    matrix, modified Newton -- on the volumes, as IDA runs on volumes); its pressure is
    the exact inverse of the area law at the new control pressure. Where the area law
    is linear this is the plain pressure update. Where it is not -- the contact floor a
    dry cell ahead of a front sits on -- a step in pressure overshoots by orders of
    magnitude (the storage is 4x steeper just above the floor), a step in volume does
    not.

    A falling volume that reaches below the open law keeps the plain pressure update on
    the contact floor (the law is convex: the pressure step approaches from above and
    cannot overshoot). On a valve's leak floor, where the plain step approaches only
    linearly (``p -> -inf`` as ``V -> V_floor``), the volume step is used, limited to
    close at most ``FLOOR_STEP`` of the sliver the cell holds above the floor per
    iteration. ``Wk.inc`` gets the linear volume change for the convergence test
    either way.
    """
    n_ch = K.ch_off.size - 1
    for ch in range(n_ch):
        o = K.ch_off[ch]
        for i in range(o + A.lo[ch], o + A.hi[ch]):
            l = K.cell_law[i]
            c = K.cell_ctrl[i]
            beta = K.cell_beta[i]
            pc = 0.0
            dpc = 0.0
            if c >= 0:
                pc = y[c] if c < n_p else Wk.P[c]
                dpc = dx[c] if c < n_p else 0.0
            wa = K.cell_w[i] * K.law_pir2[l]
            dv = Wk.dVJ[i] * dx[i] + Wk.dVcJ[i] * dpc
            u = Wk.V[i] / wa
            ut = u + dv / wa
            Uc = K.law_Uc[l]
            Ul = K.law_Ul[l]
            if dv < 0.0 and ut < Uc:
                if not (Ul > 0.0 and u > Ul):
                    # onto the contact floor (or at/below a floor): the plain pressure
                    # update -- the law is convex there, so it approaches from above
                    Wk.inc[i] = dv
                    continue
                # onto a valve's leak floor: the law flattens onto it (p -> -inf as
                # V -> V_floor), and the plain pressure step approaches it only
                # linearly (a slammed valve cell took hundreds of iterations); the
                # volume step is limited to close FLOOR_STEP of the cell's sliver above
                # the floor per iteration (Newton in log(V - V_floor), quadratic close by)
                lim = Ul + FLOOR_STEP * (u - Ul)
                if ut < lim:
                    ut = lim
            if ut >= Uc:
                X = ut
            elif Ul > 0.0:
                D = Uc - Ul
                X = Ul + 2.0 * D - D * D / (ut - Ul)
            else:
                X = 2.0 * Uc - Uc * Uc / ut
            dx[i] = (X - K.law_U0[l] + beta * (pc + dpc)) / K.law_alpha[l] - y[i]
            Wk.inc[i] = dv


@jit
def _newton(K, LP, LW, A, Wk, fo, io, st, ist, cnt, hc, hn, n_p, fresh, reinit, cfe):
    """Solve ``R(y) = 0`` for ``Wk.y`` (starting from it). Returns 0 on success, else the
    failure code (also in ``IST.FAIL_WHERE``).

    ``fresh``: assemble and factor the iteration matrix at the first iterate (at every
    iterate when ``reinit``); otherwise the kept factors are used, with the correction
    scaled for a changed ``h_b``. Converged when the increment, times the contraction
    rate and ``cfe`` (its weight in the local error estimate), is below ``KAPPA`` of
    the error tolerance. ``Wk.V``, ``Wk.R`` and ``Wk.bflux`` are left as evaluated at
    the last iterate (the booking of :func:`_book` uses them).
    """
    maxit = io[IO.MAXIT]
    if not fresh:
        maxit = min(maxit, 4)          # a stale matrix gets a few tries, then a fresh one
    if reinit:
        # a one-off consistent solve gets more: the entrance faces of many dry channels
        # on one manifold chain draw ~p^4 together, and from the prescribed pressure the
        # chain's far end closes only a quarter of its gap per iteration (a 30000-channel
        # ladder array needed ~40 and, refused after 12, started from the dry state and
        # diverged)
        maxit = max(maxit, REINIT_MAXIT)
    kappa = fo[FO.REINIT_TOL] if reinit else fo[FO.KAPPA]
    crate = 1.0          # measured within each solve (see the module docstring)
    if ist[IST.STORE_NOW] != 0 and not fresh and not reinit and st[ST.CRATE] > 0.0:
        crate = st[ST.CRATE]
    nold = 0.0
    y = Wk.y
    # (the work arrays as locals: a record field read inside a loop is reloaded at
    # every element, and every read passed to a call takes and drops a reference)
    wP, wR, wdx, winc, wq, wV, wJd = Wk.P, Wk.R, Wk.dx, Wk.inc, Wk.q, Wk.V, Wk.Jd
    Vhist, bflux, cG, cJ, dVJ, dVcJ = Wk.Vhist, Wk.bflux, Wk.cG, Wk.cJ, Wk.dVJ, Wk.dVcJ
    flush = fo[FO.FLUSH]
    nc = K.n_cells
    for it in range(maxit):
        for i in range(n_p):
            wP[i] = y[i]
        want = fresh and (it == 0 or reinit)
        assemble_step(K, A, wP, wq, want, hc, hn, Vhist, wR, wJd, wV, bflux,
                      cG, cJ, dVJ, dVcJ)
        cnt[CNT.NRES] += 1
        if want:
            cnt[CNT.NJAC] += 1
            cnt[CNT.NFAC] += 1
            crate = 1.0
            ist[IST.JAC_VALID] = 0 if reinit else 1
            st[ST.JAC_HB] = hc
            ist[IST.JAC_VER] = ist[IST.ACT_VER]
            ist[IST.JAC_STEP] = cnt[CNT.STEPS]
            if factor(LP, LW, wJd, A, hn) != 0:
                ist[IST.JAC_VALID] = 0
                ist[IST.FAIL_WHERE] = 1
                return 1
        s = -1.0
        if not reinit and st[ST.JAC_HB] != hc:
            s = -2.0 / (1.0 + hc / st[ST.JAC_HB])
        for i in range(wR.size):             # (with the clusters' net residuals)
            wR[i] *= s
        solve_nodes(LP, LW, wJd, wR, wdx, A)
        _kirchhoff_update(K, LP, A, y, wdx)   # before the cells follow the nodes
        back_substitute(LP, LW, wdx, A)
        for i in range(n_p):
            winc[i] = wdx[i] if i >= nc else 0.0
        _storage_update(K, A, Wk, y, wdx, n_p)
        for i in range(wR.size):
            wR[i] /= s                        # R as evaluated (booking needs it)
        cnt[CNT.NEWTON] += 1
        for i in range(n_p):
            yi = y[i] + wdx[i]
            if abs(yi) < flush:
                wdx[i] = -y[i]         # (y - dx stays the previous iterate)
                yi = 0.0
            y[i] = yi
        _clip_nodes(K, LP, A, Wk, y, n_p)
        if LP.cl_root.size:
            _cluster_roots(K, LP, A, Wk, y, n_p)
        nd = _wrms(winc, Wk.scale, n_p)   # cells in volume, nodes in pressure
        st[ST.LAST_DX] = nd
        if io[IO.DEBUG] == 1:
            w = 0
            for i in range(n_p):
                if abs(winc[i] / Wk.scale[i]) > abs(winc[w] / Wk.scale[w]):
                    w = i
            print("newton", it, "hc", hc, "nd", nd, "worst", w, "y", y[w], "dx", wdx[w],
                  "inc/scale", winc[w] / Wk.scale[w], "R", wR[w], "fresh", fresh)
        if not np.isfinite(nd):
            ist[IST.JAC_VALID] = 0
            ist[IST.FAIL_WHERE] = 2
            return 2
        if it > 0:
            crate = max(0.3 * crate, nd / nold) if nold > 0.0 else crate
        if nd == 0.0 or nd * cfe * min(1.0, crate) <= kappa:
            # converged. The volumes are booked from the fluxes of the converged iterate
            # itself (one more residual): booking from the iterate before the last
            # update put the last correction times h_b dF/dp into the volumes -- noise
            # (h / cell time) times the correction in a stiff cell, such as a valve cell
            # beside open faces (the README valve slam took 20 000 steps per ms; near
            # steady, a random network with floating clusters rejected 40% of its
            # steps on the cells taking a node's imbalance and drifted off the steady
            # flows by 3e-3: 58670 steps to 100 s, 1106 now). They must be volumes the
            # area law can hold (above the floor): an outflow overestimated by the
            # Newton error could book a squeezed cell below it.
            ok_prev = reinit or ist[IST.STORE_NOW] != 0 or _bookable(K, LP, A, Wk, n_p, False)
            if ist[IST.STORE_NOW] != 0:
                if ok_prev:
                    st[ST.CRATE] = crate
                    return 0
                nold = nd
                continue
            for i in range(n_p):
                wP[i] = y[i]
            assemble_step(K, A, wP, wq, False, hc, hn, Vhist, wR, wJd, wV,
                          bflux, cG, cJ, dVJ, dVcJ)
            cnt[CNT.NRES] += 1
            if reinit or _bookable(K, LP, A, Wk, n_p, True):
                st[ST.CRATE] = crate
                return 0
            if ok_prev:
                # the converged iterate's own fluxes would book a cell below its floor
                # (a dry cell beside a junction, whose imbalance it takes): book from
                # the iterate before, as the area law could hold those
                for i in range(n_p):
                    wP[i] = y[i] - wdx[i]
                assemble_step(K, A, wP, wq, False, hc, hn, Vhist, wR, wJd,
                              wV, bflux, cG, cJ, dVJ, dVcJ)
                cnt[CNT.NRES] += 1
                st[ST.CRATE] = crate
                return 0
        if it > 0 and nd > 2.0 * nold and nd * cfe > kappa:
            # (an increment already below the tolerance that grows is rounding, not
            # divergence: a node between dry channels, conductances ~1e-30)
            ist[IST.FAIL_WHERE] = 3
            return 3
        nold = nd
    ist[IST.FAIL_WHERE] = 4
    return 4


@jit
def _set_scale(K, Wk, Y0, Vh0, atol, rtol, n_p, both):
    """Error weights: cells on their stored volume, nodes on pressure; with ``both`` the
    larger of the old and new values.

    A cell's weight is ``atol dV/dp + rtol (V - V_floor)``: the volume that ``atol``
    pascals move at its current storage derivative (that of the last iteration
    matrix), and ``rtol`` of the volume it can actually give up. On the open law this
    is ``atol`` pascals and ``rtol`` of the volume; on a contact or leak floor, where a
    valve cell holds only a sliver above the floor, it stays in proportion to that
    sliver (a weight of the open law's size would let a Newton defect book the cell
    onto its floor)."""
    nc = K.n_cells
    cell_law, law_Ul, cell_w, law_pir2 = K.cell_law, K.law_Ul, K.cell_w, K.law_pir2
    V, y, dVJ, scale = Wk.V, Wk.y, Wk.dVJ, Wk.scale      # (locals: see advance)
    for i in range(nc):
        l = cell_law[i]
        floor = law_Ul[l] * cell_w[i] * law_pir2[l]
        v = abs(Vh0[i] - floor)
        if both:
            v = max(v, abs(V[i] - floor))
        scale[i] = atol * dVJ[i] + rtol * v
    for i in range(nc, n_p):
        p = abs(Y0[i])
        if both:
            p = max(p, abs(y[i]))
        scale[i] = atol + rtol * p


@jit
def _imbalance_cell(K, LP, A, j):
    """The active cell that takes node ``j``'s residual imbalance when a step is booked
    (the first active cell among its peeling faces), or -1."""
    nc = K.n_cells
    for k in range(K.node_face_off[j], K.node_face_off[j + 1]):
        f = K.node_face[k]
        cell = K.face_L[f] if K.face_L[f] < nc else K.face_R[f]
        ch = LP.cell_ch[cell]
        loc = cell - K.ch_off[ch]
        if A.lo[ch] <= loc < A.hi[ch]:
            return cell
    return -1


@jit
def _booking_cell(K, LP, A, j):
    """The cell that takes node ``j``'s imbalance: :func:`_imbalance_cell`, except that
    every member of a floating manifold cluster books into the one cell of the first
    member that has one. A member's own imbalance carries ``h_b`` times its manifolds'
    flux error (conductances ~1e-9 m^3/(Pa s), so a converged 1e-3 Pa is 1e-15 m^3 per
    ms -- more than a dry cell holds, and near steady more than a stiff cell's error
    weight); the cluster's net residual, summed by the kernel over the faces leaving
    it (``Wk.R[n_p + c]``), does not, and it is all that has to be booked."""
    c = K.node_clu[j]
    if c < 0:
        return _imbalance_cell(K, LP, A, j)
    for k in range(LP.cl_off[c], LP.cl_off[c + 1]):
        cell = _imbalance_cell(K, LP, A, LP.cl_mem[k])
        if cell >= 0:
            return cell
    return -1


@jit
def _bookable(K, LP, A, Wk, n_p, nodes):
    """Would the booked volumes of the last evaluated iterate -- ``V - R``, with
    ``nodes`` plus the imbalances of the nodes beside it (see :func:`_book`) -- lie
    above every active cell's floor (the leak area, or zero)?"""
    nc = K.n_cells
    for j in range(n_p - nc if nodes else 0):
        if A.node_on[j] == 0 or Wk.R[nc + j] == 0.0 or K.node_C[j] > 0.0 or \
                K.node_clu[j] >= 0:
            continue
        c = _imbalance_cell(K, LP, A, j)
        if c >= 0:
            l = K.cell_law[c]
            if not Wk.V[c] - Wk.R[c] - Wk.R[nc + j] > K.law_Ul[l] * K.cell_w[c] * K.law_pir2[l]:
                return False
    for cl in range(LP.cl_root.size if nodes else 0):
        # a floating cluster books its net imbalance into one cell
        d = -Wk.R[n_p + cl]
        c = _booking_cell(K, LP, A, LP.cl_mem[LP.cl_off[cl]])
        if d != 0.0 and c >= 0:
            l = K.cell_law[c]
            if not Wk.V[c] - Wk.R[c] + d > K.law_Ul[l] * K.cell_w[c] * K.law_pir2[l]:
                return False
    n_ch = K.ch_off.size - 1
    for ch in range(n_ch):
        o = K.ch_off[ch]
        for i in range(o + A.lo[ch], o + A.hi[ch]):
            l = K.cell_law[i]
            floor = K.law_Ul[l] * K.cell_w[i] * K.law_pir2[l]
            if not Wk.V[i] - Wk.R[i] > floor:
                return False
    return True


@jit(inline="always")
def _solve_step(K, LP, LW, A, Wk, fo, io, st, ist, cnt, hb, n_p, cfe):
    """One step attempt's Newton solve from the predictor: with the kept iteration
    matrix when it is still good (same active set, ``h_b`` within ``DGMAX``, fewer than
    ``MSBP`` steps old), then once more with a fresh one if that fails."""
    fresh = io[IO.REUSE] == 0 or ist[IST.JAC_VALID] == 0 or \
        ist[IST.JAC_VER] != ist[IST.ACT_VER]
    if not fresh:
        r = hb / st[ST.JAC_HB]
        if abs(r - 1.0) > fo[FO.DGMAX] or cnt[CNT.STEPS] - ist[IST.JAC_STEP] >= io[IO.MSBP]:
            fresh = True
    while True:
        for i in range(n_p):
            Wk.y[i] = Wk.ypred[i]
        _zero_inactive(K, A, Wk.y)
        code = _newton(K, LP, LW, A, Wk, fo, io, st, ist, cnt, hb, hb, n_p, fresh, False,
                       cfe)
        if code == 0 or fresh:
            return code
        fresh = True


@jit
def _book(K, LP, A, Wk, st, n_p):
    """Booked volumes of the accepted step, into ``Wk.V``: ``Vhist + h_b F`` of the last
    evaluated iterate for every active cell (``V - R``), the dry volume for the others,
    and each junction's residual imbalance moved into the cell of one of its active
    peeling faces (a floating cluster's net residual, ``Wk.R[n_p + c]``, into one cell
    for all its members: :func:`_booking_cell`) -- or out through the prescribed-pressure
    boundary its manifolds reach (``Wk.bnew``) over manifolds and check valves, or else
    into the cell of the nearest node with peeling faces reached over them. A flow inlet
    is booked as delivering its prescribed rate, its imbalance like a junction's. An
    imbalance with nowhere to go is added to ``ST.UNBOOKED`` (it only arises at a node
    cut off from every active cell, where it is zero)."""
    nc = K.n_cells
    n_ch = K.ch_off.size - 1
    for ch in range(n_ch):
        o = K.ch_off[ch]
        for i in range(o + A.lo[ch], o + A.hi[ch]):
            Wk.V[i] = Wk.V[i] - Wk.R[i]
    for cl in range(LP.cl_root.size):
        # a floating cluster: its net imbalance (free of its manifolds' fluxes) into
        # one cell
        c = _booking_cell(K, LP, A, LP.cl_mem[LP.cl_off[cl]])
        if c >= 0:
            Wk.V[c] -= Wk.R[n_p + cl]
    for j in range(n_p - nc):
        if A.node_on[j] == 0:
            continue
        if K.node_C[j] > 0.0:
            # a chamber books its own imbalance, like a cell: Vhist + h_b F
            Wk.V[nc + j] = Wk.V[nc + j] - Wk.R[nc + j]
            continue
        d = -Wk.R[nc + j]
        if d == 0.0:
            continue
        if K.node_clu[j] >= 0 and _booking_cell(K, LP, A, j) >= 0:
            continue                                 # (booked with its cluster above)
        best = _imbalance_cell(K, LP, A, j)
        done = best >= 0
        if done:
            Wk.V[best] += d
        if not done:
            b = K.node_bk_dir[j]
            if b >= 0:
                Wk.bnew[b] -= d
            else:
                # a node joined to the channels only through other nodes (a flow inlet
                # or junction behind check valves): the cell of the nearest such node
                c = _imbalance_cell(K, LP, A, K.node_bk_node[j]) if K.node_bk_node[j] >= 0 \
                    else -1
                if c >= 0:
                    Wk.V[c] += d
                else:
                    st[ST.UNBOOKED] += abs(d)
    _project_cells(K, A, Wk, n_p)


#: a cell whose faces pass this many times more than it stores within a step is stiff
#: (see _project_cells)
STIFF = 100.0

#: Newton iterations allowed to a consistent re-initialisation (see _newton)
REINIT_MAXIT = 60


@jit
def _pressure_of_volume(K, i, v, pc):
    """Exact inverse of cell ``i``'s area law: the pressure at which it holds volume
    ``v`` under control pressure ``pc``; NaN at or below its floor."""
    l = K.cell_law[i]
    ut = v / (K.cell_w[i] * K.law_pir2[l])
    Uc = K.law_Uc[l]
    Ul = K.law_Ul[l]
    if ut >= Uc:
        X = ut
    elif Ul > 0.0:
        D = Uc - Ul
        if not ut - Ul > 1e-12 * D:
            return np.nan
        X = Ul + 2.0 * D - D * D / (ut - Ul)
    else:
        if not ut > 1e-12 * Uc:
            return np.nan
        X = 2.0 * Uc - Uc * Uc / ut
    return (X - K.law_U0[l] + K.cell_beta[i] * pc) / K.law_alpha[l]


@jit(inline="always")      # (a call per cell in _book_storage's loop: 1.8x slower)
def _volume_of_pressure(K, i, p, pc):
    """Stored volume of cell ``i`` at pressure ``p`` under control pressure ``pc`` and
    its derivative in ``p`` (the area law alone; the inverse of
    :func:`_pressure_of_volume`)."""
    l = K.cell_law[i]
    X = K.law_U0[l] + K.law_alpha[l] * p - K.cell_beta[i] * pc
    Uc = K.law_Uc[l]
    Ul = K.law_Ul[l]
    wa = K.cell_w[i] * K.law_pir2[l]
    if X >= Uc:
        return X * wa, K.law_alpha[l] * wa
    if Ul > 0.0:
        D = Uc - Ul
        w = D * D / (2.0 * D - (X - Ul))
        return (Ul + w) * wa, K.law_alpha[l] * (w / D) * (w / D) * wa
    r = Uc / (2.0 * Uc - X)
    return Uc * r * wa, K.law_alpha[l] * r * r * wa


@jit
def _bflux_step(K, A, Wk, n_p):
    """``Wk.bq`` = the boundary flows of ``Wk.bflux`` (last evaluated iterate) plus
    their change along the last Newton increment ``Wk.dx`` (first order)."""
    for b in range(Wk.bq.size):
        Wk.bq[b] = Wk.bflux[b]
    nc = K.n_cells
    for kf in range(A.nf[0]):
        f = A.faces[kf]
        bl = K.face_bL[f]
        br = K.face_bR[f]
        if bl < 0 and br < 0:
            continue
        L = K.face_L[f]
        R = K.face_R[f]
        l = K.face_law[f]
        if l < 0:
            dqL = edge_flux(K.face_kind[f], K.face_cond[f], Wk.P[L] - Wk.P[R],
                            K.face_crack[f], K.face_band[f])[1]
            dqR = -dqL
        else:
            c = K.face_ctrl[f]
            pc = Wk.P[c] if c >= 0 else 0.0
            d = K.face_d[f]
            if K.face_cL[f] >= 0:
                gL = Wk.cG[K.face_cL[f]]
            else:
                gL = law_at(K, l, Wk.P[L], pc, K.face_beta[f])[3]
            if K.face_cR[f] >= 0:
                gR = Wk.cG[K.face_cR[f]]
            else:
                gR = law_at(K, l, Wk.P[R], pc, K.face_beta[f])[3]
            dqL = K.law_k[l] * gL / d
            dqR = -K.law_k[l] * gR / d
        dq = 0.0
        if L < n_p:
            dq += dqL * Wk.dx[L]
        if R < n_p:
            dq += dqR * Wk.dx[R]
        if bl >= 0:
            Wk.bq[bl] += dq
        if br >= 0:
            Wk.bq[br] -= dq


@jit
def _book_storage(K, S, A, Wk, hb, n_p):
    """Storage booking of the accepted step, if the prescribed-pressure boundaries can
    carry its Newton defect: every cell keeps the volume of its own accepted pressure,
    the boundary flows are those of the last evaluated iterate moved along its Newton
    increment (``Wk.bnew`` updated), and the defect left -- stored change minus boundary
    inflow, summed over the network (the interior fluxes cancel, so it is not amplified
    by step / cell time as each cell's residual is) -- is booked into those boundaries
    (``S.bk_ok``) in proportion to their flows. Returns 1; or 0, with ``Wk.V`` and
    ``Wk.bnew`` left for flux booking (:func:`_book`), where those boundaries carry no
    flow (a region that keeps its fluid: it keeps it to round-off)."""
    n_ch = K.ch_off.size - 1
    dv = 0.0
    for ch in range(n_ch):
        o = K.ch_off[ch]
        n = K.ch_off[ch + 1] - o
        for i in range(o, o + n):
            if A.lo[ch] <= i - o < A.hi[ch]:
                c = K.cell_ctrl[i]
                pc = 0.0
                if c >= 0:
                    pc = Wk.y[c] if c < n_p else Wk.P[c]
                v = _volume_of_pressure(K, i, Wk.y[i], pc)[0]
            else:
                v = K.cell_Vdry[i]
            Wk.err[i] = v                   # (scratch until the error estimate)
            dv += v - Wk.Vhist[i]
    nc = K.n_cells
    for j in range(K.node_C.size):
        if K.node_C[j] > 0.0:
            v = K.node_C[j] * Wk.y[nc + j]
            Wk.err[nc + j] = v
            dv += v - Wk.Vhist[nc + j]
    _bflux_step(K, A, Wk, n_p)
    db = 0.0
    wsum = 0.0
    for b in range(Wk.bnew.size):
        if b < S.n_dir:
            db += hb * Wk.bq[b]
            if S.bk_ok[b] == 1:
                wsum += abs(Wk.bq[b])
        else:
            db += hb * Wk.q[b - S.n_dir]
    d = dv - db
    if not wsum > 0.0:
        for b in range(Wk.bq.size):
            Wk.bq[b] = Wk.bflux[b]          # the flows ``Wk.bnew`` holds
        return 0
    for i in range(K.n_cells):
        Wk.V[i] = Wk.err[i]
    for j in range(K.node_C.size):
        if K.node_C[j] > 0.0:
            Wk.V[nc + j] = Wk.err[nc + j]
    for b in range(S.n_dir):
        Wk.bnew[b] += hb * (Wk.bq[b] - Wk.bflux[b])
        if S.bk_ok[b] == 1:
            Wk.bnew[b] += d * (abs(Wk.bq[b]) / wsum)
    return 1


#: steps flux-booked after a storage-booked step failed
FLUX_STEPS = 20

@jit
def _project_cells(K, A, Wk, n_p):
    """Cell pressures of the accepted state from its booked volumes: the exact inverse
    of the area law at the accepted control pressures. Pressures and volumes of cells
    then agree exactly, so no Newton defect is carried into the next step -- where a
    cell squeezed to the contact floor (``dV/dp`` ~ 1e-7 of the open value) would need
    a huge pressure change to absorb it. A volume at or below the floor (possible only
    through a Newton defect) keeps the Newton pressure."""
    n_ch = K.ch_off.size - 1
    for ch in range(n_ch):
        o = K.ch_off[ch]
        for i in range(o + A.lo[ch], o + A.hi[ch]):
            if STIFF * Wk.dVJ[i] < Wk.Jd[K.cell_pos[i, 0]] - Wk.dVJ[i]:
                # a stiff cell off any leak floor (its faces pass STIFF times more
                # than it stores within the step): the projection would turn the booking's Newton
                # defect into a pressure error (step / cell time) times larger; it
                # keeps the Newton pressure and carries the defect into the next step
                continue
            c = K.cell_ctrl[i]
            pc = 0.0
            if c >= 0:
                pc = Wk.y[c] if c < n_p else Wk.P[c]
            p = _pressure_of_volume(K, i, Wk.V[i], pc)
            if p == p:
                Wk.y[i] = p
    nc = K.n_cells
    for j in range(K.node_C.size):
        if K.node_C[j] > 0.0:
            Wk.y[nc + j] = Wk.V[nc + j] / K.node_C[j]      # (chambers: V = C p exactly)


@jit
def _boundary_flows(Tn, Bh, m, tau, q):
    """Boundary flows at ``tau``: the time derivative of the polynomial through the
    boundary volumes ``Bh[0..m]`` at ``Tn[0..m]`` (the one the saved boundary volumes
    come from, so they integrate to those exactly); NaN without a polynomial
    (``m = 0``). A flow computed from saved pressures differs from the stepper's by
    the pressures' error over a half cell: at a wet inlet of a thin-gap channel that is
    tens of per cent at rtol 1e-4 with variable-order BDF."""
    for b in range(q.size):
        q[b] = np.nan if m == 0 else 0.0
    if m == 0:
        return
    for j in range(m + 1):
        d = 0.0
        for k in range(m + 1):
            if k == j:
                continue
            w = 1.0 / (Tn[j] - Tn[k])
            for i in range(m + 1):
                if i != j and i != k:
                    w *= (tau - Tn[i]) / (Tn[j] - Tn[i])
            d += w
        for b in range(q.size):
            q[b] += d * Bh[j, b]


@jit
def _emit_outputs(K, S, Pext, Hi, O, st, ist, cnt, lw, lo, hi):
    """Interpolate the requested output times up to the current time from the BDF
    polynomial of the last step (:func:`_emit_row`). Returns True when the buffer filled
    up first."""
    t = st[ST.T]
    while ist[IST.OUT_NEXT] < O.times.size and O.times[ist[IST.OUT_NEXT]] <= t:
        if ist[IST.OUT_N] >= O.T.size:
            return True
        _emit_row(K, S, Pext, Hi, O, ist, cnt, lw, lo, hi, O.times[ist[IST.OUT_NEXT]],
                  OUT_INTERP)
        ist[IST.OUT_NEXT] += 1
    return False


@jit
def _emit_row(K, S, Pext, Hi, O, ist, cnt, lw, lo, hi, tau, kind):
    """Write the state at ``tau`` (within the last step) into the next row of the output
    buffer: pressures, booked volumes and boundary volumes interpolated from the BDF
    polynomial with the same weights, each within the range of the values it
    interpolates (a polynomial of degree up to 5 through the Newton pressures of a stiff
    cell -- rtol-sized scatter -- overshot it by 50x: a 1 um channel's cells 0.85% above
    its inlet); a step's own time takes its state as it is. The pressures of cells on a
    floor (a valve's leak floor, or the contact floor) are then taken from the
    interpolated volumes through the area law (a cell squeezed onto a floor swings its
    pressure by orders of magnitude for a sliver of volume, so a polynomial through its
    pressures can land anywhere); prescribed control pressures are taken at ``tau``
    (``Pext``, their values at the step's end, for callables). ``lo``, ``hi``: scratch
    of the unknowns' size."""
    Y, Tn, Vh, Bh = Hi.Y, Hi.Tn, Hi.Vh, Hi.Bh
    r = ist[IST.OUT_N]
    m = min(ist[IST.ORDER], ist[IST.NHIST] - 1)
    if m < 0:
        m = 0
    exact = -1
    for j in range(m + 1):
        if Tn[j] == tau:
            exact = j
    O.T[r] = tau
    O.kind[r] = kind
    yr = O.Y[r]
    vr = O.V[r]
    n_y = Y.shape[1]
    n_v = Vh.shape[1]
    if exact >= 0:
        for i in range(n_y):
            yr[i] = Y[exact, i]
        for i in range(n_v):
            vr[i] = Vh[exact, i]
        for b in range(Bh.shape[1]):
            O.B[r, b] = Bh[exact, b]
        _boundary_flows(Tn, Bh, m, tau, O.Q[r])
        ist[IST.OUT_N] = r + 1
        return
    cnt[CNT.NINTERP] += 1
    _lagrange(Tn, m, tau, lw)
    # j outer, unknowns inner: contiguous rows (the transposed order cost ~14 ns per
    # unknown and output at 256 cells)
    for i in range(n_y):
        yr[i] = lw[0] * Y[0, i]
    for j in range(1, m + 1):
        w = lw[j]
        for i in range(n_y):
            yr[i] += w * Y[j, i]
    for i in range(n_y):
        lo[i] = Y[0, i]
        hi[i] = Y[0, i]
    for j in range(1, m + 1):
        for i in range(n_y):
            lo[i] = min(lo[i], Y[j, i])
            hi[i] = max(hi[i], Y[j, i])
    for i in range(n_y):
        yr[i] = min(max(yr[i], lo[i]), hi[i])
    for i in range(n_v):
        vr[i] = lw[0] * Vh[0, i]
    for j in range(1, m + 1):
        w = lw[j]
        for i in range(n_v):
            vr[i] += w * Vh[j, i]
    for b in range(Bh.shape[1]):
        acc = 0.0
        for j in range(m + 1):
            acc += lw[j] * Bh[j, b]
        O.B[r, b] = acc
    _boundary_flows(Tn, Bh, m, tau, O.Q[r])
    n_p = Y.shape[1]
    for i in range(K.n_cells):
        if O.V[r, i] == K.cell_Vdry[i]:
            continue
        l = K.cell_law[i]
        if O.V[r, i] >= K.law_Uc[l] * K.cell_w[i] * K.law_pir2[l]:
            # on the open law (an unsqueezed valve cell too) the pressure polynomial is
            # as good, and a stiff cell's booked volume carries its Newton defect (which
            # the inverse would turn into a pressure outside the prescribed range)
            continue
        c = K.cell_ctrl[i]
        pc = 0.0
        if c >= 0:
            if c < n_p:
                pc = O.Y[r, c]
            elif S.is_fun[c - n_p]:
                pc = Pext[c]    # a callable: its value at the step's end
            else:
                # the control at the output time (its value at the step's end under a
                # ramp put a sawtooth into the saved valve pressures)
                pc = schedule_value(S.offs, S.times, S.left, S.right, c - n_p, tau, True)
        p = _pressure_of_volume(K, i, O.V[r, i], pc)
        if p == p:
            # within the range of the step values, like every saved unknown (a stiff
            # squeezed cell keeps its Newton pressure at the steps, and the inverse of
            # its booked sliver of volume would amplify the defect)
            O.Y[r, i] = min(max(p, lo[i]), hi[i])
    ist[IST.OUT_N] = r + 1


@jit(inline="always")
def _reinit(K, LP, LW, S, Wk, Hi, A, fo, io, st, ist, cnt, n_p):
    """Consistent state right after a jump of the boundary values at ``ST.T`` (and at
    the start): cell volumes kept, cell pressures from the area law under the new
    control pressures, node pressures balanced (Newton with ``h_b = 0`` on the cells,
    ``1`` on the nodes). The history restarts (order 1, a short step). Returns 0, or
    the Newton failure code (the state is then left as it was)."""
    nc = K.n_cells
    t = st[ST.T]
    _fill_bc(S, Wk, n_p, t, False)
    for i in range(n_p):
        Wk.P[i] = Hi.Y[0, i]
    _set_active(K, A, Wk.P, io, ist)
    for i in range(n_p):
        Wk.y[i] = Hi.Y[0, i]
    _zero_inactive(K, A, Wk.y)
    for i in range(n_p):
        Wk.Vhist[i] = Hi.Vh[0, i]
    _set_scale(K, Wk, Wk.y, Hi.Vh[0], st[ST.ATOL_EFF], fo[FO.RTOL], n_p, False)
    ist[IST.STORE_NOW] = 0
    for _ in range(MAX_BREACH):
        code = _newton(K, LP, LW, A, Wk, fo, io, st, ist, cnt, 0.0, 1.0, n_p, True, True, 1.0)
        # a node that now has a pressure opens its channels' end cells: balance again
        if code != 0 or io[IO.ACTIVE] == 0 or \
                not _breach(K, A, Wk.y, Wk.P, fo[FO.P_WET], io[IO.BUFFER], ist):
            break
    ist[IST.JAC_VALID] = 0                 # those factors are not of a step matrix
    ist[IST.NHIST] = 1
    ist[IST.KORD] = 1
    ist[IST.NSAME] = 0
    if code != 0:
        cnt[CNT.REINIT_FAIL] += 1
        return code
    cnt[CNT.NREINIT] += 1
    for i in range(n_p):
        Hi.Y[0, i] = Wk.y[i]
    return 0


@jit
def advance(K, LP, LW, S, Wk, Hi, Mo, A, O, fo, io, st, ist, cnt, t_stop):
    """Advance until ``t_stop`` (landing on it exactly). Returns a status code."""
    # the tables as records: one reference per helper call instead of one per array
    K = as_struct(K)
    LP = as_struct(LP)
    LW = as_struct(LW)
    S = as_struct(S)
    Wk = as_struct(Wk)
    Hi = as_struct(Hi)
    Mo = as_struct(Mo)
    A = as_struct(A)
    O = as_struct(O)
    n_p = K.n_p
    nc = K.n_cells
    Y, Tn, Vh, Bh = Hi.Y, Hi.Tn, Hi.Vh, Hi.Bh
    # the work arrays of the element loops as locals (a record field read inside a loop
    # is reloaded at every element: a plain copy loop ran ~6x slower through the record)
    wP, wy, wV, wF, werr = Wk.P, Wk.y, Wk.V, Wk.F, Wk.err
    ypred, Vhist, wscale, bnew = Wk.ypred, Wk.Vhist, Wk.scale, Wk.bnew
    # any leak-floor law (valves)? Without, the per-cell floor checks below are skipped
    leaky = False
    for l in range(K.law_Ul.size):
        if K.law_Ul[l] > 0.0:
            leaky = True
    xs = np.zeros(N_HIST + 1)
    cv = np.zeros(N_HIST + 1)
    lw = np.zeros(N_HIST + 1)
    lo_s = np.empty(n_p)
    hi_s = np.empty(n_p)
    wm = np.zeros(N_HIST + 1)
    wp = np.zeros(N_HIST + 1)
    bps = S.bps
    out_times = O.times
    any_fun = False           # callables among the boundary values?
    for b in range(S.is_fun.size):
        any_fun = any_fun or S.is_fun[b]
    ev_room = Mo.ev_t.size - (io[IO.N_CH_MON] + Mo.v_cell.size)
    ist[IST.CALL_STEPS] = 0
    while True:
        # -- outputs passed by the last step, then the re-initialisation after a jump ----
        if ist[IST.OUT_NEXT] < out_times.size and out_times[ist[IST.OUT_NEXT]] <= st[ST.T] \
                and _emit_outputs(K, S, wP, Hi, O, st, ist, cnt, lw, lo_s, hi_s):
            return OUT_FULL
        if ist[IST.STEP_PENDING] == 1:     # save_at="steps": the last step's own state
            if ist[IST.OUT_N] >= O.T.size:
                return OUT_FULL
            _emit_row(K, S, wP, Hi, O, ist, cnt, lw, lo_s, hi_s, Tn[0], OUT_STEP)
            ist[IST.STEP_PENDING] = 0
        if ist[IST.NEED_REINIT] == 1:      # a jump: consistent state, then restart
            if any_fun and _needs_bc(S, st, ist, st[ST.T], RIGHT):
                return NEED_BC
            _reinit(K, LP, LW, S, Wk, Hi, A, fo, io, st, ist, cnt, n_p)
            ist[IST.NEED_REINIT] = 0
            st[ST.H] = min(st[ST.H], fo[FO.H_RESTART])
        elif ist[IST.NEED_REINIT] == 2:    # a kink: restart the history only
            ist[IST.NHIST] = 1
            ist[IST.NEED_REINIT] = 0
        t = st[ST.T]
        if t >= t_stop:
            return DONE
        if ist[IST.CALL_STEPS] >= io[IO.MAX_STEPS]:
            return BUDGET
        if ist[IST.NEV] > ev_room:
            return EVENTS_FULL
        # -- step size and landing target --------------------------------------------------
        target = t_stop
        jb = -1
        for j in range(bps.size):
            if bps[j] > t:
                if bps[j] < target:
                    target = bps[j]
                    jb = j
                break
        # a stop time a hair past t (two nearly equal requested times): a step that short
        # would put two history nodes almost on top of each other and make the next
        # step's BDF coefficients huge; move the time (not the state) instead, an
        # O(1e-6) fraction of the last step
        if jb < 0 and ist[IST.NHIST] >= 2 and target - t <= 1e-6 * (t - Tn[1]):
            st[ST.T] = target
            Tn[0] = target
            # (save_at="steps": the last step's state is saved again at the new time)
            ist[IST.STEP_PENDING] = io[IO.SAVE_STEPS]
            continue
        h = min(st[ST.H], fo[FO.DT_MAX])
        if h < fo[FO.DT_MIN] or h <= 16.0 * 2.2e-16 * abs(t) or not h > 0.0:
            return FAIL_STEP
        if t + 1.05 * h >= target:
            st[ST.H_KEEP] = h
            h = target - t
            t_new = target
            landing = True
        else:
            t_new = t + h
            landing = False
            st[ST.H_KEEP] = 0.0
        # -- boundary values at the end of the step (limit from the left) ------------------
        if any_fun and _needs_bc(S, st, ist, t_new, LEFT):
            return NEED_BC
        ist[IST.CALL_STEPS] += 1
        _fill_bc(S, Wk, n_p, t_new, True)
        # -- scheme coefficients: BDF of order k on the actual past times -------------------
        # alpha_j = l_j'(t_new) for the Lagrange basis on (t_new, Tn[0..k-1]); the
        # residual V - Vhist - hb F = 0 is sum_j alpha_j V_j = F divided by alpha_0
        nh = ist[IST.NHIST]
        k = min(ist[IST.KORD], nh - 1) if nh >= 2 else 1
        if k < 1:
            k = 1
        xs[0] = t_new
        for m in range(1, k + 1):
            xs[m] = Tn[m - 1]
        a0 = 0.0
        for m in range(1, k + 1):
            a0 += 1.0 / (t_new - xs[m])
        hb = 1.0 / a0
        for j in range(2, k + 1):
            num = 1.0
            for m in range(1, k + 1):
                if m != j:
                    num *= t_new - xs[m]
            den = 1.0
            for m in range(k + 1):
                if m != j:
                    den *= xs[j] - xs[m]
            cv[j] = -num / den * hb
        for i in range(n_p):
            # Vhist = V_1 + sum_{j>=2} c_j (V_j - V_1), exactly V_1 for a state at rest
            # (cells and chambers; zero for the other nodes)
            v1 = Vh[0, i]
            acc = v1
            for j in range(2, k + 1):
                acc += cv[j] * (Vh[j - 1, i] - v1)
            Vhist[i] = acc
        # -- predictor: the polynomial through Y[0..k] at t_new -------------------------------
        if nh >= 2:
            _lagrange(Tn, k, t_new, lw)
            for i in range(n_p):
                acc = 0.0
                for m in range(k + 1):
                    acc += lw[m] * Y[m, i]
                ypred[i] = acc
            # weight of the Newton error in the local error estimate below
            cfe = 1.0 / (a0 * (t_new - Tn[k]))
        else:
            for i in range(n_p):
                wP[i] = Y[0, i]
            _ydot(K, LP, LW, Wk, cnt, n_p)
            for i in range(n_p):
                ypred[i] = Y[0, i]
            cfe = 0.5
        atol = st[ST.ATOL_EFF]
        rtol = fo[FO.RTOL]
        _set_scale(K, Wk, Y[0], Vh[0], atol, rtol, n_p, False)
        for i in range(n_p):
            wP[i] = Y[0, i]
        ist[IST.ACTIVE_CELLS] = _set_active(K, A, wP, io, ist)
        # -- Newton (redone on a wider active set if the step reached its edge) ------------
        ist[IST.STORE_NOW] = io[IO.STORE_BOOK] if ist[IST.FLUX_LEFT] == 0 else 0
        fail = 0
        for attempt in range(MAX_BREACH + 2):
            fail = _solve_step(K, LP, LW, A, Wk, fo, io, st, ist, cnt, hb, n_p, cfe)
            if fail != 0 or io[IO.ACTIVE] == 0:
                break
            if not _breach(K, A, wy, wP, fo[FO.P_WET], io[IO.BUFFER], ist):
                break
            cnt[CNT.NBREACH] += 1
            if attempt >= MAX_BREACH - 1:
                # the front keeps reaching the edge: redo the step on the full set
                cnt[CNT.FULL_SET] += 1
                for c in range(A.lo.size):
                    A.lo[c] = 0
                    A.hi[c] = K.ch_off[c + 1] - K.ch_off[c]
                for j in range(A.node_on.size):
                    A.node_on[j] = 1
                ist[IST.ACT_VER] += 1
                _build_faces(K, A)
        if fail != 0:
            if ist[IST.STORE_NOW] != 0:
                # a storage-booked step that fails: the next FLUX_STEPS steps are
                # flux-booked with the tight Newton (dry junctions, slammed valves)
                ist[IST.FLUX_LEFT] = FLUX_STEPS
            cnt[CNT.NFAIL] += 1
            cnt[CNT.REJECTED] += 1
            ist[IST.JAC_VALID] = 0
            st[ST.H] = 0.25 * h
            continue
        # -- the step's books (volumes, boundary volumes; cell pressures from them) -----
        for b in range(Bh.shape[1]):
            b1 = Bh[0, b]
            acc = b1
            for j in range(2, k + 1):
                acc += cv[j] * (Bh[j - 1, b] - b1)
            # a flow inlet delivers exactly its prescribed rate; what its node's Newton
            # residual leaves unbalanced is booked into the network by _book
            bnew[b] = acc + hb * (Wk.bflux[b] if b < S.n_dir else Wk.q[b - S.n_dir])
        booked = False
        if ist[IST.STORE_NOW] != 0:
            booked = _book_storage(K, S, A, Wk, hb, n_p) == 1
            if not booked:
                # the boundary flows are too small to carry the defect (a region that
                # keeps its fluid): book from the fluxes of the accepted state itself
                for i in range(n_p):
                    wP[i] = wy[i]
                assemble_step(K, A, Wk.P, Wk.q, False, hb, hb, Wk.Vhist, Wk.R, Wk.Jd, Wk.V,
                              Wk.bflux, Wk.cG, Wk.cJ, Wk.dVJ, Wk.dVcJ)
                cnt[CNT.NRES] += 1
                for b in range(S.n_dir):
                    bnew[b] += hb * (Wk.bflux[b] - Wk.bq[b])
        if not booked:
            _book(K, LP, A, Wk, st, n_p)
        # -- local error: cells on their volumes, nodes on pressure ---------------------
        _set_scale(K, Wk, Y[0], Vh[0], atol, rtol, n_p, True)
        if nh >= 2:
            # local error of BDF-k: (y - y_pred) / (alpha_0 (t_new - Tn[k]))
            for i in range(nc):
                acc = 0.0
                for m in range(k + 1):
                    acc += lw[m] * Vh[m, i]
                werr[i] = cfe * (wV[i] - acc)
            for i in range(nc, n_p):
                werr[i] = cfe * (wy[i] - ypred[i])
        else:
            # after a restart: against V' = F at the start of the step
            for i in range(nc):
                werr[i] = 0.5 * (wV[i] - Vh[0, i] - h * wF[i])
            for i in range(nc, n_p):
                C = K.node_C[i - nc]
                werr[i] = 0.5 * (wV[i] - Vh[0, i] - h * wF[i]) / C if C > 0.0 else 0.0
        # a cell on a valve's leak floor whose storage is below what its faces pass
        # within the step is algebraic in effect: its sliver of
        # volume follows its neighbours' pressures at once. Like IDA's suppressalg, it
        # is left out of the error test (Newton still converges it; mass is booked).
        for i in range(nc if leaky else 0):
            l = K.cell_law[i]
            if K.law_Ul[l] > 0.0:
                dv = Wk.dVJ[i]
                if dv < Wk.Jd[K.cell_pos[i, 0]] - dv and \
                        wV[i] < K.law_Uc[l] * K.cell_w[i] * K.law_pir2[l]:
                    werr[i] = 0.0
        q = k
        en = _wrms(werr, wscale, n_p)
        st[ST.LAST_ERR] = en
        if io[IO.DEBUG] == 1:
            w = 0
            for i in range(n_p):
                if abs(werr[i] / wscale[i]) > abs(werr[w] / wscale[w]):
                    w = i
            print("error", en, "h", h, "k", k, "worst", w, "err/scale", werr[w] / wscale[w],
                  "y", wy[w], "Y0", Y[0, w], "V", wV[w] if w < nc else 0.0,
                  "scale", wscale[w], "t", st[ST.T])
        if not np.isfinite(en):
            return FAIL_NONFINITE
        if fo[FO.FIXED] > 0.0:
            en = 0.0
        if en > 1.0:
            cnt[CNT.REJECTED] += 1
            ist[IST.NREJ_ROW] += 1
            fac = max(fo[FO.FAC_MIN], fo[FO.SAFETY] * en ** (-1.0 / (q + 1)))
            st[ST.H] = h * fac
            if ist[IST.NREJ_ROW] >= 2 and ist[IST.KORD] > 1 and io[IO.METHOD] > 2:
                # repeated error-test failures: fall back one order (as DASSL, CVODE do)
                ist[IST.KORD] -= 1
                ist[IST.NSAME] = 0
            continue
        ist[IST.NREJ_ROW] = 0
        if booked:
            cnt[CNT.NSTORE] += 1
        if ist[IST.FLUX_LEFT] > 0:
            ist[IST.FLUX_LEFT] -= 1
        # -- order for the next step (variable-order BDF only) ---------------------------------
        kn = k
        fac = fo[FO.FAC_MAX] if en == 0.0 else \
            min(fo[FO.FAC_MAX], fo[FO.SAFETY] * en ** (-1.0 / (q + 1)))
        if io[IO.METHOD] > 2 and nh >= 2 and fo[FO.FIXED] == 0.0:
            ist[IST.NSAME] += 1
            if ist[IST.NSAME] > k:
                em, ep = _order_errors(Wk, Y, Vh, Tn, xs, wm, wp, t_new, k, nh, io[IO.METHOD],
                                        n_p, nc)
                fm = 0.0 if em < 0.0 else (fo[FO.FAC_MAX] if em == 0.0 else
                                           fo[FO.SAFETY] * em ** (-1.0 / k))
                fp = 0.0 if ep < 0.0 else (fo[FO.FAC_MAX] if ep == 0.0 else
                                           fo[FO.SAFETY] * ep ** (-1.0 / (k + 2)))
                if fm > fac and fm >= fp:
                    kn = k - 1
                    fac = min(fo[FO.FAC_MAX], fm)
                elif fp > fac:
                    kn = k + 1
                    fac = min(fo[FO.FAC_MAX], fp)
                # the next decision after another k + 1 steps (as CVODE's qwait)
                ist[IST.NSAME] = 0
        # fixed methods (and fixed steps) use their highest order once history allows
        ist[IST.KORD] = kn if (io[IO.METHOD] > 2 and fo[FO.FIXED] == 0.0) else io[IO.METHOD]
        # -- accept: shift the history -----------------------------------------------------
        nrow = Y.shape[0]
        for r in range(nrow - 1, 0, -1):
            Tn[r] = Tn[r - 1]
            for i in range(n_p):
                Y[r, i] = Y[r - 1, i]
        Tn[0] = t_new
        for i in range(n_p):
            Y[0, i] = wy[i]
        for r in range(Vh.shape[0] - 1, 0, -1):
            for i in range(n_p):
                Vh[r, i] = Vh[r - 1, i]
            for b in range(Bh.shape[1]):
                Bh[r, b] = Bh[r - 1, b]
        for i in range(n_p):
            Vh[0, i] = wV[i]
        for b in range(Bh.shape[1]):
            Bh[0, b] = bnew[b]
        pm = st[ST.PMAX]
        for i in range(n_p):
            if leaky and i < nc and K.law_Ul[K.cell_law[i]] > 0.0:
                continue    # a squeezed valve cell's pressure spikes, it sets no scale
            if abs(wy[i]) > pm:
                pm = abs(wy[i])
        st[ST.PMAX] = pm
        if io[IO.ATOL_AUTO] != 0:
            # the default atol follows the pressure scale of the run so far
            st[ST.ATOL_EFF] = max(st[ST.ATOL_EFF], fo[FO.RTOL] * pm)
        st[ST.T] = t_new
        cnt[CNT.STEPS] += 1
        ist[IST.ORDER] = q
        cnt[CNT.ORD1 + q - 1] += 1
        ist[IST.NHIST] = min(nh + 1, nrow)
        hn = h * fac
        if landing and st[ST.H_KEEP] > hn:
            hn = st[ST.H_KEEP]
        if jb >= 0 and t_new == bps[jb]:
            # a breakpoint: the solution's derivative (or the state) jumps; restart once
            # the outputs inside this step are out
            ist[IST.KORD] = 1
            ist[IST.NSAME] = 0
            ist[IST.NEED_REINIT] = 1 if S.bp_jump[jb] else 2
        if fo[FO.FIXED] > 0.0:
            hn = fo[FO.FIXED]
        st[ST.H] = hn
        if io[IO.N_CH_MON] > 0 or Mo.v_cell.size > 0:
            for i in range(n_p):
                wP[i] = Y[0, i]
            _monitor(K, S, Mo, Hi, wP, wV, fo, io, Tn[1], t_new, ist)
        ist[IST.STEP_PENDING] = io[IO.SAVE_STEPS]
