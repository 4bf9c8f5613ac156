"""Pictures: no pyplot state, units that suit the data, a flow plot not flattened by the
singular start, front fits from each channel's own start, deterministic legends, a
pressure figure, labelled network pictures with a legend and a scale bar."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from peelnet import plot

ROOT = Path(__file__).resolve().parent.parent
CH = dict(radius=0.25e-3, compliance=2.11e-12)


@pytest.fixture(scope="module")
def fill():
    """Two dry channels from one inlet at 30 kPa, positioned (metres): c1 (5 mm) to an
    outlet, c2 (3 mm) to a sealed end."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3, pos=(0.0, 0.0))
    net.add_outlet("out", pos=(5e-3, 0.0))
    net.add_junction("j", pos=(0.0, 3e-3))
    net.add_channel("c1", "in", "out", length=5e-3, **CH)
    net.add_channel("c2", "in", "j", length=3e-3, **CH)
    return pn.simulate(net, 0.02, cells=16)


@pytest.fixture(scope="module")
def valved():
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("ctl", pressure=pn.Piecewise([0.0, 0.2, 0.4], [0.0, 3e5, 0.0]))
    net.add_inlet("pump", flow=1e-10)
    net.add_junction("tee")
    net.add_channel("c", "in", "tee", length=20e-3, **CH)
    net.add_channel("d", "pump", "tee", length=5e-3, **CH)
    net.add_manifold("m", "tee", "out", length=5e-3, radius=1e-3)
    net.add_valve("v", channel="c", span=(0.4, 0.6), control="ctl", coupling=0.3)
    return pn.simulate(net, 0.5, cells=16, initial="steady")


def test_library_uses_no_pyplot(tmp_path):
    """make_all in a fresh process: pyplot never imported, the backend left alone."""
    code = f"""
import sys, matplotlib
# the raw setting (get_backend() would resolve it, importing pyplot)
before = dict.__getitem__(matplotlib.rcParams, "backend")
import peelnet as pn
from peelnet.plot import make_all
net = pn.Network()
net.add_inlet("in", pressure=3e4)
net.add_junction("end")
net.add_channel("c", "in", "end", length=5e-3, radius=2.5e-4, compliance=2.11e-12)
res = pn.simulate(net, 0.005, cells=8, save_at=[0.001, 0.002, 0.003])
files = make_all(res, r"{tmp_path}")
assert len(files) >= 6, files
print("matplotlib.pyplot" in sys.modules,
      dict.__getitem__(matplotlib.rcParams, "backend") == before)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True"]
    src = (ROOT / "peelnet" / "plot.py").read_text()
    assert "matplotlib.use(" not in src and "import matplotlib.pyplot" not in src


def test_boundary_flows_not_flattened_by_the_singular_start(fill):
    fig = plot.plot_boundary_flows(fill, None)
    ax = fig.axes[0]
    q = fill.boundary_flow("in")
    assert q[0] > 3 * q[1:].max()              # the singular first sample (5x here)
    assert "uL/s" in ax.get_ylabel() or "nL/s" in ax.get_ylabel()
    mult, _ = pn.units.axis_unit(q[1:], "m^3/s")
    lo, hi = ax.get_ylim()
    assert hi < q[0] * mult                             # t = 0 value off scale ...
    assert hi >= q[1:].max() * mult and lo <= min(q[1:].min() * mult, 0.0)   # ... not the rest
    assert "off scale at t = 0" in ax.get_title()


def test_front_fit_recovers_a_late_start():
    c, t0 = 0.05, 0.03
    t = np.linspace(0, 0.1, 41)
    f = np.where(t > t0, c * np.sqrt(np.maximum(t - t0, 0)), 0.0)
    cf, tf = plot.front_fit(t, f, length=1.0)
    assert cf == pytest.approx(c, rel=1e-12) and tf == pytest.approx(t0, rel=1e-10)
    assert all(math.isnan(v) for v in plot.front_fit(t[:3], f[:3], 1.0))


def test_fronts_fit_each_channel_and_mark_the_arrivals(fill):
    fig = plot.plot_fronts(fill, None)
    ax = fig.axes[0]
    labels = [line.get_label() for line in ax.lines]
    assert "c1" in labels and "c2" in labels
    assert sum("sqrt(t -" in lab for lab in labels) == 2
    crosses = [line for line in ax.lines if line.get_marker() == "x"]
    times = sorted(float(x) for line in crosses for x in line.get_xdata())
    expect = sorted(e.time for e in fill.events.where(kind="front_reached"))
    assert len(expect) == 2 and times == pytest.approx(expect)
    # each fitted curve ends at its arrival: t0 + (L / c)^2 within 2% of the event time
    for ch in ("c1", "c2"):
        L = fill.meta["channels"][ch]["length"]
        c, t0 = plot.front_fit(fill.t, fill.front(ch), L)
        t_ev = fill.events.where(kind="front_reached").where(element="out" if ch == "c1"
                                                             else "j")[0].time
        assert t0 + (L / c) ** 2 == pytest.approx(t_ev, rel=0.02), ch


def test_fronts_message_when_saves_miss_the_front(tmp_path):
    """Saves too coarse to see a front inside the channel, but the arrival is an event:
    the plot shows the arrival and says why there is no fit."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_junction("end")
    net.add_channel("c", "in", "end", length=2e-3, **CH)
    res = pn.simulate(net, 0.01, cells=8, save_at=[0.01])
    assert len(res.events) == 1
    fig = plot.plot_fronts(res, None)
    ax = fig.axes[0]
    assert "no fit for c: seen at fewer than two saves (save more often" in ax.get_title()
    assert [line.get_marker() for line in ax.lines].count("x") == 1


