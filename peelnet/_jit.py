"""The one place that holds peelnet's numba options.

``cache=True`` so a second process starts without compiling; ``error_model='numpy'``
so a division by zero yields inf/nan (checked by the callers) instead of raising from
deep inside a kernel; no ``fastmath`` (it would change results).
"""

import numba

__all__ = ["jit"]


def jit(func=None, **overrides):
    """``numba.njit`` with peelnet's options; usable bare or with keyword overrides."""
    options = dict(cache=True, nogil=True, error_model="numpy")
    options.update(overrides)
    if func is None:
        return lambda f: numba.njit(**options)(f)
    return numba.njit(**options)(func)
