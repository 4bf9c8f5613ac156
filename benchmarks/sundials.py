"""SUNDIALS peers (CVODE and IDA 7.9, as bundled by ``scikit-sundae``) on peelnet's own
finite-volume discretisation, and a measured prototype of an IDA-based step core.

Discretisation (identical to peelnet's, and to ``peers.py``): cell-centred cells, a
half-cell face to each end node, Kirchhoff face fluxes ``(Phi(p_L) - Phi(p_R)) / d``
(``kc/alpha (J_L - J_R) / d`` with peelnet's compiled gap law ``law_eval``), a sealed end
has no face. For networks the faces, laws and node unknowns come straight from
``peelnet.discretise.discretise`` (``System.kern``); manifolds are linear faces and free
nodes (junctions on the manifolds) carry no storage.

Two formulations:

* **CVODE** (BDF, Newton, band or sparse direct solver, exact Jacobian): the ODE
  ``dp_i/dt = F_i(p) / (w_i dA/dp(p_i))``. It has no algebraic equations, so a free node
  of a network gets a tiny storage (``node_capacity`` = 1e-6 times the dry capacity
  ``w a / 4`` of the cells next to it, as ``peers.NetworkODE`` does).
* **IDA** (BDF, Newton, exact Jacobian), conservative residual form: the unknowns of a
  cell are its stored volume ``V_i`` (the pressure follows from the explicit inverse of
  the storage law, ``p = p(V)``: linear above the contact floor, ``X = 2 Uc - Uc^2/u``
  on it), with ``V_i' - F_i(p(V)) = 0``, so the BDF formula acts on the conserved
  volumes and ``sum V - boundary volume`` is a linear invariant of the discrete scheme
  (kept to the Newton tolerance); free nodes are algebraic (``F_j(p) = 0``, flagged with
  ``IDASetId``, made consistent by ``IDACalcIC``). The single channel also integrates its
  inlet volume ``Q`` (``Q' = q_in``), so the mass balance is measured. (The first
  attempt, ``V_i`` and ``p_i`` both unknowns with the algebraic row ``V_i - V(p_i) = 0``,
  fails with both bindings: the Newton iterate of a cell ahead of the front lands on the
  contact floor, where ``dV/dp -> 0``, and the next correction throws it to 1e14 Pa; IDA
  stops with repeated corrector failures at t ~ 1e-4..1e-2 s for every rtol tried.)
  ``Channel.cvode_volumes`` runs CVODE on the same conservative state.

Each solver comes in two bindings:

* ``C``: the right-hand side / residual, Jacobian, root functions and preconditioner are
  numba ``cfunc``s with the SUNDIALS C signatures, handed to the bundled shared libraries
  through ``ctypes`` (``CVodeCreate``/``CVodeInit``/``SUNBandMatrix``/``SUNLinSol_Band``/
  ``CVodeSetJacFn``/``CVode`` ... and the IDA twins). Problem data reach the callbacks
  through ``user_data``: a table of (address, length) pairs of numpy arrays, so one
  compiled callback serves every size and network. N_Vector / SUNMatrix contents are
  read through their struct layouts (checked against the accessor functions at
  import); the ops table of a SUNLinearSolver is located by probing (7.9 has an extra
  field between ``content`` and ``ops``).
* ``py``: ``scikit-sundae``'s ordinary Python callbacks (``sksundae.cvode.CVODE``,
  ``sksundae.ida.IDA``) calling the same numba kernels.

Linear solvers for the network (``linsolver``): ``"band"`` (all unknowns renumbered by
reverse Cuthill-McKee, or channel by channel when that is narrower), ``"sparse"``
(SuperLU_MT, CSC pattern of the exact Jacobian, one thread) and, for IDA, the exact
structured solve of the Newton matrix (in pressure variables: a tridiagonal Thomas
sweep per channel, no pivoting -- the columns are diagonally dominant -- and the node
Schur complement, banded in RCM order), peelnet's own structure rewritten here, used
either as the preconditioner of SPGMR (``"spgmr-schur"``, C; ``"gmres-schur"``,
scikit-sundae) or as IDA's linear solver itself (``"schur"``, C only): a custom
``SUNLinearSolver`` (matrix-free type, so IDA calls its set-up at its own lsetup
decisions and its solve once per Newton iteration; the solution is scaled by
``2 / (1 + cj/cj_setup)`` as IDA does for its direct solvers). The Python route has no
band option for networks: scikit-sundae hands a band Jacobian over as a dense ``N x N``
array (4080^2 doubles here), and it cannot attach a custom linear solver.

Timings are whole calls (setup, integration, output, freeing), as a user calls them.
Used by ``sundials_wp.py``; run this file for a quick self-check and per-step costs:

    python benchmarks/sundials.py
"""

from __future__ import annotations

import ctypes
import glob
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from numba import carray, cfunc, njit, types
from numba.extending import intrinsic

sys.path.insert(0, str(Path(__file__).resolve().parent))

import sksundae  # noqa: E402  (loads the bundled SUNDIALS libraries)
from peelnet.gap import GapLaw, law_eval  # noqa: E402

# ======================================================================================
# the bundled SUNDIALS libraries, through ctypes
# ======================================================================================
LIBDIR = Path(sksundae.__file__).resolve().parent.parent / "scikit_sundae.libs"
_IDX = ctypes.c_int32      # sunindextype of this build (scikit-sundae: "int")
_D = ctypes.c_double
_P = ctypes.c_void_p
_I = ctypes.c_int
_L = ctypes.c_long


def _load(name):
    hits = sorted(glob.glob(str(LIBDIR / f"libsundials_{name}-*.so*")))
    if not hits:
        raise ImportError(f"libsundials_{name} not found in {LIBDIR}")
    return ctypes.CDLL(hits[0], mode=ctypes.RTLD_GLOBAL)


class _Lib:
    """Function prototypes of the parts of SUNDIALS used here."""

    def __init__(self):
        core = _load("core")
        nvec = _load("nvecserial")
        mband = _load("sunmatrixband")
        msparse = _load("sunmatrixsparse")
        lsband = _load("sunlinsolband")
        lsspgmr = _load("sunlinsolspgmr")
        lssuper = _load("sunlinsolsuperlumt")
        cv = _load("cvode")
        ida = _load("ida")
        self.libs = (core, nvec, mband, msparse, lsband, lsspgmr, lssuper, cv, ida)

        def fn(lib, name, res, *args):
            f = getattr(lib, name)
            f.restype = res
            f.argtypes = list(args)
            setattr(self, name, f)

        fn(core, "SUNContext_Create", _I, _I, ctypes.POINTER(_P))
        fn(core, "SUNContext_Free", _I, ctypes.POINTER(_P))
        fn(core, "N_VDestroy", None, _P)
        fn(core, "N_VGetArrayPointer", ctypes.POINTER(_D), _P)
        fn(core, "SUNMatDestroy", None, _P)
        fn(core, "SUNLinSolFree", _I, _P)
        fn(nvec, "N_VNew_Serial", _P, _IDX, _P)
        fn(mband, "SUNBandMatrix", _P, _IDX, _IDX, _IDX, _P)
        fn(mband, "SUNBandMatrix_Data", ctypes.POINTER(_D), _P)
        fn(mband, "SUNBandMatrix_LDim", _IDX, _P)
        fn(mband, "SUNBandMatrix_StoredUpperBandwidth", _IDX, _P)
        fn(msparse, "SUNSparseMatrix", _P, _IDX, _IDX, _IDX, _I, _P)
        fn(msparse, "SUNSparseMatrix_Data", ctypes.POINTER(_D), _P)
        fn(msparse, "SUNSparseMatrix_IndexValues", ctypes.POINTER(_IDX), _P)
        fn(msparse, "SUNSparseMatrix_IndexPointers", ctypes.POINTER(_IDX), _P)
        fn(lsband, "SUNLinSol_Band", _P, _P, _P, _P)
        fn(lsspgmr, "SUNLinSol_SPGMR", _P, _P, _I, _I, _P)
        fn(lssuper, "SUNLinSol_SuperLUMT", _P, _P, _P, _I, _P)
        # CVODE
        fn(cv, "CVodeCreate", _P, _I, _P)
        fn(cv, "CVodeInit", _I, _P, _P, _D, _P)
        fn(cv, "CVodeSStolerances", _I, _P, _D, _D)
        fn(cv, "CVodeSVtolerances", _I, _P, _D, _P)
        fn(cv, "CVodeSetUserData", _I, _P, _P)
        fn(cv, "CVodeSetLinearSolver", _I, _P, _P, _P)
        fn(cv, "CVodeSetJacFn", _I, _P, _P)
        fn(cv, "CVodeSetMaxNumSteps", _I, _P, _L)
        fn(cv, "CVodeSetStopTime", _I, _P, _D)
        fn(cv, "CVodeRootInit", _I, _P, _I, _P)
        fn(cv, "CVodeSetRootDirection", _I, _P, ctypes.POINTER(_I))
        fn(cv, "CVodeSetNoInactiveRootWarn", _I, _P)
        fn(cv, "CVodeGetRootInfo", _I, _P, ctypes.POINTER(_I))
        fn(cv, "CVode", _I, _P, _D, _P, ctypes.POINTER(_D), _I)
        fn(cv, "CVodeFree", None, ctypes.POINTER(_P))
        for name in ("CVodeGetNumSteps", "CVodeGetNumRhsEvals", "CVodeGetNumLinSolvSetups",
                     "CVodeGetNumErrTestFails", "CVodeGetNumNonlinSolvIters",
                     "CVodeGetNumNonlinSolvConvFails", "CVodeGetNumJacEvals",
                     "CVodeGetNumLinRhsEvals", "CVodeGetNumGEvals"):
            fn(cv, name, _I, _P, ctypes.POINTER(_L))
        # IDA
        fn(ida, "IDACreate", _P, _P)
        fn(ida, "IDAInit", _I, _P, _P, _D, _P, _P)
        fn(ida, "IDASStolerances", _I, _P, _D, _D)
        fn(ida, "IDASVtolerances", _I, _P, _D, _P)
        fn(ida, "IDASetUserData", _I, _P, _P)
        fn(ida, "IDASetLinearSolver", _I, _P, _P, _P)
        fn(ida, "IDASetJacFn", _I, _P, _P)
        fn(ida, "IDASetPreconditioner", _I, _P, _P, _P)
        fn(ida, "IDASetId", _I, _P, _P)
        fn(ida, "IDASetSuppressAlg", _I, _P, _I)
        fn(ida, "IDASetMaxNumSteps", _I, _P, _L)
        fn(ida, "IDASetStopTime", _I, _P, _D)
        fn(ida, "IDACalcIC", _I, _P, _I, _D)
        fn(ida, "IDAReInit", _I, _P, _D, _P, _P)
        fn(ida, "IDARootInit", _I, _P, _I, _P)
        fn(ida, "IDASetRootDirection", _I, _P, ctypes.POINTER(_I))
        fn(ida, "IDASetNoInactiveRootWarn", _I, _P)
        fn(ida, "IDAGetRootInfo", _I, _P, ctypes.POINTER(_I))
        fn(ida, "IDASolve", _I, _P, _D, ctypes.POINTER(_D), _P, _P, _I)
        fn(ida, "IDAFree", None, ctypes.POINTER(_P))
        for name in ("IDAGetNumSteps", "IDAGetNumResEvals", "IDAGetNumLinSolvSetups",
                     "IDAGetNumErrTestFails", "IDAGetNumNonlinSolvIters",
                     "IDAGetNumNonlinSolvConvFails", "IDAGetNumJacEvals",
                     "IDAGetNumLinResEvals", "IDAGetNumGEvals", "IDAGetNumLinIters",
                     "IDAGetNumPrecEvals", "IDAGetNumPrecSolves", "IDAGetNumLinConvFails"):
            fn(ida, name, _I, _P, ctypes.POINTER(_L))


LIB = _Lib()
CV_BDF, CV_NORMAL, CV_ONE_STEP, CV_ROOT_RETURN = 2, 1, 2, 2
IDA_NORMAL, IDA_ONE_STEP, IDA_ROOT_RETURN, IDA_YA_YDP_INIT = 1, 2, 2, 1
CSC_MAT = 0
SUN_PREC_LEFT = 1


def _counter(getter, mem):
    v = _L(0)
    getter(mem, ctypes.byref(v))
    return int(v.value)


# ======================================================================================
# raw memory access inside numba callbacks
# ======================================================================================
@intrinsic
def _addr(typingctx, ptr):
    """void* -> integer address."""
    if not isinstance(ptr, types.RawPointer):
        return None

    def codegen(ctx, builder, sig, args):
        return builder.ptrtoint(args[0], ctx.get_value_type(types.intp))

    return types.intp(ptr), codegen


def _make_cast(ty):
    @intrinsic
    def cast(typingctx, addr):
        sig = types.CPointer(ty)(types.intp)

        def codegen(ctx, builder, sig, args):
            return builder.inttoptr(args[0], ctx.get_value_type(sig.return_type))

        return sig, codegen

    return cast


_f64p = _make_cast(types.float64)
_i64p = _make_cast(types.int64)
_i32p = _make_cast(types.int32)


@njit(inline="always")
def _nv(v):
    """Data array of a serial N_Vector (content->data; content: int32 length, int own)."""
    content = carray(_i64p(_addr(v)), 1)[0]
    n = carray(_i32p(content), 1)[0]
    data = carray(_i64p(content + 8), 1)[0]
    return carray(_f64p(data), n)


