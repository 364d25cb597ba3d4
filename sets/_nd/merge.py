"""Merging near-duplicates in n-D: close pairs of rows (a KD-tree behind a one-projection early exit), unique rows
within a tolerance, clusters of close points, exact unique rows by lexsort.
"""
from __future__ import annotations

import numpy as np

from .._planar import REL_TOL, scale_of
from .switch import KERNELS  # read when called: reference_path() switches it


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
    from scipy.spatial import cKDTree  # (here: scipy.spatial costs ~0.4 s of start-up)

    pairs: np.ndarray = cKDTree(M).query_pairs(tol, p=p, output_type="ndarray")
    return pairs


_PROBE = np.array([1.0, 0.6180339887498949, 0.41421356237309515, 0.7320508075688772, 0.2360679774997898,
                   0.8284271247461903])  # fixed, irrational-ish: rows rarely tie on it by accident


def unique_rows(M: np.ndarray, tol: float) -> np.ndarray:
    """Indices of rows of M kept after merging rows within tol (max-norm) of an earlier kept row."""
    if KERNELS.fast:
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
    from scipy.spatial import cKDTree

    pairs = close_pairs(V, tol) if KERNELS.fast else cKDTree(V).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return V
    if KERNELS.fast:  # the union-find below keeps the smallest index of each cluster: so do components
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


def unique_points(V: np.ndarray) -> np.ndarray:
    """np.unique(V, axis=0) (distinct rows, lexicographic order), by one lexsort."""
    if not KERNELS.fast or len(V) < 2:
        return np.unique(V, axis=0)
    S = V[np.lexsort(V.T[::-1])]
    return S[np.r_[True, np.any(S[1:] != S[:-1], axis=1)]]


def _first_of_each_row(R: np.ndarray) -> np.ndarray:
    """np.unique(R, axis=0, return_index=True)[1]: the first index of each distinct row (stable lexsort)."""
    if not KERNELS.fast or len(R) < 2:
        return np.unique(R, axis=0, return_index=True)[1]
    o = np.lexsort(R.T[::-1])
    S = R[o]
    return o[np.r_[True, np.any(S[1:] != S[:-1], axis=1)]]
