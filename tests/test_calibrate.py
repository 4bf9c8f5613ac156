"""Calibration from flow-pressure curves: round trips with noise, standard errors that
match the scatter they claim, and the network form on a scene."""

import math

import numpy as np
import pytest

import peelnet as pn
from peelnet.gap import GapLaw

R, L, MU, A = 0.25e-3, 20e-3, 1e-3, 2.11e-12     # the paper's single channel, water
P = np.linspace(5e3, 50e3, 12)


def noisy(q, seed, rel=0.02):
    rng = np.random.default_rng(seed)
    return q * (1 + rel * rng.standard_normal(q.size))


def test_round_trip_compliance_with_noise():
    q = GapLaw(R, A, MU).steady_flux(P, 0 * P, L)
    fit = pn.fit_flow_curve(P, noisy(q, 1), L, R, MU)
    # 2% noise on 12 points: the standard error is ~0.1% of a; recovered within 4 of them
    assert abs(fit.compliance - A) < 4 * fit.compliance_err
    assert 2e-4 * A < fit.compliance_err < 5e-3 * A
    assert fit.prewet == 0.0 and fit.prewet_err == 0.0
    assert fit.rms == pytest.approx(0.02, rel=0.5)
    np.testing.assert_allclose(fit.flow(P), GapLaw(R, fit.compliance, MU).steady_flux(
        P, 0 * P, L), rtol=1e-12)


def test_exact_data_are_recovered_to_solver_precision():
    q = GapLaw(R, A, MU).steady_flux(P, 0 * P, L)
    fit = pn.fit_flow_curve(P, q, L, R, MU)
    assert fit.compliance == pytest.approx(A, rel=1e-9)


def test_round_trip_compliance_and_prewet_with_outlet_pressure():
    h0, p_out = 2e-6, 3e3
    p = np.linspace(4e3, 50e3, 15)
    q = GapLaw(R, A, MU, prewet=h0).steady_flux(p, np.full_like(p, p_out), L)
    fit = pn.fit_flow_curve(p, noisy(q, 7), L, R, MU, outlet_pressure=p_out, fit_prewet=True)
    assert abs(fit.compliance - A) < 4 * fit.compliance_err
    assert abs(fit.prewet - h0) < 4 * fit.prewet_err
    assert 0 < fit.prewet_err < 0.2 * h0
    assert fit.cov.shape == (2, 2)
    assert "prewet gap" in str(fit) and "mm^2/MPa" in str(fit)


def test_standard_error_matches_the_scatter_over_repeats():
    """Over 200 noise draws the recovered compliances scatter by what each fit's standard
    error says: their standard deviation agrees with the mean reported error within 15%
    (the sampling error of a standard deviation from 200 draws is 5%), and the 95%
    intervals ``a +- t(0.975, n - 1) se`` (Student: se comes from n - 1 = 11 degrees of
    freedom) cover the truth in 88-99% of the draws (binomial, 200 draws: 95% +- 3.1%,
    so that window is beyond 2 standard deviations on either side)."""
    from scipy.stats import t as student
    q = GapLaw(R, A, MU).steady_flux(P, 0 * P, L)
    fits = [pn.fit_flow_curve(P, noisy(q, s), L, R, MU) for s in range(200)]
    a = np.array([f.compliance for f in fits])
    se = np.array([f.compliance_err for f in fits])
    assert np.std(a, ddof=1) == pytest.approx(se.mean(), rel=0.15)
    cover = np.mean(np.abs(a - A) < student.ppf(0.975, P.size - 1) * se)
    assert 0.88 <= cover <= 0.99
    assert abs(a.mean() - A) < 4 * np.std(a) / math.sqrt(a.size)    # no bias


def test_standard_error_is_the_closed_form_of_the_thin_law():
    """Thin-gap law, no outlet pressure: log Q = 3 log a + const, so the Jacobian is 3/a
    exactly and the standard error is a s / (3 sqrt(n)), s the residual standard
    deviation on n - 1 degrees of freedom."""
    q = GapLaw(R, A, MU, thin=True).steady_flux(P, 0 * P, L)
    fit = pn.fit_flow_curve(P, noisy(q, 3), L, R, MU, law="thin")
    resid = np.log(fit.flow(P)) - np.log(noisy(q, 3))
    s = math.sqrt(resid @ resid / (P.size - 1))
    assert fit.compliance_err == pytest.approx(fit.compliance * s / (3 * math.sqrt(P.size)),
                                               rel=1e-5)
    # thin-gap data fitted with the full law: a biased (larger) compliance
    full = pn.fit_flow_curve(P, q, L, R, MU)
    assert full.compliance > fit.compliance * (1 + 10 * fit.compliance_err / fit.compliance)


