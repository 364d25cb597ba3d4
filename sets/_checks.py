"""Input checks shared by the Polytope class and its set operations: matrices that must be finite and 2-D."""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def as_matrix(M: ArrayLike, name: str) -> np.ndarray:
    """M as a finite 2-D float array (a scalar is 1x1; a vector is a row for "A", else a column); ValueError names
    `name`."""
    M = np.asarray(M, dtype=float)
    if M.ndim == 0:
        M = M.reshape(1, 1)
    if M.ndim == 1:
        M = M.reshape(1, -1) if name == "A" else M.reshape(-1, 1)
    if M.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains NaN or inf entries; pass finite numbers")
    return M