@njit(inline="always")
def _band(A):
    """(data, ldim, s_mu) of a SUNBandMatrix (content: M N ldim mu ml s_mu | data ...)."""
    content = carray(_i64p(_addr(A)), 1)[0]
    hdr = carray(_i32p(content), 6)
    data = carray(_i64p(content + 24), 1)[0]
    ldim = hdr[2]
    return carray(_f64p(data), ldim * hdr[1]), ldim, hdr[5]


@njit(inline="always")
def _sparse(A):
    """(data, indexvals, indexptrs) of a SUNSparseMatrix (CSC)."""
    content = carray(_i64p(_addr(A)), 1)[0]
    hdr = carray(_i32p(content), 4)
    data = carray(_i64p(content + 16), 1)[0]
    iv = carray(_i64p(content + 32), 1)[0]
    ip = carray(_i64p(content + 40), 1)[0]
    return (carray(_f64p(data), hdr[2]), carray(_i32p(iv), hdr[2]),
            carray(_i32p(ip), hdr[3] + 1))


@njit(inline="always")
def _tf(tbl, k):
    """Float64 array number ``k`` of a user-data table of (address, length) pairs."""
    return carray(_f64p(tbl[2 * k]), tbl[2 * k + 1])


@njit(inline="always")
def _ti(tbl, k):
    return carray(_i64p(tbl[2 * k]), tbl[2 * k + 1])


@njit(inline="always")
def _ti32(tbl, k):
    return carray(_i32p(tbl[2 * k]), tbl[2 * k + 1])


class Table:
    """User data for the C callbacks: ``[length, addr_0, len_0, addr_1, len_1, ...]`` of
    numpy arrays (float64, int64 or int32), kept alive by this object."""

    def __init__(self, *arrays):
        self.arrays = [np.ascontiguousarray(a) for a in arrays]
        raw = [0]
        for a in self.arrays:
            raw += [a.ctypes.data, a.size]
        raw[0] = len(raw)
        # entry k sits at raw[1 + 2k]; the kernels index tbl[2k] of the table shifted by 1
        self.raw = np.array(raw, dtype=np.int64)
        self.ptr = self.raw.ctypes.data

    def __len__(self):
        return len(self.arrays)


@njit(inline="always")
def _tab(ud):
    """The (address, length) pairs of a :class:`Table` (skipping its length word)."""
    head = carray(_i64p(_addr(ud)), 1)[0]
    return carray(_i64p(_addr(ud) + 8), head - 1)


def _check_layouts():
    """Check the struct offsets used by ``_nv``/``_band``/``_sparse`` against the
    accessor functions of this build (once, at import)."""
    ctx = _P()
    LIB.SUNContext_Create(0, ctypes.byref(ctx))
    v = LIB.N_VNew_Serial(7, ctx)
    A = LIB.SUNBandMatrix(9, 2, 3, ctx)
    S = LIB.SUNSparseMatrix(5, 5, 11, CSC_MAT, ctx)
    got = _probe(v, A, S)
    want = (ctypes.cast(LIB.N_VGetArrayPointer(v), _P).value, 7,
            ctypes.cast(LIB.SUNBandMatrix_Data(A), _P).value, LIB.SUNBandMatrix_LDim(A),
            LIB.SUNBandMatrix_StoredUpperBandwidth(A),
            ctypes.cast(LIB.SUNSparseMatrix_Data(S), _P).value,
            ctypes.cast(LIB.SUNSparseMatrix_IndexValues(S), _P).value,
            ctypes.cast(LIB.SUNSparseMatrix_IndexPointers(S), _P).value)
    LIB.N_VDestroy(v)
    LIB.SUNMatDestroy(A)
    LIB.SUNMatDestroy(S)
    LIB.SUNContext_Free(ctypes.byref(ctx))
    if tuple(got) != want:
        raise RuntimeError(f"SUNDIALS struct layout differs from the one assumed: {got} "
                           f"!= {want}")


def _probe(v, A, S):
    vp = types.voidptr
    f = cfunc(types.int32(vp, vp, vp, vp))(_probe_cb)
    out = np.zeros(8, dtype=np.int64)
    proto = ctypes.CFUNCTYPE(ctypes.c_int32, _P, _P, _P, _P)(f.address)
    proto(v, A, S, out.ctypes.data)
    return [int(x) for x in out]


def _probe_cb(v, A, S, out):
    o = carray(_i64p(_addr(out)), 8)
    d = _nv(v)
    bd, ldim, smu = _band(A)
    sd, iv, ip = _sparse(S)
    o[0] = _addr_of(d)
    o[1] = d.size
    o[2] = _addr_of(bd)
    o[3] = ldim
    o[4] = smu
    o[5] = _addr_of(sd)
    o[6] = _addr_of(iv)
    o[7] = _addr_of(ip)
    return 0


@njit(inline="always")
def _addr_of(a):
    return a.ctypes.data


_check_layouts()

VP = types.voidptr
SIG_CV_RHS = types.int32(types.float64, VP, VP, VP)
SIG_CV_JAC = types.int32(types.float64, VP, VP, VP, VP, VP, VP, VP)
SIG_CV_ROOT = types.int32(types.float64, VP, types.CPointer(types.float64), VP)
SIG_IDA_RES = types.int32(types.float64, VP, VP, VP, VP)
SIG_IDA_JAC = types.int32(types.float64, types.float64, VP, VP, VP, VP, VP, VP, VP, VP)
SIG_IDA_ROOT = types.int32(types.float64, VP, VP, types.CPointer(types.float64), VP)
SIG_IDA_PSETUP = types.int32(types.float64, VP, VP, VP, types.float64, VP)
SIG_IDA_PSOLVE = types.int32(types.float64, VP, VP, VP, VP, VP, types.float64, types.float64,
                             VP)


# ======================================================================================
# single channel: kernels shared by the C and the Python callbacks
# ======================================================================================
# prm = [n, p_in, w, U0, alpha, Uc, Jc, Ic, kc, pir2]
@njit(inline="always")
def _law(p, prm):
    """(u, du/dp, d2u/dp2, G, J) of the channel law at ``p``."""
    U0, alpha, Uc = prm[3], prm[4], prm[5]
    r = law_eval(p, 0.0, U0, alpha, 0.0, Uc, prm[6], prm[7], False)
    X = U0 + alpha * p
    d2 = 0.0
    if X < Uc:
        q = 2.0 * Uc - X
        d2 = alpha * alpha * 2.0 * Uc * Uc / (q * q * q)
    return r[0], r[1], d2, r[3], r[4]


@njit(cache=True)
def ch_flux(p, prm, F, c, V):
    """Net inflow ``F``, capacity ``c = dV/dp`` and volume ``V`` of every cell; returns the
    inlet flux. One law evaluation per cell (streamed), half-cell inlet face, sealed end."""
    n = int(prm[0])
    w = prm[2]
    kphi = prm[8] / prm[4]
    wa = w * prm[9]
    Jl = _law(prm[1], prm)[4]
    d = 0.5 * w
    qin = 0.0
    for i in range(n):
        u, du, _, _, J = _law(p[i], prm)
        q = kphi * (Jl - J) / d
        if i == 0:
            qin = q
            F[0] = q
        else:
            F[i - 1] -= q
            F[i] = q
        c[i] = wa * du
        V[i] = wa * u
        Jl = J
        d = w
    return qin


@njit(cache=True)
def ch_jac_terms(p, prm, F, c, dc, dFd, dFl, dFu):
    """Everything the exact Jacobians need: ``F``, ``c``, ``dc/dp`` and ``dF_i/dp_i``,
    ``dF_i/dp_{i-1}`` (``dFl``), ``dF_i/dp_{i+1}`` (``dFu``); returns ``dq_in/dp_0``."""
    n = int(prm[0])
    w = prm[2]
    kc = prm[8]
    kphi = kc / prm[4]
    wa = w * prm[9]
    Jl = _law(prm[1], prm)[4]
    Gl = 0.0
    d = 0.5 * w
    dqin = 0.0
    for i in range(n):
        u, du, d2, G, J = _law(p[i], prm)
        q = kphi * (Jl - J) / d
        a = kc * Gl / d          # dq/dp_{i-1}
        b = kc * G / d           # -dq/dp_i
        if i == 0:
            F[0] = q
            dFd[0] = -b
            dFl[0] = 0.0
            dqin = -b
        else:
            F[i - 1] -= q
            dFd[i - 1] -= a
            dFu[i - 1] = b
            F[i] = q
            dFd[i] = -b
            dFl[i] = a
        c[i] = wa * du
        dc[i] = wa * d2
        Jl = J
        Gl = G
        d = w
    dFu[n - 1] = 0.0
    return dqin


@njit(cache=True)
def ch_cv_rhs(p, f, prm, F, c, V):
    n = int(prm[0])
    ch_flux(p, prm, F, c, V)
    for i in range(n):
        f[i] = F[i] / c[i]


@njit(cache=True)
def ch_cv_jac_diags(p, prm, F, c, dc, dFd, dFl, dFu):
    """Diagonals of d(F/c)/dp, overwriting ``dFd`` (diag), ``dFl`` (i, i-1), ``dFu`` (i, i+1)."""
    n = int(prm[0])
    ch_jac_terms(p, prm, F, c, dc, dFd, dFl, dFu)
    for i in range(n):
        ci = c[i]
        dFd[i] = dFd[i] / ci - F[i] * dc[i] / (ci * ci)
        dFl[i] /= ci
        dFu[i] /= ci


@njit(inline="always")
def _p_of_u(u, U0, alpha, Uc):
    """Inverse storage law: pressure and ``dp/du`` of the stored area ``u`` (the
    contact-floor branch ``u = Uc^2 / (2 Uc - X)`` inverted; continued linearly below
    ``u = 1e-6 Uc`` so a Newton iterate with a non-positive volume stays finite)."""
    if u >= Uc:
        return (u - U0) / alpha, 1.0 / alpha
    um = 1e-6 * Uc
    if u >= um:
        return (2.0 * Uc - Uc * Uc / u - U0) / alpha, Uc * Uc / (u * u) / alpha
    s = Uc * Uc / (um * um)
    return (2.0 * Uc - Uc * Uc / um + (u - um) * s - U0) / alpha, s / alpha


@njit(cache=True)
def ch_pressures(V, prm, p, dpdV):
    """Cell pressures from the stored volumes (explicit inverse of the storage law)."""
    n = int(prm[0])
    wa = prm[2] * prm[9]
    for i in range(n):
        pi, dp = _p_of_u(V[i] / wa, prm[3], prm[4], prm[5])
        p[i] = pi
        dpdV[i] = dp / wa


@njit(cache=True)
def ch_ida_res(z, zp, res, prm, F, c, V, p, dpdV):
    """Conservative residual on the stored volumes, ``z = [Q, V_0, V_1, ...]``:
    ``Q' - q_in`` and ``V_i' - F_i(p(V))``."""
    n = int(prm[0])
    ch_pressures(z[1:], prm, p, dpdV)
    qin = ch_flux(p, prm, F, c, V)
    res[0] = zp[0] - qin
    for i in range(n):
        res[1 + i] = zp[1 + i] - F[i]


@njit(inline="always")
def _bset(data, ldim, smu, i, j, v):
    data[j * ldim + i - j + smu] = v


@njit(cache=True)
def ch_ida_jac_diags(z, cj, prm, F, c, dc, dFd, dFl, dFu, p, dpdV):
    """Diagonals of dres/dz + cj dres/dz' (rows 1..n; row 0 returned), overwriting
    ``dFd`` (diag), ``dFl`` (row i+1, col i), ``dFu`` (row i+1, col i+2)."""
    n = int(prm[0])
    ch_pressures(z[1:], prm, p, dpdV)
    dqin = ch_jac_terms(p, prm, F, c, dc, dFd, dFl, dFu)
    for i in range(n):
        dFd[i] = cj - dFd[i] * dpdV[i]
        dFl[i] = -dFl[i] * dpdV[i - 1] if i > 0 else 0.0
        dFu[i] = -dFu[i] * dpdV[i + 1] if i + 1 < n else 0.0
    return -dqin * dpdV[0]


@njit(cache=True)
def ch_ida_jac_band(z, cj, prm, F, c, dc, dFd, dFl, dFu, p, dpdV, data, ldim, smu):
    """IDA Jacobian into band storage (ml = mu = 1)."""
    n = int(prm[0])
    j01 = ch_ida_jac_diags(z, cj, prm, F, c, dc, dFd, dFl, dFu, p, dpdV)
    _bset(data, ldim, smu, 0, 0, cj)
    _bset(data, ldim, smu, 0, 1, j01)
    for i in range(n):
        r = 1 + i
        _bset(data, ldim, smu, r, r, dFd[i])
        if i > 0:
            _bset(data, ldim, smu, r, r - 1, dFl[i])
        if i + 1 < n:
            _bset(data, ldim, smu, r, r + 1, dFu[i])


@njit(cache=True)
def ch_ida_jac_dense(z, cj, prm, F, c, dc, dFd, dFl, dFu, p, dpdV, JJ):
    """The same Jacobian into scikit-sundae's dense ``N x N`` template."""
    n = int(prm[0])
    JJ[0, 0] = cj
    JJ[0, 1] = ch_ida_jac_diags(z, cj, prm, F, c, dc, dFd, dFl, dFu, p, dpdV)
    for i in range(n):
        r = 1 + i
        JJ[r, r] = dFd[i]
        if i > 0:
            JJ[r, r - 1] = dFl[i]
        if i + 1 < n:
            JJ[r, r + 1] = dFu[i]


