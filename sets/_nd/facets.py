"""Facets in n-D: the hull of a point set (extreme points and merged qhull facets), cdd's V -> H and minimal
H-representations, unit-norm rows, and the volume of conv(V).
"""
from __future__ import annotations

import cdd
import numpy as np

from .._planar import REL_TOL, scale_of
from .merge import _first_of_each_row, merge_close_points, unique_points, unique_rows
from .vertices import extreme_points


def normalize_rows(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Scale rows of A x <= b to unit norm; drop 0 <= b rows; the flag says a 0 <= b<0 row made it empty."""
    nrm = np.linalg.norm(A, axis=1)
    zero = nrm <= 1e-14 * max(1.0, float(nrm.max(initial=0.0)))
    infeasible = bool(np.any(b[zero] < -1e-12))
    A = A[~zero] / nrm[~zero, None]
    b = b[~zero] / nrm[~zero]
    return A, b, infeasible


def cdd_v_to_h(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimal H-representation of conv(V) by cdd (equalities become inequality pairs)."""
    n = V.shape[1]
    mat = cdd.matrix_from_array(np.hstack([np.ones((len(V), 1)), V]).tolist(), rep_type=cdd.RepType.GENERATOR)
    poly = cdd.polyhedron_from_matrix(mat)
    h = cdd.copy_inequalities(poly)
    cdd.matrix_canonicalize(h)
    arr = np.array(h.array, dtype=float).reshape(-1, n + 1)
    lin = sorted(h.lin_set)
    b = arr[:, 0]
    A = -arr[:, 1:]
    if lin:
        A = np.vstack([A, -A[lin]])
        b = np.concatenate([b, -b[lin]])
    A, b, _ = normalize_rows(A, b)
    return A, b


def cdd_minimal_h(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Redundancy-free H-representation of {x : A x <= b} (any polyhedron) by cdd canonicalize."""
    mat = cdd.matrix_from_array(np.hstack([b[:, None], -A]).tolist(), rep_type=cdd.RepType.INEQUALITY)
    cdd.matrix_canonicalize(mat)
    arr = np.array(mat.array, dtype=float).reshape(-1, A.shape[1] + 1)
    lin = sorted(mat.lin_set)
    bb, AA = arr[:, 0], -arr[:, 1:]
    if lin:
        AA = np.vstack([AA, -AA[lin]])
        bb = np.concatenate([bb, -bb[lin]])
    AA, bb, _ = normalize_rows(AA, bb)
    return AA, bb


def hull(V: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Extreme points of V and, when full-dimensional, its facets (A, b) by qhull; else (V, None, None)."""
    n = V.shape[1]
    V = merge_close_points(unique_points(V))
    tol = REL_TOL * scale_of(V)
    if len(V) <= n:
        return V, None, None
    if n == 1:
        lo, hi = V.min(), V.max()
        if hi - lo <= tol:
            return V[:1], None, None
        return np.array([[lo], [hi]]), np.array([[1.0], [-1.0]]), np.array([hi, -lo])
    from scipy.spatial import ConvexHull, QhullError  # (here: scipy.spatial costs ~0.4 s of start-up)

    try:
        h = ConvexHull(V)
    except (QhullError, ValueError):
        return V, None, None
    A = h.equations[:, :-1]
    b = -h.equations[:, -1]
    # qhull triangulates facets: merge coplanar ones (round to a 1e-9 grid, then a tolerance pass)
    M = np.hstack([A, b[:, None] / scale_of(V)])
    first = np.sort(_first_of_each_row(np.round(M * 1e9)))
    keep = first[unique_rows(M[first], 1e-9)]
    A, b = A[keep], b[keep]
    return extreme_points(V[h.vertices], A, b), A, b


def volume(V: np.ndarray) -> float:
    """Volume of conv(V) by qhull (0 if not full-dimensional)."""
    n = V.shape[1]
    if len(V) <= n:
        return 0.0
    if n == 1:
        return float(V.max() - V.min())
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(V).volume)
    except (QhullError, ValueError):
        return 0.0
