"""Linear programs on {x : A x <= b} (HiGHS): maximise a linear function, feasibility, boundedness (one Stiemke
LP, none for box rows) and redundancy removal (one LP per row).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .merge import unique_rows
from .switch import KERNELS  # read when called: reference_path() switches it


def linprog(*args: Any, **kwargs: Any) -> Any:
    """scipy.optimize.linprog, imported on first use: scipy.optimize costs ~0.6 s of start-up (an agent's design
    rarely needs an LP, and a fleet starts many agents)."""
    from scipy.optimize import linprog as _linprog  # type: ignore[import-not-found, import-untyped, unused-ignore]

    return _linprog(*args, **kwargs)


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
    if KERNELS.fast and np.all(0.0 <= b + slack):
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
    if KERNELS.fast and _has_box_rows(A):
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
