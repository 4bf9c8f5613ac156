"""Boundary schedules: pressure or flow rate as a function of time.

Every schedule except :class:`Function` is a piecewise-linear table with possible jumps,
stored as knots ``t_k`` with the value just before (``left``) and just after
(``right``) each knot. The stepper evaluates tables inside compiled code and lands
exactly on every knot (its *breakpoints*); an implicit step ending at a knot uses the
left value, the next step the right one, so a :class:`Step` switches exactly at its time.
Arbitrary Python callables are wrapped in :class:`Function` and evaluated from Python
at the end of each step attempt; their declared breakpoints are landed on like knots,
and undeclared jumps are located by bisection on the callable (see :class:`Function`).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from .units import to_si

__all__ = ["Schedule", "Constant", "Step", "Ramp", "Piecewise", "Function", "as_schedule",
           "JUMP_FRACTION"]

#: An undeclared jump of a callable is looked for when its value changes across a step
#: by more than this fraction of the boundary's scale (the largest magnitude it or, for
#: pressures, any prescribed pressure takes over the run).
JUMP_FRACTION = 1e-3


class Schedule:
    """Base class. Subclasses define ``knots`` (times, left, right) or ``func``."""

    #: knot times (s), values just before and just after each knot
    times: np.ndarray
    left: np.ndarray
    right: np.ndarray

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """Times at which the schedule or its slope jumps; the stepper lands on them."""
        return tuple(float(t) for t in self.times)

    @property
    def is_table(self) -> bool:
        return True

    def __call__(self, t: float, side: str = "right") -> float:
        """Value at time ``t``; at a knot, ``side`` picks the limit from the left/right."""
        return table_value(self.times, self.left, self.right, float(t), side == "left")

    def values(self, ts, side: str = "right") -> np.ndarray:
        """Values at many times at once (saved states: one call per batch, not per time);
        equal to ``[self(t, side) for t in ts]``."""
        ts = np.asarray(ts, float)
        if ts.size <= 4:          # a few times (a start, a reached state): the scalar path
            return np.array([table_value(self.times, self.left, self.right, float(t),
                                         side == "left") for t in ts.ravel()]).reshape(ts.shape)
        return table_values(self.times, self.left, self.right, ts, side == "left")

    def max_abs(self, t_end=None) -> float:
        """Largest magnitude the schedule takes (for pressure scales); a table takes its
        extremes at its knots, so ``t_end`` is not needed."""
        return float(max(np.max(np.abs(self.left)), np.max(np.abs(self.right))))

    def to_dict(self) -> dict:
        raise NotImplementedError

    def __eq__(self, other):
        return (type(self) is type(other) and self.to_dict() == other.to_dict())

    def __hash__(self):
        return hash(repr(self.to_dict()))


def table_value(times, left, right, t: float, from_left: bool) -> float:
    """Evaluate a knot table (pure Python twin of :func:`peelnet.kernels.schedule_value`)."""
    n = len(times)
    if t < times[0] or (from_left and t == times[0]):
        return float(left[0])
    if t > times[n - 1] or (not from_left and t == times[n - 1]):
        return float(right[n - 1])
    k = int(np.searchsorted(times, t, side="right")) - 1
    if t == times[k]:
        return float(left[k] if from_left else right[k])
    t0, t1 = times[k], times[k + 1]
    v0, v1 = right[k], left[k + 1]
    return float(v0 + (v1 - v0) * (t - t0) / (t1 - t0))


def table_values(times, left, right, ts, from_left: bool) -> np.ndarray:
    """:func:`table_value` at every time of ``ts`` (vectorised, the same values)."""
    times, left, right = (np.asarray(x, float) for x in (times, left, right))
    ts = np.asarray(ts, float)
    n = times.size
    k = np.clip(np.searchsorted(times, ts, side="right") - 1, 0, max(n - 2, 0))
    if n > 1:
        t0, t1 = times[k], times[k + 1]
        out = right[k] + (left[k + 1] - right[k]) * (ts - t0) / (t1 - t0)
    else:
        out = np.full(ts.shape, right[0])
    at = np.clip(np.searchsorted(times, ts, side="left"), 0, n - 1)
    knot = times[at] == ts
    out = np.where(knot, left[at] if from_left else right[at], out)
    out = np.where((ts < times[0]) | (from_left & (ts == times[0])), left[0], out)
    out = np.where((ts > times[-1]) | ((not from_left) & (ts == times[-1])), right[-1], out)
    return out


def _checked(value, quantity, what):
    v = to_si(value, quantity, what)
    if not math.isfinite(v):
        raise ValueError(f"{what}: must be finite, got {v}")
    return v


class Constant(Schedule):
    """A constant value."""

    def __init__(self, value, quantity: str = "pressure", what: str = "constant value"):
        self.value = _checked(value, quantity, what)
        self.quantity = quantity
        self.times = np.array([0.0])
        self.left = np.array([self.value])
        self.right = np.array([self.value])

    @property
    def breakpoints(self):
        return ()

    def to_dict(self):
        return {"kind": "constant", "value": self.value}

    def __repr__(self):
        return f"Constant({self.value:g})"


class Step(Schedule):
    """``initial`` before ``time``, ``value`` from ``time`` on."""

    def __init__(self, time, value, initial=0.0, quantity: str = "pressure"):
        self.time = _checked(time, "time", "Step time")
        self.value = _checked(value, quantity, "Step value")
        self.initial = _checked(initial, quantity, "Step initial")
        self.quantity = quantity
        self.times = np.array([self.time])
        self.left = np.array([self.initial])
        self.right = np.array([self.value])

    def to_dict(self):
        return {"kind": "step", "time": self.time, "value": self.value, "initial": self.initial}

    def __repr__(self):
        return f"Step(time={self.time:g}, value={self.value:g}, initial={self.initial:g})"


class Ramp(Schedule):
    """``initial`` until ``start``, linear to ``value`` at ``end``, then constant."""

    def __init__(self, start, end, value, initial=0.0, quantity: str = "pressure"):
        self.start = _checked(start, "time", "Ramp start")
        self.end = _checked(end, "time", "Ramp end")
        if not self.end > self.start:
            raise ValueError(f"Ramp: end ({self.end:g} s) must be after start ({self.start:g} s)")
        self.value = _checked(value, quantity, "Ramp value")
        self.initial = _checked(initial, quantity, "Ramp initial")
        self.quantity = quantity
        self.times = np.array([self.start, self.end])
        self.left = np.array([self.initial, self.value])
        self.right = self.left.copy()

    def to_dict(self):
        return {"kind": "ramp", "start": self.start, "end": self.end, "value": self.value,
                "initial": self.initial}

    def __repr__(self):
        return (f"Ramp(start={self.start:g}, end={self.end:g}, value={self.value:g}, "
                f"initial={self.initial:g})")


class Piecewise(Schedule):
    """Values at given times, joined linearly (``"linear"``) or held (``"previous"``).

    Before the first time the first value holds; after the last, the last value.
    """

    def __init__(self, times: Sequence, values: Sequence, interpolation: str = "linear",
                 quantity: str = "pressure"):
        if interpolation not in ("linear", "previous"):
            raise ValueError(f"Piecewise: interpolation must be 'linear' or 'previous', "
                             f"got {interpolation!r}")
        t = np.array([_checked(x, "time", f"Piecewise times[{i}]") for i, x in enumerate(times)])
        v = np.array([_checked(x, quantity, f"Piecewise values[{i}]")
                      for i, x in enumerate(values)])
        if t.size == 0 or t.size != v.size:
            raise ValueError(f"Piecewise: need as many times as values (>= 1), got {t.size} "
                             f"and {v.size}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("Piecewise: times must be strictly increasing")
        self.interpolation = interpolation
        self.quantity = quantity
        self.times = t
        if interpolation == "linear":
            self.left, self.right = v.copy(), v.copy()
        else:
            self.right = v.copy()
            self.left = np.concatenate([[v[0]], v[:-1]])
        self._values = v

    def to_dict(self):
        return {"kind": "piecewise", "times": self.times.tolist(),
                "values": self._values.tolist(), "interpolation": self.interpolation}

    def __repr__(self):
        return f"Piecewise({self.times.tolist()}, {self._values.tolist()}, {self.interpolation!r})"


class Function(Schedule):
    """An arbitrary Python callable ``t -> value`` (SI), with optional breakpoints.

    Parameters
    ----------
    func : callable
        ``t -> value`` in SI (or a pint quantity / string with units).
    breakpoints : sequence of float, optional
        Times where the callable jumps (or its slope does). The stepper lands on them;
        at a breakpoint the value from the left is ``func`` one float below it, the
        value from the right ``func`` one float above (so ``t > 0.01`` and ``t >= 0.01``
        both jump at 0.01). A jump restarts the run consistently (cell volumes kept).
        Undeclared jumps are detected as well: a change of more than
        ``JUMP_FRACTION`` of the boundary's scale across a step is bisected on the
        callable; a jump found that way is handled as a declared one.
    max_step : float, optional
        Longest step the stepper takes while this callable drives a boundary (s).
        Guarantee: every excursion of the callable that lasts at least ``max_step``
        contains a step end, so it is seen and (above the jump threshold) its edges are
        located. Without it a pulse shorter than the current step can pass unseen.
    quantity, what : str
        The physical quantity (units) and the name used in messages.

    The callable is probed at ``t = 0`` when wrapped, so a callable that raises or
    returns a non-finite value is reported where it was given.
    """

    def __init__(self, func: Callable[[float], float], breakpoints: Sequence[float] = (),
                 quantity: str = "pressure", what: str = "schedule", max_step=None):
        if not callable(func):
            raise TypeError(f"{what}: expected a callable t -> value, got {func!r}")
        self.func = func
        self.quantity = quantity
        self.what = what
        bps = []
        for i, b in enumerate(breakpoints):
            v = _checked(b, "time", f"{what}: breakpoints[{i}]")
            bps.append(v)
        self._bp = tuple(sorted(set(bps)))
        if max_step is not None:
            max_step = _checked(max_step, "time", f"{what}: max_step")
            if not max_step > 0:
                raise ValueError(f"{what}: max_step must be > 0, got {max_step:g} s")
        self.max_step = max_step
        self.evaluate(0.0)  # probe

    def evaluate(self, t: float) -> float:
        """Call the function at ``t``; raise ``ValueError`` naming it on failure."""
        try:
            v = self.func(float(t))
        except Exception as exc:  # the user's code: report it, do not hide the type
            raise ValueError(f"{self.what}: the callable raised {type(exc).__name__} at "
                             f"t = {t:g} s: {exc}") from exc
        v = to_si(v, self.quantity, f"{self.what} at t = {t:g} s")
        if not math.isfinite(v):
            raise ValueError(f"{self.what}: the callable returned {v} at t = {t:g} s")
        return v

    def limit(self, t: float, side: str) -> float:
        """The value just left (``side="left"``) or right of ``t``: the callable one float
        away from ``t``."""
        return self.evaluate(math.nextafter(float(t), -math.inf if side == "left"
                                            else math.inf))

    @property
    def breakpoints(self):
        return self._bp

    @property
    def is_table(self) -> bool:
        return False

    def __call__(self, t: float, side: str = "right") -> float:
        if float(t) in self._bp:
            return self.limit(t, side)
        return self.evaluate(t)

    def values(self, ts, side: str = "right") -> np.ndarray:
        """The callable at each time of ``ts`` (one Python call per time)."""
        return np.array([self(t, side) for t in np.asarray(ts, float)], dtype=float)

    def jumps_at(self, t: float) -> bool:
        """Do the one-sided values differ at ``t``?"""
        return self.limit(t, "left") != self.limit(t, "right")

    def max_abs(self, t_end=None) -> float:
        """Largest magnitude seen at ``t = 0``, on both sides of every breakpoint and, with
        ``t_end``, on 2001 equally spaced times of ``[0, t_end]`` (a sample: an
        excursion between samples can be missed; give ``pressure_scale=`` to
        :func:`peelnet.simulate` when it matters)."""
        ts = [0.0] + list(self._bp)
        vals = [abs(self.evaluate(0.0))]
        for b in self._bp:
            vals += [abs(self.limit(b, "left")), abs(self.limit(b, "right"))]
        if t_end is not None and t_end > 0:
            vals += [abs(self.evaluate(float(t))) for t in np.linspace(0.0, t_end, 2001)]
        del ts
        return float(max(vals))

    def to_dict(self):
        return {"kind": "function", "repr": repr(self.func), "breakpoints": list(self._bp),
                "max_step": self.max_step}

    def __eq__(self, other):
        return isinstance(other, Function) and other.func is self.func and \
            other._bp == self._bp and other.max_step == self.max_step

    def __hash__(self):
        return id(self.func)

    def __repr__(self):
        extra = f", breakpoints={list(self._bp)}" if self._bp else ""
        extra += f", max_step={self.max_step:g}" if self.max_step else ""
        return f"Function({self.func!r}{extra})"


def as_schedule(value, quantity: str, what: str) -> Schedule:
    """Turn user input (number, quantity, string, schedule or callable) into a Schedule."""
    if isinstance(value, Schedule):
        return value
    if callable(value) and not hasattr(value, "magnitude"):
        return Function(value, quantity=quantity, what=what)
    return Constant(to_si(value, quantity, what), quantity=quantity, what=what)


def schedule_from_dict(d: dict, quantity: str) -> Schedule:
    """Inverse of ``Schedule.to_dict`` for table schedules."""
    kind = d["kind"]
    if kind == "constant":
        return Constant(d["value"], quantity)
    if kind == "step":
        return Step(d["time"], d["value"], d.get("initial", 0.0), quantity)
    if kind == "ramp":
        return Ramp(d["start"], d["end"], d["value"], d.get("initial", 0.0), quantity)
    if kind == "piecewise":
        return Piecewise(d["times"], d["values"], d.get("interpolation", "linear"), quantity)
    raise ValueError(f"cannot rebuild a schedule of kind {kind!r}")
