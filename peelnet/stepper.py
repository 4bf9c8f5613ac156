r"""The time loop: adaptive implicit steps with Newton, in compiled code.

The discrete network is a DAE in conservative form: ``d/dt V(y) = F(y, t)`` for cells
(``V`` the stored volume), ``0 = F(y, t)`` for nodes. Steps, with ``V`` conserved:

* implicit Euler (``"euler"``): ``V_{n+1} - V_n = h F_{n+1}``;
* variable-step BDF2 (``"bdf2"``, ratio ``w = h_n / h_{n-1}``):
  ``V_{n+1} - c_1 V_n + c_2 V_{n-1} = h (1+w)/(1+2w) F_{n+1}`` with
  ``c_1 = (1+w)^2/(1+2w)``, ``c_2 = w^2/(1+2w)``.

Both are L-stable. Implicit Euler keeps the discrete maximum principle for any step
(monotone fluxes, increasing storage); BDF2 does not guarantee it (its ``-c_2`` weight)
and is measured instead (``tests/test_stepper.py``). Boundary volumes are integrated with
the same formula as ``V``, so ``sum V - sum B`` is invariant up to the Newton residual.

Local errors come from divided differences of the accepted history (the predictor
difference): ``h/(h+h_1) (y - P_1)`` for Euler and
``h (h+h_1) / ((2h+h_1)(h+h_1+h_2)) (y - P_2)`` for BDF2, measured in the weighted RMS
norm ``|e_i| / (atol + rtol max(|y_n|, |y_{n+1}|))``. After a restart (start, or a
schedule breakpoint) Euler's first step compares with ``h y'_n``.

:func:`advance` runs steps until ``t_stop``, a breakpoint it must land on, a callable
boundary value it needs from Python, a step budget, or a failure, and returns a status.
All loop state lives in the ``st``/``ist`` arrays and the history, so a call can resume
where the previous one returned.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from ._jit import jit
from .gap import law_eval
from .kernels import assemble, assemble_step, schedule_value
from .linalg import back_substitute, factor, solve, solve_nodes

# ---- option slots (fo: float options, io: int options) ---------------------------------
RTOL, ATOL, DT_MAX, DT_MIN, SAFETY, FAC_MAX, FAC_MIN, KAPPA, MASS_TOL, FLUSH, H_RESTART, \
    P_WET, FIXED = range(13)
N_FO = 13
METHOD, MAXIT, REUSE, MAX_STEPS, N_CH_MON, ACTIVE, BUFFER = range(7)
N_IO = 7

# ---- state slots (st: floats, ist: ints) -----------------------------------------------
T, H, H_KEEP, ATOL_EFF, PMAX, FUN_T, T_REQ, LAST_ERR, JAC_HB, LAST_DX = range(10)
N_ST = 10
NHIST, STEPS, REJECTED, NEWTON, NJAC, NFAC, NRES, NFAIL, JAC_VALID, NEV, ORDER, \
    CALL_STEPS, FAIL_WHERE, NBREACH, ACTIVE_CELLS, KORD, NSAME, NREJ_ROW = range(18)
NORD = 18          # NORD + k - 1: accepted steps taken at order k (k = 1..5)
N_IST = 23

# ---- status codes ----------------------------------------------------------------------
DONE, NEED_BC, BUDGET, FAIL_STEP, FAIL_NONFINITE, EVENTS_FULL = range(6)
STATUS_TEXT = {
    DONE: "reached the stop time",
    NEED_BC: "needs callable boundary values",
    BUDGET: "step budget of this call used",
    FAIL_STEP: "step size fell below the minimum (Newton or error test kept failing)",
    FAIL_NONFINITE: "non-finite values in the solution",
    EVENTS_FULL: "event buffer full",
}

#: method name -> highest BDF order (BDF1 is implicit Euler; "bdf" varies the order)
METHODS = {"euler": 1, "bdf2": 2, "bdf": 5}
#: history rows kept: the order-(k+1) error estimate of BDF-5 needs 7 past states
N_HIST = 7

#: A cell counts as wet for front tracking above this fraction of the pressure at the
#: channel end being filled: it skips the partly filled front cell and its precursor,
#: whose p^3 lies below the linear front profile (measured: 0.09 cells worst error
#: against the similarity solution, ``tests/test_similarity.py``).
FRONT_REL = 0.03

Work = namedtuple("Work", ["P", "q", "F", "dF", "V", "dV", "bflux", "cu", "cG", "cJ", "Jd",
                           "R", "dx", "y", "ypred", "err", "Vhist", "scale", "ydot",
                           "funvals", "bvals", "bnew"])
Sched = namedtuple("Sched", ["offs", "times", "left", "right", "is_fun", "n_dir", "bps",
                             "bp_jump"])
Hist = namedtuple("Hist", ["Y", "Tn", "Vh", "Bh"])
Mon = namedtuple("Mon", ["ch_off", "z_end", "w_first", "w_last", "cell_z", "k_s", "k_e",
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
                V=z(K.n_cells), dV=z(nnz), bflux=z(system.n_bnd), cu=z(K.n_cells),
                cG=z(K.n_cells), cJ=z(K.n_cells), Jd=z(nnz), R=z(n_p), dx=z(n_p), y=z(n_p),
                ypred=z(n_p), err=z(n_p), Vhist=z(K.n_cells), scale=z(n_p), ydot=z(n_p),
                funvals=z(max(n_fun_vals, 0)), bvals=z(system.n_bnd), bnew=z(system.n_bnd))


# ---------------------------------------------------------------------------------------
# small compiled helpers
# ---------------------------------------------------------------------------------------

@jit
def _fill_bc(S, Wk, n_p, t, from_left):
    n_b = S.is_fun.size
    for b in range(n_b):
        if S.is_fun[b]:
            v = Wk.funvals[b]
        else:
            v = schedule_value(S.offs, S.times, S.left, S.right, b, t, from_left)
        Wk.bvals[b] = v
        if b < S.n_dir:
            Wk.P[n_p + b] = v
        else:
            Wk.q[b - S.n_dir] = v


@jit
def _wrms(x, scale, n):
    s = 0.0
    for i in range(n):
        r = x[i] / scale[i]
        s += r * r
    return math.sqrt(s / max(n, 1))


@jit
def _residual(K, Wk, hb, n_p):
    nc = K.n_cells
    for i in range(nc):
        Wk.R[i] = Wk.V[i] - Wk.Vhist[i] - hb * Wk.F[i]
    for i in range(nc, n_p):
        Wk.R[i] = -hb * Wk.F[i]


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

    A free node takes part when it is on a manifold, is a source, is under pressure, or
    an active channel range reaches it. A node under pressure (or a source) makes the
    ``B`` end cells of its channels active, since it can push fluid into them; a node at
    zero pressure cannot, and leaves dry channels alone.
    """
    n_ch = K.ch_off.size - 1
    nc = K.n_cells
    for j in range(A.node_on.size):
        on = K.node_lin[j] == 1 or P[nc + j] != 0.0
        A.node_on[j] = 1 if on else 0
    for k in range(K.src_row.size):
        A.node_on[K.src_row[k] - nc] = 1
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
            if ju >= 0 and (P[nc + ju] != 0.0 or _is_src(K, ju)) and _touch(K, A, c, 0, B):
                changed = True
            if jv >= 0 and (P[nc + jv] != 0.0 or _is_src(K, jv)) and _touch(K, A, c, 1, B):
                changed = True
        if not changed:
            break