def test_pick_is_deterministic_and_keeps_the_roots():
    items = [f"c{i}" for i in range(20)]
    assert plot.pick(items, 4) == ["c0", "c6", "c13", "c19"]
    got = plot.pick(items, 4, first=["c7"])
    assert "c7" in got and len(got) == 4 and got == sorted(got, key=items.index)
    assert plot.pick(items[:3], 4) == items[:3]


def test_profiles_legend_keeps_the_root_channel():
    """A tree whose inlet channel is listed last: the legend still shows it."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("o")
    names = []
    for i in range(6):
        net.add_junction(f"j{i}")
        net.add_channel(f"leaf{i}", f"j{i}", "o", length=2e-3, **CH)
        names.append(f"leaf{i}")
    for i in range(5):
        net.add_manifold(f"m{i}", f"j{i}", f"j{i + 1}", length=1e-3, radius=1e-3)
    net.add_channel("root", "in", "j0", length=2e-3, **CH)
    res = pn.simulate(net, 1e-3, cells=8, initial="steady", save_at=[5e-4])
    fig = plot.plot_profiles(res, None)
    assert "root" in [ax.get_title() for ax in fig.axes]


def test_pressure_figure_has_inlets_and_junctions(valved):
    fig = plot.plot_pressures(valved, None)
    ax = fig.axes[0]
    labels = [line.get_label() for line in ax.lines]
    assert {"in (inlet)", "ctl (inlet)", "pump (inlet)", "tee (junction)"} <= set(labels)
    assert ax.get_ylabel() == "pressure (kPa)"          # control pressure up to 300 kPa
    np.testing.assert_allclose(ax.lines[labels.index("ctl (inlet)")].get_ydata(),
                               valved.node_pressure("ctl") / 1e3)


def test_network_picture_labels_legend_and_scale_bar(fill, valved):
    from matplotlib.offsetbox import AnchoredOffsetbox

    fig = plot.plot_network(fill, None)
    ax = fig.axes[-1] if fig.axes[-1].get_legend() else fig.axes[0]
    ax = next(a for a in fig.axes if a.get_legend() is not None)
    assert {"in", "out", "j"} <= {t.get_text() for t in ax.texts}
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["pressure inlet", "outlet", "sealed end"]
    bars = [a for a in ax.artists if isinstance(a, AnchoredOffsetbox)]
    assert len(bars) == 1                               # positions in metres: a scale bar
    fig = plot.plot_network(valved, None)
    ax = next(a for a in fig.axes if a.get_legend() is not None)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "pressure inlet" in legend and "flow inlet (pump)" in legend
    assert any(t.startswith("valve") for t in legend)
    # valves and inlets are drawn differently
    assert plot.VALVE_STYLE["marker"] != plot.NODE_STYLE["pressure inlet"][1]
    assert not [a for a in ax.artists if isinstance(a, AnchoredOffsetbox)]   # no positions


def test_valve_plot_flows_in_the_inputs_unit(valved):
    fig = plot.plot_valves(valved, None)
    assert fig.axes[0].get_ylabel().endswith("L/s)")
    assert "min" not in fig.axes[0].get_ylabel()


def test_make_all_writes_the_pressure_figure_and_gif(fill, tmp_path):
    files = plot.make_all(fill, tmp_path)
    names = {Path(f).name for f in files}
    assert {"pressures.png", "network.png", "network.gif", "fronts.png",
            "boundary_flows.png", "profiles.png"} <= names
    from PIL import Image

    with Image.open(tmp_path / "network.gif") as im:
        assert im.n_frames == min(40, fill.t.size)


def test_animation_frames_are_equally_spaced_in_time():
    """Frames are the saved rows nearest equally spaced times, so unevenly saved times
    (every step, a geometric grid) do not bunch the animation near the start; on an
    even grid they are the evenly spaced rows."""
    from peelnet.plot import _frame_rows

    even = np.linspace(0.0, 1.0, 101)
    np.testing.assert_array_equal(_frame_rows(even, 40),
                                  np.unique(np.round(np.linspace(0, 100, 40)).astype(int)))
    steps = np.r_[0.0, np.geomspace(1e-6, 1.0, 400)]
    k = _frame_rows(steps, 40)
    gaps = np.diff(steps[k])
    assert k[0] == 0 and k[-1] == steps.size - 1
    assert gaps.max() < 2.5 / 39                     # (1.55 / 39: no gap far above even)
    assert np.sum(steps[k] < 0.1) <= 5               # (4; by index: 33 of 40 below 0.1)
