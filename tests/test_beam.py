"""The soft actuator: beam element (static, modal, time integration), coupling, scenes."""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import curve_fit

import peelnet as pn
from peelnet.beam import Beam, fit_slope_per_pressure, serpentine

PAPER = dict(length=0.125, height=0.009, width=0.045, modulus=0.97e6, density=1120.0)


def paper_beam(zeta=0.0, elements=16):
    return Beam(**PAPER, damping_ratio=zeta, elements=elements)


def test_uniform_curvature_gives_closed_form_tip():
    """tip = kappa L^2 / 2; Hermite elements are nodally exact for static loads, so the
    only error is rounding, bounded by the condition number of the diagonally scaled
    stiffness (~1e7 at 40 elements) times the machine epsilon, 2.2e-9; measured 1e-11
    and, with another numpy/OpenBLAS build, 1.3e-10 (checked at 1, 3 and 40 elements)."""
    for ne in (1, 3, 40):
        b = paper_beam(elements=ne)
        u = b.static(b.curvature_load(lambda x: 2.0 + 0 * x))
        assert u[-2] == pytest.approx(2.0 * b.L**2 / 2, rel=2.2e-9)


def test_segment_kinks_give_discrete_sum_form():
    """tip = sum_j lambda p_j (L - x_j) for kinks anywhere (inside elements or on nodes)."""
    b = paper_beam(elements=10)
    x = np.array([0.003, 0.0125, 0.05, 0.0711, 0.125])      # 0.0125, 0.05: element nodes
    s = np.array([1e-2, 2e-2, -5e-3, 3e-2, 1e-2])
    u = b.static(b.kink_matrix(x) @ s)
    assert u[-2] == pytest.approx(np.sum(s * (b.L - x)), rel=1e-11)
    # slope at the tip is the sum of the kinks
    assert u[-1] == pytest.approx(s.sum(), rel=1e-11)
    # 26 uniform segments equal the uniform curvature lambda N p / L
    xs = (np.arange(26) + 0.5) * b.L / 26
    u26 = b.static(b.kink_matrix(xs) @ np.full(26, 1e-3))
    assert u26[-2] == pytest.approx(1e-3 * 26 / b.L * b.L**2 / 2, rel=1e-11)


def test_deflection_field_converges_with_beam_resolution():
    """kappa(x) = k (1 - x/L)^2 has w = k (L^2/12 (1 - x/L)^4 + L x / 3 - L^2 / 12): the
    Hermite field between nodes converges at order 4 (observed 3.9-4.0)."""
    k = 3.0
    errs = []
    for ne in (2, 4, 8, 16, 32):
        b = paper_beam(elements=ne)
        u = b.static(b.curvature_load(lambda x: k * (1 - x / b.L) ** 2))
        xs = np.linspace(0, b.L, 777)
        exact = k * (b.L**2 / 12 * (1 - xs / b.L) ** 4 + b.L * xs / 3 - b.L**2 / 12)
        errs.append(np.max(np.abs(b.field(u, xs) - exact)) / np.max(np.abs(exact)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.7), orders
    assert errs[-1] < 1e-6


def test_first_frequency_converges_to_clamped_free_value():
    """omega_1 -> 1.8751^2 sqrt(EI/(rho A L^4)) at order ~4 (measured 3.9, 4.0, 4.0)."""
    errs = [paper_beam(elements=ne).omega[0] / paper_beam().omega1_exact - 1
            for ne in (2, 4, 8, 16)]
    assert all(e > 0 for e in errs)                 # consistent mass: from above
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.5), orders
    assert errs[-1] < 2e-7


def _release(b, t):
    """Tip after releasing the beam, held still by a uniform load, at t = 0."""
    u0 = b.static(b.distributed_load(1.0))
    q = b.modes.T @ b.M @ u0
    qd = np.zeros_like(q)
    tips = [u0[-2]]
    z = np.zeros_like(q)
    for k in range(1, t.size):
        q, qd = b.advance(q, qd, z, z, t[k] - t[k - 1])
        tips.append(b.dofs(q)[-2])
    return np.array(tips)


