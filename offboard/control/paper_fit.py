"""The paper's |ū| table as a measurement: the bound on |ū| of one axis for a K and a W (Ū = U ⊖ KZ with Z = Z_i of
the RPI sequence or the exact mRPI), and the fits of W to the paper's three published bounds.

The paper gives W only as a picture (its Figure 1), so its one numeric table, the bound on |ū| for three K
tunings with Z = Z_6, is what a W is fitted to. For a symmetric box W = [-a_p, a_p] x [-a_v, a_v] every
bound is affine in (a_p, a_v) (Z_0, Z_6 and the mRPI all scale linearly with the box), so the minimax fit and
the set of boxes within the tolerance are linear programs. `offboard reproduce` reports them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from sets import Polytope

PAPER_POLES = ((0.3, 0.2), (0.7, 0.6), (0.9, 0.8))
PAPER_U_BAR = (0.34, 0.54, 0.59)
FIT_TOL = 0.03  # m/s^2: a W "matches the table" when all three bounds are within this of the paper's
MRPI_TERMS = 400  # terms of the exact mRPI support sum (0.9^400 ~ 5e-19)


def kz_support(A: np.ndarray, B: np.ndarray, K: np.ndarray, W: Polytope, Z_kind: str,
               i: int = 6) -> tuple[float, Polytope | None, float]:
    """(max |K z| over Z, Z or None, Z_0 part) for Z = Z_i of rpi_sequence ("rpi") or the exact mRPI ("mrpi").

    For "rpi", Z_i = A_K^i Z_0 ⊕ (⊕_{j<i} A_K^j W), so h_Z(k) = h_Z0(A_K^i' k) + sum_j h_W(A_K^j' k); the Z_0
    part is returned (the share of KZ that Z_0 still contributes after i iterations). For "mrpi" the support
    of Z* = ⊕_j A_K^j W is summed exactly (MRPI_TERMS terms) and no polytope is built."""
    from sets import rpi_sequence

    AK = A + B @ K
    k = np.asarray(K, float).reshape(-1)
    if Z_kind == "rpi":
        seq = rpi_sequence(AK, W, i)
        Z = seq[-1]
        side = max(float(Z.support(k)), float(Z.support(-k)))
        d = np.linalg.matrix_power(AK, i).T @ k
        z0 = max(float(seq[0].support(d)), float(seq[0].support(-d)))
        return side, Z, z0
    D, hp, hm = k.copy(), 0.0, 0.0
    for _ in range(MRPI_TERMS):
        hp += float(W.support(D))
        hm += float(W.support(-D))
        D = AK.T @ D
    return max(hp, hm), None, 0.0


def u_bar_bound(A: np.ndarray, B: np.ndarray, K: np.ndarray, W: Polytope, Z_kind: str, i: int = 6,
                u_max: float = 1.0) -> float:
    """The paper's |ū| bound on one axis: Ū = U ⊖ KZ (11) with U = [-u_max, u_max] is
    [-u_max + h_Z(-K'), u_max - h_Z(K')], so |ū| <= u_max - max(h_Z(K'), h_Z(-K')) (its smaller side)."""
    return u_max - kz_support(A, B, K, W, Z_kind, i)[0]


def fit_box(A: np.ndarray, B: np.ndarray, poles: Any, paper: ArrayLike, i: int = 6, u_max: float = 1.0,
            Z_kind: str = "rpi", tol: float = FIT_TOL) -> dict[str, Any]:
    """Minimax fit of a symmetric box W = [-a_p, a_p] x [-a_v, a_v] to the paper's bounds, and the boxes within tol.

    max|KZ| is linear in (a_p, a_v) (module docstring), so bound_j = u_max - alpha_j a_p - beta_j a_v; alpha and
    beta come from two boxes, the fit is the LP min t s.t. |bound_j - paper_j| <= t, and the matching set
    {|bound_j - paper_j| <= tol} is a polygon whose extent along each parameter is two more LPs."""
    from scipy.optimize import linprog

    from offboard.control import model
    from sets import Polytope

    s = 1e-3
    coef = []
    for poles_j in poles:
        K = model.place_poles(A, B, poles_j)
        k1 = kz_support(A, B, K, Polytope.box([-s, -s], [s, s]), Z_kind, i)[0]
        k2 = kz_support(A, B, K, Polytope.box([-2 * s, -s], [2 * s, s]), Z_kind, i)[0]
        coef.append(((k2 - k1) / s, (2 * k1 - k2) / s))
    C = np.array(coef)  # bound_j = u_max - C[j] @ (a_p, a_v)
    target = u_max - np.asarray(paper, float)  # the max|KZ| each published bound implies
    A_ub = np.vstack([np.c_[C, -np.ones(len(C))], np.c_[-C, -np.ones(len(C))]])
    b_ub = np.concatenate([target, -target])
    r = linprog([0, 0, 1], A_ub=A_ub, b_ub=b_ub, bounds=[(0, None)] * 3, method="highs")
    a_p, a_v, worst = (float(v) for v in r.x)
    G = np.vstack([C, -C])
    h = np.concatenate([target + tol, -(target - tol)])
    ranges: dict[str, tuple[float, ...]] = {}
    for j, name in enumerate(("a_p", "a_v")):
        ext = []
        for sign in (1, -1):
            c = np.zeros(2)
            c[j] = sign
            q = linprog(c, A_ub=G, b_ub=h, bounds=[(0, None)] * 2, method="highs")
            ext.append(float(q.x[j]) if q.status == 0 else float("nan"))
        ranges[name] = tuple(ext)
    # one-parameter slices through the fit: the other parameter held at its fitted value
    slices: dict[str, tuple[float, float]] = {}
    for j, name in enumerate(("a_p", "a_v")):
        other = (a_v, a_p)[j]
        lo, hi = 0.0, np.inf
        for g, hh in zip(G, h, strict=True):
            rest = hh - g[1 - j] * other
            if g[j] > 0:
                hi = min(hi, rest / g[j])
            elif g[j] < 0:
                lo = max(lo, rest / g[j])
        slices[name] = (lo, hi)
    return dict(a_p=a_p, a_v=a_v, worst=worst, coef=C, bounds=u_max - C @ np.array([a_p, a_v]),
                ranges=ranges, slices=slices, tol=tol)


def fit_scale(A: np.ndarray, B: np.ndarray, poles: Any, paper: ArrayLike, W: Polytope, i: int = 6, u_max: float = 1.0,
              Z_kind: str = "rpi") -> tuple[float, np.ndarray]:
    """Best uniform scale s of a fixed W shape (minimax over the three bounds): (s, bounds at s)."""
    from scipy.optimize import linprog

    from offboard.control import model

    g = np.array([kz_support(A, B, model.place_poles(A, B, pj), W, Z_kind, i)[0] for pj in poles])
    target = u_max - np.asarray(paper, float)
    r = linprog([0, 1], A_ub=np.vstack([np.c_[g, -np.ones(3)], np.c_[-g, -np.ones(3)]]),
                b_ub=np.concatenate([target, -target]), bounds=[(0, None)] * 2, method="highs")
    return float(r.x[0]), u_max - g * float(r.x[0])
