"""Modified Newton: the contraction rate of a kept iteration matrix.

A matrix factored at ``h_b,J`` and used at ``h_b`` (``r = h_b / h_b,J``), with the
correction scaled by ``2 / (1 + r)`` (as CVODE and IDA do), multiplies the error of the
linearised step by ``1 - 2 (1 + h_b mu) / ((1 + r) (1 + h_b,J mu))`` for each
generalised eigenvalue ``mu >= 0`` of ``(-dF/dy, dV/dy)``: between ``(1 - r)/(1 + r)``
(storage-dominated) and ``(r - 1)/(r + 1)`` (flux-dominated), so the observed
contraction is at most ``|r - 1| / (r + 1)`` plus the nonlinear part, which a fresh
matrix (``r = 1``) shows alone.
"""

import numpy as np
import pytest

import peelnet as pn
from peelnet import stepper as S
from peelnet.discretise import discretise
from peelnet.transient import Options, Stepper


@pytest.fixture(scope="module")
def mid_fill():
    net = pn.Network(viscosity=1e-3, contact_gap=1e-13)
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=0.05, radius=0.25e-3, compliance=2.11e-12)
    sysm = discretise(net, 32)
    stp = Stepper(sysm, Options(), 30e3, 0.1)
    stp.init(np.zeros(sysm.n_p))
    stp.advance_to(0.05)
    return stp


def _increments(stp, hb, hb_jac, n_it):
    """Weighted increments of the first ``n_it`` Newton iterations of the step
    ``V(y) - V_now - h_b F(y) = 0`` from the current state, with the matrix factored at
    ``hb_jac`` (at the start state) and kept."""
    W, K = stp.work, stp.system.kern
    n_p = stp.system.n_p
    y0 = stp.y.copy()
    fo, io = stp.fo.copy(), stp.io.copy()
    fo[S.FO.KAPPA] = 0.0                 # never converged: run the iterations asked for
    st, ist, cnt = stp.st.copy(), stp.ist.copy(), stp.cnt.copy()
    W.P[:] = stp.pressures_ext(y0, stp.t)
    W.Vhist[:] = stp.volumes
    S._set_active(K, stp.act, W.P, io, ist)
    S._set_scale(K, W, y0, stp.volumes, st[S.ST.ATOL_EFF], fo[S.FO.RTOL], n_p, False)
    # the matrix at hb_jac (one iteration from y0)
    W.y[:] = y0
    io[S.IO.MAXIT] = 1
    S._newton(K, stp.plan, stp.lin, stp.act, W, fo, io, st, ist, cnt, hb_jac, hb_jac, n_p,
              True, False, 1.0)
    out = []
    for m in range(1, n_it + 1):
        W.y[:] = y0
        io[S.IO.MAXIT] = m
        st[S.ST.CRATE] = 0.0
        code = S._newton(K, stp.plan, stp.lin, stp.act, W, fo, io, st, ist, cnt, hb, hb,
                         n_p, False, False, 1.0)
        assert code in (0, 4)
        out.append(float(st[S.ST.LAST_DX]))
    return np.array(out)


@pytest.mark.parametrize("r", [1.0, 1.3, 0.7])
def test_kept_matrix_contracts_at_the_linear_rate(mid_fill, r):
    hb = 2e-3
    d = _increments(mid_fill, hb, hb / r, 4)
    rates = d[1:] / d[:-1]
    bound = abs(r - 1.0) / (r + 1.0)
    assert d[0] > 0
    # the linear rate, plus the nonlinear part that a fresh matrix shows alone (below
    # 0.05 here: the matrix is from the start state, the iterate moves away from it)
    assert np.all(rates <= bound + 0.05), (r, rates, bound)
    if r != 1.0:
        # and it is the linear rate that shows: not much faster than the bound either
        assert rates.max() >= 0.5 * bound, (r, rates, bound)


def test_rate_grows_with_the_step_ratio(mid_fill):
    """The further h_b is from the matrix's h_b,J, the slower the iteration: the
    measured rates are ordered as the linear bound |r - 1| / (r + 1) orders them."""
    hb = 2e-3
    worst = [(_increments(mid_fill, hb, hb / r, 4)[1:] /
              _increments(mid_fill, hb, hb / r, 4)[:-1]).max() for r in (1.0, 1.15, 1.5, 2.0)]
    assert np.all(np.diff(worst) > 0), worst
