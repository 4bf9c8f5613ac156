"""Steady states: exact Kirchhoff fluxes, the thin-gap limit, random networks."""

import math

import mpmath as mp
import numpy as np
import pytest

import peelnet as pn
from peelnet.errors import NetworkError

from netgen import random_network

R, A, MU, L = 0.25e-3, 2.11e-12, 1e-3, 20e-3


def single(p_in, law="full", contact_gap=None):
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=p_in)
    net.add_outlet("out")
    net.add_channel("c", "in", "out", length=L, radius=R, compliance=A, law=law,
                    contact_gap=contact_gap)
    return net


def kirchhoff_flux_mp(p_in):
    """(1/L) int_0^p K(p) dp by mpmath quadrature of the annulus formula (30 digits)."""
    mp.mp.dps = 30

    def K(p):
        u = A * p / (mp.pi * R * R)
        if u == 0:
            return mp.mpf(0)
        G = (1 + u) ** 2 - 1 - 2 * u ** 2 / mp.log1p(u)
        return mp.pi * R ** 4 * G / (8 * MU)

    return float(mp.quad(K, [0, p_in]) / L)


@pytest.mark.parametrize("p_in", [1e3, 1e4, 3e4, 1e5, 2e5])
def test_single_channel_exact_kirchhoff_flux(p_in):
    sol = pn.steady(single(p_in))
    assert sol.flow("c") == pytest.approx(kirchhoff_flux_mp(p_in), rel=1e-8)


@pytest.mark.parametrize("p_in", [1e3, 3e4, 2e5])
def test_channels_in_series_through_a_junction(p_in):
    """Same law in series: Phi(p_j) = Phi(p_in) L2 / (L1 + L2), q = Phi(p_in)/(L1 + L2)."""
    net = pn.Network(viscosity=MU)
    net.add_inlet("in", pressure=p_in)
    net.add_outlet("out")
    net.add_junction("j")
    net.add_channel("a", "in", "j", length=L, radius=R, compliance=A)
    net.add_channel("b", "j", "out", length=3 * L, radius=R, compliance=A)
    sol = pn.steady(net)
    law = net.law("a")
    phi_in = float(law.potential(p_in))
    assert sol.flow("a") == pytest.approx(phi_in / (4 * L), rel=1e-12)
    assert sol.flow("b") == pytest.approx(sol.flow("a"), rel=1e-12)
    assert float(law.potential(sol.pressure("j"))) == pytest.approx(0.75 * phi_in, rel=1e-12)