def test_free_vibration_has_the_first_natural_frequency():
    b = paper_beam(elements=16)
    t = np.linspace(0, 4, 4001)
    tip = _release(b, t)
    (A, w, c), _ = curve_fit(lambda t, A, w, c: A * np.cos(w * t) + c, t, tip,
                             p0=[tip[0], 1.01 * b.omega[0], 0.0])
    assert w == pytest.approx(b.omega1_exact, rel=2e-6)
    assert A == pytest.approx(tip[0], rel=0.05)      # mode 1 carries ~97% of a uniform load


def test_damped_response_decays_at_zeta_omega1():
    zeta = 0.05
    b = paper_beam(zeta, elements=16)
    t = np.linspace(0, 3, 3001)
    tip = _release(b, t)
    f = lambda t, A, s, w, ph: A * np.exp(-s * t) * np.cos(w * t + ph)  # noqa: E731
    (A, s, w, ph), _ = curve_fit(f, t, tip, p0=[tip[0], 1.0, b.omega[0], 0.0])
    assert s == pytest.approx(zeta * b.omega1_exact, rel=1e-3)
    assert w == pytest.approx(b.omega1_exact * math.sqrt(1 - zeta**2), rel=1e-4)


@pytest.mark.parametrize("zeta", [0.0, 0.3, 1.46])
def test_modal_update_matches_an_independent_ode_solve(zeta):
    """The exact first-order-hold update equals Radau (rtol 1e-11) on M u'' + C u' + K u = F
    with F ramping linearly: independent of step size (one step or 50)."""
    b = paper_beam(zeta, elements=6)
    F1 = b.distributed_load(2.0)
    T = 0.3
    n = b.K.shape[0]
    Minv = np.linalg.inv(b.M)
    c = b.c_over_m

    def rhs(t, y):
        u, v = y[:n], y[n:]
        return np.r_[v, Minv @ (F1 * t / T - b.K @ u) - c * v]

    ref = solve_ivp(rhs, (0, T), np.zeros(2 * n), method="Radau", rtol=1e-11, atol=1e-16)
    u_ref = ref.y[:n, -1]
    f1 = b.modal(F1)
    for steps in (1, 50):
        q = np.zeros(n)
        qd = np.zeros(n)
        for k in range(steps):
            q, qd = b.advance(q, qd, f1 * k / steps, f1 * (k + 1) / steps, T / steps)
        assert b.dofs(q)[-2] == pytest.approx(u_ref[-2], rel=1e-7)


def _actuator(p0, segments=4, total=0.2, prewet=0.0, lam=None, offset=2.5e-3, schedule=None):
    net = pn.Network(viscosity=1e-3)
    net.add_inlet("in", pressure=schedule if schedule is not None else p0)
    segs = serpentine(net, "k", "in", segments=segments, total_length=total, radius=1e-3,
                      segment_length=0.8 * total / segments,
                      compliance=9.7e-12, beam_length=0.125, prewet=prewet)
    net.add_beam("beam", **PAPER, damping_ratio=1.46, slope_per_pressure=lam, offset=offset,
                 segments=segs, elements=12)
    return net, segs


def test_serpentine_builder_geometry():
    net, segs = _actuator(1e4, segments=26, total=1.35)
    seg_len = [net.edge(e)["length"] for e, _ in segs]
    total = sum(net.edge(e)["length"] for e in net.channels)
    assert len(segs) == 26 and len(net.channels) == 51
    assert total == pytest.approx(1.35, rel=1e-12)
    np.testing.assert_allclose(np.diff([x for _, x in segs]), 0.125 / 26, rtol=1e-12)
    assert len(set(np.round(seg_len, 15))) == 1


def test_steady_prepressurised_actuator_sits_at_the_static_tip():
    """From the steady state (uniform pressure in the sealed core) the beam starts at rest
    at the static deflection and stays there."""
    p0 = 2e4
    net, segs = _actuator(p0)
    res = pn.simulate(net, 0.5, cells=8, initial="steady", save_at=np.linspace(0, 0.5, 6),
                      beam_samples=20)
    lam = 9.7e-12 / (math.pi * 1e-3 * 2.5e-3)
    expect = sum(lam * p0 * (0.125 - x) for _, x in segs)
    np.testing.assert_allclose(res.tip(), expect, rtol=1e-9)
    t, x, w = res.deflection("beam")
    assert w.shape == (t.size, x.size) and x[0] == 0 and x[-1] == pytest.approx(0.125)
    np.testing.assert_allclose(w[:, -1], res.tip())


