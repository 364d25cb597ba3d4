"""n-D representation conversions: cdd (double description) and qhull, plus small LP helpers.

Tolerance: facets whose (unit normal, offset) agree within ``REL_TOL * scale`` and vertices closer than
``REL_TOL * scale`` are merged (scale = largest absolute coordinate), the same rule as the 2-D path.
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import cdd
import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, QhullError, cKDTree

from ._planar import REL_TOL, scale_of  # one merge rule for both paths

FAST = True
"""Vectorised n-D kernels (same results as the reference loops they replace); ``reference_path()``
switches them off, for the tests and the benchmark that compare both."""


@contextlib.contextmanager
def reference_path() -> Iterator[None]:
    """Run the block with the reference (loop and one-LP-per-row) n-D algorithms instead of the fast ones."""
    global FAST
    old, FAST = FAST, False
    try:
        yield
    finally:
        FAST = old


def close_pairs(M: np.ndarray, tol: float, p: float = 2.0) -> np.ndarray:
    """All pairs (i, j), i < j, of rows of M with ||M_i - M_j||_p <= tol, shape (k, 2).

    Exits early (no KD-tree) when a projection on a fixed direction already separates every row from
    its neighbour in the sorted order by more than tol: then no pair can be that close."""
    m = len(M)
    if m < 2:
        return np.zeros((0, 2), dtype=int)
    u = _PROBE[np.arange(M.shape[1]) % len(_PROBE)]
    proj = np.sort(M @ u)
    lip = float(np.linalg.norm(u, ord=1 if p == np.inf else 2))  # |u.d| <= lip * ||d||_p (p = 2 or inf)
    slack = 8.0 * M.shape[1] * np.finfo(float).eps * float(np.abs(u).sum()) * float(np.abs(M).max())
    if np.all(np.diff(proj) > lip * tol + slack):
        return np.zeros((0, 2), dtype=int)
    pairs: np.ndarray = cKDTree(M).query_pairs(tol, p=p, output_type="ndarray")
    return pairs


_PROBE = np.array([1.0, 0.6180339887498949, 0.41421356237309515, 0.7320508075688772, 0.2360679774997898,
                   0.8284271247461903])  # fixed, irrational-ish: rows rarely tie on it by accident


def unique_rows(M: np.ndarray, tol: float) -> np.ndarray:
    """Indices of rows of M kept after merging rows within tol (max-norm) of an earlier kept row."""
    if FAST:
        m = len(M)
        pairs = close_pairs(M, tol, p=np.inf)
        if len(pairs) == 0:
            return np.arange(m)
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        starts = np.flatnonzero(np.r_[True, pairs[1:, 0] != pairs[:-1, 0]])
        ends = np.r_[starts[1:], len(pairs)]
        removed = np.zeros(m, dtype=bool)
        for s0, e0 in zip(starts, ends, strict=True):  # greedy in row order, as the loop below
            if not removed[pairs[s0, 0]]:
                removed[pairs[s0:e0, 1]] = True
        return np.flatnonzero(~removed)
    keep = []
    rem = np.arange(len(M))
    while rem.size:
        i = rem[0]
        keep.append(i)
        same = np.max(np.abs(M[rem] - M[i]), axis=1) <= tol
        rem = rem[~same]
    return np.array(keep, dtype=int)


def merge_close_points(V: np.ndarray) -> np.ndarray:
    """One representative per cluster of points closer than REL_TOL * scale (KD-tree, union-find)."""
    if len(V) < 2:
        return V
    tol = REL_TOL * scale_of(V)
    pairs = close_pairs(V, tol) if FAST else cKDTree(V).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return V
    if FAST:  # the union-find below keeps the smallest index of each cluster: so do components
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        m = len(V)
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
        ncomp, label = connected_components(g, directed=False)
        first = np.full(ncomp, m)
        np.minimum.at(first, label, np.arange(m))
        merged: np.ndarray = V[np.sort(first)]
        return merged
    parent = np.arange(len(V))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs:
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([find(i) for i in range(len(V))])
    kept: np.ndarray = V[np.unique(roots)]
    return kept


def normalize_rows(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Scale rows of A x <= b to unit norm; drop 0 <= b rows; the flag says a 0 <= b<0 row made it empty."""
    nrm = np.linalg.norm(A, axis=1)
    zero = nrm <= 1e-14 * max(1.0, float(nrm.max(initial=0.0)))
    infeasible = bool(np.any(b[zero] < -1e-12))
    A = A[~zero] / nrm[~zero, None]
    b = b[~zero] / nrm[~zero]
    return A, b, infeasible