@jit
def _is_src(K, j):
    r = K.n_cells + j
    for k in range(K.src_row.size):
        if K.src_row[k] == r:
            return True
    return False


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
def _set_active(K, A, P, io):
    """Active set of the coming step from the current pressures ``P`` (and the boundary
    values at the step's end): the nonzero cells of each channel plus ``B`` dry cells on
    either side, the end cells next to a node under pressure, every node on a manifold,
    a source, or a channel that reaches it. Channels with valves or a pre-wet gap stay
    fully active. With the active set switched off, everything is active."""
    B = io[BUFFER]
    n_ch = K.ch_off.size - 1
    total = 0
    if io[ACTIVE] == 0:
        for c in range(n_ch):
            A.lo[c] = 0
            A.hi[c] = K.ch_off[c + 1] - K.ch_off[c]
        for j in range(A.node_on.size):
            A.node_on[j] = 1
        _build_faces(K, A)
        return K.n_cells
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
        if hi <= lo:
            lo = 0
            hi = 0
        A.lo[c] = lo
        A.hi[c] = hi
    _nodes_follow(K, A, P, B)
    _build_faces(K, A)
    for c in range(n_ch):
        total += A.hi[c] - A.lo[c]
    return total


@jit
def _breach(K, A, y, P, thr, B):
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
def _kirchhoff_update(K, A, y, dx):
    """Newton update of free nodes joined only by channels, taken in potential space.

    The linear step ``dp`` becomes ``p_new = Phi^-1(Phi(p) + K(p) dp)`` in the law of
    the node's most conductive channel at ``p`` (same first order, so quadratic
    convergence is kept): a node fed into dry channels, where ``K(p) ~ 0`` and the
    plain update overshoots by orders of magnitude, lands near the right potential at
    once. ``dx`` is overwritten with the actual increment.
    """
    nc = K.n_cells
    for j in range(K.node_law.size):
        if K.node_law[j] < 0 or A.node_on[j] == 0:
            continue
        i = nc + j
        p = y[i]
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
        if l < 0:
            continue
        r = law_eval(p, 0.0, K.law_U0[l], K.law_alpha[l], 0.0, K.law_Uc[l], K.law_Jc[l],
                     K.law_Ic[l], K.law_thin[l])
        target = r[4] + r[3] * K.law_alpha[l] * dx[i]
        if target > 0.0:
            pn = _inverse_J(target, K.law_U0[l], K.law_alpha[l], K.law_Uc[l], K.law_Jc[l],
                            K.law_Ic[l], K.law_thin[l], p + dx[i])
            dx[i] = pn - p


