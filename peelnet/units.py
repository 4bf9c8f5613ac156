"""SI conversion of user input: floats, pint quantities and strings such as ``"20 mm"``.

peelnet computes in SI throughout. Bare numbers are taken as SI; pint quantities (and
strings, parsed with pint) are converted and their dimension is checked. pint is only
imported when a quantity or a string is actually met, so plain-float users do not pay
its import time.
"""

from __future__ import annotations

import math
import re
import numbers
import threading
from typing import Callable

__all__ = ["ureg", "to_si", "check_number", "UNITS", "format_si", "si_prefix", "axis_unit"]

#: SI unit of each physical quantity peelnet takes as input.
UNITS = {
    "length": "m",
    "pressure": "Pa",
    "time": "s",
    "viscosity": "Pa*s",
    "compliance": "m**2/Pa",
    "flow": "m**3/s",
    "volume": "m**3",
    "volume_compliance": "m**3/Pa",
    "conductance": "m**3/(Pa*s)",
    "modulus": "Pa",
    "density": "kg/m**3",
    "dimensionless": "",
    "slope_per_pressure": "1/Pa",
    "force_per_length": "N/m",
    "memory": "byte",
}

_UREG = None
_UREG_LOCK = threading.Lock()


def ureg():
    """The shared pint ``UnitRegistry`` (created on first use, once, also when threads
    ask at the same time: quantities of two registries cannot be mixed)."""
    global _UREG
    if _UREG is None:
        with _UREG_LOCK:
            if _UREG is None:
                import pint

                try:  # parsed definitions cached on disk: ~30 ms instead of ~250 ms
                    reg = pint.UnitRegistry(cache_folder=":auto:")
                except Exception:  # pragma: no cover - unwritable cache folder
                    reg = pint.UnitRegistry()
                # Engineering spellings that scene files use.
                reg.define("bar_gauge = bar")
                _UREG = reg
    return _UREG


def _is_quantity(value) -> bool:
    return hasattr(value, "magnitude") and hasattr(value, "units") and hasattr(value, "to")


def to_si(value, quantity: str, what: str, error: Callable[[str], Exception] = ValueError) -> float:
    """Convert ``value`` to a float in the SI unit of ``quantity``.

    Parameters
    ----------
    value : float, int, str or pint.Quantity
        Bare numbers are SI. Strings are parsed with pint (``"20 mm"``).
    quantity : str
        A key of :data:`UNITS` (``"length"``, ``"pressure"``, ...).
    what : str
        Name of the input, used in error messages (``"channel 'c1'.length"``).
    error : callable
        Exception factory taking the message (``NetworkError`` in the builder).

    Raises
    ------
    error
        Wrong type, wrong dimension or an unparsable string.
    """
    unit = UNITS[quantity]
    if isinstance(value, bool):
        raise error(f"{what}: expected a number or a quantity in {unit or 'dimensionless'}, "
                    f"got {value!r}")
    if isinstance(value, numbers.Real):
        return float(value)
    if type(value) is QuantityText:     # (a template's result: its quantity, not its text)
        return _quantity_to_si(value.quantity, quantity, what, error, text=str(value))
    if isinstance(value, str):
        # scene files repeat the same strings thousands of times ("20 mm" in a 10^4
        # channel array): parse each (string, quantity) once; errors are not cached
        hit = _STR_CACHE.get((value, quantity))
        if hit is not None:
            return hit
        out = _str_to_si(value, quantity, what, error)
        if len(_STR_CACHE) > 65536:
            _STR_CACHE.clear()
        _STR_CACHE[(value, quantity)] = out
        return out
    return _quantity_to_si(value, quantity, what, error)


_STR_CACHE: dict = {}


