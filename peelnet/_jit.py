"""The one place that holds peelnet's numba options.

``cache=True`` so a second process starts without compiling; ``error_model='numpy'``
so a division by zero yields inf/nan (checked by the callers) instead of raising from
deep inside a kernel; no ``fastmath`` (it would change results).

The cache is keyed on *every* input: numba checks only the source file of each cached
function, so a kernel inlined from another module (``kernels.law_at`` into the stepper)
would otherwise stay stale after that module changes -- silently running old machine
code. The cache lives in a folder named after a hash of the sources of every compiled
module (``~/.cache/peelnet/numba/<version>-<hash>``; the base folder is
``PEELNET_CACHE_DIR`` or ``NUMBA_CACHE_DIR`` when set), so a change to any of them
compiles everything afresh (a change to the pure-Python modules does not).
"""

import hashlib
import os
import re
from pathlib import Path

import numba
from numba.core import types as _types

__all__ = ["jit", "cache_dir", "record", "Record", "call_kept"]


#: what marks a module that defines compiled code (a decorator or a jit call)
_DEFINES_COMPILED = re.compile(r"@(?:_?overload|numba\.\w+|jit)\b|\bn?jit\(")


def _compiled_sources(here: Path) -> list:
    """The modules that define compiled code and the constant tables they read: only a
    change to these can make cached code stale. A module that only calls compiled
    functions or makes records (``transient``) is left out, so editing it does not
    recompile everything."""
    out = []
    for p in sorted(here.rglob("*.py")):
        text = p.read_text()
        if p.name in ("_jit.py", "_gapcoef.py") or (
                ("._jit import" in text or "import numba" in text)
                and _DEFINES_COMPILED.search(text)):
            out.append(p)
    return out


def _source_hash() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for p in _compiled_sources(here):
        h.update(str(p.relative_to(here)).encode())
        h.update(p.read_bytes())
    h.update(numba.__version__.encode())
    return h.hexdigest()[:16]


def _configure_cache() -> str | None:
    # NUMBA_CACHE_DIR (or PEELNET_CACHE_DIR) chooses the base folder; the source-hash
    # subfolder is kept either way, or stale inlined kernels would come back
    base = os.environ.get("PEELNET_CACHE_DIR") or os.environ.get("NUMBA_CACHE_DIR") or \
        os.path.join(os.path.expanduser("~"), ".cache", "peelnet", "numba")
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


def _unliteral_calls(disp):
    """Make compiled callers of ``disp`` compile it for the plain types of their
    arguments. By default a call from compiled code with a constant argument
    (``_newton(..., True, True, ...)``, ``_scan(..., -1, ...)``) compiles -- and caches
    -- one more specialisation per distinct literal value: 14 functions twice on the
    single channel, ``_newton`` among them, with every callee linked in again. LLVM
    still folds the constants where it inlines the callee."""
    plain = disp.get_call_template

    def get_call_template(args, kws):
        return plain(tuple(_types.unliteral(a) for a in args),
                     {k: _types.unliteral(v) for k, v in kws.items()})

    disp.get_call_template = get_call_template
    return disp


def jit(func=None, **overrides):
    """``numba.njit`` with peelnet's options; usable bare or with keyword overrides.
    Calls from compiled code compile one specialisation for the plain argument types
    (no per-literal copies, see :func:`_unliteral_calls`)."""
    options = dict(cache=True, nogil=True, error_model="numpy")
    options.update(overrides)
    if func is None:
        return lambda f: _unliteral_calls(numba.njit(**options)(f))
    return _unliteral_calls(numba.njit(**options)(func))


# ---------------------------------------------------------------------------------------
# records passed between compiled functions
# ---------------------------------------------------------------------------------------
# A namedtuple of arrays is passed to a compiled function by value, every array as its
# own reference: ~60 ns per array per call (measured, numba 0.68), so a call taking the
# 49-array kernel table costs ~3 us -- more than the work of a 64-cell residual. Inside
# the time loop the tables are therefore converted once, at entry, to numba structrefs
# with the same fields (one reference per call: ~40 ns whatever the size). The compiled
# helpers read fields by name, so the same source works on both.

from numba.experimental import structref as _structref  # noqa: E402
from numba.extending import overload as _overload  # noqa: E402


@_structref.register
class RecordType(_types.StructRef):
    """The numba type of a record: a structref with a namedtuple's fields."""

    def preprocess_fields(self, fields):
        return tuple((name, _types.unliteral(typ)) for name, typ in fields)


def as_struct(nt):
    """Compiled code only: a structref record holding the fields of namedtuple ``nt``
    (the same arrays, not copies)."""
    raise NotImplementedError("as_struct is only available in compiled code")


@_overload(as_struct, inline="never")
def _as_struct_impl(nt):
    if isinstance(nt, RecordType):
        return lambda nt: nt          # already a record (converted in Python)
    if not isinstance(nt, _types.BaseNamedTuple):
        return None
    rec = RecordType(list(zip(nt.fields, nt.types)))
    src = ("def impl(nt):\n    st = structref.new(rec)\n"
           + "".join(f"    st.{f} = nt.{f}\n" for f in nt.fields) + "    return st\n")
    ns = {"structref": _structref, "rec": rec}
    exec(compile(src, "<peelnet as_struct>", "exec"), ns)  # noqa: S102 - generated, fixed
    return ns["impl"]


class Record(_structref.StructRefProxy):
    """A record seen from Python: opaque, made by :func:`record` and passed to compiled
    functions in place of its namedtuple."""


_structref.define_boxing(RecordType, Record)


@jit
def _record_of(nt):
    return as_struct(nt)


def record(nt) -> Record:
    """The record of namedtuple ``nt`` (its arrays, not copies), for passing to compiled
    functions from Python. A namedtuple argument is unboxed array by array on every
    call, and every compiled function taking one carries that unboxing code and is
    compiled apart from the version taking the record (``kernels.assemble`` was
    compiled twice); a record is one reference, and its converter is compiled once per
    namedtuple type (one converter for a tuple of tables measured slower to compile)."""
    return _record_of(nt)


def call_kept(memo: dict, disp, *args):
    """``disp(*args)``, through the entry point of the compiled overload the first call
    dispatched to, kept in ``memo`` (a system's memo): later calls skip numba's typing
    of every argument (5-10 us a call with a record among them, ~20 us for the time
    loop's fifteen). Only for call sites whose argument types are fixed by their
    construction -- the system's records and arrays it makes itself (float64 or int64,
    C order): an entry point does not check them. A TypeError from it (another type
    after all) falls back to the dispatcher."""
    ep = memo.get(disp)
    if ep is not None:
        try:
            return ep(*args)
        except TypeError:
            memo.pop(disp, None)
    out = disp(*args)
    cres = disp.overloads.get(tuple(disp.typeof_pyval(a) for a in args))
    if cres is not None:
        memo[disp] = cres.entry_point
    return out