@jit
def _newton(K, LP, LW, A, Wk, fo, io, st, ist, hb, n_p, reuse):
    """Solve the implicit step for ``Wk.y`` (starting from it). Returns 0 on success.

    ``reuse``: simplified Newton (keep the Jacobian while the increments contract).
    """
    maxit = io[MAXIT]
    kappa = fo[KAPPA]
    flush = fo[FLUSH]
    nold = 0.0
    rate = -1.0
    inc_ok = False
    y = Wk.y
    polish = False
    jac_now = False      # Jacobian assembled at the iterate the last increment came from
    for it in range(maxit + 1):
        for i in range(n_p):
            Wk.P[i] = y[i]
        need_jac = False
        if not inc_ok:
            need_jac = (not reuse) or ist[JAC_VALID] == 0
        if polish:
            need_jac = True
        if need_jac or st[JAC_HB] != hb:
            # a new Jacobian (or a reused one at a new step size) is assembled into Jd
            need_jac = True
        assemble_step(K, A, Wk.P, Wk.q, need_jac, hb, Wk.Vhist, Wk.R, Wk.Jd, Wk.V, Wk.bflux,
                      Wk.cG, Wk.cJ)
        ist[NRES] += 1
        if inc_ok:
            # increments have converged; accept once the global mass defect is negligible:
            # the books cover cells and junctions (a flow inlet is booked with the flow
            # that actually left it, so its own row does not count)
            sres = 0.0
            svol = 0.0
            for i in range(n_p):
                sres += Wk.R[i]
            for k in range(K.src_row.size):
                sres -= Wk.R[K.src_row[k]]
            for i in range(K.n_cells):
                svol += abs(Wk.V[i])
            for b in range(Wk.bflux.size):
                svol += hb * abs(Wk.bflux[b])
            if abs(sres) <= fo[MASS_TOL] * svol:
                return 0
            # a (simplified-Newton) state whose mass defect is not yet negligible: one
            # step with a fresh Jacobian converges it quadratically
            polish = True
            if it == maxit:
                ist[FAIL_WHERE] = 4
                return 1
            assemble_step(K, A, Wk.P, Wk.q, True, hb, Wk.Vhist, Wk.R, Wk.Jd, Wk.V,
                          Wk.bflux, Wk.cG, Wk.cJ)
            need_jac = True
        if it == maxit:
            return 1
        if need_jac:
            jac_now = True
            ist[NJAC] += 1
            ist[JAC_VALID] = 1
            st[JAC_HB] = hb
            ist[NFAC] += 1
            if factor(LP, LW, Wk.Jd, A, hb) != 0:
                ist[JAC_VALID] = 0
                ist[FAIL_WHERE] = 1
                return 1
        for i in range(n_p):
            Wk.R[i] = -Wk.R[i]
        solve_nodes(LP, LW, Wk.Jd, Wk.R, Wk.dx, A)
        _kirchhoff_update(K, A, y, Wk.dx)       # before the cells follow the nodes
        back_substitute(LP, LW, Wk.dx, A)
        ist[NEWTON] += 1
        for i in range(n_p):
            yi = y[i] + Wk.dx[i]
            if abs(yi) < flush:
                yi = 0.0
            y[i] = yi
        nd = _wrms(Wk.dx, Wk.scale, n_p)
        st[LAST_DX] = nd
        if not np.isfinite(nd):
            ist[JAC_VALID] = 0
            ist[FAIL_WHERE] = 2
            return 1
        if it > 0:
            rate = nd / nold if nold > 0 else 0.0
            if rate >= 0.9:
                if reuse and not jac_now:
                    # slow with a Jacobian from an earlier iterate: take a fresh one here
                    # and go on (full Newton from this iterate)
                    ist[JAC_VALID] = 0
                    nold = nd
                    rate = -1.0
                    jac_now = True
                    continue
                ist[FAIL_WHERE] = 3
                return 1
        jac_now = False
        if nd == 0.0 or (rate >= 0.0 and rate / (1.0 - rate) * nd < kappa) or \
                (rate < 0.0 and nd < 0.1 * kappa):
            inc_ok = True
        nold = nd
    return 1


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
def _ydot(K, LP, LW, Wk, ist, n_p):
    """y' at the current P (cells: F / V'; nodes: 0) for the restart error estimate."""
    assemble(K, Wk.P, Wk.q, True, Wk.F, Wk.dF, Wk.V, Wk.dV, Wk.bflux, Wk.cu, Wk.cG, Wk.cJ)
    ist[NRES] += 1
    for i in range(K.n_cells):
        Wk.ydot[i] = Wk.F[i] / Wk.dV[K.cell_pos[i, 0]]
    for i in range(K.n_cells, n_p):
        Wk.ydot[i] = 0.0


