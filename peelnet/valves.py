"""Valves, by layer (this module gathers their public names):

* :mod:`peelnet.elements.valve` -- the element: parameters, law, closed forms
  (:func:`closing_pressure`, :func:`footprint`, ``CLOSED_AT`` / ``OPENED_AT``);
* :mod:`peelnet.valve_cells` -- what it adds to a discretisation;
* :mod:`peelnet.valve_steady` -- the steady column solve (:class:`ValveColumn`);
* :func:`peelnet.calibrate.fit_valve` -- its coupling fitted to measured flows.
"""

from __future__ import annotations

from .calibrate import fit_valve
from .elements.valve import (CLOSED_AT, DEFAULT_LEAK_GAP, OPENED_AT, add_valve,
                             closing_pressure, footprint, valve_law)
from .valve_steady import ValveColumn, steady_columns

__all__ = ["DEFAULT_LEAK_GAP", "footprint", "closing_pressure", "steady_columns",
           "ValveColumn", "fit_valve", "CLOSED_AT", "OPENED_AT", "add_valve", "valve_law"]