def test_dry_fill_bends_the_beam_toward_the_static_tip():
    p0 = 3e4
    net, segs = _actuator(p0, segments=3, total=0.12)
    rtol = 1e-4
    res = pn.simulate(net, 60.0, cells=8, save_at=np.linspace(0, 60, 31), beam_samples=300,
                      rtol=rtol)
    tip = res.tip()
    lam = 9.7e-12 / (math.pi * 1e-3 * 2.5e-3)
    static = sum(lam * p0 * (0.125 - x) for _, x in segs)
    assert tip[0] == 0.0
    # overdamped beam, rising pressure: the tip rises and settles at the static tip, up
    # to the integration error. Measured at rtol 1e-4 / 1e-5 / 1e-6: dips of 1.2e-5 /
    # 1.3e-6 / 1.4e-7 of the static tip (0.12 rtol) and a final excess of 1.8e-8 /
    # 7.9e-9 / -1.5e-10; bounds 0.5 rtol and 1e-3 rtol
    assert np.all(np.diff(tip) > -0.5 * rtol * static)
    assert tip[-1] < static * (1 + 1e-3 * rtol)
    assert tip[-1] > 0.9 * static
    # halving the beam sampling changes the tip by far less than its size
    res2 = pn.simulate(net, 60.0, cells=8, save_at=np.linspace(0, 60, 31), beam_samples=150)
    assert np.max(np.abs(res2.tip() - tip)) < 1e-3 * static


def test_prepressurised_actuator_responds_faster_than_dry():
    from peelnet.plot import half_rise_time

    def half_time(res):
        return half_rise_time(res.t, res.tip())

    save = np.linspace(0, 40, 201)
    dry, _ = _actuator(2e4, segments=3, total=0.12)
    pre, _ = _actuator(None, segments=3, total=0.12,
                       schedule=pn.Step(1e-3, 4e4, initial=2e4))
    t_dry = half_time(pn.simulate(dry, 40.0, cells=8, save_at=save, beam_samples=200))
    t_pre = half_time(pn.simulate(pre, 40.0, cells=8, save_at=save, beam_samples=200,
                                  initial="steady"))
    assert t_pre < 0.5 * t_dry


def test_beam_results_survive_save_and_load(tmp_path):
    net, _ = _actuator(2e4, segments=2, total=0.08)
    res = pn.simulate(net, 1.0, cells=6, save_at=np.linspace(0, 1, 5), beam_samples=10,
                      out=tmp_path / "a.h5")
    back = pn.load(tmp_path / "a.h5")
    np.testing.assert_array_equal(back.tip(), res.tip())
    np.testing.assert_array_equal(back.deflection()[2], res.deflection()[2])
    with pytest.raises(pn.NetworkError, match="unknown beam 'bean'.*'beam'"):
        res.tip("bean")


def test_fit_slope_per_pressure_round_trip():
    lam = 1.3e-6
    net, segs = _actuator(1e4, lam=lam)
    S = sum(0.125 - x for _, x in segs)
    p = np.linspace(1e4, 1e5, 8)
    rng = np.random.default_rng(1)
    tips = lam * p * S * (1 + 0.01 * rng.standard_normal(p.size))
    fit, se = fit_slope_per_pressure(p, tips, net, "beam")
    assert abs(fit - lam) < 4 * se and se < 0.01 * lam


@pytest.mark.parametrize("kw, msg", [
    (dict(segments=[("nope", 0.01)]), r"beam 'b'.segments\[0\]: unknown edge 'nope'"),
    (dict(segments=[("m", 0.01)]), r"edge 'm' is a manifold, not a peeling channel"),
    (dict(segments=[("c", 0.2)]), r"segments\[0\].x: must lie on the beam"),
    (dict(modulus=-1.0), r"beam 'b'.modulus: must be > 0"),
    (dict(offset=None), r"give slope_per_pressure .* or the channel offset"),
    (dict(damping_ratio=-0.1), r"damping_ratio: must be >= 0"),
    (dict(length="20 kPa"), r"beam 'b'.length: expected a length"),
    (dict(elements=0), r"elements: must be a positive integer"),
])
def test_bad_beams_are_named(kw, msg):
    net = pn.Network()
    net.add_inlet("in", pressure=1e4)
    net.add_outlet("out")
    net.add_channel("c", "in", "out", length=0.02, radius=1e-3, compliance=1e-11)
    net.add_manifold("m", "in", "out", length=0.01, radius=1e-3)
    args = dict(PAPER, offset=2e-3, segments=[("c", 0.01)])
    args.update(kw)
    with pytest.raises(pn.NetworkError, match=msg):
        net.add_beam("b", **args)


