"""Scene files: a network, its boundary schedules, run settings and requested outputs.

A scene is a TOML file. Quantities carry units parsed with pint (``"20 mm"``,
``"2.11 mm^2/MPa"``, ``"30 kPa"``, ``"1 mPa*s"``); bare numbers are SI. Repeated
structure is written once in a ``[[repeat]]`` block whose strings are templates
(``"c{i}"``, ``"{i * pitch}"``) over the loop variable and the scene's ``[params]``.
Every problem is reported at load time as one :class:`~peelnet.errors.SceneError` naming
the file, the key path and the rule, e.g.
``networks/x.toml: channel 'c3'.length: must be > 0, got -2 mm``.

See the README ("Scene format") for the full reference; ``networks/`` holds examples.
"""

from __future__ import annotations

import ast
import difflib
import functools
import math
import operator
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .elements import EDGE_ELEMENTS, NODE_ELEMENTS
from .errors import NetworkError, SceneError
from .network import Network
from .schedules import Constant, Function, Piecewise, Ramp, Schedule, Step
from .units import QuantityText, to_si

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

__all__ = ["Scene", "load_scene", "save_scene", "parse_scene"]

# ---------------------------------------------------------------------------------------
# schema: key -> (kind, required, default)
#   kinds: "str", "int", "float" (dimensionless), "bool", quantity names of units.UNITS,
#   "schedule:<quantity>", "pos", "span", "names", "cells", "save", "any"
# ---------------------------------------------------------------------------------------
_REQ = object()

SCHEMA: dict[str, dict[str, tuple]] = {
    "scene": {"name": ("str", False, None), "description": ("str", False, None)},
    "network": {"viscosity": ("viscosity", False, 1e-3),
                "contact_gap": ("length", False, None)},
    "inlet": {"name": ("str", True, None), "pressure": ("schedule:pressure", False, None),
              "flow": ("schedule:flow", False, None), "pos": ("pos", False, None)},
    "outlet": {"name": ("str", True, None), "pressure": ("schedule:pressure", False, 0.0),
               "pos": ("pos", False, None)},
    "junction": {"name": ("str", True, None), "pos": ("pos", False, None)},
    **{kind: el.schema for kind, el in NODE_ELEMENTS.items()},
    "channel": {"name": ("str", True, None), "from": ("str", True, None),
                "to": ("str", True, None), "length": ("length", True, None),
                "radius": ("length", True, None), "compliance": ("compliance", True, None),
                "prewet": ("length", False, 0.0), "contact_gap": ("length", False, None),
                "law": ("str", False, "full")},
    **{kind: el.schema for kind, el in EDGE_ELEMENTS.items()},
    "valve": {"name": ("str", True, None), "channel": ("str", True, None),
              "span": ("span", True, None), "control": ("str", True, None),
              "coupling": ("float", True, None), "leak_gap": ("length", False, None),
              "footprint": ("str", False, "cosine")},
    "run": {"t_end": ("time", False, None), "cells": ("cells", False, 64),
            "rtol": ("float", False, 1e-4), "atol": ("pressure", False, None),
            "method": ("str", False, "bdf"), "initial": ("str", False, "dry"),
            "save": ("save", False, None), "dt_max": ("time", False, None),
            "first_step": ("time", False, None), "jacobian": ("str", False, "fresh"),
            "event_saves": ("bool", False, None), "threads": ("bool", False, None)},
    "output": {"fields": ("fields", False, True), "plots": ("plots", False, True),
               "csv": ("bool", False, False), "gif": ("bool", False, True)},
}
#: the edges of a network: peeling channels and the registered edge elements
EDGES = ("channel", *EDGE_ELEMENTS)
#: the nodes: boundaries, junctions and the registered node elements (chambers)
NODES = ("inlet", "outlet", "junction", *NODE_ELEMENTS)
ELEMENTS = (*NODES, *EDGES, "valve", "beam")
#: element kinds that take a ``[defaults.<kind>]`` table
_DEFAULTS = [*EDGES, "valve"]
TOP = {"scene", "network", "params", "defaults", "run", "output", "repeat", *ELEMENTS}
CHOICES = {("channel", "law"): ("full", "thin"),
           ("run", "method"): ("bdf", "bdf2", "euler"),
           ("run", "initial"): ("dry", "steady"), ("run", "jacobian"): ("fresh", "reuse"),
           ("valve", "footprint"): ("cosine", "step")}