def test_units_accepted():
    q = GapLaw(R, A, MU).steady_flux(P, 0 * P, L)
    fit = pn.fit_flow_curve([f"{p / 1e3} kPa" for p in P], [f"{x * 1e9} uL/s" for x in q],
                            "20 mm", "0.25 mm", "1 mPa*s")
    assert fit.compliance == pytest.approx(A, rel=1e-9)
    ureg = pn.units.ureg()
    fit = pn.fit_flow_curve(ureg.Quantity(P / 1e3, "kPa"), ureg.Quantity(q * 6e10, "uL/min"),
                            L, R, MU)
    assert fit.compliance == pytest.approx(A, rel=1e-9)


@pytest.mark.parametrize("kw, match", [
    (dict(pressure=P[:3], flow=np.ones(4)), "3 pressures but 4 flows"),
    (dict(pressure=P[:1], flow=np.ones(1)), "need at least 2"),
    (dict(pressure=P[:2], flow=np.ones(2), fit_prewet=True), "need at least 3"),
    (dict(pressure=[1e3, 2e4], flow=[1e-9, -1e-9]), r"flow\[1\] = -1e-09 m\^3/s must be > 0"),
    (dict(pressure=[1e3, 2e4], flow=[1e-9, 1e-9], outlet_pressure=5e3),
     r"pressure\[0\] = 1000 Pa must exceed the outlet pressure 5000 Pa"),
    (dict(pressure=[1e3, np.nan], flow=[1e-9, 1e-9]), "point 1 is not finite"),
    (dict(pressure=[1e3, 2e3], flow=[1e-9, 1e-9], law="paper"), "law must be"),
    (dict(pressure=["1 kPa", "2 mm"], flow=[1e-9, 1e-9]), r"pressure\[1\]: expected a pressure"),
])
def test_bad_input_named(kw, match):
    kw = dict(dict(length=L, radius=R, viscosity=MU), **kw)
    with pytest.raises(ValueError, match=match):
        pn.fit_flow_curve(**kw)


SCENE = """
[network]
viscosity = "1 mPa*s"
[defaults.channel]
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
[[inlet]]
name = "in"
pressure = "30 kPa"
[[outlet]]
name = "out"
[[junction]]
name = "j"
[[channel]]
name = "feed"
from = "in"
to = "j"
length = "10 mm"
[[channel]]
name = "a"
from = "j"
to = "out"
length = "20 mm"
[[channel]]
name = "b"
from = "j"
to = "out"
length = "30 mm"
compliance = "3 mm^2/MPa"
"""


def test_network_form_recovers_two_compliances(tmp_path):
    """A feed channel splitting in two with different compliances: the default
    compliance (feed, a) and b's own, from noisy inlet and branch flows at four inlet
    pressures."""
    from peelnet.scene import parse_scene

    path = tmp_path / "y.toml"
    path.write_text(SCENE)
    rng = np.random.default_rng(5)
    meas = []
    for p in (10e3, 20e3, 30e3, 40e3):
        sol = pn.steady(parse_scene(SCENE, overrides={"inlet.in.pressure": p}).network)
        flows = {"in": sol.flow("feed"), "a": sol.flow("a"), "b": sol.flow("b")}
        meas.append(({"inlet.in.pressure": p},
                     {k: v * (1 + 0.02 * rng.standard_normal()) for k, v in flows.items()}))
    fit = pn.fit_steady_flows(path, {"defaults.channel.compliance": "1.8 mm^2/MPa",
                                     "channel.b.compliance": 2.5e-12}, meas)
    truth = {"defaults.channel.compliance": 2.11e-12, "channel.b.compliance": 3e-12}
    for k, v in truth.items():
        assert abs(fit.values[k] - v) < 4 * fit.errors[k], (k, fit)
        assert 0 < fit.errors[k] < 0.05 * v
    assert fit.n == 12 and fit.rms == pytest.approx(0.02, rel=0.6)
    assert fit.flows[2]["in"] == pytest.approx(meas[2][1]["in"], rel=0.1)


def test_network_form_errors(tmp_path):
    path = tmp_path / "y.toml"
    path.write_text(SCENE)
    with pytest.raises(pn.NetworkError, match="'zz' is neither an edge nor a boundary"):
        pn.fit_steady_flows(path, {"defaults.channel.compliance": 2e-12},
                            {"zz": 1e-9, "a": 1e-9})
    with pytest.raises(ValueError, match="2 measured flows cannot give 2 parameters"):
        pn.fit_steady_flows(path, {"defaults.channel.compliance": 2e-12,
                                   "channel.b.compliance": 2e-12}, {"a": 1e-9, "b": 1e-9})
    with pytest.raises(ValueError, match="start value must be finite and nonzero"):
        pn.fit_steady_flows(path, {"channel.b.compliance": 0.0}, {"a": 1e-9, "b": 1e-9})
    with pytest.raises(ValueError, match="flow 'a' = 0.0: must be finite and nonzero"):
        pn.fit_steady_flows(path, {"channel.b.compliance": 1e-12}, {"a": 0.0, "b": 1e-9})
