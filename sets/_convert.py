"""The representation conversions behind Polytope's lazy caches, as functions of arrays: the vertices of
{x : A x <= b} in any dimension (an interval in 1-D, pairwise line intersections in 2-D, qhull or cdd in n-D)
and the facets of conv(V).
"""
from __future__ import annotations

import numpy as np

from . import _nd, _planar

Rows = tuple[np.ndarray, np.ndarray]


def vertices(A: np.ndarray, b: np.ndarray, bounded: bool | None) -> tuple[np.ndarray | None, Rows | None]:
    """(V, facets) of {x : A x <= b} (unit rows): V its extreme points, (0, n) if empty, None if unbounded;
    facets a minimal H-representation when the n-D hull found one on the way, else None.  bounded=True: the
    caller already knows that lp_bounded(A) holds."""
    n = A.shape[1]
    if n == 2 and _planar.normals_bounded(A) and len(A) <= 150:  # pairwise O(m^3) path, else qhull
        return _planar.hrep_to_loop(A, b), None
    if n == 1:
        pos, neg = A[:, 0] > 0, A[:, 0] < 0
        hi = np.min(b[pos] / A[pos, 0]) if pos.any() else np.inf
        lo = np.max(b[neg] / A[neg, 0]) if neg.any() else -np.inf
        if lo > hi + 1e-9 * max(1.0, abs(lo), abs(hi)):
            return np.zeros((0, 1)), None
        if not (np.isfinite(lo) and np.isfinite(hi)):
            return None, None
        hi = max(hi, lo)
        return (np.array([[lo], [hi]]) if hi > lo else np.array([[lo]])), None
    V, is_bounded = _nd.h_to_v(A, b, bounded=bounded)  # n >= 3: bounded True came from lp_bounded(A)
    if not is_bounded:
        return None, None
    if len(V) == 0:
        return V, None
    if n == 2:
        return _planar.hull(V), None
    Vh, Am, bm = _nd.hull(V)
    return Vh, None if Am is None or bm is None else (Am, bm)


def facets(V: np.ndarray) -> Rows:
    """Minimal H-representation (unit rows) of conv(V), V nonempty (a CCW loop in 2-D)."""
    if V.shape[1] == 2:
        return _planar.loop_to_hrep(V)
    Vh, A, b = _nd.hull(V)
    if A is None or b is None:
        A, b = _nd.cdd_v_to_h(V)
    return A, b