def _beam_schema():
    return {"name": ("str", True, None), "length": ("length", True, None),
            "height": ("length", True, None), "width": ("length", True, None),
            "modulus": ("modulus", True, None), "density": ("density", True, None),
            "damping_ratio": ("float", False, 0.0),
            "slope_per_pressure": ("slope_per_pressure", False, None),
            "offset": ("length", False, None), "segments": ("any", False, None),
            "elements": ("int", False, 40), "load": ("force_per_length", False, 0.0),
            "serpentine": ("any", False, None)}


SCHEMA["beam"] = _beam_schema()
# a serpentine core built inside a [[beam]] table (peelnet.beam.serpentine)
SCHEMA["serpentine"] = {"inlet": ("str", True, None), "prefix": ("str", False, None),
                        "segments": ("int", False, 26), "total_length": ("length", True, None),
                        "segment_length": ("length", False, None),
                        "radius": ("length", True, None),
                        "compliance": ("compliance", True, None),
                        "prewet": ("length", False, 0.0), "start": ("length", False, None),
                        "law": ("str", False, "full")}
CHOICES[("serpentine", "law")] = ("full", "thin")


@dataclass
class Scene:
    """A loaded scene: the network, run settings and requested outputs.

    Attributes
    ----------
    network : Network
    run : dict
        Keyword arguments for :func:`peelnet.simulate` (``t_end`` included when given).
    output : dict
        ``fields``, ``plots``, ``csv``, ``gif``.
    path : Path or None
    text : str
        The scene file's text (stored in result files).
    """

    network: Network
    run: dict = field(default_factory=dict)
    output: dict = field(default_factory=dict)
    path: Path | None = None
    text: str = ""
    name: str = ""
    description: str = ""
    extra: dict = field(default_factory=dict)

    def simulate_kwargs(self, t_end=None, **overrides) -> dict:
        """Keyword arguments for :func:`peelnet.simulate` (``t_end`` included)."""
        kw = {k: v for k, v in self.run.items() if v is not None}
        kw.update({k: v for k, v in overrides.items() if v is not None})
        if t_end is not None:
            kw["t_end"] = t_end
        save = kw.pop("save", None)
        if save is not None and kw.get("t_end") is not None:
            kw["save_at"] = save_times(save, kw["t_end"])
            if isinstance(save, dict) and "count" in save and not save.get("geometric"):
                # a grid asked for by its count is refined around events like the
                # default one (run.event_saves = false keeps it as it is)
                kw.setdefault("event_saves", True)
        kw.setdefault("fields", self.output.get("fields", True))
        return kw

    def save(self, path) -> None:
        save_scene(self.network, path, run=self.run, output=self.output, name=self.name,
                   description=self.description)


# ---------------------------------------------------------------------------------------
# templates
# ---------------------------------------------------------------------------------------
_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
        ast.Div: operator.truediv, ast.FloorDiv: operator.floordiv, ast.Mod: operator.mod,
        ast.Pow: operator.pow, ast.USub: operator.neg, ast.UAdd: operator.pos}
_CMP = {ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge,
        ast.Eq: operator.eq, ast.NotEq: operator.ne}


def _safe_eval(expr: str, env: dict):
    """Arithmetic on numbers, quantities and names in ``env``; nothing else."""
    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float, str)):
            return node.value
        if isinstance(node, ast.Name):
            if node.id not in env:
                raise ValueError(f"unknown name {node.id!r} (known: {', '.join(sorted(env))})")
            return env[node.id]
        if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
            a, b = ev(node.left), ev(node.right)
            if isinstance(node.op, ast.Pow):
                _check_power(a, b)
            return _OPS[type(node.op)](a, b)
        if isinstance(node, ast.UnaryOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.operand))
        if isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in _CMP:
            return _CMP[type(node.ops[0])](ev(node.left), ev(node.comparators[0]))
        if isinstance(node, ast.IfExp):
            return ev(node.body) if ev(node.test) else ev(node.orelse)
        if isinstance(node, ast.BoolOp):
            vals = [ev(v) for v in node.values]
            return all(vals) if isinstance(node.op, ast.And) else any(vals)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and \
                node.func.id in _FUNCS and not node.keywords:
            return _FUNCS[node.func.id](*[ev(a) for a in node.args])
        raise ValueError(f"unsupported expression {ast.unparse(node)!r}")

    return ev(_parsed(expr))


@functools.lru_cache(maxsize=4096)
def _parsed(expr: str):
    """The syntax tree of a template expression (read-only; a repeat renders the same
    expressions for every element)."""
    return ast.parse(expr, mode="eval")


