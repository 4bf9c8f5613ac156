"""peelnet: viscous peeling in networks of soft microchannels.

Build a :class:`Network`, solve it with :func:`steady` or :func:`simulate`, read the
:class:`Result`. SI units throughout (pint quantities and strings like ``"20 mm"`` are
accepted). See ``DESIGN.md``-derived docs in the README.
"""

__version__ = "0.1.0"

from .errors import ModelRangeWarning, NetworkError, PeelnetError, SceneError, SolverError
from .gap import DEFAULT_CONTACT_GAP, G, GapLaw, thin_gap_flux
from .network import Network
from .results import EventTable, Result, load
from .schedules import Constant, Function, Piecewise, Ramp, Step
from .steady_state import SteadySolution, steady

# The transient machinery (stepper, its compiled kernels), scenes, fits, beams and sweeps
# are imported on first use, so that a steady-only script never loads them.
_LAZY = {
    "simulate": "transient", "Stepper": "transient", "Options": "transient",
    "load_scene": "scene", "save_scene": "scene", "parse_scene": "scene", "Scene": "scene",
    "fit_valve": "valves", "Beam": "beam", "serpentine": "beam",
    "fit_slope_per_pressure": "beam", "sweep": "sweeps", "fit_compliance": "calibrate",
    "fit_flow_curve": "calibrate", "fit_steady_flows": "calibrate",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'peelnet' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "Network", "steady", "simulate", "load", "Result", "SteadySolution", "EventTable",
    "Options", "Stepper", "Step", "Ramp", "Piecewise", "Constant", "Function", "GapLaw", "G",
    "thin_gap_flux", "DEFAULT_CONTACT_GAP", "PeelnetError", "NetworkError", "SceneError",
    "SolverError", "ModelRangeWarning", "__version__", *_LAZY,
]
