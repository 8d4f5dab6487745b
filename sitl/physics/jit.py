"""The one switch between compiled and interpreted physics.

Every physics kernel in ``sitl/physics/`` is written once, as plain Python on scalars and
NumPy arrays, and decorated with :func:`kernel`. With numba the kernel is compiled and
cached on disk; with ``NUMBA_DISABLE_JIT=1`` in the environment the very same functions
run interpreted, which is the reference the tests compare with.

numba's cache is keyed per source file, so a kernel that inlines a constant or a
function from another module would keep a stale compiled copy when only that other
module changes. The cache directory is therefore named after a hash of the sources of
every ``sitl/physics/`` module (subfolders included) that defines kernels (and the
modules whose constants they use): any change to the physics starts a fresh cache, a
change to the command line does not.
"""

import hashlib
import os
from pathlib import Path

import numba

_CONSTANT_MODULES = ("state.py", "controls.py", "environment/__init__.py", "jit.py")
"""Modules without kernels whose constants kernels compile in."""


def _cache_dir():
    digest = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for path in sorted(here.rglob("*.py")):
        source = path.read_bytes()
        name = path.relative_to(here).as_posix()
        if b"@kernel" in source or name in _CONSTANT_MODULES:
            digest.update(name.encode())
            digest.update(source)
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sitl" / "numba"
    return str(base / digest.hexdigest()[:16])


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = _cache_dir()

kernel = numba.njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
"""Decorator for physics functions: compiled, cached, no Python objects inside, and no
numba runtime: a kernel cannot allocate an array (callers pass scratch), passes and
slices its callers' arrays without reference counting, and returns no array to Python.
An atomic increment and decrement per array view made 60 % of a C172 step's time with
it."""

inline_kernel = numba.njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
"""Decorator for the small kernels of the hot path: :func:`kernel`, inlined into its
callers by numba (a call's argument passing is then free)."""

entry_kernel = numba.njit(cache=True, nogil=True, error_model="numpy")
"""Decorator for the kernels Python calls that allocate scratch (with numba's runtime)
and hand it to the :func:`kernel` functions below them."""

parallel_kernel = numba.njit(cache=True, nogil=True, error_model="numpy", parallel=True)
"""Decorator for the fleet step that spreads vehicles over cores (numba.prange)."""


def bind(dispatcher, *args):
    """The compiled specialisation of ``dispatcher`` for the types of ``args``.

    Returns a callable taking arguments of exactly those types (same dtypes, shapes'
    dimensions and layouts; plain ints and floats) that skips numba's typing of the
    arguments on every call (for a Model of 16 arrays that costs ~6 us, as much as a
    physics step). Compiles (or loads from the cache) once. Interpreted
    (``NUMBA_DISABLE_JIT=1``), the function itself.
    """
    if not isinstance(dispatcher, numba.core.dispatcher.Dispatcher):
        return dispatcher
    signature = tuple(dispatcher.typeof_pyval(a) for a in args)
    dispatcher.compile(signature)
    return dispatcher.overloads[signature].entry_point