#: Largest magnitude of an integer power in a template: "{9**9**9}" would otherwise
#: compute a 370-million-digit integer (minutes) before anything could check it.
MAX_POWER = 1e300


def _check_power(a, b):
    """Refuse powers whose result would be astronomically large (exact integers grow
    without bound; floats overflow anyway)."""
    base = getattr(a, "magnitude", a)
    exp = getattr(b, "magnitude", b)
    if not isinstance(exp, (int, float)) or not isinstance(base, (int, float)):
        return
    if abs(base) > 1 and exp > 0:
        import math as _m

        if exp * _m.log10(abs(base)) > _m.log10(MAX_POWER):
            raise ValueError(f"power {base!r} ** {exp!r} is too large (above {MAX_POWER:g})")
    if abs(exp) > 1e6:
        raise ValueError(f"exponent {exp!r} is too large")


_FUNCS = {"min": min, "max": max, "abs": abs, "int": int, "float": float, "str": str,
          "round": round}
_TEMPLATE = re.compile(r"\{([^{}]+)\}")


_SPEC = re.compile(r"^[<>^=]?[+\- ]?#?0?\d*(\.\d+)?[bcdeEfFgGnosxX%]?$")


def _split_spec(body):
    expr, sep, spec = body.rpartition(":")
    if sep and _SPEC.match(spec) and expr.strip():
        return expr, spec
    return body, ""


#: the text of each base unit a template produced (pint formats a unit in ~40 us; a
#: 10^4-element repeat asks for the same one 2 x 10^4 times)
_UNIT_TEXT: dict = {}


def _quantity_text(q):
    """SI text of a quantity (``"0.003 m"``), holding the quantity itself: reading it
    back (:func:`peelnet.units.to_si`) takes the quantity instead of parsing the text."""
    q = q.to_base_units()
    unit = _UNIT_TEXT.get(q.units)
    if unit is None:
        unit = _UNIT_TEXT.setdefault(q.units, f"{q.units:~}")
    return QuantityText(f"{q.magnitude!r} {unit}", q)


def _render(value, env, where, path):
    """Render ``{expr}`` / ``{expr:spec}`` templates in strings (recursively).

    A string that is one template and evaluates to a number gives that number; to a
    quantity, its SI text (``"0.003 m"``).
    """
    if isinstance(value, str) and "{" in value:
        def evaluate(body):
            expr, spec = _split_spec(body)
            try:
                return _safe_eval(expr.strip(), env), spec
            except (ValueError, SyntaxError, TypeError, ZeroDivisionError) as exc:
                raise SceneError(f"template {value!r}: {exc}", path, where) from None

        whole = _TEMPLATE.fullmatch(value)
        if whole:
            out, spec = evaluate(whole.group(1))
            if not spec:
                if hasattr(out, "units"):
                    return _quantity_text(out)
                return out
        def one(m):
            out, spec = evaluate(m.group(1))
            if hasattr(out, "units"):
                return _quantity_text(out) if not spec else \
                    format(out.to_base_units().magnitude, spec) + f" {out.to_base_units().units:~}"
            return format(out, spec) if spec else str(out)
        return _TEMPLATE.sub(one, value)
    if isinstance(value, list):
        return [_render(v, env, where, path) for v in value]
    if isinstance(value, dict):
        return {k: _render(v, env, where, path) for k, v in value.items()}
    return value


def _param_env(params: dict, path) -> dict:
    from .units import parse_quantity

    env = {}
    for k, v in params.items():
        if not isinstance(k, str) or not k.isidentifier():
            raise SceneError(f"parameter names must be identifiers, got {k!r}", path, "params")
        if isinstance(v, str):
            try:
                env[k] = parse_quantity(v)
            except ValueError as exc:
                if "too large" in str(exc):
                    raise SceneError(str(exc), path, f"params.{k}") from None
                env[k] = v
            except Exception:  # noqa: BLE001 - not a quantity: kept as text
                env[k] = v
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            env[k] = v
        else:
            raise SceneError(f"must be a number or a quantity string, got {v!r}", path,
                             f"params.{k}")
    return env


# ---------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------

