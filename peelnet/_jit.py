"""The one place that holds peelnet's numba options.

``cache=True`` so a second process starts without compiling; ``error_model='numpy'``
so a division by zero yields inf/nan (checked by the callers) instead of raising from
deep inside a kernel; no ``fastmath`` (it would change results).

The cache is keyed on *every* input: numba checks only the source file of each cached
function, so a kernel inlined from another module (``kernels.law_at`` into the stepper)
would otherwise stay stale after that module changes -- silently running old machine
code. Unless ``NUMBA_CACHE_DIR`` is set, the cache lives in a folder named after a hash
of all peelnet sources (``~/.cache/peelnet/numba/<version>-<hash>``, or the folder in
``PEELNET_CACHE_DIR``), so any change to the package compiles everything afresh.
"""

import hashlib
import os
from pathlib import Path

import numba

__all__ = ["jit", "cache_dir"]


def _source_hash() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for p in sorted(here.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    h.update(numba.__version__.encode())
    return h.hexdigest()[:16]


def _configure_cache() -> str | None:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return os.environ["NUMBA_CACHE_DIR"]
    base = os.environ.get("PEELNET_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "peelnet", "numba")
    from . import __version__

    path = os.path.join(base, f"{__version__}-{_source_hash()}")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:  # pragma: no cover - unwritable home: numba's default place
        return None
    numba.config.CACHE_DIR = path
    return path


#: Folder of the compiled-kernel cache of this peelnet source tree.
cache_dir = _configure_cache()


def jit(func=None, **overrides):
    """``numba.njit`` with peelnet's options; usable bare or with keyword overrides."""
    options = dict(cache=True, nogil=True, error_model="numpy")
    options.update(overrides)
    if func is None:
        return lambda f: numba.njit(**options)(f)
    return numba.njit(**options)(func)