def cdd_h_to_v(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
    """Vertices of {x : A x <= b} by cdd; returns (vertices, bounded). Empty -> (0, n) and True."""
    n = A.shape[1]
    mat = cdd.matrix_from_array(np.hstack([b[:, None], -A]).tolist(), rep_type=cdd.RepType.INEQUALITY)
    poly = cdd.polyhedron_from_matrix(mat)
    g = cdd.copy_generators(poly)
    arr = np.array(g.array, dtype=float).reshape(-1, n + 1)
    if len(arr) == 0:
        return np.zeros((0, n)), True
    is_vertex = arr[:, 0] > 0.5
    bounded = bool(np.all(is_vertex)) and len(g.lin_set) == 0
    V = arr[is_vertex, 1:] / arr[is_vertex, :1]
    V = refine_vertices(V, A, b)
    # floating-point cdd can emit spurious generators on degenerate input: keep only feasible points
    # whose tight constraints have rank n (true vertices), one per tight set
    s = max(1.0, scale_of(V))
    V = V[np.all(V @ A.T <= b + 1e-7 * s, axis=1)]
    return extreme_points(V, A, b, ftol=1e-6 * s), bounded


def h_to_v(A: np.ndarray, b: np.ndarray, bounded: bool | None = None) -> tuple[np.ndarray, bool]:
    """Vertices of {x : A x <= b} (unit rows): qhull halfspace intersection about the Chebyshev center
    when full-dimensional (robust), cdd otherwise; returns (vertices, bounded).  bounded=True: the
    caller already knows lp_bounded(A) (saves that LP)."""
    m, n = A.shape
    if not (bounded is True and FAST) and not lp_bounded(A):
        if not is_feasible(A, b):
            return np.zeros((0, n)), True
        return np.zeros((0, n)), False
    s = max(1.0, float(np.abs(b).max()))
    if FAST and m and float(b.min()) > 1e-7 * s and float(b.min()) >= ORIGIN_MARGIN * float(b.max()):
        # the origin is well inside (sets about an equilibrium): the Chebyshev radius is at least
        # min b > 1e-7 s, so the LP below would choose qhull too; polished vertices do not depend on
        # which interior point qhull used
        try:
            return _halfspace_vertices(A, b, np.zeros(n), s), True
        except (QhullError, ValueError):
            pass
    c = np.zeros(n + 1)
    c[-1] = 1.0
    Aext = np.vstack([np.hstack([A, np.ones((m, 1))]), np.r_[np.zeros(n), -1.0]])
    status, r, sol = lp_max(c, Aext, np.r_[b, 0.0])
    if status == "infeasible":
        return np.zeros((0, n)), True
    if status == "optimal" and sol is not None and sol[n] > 1e-7 * s:
        try:
            return _halfspace_vertices(A, b, sol[:n], s), True
        except (QhullError, ValueError):
            pass
    return cdd_h_to_v(A, b)


ORIGIN_MARGIN = 1e-3
"""h_to_v uses the origin as qhull's interior point when min b >= ORIGIN_MARGIN * max b (well centred)."""


def _halfspace_vertices(A: np.ndarray, b: np.ndarray, c: np.ndarray, s: float) -> np.ndarray:
    """Vertices of {A x <= b} from qhull's halfspace intersection about the interior point c, polished."""
    from scipy.spatial import HalfspaceIntersection

    hs = HalfspaceIntersection(np.hstack([A, -b[:, None]]), c)
    P = hs.intersections
    P = P[np.all(np.isfinite(P), axis=1)]
    P = refine_vertices(merge_close_points(P), A, b)
    P = P[np.all(P @ A.T <= b + 1e-7 * s, axis=1)]
    return extreme_points(P, A, b, ftol=1e-7 * s)


def refine_vertices(V: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Polish floating-point vertices by least squares on their tight facets (cdd can be off by ~1e-7)."""
    if len(V) == 0 or len(A) == 0:
        return V
    n = V.shape[1]
    s = max(1.0, scale_of(V))
    out = V.copy()
    if FAST:
        T = tight(V, A, b, 1e-6 * s)
        cnt = T.sum(axis=1)
        idx = np.nonzero(cnt >= n)[0]
        for c0 in range(0, len(idx), 2048):  # batched least squares on zero-padded tight rows
            blk = idx[c0:c0 + 2048]
            r, c = np.nonzero(T[blk])
            cb = cnt[blk]
            pos = np.arange(len(r)) - (np.cumsum(cb) - cb)[r]
            M = np.zeros((len(blk), int(cb.max()), n))
            y = np.zeros((len(blk), int(cb.max())))
            M[r, pos] = A[c]
            y[r, pos] = b[c]
            U, sv, Vt = np.linalg.svd(M, full_matrices=False)
            rank = np.sum(sv > np.finfo(float).eps * M.shape[1] * sv[:, :1], axis=1)  # lstsq's rcond
            with np.errstate(divide="ignore", invalid="ignore"):
                x = np.einsum("kji,kj->ki", Vt, np.einsum("kji,kj->ki", U, y) / sv)
            good = (rank == n) & np.all(np.isfinite(x), axis=1)
            good &= np.linalg.norm(x - V[blk], axis=1) <= 1e-5 * s
            good &= np.all(x @ A.T <= b + 1e-12 * s, axis=1)
            out[blk[good]] = x[good]
        return out
    R = np.abs(V @ A.T - b)
    for i in range(len(V)):
        T = R[i] <= 1e-6 * s
        if T.sum() < n:
            continue
        x, _, rank, _ = np.linalg.lstsq(A[T], b[T], rcond=None)
        if rank == n and np.linalg.norm(x - V[i]) <= 1e-5 * s and np.all(A @ x <= b + 1e-12 * s):
            out[i] = x
    return out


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


def tight(V: np.ndarray, A: np.ndarray, b: np.ndarray, ftol: float) -> np.ndarray:
    """|V A^T - b| <= ftol as a boolean (len V, len A) matrix, in row blocks that reuse one buffer (large
    float temporaries cost more in page faults than in arithmetic)."""
    out = np.empty((len(V), len(A)), dtype=bool)
    bs = max(1, min(len(V), 65536 // max(1, len(A))))
    buf = np.empty((bs, len(A)))
    At = np.ascontiguousarray(A.T)
    for s0 in range(0, len(V), bs):
        e0 = min(s0 + bs, len(V))
        o = buf[:e0 - s0]
        np.matmul(V[s0:e0], At, out=o)
        np.subtract(o, b, out=o)
        np.abs(o, out=o)
        np.less_equal(o, ftol, out=out[s0:e0])
    return out


def unique_points(V: np.ndarray) -> np.ndarray:
    """np.unique(V, axis=0) (distinct rows, lexicographic order), by one lexsort."""
    if not FAST or len(V) < 2:
        return np.unique(V, axis=0)
    S = V[np.lexsort(V.T[::-1])]
    return S[np.r_[True, np.any(S[1:] != S[:-1], axis=1)]]


def _first_of_each_row(R: np.ndarray) -> np.ndarray:
    """np.unique(R, axis=0, return_index=True)[1]: the first index of each distinct row (stable lexsort)."""
    if not FAST or len(R) < 2:
        return np.unique(R, axis=0, return_index=True)[1]
    o = np.lexsort(R.T[::-1])
    S = R[o]
    return o[np.r_[True, np.any(S[1:] != S[:-1], axis=1)]]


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


def extreme_points(V: np.ndarray, A: np.ndarray, b: np.ndarray, ftol: float | None = None) -> np.ndarray:
    """Keep points of V that are vertices of {A x <= b}: tight facets of rank n; one per tight set."""
    n = V.shape[1]
    if len(V) == 0:
        return V
    if ftol is None:
        ftol = 1e-9 * scale_of(V)
    T = tight(V, A, b, ftol) if FAST else np.abs(V @ A.T - b) <= ftol
    cnt = T.sum(axis=1)
    ok = cnt >= n
    if FAST:
        idx = np.nonzero(ok)[0]
        for c0 in range(0, len(idx), 2048):  # the same padded stacks as below, built without a loop
            blk = idx[c0:c0 + 2048]
            r, c = np.nonzero(T[blk])  # row-major: each point's tight rows in increasing order
            cb = cnt[blk]
            pos = np.arange(len(r)) - (np.cumsum(cb) - cb)[r]
            stack = np.zeros((len(blk), int(cb.max()), n))
            stack[r, pos] = A[c]
            # certificate first: sigma_min(stack) >= sigma_min(first n rows) >= |det| / (sigma_1..sigma_n-1)
            # and sigma_1..sigma_n-1 <= (||M||_F^2 / (n-1))^((n-1)/2); the SVD decides the rest
            head = stack[:, :n, :]
            prod = (np.einsum("kij,kij->k", head, head) / max(1, n - 1)) ** ((n - 1) / 2)
            sure = np.abs(np.linalg.det(head)) > 1e-9 * (1.0 + 1e-6) * prod
            res = sure.copy()
            if not sure.all():
                res[~sure] = np.linalg.svd(stack[~sure], compute_uv=False)[:, n - 1] > 1e-9
            ok[blk] = res
        sel = np.nonzero(ok)[0]
        if len(sel) == 0:
            return V[sel]
        packed = np.ascontiguousarray(np.packbits(T[sel], axis=1))
        keys = packed.view(np.dtype((np.void, packed.shape[1]))).ravel()
        _, first = np.unique(keys, return_index=True)  # first point of each tight set, as the loop below
        return V[sel[np.sort(first)]]
    if ok.any():
        # batched rank test: pad each point's tight rows to the same count (zero rows keep the rank)
        idx = np.nonzero(ok)[0]
        mT = int(cnt[idx].max())
        stack = np.zeros((len(idx), mT, n))
        for j, i in enumerate(idx):
            rows = A[T[i]]
            stack[j, :len(rows)] = rows
        sv = np.linalg.svd(stack, compute_uv=False)
        ok[idx] = sv[:, n - 1] > 1e-9
    keep, seen = [], set()
    for i in np.nonzero(ok)[0]:
        key = np.packbits(T[i]).tobytes()
        if key not in seen:
            seen.add(key)
            keep.append(i)
    return V[keep]


def volume(V: np.ndarray) -> float:
    """Volume of conv(V) by qhull (0 if not full-dimensional)."""
    n = V.shape[1]
    if len(V) <= n:
        return 0.0
    if n == 1:
        return float(V.max() - V.min())
    try:
        return float(ConvexHull(V).volume)
    except (QhullError, ValueError):
        return 0.0


def lp_max(c: np.ndarray, A: np.ndarray, b: np.ndarray) -> tuple[str, float, np.ndarray | None]:
    """max c^T x s.t. A x <= b; returns (status 'optimal'|'infeasible'|'unbounded', value, x)."""
    res = linprog(-c, A_ub=A, b_ub=b, bounds=[(None, None)] * len(c), method="highs")
    if res.status == 0:
        return "optimal", float(-res.fun), res.x
    if res.status == 2:
        return "infeasible", -np.inf, None
    if res.status == 3:
        return "unbounded", np.inf, None
    raise RuntimeError(f"linear program failed: {res.message}")


def is_feasible(A: np.ndarray, b: np.ndarray) -> bool:
    """True when {x : A x <= b} is nonempty (LP; no LP when the origin already satisfies it)."""
    n = A.shape[1]
    slack = 1e-10 * max(1.0, float(np.abs(b).max(initial=0)))
    if FAST and np.all(0.0 <= b + slack):
        return True
    res = linprog(np.zeros(n), A_ub=A, b_ub=b + 1e-10 * max(1.0, float(np.abs(b).max(initial=0))),
                  bounds=[(None, None)] * n, method="highs")
    if res.status == 0:
        return True
    if res.status == 2:
        return False
    raise RuntimeError(f"linear program failed: {res.message}")


def lp_bounded(A: np.ndarray) -> bool:
    """{x : A x <= b} (nonempty) is bounded iff rank A = n and A^T y = 0 for some y >= 1 (Stiemke); one LP."""
    m, n = A.shape
    if m <= n or np.linalg.matrix_rank(A) < n:
        return False
    if FAST and _has_box_rows(A):
        return True
    res = linprog(np.zeros(m), A_eq=A.T, b_eq=np.zeros(n), bounds=[(1.0, None)] * m, method="highs")
    return bool(res.status == 0)


def _has_box_rows(A: np.ndarray) -> bool:
    """A has rows +e_i and -e_i (within 1e-12) for every axis i: then A^T y = 0 with y >= 1 (add to the
    box rows what the sum of all rows leaves over), so the Stiemke LP of lp_bounded is feasible."""
    n = A.shape[1]
    k = np.argmax(np.abs(A), axis=1)
    lead = A[np.arange(len(A)), k]
    off = np.abs(A).sum(axis=1) - np.abs(lead)
    axis = (np.abs(lead) >= 1.0 - 1e-12) & (off <= 1e-12)
    signed = set(zip(k[axis].tolist(), (lead[axis] > 0).tolist(), strict=True))
    return bool(len(signed) == 2 * n)


def lp_minimal(A: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Indices of non-redundant rows of A x <= b (one LP per row; rows assumed unit norm, P nonempty)."""
    m, n = A.shape
    # exact duplicates first (cheap)
    keep = list(unique_rows(np.hstack([A, b[:, None]]), 1e-12))
    j = 0
    while j < len(keep):
        row = keep[j]
        others = [k for k in keep if k != row]
        if not others:
            j += 1
            continue
        res = linprog(-A[row], A_ub=np.vstack([A[others], A[row]]), b_ub=np.r_[b[others], b[row] + 1.0],
                      bounds=[(None, None)] * n, method="highs")
        if res.status == 0 and -res.fun <= b[row] + tol:
            keep.pop(j)
        else:
            j += 1
    return np.array(sorted(keep), dtype=int)
