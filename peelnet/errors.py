"""Exception types raised at the boundary of peelnet.

Deep code (numba kernels, the stepper) returns status codes; only the public entry
points raise, and every message names the offending item.
"""

from __future__ import annotations

__all__ = ["PeelnetError", "NetworkError", "SceneError", "SolverError", "ModelRangeWarning"]


class PeelnetError(Exception):
    """Base class of every error peelnet raises on purpose."""


class ModelRangeWarning(UserWarning):
    """A result left the range in which its model holds (a beam bent beyond the small
    deflections of Euler-Bernoulli theory, say): the numbers are what the model says,
    not what the device would do. The message names the element, how far out it went
    and what to change."""


class NetworkError(PeelnetError, ValueError):
    """An invalid network: the message names the node(s) or edge(s) at fault."""


class SceneError(PeelnetError, ValueError):
    """An invalid scene file.

    Parameters
    ----------
    message : str
        What is wrong and which rule was broken.
    path : str, optional
        The scene file.
    key : str, optional
        Dotted key path inside the file (``channel 'c3'.length``).
    line : int, optional
        Line number, when known (TOML syntax errors).
    """

    def __init__(self, message: str, path: str | None = None, key: str | None = None,
                 line: int | None = None):
        self.path, self.key, self.line, self.rule = path, key, line, message
        where = path or "<scene>"
        if line is not None:
            where += f":{line}"
        text = f"{where}: {key}: {message}" if key else f"{where}: {message}"
        super().__init__(text)


class SolverError(PeelnetError, RuntimeError):
    """The time integration or steady solve failed.

    The partial result computed before the failure is attached as ``result``
    (``None`` for steady solves); ``time``, ``step`` and ``worst`` describe where it
    happened when known.
    """

    def __init__(self, message: str, result=None, time: float | None = None,
                 step: float | None = None, worst: str | None = None,
                 residual: float | None = None):
        super().__init__(message)
        self.result = result
        self.time = time
        self.step = step
        self.worst = worst
        self.residual = residual
