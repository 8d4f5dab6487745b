"""The one switch between compiled and interpreted physics.

Every physics kernel in ``sitl/`` is written once, as plain Python on scalars and
NumPy arrays, and decorated with :func:`kernel`. With numba the kernel is compiled and
cached on disk; with ``NUMBA_DISABLE_JIT=1`` in the environment the very same functions
run interpreted, which is the reference the tests compare with.

numba's cache is keyed per source file, so a kernel that inlines a constant or a
function from another module would keep a stale compiled copy when only that other
module changes. The cache directory is therefore named after a hash of all of
``sitl/``'s sources: any change to the physics starts a fresh cache.
"""

import hashlib
import os
from pathlib import Path

import numba


def _cache_dir():
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).resolve().parent.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sitl" / "numba"
    return str(base / digest.hexdigest()[:16])


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = _cache_dir()

kernel = numba.njit(cache=True, nogil=True, error_model="numpy")
"""Decorator for scalar physics functions: compiled, cached, no Python objects inside."""
