"""Vertex enumeration in n-D: the vertices of {x : A x <= b} by qhull's halfspace intersection (about the origin or
the Chebyshev center) or cdd, polished on their tight facets and reduced to true extreme points.
"""
from __future__ import annotations

import cdd
import numpy as np

from .._planar import scale_of
from .lp import is_feasible, lp_bounded, lp_max
from .merge import merge_close_points
from .switch import KERNELS  # read when called: reference_path() switches it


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
    from scipy.spatial import QhullError  # (here: scipy.spatial costs ~0.4 s of start-up)

    m, n = A.shape
    if not (bounded is True and KERNELS.fast) and not lp_bounded(A):
        if not is_feasible(A, b):
            return np.zeros((0, n)), True
        return np.zeros((0, n)), False
    s = max(1.0, float(np.abs(b).max()))
    if KERNELS.fast and m and float(b.min()) > 1e-7 * s and float(b.min()) >= ORIGIN_MARGIN * float(b.max()):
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
    if KERNELS.fast:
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


def extreme_points(V: np.ndarray, A: np.ndarray, b: np.ndarray, ftol: float | None = None) -> np.ndarray:
    """Keep points of V that are vertices of {A x <= b}: tight facets of rank n; one per tight set."""
    n = V.shape[1]
    if len(V) == 0:
        return V
    if ftol is None:
        ftol = 1e-9 * scale_of(V)
    T = tight(V, A, b, ftol) if KERNELS.fast else np.abs(V @ A.T - b) <= ftol
    cnt = T.sum(axis=1)
    ok = cnt >= n
    if KERNELS.fast:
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
