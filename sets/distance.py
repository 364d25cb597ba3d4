"""Euclidean metric queries on polytopes: the largest inscribed (Chebyshev) ball and the distance of points to a
polytope (exact in 1-D and 2-D, Wolfe's minimum-norm point or a QP in n-D); the Hausdorff distance of two polytopes
(sets/polytope.py `hausdorff_distance`) is built on the latter.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from . import _nd, _planar

if TYPE_CHECKING:
    from .polytope import Polytope


class ChebyshevBall(NamedTuple):
    """Largest ball inside a polytope: center (n,) and radius."""

    center: np.ndarray
    radius: float


def chebyshev_ball(P: Polytope) -> ChebyshevBall:
    """Center and radius of the largest Euclidean ball inside P (LP on its rows, which are unit norm)."""
    A, b = P._any_hrep() if P._Amin is None else P._hrep()
    n = P._n
    c = np.zeros(n + 1)
    c[-1] = 1.0
    Aext = np.hstack([A, np.ones((len(A), 1))])  # rows are unit norm
    Aext = np.vstack([Aext, np.r_[np.zeros(n), -1.0]])
    bext = np.r_[b, 0.0]
    status, val, sol = _nd.lp_max(c, Aext, bext)
    if status == "infeasible":
        raise ValueError("chebyshev_center of an empty polytope; check the constraints")
    if status == "unbounded" or sol is None:
        raise ValueError("chebyshev_center: P contains arbitrarily large balls (unbounded)")
    return ChebyshevBall(sol[:n], float(max(sol[n], 0.0)))


def distance_to_polytope(points: ArrayLike, P: Polytope) -> np.ndarray:
    """Euclidean distance of each point (m, n) to the bounded polytope P (0 inside); QP in n-D."""
    X = np.atleast_2d(np.asarray(points, dtype=float))
    V = P._need_vertices("distance")
    if len(V) == 0:
        raise ValueError("distance to an empty polytope is undefined")
    if P.dim == 2:
        return _planar.distance_to(X, V)
    if P.dim == 1:
        lo, hi = V.min(), V.max()
        x = X[:, 0]
        out1: np.ndarray = np.maximum(0.0, np.maximum(lo - x, x - hi))
        return out1
    A, b = P._hrep()
    inside = np.all(X @ A.T <= b + 1e-12 * _planar.scale_of(V), axis=1)
    out = np.zeros(len(X))
    for k in np.nonzero(~inside)[0]:
        d = _wolfe_distance(X[k], V)
        out[k] = _qp_distance(X[k], A, b) if d is None else d
    return out


def _wolfe_distance(x: np.ndarray, V: np.ndarray, max_iter: int = 500) -> float | None:
    """Distance from x to conv(V) by Wolfe's minimum-norm-point algorithm (finite, exact up to
    round-off); None if it did not converge (the caller then solves a QP)."""
    y = _wolfe_nearest(x, V, max_iter)
    return None if y is None else float(np.linalg.norm(y - x))


def _wolfe_nearest(x: np.ndarray, V: np.ndarray, max_iter: int = 500) -> np.ndarray | None:
    """Nearest point of conv(V) to x (Wolfe 1976), or None if it did not converge."""
    P = V - x
    s2 = float(np.max(np.einsum("ij,ij->i", P, P)))
    eps = 1e-12 * s2
    i = int(np.argmin(np.einsum("ij,ij->i", P, P)))
    S = [i]
    lam = np.array([1.0])
    y = P[i].copy()
    for _ in range(max_iter):
        j = int(np.argmin(P @ y))
        if y @ y - P[j] @ y <= eps or j in S:
            nearest: np.ndarray = x + y
            return nearest
        S.append(j)
        lam = np.append(lam, 0.0)
        for _inner in range(len(S) + 5):
            PS = P[S]
            k = len(S)
            K = np.block([[PS @ PS.T, np.ones((k, 1))], [np.ones((1, k)), np.zeros((1, 1))]])
            mu = np.linalg.lstsq(K, np.r_[np.zeros(k), 1.0], rcond=None)[0][:k]
            if np.all(mu > 1e-14):
                lam = mu
                break
            neg = mu <= 1e-14
            den = lam[neg] - mu[neg]
            with np.errstate(divide="ignore", invalid="ignore"):
                ratios = np.where(den > 0, lam[neg] / den, np.inf)
            theta = float(min(1.0, ratios.min()))
            lam = lam + theta * (mu - lam)
            keep = lam > 1e-14
            if not keep.any():
                return None
            S = [S[t] for t in range(k) if keep[t]]
            lam = lam[keep]
            lam = lam / lam.sum()
        else:
            return None
        y = P[S].T @ lam
    return None


def _qp_distance(x: np.ndarray, A: np.ndarray, b: np.ndarray) -> float:
    """min ||y - x|| s.t. A y <= b (distance to the polytope): QP (proxqp) polished by KKT on its active set."""
    import qpsolvers

    n = len(x)
    y = qpsolvers.solve_qp(np.eye(n), -x, G=A, h=b, solver="proxqp", eps_abs=1e-12, eps_rel=0.0)
    if y is None:
        y = qpsolvers.solve_qp(np.eye(n), -x, G=A, h=b, solver="clarabel")
    if y is None:
        raise RuntimeError("distance QP failed; the polytope may be badly conditioned")
    # polish: y = x - A_J^T μ on the active rows J with μ >= 0 (exact when J is right)
    s = max(1.0, float(np.abs(b).max()))
    J = np.nonzero(A @ y >= b - 1e-7 * s)[0]
    if len(J):
        AJ = A[J]
        mu = np.linalg.lstsq(AJ @ AJ.T, AJ @ x - b[J], rcond=None)[0]
        y2 = x - AJ.T @ mu
        if np.all(mu >= -1e-12) and np.all(A @ y2 <= b + 1e-12 * s):
            y = y2
    return float(np.linalg.norm(y - x))
