"""Compiled kernels that evaluate the discrete network and write into the fixed pattern.

``assemble`` evaluates, for the extended pressure vector ``P`` (unknowns then prescribed
pressures) and flow-inlet rates ``q``:

* ``F``  -- net volume inflow (m^3/s) into every pressure unknown (cells and nodes);
* ``V``  -- stored volume of every cell (m^3);
* ``bflux`` -- flow into the network through every boundary node (m^3/s);
* and, when ``want_jac``, the CSR data of ``dF/dy`` and ``dV/dy``.

Peeling faces carry Kirchhoff differences ``(Phi(P_L) - Phi(P_R)) / d``: monotone, exact
in steady state and able to start a dry front; every other face (manifold, check valve)
the flux of its kind from :func:`peelnet.faces.edge_flux`. Kernels are module-level, take every array
they touch and never raise; :func:`assemble_ref` is their numpy twin.
"""

from __future__ import annotations

import numpy as np

from ._jit import jit, record
from .faces import edge_flux, edge_flux_ref
from .gap import law_eval, law_eval_leak, law_eval_ref

__all__ = ["assemble", "assemble_ref", "boundary_flux", "schedule_value", "kern_record"]


def kern_record(system):
    """The kernel table of ``system`` as a record (:func:`peelnet._jit.record`), made
    once per system: what Python passes to the kernels, so that each is compiled for
    the record only -- the one type the compiled time loop uses too."""
    rec = system.memo.get("kern_record")
    if rec is None:
        rec = system.memo["kern_record"] = record(system.kern)
    return rec


@jit(inline="always")
def law_at(K, l, p, pc, beta):
    """The law of index ``l`` (with its leak floor when it has one)."""
    if K.law_Ul[l] > 0.0:
        c = K.law_fc
        return law_eval_leak(p, pc, K.law_U0[l], K.law_alpha[l], beta, K.law_Uc[l],
                             K.law_Ul[l], K.law_Jc[l], K.law_Ic[l], K.law_thin[l], c[l, 0],
                             c[l, 1], c[l, 2], c[l, 3], c[l, 4], c[l, 5], c[l, 6], c[l, 7],
                             K.law_PD[l])
    return law_eval(p, pc, K.law_U0[l], K.law_alpha[l], beta, K.law_Uc[l], K.law_Jc[l],
                    K.law_Ic[l], K.law_thin[l])