class QuantityText(str):
    """The text of a quantity that a scene template computed (``"0.003 m"``), carrying
    that quantity: :func:`to_si` converts it without parsing the text again (~110 us
    a parse; a 10^4-element repeat writes 2 x 10^4 positions)."""

    def __new__(cls, text: str, quantity):
        out = super().__new__(cls, text)
        out.quantity = quantity
        return out

    def __reduce__(self):
        return (str, (str(self),))       # a copy or a pickle is the plain text


#: an exponent written in a quantity string: pint evaluates ``9**9**9`` exactly (a
#: 370-million-digit integer, minutes) before anything could check it
_POWER = re.compile(r"(\*\*|\^)\s*\(?\s*([+-]?[\d.]+(?:[eE][+-]?\d+)?)")
MAX_EXPONENT = 1000.0


def parse_quantity(text: str):
    """``pint`` quantity of a string, refusing exponents above ``MAX_EXPONENT`` and
    chained powers (``a**b**c``) first (ValueError)."""
    for m in _POWER.finditer(text):
        try:
            e = float(m.group(2))
        except ValueError:
            continue
        if abs(e) > MAX_EXPONENT or _POWER.match(text, m.end()) or \
                re.match(r"\s*(\*\*|\^)", text[m.end():]):
            raise ValueError(f"{text!r}: a power is too large (an exponent above "
                             f"{MAX_EXPONENT:g}, or powers of powers)")
    return ureg().Quantity(text)


def _str_to_si(value, quantity, what, error):
    try:
        q = parse_quantity(value)
    except Exception as exc:  # noqa: BLE001 - pint's parser raises many kinds on junk
        # ('0/0' ZeroDivisionError, '/' AssertionError, ...): all mean "cannot read"
        reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise error(f"{what}: cannot read {value!r} as a quantity ({reason})") from None
    return _quantity_to_si(q, quantity, what, error, text=value)


def _shown(value, text=None) -> str:
    """How an input appears in a message: the user's own string when there was one."""
    if text is not None:
        return text
    try:
        return f"{value:~P}"
    except Exception:  # noqa: BLE001 - a quantity pint cannot print (huge integers)
        return f"a {type(value).__name__}"


def _quantity_to_si(value, quantity, what, error, text=None):
    unit = UNITS[quantity]
    if _is_quantity(value):
        import pint

        try:
            if not unit:
                return float(value.to("dimensionless").magnitude)
            return float(value.to(unit).magnitude)
        except pint.errors.DimensionalityError:
            raise error(f"{what}: expected a {quantity} (in {unit or 'dimensionless'}), "
                        f"got {_shown(value, text)} which is {value.dimensionality}") from None
        except (TypeError, ValueError, ArithmeticError) as exc:
            raise error(f"{what}: cannot use {_shown(value, text)}: {exc}") from None
    if hasattr(value, "__float__") and not hasattr(value, "__len__"):
        try:
            return float(value)
        except (TypeError, ValueError):
            pass
    raise error(f"{what}: expected a number or a quantity in {unit or 'dimensionless'}, "
                f"got {type(value).__name__} {value!r}")


def check_number(x: float, what: str, error: Callable[[str], Exception] = ValueError, *,
                 positive: bool = False, nonnegative: bool = False, unit: str = "",
                 maximum: float | None = None) -> float:
    """Check that ``x`` is finite (and positive / non-negative / bounded when asked)."""
    shown = f"{x:g} {unit}".rstrip()
    if not math.isfinite(x):
        raise error(f"{what}: must be finite, got {shown}")
    if positive and not x > 0:
        raise error(f"{what}: must be > 0, got {shown}")
    if nonnegative and not x >= 0:
        raise error(f"{what}: must be >= 0, got {shown}")
    if maximum is not None and x > maximum:
        raise error(f"{what}: must be <= {maximum:g} {unit}".rstrip() + f", got {shown}")
    return x


# -- display: one unit convention for tables, messages and plots -------------------------

