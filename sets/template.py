"""Robust positively invariant sets with a FIXED TEMPLATE of facet normals (few facets in any dimension).

For x+ = A_K x + w, w in W, and template rows C (m, n) (unit rows spanning R^n in both signs), the template
polytope T(t) = {z : C z <= t} is RPI iff, row by row,
    h_{A_K T(t)}(c_j) + h_W(c_j) <= t_j,   i.e.  h_{T(t)}(A_K' c_j) + h_W(c_j) <= t_j.
We start from the supports of the minimal RPI set, s_j = sum_{i >= 0} h_W((A_K^i)' c_j) (a lower bound for any
RPI template's t, since every RPI set contains the minimal one), and iterate the monotone map
    t <- max(t, h_W(C) + h_{T(t)}(A_K' C))
to its fixed point: the least RPI template polytope above the minimal RPI set. It is then checked exactly (the
support of T(t) by its vertices) and returned with the check's verdict. Each Z_i of the RPI sequence has far
more facets in 3-D (a Minkowski sum of i + 1 sets), which a QP pays for at every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .polytope import Polytope


@dataclass
class TemplateRPIResult:
    Z: Polytope  # the template RPI set {z : C z <= t}
    iterations: int
    rpi: bool  # A_K Z ⊕ W ⊆ Z checked on the vertices of Z (to tol)
    slack: float  # min_j (t_j - h_{A_K Z}(c_j) - h_W(c_j)) (>= -tol when rpi)


def default_template(A_K: ArrayLike, K: ArrayLike | None = None, powers: int = 3, normals: ArrayLike | None = None,
                     normal_powers: int = 2) -> np.ndarray:
    """Unit rows: the coordinate axes, their pairwise sums and differences, (with K) the input directions
    K A_K^j, j = 0..powers (so that the bound on K z is tight), and (with normals, e.g. W's facet normals) those
    normals and their images normals A_K^j, j = 1..normal_powers; each with both signs."""
    A_K = np.asarray(A_K, float)
    n = A_K.shape[0]
    rows = [np.eye(n)]
    for i in range(n):
        for j in range(i + 1, n):
            for s in (1.0, -1.0):
                r = np.zeros(n)
                r[i], r[j] = 1.0, s
                rows.append(r[None])
    if K is not None:
        M = np.atleast_2d(np.asarray(K, float))
        for _ in range(powers + 1):
            rows.append(M)
            M = M @ A_K
    if normals is not None:
        M = np.atleast_2d(np.asarray(normals, float))
        for _ in range(normal_powers + 1):
            rows.append(M)
            M = M @ A_K
    C = np.vstack(rows)
    C = C / np.linalg.norm(C, axis=1)[:, None]
    C = np.vstack([C, -C])
    _, keep = np.unique(np.round(C, 9), axis=0, return_index=True)
    return C[np.sort(keep)]


def _vertices(C: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Vertices of {z : C z <= t} with 0 in its interior (t > 0), by qhull's half-space intersection."""
    from scipy.spatial import HalfspaceIntersection

    if C.shape[1] == 1:
        return np.array([[np.min(t[C[:, 0] > 0] / C[C[:, 0] > 0, 0])], [np.max(t[C[:, 0] < 0] / C[C[:, 0] < 0, 0])]])
    hs = HalfspaceIntersection(np.hstack([C, -t[:, None]]), np.zeros(C.shape[1]))
    V: np.ndarray = hs.intersections
    return V


def _support_by_vertices(V: np.ndarray, D: np.ndarray) -> np.ndarray:
    h: np.ndarray = np.max(D @ V.T, axis=1)
    return h


def template_rpi(A_K: ArrayLike, W: Polytope, C: ArrayLike | None = None, K: ArrayLike | None = None,
                 max_iter: int = 500, tol: float = 1e-10, series_terms: int = 400) -> TemplateRPIResult:
    """The least RPI set of template C containing the minimal RPI set of (A_K, W); see the module docstring.
    C None: default_template(A_K, K, normals = W's facet normals)."""
    A_K = np.asarray(A_K, float)
    if np.max(np.abs(np.linalg.eigvals(A_K))) >= 1.0:
        raise ValueError("A_K must be Schur (all eigenvalues inside the unit circle)")
    C = default_template(A_K, K, normals=W.A) if C is None else np.asarray(C, float)
    if not np.all(W.contains(np.zeros(W.dim))):
        raise ValueError("W must contain the origin")
    Vw = W.vertices
    # supports of the minimal RPI set: sum_i h_W((A_K^i)' c_j), truncated when the terms are negligible
    t = np.zeros(len(C))
    D = C.copy()
    for _ in range(series_terms):
        h = _support_by_vertices(Vw, D)
        t += h
        if np.max(np.abs(h)) < 1e-14 * max(1.0, float(np.max(np.abs(t)))):
            break
        D = D @ A_K
    hW = _support_by_vertices(Vw, C)
    CA = C @ A_K
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - it (iterations done) is reported
        need = hW + _support_by_vertices(_vertices(C, t), CA)
        if np.all(need <= t + tol * max(1.0, float(np.max(np.abs(t))))):
            break
        if np.all(need <= t * (1.0 + 1e-7)):  # nearly there: a slightly larger t is RPI (A_K contracts)
            t2 = t * (1.0 + 1e-5)
            if np.all(hW + _support_by_vertices(_vertices(C, t2), CA) <= t2):
                t = t2
                break
        t = np.maximum(t, need)
    Z = Polytope(C, t)
    V = _vertices(C, t)
    slack = float(np.min(t - hW - _support_by_vertices(V, CA)))
    for _ in range(5):  # round-off: scale T up until the check holds with no negative slack. For
        if slack >= 0:  # T' = (1 + e) T the need grows by e (need - h_W) only, so a small e suffices.
            break
        gap = t - hW - _support_by_vertices(V, CA)
        e = max(1e-12, 2.0 * float(np.max(-gap / np.maximum(t - gap - hW, 1e-300))))
        t = t * (1.0 + e)
        V = _vertices(C, t)
        slack = float(np.min(t - hW - _support_by_vertices(V, CA)))
    Z = Polytope(C, t)
    scale = max(1.0, float(np.max(np.abs(t))))
    return TemplateRPIResult(Z=Z, iterations=it, rpi=slack >= -1e-9 * scale, slack=slack)
