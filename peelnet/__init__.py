"""peelnet: viscous peeling in networks of soft microchannels.

Build a :class:`Network`, solve it with :func:`steady` or :func:`simulate`, read the
:class:`Result`. SI units throughout (pint quantities and strings like ``"20 mm"`` are
accepted). See ``DESIGN.md``-derived docs in the README.
"""

__version__ = "0.1.0"

from .errors import NetworkError, PeelnetError, SceneError, SolverError
from .gap import DEFAULT_CONTACT_GAP, G, GapLaw, thin_gap_flux
from .network import Network
from .results import EventTable, Result, load
from .schedules import Constant, Function, Piecewise, Ramp, Step
from .transient import Options, Stepper, simulate
from .steady_state import SteadySolution, steady

__all__ = [
    "Network", "steady", "simulate", "load", "Result", "SteadySolution", "EventTable",
    "Options", "Stepper", "Step", "Ramp", "Piecewise", "Constant", "Function", "GapLaw", "G",
    "thin_gap_flux", "DEFAULT_CONTACT_GAP", "PeelnetError", "NetworkError", "SceneError",
    "SolverError", "__version__",
]