@jit
def _front_of(P, o, e, z, wlast, k, from_start):
    """Sub-cell front position from the channel start, given the first dry cell ``k``.

    ``p^3`` (linear in distance near a porous-medium front) is extrapolated to zero
    through the last two wet cells; beyond the channel when every cell is wet.
    """
    if from_start:
        if k == 0:
            return 0.0
        a = o + k - 1
        va = P[a] ** 3
        if k >= 2:
            vb = P[a - 1] ** 3
            if vb > va:
                return z[a] + (z[a] - z[a - 1]) * va / (vb - va)
        return z[a] + 0.5 * wlast
    n = e - o
    if k == 0:
        return z[e - 1] + 0.5 * wlast
    a = e - k
    va = P[a] ** 3
    if k >= 2:
        vb = P[a + 1] ** 3
        if vb > va:
            return z[a] - (z[a + 1] - z[a]) * va / (vb - va)
    return z[a] - 0.5 * (z[o + 1] - z[o] if n > 1 else 0.0)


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
def _monitor(Mo, P, fo, io, t0, t1, ist):
    """Front-arrival events: the front from one end of a channel reaches the other end.

    The filling side is the end whose cell has the higher pressure; its front is
    followed (``_scan``) and, when no dry cell is left, the arrival is reported if the
    far-end cell is the lowest (one front crossed the channel; two fronts meeting leave
    their minimum inside). The time is interpolated inside the step with ``front^2``
    linear in time (fronts move like sqrt(t)).
    """
    pwet = fo[P_WET]
    rel = FRONT_REL
    for c in range(io[N_CH_MON]):
        o = Mo.ch_off[c]
        e = Mo.ch_off[c + 1]
        n = e - o
        L = Mo.z_end[c]
        side = 0 if P[o] >= P[e - 1] else 1
        done = Mo.done_s if side == 0 else Mo.done_e
        if done[c] != 0:
            continue
        # once the last cell counts as wet it may still be the partly filled front cell:
        # extrapolate through the two cells before it
        if side == 0:
            k = _scan(P, o, 1, n, Mo.k_s[c], pwet, rel)
            Mo.k_s[c] = k
            f = _front_of(P, o, e, Mo.cell_z, Mo.w_last[c], min(k, n - 1), True)
            prev = Mo.f_s[c]
            far_low = n < 2 or P[e - 1] <= P[e - 2]
        else:
            k = _scan(P, e - 1, -1, n, Mo.k_e[c], pwet, rel)
            Mo.k_e[c] = k
            f = L - _front_of(P, o, e, Mo.cell_z, Mo.w_first[c], min(k, n - 1), False)
            prev = Mo.f_e[c]
            far_low = n < 2 or P[o] <= P[o + 1]
        if k == 0:
            f = 0.0
        if f >= L or (k == n and n < 3):
            f = max(f, L)
            if far_low:
                tt = t1
                if f > prev:
                    tt = t0 + (t1 - t0) * (L * L - prev * prev) / (f * f - prev * prev)
                    tt = min(max(tt, t0), t1)
                m = ist[NEV]
                if m < Mo.ev_t.size:
                    Mo.ev_t[m] = tt
                    Mo.ev_kind[m] = side
                    Mo.ev_elem[m] = c
                    ist[NEV] = m + 1
            Mo.done_s[c] = 1
            Mo.done_e[c] = 1
        if side == 0:
            Mo.f_s[c] = max(f, 0.0)
        else:
            Mo.f_e[c] = max(f, 0.0)
    # valves: closure of the most squeezed cell, with hysteresis
    for v in range(Mo.v_cell.size):
        c = valve_closure(P[Mo.v_cell[v]], P[Mo.v_ctrl[v]], Mo.v_U0[v], Mo.v_alpha[v],
                          Mo.v_beta[v], Mo.v_Uc[v], Mo.v_Ul[v])
        st_ = Mo.v_state[v]
        thr = Mo.v_close[v] if st_ == 0 else Mo.v_open[v]
        flip = (st_ == 0 and c >= thr) or (st_ == 1 and c <= thr)
        if flip:
            c0 = Mo.v_prev[v]
            tt = t1
            if c != c0:
                tt = t0 + (t1 - t0) * (thr - c0) / (c - c0)
                tt = min(max(tt, t0), t1)
            m = ist[NEV]
            if m < Mo.ev_t.size:
                Mo.ev_t[m] = tt
                Mo.ev_kind[m] = EV_VALVE_CLOSED if st_ == 0 else EV_VALVE_OPENED
                Mo.ev_elem[m] = v
                ist[NEV] = m + 1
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
        return 0.0
    c = (uo - u) / (uo - Ul)
    return min(max(c, 0.0), 1.0)