def test_tends_to_thin_gap_formula():
    """q / q_thin -> 1 as p -> 0, as 1 - (2/5) u_in (from K ~ p^3 (1 - u/2)); the full
    law is ~12% below the thin one at the paper's 30 kPa."""
    ps = np.array([30e3, 3e3, 300.0, 30.0, 3.0])
    # below ~10 Pa the default 1 nm contact floor is felt: shrink it for this limit
    ratios = np.array([pn.steady(single(p, contact_gap=1e-13)).flow("c") /
                       pn.thin_gap_flux(p, 0.0, L, R, A, MU) for p in ps])
    dev = 1 - ratios
    assert np.all(np.diff(dev) < 0)
    u_in = A * ps / (np.pi * R * R)
    np.testing.assert_allclose(dev[2:], 0.4 * u_in[2:], rtol=2e-2)
    assert 0.08 < dev[0] < 0.16
    q_thin_law = pn.steady(single(30.0, law="thin")).flow("c")
    assert q_thin_law == pytest.approx(pn.thin_gap_flux(30.0, 0.0, L, R, A, MU), rel=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_random_network_mass_balance(seed):
    """Every free node balances to 1e-12 of the flow through it (the solver reaches
    1e-13; nodes in dry dead ends carry ~1e-40 and are held to 1e-28 of the largest
    flow instead, a floor of 1e-16 relative)."""
    net = random_network(seed, n_channels=22, n_manifolds=5)
    sol = pn.steady(net)
    assert sol.residual < 1e-12
    qmax = max(abs(q) for q in sol.flows.values())
    for n in net.nodes:
        d = net.node(n)
        if d["control"] == "pressure":
            continue
        inflow = sum(sol.flow(e) for e in net.edges if net.ends(e)[1] == n)
        outflow = sum(sol.flow(e) for e in net.edges if net.ends(e)[0] == n)
        through = sum(abs(sol.flow(e)) for e in net.edges if n in net.ends(e))
        src = d["schedule"](0.0) if d["control"] == "flow" else 0.0
        assert abs(inflow - outflow + src) <= 1e-12 * max(through, 1e-16 * qmax)


@pytest.mark.parametrize("seed", range(3))
def test_converges_from_a_dry_guess(seed):
    net = random_network(seed)
    ref = pn.steady(net)
    dry = pn.steady(net, initial={n: 0.0 for n in net.nodes})
    for n in net.nodes:
        assert dry.pressure(n) == pytest.approx(ref.pressure(n), rel=1e-10, abs=1e-6)


def test_dead_end_dry_channel_and_flow_inlet():
    net = pn.Network()
    net.add_inlet("pump", flow=2e-10)
    net.add_outlet("out")
    net.add_junction("j")
    net.add_junction("dead")
    net.add_channel("feed", "pump", "j", length=L, radius=R, compliance=A)
    net.add_channel("drain", "j", "out", length=L, radius=R, compliance=A)
    net.add_channel("stub", "j", "dead", length=L, radius=R, compliance=A)
    sol = pn.steady(net)
    assert sol.flow("feed") == pytest.approx(2e-10, rel=1e-12)
    assert sol.flow("drain") == pytest.approx(2e-10, rel=1e-12)
    assert abs(sol.flow("stub")) < 1e-12 * 2e-10
    assert sol.pressure("dead") == pytest.approx(sol.pressure("j"), rel=1e-10)


def test_profiles_and_gap():
    sol = pn.steady(single(30e3))
    z = np.linspace(0, L, 11)
    p = sol.profile("c", z)
    assert p[0] == pytest.approx(30e3) and p[-1] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(p) < 0)
    phi = single(30e3).law("c").potential(p)
    np.testing.assert_allclose(phi, phi[0] * (1 - z / L), rtol=1e-10, atol=1e-12 * phi[0])
    h = sol.gap("c", z)
    assert h[0] == pytest.approx(single(1).law("c").gap(30e3), rel=1e-12)
    with pytest.raises(NetworkError, match="manifold"):
        net = pn.Network()
        net.add_inlet("i", pressure=1.0)
        net.add_outlet("o")
        net.add_manifold("m", "i", "o", length=1e-2, radius=1e-3)
        pn.steady(net).profile("m")


def test_thin_gap_flux_formula():
    """The paper's formula itself, from K = a^3 p^3/(48 pi^2 mu r^2)."""
    q = pn.thin_gap_flux(2.0, 1.0, L, R, A, MU)
    assert q == pytest.approx(A ** 3 * 15 / (192 * math.pi ** 2 * R ** 2 * MU * L))


def test_steady_only_never_loads_the_transient_machinery():
    """A steady-only script imports neither the stepper nor its kernels (a fresh process)."""
    import subprocess
    import sys

    code = ("import sys, peelnet as pn; net = pn.Network(); net.add_inlet('in', pressure=3e4); "
            "net.add_outlet('out'); net.add_channel('c', 'in', 'out', length=0.02, "
            "radius=2.5e-4, compliance=2.11e-12); pn.steady(net); "
            "print(' '.join(m for m in sys.modules if m.startswith('peelnet.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert "peelnet.steady_state" in out
    for mod in ("peelnet.stepper", "peelnet.transient", "peelnet.kernels", "peelnet.linalg"):
        assert mod not in out


def test_steady_of_a_large_lattice_at_the_default_tolerance():
    """A 71 x 71 lattice (9942 channels): refused at the default tol (1.9e-13 against
    1e-13) while an edge law was checked against the rounding of one of the two flow
    evaluations it compares; a 123 x 123 lattice at 1.4e-12. Both carry their own
    rounding now, and the node balances are at round-off."""
    from netgen import square_lattice

    net = square_lattice(71)
    sol = pn.steady(net)
    assert sol.residual <= 1e-13
    g = net.graph
    bal, mag = {}, {}
    for u, v, k in g.edges(keys=True):
        q = sol.flow(k)
        bal[u] = bal.get(u, 0.0) - q
        bal[v] = bal.get(v, 0.0) + q
        mag[u] = mag.get(u, 0.0) + abs(q)
        mag[v] = mag.get(v, 0.0) + abs(q)
    free = [n for n in net.nodes if g.nodes[n]["kind"] == "junction"]
    assert max(abs(bal[n]) / mag[n] for n in free) < 1e-14     # (measured 3e-16)