def test_actuator_scenes_load_with_the_paper_values():
    for name in ("soft_actuator", "soft_actuator_prepressurised"):
        sc = pn.load_scene(f"networks/{name}.toml")
        net = sc.network
        b = net.beams["beam"]
        assert (b["length"], b["height"], b["width"]) == pytest.approx((0.125, 0.009, 0.045))
        assert b["modulus"] == pytest.approx(0.97e6) and b["damping_ratio"] == 1.46
        assert len(b["segments"]) == 26
        total = sum(net.edge(e)["length"] for e in net.channels)
        assert total == pytest.approx(1.35)
        assert net.viscosity == pytest.approx(10.8e-3)


def test_scene_round_trip_keeps_the_beam(tmp_path):
    sc = pn.load_scene("networks/soft_actuator.toml")
    pn.save_scene(sc.network, tmp_path / "a.toml", run=sc.run, output=sc.output)
    back = pn.load_scene(tmp_path / "a.toml").network
    assert back.beams == sc.network.beams
    assert back.channels == sc.network.channels


def test_bad_serpentine_in_a_scene_names_the_key(tmp_path):
    text = Path("networks/soft_actuator.toml").read_text().replace('inlet = "in"', 'inlet = "inn"')
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(pn.SceneError, match=r"beam 'beam'.serpentine.inlet: unknown node 'inn'"):
        pn.load_scene(p)


def test_large_deflection_warns_naming_the_beam():
    """The geometric slope estimate at 1 bar bends the beam far beyond 0.1 L: a
    ModelRangeWarning names the beam, its largest deflection and the limit."""
    net, segs = _actuator(1e5, segments=3, total=0.12)
    lam = 9.7e-12 / (math.pi * 1e-3 * 2.5e-3)
    static = sum(lam * 1e5 * (0.125 - x) for _, x in segs)
    assert static > 0.1 * 0.125                        # the case is out of range
    with pytest.warns(pn.ModelRangeWarning, match=r"beam 'beam': deflection .* of its "
                      r"length 125 mm, beyond the small-deflection range .*0\.1 L"):
        res = pn.simulate(net, 0.2, cells=6, initial="steady", beam_samples=10)
    assert np.max(np.abs(res.deflection()[2])) > 0.1 * 0.125


def test_deflection_within_range_does_not_warn():
    import warnings

    from peelnet.beam import check_deflection_range

    net, segs = _actuator(1e4, segments=3, total=0.12)   # 1/10 of the pressure above
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = pn.simulate(net, 0.2, cells=6, initial="steady", beam_samples=10)
    tip = float(np.max(np.abs(res.tip())))
    assert 0.01 * 0.125 < tip < 0.1 * 0.125
    # the limit is a parameter: the same result is out of a tighter range
    with pytest.warns(pn.ModelRangeWarning):
        assert check_deflection_range(res, limit=0.5 * tip / 0.125) == ["beam"]


def test_shipped_actuator_scenes_stay_in_the_small_deflection_range():
    """The static tip at each scene's final inlet pressure (uniform pressure in the
    sealed core: the steady state at t_end) is within 0.1 L, computed with the finite
    element beam (independent of the closed-form sum)."""
    from peelnet.beam import SMALL_DEFLECTION, beam_model

    for name in ("soft_actuator", "soft_actuator_prepressurised"):
        sc = pn.load_scene(f"networks/{name}.toml")
        net = sc.network
        sol = pn.steady(net, t=sc.run["t_end"])
        beam, lam = beam_model(net, "beam")
        segs = net.beams["beam"]["segments"]
        p = np.array([sol.pressure(net.ends(e)[0]) for e, _ in segs])
        assert np.all(p > 0.9e5 if "pre" in name else p > 0.45e5)
        F = beam.kink_matrix([x for _, x in segs]) @ (lam * p)
        tip = beam.static(F)[-2]
        assert 0.02 * beam.L < tip < SMALL_DEFLECTION * beam.L, (name, tip)