@jit
def assemble(K, P, q, want_jac, F, dF, V, dV, bflux, cu, cG, cJ):
    """Fluxes ``F`` (net inflow of every unknown), stored volumes ``V`` and, with
    ``want_jac``, ``dF/dy`` and ``dV/dy`` in the CSR data layout, at pressures ``P``.
    ``V`` has a slot per cell, then one per free node, written for chambers only (a
    network without chambers may pass ``n_cells`` slots); ``cu``, ``cG``, ``cJ`` get
    each cell's law values."""
    n_p = K.n_p
    F[:] = 0.0
    bflux[:] = 0.0
    if want_jac:
        dF[:] = 0.0
        dV[:] = 0.0
    # -- cells: storage, and cached law values for faces that share the cell law --------
    for i in range(K.n_cells):
        l = K.cell_law[i]
        c = K.cell_ctrl[i]
        pc = P[c] if c >= 0 else 0.0
        u, dudp, dudpc, g, J = law_at(K, l, P[i], pc, K.cell_beta[i])
        cu[i] = u
        cG[i] = g
        cJ[i] = J
        wa = K.cell_w[i] * K.law_pir2[l]
        V[i] = wa * u
        if want_jac:
            dV[K.cell_pos[i, 0]] += wa * dudp
            if K.cell_pos[i, 1] >= 0:
                dV[K.cell_pos[i, 1]] += wa * dudpc
    # -- chambers: V = C p (V then has a slot per free node) -------------------------------
    nc = K.n_cells
    for j in range(K.node_C.size):
        C = K.node_C[j]
        if C > 0.0:
            V[nc + j] = C * P[nc + j]
            if want_jac:
                dV[K.node_dpos[j]] += C
    # -- faces -----------------------------------------------------------------------------
    for f in range(K.face_L.size):
        L = K.face_L[f]
        R = K.face_R[f]
        l = K.face_law[f]
        if l < 0:
            flux, dqL = edge_flux(K.face_kind[f], K.face_cond[f], P[L] - P[R],
                                  K.face_crack[f], K.face_band[f])
            dqR = -dqL
            dqc = 0.0
        else:
            kc = K.law_k[l]
            alpha = K.law_alpha[l]
            c = K.face_ctrl[f]
            pc = P[c] if c >= 0 else 0.0
            beta = K.face_beta[f]
            cl = K.face_cL[f]
            if cl >= 0:
                gL = cG[cl]
                jL = cJ[cl]
            else:
                r = law_at(K, l, P[L], pc, beta)
                gL = r[3]
                jL = r[4]
            cr = K.face_cR[f]
            if cr >= 0:
                gR = cG[cr]
                jR = cJ[cr]
            else:
                r = law_at(K, l, P[R], pc, beta)
                gR = r[3]
                jR = r[4]
            d = K.face_d[f]
            flux = kc / alpha * (jL - jR) / d
            dqL = kc * gL / d
            dqR = -kc * gR / d
            dqc = -(beta / alpha) * kc * (gL - gR) / d
        if L < n_p:
            F[L] -= flux
        if R < n_p:
            F[R] += flux
        if K.face_bL[f] >= 0:
            bflux[K.face_bL[f]] += flux
        if K.face_bR[f] >= 0:
            bflux[K.face_bR[f]] -= flux
        if want_jac:
            fp = K.face_pos
            j = fp[f, 0]
            if j >= 0:
                dF[j] -= dqL
            j = fp[f, 1]
            if j >= 0:
                dF[j] -= dqR
            j = fp[f, 2]
            if j >= 0:
                dF[j] += dqL
            j = fp[f, 3]
            if j >= 0:
                dF[j] += dqR
            j = fp[f, 4]
            if j >= 0:
                dF[j] -= dqc
            j = fp[f, 5]
            if j >= 0:
                dF[j] += dqc
    # -- flow-controlled inlets ---------------------------------------------------------
    for k in range(K.src_row.size):
        F[K.src_row[k]] += q[k]


@jit
def boundary_flux(K, P, bflux):
    """Flow into the network through each boundary node, at pressures ``P`` (faces only)."""
    bflux[:] = 0.0
    for f in range(K.face_L.size):
        bl = K.face_bL[f]
        br = K.face_bR[f]
        if bl < 0 and br < 0:
            continue
        L = K.face_L[f]
        R = K.face_R[f]
        l = K.face_law[f]
        if l < 0:
            flux = edge_flux(K.face_kind[f], K.face_cond[f], P[L] - P[R], K.face_crack[f],
                             K.face_band[f])[0]
        else:
            c = K.face_ctrl[f]
            pc = P[c] if c >= 0 else 0.0
            a = law_at(K, l, P[L], pc, K.face_beta[f])
            b = law_at(K, l, P[R], pc, K.face_beta[f])
            flux = K.law_k[l] / K.law_alpha[l] * (a[4] - b[4]) / K.face_d[f]
        if bl >= 0:
            bflux[bl] += flux
        if br >= 0:
            bflux[br] -= flux


@jit
def face_fluxes(K, P, out):
    """Flux through every face (m^3/s, positive from ``face_L`` to ``face_R``)."""
    for f in range(K.face_L.size):
        L = K.face_L[f]
        R = K.face_R[f]
        l = K.face_law[f]
        if l < 0:
            out[f] = edge_flux(K.face_kind[f], K.face_cond[f], P[L] - P[R], K.face_crack[f],
                               K.face_band[f])[0]
        else:
            c = K.face_ctrl[f]
            pc = P[c] if c >= 0 else 0.0
            a = law_at(K, l, P[L], pc, K.face_beta[f])
            b = law_at(K, l, P[R], pc, K.face_beta[f])
            out[f] = K.law_k[l] / K.law_alpha[l] * (a[4] - b[4]) / K.face_d[f]


@jit
def cell_areas(K, P, out):
    """Stored gap area (m^2) of every cell."""
    for i in range(K.n_cells):
        l = K.cell_law[i]
        c = K.cell_ctrl[i]
        pc = P[c] if c >= 0 else 0.0
        r = law_at(K, l, P[i], pc, K.cell_beta[i])
        out[i] = r[0] * K.law_pir2[l]


