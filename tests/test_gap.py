"""The annular-gap law against high-precision mpmath, and its kernels against their twins."""

import math

import mpmath as mp
import numpy as np
import pytest

from peelnet import gap
from peelnet._gapcoef import U_BIG, U_SERIES, generate
import peelnet._gapcoef as coef


def G_mp(u):
    u = mp.mpf(u)
    return (1 + u) ** 2 - 1 - 2 * u ** 2 / mp.log1p(u)


def I_mp(u):
    # the exponential-integral closed form; 130 digits survive its two cancellations
    u = mp.mpf(u)
    t = mp.log1p(u)
    e = mp.ei(3 * t) - 2 * mp.ei(2 * t) + mp.ei(t) - mp.log(mp.mpf(3) / 4)
    return u ** 2 + u ** 3 / 3 - 2 * e


@pytest.fixture(scope="module")
def grid():
    mp.mp.dps = 130
    u = np.concatenate([np.logspace(-12, 1, 261),
                        [U_SERIES * (1 - 1e-12), U_SERIES, U_SERIES * (1 + 1e-12),
                         U_BIG * (1 - 1e-12), U_BIG, U_BIG * (1 + 1e-12), 30.0, 300.0]])
    return u, np.array([float(G_mp(x)) for x in u]), np.array([float(I_mp(x)) for x in u])


def test_G_and_I_match_mpmath_to_1e12(grid):
    """Spec: 1e-12 relative for 1e-12 <= u <= 10 (we also cover up to 300)."""
    u, Ge, Ie = grid
    assert np.max(np.abs(gap.G_u(u) / Ge - 1)) < 1e-12
    assert np.max(np.abs(gap.I_u(u) / Ie - 1)) < 1e-12


def test_numpy_twins_match_mpmath(grid):
    u, Ge, Ie = grid
    assert np.max(np.abs(gap.G_ref(u) / Ge - 1)) < 1e-12
    assert np.max(np.abs(gap.I_ref(u) / Ie - 1)) < 1e-12


def test_naive_formula_would_fail():
    """The formula as written loses every digit near u = 0 (why the series exists)."""
    u = 1e-7
    naive = (1 + u) ** 2 - 1 - 2 * u ** 2 / math.log(1 + u)
    mp.mp.dps = 50
    exact = float(G_mp(u))
    assert abs(naive / exact - 1) > 1e-3
    assert abs(gap.G_u(u) / exact - 1) < 1e-13


@pytest.mark.parametrize("u0", [U_SERIES, U_BIG])
def test_continuous_across_thresholds(u0):
    below, above = np.nextafter(u0, 0), u0
    for f in (gap.G_u, gap.I_u):
        a, b = f(np.array([below, above]))
        assert abs(b / a - 1) < 1e-13


def test_G_leading_order():
    u = np.array([1e-10, 1e-6, 1e-3])
    np.testing.assert_allclose(gap.G_u(u) / (u ** 3 / 6), 1 - u / 2, rtol=1e-5)


def test_public_G_of_s():
    s = np.array([1.0 + 1e-8, 1.5, 4.0])
    mp.mp.dps = 50
    np.testing.assert_allclose(gap.G(s), [float(G_mp(x - 1)) for x in s], rtol=1e-13)


def test_coefficients_regenerate():
    """The stored series coefficients are what the generator computes."""
    new = generate()
    for k, v in new.items():
        np.testing.assert_allclose(getattr(coef, k), v, rtol=1e-15, atol=0)


def _law(**kw):
    return gap.GapLaw(radius=0.25e-3, compliance=2.11e-12, viscosity=1e-3, **kw)


@pytest.mark.parametrize("thin", [False, True])
@pytest.mark.parametrize("prewet", [0.0, 2e-6])
def test_law_kernel_matches_twin(thin, prewet):
    law = _law(prewet=prewet, thin=thin)
    rng = np.random.default_rng(1)
    p = np.concatenate([rng.uniform(-5e4, 3e5, 500), [0.0, -1e9, 1e-300]])
    pc = rng.uniform(0, 5e4, p.size)
    beta = 0.7 * law.alpha
    out = law._eval(p, pc, beta)
    ref = gap.law_eval_ref(p, pc, law.U0, law.alpha, beta, law.Uc, thin)
    # both sides are within 1e-12 of mpmath (tests above); the twin's Ei closed form
    # loses ~100 eps just above u = U_SERIES, so compare at the spec's 1e-12
    for a, b in zip(out, (ref[0], ref[1], ref[3], ref[4])):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)


def test_area_positive_and_increasing():
    law = _law()
    p = np.linspace(-1e7, 1e5, 20001)
    A = law.area(p)
    assert np.all(A > 0)
    assert np.all(np.diff(A) > 0)
    # exact linear law above contact
    wet = p > 10.0
    np.testing.assert_allclose(A[wet], law.A0 + law.compliance * p[wet], rtol=1e-14)


def test_potential_derivative_is_conductance():
    """dPhi/dp = K everywhere, floor region and thin law included (4th-order FD)."""
    for law in (_law(), _law(thin=True), _law(prewet=1e-6)):
        p = np.concatenate([np.linspace(-2e3, 2e5, 401), [-1e5, 0.0]])
        h = 1e-3 * np.maximum(np.abs(p), 10.0)
        phi = law.potential
        fd = (-phi(p + 2 * h) + 8 * phi(p + h) - 8 * phi(p - h) + phi(p - 2 * h)) / (12 * h)
        K = law.conductance(p)
        np.testing.assert_allclose(fd, K, rtol=1e-7, atol=1e-9 * K.max())


def test_thin_gap_limit_of_conductance():
    """K -> a^3 p^3 / (48 pi^2 mu r^2) as p -> 0, with the next terms 1 - u/2 + 19u^2/60 (Gregory)."""
    law = _law()
    p = np.array([1.0, 10.0, 100.0, 1000.0])
    a, r, mu = 2.11e-12, 0.25e-3, 1e-3
    thin = a ** 3 * p ** 3 / (48 * math.pi ** 2 * mu * r ** 2)
    u = a * p / (math.pi * r ** 2)
    ratio = law.conductance(p) / thin
    np.testing.assert_allclose(ratio, 1 - u / 2 + 19 * u ** 2 / 60, rtol=1e-6)
    assert np.all(np.diff(np.abs(ratio - 1)) > 0)


def test_inverse_potential_round_trip():
    law = _law()
    p = np.array([-500.0, 0.0, 1.0, 1e3, 3e4, 2e5])
    np.testing.assert_allclose(law.inverse_potential(law.potential(p)), p, rtol=1e-12,
                               atol=1e-9)


def test_gap_from_area_round_trip():
    h = np.array([1e-12, 1e-6, 1e-4, 0.25e-3])
    np.testing.assert_allclose(gap.gap_from_area(gap.area_from_gap(h, 0.25e-3), 0.25e-3), h,
                               rtol=1e-13)


def test_contact_gap_too_large_is_rejected():
    with pytest.raises(ValueError, match="contact gap"):
        _law(contact_gap=1e-4)