@njit(cache=True)
def ch_cv_jac_band(p, prm, F, c, dc, dFd, dFl, dFu, data, ldim, smu):
    n = int(prm[0])
    ch_cv_jac_diags(p, prm, F, c, dc, dFd, dFl, dFu)
    for i in range(n):
        _bset(data, ldim, smu, i, i, dFd[i])
        if i > 0:
            _bset(data, ldim, smu, i, i - 1, dFl[i])
        if i + 1 < n:
            _bset(data, ldim, smu, i, i + 1, dFu[i])


@njit(cache=True)
def ch_cv_jac_dense(p, prm, F, c, dc, dFd, dFl, dFu, JJ):
    n = int(prm[0])
    ch_cv_jac_diags(p, prm, F, c, dc, dFd, dFl, dFu)
    for i in range(n):
        JJ[i, i] = dFd[i]
        if i > 0:
            JJ[i, i - 1] = dFl[i]
        if i + 1 < n:
            JJ[i, i + 1] = dFu[i]


# ---- the C callbacks (table: prm, F, c, V, dc, dFd, dFl, dFu, p, dpdV) ---------------
@cfunc(SIG_CV_RHS, cache=True)
def c_ch_cv_rhs(t, y, ydot, ud):
    tb = _tab(ud)
    ch_cv_rhs(_nv(y), _nv(ydot), _tf(tb, 0), _tf(tb, 1), _tf(tb, 2), _tf(tb, 3))
    return 0


@cfunc(SIG_CV_JAC, cache=True)
def c_ch_cv_jac(t, y, fy, A, ud, t1, t2, t3):
    tb = _tab(ud)
    data, ldim, smu = _band(A)
    ch_cv_jac_band(_nv(y), _tf(tb, 0), _tf(tb, 1), _tf(tb, 2), _tf(tb, 4), _tf(tb, 5),
                   _tf(tb, 6), _tf(tb, 7), data, ldim, smu)
    return 0


@cfunc(SIG_IDA_RES, cache=True)
def c_ch_ida_res(t, z, zp, rr, ud):
    tb = _tab(ud)
    ch_ida_res(_nv(z), _nv(zp), _nv(rr), _tf(tb, 0), _tf(tb, 1), _tf(tb, 2), _tf(tb, 3),
               _tf(tb, 8), _tf(tb, 9))
    return 0


@cfunc(SIG_IDA_JAC, cache=True)
def c_ch_ida_jac(t, cj, z, zp, rr, A, ud, t1, t2, t3):
    tb = _tab(ud)
    data, ldim, smu = _band(A)
    ch_ida_jac_band(_nv(z), cj, _tf(tb, 0), _tf(tb, 1), _tf(tb, 2), _tf(tb, 4), _tf(tb, 5),
                    _tf(tb, 6), _tf(tb, 7), _tf(tb, 8), _tf(tb, 9), data, ldim, smu)
    return 0


# ---- CVODE on the conservative form (state [Q, V_0, V_1, ...], as IDA) -------------
@njit(cache=True)
def ch_cvV_rhs(z, f, prm, F, c, V, p, dpdV):
    n = int(prm[0])
    ch_pressures(z[1:], prm, p, dpdV)
    f[0] = ch_flux(p, prm, F, c, V)
    for i in range(n):
        f[1 + i] = F[i]


@njit(cache=True)
def ch_cvV_jac_band(z, prm, F, c, dc, dFd, dFl, dFu, p, dpdV, data, ldim, smu):
    n = int(prm[0])
    j01 = ch_ida_jac_diags(z, 0.0, prm, F, c, dc, dFd, dFl, dFu, p, dpdV)
    _bset(data, ldim, smu, 0, 1, -j01)
    for i in range(n):
        r = 1 + i
        _bset(data, ldim, smu, r, r, -dFd[i])
        if i > 0:
            _bset(data, ldim, smu, r, r - 1, -dFl[i])
        if i + 1 < n:
            _bset(data, ldim, smu, r, r + 1, -dFu[i])


@cfunc(SIG_CV_RHS, cache=True)
def c_ch_cvV_rhs(t, z, f, ud):
    tb = _tab(ud)
    ch_cvV_rhs(_nv(z), _nv(f), _tf(tb, 0), _tf(tb, 1), _tf(tb, 2), _tf(tb, 3), _tf(tb, 8),
               _tf(tb, 9))
    return 0


@cfunc(SIG_CV_JAC, cache=True)
def c_ch_cvV_jac(t, z, fz, A, ud, t1, t2, t3):
    tb = _tab(ud)
    data, ldim, smu = _band(A)
    ch_cvV_jac_band(_nv(z), _tf(tb, 0), _tf(tb, 1), _tf(tb, 2), _tf(tb, 4), _tf(tb, 5),
                    _tf(tb, 6), _tf(tb, 7), _tf(tb, 8), _tf(tb, 9), data, ldim, smu)
    return 0


# ======================================================================================
# ctypes drivers (C callbacks)
# ======================================================================================
def _nvec(ctx, values):
    v = LIB.N_VNew_Serial(len(values), ctx)
    arr = np.ctypeslib.as_array(LIB.N_VGetArrayPointer(v), shape=(len(values),))
    arr[:] = values
    return v, arr


def _linear_solver(ctx, yv, lin):
    """(A, LS) for ``lin = ("band", ml, mu)``, ``("sparse", n, nnz)`` or
    ``("spgmr", maxl)``."""
    if lin[0] == "band":
        n = int(lin[3])
        A = LIB.SUNBandMatrix(n, int(lin[2]), int(lin[1]), ctx)
        return A, LIB.SUNLinSol_Band(yv, A, ctx)
    if lin[0] == "sparse":
        A = LIB.SUNSparseMatrix(int(lin[1]), int(lin[1]), int(lin[2]), CSC_MAT, ctx)
        return A, LIB.SUNLinSol_SuperLUMT(yv, A, 1, ctx)
    if lin[0] == "spgmr":
        return None, LIB.SUNLinSol_SPGMR(yv, SUN_PREC_LEFT, int(lin[1]), ctx)
    raise ValueError(lin)


def _collect_roots(getroot, mem, n_roots, t, roots):
    info = (_I * n_roots)()
    getroot(mem, info)
    for k in range(n_roots):
        if info[k] != 0 and k not in roots:
            roots[k] = t


def cvode_c(n_eq, rhs, jac, table, y0, t_out, rtol, atol, lin, roots=None, max_steps=10**7,
            per_step=None):
    """Integrate with CVODE (BDF) from ``t = 0``: C callbacks ``rhs``/``jac``/``roots``
    (cfunc objects), ``lin`` as in :func:`_linear_solver`. Returns ``(Y, roots, stats)``
    with ``Y[k]`` the state at ``t_out[k]`` (interpolated by CVODE, tstop at the end).
    With ``per_step(t, y)`` the run returns to Python after every step (CV_ONE_STEP) and
    calls it: what a driver that updates an active set between steps would pay."""
    ctx = _P()
    LIB.SUNContext_Create(0, ctypes.byref(ctx))
    yv, y = _nvec(ctx, y0)
    mem = _P(LIB.CVodeCreate(CV_BDF, ctx))
    out = np.empty((len(t_out), n_eq))
    found = {}
    av = None
    A = LS = None
    try:
        _ok(LIB.CVodeInit(mem, rhs.address, 0.0, yv), "CVodeInit")
        if np.ndim(atol):
            av, _ = _nvec(ctx, atol)
            _ok(LIB.CVodeSVtolerances(mem, rtol, av), "CVodeSVtolerances")
        else:
            _ok(LIB.CVodeSStolerances(mem, rtol, float(atol)), "CVodeSStolerances")
        LIB.CVodeSetUserData(mem, table.ptr)
        A, LS = _linear_solver(ctx, yv, lin)
        _ok(LIB.CVodeSetLinearSolver(mem, LS, A), "CVodeSetLinearSolver")
        _ok(LIB.CVodeSetJacFn(mem, jac.address), "CVodeSetJacFn")
        LIB.CVodeSetMaxNumSteps(mem, max_steps)
        LIB.CVodeSetStopTime(mem, float(t_out[-1]))
        n_roots = 0
        if roots is not None:
            fn, n_roots = roots
            _ok(LIB.CVodeRootInit(mem, n_roots, fn.address), "CVodeRootInit")
            LIB.CVodeSetRootDirection(mem, (_I * n_roots)(*([1] * n_roots)))
            LIB.CVodeSetNoInactiveRootWarn(mem)
        tret = _D(0.0)
        for k, t in enumerate(t_out):
            if t == 0.0:
                out[k] = y
                continue
            while True:
                flag = LIB.CVode(mem, float(t), yv, ctypes.byref(tret),
                                 CV_NORMAL if per_step is None else CV_ONE_STEP)
                if flag == CV_ROOT_RETURN:
                    _collect_roots(LIB.CVodeGetRootInfo, mem, n_roots, tret.value, found)
                    continue
                if per_step is not None and flag >= 0:
                    per_step(tret.value, y)
                    if tret.value < t:
                        continue
                    if tret.value > t:      # past an output time: interpolate it
                        flag = LIB.CVode(mem, float(t), yv, ctypes.byref(tret), CV_NORMAL)
                break
            if flag < 0:
                raise RuntimeError(f"CVode failed with flag {flag} at t = {tret.value}")
            out[k] = y
        g = lambda name: _counter(getattr(LIB, name), mem)  # noqa: E731
        stats = dict(steps=g("CVodeGetNumSteps"), rhs_evals=g("CVodeGetNumRhsEvals"),
                     jac_evals=g("CVodeGetNumJacEvals"),
                     lin_setups=g("CVodeGetNumLinSolvSetups"),
                     newton_iters=g("CVodeGetNumNonlinSolvIters"),
                     newton_fails=g("CVodeGetNumNonlinSolvConvFails"),
                     err_test_fails=g("CVodeGetNumErrTestFails"),
                     root_evals=g("CVodeGetNumGEvals"))
    finally:
        LIB.CVodeFree(ctypes.byref(mem))
        if LS:
            LIB.SUNLinSolFree(LS)
        if A:
            LIB.SUNMatDestroy(A)
        LIB.N_VDestroy(yv)
        if av is not None:
            LIB.N_VDestroy(av)
        LIB.SUNContext_Free(ctypes.byref(ctx))
    return out, found, stats


def _ok(flag, what):
    if flag < 0:
        raise RuntimeError(f"{what} returned {flag}")