@jit
def snapshot_rows(K, P, A, F):
    """:func:`cell_areas` and :func:`face_fluxes` of every row of ``P`` (saved states:
    one compiled call per batch of rows)."""
    for r in range(P.shape[0]):
        cell_areas(K, P[r], A[r])
        face_fluxes(K, P[r], F[r])


@jit
def schedule_value(offs, times, left, right, b, t, from_left):
    """Value of knot table ``b`` at time ``t`` (twin of ``schedules.table_value``)."""
    o = offs[b]
    m = offs[b + 1] - o
    if t < times[o] or (from_left and t == times[o]):
        return left[o]
    if t > times[o + m - 1] or ((not from_left) and t == times[o + m - 1]):
        return right[o + m - 1]
    k = o
    while k + 1 < o + m and times[k + 1] <= t:
        k += 1
    if t == times[k]:
        return left[k] if from_left else right[k]
    t0 = times[k]
    t1 = times[k + 1]
    return right[k] + (left[k + 1] - right[k]) * (t - t0) / (t1 - t0)


# ---------------------------------------------------------------------------------------
# numpy twin
# ---------------------------------------------------------------------------------------

def assemble_ref(K, P, q, nnz):
    """Numpy twin of :func:`assemble`: returns ``F, dF, V, dV, bflux`` (new arrays)."""
    n_p = K.n_p
    P = np.asarray(P, float)
    F = np.zeros(n_p)
    dF = np.zeros(nnz)
    dV = np.zeros(nnz)
    nb = 1 + max(int(K.face_bL.max(initial=-1)), int(K.face_bR.max(initial=-1)))
    bflux = np.zeros(max(nb, 0))
    i = np.arange(K.n_cells)
    l = K.cell_law
    pc = np.where(K.cell_ctrl >= 0, P[np.maximum(K.cell_ctrl, 0)], 0.0)
    u, dudp, dudpc, _, _ = law_eval_ref(P[i], pc, K.law_U0[l], K.law_alpha[l], K.cell_beta,
                                        K.law_Uc[l], K.law_thin[l] > 0, K.law_Ul[l],
                                        K.law_fc[l], K.law_PD[l])
    wa = K.cell_w * K.law_pir2[l]
    # a volume slot per unknown: the cells', then the free nodes' (C p for a chamber,
    # zero for a junction)
    V = np.concatenate([wa * u, K.node_C * P[K.n_cells:n_p]])
    np.add.at(dV, K.node_dpos, K.node_C)
    np.add.at(dV, K.cell_pos[:, 0], wa * dudp)
    has = K.cell_pos[:, 1] >= 0
    np.add.at(dV, K.cell_pos[has, 1], (wa * dudpc)[has])

    L, R, fl = K.face_L, K.face_R, K.face_law
    lin = fl < 0
    flux = np.zeros(L.size)
    dqL = np.zeros(L.size)
    dqR = np.zeros(L.size)
    dqc = np.zeros(L.size)
    flux[lin], dqL[lin] = edge_flux_ref(K.face_kind[lin], K.face_cond[lin],
                                        P[L[lin]] - P[R[lin]], K.face_crack[lin],
                                        K.face_band[lin])
    dqR[lin] = -dqL[lin]
    pk = ~lin
    if np.any(pk):
        ll = fl[pk]
        pcf = np.where(K.face_ctrl[pk] >= 0, P[np.maximum(K.face_ctrl[pk], 0)], 0.0)
        args = (K.law_U0[ll], K.law_alpha[ll], K.face_beta[pk], K.law_Uc[ll],
                K.law_thin[ll] > 0, K.law_Ul[ll], K.law_fc[ll], K.law_PD[ll])
        _, _, _, gL, jL = law_eval_ref(P[L[pk]], pcf, *args)
        _, _, _, gR, jR = law_eval_ref(P[R[pk]], pcf, *args)
        kc, al, d = K.law_k[ll], K.law_alpha[ll], K.face_d[pk]
        flux[pk] = kc / al * (jL - jR) / d
        dqL[pk] = kc * gL / d
        dqR[pk] = -kc * gR / d
        dqc[pk] = -(K.face_beta[pk] / al) * kc * (gL - gR) / d
    mL, mR = L < n_p, R < n_p
    np.add.at(F, L[mL], -flux[mL])
    np.add.at(F, R[mR], flux[mR])
    bl, br = K.face_bL >= 0, K.face_bR >= 0
    np.add.at(bflux, K.face_bL[bl], flux[bl])
    np.add.at(bflux, K.face_bR[br], -flux[br])
    pos = K.face_pos
    for col, val in ((0, -dqL), (1, -dqR), (2, dqL), (3, dqR), (4, -dqc), (5, dqc)):
        m = pos[:, col] >= 0
        np.add.at(dF, pos[m, col], val[m])
    np.add.at(F, K.src_row, np.asarray(q, float))
    return F, dF, V, dV, bflux


