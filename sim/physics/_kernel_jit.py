"""The `jit` decorator of the compiled inner loop: numba's njit(cache=True) when numba is importable,
otherwise the identity (the same scalar Python runs, slower). Set TUBEFLIGHT_NO_NUMBA=1 to force Python.

numba's on-disk cache checks only the source file of the cached function itself, not the files of the
functions it inlines: a changed rotors.py would leave a stale step_kernel. So the cache entries of the
kernel modules are dropped whenever any of their sources changed (a hash kept next to the cache).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

KERNEL_MODULES = ("_kernel", "rotors", "attitude", "disturbances", "so3")

NUMBA = False
if not os.environ.get("TUBEFLIGHT_NO_NUMBA"):
    try:
        from numba import njit as _njit

        NUMBA = True
    except ImportError:  # pragma: no cover - depends on the environment
        NUMBA = False


def _drop_stale_cache() -> None:
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for name in KERNEL_MODULES:
        try:
            digest.update((here / f"{name}.py").read_bytes())
        except OSError:
            return
    user_dir = os.environ.get("NUMBA_CACHE_DIR")
    cache = Path(user_dir) / str(here).lstrip(os.sep) if user_dir else here / "__pycache__"
    stamp = cache / "tubeflight_kernel_sources.sha256"
    try:
        if stamp.exists() and stamp.read_text() == digest.hexdigest():
            return
        for f in cache.glob("*.nb[ic]"):
            if f.name.split(".", 1)[0] in KERNEL_MODULES:
                f.unlink(missing_ok=True)
        cache.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest.hexdigest())
    except OSError:  # read-only install: numba then compiles in memory or uses its own fallback dir
        pass


if NUMBA:
    _drop_stale_cache()


def jit(function):
    """Compile `function` with numba (nopython, cached on disk) if available; else return it unchanged."""
    if NUMBA:
        return _njit(cache=True, nogil=True, error_model="numpy")(function)
    return function