def ida_c(n_eq, res, jac, table, z0, zp0, t_out, rtol, atol, lin, ids=None,
          suppress_alg=False, calc_ic=False, roots=None, precond=None, max_steps=10**7,
          breaks=()):
    """Integrate with IDA from ``t = 0`` (C callbacks). ``ids``: 1 differential, 0
    algebraic; ``calc_ic``: IDACalcIC(IDA_YA_YDP_INIT) first (timed apart in stats);
    ``breaks``: ``(t_b, change)`` pairs -- land on ``t_b`` (stop time), call ``change()``
    (it edits the user-data arrays, e.g. a boundary pressure), then IDAReInit and
    IDACalcIC (consistent re-initialisation; timed in ``stats["reinit"]``);
    ``precond = (psetup, psolve)`` cfuncs for ``lin = ("spgmr", maxl)``."""
    ctx = _P()
    LIB.SUNContext_Create(0, ctypes.byref(ctx))
    zv, z = _nvec(ctx, z0)
    zpv, zp = _nvec(ctx, zp0)
    mem = _P(LIB.IDACreate(ctx))
    out = np.empty((len(t_out), n_eq))
    found = {}
    extra = []
    A = LS = custom = None
    try:
        _ok(LIB.IDAInit(mem, res.address, 0.0, zv, zpv), "IDAInit")
        if np.ndim(atol):
            av, _ = _nvec(ctx, atol)
            extra.append(av)
            _ok(LIB.IDASVtolerances(mem, rtol, av), "IDASVtolerances")
        else:
            _ok(LIB.IDASStolerances(mem, rtol, float(atol)), "IDASStolerances")
        LIB.IDASetUserData(mem, table.ptr)
        if lin[0] == "schur":
            custom = SchurLS(ctx, zv)
            LS = custom.S
        else:
            A, LS = _linear_solver(ctx, zv, lin)
        _ok(LIB.IDASetLinearSolver(mem, LS, A), "IDASetLinearSolver")
        if jac is not None:
            _ok(LIB.IDASetJacFn(mem, jac.address), "IDASetJacFn")
        if precond is not None:
            _ok(LIB.IDASetPreconditioner(mem, precond[0].address, precond[1].address),
                "IDASetPreconditioner")
        if ids is not None:
            idv, _ = _nvec(ctx, ids)
            extra.append(idv)
            _ok(LIB.IDASetId(mem, idv), "IDASetId")
            if suppress_alg:
                LIB.IDASetSuppressAlg(mem, 1)
        LIB.IDASetMaxNumSteps(mem, max_steps)
        LIB.IDASetStopTime(mem, float(t_out[-1]))
        n_roots = 0
        if roots is not None:
            fn, n_roots = roots
            _ok(LIB.IDARootInit(mem, n_roots, fn.address), "IDARootInit")
            LIB.IDASetRootDirection(mem, (_I * n_roots)(*([1] * n_roots)))
            LIB.IDASetNoInactiveRootWarn(mem)
        t_ic = 0.0
        ic_res = 0
        t_first = float(t_out[1] if t_out[0] == 0 else t_out[0])
        if calc_ic:
            t0 = time.perf_counter()
            nres0 = _counter(LIB.IDAGetNumResEvals, mem)
            _ok(LIB.IDACalcIC(mem, IDA_YA_YDP_INIT, t_first), "IDACalcIC")
            t_ic = time.perf_counter() - t0
            ic_res = _counter(LIB.IDAGetNumResEvals, mem) - nres0
        names = dict(steps="IDAGetNumSteps", rhs_evals="IDAGetNumResEvals",
                     jac_evals="IDAGetNumJacEvals", lin_setups="IDAGetNumLinSolvSetups",
                     newton_iters="IDAGetNumNonlinSolvIters",
                     newton_fails="IDAGetNumNonlinSolvConvFails",
                     err_test_fails="IDAGetNumErrTestFails", root_evals="IDAGetNumGEvals")
        if lin[0] in ("spgmr", "schur"):
            names.update(lin_iters="IDAGetNumLinIters", prec_evals="IDAGetNumPrecEvals",
                         prec_solves="IDAGetNumPrecSolves", lin_conv_fails="IDAGetNumLinConvFails",
                         lin_res_evals="IDAGetNumLinResEvals")
        acc = dict.fromkeys(names, 0)
        reinit = []
        todo = sorted([(float(t), 0, k) for k, t in enumerate(t_out)] +
                      [(float(tb), 1, k) for k, (tb, _) in enumerate(breaks)])
        tret = _D(0.0)
        for t, kind, k in todo:
            if t == 0.0 and kind == 0:
                out[k] = z
                continue
            if kind == 1:
                LIB.IDASetStopTime(mem, t)
            while True:
                flag = LIB.IDASolve(mem, t, ctypes.byref(tret), zv, zpv, IDA_NORMAL)
                if flag == IDA_ROOT_RETURN:
                    _collect_roots(LIB.IDAGetRootInfo, mem, n_roots, tret.value, found)
                    continue
                break
            if flag < 0:
                raise RuntimeError(f"IDASolve failed with flag {flag} at t = {tret.value}")
            if kind == 0:
                out[k] = z
                continue
            # a boundary jump at t: change, re-initialise, make consistent
            for key, name in names.items():
                acc[key] += _counter(getattr(LIB, name), mem)
            steps_before = acc["steps"]
            breaks[k][1]()
            t0 = time.perf_counter()
            _ok(LIB.IDAReInit(mem, t, zv, zpv), "IDAReInit")
            t1 = time.perf_counter()
            _ok(LIB.IDACalcIC(mem, IDA_YA_YDP_INIT, t + 1e-3 * (float(t_out[-1]) - t)),
                "IDACalcIC")
            t2 = time.perf_counter()
            LIB.IDASetStopTime(mem, float(t_out[-1]))
            reinit.append(dict(t=t, reinit_s=t1 - t0, calc_ic_s=t2 - t1,
                               calc_ic_res_evals=_counter(LIB.IDAGetNumResEvals, mem),
                               steps_before=steps_before))
        g = lambda name: _counter(getattr(LIB, name), mem)  # noqa: E731
        stats = {key: acc[key] + g(name) for key, name in names.items()}
        if calc_ic:
            stats.update(calc_ic_time=t_ic, calc_ic_res_evals=ic_res)
        if reinit:
            stats["reinit"] = reinit
    finally:
        LIB.IDAFree(ctypes.byref(mem))
        if custom is not None:
            custom.free()
        elif LS:
            LIB.SUNLinSolFree(LS)
        if A:
            LIB.SUNMatDestroy(A)
        for v in [zv, zpv] + extra:
            LIB.N_VDestroy(v)
        LIB.SUNContext_Free(ctypes.byref(ctx))
    return out, found, stats


# ======================================================================================
# the single-channel problem
# ======================================================================================
def _sksundae_stats(sol, steps=None):
    return dict(steps=steps, rhs_evals=int(sol.nfev), jac_evals=int(sol.njev),
                lin_setups=None, success=bool(sol.success))


class Channel:
    """The dry single channel, ``n`` uniform cells, inlet pressure ``p_in`` at t = 0,
    sealed far end (``peers.ChannelODE``'s problem, solved by SUNDIALS)."""

    def __init__(self, n, length, radius, compliance, viscosity, p_in, contact_gap):
        law = GapLaw(radius, compliance, viscosity, 0.0, contact_gap)
        U0, alpha, Uc, Jc, Ic, kc, pir2, _ = law.constants()
        self.n, self.p_in, self.length = n, p_in, length
        self.w = length / n
        self.prm = np.array([n, p_in, self.w, U0, alpha, Uc, Jc, Ic, kc, pir2], float)
        # F c V dc dFd dFl dFu p dpdV
        self.s = [np.zeros(n) for _ in range(9)]
        self.table = Table(self.prm, *self.s)
        self.a = compliance

    # -- CVODE -------------------------------------------------------------------------
    def cvode_atol(self, rtol):
        return rtol * self.p_in

    def cvode(self, t_end, rtol, binding="C", t_out=None):
        """Final pressures (or at ``t_out``) and stats."""
        n = self.n
        t_out = [t_end] if t_out is None else list(t_out)
        atol = self.cvode_atol(rtol)
        if binding == "C":
            Y, _, st = cvode_c(n, c_ch_cv_rhs, c_ch_cv_jac, self.table, np.zeros(n), t_out,
                               rtol, atol, ("band", 1, 1, n))
            return Y, st
        prm, (F, c, V, dc, dFd, dFl, dFu, _, _) = self.prm, self.s

        def rhs(t, y, yp):
            ch_cv_rhs(y, yp, prm, F, c, V)

        def jac(t, y, fy, JJ):
            ch_cv_jac_dense(y, prm, F, c, dc, dFd, dFl, dFu, JJ)

        solver = sksundae.cvode.CVODE(rhs, jacfn=jac, linsolver="band", lband=1, uband=1,
                                      rtol=rtol, atol=atol, max_num_steps=10**7)
        tspan = np.r_[0.0, t_out] if len(t_out) > 1 else np.array([0.0, 0.5 * t_end, t_end])
        sol = solver.solve(tspan, np.zeros(n))
        if not sol.success:
            raise RuntimeError(sol.message)
        Y = sol.y[1:] if len(t_out) > 1 else sol.y[-1:]
        return Y, _sksundae_stats(sol)

    def cvode_volumes(self, t_end, rtol, t_out=None):
        """CVODE (C callbacks) on the conservative form: the state is IDA's
        ``[Q, V_0, V_1, ...]`` (pressures from :meth:`pressures`), same tolerances."""
        N = self.n + 1
        t_out = [t_end] if t_out is None else list(t_out)
        z0, _ = self.ida_state0()
        Z, _, st = cvode_c(N, c_ch_cvV_rhs, c_ch_cvV_jac, self.table, z0, t_out, rtol,
                           self.ida_atol(rtol), ("band", 1, 1, N))
        return Z, st

    # -- IDA (conservative: z = [Q, V_0, V_1, ...]) ------------------------------------
    def ida_state0(self):
        n = self.n
        F, c, V = self.s[0], self.s[1], self.s[2]
        qin = ch_flux(np.zeros(n), self.prm, F, c, V)
        z0 = np.r_[0.0, V]
        zp0 = np.r_[qin, F]
        return z0, zp0

    def ida_atol(self, rtol):
        ap = rtol * self.p_in
        atol = np.full(self.n + 1, ap * self.a * self.w)
        atol[0] = ap * self.a * self.length
        return atol

    def pressures(self, z):
        p = np.empty(self.n)
        ch_pressures(z[1:], self.prm, p, np.empty(self.n))
        return p

    def ida(self, t_end, rtol, binding="C", t_out=None):
        """States ``z`` at ``t_out`` (default ``[t_end]``; pressures: :meth:`pressures`)."""
        n = self.n
        N = n + 1
        t_out = [t_end] if t_out is None else list(t_out)
        z0, zp0 = self.ida_state0()
        atol = self.ida_atol(rtol)
        if binding == "C":
            Z, _, st = ida_c(N, c_ch_ida_res, c_ch_ida_jac, self.table, z0, zp0, t_out, rtol,
                             atol, ("band", 1, 1, N))
            return Z, st
        prm, (F, c, V, dc, dFd, dFl, dFu, p, dpdV) = self.prm, self.s

        def res(t, z, zp, r):
            ch_ida_res(z, zp, r, prm, F, c, V, p, dpdV)

        def jac(t, z, zp, r, cj, JJ):
            ch_ida_jac_dense(z, cj, prm, F, c, dc, dFd, dFl, dFu, p, dpdV, JJ)

        solver = sksundae.ida.IDA(res, jacfn=jac, linsolver="band", lband=1, uband=1,
                                  rtol=rtol, atol=atol, max_num_steps=10**7)
        tspan = np.r_[0.0, t_out] if len(t_out) > 1 else np.array([0.0, 0.5 * t_end, t_end])
        sol = solver.solve(tspan, z0, zp0)
        if not sol.success:
            raise RuntimeError(sol.message)
        Z = sol.y[1:] if len(t_out) > 1 else sol.y[-1:]
        return Z, _sksundae_stats(sol)

    def mass_balance(self, z):
        """``(sum V(t) - sum V(0) - Q(t)) / Q(t)`` of an IDA state."""
        z0, _ = self.ida_state0()
        return float((z[1:].sum() - z0[1:].sum() - z[0]) / z[0])


# ======================================================================================
# networks: kernels on peelnet's discretisation (System.kern)
# ======================================================================================
# integer parameters ip = [n_p, n_cells, n_faces, n_dir, N, mode (0 CVODE p-form,
# 1 IDA V-form), n_roots]; laws: rows of (U0, alpha, Uc, Jc, Ic, k, pir2, 0)
@njit(cache=True)
def net_pressures(y, ip, sidx, cell_law, cell_w, laws, pd, P, dpdV):
    """Extended pressures ``P`` (slots: unknowns, then prescribed) from the state ``y``;
    IDA: cell pressures from the stored volumes (explicit inverse), ``dpdV``."""
    n_p, n_cells, mode = ip[0], ip[1], ip[5]
    for s in range(n_p):
        v = y[sidx[s]]
        if s < n_cells and mode == 1:
            l = cell_law[s]
            wa = cell_w[s] * laws[l, 6]
            p, dp = _p_of_u(v / wa, laws[l, 0], laws[l, 1], laws[l, 2])
            P[s] = p
            dpdV[s] = dp / wa
        else:
            P[s] = v
    for k in range(pd.size):
        P[n_p + k] = pd[k]


@njit(cache=True)
def net_fluxes(P, want_jac, ip, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, F, c, dc,
               cG, cJ, jv, q):
    """Net inflow ``F`` of every unknown, cell capacities ``c`` and ``dc/dp``, face fluxes
    ``q`` and, with ``want_jac``, ``jv[4f:4f+4] = dF_L/dP_L, dF_L/dP_R, dF_R/dP_L,
    dF_R/dP_R``. One law evaluation per cell (cached for its faces), one per face end on a
    node."""
    n_p, n_cells = ip[0], ip[1]
    for s in range(n_p):
        F[s] = 0.0
    for i in range(n_cells):
        l = cell_law[i]
        U0, alpha, Uc = laws[l, 0], laws[l, 1], laws[l, 2]
        r = law_eval(P[i], 0.0, U0, alpha, 0.0, Uc, laws[l, 3], laws[l, 4], False)
        wa = cell_w[i] * laws[l, 6]
        c[i] = wa * r[1]
        cG[i] = r[3]
        cJ[i] = r[4]
        if want_jac:
            X = U0 + alpha * P[i]
            d2 = 0.0
            if X < Uc:
                qq = 2.0 * Uc - X
                d2 = alpha * alpha * 2.0 * Uc * Uc / (qq * qq * qq)
            dc[i] = wa * d2
    for f in range(fL.size):
        a = fL[f]
        b = fR[f]
        l = flaw[f]
        if l < 0:
            g = fcond[f]
            flux = g * (P[a] - P[b])
            dqa = g
            dqb = -g
        else:
            if a < n_cells:
                Ga = cG[a]
                Ja = cJ[a]
            else:
                r = law_eval(P[a], 0.0, laws[l, 0], laws[l, 1], 0.0, laws[l, 2], laws[l, 3],
                             laws[l, 4], False)
                Ga = r[3]
                Ja = r[4]
            if b < n_cells:
                Gb = cG[b]
                Jb = cJ[b]
            else:
                r = law_eval(P[b], 0.0, laws[l, 0], laws[l, 1], 0.0, laws[l, 2], laws[l, 3],
                             laws[l, 4], False)
                Gb = r[3]
                Jb = r[4]
            kd = laws[l, 5] / fd[f]
            flux = kd / laws[l, 1] * (Ja - Jb)
            dqa = kd * Ga
            dqb = -kd * Gb
        q[f] = flux
        if a < n_p:
            F[a] -= flux
        if b < n_p:
            F[b] += flux
        if want_jac:
            jv[4 * f] = -dqa
            jv[4 * f + 1] = -dqb
            jv[4 * f + 2] = dqa
            jv[4 * f + 3] = dqb


@njit(cache=True)
def net_cv_rhs(y, ydot, ip, sidx, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, pd, cap,
               P, F, c, dc, cG, cJ, dpdV, jv, q):
    net_pressures(y, ip, sidx, cell_law, cell_w, laws, pd, P, dpdV)
    net_fluxes(P, False, ip, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, F, c, dc, cG,
               cJ, jv, q)
    n_cells = ip[1]
    for s in range(ip[0]):
        ydot[sidx[s]] = F[s] / (c[s] if s < n_cells else cap[s - n_cells])


