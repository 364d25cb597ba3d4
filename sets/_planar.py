"""2-D fast path: convex polygons as counter-clockwise vertex loops, pure numpy.

Tolerance (documented, used everywhere in this module): a vertex is dropped when its distance to the
segment joining its two neighbours is at most ``tol = REL_TOL * scale`` with ``scale`` the largest
absolute coordinate of the polygon.  This one rule merges near-duplicate vertices (distance to a
neighbour below tol) and near-parallel edges (the vertex between them deviates less than tol from the
chord), so the polygon changes by at most tol in Hausdorff distance per merged vertex.
"""
from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

REL_TOL = 1e-12
"""Relative merge tolerance of the 2-D fast path (times the polygon's largest absolute coordinate)."""


def scale_of(V: np.ndarray) -> float:
    """Largest absolute coordinate of a point set (at least a tiny floor), the scale of its tolerances."""
    if V.size == 0:
        return 1.0
    s = float(np.max(np.abs(V)))
    return s if s > 1e-300 else 1e-300


def _next(V: np.ndarray) -> np.ndarray:
    """V shifted by one row (row i -> V[i+1], cyclic); faster than np.roll for small arrays."""
    return np.concatenate([V[1:], V[:1]])


def _prev(V: np.ndarray) -> np.ndarray:
    return np.concatenate([V[-1:], V[:-1]])


def _tol(V: np.ndarray) -> float:
    return REL_TOL * scale_of(V)