def load_scene(path, overrides: dict | None = None) -> Scene:
    """Read and check a scene file. ``overrides`` maps dotted keys to values
    (``{"params.p_in": "40 kPa", "run.t_end": 0.1}``), applied before checking."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SceneError(f"cannot read the scene file: {exc.strerror}", str(path)) from None
    return parse_scene(text, path=str(path), overrides=overrides)


def parse_scene(text: str, path: str | None = None, overrides: dict | None = None) -> Scene:
    """Parse scene ``text`` (see :func:`load_scene`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise SceneError(f"TOML syntax error: {exc}", path, None,
                         int(m.group(1)) if m else None) from None
    if overrides:
        for k, v in overrides.items():
            _set_dotted(data, k, v, path)
    return _build(data, path, text)


def _set_dotted(data, key, value, path):
    parts = key.split(".")
    d = data
    for i, p in enumerate(parts[:-1]):
        if isinstance(d, list):
            # element lists addressed by name: channel.c1.length
            match = [e for e in d if isinstance(e, dict) and e.get("name") == p]
            if not match:
                raise SceneError(f"no element named {p!r} to override", path, key)
            d = match[0]
            continue
        if p not in d:
            d[p] = {}
        d = d[p]
    if isinstance(d, list):
        raise SceneError("override must name an element and a key", path, key)
    d[parts[-1]] = value


def _closest(key, options):
    close = difflib.get_close_matches(key, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


class _Ctx:
    def __init__(self, path):
        self.path = path

    def err(self, where, msg):
        return SceneError(msg, self.path, where)


def _check_keys(table, kind, where, ctx, extra=()):
    if not isinstance(table, dict):
        raise ctx.err(where, f"must be a table, got {type(table).__name__}")
    schema = SCHEMA[kind]
    allowed = set(schema) | set(extra)
    for k in table:
        if k not in allowed:
            raise ctx.err(f"{where}.{k}" if where else k,
                          f"unknown key{_closest(k, allowed)}; allowed: {', '.join(sorted(allowed))}")
    for k, (_, req, _) in schema.items():
        if req and k not in table:
            raise ctx.err(where, f"missing required key {k!r}")


def _fmt(v):
    if isinstance(v, float):
        return f"{v:g}"
    return repr(v) if isinstance(v, str) else str(v)


def _quantity(value, kind, where, ctx, positive=False, nonnegative=False):
    v = to_si(value, kind, where, error=lambda m: ctx.err(None, m))
    shown = value if isinstance(value, str) else f"{v:g}"
    if not math.isfinite(v):
        raise ctx.err(where, f"must be finite, got {shown}")
    if positive and not v > 0:
        raise ctx.err(where, f"must be > 0, got {shown}")
    if nonnegative and not v >= 0:
        raise ctx.err(where, f"must be >= 0, got {shown}")
    return v


def _schedule(value, quantity, where, ctx) -> Schedule:
    if isinstance(value, dict):
        kinds = {"step": {"time", "value", "initial"},
                 "ramp": {"start", "end", "value", "initial"},
                 "piecewise": {"times", "values", "interpolation"},
                 "constant": {"value"}}
        kind = value.get("kind")
        if kind not in kinds:
            raise ctx.err(f"{where}.kind", f"must be one of {', '.join(kinds)}, got {kind!r}")
        for k in value:
            if k != "kind" and k not in kinds[kind]:
                raise ctx.err(f"{where}.{k}", f"unknown key for a {kind} schedule"
                              f"{_closest(k, kinds[kind])}")
        q = lambda k, dim=quantity, default=None: _quantity(  # noqa: E731
            value[k], dim, f"{where}.{k}", ctx) if k in value else default
        try:
            if kind == "constant":
                return Constant(q("value"), quantity)
            if kind == "step":
                for k in ("time", "value"):
                    if k not in value:
                        raise ctx.err(where, f"a step schedule needs {k!r}")
                return Step(q("time", "time"), q("value"), q("initial", default=0.0), quantity)
            if kind == "ramp":
                for k in ("start", "end", "value"):
                    if k not in value:
                        raise ctx.err(where, f"a ramp schedule needs {k!r}")
                return Ramp(q("start", "time"), q("end", "time"), q("value"),
                            q("initial", default=0.0), quantity)
            times = value.get("times")
            vals = value.get("values")
            if not isinstance(times, list) or not isinstance(vals, list):
                raise ctx.err(where, "a piecewise schedule needs lists 'times' and 'values'")
            ts = [_quantity(t, "time", f"{where}.times[{i}]", ctx) for i, t in enumerate(times)]
            vs = [_quantity(x, quantity, f"{where}.values[{i}]", ctx) for i, x in enumerate(vals)]
            return Piecewise(ts, vs, value.get("interpolation", "linear"), quantity)
        except ValueError as exc:
            raise ctx.err(where, str(exc)) from None
    return Constant(_quantity(value, quantity, where, ctx), quantity)


def _pos(value, where, ctx):
    if not isinstance(value, list) or len(value) != 2:
        raise ctx.err(where, f"must be a pair [x, y] of lengths, got {value!r}")
    return tuple(_quantity(v, "length", f"{where}[{i}]", ctx) for i, v in enumerate(value))


def _value(kind, value, key, where, ctx, table_kind):
    """Convert one value of the schema kind ``kind``."""
    if kind == "str":
        if not isinstance(value, str):
            raise ctx.err(where, f"must be a string, got {value!r}")
        choices = CHOICES.get((table_kind, key))
        if choices and value not in choices:
            raise ctx.err(where, f"must be one of {', '.join(map(repr, choices))}, got "
                          f"{value!r}{_closest(value, choices)}")
        return str(value)           # (a template's quantity text becomes plain text)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.err(where, f"must be an integer, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ctx.err(where, f"must be true or false, got {value!r}")
        return value
    if kind == "float":
        v = _quantity(value, "dimensionless", where, ctx)
        return v
    if kind.startswith("schedule:"):
        return _schedule(value, kind.split(":")[1], where, ctx)
    if kind == "pos":
        return _pos(value, where, ctx)
    if kind == "span":
        if not isinstance(value, list) or len(value) != 2:
            raise ctx.err(where, f"must be a pair [start, end] of fractions of the channel "
                          f"length, got {value!r}")
        return tuple(_quantity(v, "dimensionless", f"{where}[{i}]", ctx)
                     for i, v in enumerate(value))
    if kind == "cells":
        if isinstance(value, bool):
            raise ctx.err(where, f"must be a positive integer or a table, got {value!r}")
        if isinstance(value, int):
            if value < 1:
                raise ctx.err(where, f"must be >= 1, got {value}")
            return value
        if isinstance(value, dict):
            out = {}
            for k, v in value.items():
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ctx.err(f"{where}.{k}", f"must be a positive integer, got {v!r}")
                out[k] = v
            return out
        raise ctx.err(where, f"must be a positive integer or a table, got {value!r}")
    if kind == "save":
        if isinstance(value, str) and value.strip().lower() == "steps":
            return "steps"
        if isinstance(value, dict):
            for k in value:
                if k not in ("count", "times", "geometric"):
                    raise ctx.err(f"{where}.{k}", f"unknown key{_closest(k, ['count', 'times'])}")
            return value
        if isinstance(value, list):
            return {"times": value}
        raise ctx.err(where, 'must be a table (count = N or times = [...]), a list of times '
                             'or "steps"')
    if kind == "fields":
        if isinstance(value, bool) or (isinstance(value, list)
                                       and all(isinstance(v, str) for v in value)):
            return value
        raise ctx.err(where, "must be true, false or a list of channel names")
    if kind == "plots":
        if isinstance(value, bool) or (isinstance(value, list)
                                       and all(isinstance(v, str) for v in value)):
            return value
        raise ctx.err(where, "must be true, false or a list of plot names")
    if kind == "any":
        return value
    # a physical quantity
    positive = key in ("length", "radius", "compliance", "viscosity", "t_end", "contact_gap",
                       "leak_gap", "height", "width", "modulus", "density", "dt_max",
                       "first_step")
    nonneg = key in ("prewet", "damping_ratio")
    return _quantity(value, kind, where, ctx, positive=positive, nonnegative=nonneg)


def _element_where(kind, table, index, prefix=""):
    name = table.get("name") if isinstance(table, dict) else None
    label = f"{kind} {name!r}" if isinstance(name, str) else f"{kind}[{index}]"
    return prefix + label


def _expand_repeats(data, env, ctx):
    """Expand ``[[repeat]]`` blocks into plain element lists."""
    out = {k: list(v) if isinstance(v, list) else v for k, v in data.items() if k != "repeat"}
    reps = data.get("repeat", [])
    if isinstance(reps, dict):
        reps = [reps]
    if not isinstance(reps, list):
        raise ctx.err("repeat", "must be an array of tables ([[repeat]])")
    for r, block in enumerate(reps):
        where = f"repeat[{r}]"
        if not isinstance(block, dict):
            raise ctx.err(where, "must be a table")
        allowed = {"count", "var", "start", *ELEMENTS}
        for k in block:
            if k not in allowed:
                raise ctx.err(f"{where}.{k}", f"unknown key{_closest(k, allowed)}; allowed: "
                              f"{', '.join(sorted(allowed))}")
        count = _render(block.get("count"), env, f"{where}.count", ctx.path)
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ctx.err(f"{where}.count", f"must be a non-negative integer, got {count!r}")
        var = block.get("var", "i")
        if not isinstance(var, str) or not var.isidentifier():
            raise ctx.err(f"{where}.var", f"must be an identifier, got {var!r}")
        start = block.get("start", 0)
        for k in range(count):
            e = dict(env)
            e[var] = start + k
            e["count"] = count
            for kind in ELEMENTS:
                items = block.get(kind, [])
                if isinstance(items, dict):
                    items = [items]
                for j, item in enumerate(items):
                    if not isinstance(item, dict):
                        raise ctx.err(f"{where}.{kind}[{j}]", "must be a table")
                    w = f"{where} {var}={start + k} {kind}[{j}]"
                    if "when" in item:
                        cond = _render(item["when"], e, f"{w}.when", ctx.path)
                        if isinstance(cond, str):
                            try:
                                cond = bool(_safe_eval(cond, e))
                            except (ValueError, SyntaxError, TypeError) as exc:
                                raise ctx.err(f"{w}.when", str(exc)) from None
                        if not cond:
                            continue
                    rendered = {kk: _render(vv, e, f"{w}.{kk}", ctx.path)
                                for kk, vv in item.items() if kk != "when"}
                    rendered["__origin__"] = w
                    out.setdefault(kind, []).append(rendered)
    return out


def _build(data: dict, path, text: str) -> Scene:
    ctx = _Ctx(path)
    for k in data:
        if k not in TOP:
            raise ctx.err(k, f"unknown section{_closest(k, TOP)}; allowed: {', '.join(sorted(TOP))}")
    params = data.get("params", {})
    if not isinstance(params, dict):
        raise ctx.err("params", "must be a table")
    env = _param_env(params, path)
    data = {k: _render(v, env, k, path) if k in ("network", "run", "output", "defaults", "scene")
            else v for k, v in data.items()}
    data = _expand_repeats(data, env, ctx)
    # element templates outside repeat blocks may use params too
    for kind in ELEMENTS:
        items = data.get(kind, [])
        if isinstance(items, dict):
            items = [items]
        if not isinstance(items, list):
            raise ctx.err(kind, f"must be an array of tables ([[{kind}]])")
        data[kind] = [_render(it, env, kind, path) if "__origin__" not in it else it
                      for it in items]

    scene_meta = data.get("scene", {})
    _check_keys(scene_meta, "scene", "scene", ctx)
    net_table = data.get("network", {})
    _check_keys(net_table, "network", "network", ctx)
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        raise ctx.err("defaults", "must be a table")
    for k, v in defaults.items():
        if k not in _DEFAULTS:
            raise ctx.err(f"defaults.{k}", f"unknown section{_closest(k, _DEFAULTS)}")
        _check_keys(dict(v, **{kk: None for kk, (_, req, _) in SCHEMA[k].items() if req}),
                    k, f"defaults.{k}", ctx)

    visc = _value("viscosity", net_table.get("viscosity", 1e-3), "viscosity",
                  "network.viscosity", ctx, "network")
    kw = {}
    if "contact_gap" in net_table:
        kw["contact_gap"] = _value("length", net_table["contact_gap"], "contact_gap",
                                   "network.contact_gap", ctx, "network")
    try:
        net = Network(viscosity=visc, **kw)
    except NetworkError as exc:
        raise ctx.err("network", str(exc)) from None

    def convert(kind, table, where):
        merged = dict(defaults.get(kind, {}))
        merged.update({k: v for k, v in table.items() if k != "__origin__"})
        _check_keys(merged, kind, where, ctx)
        out = {}
        for key, (vkind, _, default) in SCHEMA[kind].items():
            if key in merged:
                out[key] = _value(vkind, merged[key], key, f"{where}.{key}", ctx, kind)
            elif default is not None:
                out[key] = default
        return out

    def add(kind, fn, conv, where):
        try:
            fn(**conv)
        except NetworkError as exc:
            raise ctx.err(where, _strip_item(str(exc))) from None

    for kind in NODES:
        for i, t in enumerate(data.get(kind, [])):
            where = _element_where(kind, t, i, t.get("__origin__", "") + ": " if "__origin__" in t
                                   else "")
            c = convert(kind, t, where)
            name = c.pop("name")
            if kind == "inlet":
                if ("pressure" in c) == ("flow" in c):
                    raise ctx.err(where, "give exactly one of 'pressure' or 'flow'")
            add(kind, lambda **k: getattr(net, f"add_{kind}")(name, **k), c, where)
    for kind in EDGES:
        for i, t in enumerate(data.get(kind, [])):
            where = _element_where(kind, t, i, t.get("__origin__", "") + ": " if "__origin__" in t
                                   else "")
            c = convert(kind, t, where)
            name, u, v = c.pop("name"), c.pop("from"), c.pop("to")
            for end, nm in (("from", u), ("to", v)):
                if nm not in net.graph.nodes:
                    raise ctx.err(f"{where}.{end}", f"unknown node {nm!r}"
                                  f"{_closest(nm, net.graph.nodes)}")
            if kind in EDGE_ELEMENTS:
                add(kind, lambda **k: EDGE_ELEMENTS[kind].add(net, name, u, v, **k), c, where)
            else:
                add(kind, lambda **k: net.add_channel(name, u, v, **k), c, where)
    for i, t in enumerate(data.get("valve", [])):
        where = _element_where("valve", t, i, t.get("__origin__", "") + ": " if "__origin__" in t
                               else "")
        c = convert("valve", t, where)
        name = c.pop("name")
        ch = c["channel"]
        if ch not in net.edges:
            raise ctx.err(f"{where}.channel", f"unknown channel {ch!r}{_closest(ch, net.edges)}")
        if net.edge(ch)["kind"] != "channel":
            raise ctx.err(f"{where}.channel", f"a valve needs a peeling channel; {ch!r} is a "
                          f"{net.edge(ch)['kind']}")
        if c["control"] not in net.graph.nodes:
            raise ctx.err(f"{where}.control", f"unknown node {c['control']!r}"
                          f"{_closest(c['control'], net.graph.nodes)}")
        add("valve", lambda **k: net.add_valve(name, **k), c, where)
    for i, t in enumerate(data.get("beam", [])):
        where = _element_where("beam", t, i)
        c = convert("beam", t, where)
        name = c.pop("name")
        serp = c.pop("serpentine", None)
        if serp is not None:
            sw = f"{where}.serpentine"
            _check_keys(serp, "serpentine", sw, ctx)
            sc = {k: _value(vk, serp[k], k, f"{sw}.{k}", ctx, "serpentine")
                  for k, (vk, _, _) in SCHEMA["serpentine"].items() if k in serp}
            if sc["inlet"] not in net.graph.nodes:
                raise ctx.err(f"{sw}.inlet", f"unknown node {sc['inlet']!r}"
                              f"{_closest(sc['inlet'], net.graph.nodes)}")
            from .beam import serpentine

            inlet = sc.pop("inlet")
            prefix = sc.pop("prefix", None) or f"{name}_"
            try:
                segs = serpentine(net, prefix, inlet, beam_length=c["length"], **sc)
            except NetworkError as exc:
                raise ctx.err(sw, _strip_item(str(exc))) from None
            c["segments"] = list(c.get("segments") or []) + segs
        add("beam", lambda **k: net.add_beam(name, **k), c, where)
    try:
        net.validate()
    except NetworkError as exc:
        raise ctx.err(None, str(exc)) from None

    run = {}
    rt = data.get("run", {})
    _check_keys(rt, "run", "run", ctx)
    for key, (vkind, _, default) in SCHEMA["run"].items():
        if key in rt:
            run[key] = _value(vkind, rt[key], key, f"run.{key}", ctx, "run")
        elif default is not None:
            run[key] = default
    if "rtol" in run and not (0 < run["rtol"] < 1):
        raise ctx.err("run.rtol", f"must be between 0 and 1, got {run['rtol']:g}")
    if isinstance(run.get("cells"), dict):
        for ch in run["cells"]:
            if ch != "default" and ch not in net.channels:
                raise ctx.err(f"run.cells.{ch}", f"unknown channel{_closest(ch, net.channels)}")
    if "save" in run:
        run["save"] = _save_spec(run["save"], ctx)
    out = {}
    ot = data.get("output", {})
    _check_keys(ot, "output", "output", ctx)
    for key, (vkind, _, default) in SCHEMA["output"].items():
        out[key] = _value(vkind, ot[key], key, f"output.{key}", ctx, "output") if key in ot \
            else default
    if isinstance(out["fields"], list):
        for ch in out["fields"]:
            if ch not in net.channels:
                raise ctx.err("output.fields", f"unknown channel {ch!r}"
                              f"{_closest(ch, net.channels)}")
    return Scene(network=net, run=run, output=out, path=Path(path) if path else None,
                 text=text, name=scene_meta.get("name", Path(path).stem if path else "scene"),
                 description=scene_meta.get("description", ""))


def _save_spec(save, ctx):
    """Checked save specification: explicit times (s), a count over the run, or
    ``"steps"`` (every step's state)."""
    if save == "steps":
        return save
    if "times" in save:
        return {"times": [_quantity(t, "time", f"run.save.times[{i}]", ctx, nonnegative=True)
                          for i, t in enumerate(save["times"])]}
    count = save.get("count", 101)
    if isinstance(count, bool) or not isinstance(count, int) or count < 2:
        raise ctx.err("run.save.count", f"must be an integer >= 2, got {count!r}")
    geo = save.get("geometric", False)
    if not isinstance(geo, bool):
        raise ctx.err("run.save.geometric", f"must be true or false, got {geo!r}")
    return {"count": count, "geometric": geo}


def save_times(spec, t_end):
    """Save times of a run to ``t_end`` from a save specification."""
    import numpy as np

    if spec is None or spec == "steps":
        return spec
    if "times" in spec:
        return [t for t in spec["times"] if t <= t_end]
    n = spec["count"]
    if spec.get("geometric"):
        return list(np.concatenate([[0.0], np.geomspace(t_end * 1e-3, t_end, n - 1)]))
    return list(np.linspace(0.0, t_end, n))


def _strip_item(msg: str) -> str:
    # NetworkError messages start with the item ("channel 'c1': ...") which the scene
    # error already names
    m = re.match(rf"^({'|'.join(ELEMENTS)}) '[^']*'(\.\w+)?: ", msg)
    return msg[m.end():] if m and not m.group(2) else msg


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------

def _schedule_table(s: Schedule):
    if isinstance(s, Function):
        raise SceneError(f"a Python callable schedule ({s!r}) cannot be written to a scene "
                         f"file; use Step, Ramp or Piecewise")
    d = s.to_dict()
    if d["kind"] == "constant":
        return d["value"]
    return d


def save_scene(net: Network, path, run=None, output=None, name=None, description=None) -> None:
    """Write ``net`` (and run/output settings) as a scene file, in SI numbers.

    ``load_scene`` of the file gives back an equal network (round trip).
    """
    import tomli_w

    doc: dict[str, Any] = {}
    if name or description:
        doc["scene"] = {k: v for k, v in (("name", name), ("description", description)) if v}
    doc["network"] = {"viscosity": net.viscosity, "contact_gap": net.contact_gap}
    for n in net.nodes:
        d = net.node(n)
        t = {"name": n}
        if d.get("pos") is not None:
            t["pos"] = list(d["pos"])
        if d["kind"] == "inlet":
            t["flow" if d["control"] == "flow" else "pressure"] = _schedule_table(d["schedule"])
        elif d["kind"] == "outlet":
            t["pressure"] = _schedule_table(d["schedule"])
        elif d["kind"] in NODE_ELEMENTS:
            t.update(NODE_ELEMENTS[d["kind"]].scene_entry(d))
        doc.setdefault(d["kind"], []).append(t)
    for e in net.edges:
        d = net.edge(e)
        u, v = net.ends(e)
        t = {"name": e, "from": u, "to": v}
        if d["kind"] in EDGE_ELEMENTS:
            t.update(EDGE_ELEMENTS[d["kind"]].scene_entry(d))
        else:
            t.update(length=d["length"], radius=d["radius"], compliance=d["compliance"],
                     prewet=d["prewet"], contact_gap=d["contact_gap"],
                     law=d.get("law", "full"))
        doc.setdefault(d["kind"], []).append(t)
    for vname, vd in net.valves.items():
        t = {"name": vname}
        t.update({k: (list(v) if isinstance(v, tuple) else v) for k, v in vd.items()
                  if v is not None and k != "kind"})
        doc.setdefault("valve", []).append(t)
    for bname, bd in net.beams.items():
        t = {"name": bname}
        for k, v in bd.items():
            if v is None or k == "kind":
                continue
            if k == "segments":
                v = [list(s) for s in v]
            t[k] = v
        doc.setdefault("beam", []).append(t)
    if run:
        doc["run"] = {k: v for k, v in run.items() if v is not None}
    if output:
        doc["output"] = dict(output)
    Path(path).write_text(tomli_w.dumps(_plain(doc)))


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if hasattr(x, "item"):
        return x.item()
    return x