@jit
def assemble_step(K, A, P, q, want_jac, hc, hn, Vhist, R, Jd, V, bflux, cG, cJ, dVJ, dVcJ):
    """Residual and Jacobian of one implicit step over the active set, fused (the
    stepper's hot kernel).

    ``R = V(y) - Vhist - hc F(y)`` for cells and chambers (``V = C p``), ``R = -hn F(y)``
    for the other nodes, and, when
    ``want_jac``, ``Jd = dR/dy`` in the CSR data layout. A time step has
    ``hc = hn = h beta``; the consistent re-initialisation after a jump has ``hc = 0``
    (cells keep their volumes), ``hn = 1`` (nodes balance). Only the cells
    ``A.lo[c] <= i < A.hi[c]`` of each channel take part (with the full ranges and
    ``hc = hn`` this is the combination of :func:`assemble`'s outputs, tested); a face
    between an active and an inactive cell is sealed, and an inactive (dry,
    zero-pressure) cell keeps its dry volume. Manifolds inside floating clusters
    (``K.face_clu``) add to ``R`` but not to ``Jd``: the linear solver adds them. When
    ``R`` is longer than ``n_p``, ``R[n_p + c]`` gets floating cluster ``c``'s net
    residual summed over the faces leaving it (and its flow inlets), free of its
    manifolds' fluxes (the linear solver's cluster row and the booking use it). With
    ``want_jac`` the storage derivatives ``dV/dp`` and ``dV/dp_c`` of every active cell
    also go to ``dVJ``, ``dVcJ`` (the Newton update in storage space uses them).
    """
    n_p = K.n_p
    nc = K.n_cells
    ncl = R.size - n_p          # slots for the floating clusters' net residuals, if any
    for i in range(R.size):
        R[i] = 0.0
    bflux[:] = 0.0
    if want_jac:
        Jd[:] = 0.0
    n_ch = K.ch_off.size - 1
    for ch in range(n_ch):
        o = K.ch_off[ch]
        n = K.ch_off[ch + 1] - o
        lo = A.lo[ch]
        hi = A.hi[ch]
        for i in range(o, o + lo):
            V[i] = K.cell_Vdry[i]
        for i in range(o + hi, o + n):
            V[i] = K.cell_Vdry[i]
        for i in range(o + lo, o + hi):
            l = K.cell_law[i]
            c = K.cell_ctrl[i]
            pc = P[c] if c >= 0 else 0.0
            u, dudp, dudpc, g, J = law_at(K, l, P[i], pc, K.cell_beta[i])
            cG[i] = g
            cJ[i] = J
            wa = K.cell_w[i] * K.law_pir2[l]
            v = wa * u
            V[i] = v
            R[i] = v - Vhist[i]
            if want_jac:
                Jd[K.cell_pos[i, 0]] += wa * dudp
                dVJ[i] = wa * dudp
                dVcJ[i] = wa * dudpc
                if K.cell_pos[i, 1] >= 0:
                    Jd[K.cell_pos[i, 1]] += wa * dudpc
    # chambers: storage rows like the cells', ``C p - Vhist - hc F``
    for j in range(K.node_C.size):
        C = K.node_C[j]
        if C > 0.0:
            i = nc + j
            v = C * P[i]
            V[i] = v
            R[i] = v - Vhist[i]
            if want_jac:
                Jd[K.node_dpos[j]] += C
    # faces of the active set (its list is kept by the stepper: the boundary faces of
    # the set are left out, i.e. sealed). The face body is written out here on purpose:
    # numba's inline="always" of a helper taking K made it ~25x slower.
    fp = K.face_pos
    for kf in range(A.nf[0]):
        f = A.faces[kf]
        L = K.face_L[f]
        Rr = K.face_R[f]
        l = K.face_law[f]
        cl = K.face_cL[f]
        cr = K.face_cR[f]
        if l >= 0 and cl >= 0 and cr >= 0 and K.face_ctrl[f] < 0:
            # interior face of a channel: both sides are cells of its own law
            kd = K.law_k[l] / K.face_d[f]
            flux = kd / K.law_alpha[l] * (cJ[cl] - cJ[cr])
            R[L] += hc * flux
            R[Rr] -= hc * flux
            if want_jac:
                a = hc * kd * cG[cl]
                b = hc * kd * cG[cr]
                Jd[fp[f, 0]] += a
                Jd[fp[f, 1]] -= b
                Jd[fp[f, 2]] -= a
                Jd[fp[f, 3]] += b
            continue
        if l < 0:
            flux, dqL = edge_flux(K.face_kind[f], K.face_cond[f], P[L] - P[Rr],
                                  K.face_crack[f], K.face_band[f])
            dqR = -dqL
            dqc = 0.0
        else:
            kc = K.law_k[l]
            alpha = K.law_alpha[l]
            c = K.face_ctrl[f]
            pc = P[c] if c >= 0 else 0.0
            beta = K.face_beta[f]
            if cl >= 0:
                gL = cG[cl]
                jL = cJ[cl]
            else:
                r = law_at(K, l, P[L], pc, beta)
                gL = r[3]
                jL = r[4]
            if cr >= 0:
                gR = cG[cr]
                jR = cJ[cr]
            else:
                r = law_at(K, l, P[Rr], pc, beta)
                gR = r[3]
                jR = r[4]
            d = K.face_d[f]
            flux = kc / alpha * (jL - jR) / d
            dqL = kc * gL / d
            dqR = -kc * gR / d
            dqc = -(beta / alpha) * kc * (gL - gR) / d
        # (storage rows -- cells and chambers -- take hc, the others hn)
        hL = hc if L < nc or (L < n_p and K.node_C[L - nc] > 0.0) else hn
        hR = hc if Rr < nc or (Rr < n_p and K.node_C[Rr - nc] > 0.0) else hn
        if L < n_p:
            R[L] += hL * flux
        if Rr < n_p:
            R[Rr] -= hR * flux
        if ncl > 0 and K.face_clu[f] == 0:
            # a face leaving a floating cluster: into the cluster's net residual
            if nc <= L < n_p and K.node_clu[L - nc] >= 0:
                R[n_p + K.node_clu[L - nc]] += hL * flux
            if nc <= Rr < n_p and K.node_clu[Rr - nc] >= 0:
                R[n_p + K.node_clu[Rr - nc]] -= hR * flux
        if K.face_bL[f] >= 0:
            bflux[K.face_bL[f]] += flux
        if K.face_bR[f] >= 0:
            bflux[K.face_bR[f]] -= flux
        if want_jac and K.face_clu[f] == 0:
            # (a manifold inside a floating cluster is added by the linear solver)
            j = fp[f, 0]
            if j >= 0:
                Jd[j] += hL * dqL
            j = fp[f, 1]
            if j >= 0:
                Jd[j] += hL * dqR
            j = fp[f, 2]
            if j >= 0:
                Jd[j] -= hR * dqL
            j = fp[f, 3]
            if j >= 0:
                Jd[j] -= hR * dqR
            j = fp[f, 4]
            if j >= 0:
                Jd[j] += hL * dqc
            j = fp[f, 5]
            if j >= 0:
                Jd[j] -= hR * dqc
    for k in range(K.src_row.size):
        R[K.src_row[k]] -= hn * q[k]
        if ncl > 0 and K.src_row[k] >= nc and K.node_clu[K.src_row[k] - nc] >= 0:
            R[n_p + K.node_clu[K.src_row[k] - nc]] -= hn * q[k]