def _seg_dist(q: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Distance of points q to the segments [p, r] (row-wise)."""
    e = r - p
    L2 = np.einsum("ij,ij->i", e, e)
    t = np.einsum("ij,ij->i", q - p, e)
    pos = L2 > 0
    t = np.where(pos, t / np.where(pos, L2, 1.0), 0.0)
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    d = q - (p + t[:, None] * e)
    dist: np.ndarray = np.sqrt(np.einsum("ij,ij->i", d, d))
    return dist


def clean_loop(V: np.ndarray, tol: float | None = None) -> np.ndarray:
    """Merge near-duplicate vertices and near-collinear edges of a convex CCW loop (module tolerance)."""
    k = len(V)
    if k <= 1:
        return V
    if tol is None:
        tol = _tol(V)
    if k == 2:
        return V if math.dist(V[0], V[1]) > tol else V[:1]
    d = _seg_dist(V, _prev(V), _next(V))
    if np.all(d > tol):
        return V
    pts = [tuple(p) for p in V]
    changed = True
    while changed and len(pts) > 2:
        changed = False
        i = 0
        while i < len(pts) and len(pts) > 2:
            p, q, r = pts[i - 1], pts[i], pts[(i + 1) % len(pts)]
            ex, ey = r[0] - p[0], r[1] - p[1]
            L2 = ex * ex + ey * ey
            t = 0.0 if L2 == 0 else min(1.0, max(0.0, ((q[0] - p[0]) * ex + (q[1] - p[1]) * ey) / L2))
            dx, dy = q[0] - p[0] - t * ex, q[1] - p[1] - t * ey
            if dx * dx + dy * dy <= tol * tol:
                pts.pop(i)
                changed = True
            else:
                i += 1
    out = np.array(pts, dtype=float)
    if len(out) == 2 and math.dist(out[0], out[1]) <= tol:
        out = out[:1]
    return out


def hull(points: np.ndarray) -> np.ndarray:
    """Convex hull of a 2-D point set as a CCW loop (Andrew's monotone chain), merged with REL_TOL."""
    P = np.unique(np.asarray(points, dtype=float), axis=0)
    if len(P) == 0:
        return P.reshape(0, 2)
    tol = _tol(P)
    if len(P) <= 2:
        return clean_loop(P, tol)
    pts = [tuple(p) for p in P]

    def half(seq: Iterable[tuple[float, ...]]) -> list[tuple[float, ...]]:
        out: list[tuple[float, ...]] = []
        for p in seq:
            while len(out) >= 2:
                o, a = out[-2], out[-1]
                bx, by = p[0] - o[0], p[1] - o[1]
                ax, ay = a[0] - o[0], a[1] - o[1]
                cr = ax * by - ay * bx
                if cr <= 0.0:
                    out.pop()
                    continue
                # nearly collinear: drop a only if it lies within tol of the segment [o, p]
                L2 = bx * bx + by * by
                t = min(1.0, max(0.0, (ax * bx + ay * by) / L2)) if L2 > 0 else 0.0
                dx, dy = ax - t * bx, ay - t * by
                if dx * dx + dy * dy <= tol * tol:
                    out.pop()
                else:
                    break
            out.append(p)
        return out

    lower = half(pts)
    upper = half(reversed(pts))
    loop = lower[:-1] + upper[:-1]
    if len(loop) < 2:  # all points (nearly) collinear and the chains collapsed
        loop = [pts[0], pts[-1]]
    return clean_loop(np.array(loop, dtype=float), tol)


def _bottom(V: np.ndarray) -> int:
    """Index of the lowest vertex (smallest y, then smallest x)."""
    y = V[:, 1]
    i = int(np.argmin(y))
    cand = np.flatnonzero(y == y[i])
    return int(cand[np.argmin(V[cand, 0])]) if len(cand) > 1 else i


def _edge_merge(loops: list[np.ndarray]) -> np.ndarray:
    """Sum of convex CCW loops: start at the sum of their lowest vertices, then all edges by angle.

    From a polygon's lowest vertex its CCW edges have increasing polar angle in [0, 2π), whatever
    vertex the loop starts at, so the loops need no rotation."""
    if any(len(L) == 0 for L in loops):
        return np.zeros((0, 2))
    start = np.zeros(2)
    edges = []
    for L in loops:
        start = start + L[_bottom(L)]
        if len(L) >= 2:
            edges.append(_next(L) - L)
    if not edges:
        return start[None, :]
    E = np.concatenate(edges) if len(edges) > 1 else edges[0]
    ang = np.arctan2(E[:, 1], E[:, 0])
    ang[ang < 0] += 2 * np.pi
    E = E[np.argsort(ang, kind="stable")]
    V = np.empty((len(E), 2))
    V[0] = start
    np.cumsum(E[:-1], axis=0, out=V[1:])
    V[1:] += start
    return clean_loop(V)


def minkowski_sum(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Minkowski sum of two convex CCW loops by merging their edges by polar angle (O(n+m) edges)."""
    return _edge_merge([P, Q])


def minkowski_sum_many(loops: list[np.ndarray]) -> np.ndarray:
    """Minkowski sum of several convex CCW loops in one edge merge (all edges sorted by angle once)."""
    return _edge_merge(loops)


def linear_map(M: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Image M V of a CCW loop under a 2x2 matrix, kept CCW (hull if M is near singular)."""
    if len(V) == 0:
        return V
    W: np.ndarray = V @ M.T
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    nrm = float(np.abs(M).max())
    if nrm == 0.0:
        return np.zeros((1, 2))
    if abs(det) <= 1e-12 * nrm * nrm or len(V) < 3:
        return hull(W)
    if det < 0:
        W = W[::-1]
    # a well-conditioned bijection keeps a clean convex loop convex and clean (up to the condition
    # number times the merge tolerance): skip the cleanup then; Minkowski sums clean their result.
    if float(np.sum(M * M)) / abs(det) < 1e4:
        return W
    return clean_loop(W)


def loop_to_hrep(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimal H-representation (unit normals) of a convex CCW loop: one facet per edge."""
    k = len(V)
    if k == 0:
        return np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0])
    if k == 1:
        A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        return A, A @ V[0]
    if k == 2:
        e = V[1] - V[0]
        u = e / np.linalg.norm(e)
        n = np.array([u[1], -u[0]])
        A = np.array([n, -n, u, -u])
        b = np.array([n @ V[0], -n @ V[0], u @ V[1], -u @ V[0]])
        return A, b
    E = _next(V) - V
    N = np.column_stack([E[:, 1], -E[:, 0]])
    N /= np.linalg.norm(N, axis=1)[:, None]
    return N, np.einsum("ij,ij->i", N, V)


def area(V: np.ndarray) -> float:
    """Shoelace area of a CCW loop (0 for fewer than 3 vertices)."""
    if len(V) < 3:
        return 0.0
    N = _next(V)
    return 0.5 * float(np.dot(V[:, 0], N[:, 1]) - np.dot(N[:, 0], V[:, 1]))


def normals_bounded(A: np.ndarray) -> bool:
    """True when the (nonzero) normals positively span R^2, i.e. {d : A d <= 0} = {0}."""
    if len(A) < 3:
        return False
    ang = np.sort(np.arctan2(A[:, 1], A[:, 0]))
    gaps = np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]]))
    return bool(gaps.max() < np.pi - 1e-12)


def hrep_to_loop(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vertices (CCW loop) of a bounded {x : A x <= b} with unit-norm rows; (0, 2) if empty."""
    m = len(A)
    i, j = np.triu_indices(m, 1)
    det = A[i, 0] * A[j, 1] - A[i, 1] * A[j, 0]
    ok = np.abs(det) > 1e-13
    i, j, det = i[ok], j[ok], det[ok]
    if len(i) == 0:
        return np.zeros((0, 2))
    x = (b[i] * A[j, 1] - b[j] * A[i, 1]) / det
    y = (A[i, 0] * b[j] - A[j, 0] * b[i]) / det
    X = np.column_stack([x, y])
    ftol = 1e-9 * max(float(np.max(np.abs(b))), 1e-12)
    feas = np.all(X @ A.T <= b + ftol, axis=1)
    X = X[feas]
    if len(X) == 0:
        return np.zeros((0, 2))
    return hull(X)


def distance_to(points: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Euclidean distance of points (k, 2) to the convex polygon with CCW loop V (0 inside)."""
    k = len(points)
    if len(V) == 1:
        d1: np.ndarray = np.linalg.norm(points - V[0], axis=1)
        return d1
    Vn = _next(V)
    # distance to every edge segment, (k, nv)
    e = Vn - V
    L2 = np.einsum("ij,ij->i", e, e)
    rel = points[:, None, :] - V[None, :, :]
    t = np.clip(np.einsum("kij,ij->ki", rel, e) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    d = rel - t[:, :, None] * e[None, :, :]
    dist = np.sqrt(np.einsum("kij,kij->ki", d, d)).min(axis=1)
    if len(V) >= 3:
        A, b = loop_to_hrep(V)
        inside = np.all(points @ A.T <= b + 1e-12 * scale_of(V), axis=1)
        dist = np.where(inside, 0.0, dist)
    out: np.ndarray = dist.reshape(k)
    return out
