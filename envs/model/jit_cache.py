"""numba's on-disk cache keyed to every source the project's jitted code reads, not to its own file only.

numba stamps a cached function with a hash of the one file that defines it.
Our jitted functions read module constants of other files at compile time
(the state layout of ``envs/model/layout.py``, ``KMH`` and ``P_ATM`` of
``envs/model/params.py``, ``MU_FLOOR`` of ``envs/model/rail.py``): edit one of those and
numba would go on loading the old machine code, which silently runs the old
constants.  Importing this module puts two cache locators in front of
numba's own for functions of the packages in :data:`PACKAGES`; they keep
numba's places (``NUMBA_CACHE_DIR`` if set, else the package's
``__pycache__``) and stamp every entry with :func:`source_stamp`: one hash of
every ``.py`` file of those packages and of the Python, numba and NumPy
versions.  Any edit or upgrade therefore recompiles everything once (about
20 s here, announced by :mod:`envs.model.compile_notice`); an unchanged tree loads
from the cache as before.

Every module with ``@njit(cache=True)`` imports this module before its first
decorator (the locator is chosen when the decorator runs).

>>> import numba.core.caching as caching
>>> caching.CacheImpl._locator_classes[0].__name__
'ProjectUserLocator'
"""

from __future__ import annotations

import hashlib
import os
import sys
from functools import lru_cache
from pathlib import Path

import numba
import numpy as np
from numba.core import caching

#: numba options of a jitted function that Python calls: cached, and without the C-callable (``cfunc``)
#: wrapper numba builds by default, which nothing here uses and which costs about 17 ms of compile a function
CALLED = dict(cache=True, no_cfunc_wrapper=True)
#: of a helper that only jitted code calls: no Python wrapper either (about 29 ms more a function), and
#: inlined by LLVM into its callers (``forceinline``), which is where its code runs
INLINED = dict(CALLED, forceinline=True, no_cpython_wrapper=True)

#: the packages whose jitted functions get the project-wide stamp, and whose sources make it
PACKAGES = ("envs", "baselines")
_ROOT = Path(__file__).resolve().parents[2]  # the folder that holds envs/ and baselines/


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (_ROOT / pkg).rglob("*.py"))


@lru_cache(maxsize=8)
def _hash(stats: tuple) -> bytes:
    h = hashlib.sha256(f"{sys.version} numba {numba.__version__} numpy {np.__version__}".encode())
    for rel, _mtime, _size in stats:
        h.update(rel.encode() + b"\0")
        h.update((_ROOT / rel).read_bytes())
    return h.digest()


def source_stamp() -> bytes:
    """SHA-256 over the sources of :data:`PACKAGES` and the versions (re-hashed when a file's time or size changes)."""
    stats = []
    for p in _sources():
        st = p.stat()
        stats.append((p.relative_to(_ROOT).as_posix(), st.st_mtime_ns, st.st_size))
    return _hash(tuple(stats))


def _ours(py_func) -> bool:
    return getattr(py_func, "__module__", "").split(".")[0] in PACKAGES


class _ProjectStamp:
    """Mixin: the project-wide stamp instead of the defining file's hash, for the project's functions only."""

    def get_source_stamp(self):
        return source_stamp()

    @classmethod
    def from_function(cls, py_func, py_file):
        return super().from_function(py_func, py_file) if _ours(py_func) else None


class ProjectUserLocator(_ProjectStamp, caching.UserProvidedCacheLocator):
    """``NUMBA_CACHE_DIR``'s place, the project's stamp."""


class ProjectInTreeLocator(_ProjectStamp, caching.InTreeCacheLocator):
    """The package's ``__pycache__``, the project's stamp."""


def is_cached(disp, sig: tuple) -> bool | None:
    """Whether ``disp`` has ``sig`` compiled in this process or in a fresh cache entry (``None``: cannot tell).

    Reads numba's cache index the way the dispatcher does before it compiles
    (same key, same staleness check on the source's time stamp), without
    loading the machine code.
    """
    if sig in disp.overloads:
        return True
    try:
        cache = disp._cache
        if not getattr(cache, "_enabled", False):  # cache=False: numba compiles in every process
            return False
        key = cache._index_key(sig, disp.targetctx.codegen())
        return key in cache._cache_file._load_index()
    except Exception:  # another numba's internals: say so rather than guess
        return None


def install() -> None:
    """Put the two locators first in numba's list (idempotent)."""
    classes = caching.CacheImpl._locator_classes
    for cls in (ProjectInTreeLocator, ProjectUserLocator):
        if cls not in classes:
            classes.insert(0, cls)


if os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES") is None:  # numba honours an explicit list instead
    install()
