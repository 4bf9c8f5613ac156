"""Outputs a researcher reads: DataFrames, CSV files with events, the end-of-run table,
one SI-prefixed unit convention with sensible significant figures."""

import csv
import sys
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from peelnet.units import axis_unit, format_si, si_prefix

ROOT = Path(__file__).resolve().parent.parent

CH = dict(radius=0.25e-3, compliance=2.11e-12)


@pytest.fixture(scope="module")
def fill():
    """Two dry channels from one inlet at 30 kPa: c1 (5 mm) to an outlet, c2 (3 mm) to a
    sealed end ``j``; both fronts arrive within the run (at ~3 and ~9 ms)."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_junction("j")
    net.add_channel("c1", "in", "out", length=5e-3, **CH)
    net.add_channel("c2", "in", "j", length=3e-3, **CH)
    return pn.simulate(net, 0.05, cells=16)


@pytest.fixture(scope="module")
def valved():
    """A ring valve on a flowing channel (steady start) closed and reopened by its
    control pressure."""
    net = pn.Network()
    net.add_inlet("in", pressure=30e3)
    net.add_outlet("out")
    net.add_inlet("ctl", pressure=pn.Piecewise([0.0, 0.2, 0.4], [0.0, 3e5, 0.0]))
    net.add_channel("c", "in", "out", length=20e-3, **CH)
    net.add_valve("v", channel="c", span=(0.4, 0.6), control="ctl", coupling=0.3)
    return pn.simulate(net, 0.6, cells=24, initial="steady")


# -- the formatting helper ----------------------------------------------------------------

@pytest.mark.parametrize("value, unit, expect", [
    (7.63897e-4, "Pa", "764 uPa"),          # the "0.000763897 kPa"
    (0.763897, "Pa", "764 mPa"),
    (30e3, "Pa", "30 kPa"),
    (1e5, "Pa", "100 kPa"),
    (123456.0, "Pa", "123 kPa"),
    (999.7, "Pa", "1 kPa"),                 # rounds up into the next prefix
    (-2.5e3, "Pa", "-2.5 kPa"),
    (0.0, "Pa", "0 Pa"),
    (1e-9, "m^3/s", "1 uL/s"),              # flows in L/s like the inputs ("0.5 uL/s")
    (1.5e-10, "m^3/s", "150 nL/s"),
    (5.65e-12, "m^3", "5.65 nL"),
    (0.125, "m", "125 mm"),
    (2e-5, "s", "20 us"),
    (0.145, "s", "145 ms"),
    (2.5e-18, "Pa", "2.5e-18 Pa"),          # below femto: an exponent, no prefix
    (0.5, "", "0.5"),                       # a bare number takes no prefix letter
])
def test_format_si(value, unit, expect):
    assert format_si(value, unit) == expect


def test_format_si_significant_figures_and_nonfinite():
    assert format_si(7.63897e-4, "Pa", sig=2) == "760 uPa"
    assert format_si(7.63897e-4, "Pa", sig=5) == "763.9 uPa"
    assert format_si(1.23456e4, "Pa", sig=4) == "12.35 kPa"
    assert format_si(float("nan"), "s") == "nan s"
    assert format_si(float("-inf"), "Pa") == "-inf Pa"


def test_formatted_values_read_back_as_the_value():
    """What is printed is what a scene file takes: pint reads every string back to the
    value within the rounding of 3 significant figures."""
    from peelnet.units import to_si

    rng = np.random.default_rng(3)
    for unit, q in (("Pa", "pressure"), ("m", "length"), ("s", "time"),
                    ("m^3/s", "flow"), ("m^3", "volume")):
        for x in 10.0 ** rng.uniform(-13, 8, 40):
            back = to_si(format_si(x, unit), q, "x")
            # 3 significant figures: relative rounding at most 5e-3 (half a unit in the
            # third digit of a mantissa >= 100, relative 5e-3 at mantissa 1.00)
            assert back == pytest.approx(x, rel=5.01e-3), (x, unit, format_si(x, unit))


def test_si_prefix_and_axis_unit():
    assert si_prefix(0.02) == (1e-3, "m")
    assert si_prefix(0) == (1.0, "")
    assert si_prefix(1e-20) == (1.0, "")
    assert axis_unit([0.0, 2e4, np.nan], "Pa") == (1e-3, "kPa")
    mult, label = axis_unit([1e-9, 3e-10], "m^3/s")
    assert label == "uL/s" and mult == pytest.approx(1e9)
    assert axis_unit([], "Pa") == (1.0, "Pa")


# -- DataFrames -------------------------------------------------------------------------

def test_to_pandas_columns_index_and_values(fill):
    pd = pytest.importorskip("pandas")
    df = fill.to_pandas()
    assert isinstance(df, pd.DataFrame)
    assert df.index.name == "time"
    np.testing.assert_array_equal(df.index.to_numpy(), fill.t)
    assert list(df.columns.names) == ["quantity", "element"]
    quantities = set(df.columns.get_level_values("quantity"))
    assert {"pressure", "flow_start", "flow_end", "front"} <= quantities
    assert set(df["pressure"].columns) == set(fill.nodes)
    assert set(df["flow_start"].columns) == set(fill.edges) == set(df["flow_end"].columns)
    np.testing.assert_array_equal(df[("pressure", "j")], fill.node_pressure("j"))
    np.testing.assert_array_equal(df[("flow_end", "c1")], fill.flow("c1", "end"))
    np.testing.assert_array_equal(df[("front", "c2")].to_numpy(), fill.front("c2"))
    np.testing.assert_array_equal(df[("boundary_flow", "in")], fill.boundary_flow("in"))
    np.testing.assert_array_equal(df[("volume", "network")], fill.volume())
    # the element level selects everything about one element
    assert set(df.xs("c1", axis=1, level="element").columns) >= {"flow_start", "flow_end",
                                                                  "front"}


def test_to_pandas_valves_and_beams(valved):
    pytest.importorskip("pandas")
    df = valved.to_pandas()
    np.testing.assert_array_equal(df[("closure", "v")], valved.closure("v"))
    assert df[("closure", "v")].max() > 0.99


def test_events_to_pandas(fill, valved):
    pd = pytest.importorskip("pandas")
    ev = fill.events.to_pandas()
    assert list(ev.columns[:3]) == ["time", "kind", "element"]
    assert len(ev) == len(fill.events) >= 2
    assert list(ev["element"]) == fill.events.element
    assert list(ev["kind"]) == ["front_reached"] * len(ev)
    np.testing.assert_array_equal(ev["time"].to_numpy(), fill.events.time)
    assert ev["time"].is_monotonic_increasing
    kinds = list(valved.events.to_pandas()["kind"])
    assert kinds[0] == "valve_closed" and "valve_opened" in kinds
    empty = pn.EventTable().to_pandas()
    assert len(empty) == 0 and list(empty.columns[:3]) == ["time", "kind", "element"]
    assert isinstance(empty, pd.DataFrame)


def test_to_pandas_without_pandas_names_the_extra(fill, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)       # import pandas -> ImportError
    with pytest.raises(ImportError, match=r"pip install 'peelnet\[pandas\]'"):
        fill.to_pandas()
    with pytest.raises(ImportError, match=r"pip install 'peelnet\[pandas\]'"):
        fill.events.to_pandas()


def test_pandas_is_an_optional_extra_and_in_the_test_extra():
    import tomllib
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())
    project = meta["project"]
    assert not any(d.startswith("pandas") for d in project["dependencies"])
    extras = project["optional-dependencies"]
    assert any(d.startswith("pandas") for d in extras["pandas"])
    assert any(d.startswith("pandas") for d in extras["test"])


# -- files and the end-of-run table ------------------------------------------------------

def test_csv_has_series_and_events(fill, tmp_path):
    fill.to_csv(tmp_path / "run.csv")
    with open(tmp_path / "run.csv") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[0] == "t_s" and "p_j_Pa" in header and "front_c2_m" in header
    assert "q_in_in_m3s" in header
    assert len(rows) == fill.t.size + 1
    k = header.index("q_c1_end_m3s")
    np.testing.assert_array_equal([float(r[k]) for r in rows[1:]], fill.flow("c1", "end"))
    with open(tmp_path / "run_events.csv") as fh:
        ev = list(csv.reader(fh))
    assert ev[0] == ["time_s", "kind", "element", "via"]
    assert [(float(r[0]), r[1], r[2], r[3]) for r in ev[1:]] == \
        [(e.time, e.kind, e.element, e.via) for e in fill.events]
    fill.to_csv(tmp_path / "only.csv", events_path=None)
    assert not (tmp_path / "only_events.csv").exists()


def test_boundary_flow_is_the_rate_of_boundary_volume(fill):
    """The flow into the network through a boundary integrates to the boundary volume
    (trapezoid rule on the saves, whose error is second order in the save spacing: a
    few percent of the intake at 101 saves of a sqrt(t) filling; after t = 0, where the
    inflow is singular like 1/sqrt(t))."""
    q = fill.boundary_flow("in")
    V = fill.boundary_volume("in")
    k = 10
    trap = np.sum(0.5 * (q[k + 1:] + q[k:-1]) * np.diff(fill.t[k:]))
    assert trap == pytest.approx(V[-1] - V[k], rel=0.03)
    with pytest.raises(pn.NetworkError, match="'j' is not a boundary node"):
        fill.boundary_flow("j")
    assert fill.boundary_flow("out")[-1] == pytest.approx(-fill.boundary_flow("in")[-1],
                                                           rel=1e-6)


def test_boundary_flow_is_the_derivative_of_the_saved_boundary_volume(tmp_path):
    """Saved boundary flows are the time derivative of the polynomial the saved boundary
    volumes come from, not the inlet face flux of the saved pressures: on the paper's
    channel, against the centred difference of the boundary volume on a 1 ms grid, the
    face flux is off by 77% / 0.36% at rtol 1e-4 / 1e-6 (variable-order BDF), the
    derivative by 14% / 0.06% (bound at rtol 1e-6: 3x). The start has no polynomial: the
    edge flows stand in. The file keeps them."""
    net = pn.load_scene(ROOT / "networks" / "single_channel.toml").network
    res = pn.simulate(net, 0.2, cells=64, rtol=1e-6, save_at=np.linspace(0, 0.2, 201),
                      event_saves=False, out=tmp_path / "r.h5")
    t, q = res.t, res.boundary_flow("in")
    ref = np.gradient(res.boundary_volume("in"), t)
    i = (t > 0.06) & (t < 0.14)
    assert np.max(np.abs(q[i] / ref[i] - 1)) < 2e-3
    assert np.all(np.isfinite(q)) and q[0] == res.flow("c1", "start")[0]
    np.testing.assert_array_equal(pn.load(tmp_path / "r.h5").boundary_flow("in"), q)


def test_run_prints_the_final_table_and_writes_events(tmp_path, capsys):
    from pathlib import Path

    from peelnet.cli import main

    scene = Path(__file__).parent.parent / "networks" / "single_channel.toml"
    assert main(["run", str(scene), "--t-end", "0.2", "--cells", "24", "--out",
                 str(tmp_path), "--csv", "--no-plot"]) == 0
    out = capsys.readouterr().out
    res = pn.load(tmp_path / "result.h5")
    lines = out.splitlines()
    k = next(i for i, s in enumerate(lines) if s.startswith("boundaries at t = 200 ms"))
    assert lines[k + 1].split() == ["node", "kind", "pressure", "flow", "in", "volume", "in"]
    row = lines[k + 2].split()
    assert row[:4] == ["in", "inlet", "30", "kPa"]
    assert " ".join(row[4:6]) == format_si(res.boundary_flow("in")[-1], "m^3/s")
    assert " ".join(row[6:8]) == format_si(res.boundary_volume("in")[-1], "m^3")
    assert any(s.split()[:1] == ["end"] and s.split()[-1].endswith("Pa")
               for s in lines[k + 3:])
    assert "uL/min" not in out and "kPa" in out
    ev = (tmp_path / "events.csv").read_text().splitlines()
    assert ev[0] == "time_s,kind,element,via"
    assert ev[1].split(",")[1:] == ["front_reached", "end", "c1"]