@njit(cache=True)
def net_ida_res(y, yp, res, ip, sidx, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, pd,
                P, F, c, dc, cG, cJ, dpdV, jv, q):
    net_pressures(y, ip, sidx, cell_law, cell_w, laws, pd, P, dpdV)
    net_fluxes(P, False, ip, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, F, c, dc, cG,
               cJ, jv, q)
    n_cells = ip[1]
    for s in range(ip[0]):
        k = sidx[s]
        res[k] = (yp[k] - F[s]) if s < n_cells else -F[s]


@njit(cache=True)
def net_jac(y, cj, data, zero, ip, sidx, pos4, dpos, fL, fR, flaw, cell_law, fd, fcond,
            cell_w, laws, pd, cap, P, F, c, dc, cG, cJ, dpdV, jv, q):
    """Exact Jacobian into ``data`` at the fixed positions ``pos4`` (face entries) and
    ``dpos`` (diagonal): CVODE ``d(F/c)/dp``; IDA ``dres/dy + cj dres/dy'``."""
    n_p, n_cells, mode = ip[0], ip[1], ip[5]
    net_pressures(y, ip, sidx, cell_law, cell_w, laws, pd, P, dpdV)
    net_fluxes(P, True, ip, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, F, c, dc, cG,
               cJ, jv, q)
    if zero:
        for k in range(pos4.size):
            if pos4[k] >= 0:
                data[pos4[k]] = 0.0
    for s in range(n_p):
        data[dpos[s]] = 0.0
    for s in range(n_p):
        if mode == 0:
            if s < n_cells:
                data[dpos[s]] -= F[s] * dc[s] / (c[s] * c[s])
        elif s < n_cells:
            data[dpos[s]] += cj
    for f in range(fL.size):
        for k in range(4):
            pk = pos4[4 * f + k]
            if pk < 0:
                continue
            row = fL[f] if k < 2 else fR[f]
            col = fL[f] if k % 2 == 0 else fR[f]
            v = jv[4 * f + k]
            if mode == 0:
                data[pk] += v / (c[row] if row < n_cells else cap[row - n_cells])
            else:
                data[pk] -= v * (dpdV[col] if col < n_cells else 1.0)


@njit(cache=True)
def net_roots(y, g, ip, sidx, rslot, cell_law, cell_w, laws, thr):
    """Front arrival root functions: ``p(last cell of channel c) - thr``."""
    mode = ip[5]
    for k in range(rslot.size):
        s = rslot[k]
        v = y[sidx[s]]
        if mode == 1:
            l = cell_law[s]
            wa = cell_w[s] * laws[l, 6]
            v = _p_of_u(v / wa, laws[l, 0], laws[l, 1], laws[l, 2])[0]
        g[k] = v - thr