#: SI prefixes from femto to tera, ASCII (``u`` for micro) so that a printed value can be
#: pasted back into a scene file ("764 mPa", "0.5 uL/s" are what pint reads there)
SI_PREFIXES = ((1e-15, "f"), (1e-12, "p"), (1e-9, "n"), (1e-6, "u"), (1e-3, "m"),
               (1.0, ""), (1e3, "k"), (1e6, "M"), (1e9, "G"), (1e12, "T"))

#: units shown in another (still SI-derived) unit than they are computed in: volumes in
#: litres and flows in litres per second, like the inputs ("0.5 uL/s"); a prefix on m^3
#: would be cubed (1 mm^3 = 1e-9 m^3), which nobody reads at a glance
_DISPLAY = {"m^3/s": ("L/s", 1e3), "m**3/s": ("L/s", 1e3), "m^3": ("L", 1e3),
            "m**3": ("L", 1e3)}


def _display(unit: str):
    return _DISPLAY.get(unit, (unit, 1.0))


def si_prefix(magnitude: float):
    """``(factor, prefix)`` putting ``|magnitude|`` in ``[1, 1000)`` (f .. T).

    Outside the prefixed range (and for 0, nan and inf) the unprefixed unit:
    ``(1.0, "")``.
    """
    m = abs(float(magnitude))
    if not (math.isfinite(m) and SI_PREFIXES[0][0] <= m < 1000 * SI_PREFIXES[-1][0]):
        return 1.0, ""
    return [(f, pre) for f, pre in SI_PREFIXES if m >= f][-1]


def format_si(value: float, unit: str, sig: int = 3) -> str:
    """``value`` (in the SI ``unit``) as a string with an SI prefix chosen by magnitude
    and ``sig`` significant figures: ``format_si(7.63897e-4, "Pa") == "764 uPa"``,
    ``format_si(1e-9, "m^3/s") == "1 uL/s"``, ``format_si(30e3, "Pa") == "30 kPa"``.

    Volumes are shown in litres and flows in litres per second (the inputs' ``uL/s``).
    Trailing zeros are dropped. Values beyond the prefixes (below 1e-15 or from 1e15 on
    after the unit's display factor) use an exponent, ``"2.5e-18 Pa"``, and so does a
    bare number (``unit=""``: a prefix letter would read as a unit).
    """
    shown, mult = _display(unit)
    x = float(value) * mult
    if not math.isfinite(x) or x == 0:
        return f"{0 if x == 0 else x} {shown}".rstrip()
    x = float(f"{x:.{sig}g}")          # 999.7 -> 1000, which takes the next prefix
    m = abs(x)
    if not shown or not (SI_PREFIXES[0][0] <= m < 1000 * SI_PREFIXES[-1][0]):
        return f"{x:.{sig}g} {shown}".rstrip()
    f, pre = si_prefix(x)
    mant = x / f
    decimals = max(sig - 1 - int(math.floor(math.log10(abs(mant)) + 1e-12)), 0)
    num = f"{mant:.{decimals}f}"
    if "." in num:
        num = num.rstrip("0").rstrip(".")
    return f"{num} {pre}{shown}"


def axis_unit(values, unit: str):
    """``(multiplier, label)`` for plotting ``values`` (SI ``unit``; an array, or a list
    of arrays of any shapes) on one axis: the prefix that puts the largest finite
    magnitude in ``[1, 1000)``; ``values * multiplier``
    are then in ``label`` (``axis_unit([0, 2e4], "Pa") == (1e-3, "kPa")``)."""
    import numpy as np

    shown, mult = _display(unit)
    if isinstance(values, (list, tuple)):       # arrays of different lengths
        parts = [np.ravel(np.asarray(x, float)) for x in values]
        v = np.concatenate(parts) if parts else np.zeros(0)
    else:
        v = np.ravel(np.asarray(values, float))
    v = np.abs(v) * mult
    v = v[np.isfinite(v)]
    top = float(v.max()) if v.size else 0.0
    f, pre = si_prefix(top)
    return mult / f, f"{pre}{shown}"
