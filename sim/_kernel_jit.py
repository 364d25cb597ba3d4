"""The `jit` decorator of the compiled inner loop: numba's njit(cache=True) when numba is importable,
otherwise the identity (the same scalar Python runs, slower). Set TUBEFLIGHT_NO_NUMBA=1 to force Python."""

from __future__ import annotations

import os

NUMBA = False
if not os.environ.get("TUBEFLIGHT_NO_NUMBA"):
    try:
        from numba import njit as _njit

        NUMBA = True
    except ImportError:  # pragma: no cover - depends on the environment
        NUMBA = False


def jit(function):
    """Compile `function` with numba (nopython, cached on disk) if available; else return it unchanged."""
    if NUMBA:
        return _njit(cache=True, nogil=True, error_model="numpy")(function)
    return function