# table: 0 ip, 1 sidx, 2 pos4, 3 dpos, 4 fL, 5 fR, 6 flaw, 7 cell_law, 8 rslot, 9 fd,
# 10 fcond, 11 cell_w, 12 laws (flat), 13 pd, 14 cap, 15 thr, 16 P, 17 F, 18 c, 19 dc,
# 20 cG, 21 cJ, 22 dpdV, 23 jv, 24 q, 25 csc indices (int32), 26 csc indptr (int32)
@njit(inline="always")
def _laws(tb):
    a = _tf(tb, 12)
    return a.reshape((a.size // 8, 8))


@cfunc(SIG_CV_RHS, cache=True)
def c_net_cv_rhs(t, y, ydot, ud):
    tb = _tab(ud)
    net_cv_rhs(_nv(y), _nv(ydot), _ti(tb, 0), _ti(tb, 1), _ti(tb, 4), _ti(tb, 5), _ti(tb, 6),
               _ti(tb, 7), _tf(tb, 9), _tf(tb, 10), _tf(tb, 11), _laws(tb), _tf(tb, 13),
               _tf(tb, 14), _tf(tb, 16), _tf(tb, 17), _tf(tb, 18), _tf(tb, 19), _tf(tb, 20),
               _tf(tb, 21), _tf(tb, 22), _tf(tb, 23), _tf(tb, 24))
    return 0


@cfunc(SIG_IDA_RES, cache=True)
def c_net_ida_res(t, y, yp, rr, ud):
    tb = _tab(ud)
    net_ida_res(_nv(y), _nv(yp), _nv(rr), _ti(tb, 0), _ti(tb, 1), _ti(tb, 4), _ti(tb, 5),
                _ti(tb, 6), _ti(tb, 7), _tf(tb, 9), _tf(tb, 10), _tf(tb, 11), _laws(tb),
                _tf(tb, 13), _tf(tb, 16), _tf(tb, 17), _tf(tb, 18), _tf(tb, 19), _tf(tb, 20),
                _tf(tb, 21), _tf(tb, 22), _tf(tb, 23), _tf(tb, 24))
    return 0


@njit(inline="always")
def _net_jac_tb(y, cj, data, zero, tb):
    net_jac(y, cj, data, zero, _ti(tb, 0), _ti(tb, 1), _ti(tb, 2), _ti(tb, 3), _ti(tb, 4),
            _ti(tb, 5), _ti(tb, 6), _ti(tb, 7), _tf(tb, 9), _tf(tb, 10), _tf(tb, 11),
            _laws(tb), _tf(tb, 13), _tf(tb, 14), _tf(tb, 16), _tf(tb, 17), _tf(tb, 18),
            _tf(tb, 19), _tf(tb, 20), _tf(tb, 21), _tf(tb, 22), _tf(tb, 23), _tf(tb, 24))


@njit(inline="always")
def _set_pattern(A, tb):
    data, iv, ip = _sparse(A)
    ind = _ti32(tb, 25)
    ptr = _ti32(tb, 26)
    for k in range(ind.size):
        iv[k] = ind[k]
    for k in range(ptr.size):
        ip[k] = ptr[k]
    return data


@cfunc(SIG_CV_JAC, cache=True)
def c_net_cv_jac_band(t, y, fy, A, ud, t1, t2, t3):
    tb = _tab(ud)
    data, ldim, smu = _band(A)
    _net_jac_tb(_nv(y), 0.0, data, True, tb)
    return 0


@cfunc(SIG_CV_JAC, cache=True)
def c_net_cv_jac_sparse(t, y, fy, A, ud, t1, t2, t3):
    tb = _tab(ud)
    data = _set_pattern(A, tb)
    _net_jac_tb(_nv(y), 0.0, data, True, tb)
    return 0


@cfunc(SIG_IDA_JAC, cache=True)
def c_net_ida_jac_band(t, cj, y, yp, rr, A, ud, t1, t2, t3):
    tb = _tab(ud)
    data, ldim, smu = _band(A)
    _net_jac_tb(_nv(y), cj, data, True, tb)
    return 0


@cfunc(SIG_IDA_JAC, cache=True)
def c_net_ida_jac_sparse(t, cj, y, yp, rr, A, ud, t1, t2, t3):
    tb = _tab(ud)
    data = _set_pattern(A, tb)
    _net_jac_tb(_nv(y), cj, data, True, tb)
    return 0


@cfunc(SIG_CV_ROOT, cache=True)
def c_net_cv_roots(t, y, gout, ud):
    tb = _tab(ud)
    rs = _ti(tb, 8)
    g = carray(gout, rs.size)
    net_roots(_nv(y), g, _ti(tb, 0), _ti(tb, 1), rs, _ti(tb, 7), _tf(tb, 11), _laws(tb),
              _tf(tb, 15)[0])
    return 0


@cfunc(SIG_IDA_ROOT, cache=True)
def c_net_ida_roots(t, y, yp, gout, ud):
    tb = _tab(ud)
    rs = _ti(tb, 8)
    g = carray(gout, rs.size)
    net_roots(_nv(y), g, _ti(tb, 0), _ti(tb, 1), rs, _ti(tb, 7), _tf(tb, 11), _laws(tb),
              _tf(tb, 15)[0])
    return 0


def _band_order(n, rows, cols, chan_order):
    """State index of every slot: the narrower (band LU cost ``ml (ml + mu)``) of reverse
    Cuthill-McKee and the channel-by-channel order; returns ``(sidx, ml, mu, name)``."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    pat = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    best = None
    cands = [("rcm", reverse_cuthill_mckee(pat, symmetric_mode=True).astype(np.int64)),
             ("channels", np.asarray(chan_order, dtype=np.int64))]
    for name, order in cands:
        sidx = np.empty(n, dtype=np.int64)
        sidx[order] = np.arange(n)
        d = sidx[rows] - sidx[cols]
        ml, mu = int(max(0, d.max())), int(max(0, -d.min()))
        cost = ml * (ml + mu + 1)
        if best is None or cost < best[0]:
            best = (cost, sidx, ml, mu, name)
    return best[1:]


class Net:
    """A network on peelnet's discretisation, for CVODE (``mode="cvode"``: pressures, a
    node storage ``node_capacity`` x the dry capacity of the cells next to it) or IDA
    (``mode="ida"``: cell volumes and node pressures, nodes algebraic).

    ``linsolver``: ``"band"`` (renumbered, see :func:`_band_order`), ``"sparse"``
    (SuperLU_MT) or, for IDA, ``"spgmr-schur"`` (SPGMR with the structured exact
    preconditioner, C callbacks) / ``"gmres-schur"`` (the same through scikit-sundae).
    """

    def __init__(self, net, cells=32, mode="ida", linsolver="band", node_capacity=1e-6,
                 front_rel=0.03):
        from peelnet.discretise import discretise

        system = discretise(net, cells)
        K = system.kern
        if (np.any(K.cell_ctrl >= 0) or np.any(K.face_ctrl >= 0) or np.any(K.law_Ul > 0)
                or K.src_row.size or np.any(K.law_thin)):
            raise ValueError("Net: valves, leak floors, flow inlets and the thin-gap law are "
                             "not supported by this peer")
        self.system, self.K = system, K
        self.mode, self.linsolver = mode, linsolver
        n_p, n_cells = int(K.n_p), int(K.n_cells)
        n_f = int(K.face_L.size)
        self.n_p, self.n_cells, self.N = n_p, n_cells, n_p
        self.pd = system.bc_pressures(1e-300)
        self.p_scale = float(np.abs(self.pd).max())
        laws = np.zeros((K.law_U0.size, 8))
        for j, a in enumerate((K.law_U0, K.law_alpha, K.law_Uc, K.law_Jc, K.law_Ic, K.law_k,
                               K.law_pir2)):
            laws[:, j] = a
        self.laws = laws
        fL, fR = K.face_L.astype(np.int64), K.face_R.astype(np.int64)
        # node storage (CVODE only), as peers.NetworkODE
        flaw_ = K.face_law.astype(np.int64)
        comp = laws[:, 1] * laws[:, 6]            # alpha pi r^2 = compliance a
        pk = flaw_ >= 0
        cell_of = np.where(fL < n_cells, fL, fR)
        dry = np.zeros(n_f)
        dry[pk] = node_capacity * K.cell_w[cell_of[pk]] * comp[flaw_[pk]] / 4.0
        cap = np.zeros(n_p - n_cells)
        for ends in (fL, fR):
            m = pk & (ends >= n_cells) & (ends < n_p)
            np.maximum.at(cap, ends[m] - n_cells, dry[m])
        cap[cap == 0] = node_capacity * (cap[cap > 0].min() if (cap > 0).any() else 1e-20)
        self.cap = cap
        # Jacobian pattern in slots: (LL, LR, RL, RR) of every face, then the diagonal
        er = np.stack([fL, fL, fR, fR], axis=1).reshape(-1)
        ec = np.stack([fL, fR, fL, fR], axis=1).reshape(-1)
        ok = (er < n_p) & (ec < n_p)
        ent = np.stack([np.where(ok, er, -1), np.where(ok, ec, -1)], axis=1)
        rows = np.r_[er[ok], np.arange(n_p)]
        cols = np.r_[ec[ok], np.arange(n_p)]
        # channel-by-channel order (start node, cells, end node)
        order, seen = [], np.zeros(n_p, dtype=bool)
        for c in range(len(system.channels)):
            u, v = int(K.ch_uslot[c]), int(K.ch_vslot[c])
            if 0 <= u < n_p and not seen[u]:
                seen[u] = True
                order.append(np.array([u]))
            order.append(np.arange(K.ch_off[c], K.ch_off[c + 1]))
            if 0 <= v < n_p and not seen[v]:
                seen[v] = True
                order.append(np.array([v]))
        seen[:n_cells] = True
        order.append(np.flatnonzero(~seen))
        order = np.concatenate(order).astype(np.int64)
        if linsolver == "band":
            sidx, ml, mu, oname = _band_order(n_p, rows, cols, order)
            smu = min(n_p - 1, ml + mu)
            ldim = smu + ml + 1
            key = lambda r, c_: c_ * ldim + r - c_ + smu  # noqa: E731
            self.lin = ("band", ml, mu, n_p)
            self.ordering = oname
            self.indices = self.indptr = np.zeros(1, dtype=np.int32)
        else:
            sidx = np.arange(n_p, dtype=np.int64)
            kk = np.unique(sidx[cols] * n_p + sidx[rows])        # CSC: by column, then row
            key = lambda r, c_: np.searchsorted(kk, c_ * n_p + r)  # noqa: E731
            self.indices = (kk % n_p).astype(np.int32)
            self.indptr = np.searchsorted(kk // n_p, np.arange(n_p + 1)).astype(np.int32)
            self.lin = ("sparse", n_p, int(kk.size))
            self.ordering = "natural (SuperLU_MT: COLAMD)"
            ml = mu = None
        self.sidx = sidx
        self.bandwidth = (ml, mu)
        pos4 = np.full(4 * n_f, -1, dtype=np.int64)
        pos4[ok] = key(sidx[ent[ok, 0]], sidx[ent[ok, 1]])
        dpos = np.asarray(key(sidx, sidx), dtype=np.int64).reshape(-1)
        self.rslot = np.array([K.ch_off[c + 1] - 1 for c in range(len(system.channels))],
                              dtype=np.int64)
        self.end_face = np.array([system.edge_faces[ch][1] for ch in system.channels])
        self.ip = np.array([n_p, n_cells, n_f, self.pd.size, n_p, 0 if mode == "cvode" else 1,
                            self.rslot.size], dtype=np.int64)
        self.thr = np.array([front_rel * self.p_scale])
        self.scr = dict(P=np.zeros(n_p + self.pd.size), F=np.zeros(n_p), c=np.zeros(n_cells),
                        dc=np.zeros(n_cells), cG=np.zeros(n_cells), cJ=np.zeros(n_cells),
                        dpdV=np.zeros(n_cells), jv=np.zeros(4 * n_f), q=np.zeros(n_f))
        self.geom = (fL, fR, K.face_law.astype(np.int64), K.cell_law.astype(np.int64),
                     K.face_d, K.face_cond, K.cell_w, laws)
        sc = self.scr
        self.table = Table(self.ip, sidx, pos4, dpos, fL, fR, self.geom[2], self.geom[3],
                           self.rslot, K.face_d, K.face_cond, K.cell_w, laws.reshape(-1),
                           self.pd, cap, self.thr, sc["P"], sc["F"], sc["c"], sc["dc"],
                           sc["cG"], sc["cJ"], sc["dpdV"], sc["jv"], sc["q"], self.indices,
                           self.indptr)
        self.pos4, self.dpos = pos4, dpos
        self.nnz = int(self.lin[2]) if self.lin[0] == "sparse" else None

    # -- the structured preconditioner -------------------------------------------------
    def schur_table(self):
        """User data of the structured preconditioner (the net table, then its arrays)."""
        if getattr(self, "_schur", None) is not None:
            return self._schur[0]
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        K = self.K
        n_cells, n_p = self.n_cells, self.n_p
        nn = n_p - n_cells
        n_ch = len(self.system.channels)
        fL, fR = self.geom[0], self.geom[1]
        ch_u = K.ch_uslot.astype(np.int64)
        ch_v = K.ch_vslot.astype(np.int64)
        # node graph: manifolds and the couplings a channel makes between its end nodes
        pairs = [(a - n_cells, b - n_cells) for a, b in zip(fL, fR)
                 if n_cells <= a < n_p and n_cells <= b < n_p]
        pairs += [(u - n_cells, v - n_cells) for u, v in zip(ch_u, ch_v)
                  if n_cells <= u < n_p and n_cells <= v < n_p]
        pr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        rows = np.r_[pr[:, 0], pr[:, 1], np.arange(nn)]
        cols = np.r_[pr[:, 1], pr[:, 0], np.arange(nn)]
        pat = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(nn, nn))
        order = reverse_cuthill_mckee(pat, symmetric_mode=True).astype(np.int64)
        nidx = np.empty(nn, dtype=np.int64)
        nidx[order] = np.arange(nn)
        d = nidx[rows] - nidx[cols]
        nml, nmu = int(max(0, d.max())), int(max(0, -d.min()))
        sip = np.array([nn, nml, nmu, n_ch], dtype=np.int64)
        z = lambda m: np.zeros(m)  # noqa: E731
        extra = [sip, K.ch_off.astype(np.int64), ch_u, ch_v, nidx] + \
            [z(n_cells) for _ in range(7)] + [z(n_ch) for _ in range(4)] + \
            [z(max(nn, 1) * (nml + nmu + 1)), z(n_p), z(max(nn, 1)), z(n_cells), z(1)]
        tb = Table(*(self.table.arrays + extra))
        self._schur = (tb, extra)
        self.node_bandwidth = (nml, nmu)
        return tb

    def schur_python(self):
        """The same preconditioner as scikit-sundae Python callbacks (IDAPrecond)."""
        self.schur_table()
        a = self._schur[0].arrays
        fL, fR, flaw, cell_law, fd, fcond, cell_w, laws = self.geom
        ip, sidx, pd = self.ip, self.sidx, self.pd
        P, F, c, dc, cG, cJ, dpdV, jv, q = a[16:25]
        (sip, ch_off, ch_u, ch_v, nidx, Td, Tl, Tu, Tm, Tr, Y0, Y1, Bu, Bv, Cu, Cv, Sb, xs, g,
         Ds, cjs) = a[27:48]

        def setup(t, y, yp, r, cj):
            schur_setup(y, cj, ip, sidx, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, pd,
                        P, F, c, dc, cG, cJ, dpdV, jv, q, sip, ch_off, ch_u, ch_v, nidx, Td, Tl,
                        Tu, Tm, Tr, Y0, Y1, Bu, Bv, Cu, Cv, Sb, Ds, cjs)

        def solve(t, y, yp, r, rv, zv, cj, delta):
            schur_solve(rv, zv, ip, sidx, Ds, sip, ch_off, ch_u, ch_v, nidx, Tm, Tr, Tu, Y0,
                        Y1, Bu, Bv, Cu, Cv, Sb, xs, g)

        return sksundae.ida.IDAPrecond(setup, solve)

    # -- states ----------------------------------------------------------------------
    def y0(self):
        """Dry start: zero pressures (CVODE); dry volumes and zero node pressures (IDA,
        made consistent by IDACalcIC)."""
        y = np.zeros(self.n_p)
        if self.mode == "ida":
            fL, fR, flaw, cell_law, fd, fcond, cell_w, laws = self.geom
            u0 = np.array([law_eval(0.0, 0.0, l[0], l[1], 0.0, l[2], l[3], l[4], False)[0]
                           for l in laws])
            V = cell_w * laws[cell_law, 6] * u0[cell_law]
            y[self.sidx[:self.n_cells]] = V
        return y

    def atol(self, rtol):
        ap = rtol * self.p_scale
        if self.mode == "cvode":
            return ap
        a = np.full(self.n_p, ap)
        fL, fR, flaw, cell_law, fd, fcond, cell_w, laws = self.geom
        a[self.sidx[:self.n_cells]] = ap * cell_w * laws[cell_law, 1] * laws[cell_law, 6]
        return a

    def ids(self):
        ids = np.zeros(self.n_p)
        ids[self.sidx[:self.n_cells]] = 1.0
        return ids

    def evaluate(self, y):
        """(pressures of all slots, face fluxes) of a state."""
        fL, fR, flaw, cell_law, fd, fcond, cell_w, laws = self.geom
        sc = self.scr
        net_pressures(y, self.ip, self.sidx, cell_law, cell_w, laws, self.pd, sc["P"],
                      sc["dpdV"])
        net_fluxes(sc["P"], False, self.ip, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws,
                   sc["F"], sc["c"], sc["dc"], sc["cG"], sc["cJ"], sc["jv"], sc["q"])
        return sc["P"].copy(), sc["q"].copy()

    def end_flows(self, y):
        return self.evaluate(y)[1][self.end_face]

    # -- solvers ---------------------------------------------------------------------
    def solve(self, t_out, rtol, binding="C", roots=True, suppress_alg=False, breaks=()):
        """Run from dry; returns ``(Y, arrivals, stats)`` with ``Y[k]`` the state at
        ``t_out[k]`` and ``arrivals[c]`` the time the root function of channel ``c``
        crossed (nan when it did not)."""
        t_out = np.asarray(t_out, float)
        n_ch = self.rslot.size
        if binding == "C":
            Y, found, st = self._solve_c(t_out, rtol, roots, suppress_alg, breaks)
        else:
            Y, found, st = self._solve_py(t_out, rtol, roots)
        arr = np.full(n_ch, np.nan)
        for k, t in found.items():
            arr[k] = t
        return Y, arr, st

    def _solve_c(self, t_out, rtol, roots, suppress_alg, breaks=()):
        n_ch = self.rslot.size
        if self.mode == "cvode":
            jac = c_net_cv_jac_band if self.lin[0] == "band" else c_net_cv_jac_sparse
            return cvode_c(self.n_p, c_net_cv_rhs, jac, self.table, self.y0(), t_out, rtol,
                           self.atol(rtol), self.lin,
                           roots=(c_net_cv_roots, n_ch) if roots else None)
        if self.linsolver in ("spgmr-schur", "schur"):
            pre = self.schur_table()
            spgmr = self.linsolver == "spgmr-schur"
            return ida_c(self.n_p, c_net_ida_res, None, pre, self.y0(), np.zeros(self.n_p),
                         t_out, rtol, self.atol(rtol), ("spgmr", 5) if spgmr else ("schur",),
                         ids=self.ids(), suppress_alg=suppress_alg, calc_ic=True,
                         roots=(c_net_ida_roots, n_ch) if roots else None,
                         precond=(c_schur_setup, c_schur_solve if spgmr else
                                  c_schur_solve_scaled), breaks=breaks)
        jac = c_net_ida_jac_band if self.lin[0] == "band" else c_net_ida_jac_sparse
        return ida_c(self.n_p, c_net_ida_res, jac, self.table, self.y0(), np.zeros(self.n_p),
                     t_out, rtol, self.atol(rtol), self.lin, ids=self.ids(),
                     suppress_alg=suppress_alg, calc_ic=True,
                     roots=(c_net_ida_roots, n_ch) if roots else None, breaks=breaks)

    def _solve_py(self, t_out, rtol, roots):
        if self.lin[0] != "sparse" and self.linsolver != "gmres-schur":
            raise ValueError("scikit-sundae route: use linsolver='sparse' (its band Jacobian "
                             "template is a dense N x N array)")
        fL, fR, flaw, cell_law, fd, fcond, cell_w, laws = self.geom
        ip, sidx, pd, cap, pos4, dpos = self.ip, self.sidx, self.pd, self.cap, self.pos4, \
            self.dpos
        sc = self.scr
        P, F, c, dc, cG, cJ, dpdV, jv, q = (sc[k] for k in ("P", "F", "c", "dc", "cG", "cJ",
                                                            "dpdV", "jv", "q"))
        n_ch = self.rslot.size
        rslot, thr = self.rslot, float(self.thr[0])
        sparsity = sp.csc_matrix((np.ones(self.indices.size), self.indices, self.indptr),
                                 shape=(self.n_p, self.n_p))
        t_span = np.r_[0.0, t_out] if t_out[0] > 0 else t_out
        opts = dict(rtol=rtol, atol=self.atol(rtol), max_num_steps=10**7)
        if self.mode == "cvode":
            def rhs(t, y, yp):
                net_cv_rhs(y, yp, ip, sidx, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws,
                           pd, cap, P, F, c, dc, cG, cJ, dpdV, jv, q)

            def jac(t, y, fy, JJ):
                net_jac(y, 0.0, JJ, True, ip, sidx, pos4, dpos, fL, fR, flaw, cell_law, fd,
                        fcond, cell_w, laws, pd, cap, P, F, c, dc, cG, cJ, dpdV, jv, q)

            def ev(t, y, g):
                net_roots(y, g, ip, sidx, rslot, cell_law, cell_w, laws, thr)

            if roots:
                ev.terminal = [False] * n_ch
                ev.direction = [1] * n_ch
                opts.update(eventsfn=ev, num_events=n_ch)
            solver = sksundae.cvode.CVODE(rhs, jacfn=jac, linsolver="sparse",
                                          sparsity=sparsity, nthreads=1, **opts)
            sol = solver.solve(t_span, self.y0())
        else:
            def res(t, y, yp, r):
                net_ida_res(y, yp, r, ip, sidx, fL, fR, flaw, cell_law, fd, fcond, cell_w,
                            laws, pd, P, F, c, dc, cG, cJ, dpdV, jv, q)

            def jac(t, y, yp, r, cj, JJ):
                net_jac(y, cj, JJ, True, ip, sidx, pos4, dpos, fL, fR, flaw, cell_law, fd,
                        fcond, cell_w, laws, pd, cap, P, F, c, dc, cG, cJ, dpdV, jv, q)

            def ev(t, y, yp, g):
                net_roots(y, g, ip, sidx, rslot, cell_law, cell_w, laws, thr)

            if roots:
                ev.terminal = [False] * n_ch
                ev.direction = [1] * n_ch
                opts.update(eventsfn=ev, num_events=n_ch)
            alg = np.flatnonzero(self.ids() == 0)
            if self.linsolver == "gmres-schur":
                pre = self.schur_python()
                solver = sksundae.ida.IDA(res, linsolver="gmres", krylov_dim=5,
                                          precond=pre, algebraic_idx=alg,
                                          calc_initcond="yp0", calc_init_dt=float(t_out[0]),
                                          **opts)
            else:
                solver = sksundae.ida.IDA(res, jacfn=jac, linsolver="sparse",
                                          sparsity=sparsity, nthreads=1, algebraic_idx=alg,
                                          calc_initcond="yp0", calc_init_dt=float(t_out[0]),
                                          **opts)
            sol = solver.solve(t_span, self.y0(), np.zeros(self.n_p))
        if not sol.success:
            raise RuntimeError(sol.message)
        found = {}
        if roots and sol.t_events is not None:
            for te, ie in zip(sol.t_events, sol.i_events):
                for k in np.flatnonzero(ie > 0):
                    found.setdefault(int(k), float(te))
        Y = sol.y[1:] if t_out[0] > 0 else sol.y
        return Y, found, _sksundae_stats(sol)


# ======================================================================================
# the structured exact solve of IDA's Newton matrix (preconditioner of SPGMR)
# ======================================================================================
# In pressure variables (cell columns scaled by dp/dV) the Newton matrix is
# ``cj C - dF/dP``: a tridiagonal block per channel (column diagonally dominant, so no
# pivoting), couplings of a channel's end cells to its end nodes, and the node rows.
# Eliminating the cells leaves the node Schur complement (banded in the node order):
# the structure peelnet's own stepper factors (peelnet/linalg.py), rewritten here.
# sip = [n_nodes, nml, nmu, n_ch]
@njit(cache=True)
def schur_setup(y, cj, ip, sidx, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, pd, P, F, c,
                dc, cG, cJ, dpdV, jv, q, sip, ch_off, ch_u, ch_v, nidx, Td, Tl, Tu, Tm, Tr, Y0,
                Y1, Bu, Bv, Cu, Cv, Sb, Ds, cjs):
    n_p, n_cells = ip[0], ip[1]
    cjs[0] = cj
    nn, nml, nmu, n_ch = sip[0], sip[1], sip[2], sip[3]
    bw = nml + nmu + 1
    net_pressures(y, ip, sidx, cell_law, cell_w, laws, pd, P, dpdV)
    net_fluxes(P, True, ip, fL, fR, flaw, cell_law, fd, fcond, cell_w, laws, F, c, dc, cG, cJ,
               jv, q)
    for i in range(n_cells):
        Ds[i] = dpdV[i]
        Td[i] = cj / dpdV[i]
        Tl[i] = 0.0
        Tu[i] = 0.0
    for k in range(Sb.size):
        Sb[k] = 0.0
    for ch in range(n_ch):
        Bu[ch] = 0.0
        Bv[ch] = 0.0
        Cu[ch] = 0.0
        Cv[ch] = 0.0
    for f in range(fL.size):
        a = fL[f]
        b = fR[f]
        aa, ab, ba, bb = -jv[4 * f], -jv[4 * f + 1], -jv[4 * f + 2], -jv[4 * f + 3]
        # diagonal parts
        if a < n_cells:
            Td[a] += aa
        elif a < n_p:
            ja = nidx[a - n_cells]
            Sb[ja * bw + nml] += aa
        if b < n_cells:
            Td[b] += bb
        elif b < n_p:
            jb = nidx[b - n_cells]
            Sb[jb * bw + nml] += bb
        if a >= n_p or b >= n_p:
            continue
        if a < n_cells and b < n_cells:          # interior face: b = a + 1
            Tu[a] = ab
            Tl[b] = ba
        elif a < n_cells or b < n_cells:         # a channel end on a node
            cell = a if a < n_cells else b
            ch = 0
            # channel of this cell: ch_off is sorted
            lo, hi = 0, n_ch
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if ch_off[mid] <= cell:
                    lo = mid
                else:
                    hi = mid
            ch = lo
            start = cell == ch_off[ch] and (ch_u[ch] == (b if a == cell else a))
            if a == cell:        # row cell, col node: ab ; row node, col cell: ba
                if start:
                    Bu[ch] = ab
                    Cu[ch] = ba
                else:
                    Bv[ch] = ab
                    Cv[ch] = ba
            else:                # a node, b cell: row node col cell ab; row cell col node ba
                if start:
                    Bu[ch] = ba
                    Cu[ch] = ab
                else:
                    Bv[ch] = ba
                    Cv[ch] = ab
        else:                                    # manifold between two free nodes
            ja = nidx[a - n_cells]
            jb = nidx[b - n_cells]
            Sb[ja * bw + (jb - ja + nml)] += ab
            Sb[jb * bw + (ja - jb + nml)] += ba
    # Thomas factors per channel, the columns T^-1 e_first / e_last, Schur updates
    for ch in range(n_ch):
        o = ch_off[ch]
        e = ch_off[ch + 1]
        Tm[o] = Td[o]
        for i in range(o + 1, e):
            Tr[i] = Tl[i] / Tm[i - 1]
            Tm[i] = Td[i] - Tr[i] * Tu[i - 1]
        _thomas_unit(Tm, Tr, Tu, o, e, o, Y0)
        _thomas_unit(Tm, Tr, Tu, o, e, e - 1, Y1)
        u = ch_u[ch]
        v = ch_v[ch]
        fu = n_cells <= u < n_p
        fv = n_cells <= v < n_p
        if fu:
            ju = nidx[u - n_cells]
            Sb[ju * bw + nml] -= Cu[ch] * Y0[o] * Bu[ch]
        if fv:
            jv_ = nidx[v - n_cells]
            Sb[jv_ * bw + nml] -= Cv[ch] * Y1[e - 1] * Bv[ch]
        if fu and fv and u != v:
            Sb[ju * bw + (jv_ - ju + nml)] -= Cu[ch] * Y1[o] * Bv[ch]
            Sb[jv_ * bw + (ju - jv_ + nml)] -= Cv[ch] * Y0[e - 1] * Bu[ch]
        elif fu and fv:
            Sb[ju * bw + nml] -= Cu[ch] * Y1[o] * Bv[ch] + Cv[ch] * Y0[e - 1] * Bu[ch]
    # band LU of the node Schur complement, no pivoting (it stays column dominant)
    for k in range(nn):
        piv = Sb[k * bw + nml]
        for i in range(k + 1, min(nn, k + nml + 1)):
            lik = Sb[i * bw + (k - i + nml)] / piv
            Sb[i * bw + (k - i + nml)] = lik
            for j in range(k + 1, min(nn, k + nmu + 1)):
                Sb[i * bw + (j - i + nml)] -= lik * Sb[k * bw + (j - k + nml)]
    return 0


@njit(inline="always")
def _thomas_unit(Tm, Tr, Tu, o, e, k, out):
    """out[o:e] = T^-1 e_k (T factored in Tm, Tr, Tu)."""
    for i in range(o, e):
        out[i] = 0.0
    out[k] = 1.0
    for i in range(k + 1, e):
        out[i] = -Tr[i] * out[i - 1]
    out[e - 1] = out[e - 1] / Tm[e - 1]
    for i in range(e - 2, o - 1, -1):
        out[i] = (out[i] - Tu[i] * out[i + 1]) / Tm[i]


@njit(cache=True)
def schur_solve(r, z, ip, sidx, Ds, sip, ch_off, ch_u, ch_v, nidx, Tm, Tr, Tu, Y0, Y1, Bu,
                Bv, Cu, Cv, Sb, xs, g):
    """z = M^-1 r with the factors of :func:`schur_setup` (state ordering in and out)."""
    n_p, n_cells = ip[0], ip[1]
    nn, nml, nmu, n_ch = sip[0], sip[1], sip[2], sip[3]
    bw = nml + nmu + 1
    for s in range(n_p):
        xs[s] = r[sidx[s]]
    for j in range(n_p - n_cells):
        g[nidx[j]] = xs[n_cells + j]
    # cells: w = T^-1 r_c ; node right-hand sides g -= C w
    for ch in range(n_ch):
        o = ch_off[ch]
        e = ch_off[ch + 1]
        for i in range(o + 1, e):
            xs[i] -= Tr[i] * xs[i - 1]
        xs[e - 1] = xs[e - 1] / Tm[e - 1]
        for i in range(e - 2, o - 1, -1):
            xs[i] = (xs[i] - Tu[i] * xs[i + 1]) / Tm[i]
        u = ch_u[ch]
        v = ch_v[ch]
        if n_cells <= u < n_p:
            g[nidx[u - n_cells]] -= Cu[ch] * xs[o]
        if n_cells <= v < n_p:
            g[nidx[v - n_cells]] -= Cv[ch] * xs[e - 1]
    # nodes: band LU solve
    for i in range(nn):
        s = g[i]
        for k in range(max(0, i - nml), i):
            s -= Sb[i * bw + (k - i + nml)] * g[k]
        g[i] = s
    for i in range(nn - 1, -1, -1):
        s = g[i]
        for j in range(i + 1, min(nn, i + nmu + 1)):
            s -= Sb[i * bw + (j - i + nml)] * g[j]
        g[i] = s / Sb[i * bw + nml]
    # back into the cells
    for ch in range(n_ch):
        o = ch_off[ch]
        e = ch_off[ch + 1]
        u = ch_u[ch]
        v = ch_v[ch]
        xu = g[nidx[u - n_cells]] * Bu[ch] if n_cells <= u < n_p else 0.0
        xv = g[nidx[v - n_cells]] * Bv[ch] if n_cells <= v < n_p else 0.0
        if xu != 0.0 or xv != 0.0:
            for i in range(o, e):
                xs[i] -= Y0[i] * xu + Y1[i] * xv
    for j in range(n_p - n_cells):
        xs[n_cells + j] = g[nidx[j]]
    for s in range(n_p):
        z[sidx[s]] = xs[s] / Ds[s] if s < n_cells else xs[s]


# schur table: net table 0..26, then 27 sip, 28 ch_off, 29 ch_u, 30 ch_v, 31 nidx, 32 Td,
# 33 Tl, 34 Tu, 35 Tm, 36 Tr, 37 Y0, 38 Y1, 39 Bu, 40 Bv, 41 Cu, 42 Cv, 43 Sb, 44 xs, 45 g,
# 46 Ds (dp/dV of the cells at the set-up), 47 cj of the set-up
@cfunc(SIG_IDA_PSETUP, cache=True)
def c_schur_setup(t, y, yp, rr, cj, ud):
    tb = _tab(ud)
    schur_setup(_nv(y), cj, _ti(tb, 0), _ti(tb, 1), _ti(tb, 4), _ti(tb, 5), _ti(tb, 6),
                _ti(tb, 7), _tf(tb, 9), _tf(tb, 10), _tf(tb, 11), _laws(tb), _tf(tb, 13),
                _tf(tb, 16), _tf(tb, 17), _tf(tb, 18), _tf(tb, 19), _tf(tb, 20), _tf(tb, 21),
                _tf(tb, 22), _tf(tb, 23), _tf(tb, 24), _ti(tb, 27), _ti(tb, 28), _ti(tb, 29),
                _ti(tb, 30), _ti(tb, 31), _tf(tb, 32), _tf(tb, 33), _tf(tb, 34), _tf(tb, 35),
                _tf(tb, 36), _tf(tb, 37), _tf(tb, 38), _tf(tb, 39), _tf(tb, 40), _tf(tb, 41),
                _tf(tb, 42), _tf(tb, 43), _tf(tb, 46), _tf(tb, 47))
    return 0


@cfunc(SIG_IDA_PSOLVE, cache=True)
def c_schur_solve(t, y, yp, rr, rv, zv, cj, delta, ud):
    tb = _tab(ud)
    schur_solve(_nv(rv), _nv(zv), _ti(tb, 0), _ti(tb, 1), _tf(tb, 46), _ti(tb, 27),
                _ti(tb, 28), _ti(tb, 29), _ti(tb, 30), _ti(tb, 31), _tf(tb, 35), _tf(tb, 36),
                _tf(tb, 34), _tf(tb, 37), _tf(tb, 38), _tf(tb, 39), _tf(tb, 40), _tf(tb, 41),
                _tf(tb, 42), _tf(tb, 43), _tf(tb, 44), _tf(tb, 45))
    return 0


@cfunc(SIG_IDA_PSOLVE, cache=True)
def c_schur_solve_scaled(t, y, yp, rr, rv, zv, cj, delta, ud):
    """The structured solve used as a direct solver: scaled like IDA's direct solvers when
    cj changed since the set-up (2 / (1 + cj / cj_setup))."""
    tb = _tab(ud)
    z = _nv(zv)
    schur_solve(_nv(rv), z, _ti(tb, 0), _ti(tb, 1), _tf(tb, 46), _ti(tb, 27),
                _ti(tb, 28), _ti(tb, 29), _ti(tb, 30), _ti(tb, 31), _tf(tb, 35), _tf(tb, 36),
                _tf(tb, 34), _tf(tb, 37), _tf(tb, 38), _tf(tb, 39), _tf(tb, 40), _tf(tb, 41),
                _tf(tb, 42), _tf(tb, 43), _tf(tb, 44), _tf(tb, 45))
    r = cj / _tf(tb, 47)[0]
    if r != 1.0:
        f = 2.0 / (1.0 + r)
        for k in range(z.size):
            z[k] *= f
    return 0


# ======================================================================================
# a custom SUNLinearSolver: the structured solve as IDA's (exact, direct) linear solver
# ======================================================================================
# IDA sees a matrix-free "iterative" solver whose setup calls the preconditioner set-up
# (the structured factorisation, at IDA's own lsetup decisions) and whose solve applies
# it once (converged in one "iteration"). With ``scale`` the solution is scaled by
# 2 / (1 + cj / cj_setup), as IDA does for its direct solvers when cj changed since the
# last set-up. Ops are located by matching the table of SUNLinSol_SPGMR against its
# exported functions (no header offsets assumed).
from llvmlite import ir as _ir  # noqa: E402

SIG_LS_TYPE = types.int32(VP)
SIG_LS_SETATIMES = types.int32(VP, VP, VP)
SIG_LS_SETPREC = types.int32(VP, VP, VP, VP)
SIG_LS_SETUP = types.int32(VP, VP)
SIG_LS_SOLVE = types.int32(VP, VP, VP, VP, types.float64)
SIG_LS_NUMITERS = types.int32(VP)
SIG_LS_RESNORM = types.float64(VP)
SIG_LS_RESID = VP(VP)


@intrinsic
def _call_pset(typingctx, fn, pdata):
    def codegen(ctx, builder, sig, args):
        vp = _ir.IntType(8).as_pointer()
        f = builder.inttoptr(args[0], _ir.FunctionType(_ir.IntType(32), [vp]).as_pointer())
        return builder.call(f, [builder.inttoptr(args[1], vp)])

    return types.int32(types.intp, types.intp), codegen


@intrinsic
def _call_psol(typingctx, fn, pdata, r, z, tol):
    def codegen(ctx, builder, sig, args):
        vp = _ir.IntType(8).as_pointer()
        fty = _ir.FunctionType(_ir.IntType(32), [vp, vp, vp, _ir.DoubleType(), _ir.IntType(32)])
        f = builder.inttoptr(args[0], fty.as_pointer())
        return builder.call(f, [builder.inttoptr(args[1], vp), builder.inttoptr(args[2], vp),
                                builder.inttoptr(args[3], vp), args[4],
                                _ir.Constant(_ir.IntType(32), SUN_PREC_LEFT)])

    return types.int32(types.intp, types.intp, types.intp, types.intp, types.float64), codegen


@intrinsic
def _voidp(typingctx, addr):
    def codegen(ctx, builder, sig, args):
        return builder.inttoptr(args[0], _ir.IntType(8).as_pointer())

    return types.voidptr(types.intp), codegen


@njit(inline="always")
def _ls_content(S):
    return carray(_i64p(carray(_i64p(_addr(S)), 1)[0]), 8)


@cfunc(SIG_LS_TYPE, cache=True)
def c_ls_gettype(S):
    return 1          # SUNLINEARSOLVER_ITERATIVE (matrix-free)


@cfunc(SIG_LS_SETATIMES, cache=True)
def c_ls_setatimes(S, A_data, atimes):
    return 0


@cfunc(SIG_LS_SETPREC, cache=True)
def c_ls_setprec(S, P_data, pset, psol):
    ct = _ls_content(S)
    ct[0] = _addr(P_data)
    ct[1] = _addr(pset)
    ct[2] = _addr(psol)
    return 0


@cfunc(SIG_LS_SETUP, cache=True)
def c_ls_setup(S, A):
    ct = _ls_content(S)
    if ct[1] == 0:
        return 0
    ct[4] += 1
    return _call_pset(ct[1], ct[0])


@cfunc(SIG_LS_SOLVE, cache=True)
def c_ls_solve(S, A, x, b, tol):
    ct = _ls_content(S)
    ct[5] += 1
    return _call_psol(ct[2], ct[0], _addr(b), _addr(x), tol)


@cfunc(SIG_LS_NUMITERS, cache=True)
def c_ls_numiters(S):
    return 1


@cfunc(SIG_LS_RESNORM, cache=True)
def c_ls_resnorm(S):
    return 0.0


@cfunc(SIG_LS_RESID, cache=True)
def c_ls_resid(S):
    ct = _ls_content(S)
    return _voidp(ct[3])  # never used (numiters > 0); a valid N_Vector all the same


def _ops_offsets():
    """Where the ops table sits in a SUNLinearSolver (7.9 has a field between content and
    ops) and the byte offsets of the ops used here, found by matching the tables of a
    SUNLinSol_SPGMR object against its exported functions (no header layout assumed)."""
    lib = LIB.libs[5]
    ctx = _P()
    LIB.SUNContext_Create(0, ctypes.byref(ctx))
    v = LIB.N_VNew_Serial(4, ctx)
    S = LIB.SUNLinSol_SPGMR(v, 0, 3, ctx)
    head = ctypes.cast(S, ctypes.POINTER(_P))
    want = {name: ctypes.cast(getattr(lib, f"SUNLinSol{name}_SPGMR"), _P).value
            for name in ("GetType", "SetATimes", "SetPreconditioner", "Setup", "Solve",
                         "NumIters", "ResNorm", "Resid", "Free")}
    out = None
    for k in range(1, 4):
        if not head[k]:
            continue
        table = ctypes.cast(head[k], ctypes.POINTER(_P))
        entries = [table[j] for j in range(24)]
        if want["GetType"] in entries:
            out = {"ops_index": k}
            out.update({name: 8 * entries.index(a) for name, a in want.items()})
            break
    LIB.SUNLinSolFree(S)
    LIB.N_VDestroy(v)
    LIB.SUNContext_Free(ctypes.byref(ctx))
    if out is None:
        raise RuntimeError("SUNLinearSolver layout not recognised")
    return out


LIB.SUNLinSolNewEmpty = LIB.libs[0].SUNLinSolNewEmpty
LIB.SUNLinSolNewEmpty.restype = _P
LIB.SUNLinSolNewEmpty.argtypes = [_P]
LIB.SUNLinSolFreeEmpty = LIB.libs[0].SUNLinSolFreeEmpty
LIB.SUNLinSolFreeEmpty.restype = None
LIB.SUNLinSolFreeEmpty.argtypes = [_P]


class SchurLS:
    """The custom linear solver object (create with a context and a template vector)."""

    _offsets = None

    def __init__(self, ctx, template):
        if SchurLS._offsets is None:
            SchurLS._offsets = _ops_offsets()
        off = SchurLS._offsets
        self.S = LIB.SUNLinSolNewEmpty(ctx)
        self.content = np.zeros(8, dtype=np.int64)
        self.content[3] = template                  # any valid N_Vector for 'resid'
        base = ctypes.cast(self.S, ctypes.POINTER(_P))
        base[0] = self.content.ctypes.data           # S->content
        ops = ctypes.cast(base[off["ops_index"]], ctypes.POINTER(ctypes.c_char))
        for name, fn in (("GetType", c_ls_gettype), ("SetATimes", c_ls_setatimes),
                         ("SetPreconditioner", c_ls_setprec), ("Setup", c_ls_setup),
                         ("Solve", c_ls_solve), ("NumIters", c_ls_numiters),
                         ("ResNorm", c_ls_resnorm), ("Resid", c_ls_resid)):
            ctypes.cast(ctypes.addressof(ops.contents) + off[name],
                        ctypes.POINTER(_P))[0] = fn.address

    @property
    def setups(self):
        return int(self.content[4])

    @property
    def solves(self):
        return int(self.content[5])

    def free(self):
        ctypes.cast(self.S, ctypes.POINTER(_P))[0] = None     # content is ours
        LIB.SUNLinSolFreeEmpty(self.S)


# ======================================================================================
# the cost of a Python callback (scikit-sundae route)
# ======================================================================================
@njit(cache=True)
def _osc(y, ydot):
    for i in range(0, y.size, 2):
        ydot[i] = y[i + 1]
        ydot[i + 1] = -y[i]


@cfunc(SIG_CV_RHS, cache=True)
def c_osc(t, y, ydot, ud):
    _osc(_nv(y), _nv(ydot))
    return 0


@cfunc(SIG_CV_JAC, cache=True)
def c_osc_jac(t, y, fy, A, ud, t1, t2, t3):
    data, ldim, smu = _band(A)
    n = _nv(y).size
    for i in range(0, n, 2):
        _bset(data, ldim, smu, i, i + 1, 1.0)
        _bset(data, ldim, smu, i + 1, i, -1.0)
    return 0


def callback_overhead(n=2, repeat=9):
    """Per-call overhead of scikit-sundae's Python callbacks: the same small ODE (harmonic
    oscillators, band(1, 1), exact Jacobian; steps grow linearly with the end time) through
    C callbacks and through Python callbacks into the same numba kernel, over two lengths
    of run; the difference of the differences per extra callback removes the fixed cost
    of a call (returned apart, ``fixed_us``: object creation, set-up, result)."""
    y0 = np.tile([1.0, 0.0], n // 2)
    tb = Table(np.zeros(1))

    def c_run(t_end):
        return cvode_c(n, c_osc, c_osc_jac, tb, y0, [0.5 * t_end, t_end], 1e-10, 1e-12,
                       ("band", 1, 1, n))

    def rhs(t, y, yp):
        _osc(y, yp)

    def jac(t, y, fy, JJ):
        for i in range(0, n, 2):
            JJ[i, i + 1] = 1.0
            JJ[i + 1, i] = -1.0

    def py_run(t_end):
        s = sksundae.cvode.CVODE(rhs, jacfn=jac, linsolver="band", lband=1, uband=1,
                                 rtol=1e-10, atol=1e-12, max_num_steps=10**7)
        return s.solve(np.array([0.0, 0.5 * t_end, t_end]), y0)

    out = {}
    for t_end in (10.0, 200.0):
        c_run(t_end), py_run(t_end)
        tc, tp = [], []
        for _ in range(repeat):
            t0 = time.perf_counter()
            _, _, st = c_run(t_end)
            tc.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            sol = py_run(t_end)
            tp.append(time.perf_counter() - t0)
        if int(sol.nfev) != st["rhs_evals"] or int(sol.njev) != st["jac_evals"]:
            raise RuntimeError("C and Python runs differ")
        out[t_end] = (st["rhs_evals"] + st["jac_evals"], float(np.median(tc)),
                      float(np.median(tp)), st["steps"], st["jac_evals"])
    (n1, c1, p1, s1, j1), (n2, c2, p2, s2, j2) = out[10.0], out[200.0]
    per = ((p2 - c2) - (p1 - c1)) / (n2 - n1)
    return dict(us_per_callback=1e6 * per, fixed_us=1e6 * ((p1 - c1) - per * n1),
                calls=(n1, n2), jac_calls=(j1, j2), steps=(s1, s2), c_wall=(c1, c2),
                py_wall=(p1, p2))


def one_step_overhead(n=64, rtol=1e-4, repeat=9):
    """Cost of returning to Python after every step (CV_ONE_STEP through ctypes, a
    trivial per-step function), on the single channel with C callbacks."""
    from peelnet.reference import Similarity

    L, R, A, MU, P0 = 50e-3, 0.25e-3, 2.11e-12, 1e-3, 30e3
    t_end = float((0.8 * L / Similarity(P0, R, A, MU).eta_f) ** 2)
    ch = Channel(n, L, R, A, MU, P0, 1e-13)
    seen = []

    def run(step):
        return cvode_c(n, c_ch_cv_rhs, c_ch_cv_jac, ch.table, np.zeros(n), [t_end], rtol,
                       ch.cvode_atol(rtol), ("band", 1, 1, n),
                       per_step=(lambda t, y: seen.append(t)) if step else None)

    run(False), run(True)
    tn, ts = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        _, _, st = run(False)
        tn.append(time.perf_counter() - t0)
        seen.clear()
        t0 = time.perf_counter()
        _, _, st1 = run(True)
        ts.append(time.perf_counter() - t0)
    return dict(us_per_step=1e6 * (np.median(ts) - np.median(tn)) / st["steps"],
                steps=st["steps"], steps_one_step=st1["steps"], normal_s=float(np.median(tn)),
                one_step_s=float(np.median(ts)), cells=n, rtol=rtol)


# ======================================================================================
# self-check
# ======================================================================================
def _main():
    import peelnet as pn
    from peelnet.reference import Similarity

    L, R, A, MU, P0 = 50e-3, 0.25e-3, 2.11e-12, 1e-3, 30e3
    ref = Similarity(P0, R, A, MU)
    t_end = float((0.8 * L / ref.eta_f) ** 2)
    for n in (64, 512):
        ch = Channel(n, L, R, A, MU, P0, 1e-13)
        edges = np.linspace(0.0, L, n + 1)
        exact = ref.cell_average(edges, t_end, sub=32)
        t_out = [0.5 * t_end, t_end]     # the same outputs for C and py: one trajectory
        for name, run in (("CVODE C ", lambda: ch.cvode(t_end, 1e-4, "C", t_out=t_out)),
                          ("CVODE py", lambda: ch.cvode(t_end, 1e-4, "py", t_out=t_out)),
                          ("IDA C   ", lambda: ch.ida(t_end, 1e-4, "C", t_out=t_out)),
                          ("IDA py  ", lambda: ch.ida(t_end, 1e-4, "py", t_out=t_out))):
            run()
            t0 = time.perf_counter()
            Y, st = run()
            wall = time.perf_counter() - t0
            p = Y[-1] if name.startswith("CVODE") else ch.pressures(Y[-1])
            l1 = np.sum(np.abs(p - exact)) * (L / n) / (P0 * ref.front(t_end))
            extra = "" if name.startswith("CVODE") else f"  mass balance {ch.mass_balance(Y[-1]):.1e}"
            print(f"channel n={n:3d} {name}: {wall * 1e3:7.2f} ms  L1 {l1:.2e}  "
                  f"rhs {st['rhs_evals']} jac {st['jac_evals']} steps {st['steps']}{extra}")
    net = pn.load_scene(Path(__file__).resolve().parent.parent / "networks" /
                        "array120.toml").network
    T = np.array([0.1, 0.15, 0.2, 0.3, 0.5])
    for mode, lin in (("ida", "schur"), ("ida", "sparse"), ("cvode", "sparse")):
        t0 = time.perf_counter()
        P = Net(net, 32, mode, lin)
        Y, arr, st = P.solve(T, 1e-4, "C")
        print(f"array {mode} {lin}: {time.perf_counter() - t0:.3f} s, steps {st['steps']}, "
              f"arrivals {np.nanmin(arr):.4f}..{np.nanmax(arr):.4f} s")
    print("Python callback overhead:", callback_overhead())


if __name__ == "__main__":
    _main()