# ---------------------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------------------

@jit
def _order_errors(Wk, Y, Tn, xs, dd, t_new, k, nh, kmax, n_p):
    """Normalised local errors the step just taken would have had at orders k-1 and k+1.

    The BDF-m local error is ``f[t_new, Tn[0..m]] prod_{j<m} (t_new - Tn[j]) / alpha_0(m)``
    with ``f[...]`` the divided difference of order m+1 through the new and past states
    (the same formula gives the order-k estimate used for step control). Returns -1 for
    an order that is not available.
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
    sm = 0.0
    sp = 0.0
    for i in range(n_p):
        dd[0] = Wk.y[i]
        for m in range(1, M + 1):
            dd[m] = Y[m - 1, i]
        for j in range(1, M + 1):
            for m in range(M, j - 1, -1):
                dd[m] = (dd[m] - dd[m - 1]) / (xs[m] - xs[m - j])
        if k >= 2:
            r = dd[k] * pm / am / Wk.scale[i]
            sm += r * r
        if M == k + 2:
            r = dd[k + 2] * pp / ap / Wk.scale[i]
            sp += r * r
    em = math.sqrt(sm / max(n_p, 1)) if k >= 2 else -1.0
    ep = math.sqrt(sp / max(n_p, 1)) if M == k + 2 else -1.0
    return em, ep


@jit
def advance(K, LP, LW, S, Wk, Hi, Mo, A, fo, io, st, ist, t_stop):
    """Advance until ``t_stop`` (landing on it exactly). Returns a status code."""
    n_p = K.n_p
    nc = K.n_cells
    Y, Tn, Vh, Bh = Hi.Y, Hi.Tn, Hi.Vh, Hi.Bh
    xs = np.zeros(N_HIST + 1)
    cv = np.zeros(N_HIST + 1)
    lw = np.zeros(N_HIST + 1)
    dd = np.zeros(N_HIST + 1)
    bps = S.bps
    ist[CALL_STEPS] = 0
    while True:
        t = st[T]
        if t >= t_stop:
            return DONE
        if ist[CALL_STEPS] >= io[MAX_STEPS]:
            return BUDGET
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
        if jb < 0 and ist[NHIST] >= 2 and target - t <= 1e-6 * (t - Tn[1]):
            st[T] = target
            Tn[0] = target
            return DONE
        h = min(st[H], fo[DT_MAX])
        if h < fo[DT_MIN] or h <= 16.0 * 2.2e-16 * abs(t) or not h > 0.0:
            return FAIL_STEP
        ist[CALL_STEPS] += 1
        if t + 1.05 * h >= target:
            st[H_KEEP] = h
            h = target - t
            t_new = target
            landing = True
        else:
            t_new = t + h
            landing = False
            st[H_KEEP] = 0.0
        # -- boundary values at the end of the step (limit from the left) ------------------
        if S.is_fun.size > 0:
            needs = False
            for b in range(S.is_fun.size):
                if S.is_fun[b]:
                    needs = True
            if needs and st[FUN_T] != t_new:
                st[T_REQ] = t_new
                return NEED_BC
        _fill_bc(S, Wk, n_p, t_new, True)
        # -- scheme coefficients: BDF of order k on the actual past times -------------------
        # alpha_j = l_j'(t_new) for the Lagrange basis on (t_new, Tn[0..k-1]); the
        # residual V - Vhist - hb F = 0 is sum_j alpha_j V_j = F divided by alpha_0
        nh = ist[NHIST]
        k = min(ist[KORD], nh - 1) if nh >= 2 else 1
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
        for i in range(nc):
            # Vhist = V_1 + sum_{j>=2} c_j (V_j - V_1), exactly V_1 for a state at rest
            v1 = Vh[0, i]
            acc = v1
            for j in range(2, k + 1):
                acc += cv[j] * (Vh[j - 1, i] - v1)
            Wk.Vhist[i] = acc
        # -- predictor: the polynomial through Y[0..k] at t_new -------------------------------
        if nh >= 2:
            for m in range(k + 1):
                lm = 1.0
                for n_ in range(k + 1):
                    if n_ != m:
                        lm *= (t_new - Tn[n_]) / (Tn[m] - Tn[n_])
                lw[m] = lm
            for i in range(n_p):
                acc = 0.0
                for m in range(k + 1):
                    acc += lw[m] * Y[m, i]
                Wk.ypred[i] = acc
        else:
            for i in range(n_p):
                Wk.P[i] = Y[0, i]
            _ydot(K, LP, LW, Wk, ist, n_p)
            for i in range(n_p):
                Wk.ypred[i] = Y[0, i]
        atol = st[ATOL_EFF]
        rtol = fo[RTOL]
        for i in range(n_p):
            Wk.scale[i] = atol + rtol * abs(Y[0, i])
            Wk.P[i] = Y[0, i]
        ist[ACTIVE_CELLS] = _set_active(K, A, Wk.P, io)
        # -- Newton (redone on a wider active set if the step reached its edge) ------------
        for _attempt in range(64):
            for i in range(n_p):
                Wk.y[i] = Wk.ypred[i]
            _zero_inactive(K, A, Wk.y)
            fail = _newton(K, LP, LW, A, Wk, fo, io, st, ist, hb, n_p, io[REUSE] != 0)
            if fail != 0 and io[REUSE] != 0:
                # simplified Newton failed: redo the step once with full Newton
                ist[JAC_VALID] = 0
                for i in range(n_p):
                    Wk.y[i] = Wk.ypred[i]
                _zero_inactive(K, A, Wk.y)
                fail = _newton(K, LP, LW, A, Wk, fo, io, st, ist, hb, n_p, False)
            if fail != 0 or io[ACTIVE] == 0:
                break
            if not _breach(K, A, Wk.y, Wk.P, fo[P_WET], io[BUFFER]):
                break
            ist[NBREACH] += 1
            ist[JAC_VALID] = 0
        if fail != 0:
            ist[NFAIL] += 1
            ist[REJECTED] += 1
            ist[JAC_VALID] = 0
            st[H] = 0.25 * h
            continue
        # -- local error -------------------------------------------------------------------------
        for i in range(n_p):
            Wk.scale[i] = atol + rtol * max(abs(Y[0, i]), abs(Wk.y[i]))
        if nh >= 2:
            # local error of BDF-k: (y - y_pred) / (alpha_0 (t_new - Tn[k]))
            cf = 1.0 / (a0 * (t_new - Tn[k]))
            for i in range(n_p):
                Wk.err[i] = cf * (Wk.y[i] - Wk.ypred[i])
        else:
            for i in range(nc):
                Wk.err[i] = 0.5 * (Wk.y[i] - Y[0, i] - h * Wk.ydot[i])
            for i in range(nc, n_p):
                Wk.err[i] = 0.0
        q = k
        en = _wrms(Wk.err, Wk.scale, n_p)
        st[LAST_ERR] = en
        if not np.isfinite(en):
            return FAIL_NONFINITE
        if fo[FIXED] > 0.0:
            en = 0.0
        if en > 1.0:
            ist[REJECTED] += 1
            ist[NREJ_ROW] += 1
            fac = max(fo[FAC_MIN], fo[SAFETY] * en ** (-1.0 / (q + 1)))
            st[H] = h * fac
            if ist[NREJ_ROW] >= 2 and ist[KORD] > 1 and io[METHOD] > 2:
                # repeated error-test failures: fall back one order (as DASSL, CVODE do)
                ist[KORD] -= 1
                ist[NSAME] = 0
            continue
        ist[NREJ_ROW] = 0
        # -- order for the next step (variable-order BDF only) ---------------------------------
        kn = k
        fac = fo[FAC_MAX] if en == 0.0 else min(fo[FAC_MAX], fo[SAFETY] * en ** (-1.0 / (q + 1)))
        if io[METHOD] > 2 and nh >= 2 and fo[FIXED] == 0.0:
            ist[NSAME] += 1
            if ist[NSAME] > k:
                em, ep = _order_errors(Wk, Y, Tn, xs, dd, t_new, k, nh, io[METHOD], n_p)
                fm = 0.0 if em < 0.0 else (fo[FAC_MAX] if em == 0.0 else
                                           fo[SAFETY] * em ** (-1.0 / k))
                fp = 0.0 if ep < 0.0 else (fo[FAC_MAX] if ep == 0.0 else
                                           fo[SAFETY] * ep ** (-1.0 / (k + 2)))
                if fm > fac and fm >= fp:
                    kn = k - 1
                    fac = min(fo[FAC_MAX], fm)
                elif fp > fac:
                    kn = k + 1
                    fac = min(fo[FAC_MAX], fp)
                if kn != k:
                    ist[NSAME] = 0
        # fixed methods (and fixed steps) use their highest order once history allows
        ist[KORD] = kn if (io[METHOD] > 2 and fo[FIXED] == 0.0) else io[METHOD]
        # -- accept ----------------------------------------------------------------------------
        nrow = Y.shape[0]
        for r in range(nrow - 1, 0, -1):
            Tn[r] = Tn[r - 1]
            for i in range(n_p):
                Y[r, i] = Y[r - 1, i]
        Tn[0] = t_new
        for i in range(n_p):
            Y[0, i] = Wk.y[i]
        for b in range(Bh.shape[1]):
            b1 = Bh[0, b]
            acc = b1
            for j in range(2, k + 1):
                acc += cv[j] * (Bh[j - 1, b] - b1)
            Wk.bnew[b] = acc + hb * Wk.bflux[b]
        for r in range(Vh.shape[0] - 1, 0, -1):
            for i in range(nc):
                Vh[r, i] = Vh[r - 1, i]
            for b in range(Bh.shape[1]):
                Bh[r, b] = Bh[r - 1, b]
        for i in range(nc):
            Vh[0, i] = Wk.V[i]
        for b in range(Bh.shape[1]):
            Bh[0, b] = Wk.bnew[b]
        pm = st[PMAX]
        for i in range(n_p):
            if abs(Wk.y[i]) > pm:
                pm = abs(Wk.y[i])
        st[PMAX] = pm
        st[T] = t_new
        ist[STEPS] += 1
        ist[ORDER] = q
        ist[NORD + q - 1] += 1
        hn = h * fac
        if landing and st[H_KEEP] > hn:
            hn = st[H_KEEP]
        if jb >= 0 and t_new == bps[jb]:
            ist[NHIST] = 1
            if io[METHOD] > 2:
                ist[KORD] = 1
                ist[NSAME] = 0
            if S.bp_jump[jb]:
                hn = min(hn, fo[H_RESTART])
        else:
            ist[NHIST] = min(nh + 1, nrow)
        if fo[FIXED] > 0.0:
            hn = fo[FIXED]
        st[H] = hn
        if io[N_CH_MON] > 0 or Mo.v_cell.size > 0:
            for i in range(n_p):
                Wk.P[i] = Y[0, i]
            _monitor(Mo, Wk.P, fo, io, Tn[1], t_new, ist)
            if ist[NEV] >= Mo.ev_t.size:
                return EVENTS_FULL
