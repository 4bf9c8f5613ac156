"""Scene files: loading, templates and repeats, validation messages, round trip."""

import math
from pathlib import Path

import numpy as np
import pytest

import peelnet as pn
from netgen import BASE_SCENE
from peelnet.errors import SceneError
from peelnet.scene import load_scene, parse_scene, save_scene

NETWORKS = Path(__file__).resolve().parent.parent / "networks"

BASE = BASE_SCENE


def test_units_and_defaults():
    sc = parse_scene(BASE, path="x.toml")
    d = sc.network.edge("c1")
    assert d["length"] == pytest.approx(0.02) and d["compliance"] == pytest.approx(2.11e-12)
    assert sc.network.node("in")["schedule"](0) == pytest.approx(3e4)
    assert sc.run["t_end"] == pytest.approx(0.1) and sc.run["cells"] == 64


def test_bare_numbers_are_si():
    sc = parse_scene(BASE.replace('"20 mm"', "0.02"), path="x.toml")
    assert sc.network.edge("c1")["length"] == 0.02


def test_schedules_in_scenes():
    text = BASE.replace('pressure = "30 kPa"',
                        'pressure = { kind = "step", time = "0.05 s", value = "30 kPa" }')
    sc = parse_scene(text, path="x.toml")
    s = sc.network.node("in")["schedule"]
    assert s(0.01) == 0 and s(0.06) == pytest.approx(3e4) and s.breakpoints == (0.05,)
    text = BASE.replace('pressure = "30 kPa"', 'pressure = { kind = "piecewise", times = '
                        '["0 s", "10 ms"], values = ["0 kPa", "30 kPa"] }')
    assert parse_scene(text, path="x.toml").network.node("in")["schedule"](0.005) == \
        pytest.approx(1.5e4)


def test_repeat_and_params():
    text = """
[params]
n = 5
pitch = "2 mm"
[[inlet]]
name = "in"
pressure = "10 kPa"
[[outlet]]
name = "out"
[defaults.channel]
length = "{3 * pitch}"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
[[repeat]]
count = "{n}"
junction = [{ name = "j{i}", pos = ["{i * pitch}", 0] }]
channel = [{ name = "c{i}", from = "in", to = "j{i}" },
           { name = "d{i:02d}", from = "j{i}", to = "out", when = "i % 2 == 0" }]
"""
    sc = parse_scene(text, path="r.toml")
    net = sc.network
    assert [c for c in net.channels if c.startswith("c")] == [f"c{i}" for i in range(5)]
    assert [c for c in net.channels if c.startswith("d")] == ["d00", "d02", "d04"]
    assert net.edge("c3")["length"] == pytest.approx(6e-3)
    assert net.node("j4")["pos"] == pytest.approx((8e-3, 0.0))


def test_template_quantities_keep_their_value_and_are_checked():
    """A template that computes a quantity gives its SI text, which carries the quantity:
    the value is the one the text reads as (to the bit), its dimension is checked where
    it is used, and a plain copy of the text reads the same."""
    from peelnet.units import QuantityText, to_si

    text = """
[params]
pitch = "0.7 mm"
p = "3 kPa"
[[inlet]]
name = "in"
pressure = "{p / 3}"
[[outlet]]
name = "out"
[[junction]]
name = "j"
pos = ["{3 * pitch}", "{pitch / 7}"]
[[channel]]
name = "c1"
from = "in"
to = "j"
length = "{29 * pitch}"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
[[channel]]
name = "c2"
from = "j"
to = "out"
length = "20 mm"
radius = "0.25 mm"
compliance = "2.11 mm^2/MPa"
"""
    net = parse_scene(text, path="q.toml").network
    from peelnet.scene import _param_env, _render
    env = _param_env({"pitch": "0.7 mm"}, "q.toml")
    rendered = _render("{29 * pitch}", env, "x", "q.toml")
    assert isinstance(rendered, QuantityText) and rendered.endswith(" m")
    assert to_si(rendered, "length", "x") == to_si(str(rendered), "length", "x")
    assert net.edge("c1")["length"] == to_si(str(rendered), "length", "x")
    assert net.node("j")["pos"] == (to_si(str(_render("{3 * pitch}", env, "x", "q")),
                                     "length", "x"), pytest.approx(1e-4, rel=1e-15))
    assert net.node("in")["schedule"](0) == pytest.approx(1e3, rel=1e-15)
    msg = err(text.replace('length = "{29 * pitch}"', 'length = "{p * 2}"'))
    assert "length" in msg and "expected a length" in msg and "6000.0" in msg
    # a copy or a pickle is the plain text; a name from a template is plain text
    import copy
    import pickle

    for dup in (copy.copy(rendered), copy.deepcopy(rendered), pickle.loads(pickle.dumps(rendered))):
        assert type(dup) is str and dup == rendered
    named = parse_scene(text.replace('name = "j"', 'name = "{pitch}"').replace(
        'to = "j"', 'to = "{pitch}"').replace('from = "j"', 'from = "{pitch}"'), path="q.toml")
    assert all(type(n) is str for n in named.network.graph.nodes)
    pickle.loads(pickle.dumps(named.network))


def test_array_scene_is_compact():
    path = NETWORKS / "array120.toml"
    assert len(path.read_text().splitlines()) < 60
    net = load_scene(path).network
    assert len(net.channels) == 120 and len(net.manifolds) == 240


def err(text, **kw):
    with pytest.raises(SceneError) as e:
        parse_scene(text, path="networks/x.toml", **kw)
    return str(e.value)


def test_toml_syntax_error_has_line():
    msg = err(BASE.replace('length = "20 mm"', 'length = "20 mm'))
    assert msg.startswith("networks/x.toml:") and "TOML syntax error" in msg
    assert msg.startswith("networks/x.toml:19: ")          # the line of the bad string


def test_unknown_key_suggests_closest():
    msg = err(BASE.replace('length = "20 mm"', 'lenght = "20 mm"'))
    assert "channel 'c1'.lenght: unknown key (did you mean 'length'?)" in msg


def test_unknown_section_suggests_closest():
    assert "unknown section (did you mean 'channel'?)" in err(BASE + "\n[[chanel]]\nname='x'\n")


def test_missing_required_key():
    msg = err(BASE.replace('radius = "0.25 mm"\n', ""))
    assert "channel 'c1': missing required key 'radius'" in msg


def test_wrong_unit_dimension():
    msg = err(BASE.replace('length = "20 mm"', 'length = "20 kPa"'))
    assert "channel 'c1'.length: expected a length (in m), got 20 kPa" in msg


@pytest.mark.parametrize("bad, expect", [
    ('length = "-2 mm"', "channel 'c1'.length: must be > 0, got -2 mm"),
    ('length = "nan mm"', "channel 'c1'.length: must be finite"),
    ("length = inf", "channel 'c1'.length: must be finite, got inf"),
    ('length = "inf"', "channel 'c1'.length: expected a length (in m), got inf"),
])
def test_out_of_range_values(bad, expect):
    assert expect in err(BASE.replace('length = "20 mm"', bad))


def test_out_of_range_run_settings():
    assert "run.rtol: must be between 0 and 1" in err(BASE + "rtol = 2.0\n")
    assert "run.cells: must be >= 1" in err(BASE + "cells = 0\n")
    assert "run.method: must be one of 'bdf', 'bdf2', 'euler'" in err(BASE + 'method = "rk45"\n')


def test_unknown_node_in_edge():
    msg = err(BASE.replace('to = "j"', 'to = "jj"'))
    assert "channel 'c1'.to: unknown node 'jj' (did you mean 'j'?)" in msg


def test_duplicate_name():
    msg = err(BASE + '\n[[junction]]\nname = "c1"\n'.replace("[run]", ""), )
    assert "duplicate name 'c1'" in msg


def test_component_without_pressure_boundary():
    text = BASE + """
[[junction]]
name = "a"
[[junction]]
name = "b"
[[channel]]
name = "island"
from = "a"
to = "b"
length = "1 mm"
radius = "0.1 mm"
compliance = "1 mm^2/MPa"
"""
    # [run] must stay last for TOML; rebuild
    text = text.replace('[run]\nt_end = "0.1 s"\n', "") + '[run]\nt_end = "0.1 s"\n'
    assert "no pressure boundary" in err(text) and "'a'" in err(text)


def test_valve_on_a_non_channel_edge():
    text = BASE.replace('[run]\nt_end = "0.1 s"\n', "") + """
[[valve]]
name = "v1"
channel = "m1"
span = [0.4, 0.6]
control = "in"
coupling = 0.3
"""
    assert "valve 'v1'.channel: a valve needs a peeling channel; 'm1' is a manifold" in err(text)


def test_overrides():
    sc = parse_scene(BASE, path="x.toml", overrides={"run.t_end": 0.25,
                                                       "channel.c1.length": "30 mm"})
    assert sc.run["t_end"] == 0.25 and sc.network.edge("c1")["length"] == pytest.approx(0.03)


@pytest.mark.parametrize("path", sorted(NETWORKS.glob("*.toml")), ids=lambda p: p.stem)
def test_round_trip_lossless(path, tmp_path):
    sc = load_scene(path)
    out = tmp_path / "back.toml"
    sc.save(out)
    back = load_scene(out)
    a, b = sc.network, back.network
    assert a.nodes == b.nodes and a.edges == b.edges
    for n in a.nodes:
        assert a.node(n) == b.node(n)
    for e in a.edges:
        assert a.edge(e) == b.edge(e) and a.ends(e) == b.ends(e)
    assert a.valves == b.valves
    assert {k: v for k, v in sc.run.items() if k != "save"} == \
        {k: v for k, v in back.run.items() if k != "save"}
    assert sc.run.get("save") == back.run.get("save")


def test_python_callable_cannot_be_written(tmp_path):
    net = pn.Network()
    net.add_inlet("in", pressure=lambda t: 1.0)
    net.add_outlet("out")
    net.add_channel("c", "in", "out", length=1e-2, radius=1e-4, compliance=1e-12)
    with pytest.raises(SceneError, match="callable"):
        save_scene(net, tmp_path / "x.toml")
