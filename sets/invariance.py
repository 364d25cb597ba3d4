"""Invariant sets of the paper: RPI sequence Z_i (section 6.1), mRPI outer bound (5.1),
maximal positively invariant set Ω (6.2) and the N-step feasible set X̄_N (5.2)."""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from . import _nd
from .polytope import CONTAINS_TOL, Polytope, hausdorff_distance


# ---------------------------------------------------------------------------- checks
def _square(M: ArrayLike, name: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains NaN or inf")
    return M


def _bounded_nonempty(P: object, name: str, n: int) -> Polytope:
    if not isinstance(P, Polytope):
        raise TypeError(f"{name} must be a Polytope, got {type(P).__name__}")
    if P.dim != n:
        raise ValueError(f"{name} is {P.dim}-D but the system is {n}-D")
    if not P.is_bounded:
        raise ValueError(f"{name} must be bounded")
    if P.is_empty:
        raise ValueError(f"{name} is empty")
    return P


def _spectral_radius_check(A_K: np.ndarray) -> np.ndarray:
    lam = np.linalg.eigvals(A_K)
    rho = float(np.max(np.abs(lam)))
    if rho >= 1.0 - 1e-12:
        raise ValueError(f"A_K is not Schur (spectral radius {rho:.6g} >= 1): choose K so that every "
                         "eigenvalue of A + B K lies strictly inside the unit circle")
    return lam


def _slack(g: np.ndarray, tol: float) -> float:
    """Relative slack: tol times the largest |b_i| (unit rows), so tiny and huge sets are judged alike."""
    return tol * max(float(np.abs(g).max(initial=0.0)), 1e-300)


def is_rpi(Z: Polytope, A_K: ArrayLike, W: Polytope, tol: float = CONTAINS_TOL) -> bool:
    """Definition 1: A_K Z ⊕ W ⊆ Z, checked facet-wise h_Z(A_K^T a) + h_W(a) <= b + tol * max|b|."""
    A_K = _square(A_K, "A_K")
    n = A_K.shape[0]
    _bounded_nonempty(Z, "Z", n)
    _bounded_nonempty(W, "W", n)
    F, g = Z.hrep()
    return bool(np.all(Z.support(F @ A_K) + W.support(F) <= g + _slack(g, tol)))


def is_invariant(S: Polytope, A_cl: ArrayLike, tol: float = CONTAINS_TOL) -> bool:
    """Positive invariance A_cl S ⊆ S (Proposition 2 condition (13)): h_S(A_cl^T a) <= b + tol * max|b|."""
    A_cl = _square(A_cl, "A_cl")
    n = A_cl.shape[0]
    if not isinstance(S, Polytope) or S.dim != n:
        raise ValueError(f"S must be a {n}-D Polytope")
    if S.is_empty:
        return True
    if _nd.KERNELS.fast and n <= 4 and S.is_bounded:
        # vertices first: their hull gives the facets without one LP per row, and h_S(A_cl^T a_i) is
        # the largest a_i . A_cl v over the vertices v
        V = S.vertices
        if len(V) == 0:
            return True
        F, g = S.hrep()
        return bool(np.all((F @ A_cl @ V.T).max(axis=1) <= g + _slack(g, tol)))
    F, g = S.hrep()
    return bool(np.all(S.support(F @ A_cl) <= g + _slack(g, tol)))


# ---------------------------------------------------------------------------- Z_0 (Olaru et al. 2010)
def _modal_z0(A_K: np.ndarray, W: Polytope) -> Polytope:
    """Z_0 = {x : |V^-1 x| <= (I - |Λ|)^-1 max_w |V^-1 w|} with real Jordan blocks for complex λ."""
    n = A_K.shape[0]
    lam, Vc = np.linalg.eig(A_K)
    WV = W.vertices
    if np.linalg.cond(Vc) > 1e10:
        return _schur_z0(A_K, W, lam)
    cols: list[np.ndarray] = []
    blocks: list[tuple[str, float]] = []  # ("real", |λ|) or ("complex", |λ|)
    used = np.zeros(n, dtype=bool)
    for i in range(n):
        if used[i]:
            continue
        used[i] = True
        if abs(lam[i].imag) <= 1e-12 * max(1.0, abs(lam[i])):
            v = Vc[:, i].real if np.linalg.norm(Vc[:, i].real) > 1e-8 else Vc[:, i].imag
            cols.append(v / np.linalg.norm(v))
            blocks.append(("real", abs(lam[i])))
        else:
            j = next(k for k in range(n) if not used[k] and abs(lam[k] - np.conj(lam[i])) <= 1e-9 * max(1, abs(lam[i])))
            used[j] = True
            v = Vc[:, i] if lam[i].imag > 0 else Vc[:, j]
            cols += [v.real, v.imag]
            blocks.append(("complex", abs(lam[i])))
    T = np.column_stack(cols)
    if np.linalg.cond(T) > 1e10:  # e.g. a repeated real eigenvalue whose eigenvectors came out parallel
        return _schur_z0(A_K, W, lam)
    Tinv = np.linalg.inv(T)
    Zw = WV @ Tinv.T  # disturbance vertices in modal coordinates
    rows: list[np.ndarray] = []
    rhs: list[float] = []
    k = 0
    for kind, mod in blocks:
        if kind == "real":
            beta = float(np.max(np.abs(Zw[:, k])))
            c = beta / (1.0 - mod)
            e = np.zeros(n)
            e[k] = 1.0
            rows += [e, -e]
            rhs += [c, c]
            k += 1
        else:
            beta = float(np.max(np.linalg.norm(Zw[:, k:k + 2], axis=1)))
            m = 8
            while math.cos(math.pi / m) < 0.5 * (1.0 + mod) and m < 4096:
                m *= 2
            r = beta / (1.0 - mod / math.cos(math.pi / m))
            for t in np.arange(m) * 2 * math.pi / m:
                e = np.zeros(n)
                e[k], e[k + 1] = math.cos(t), math.sin(t)
                rows.append(e)
                rhs.append(r)
            k += 2
    G = np.array(rows)
    h = np.array(rhs)
    if np.all(h <= 0):
        return Polytope.from_vertices(np.zeros((1, n)))
    if n == 2 and all(kind == "real" for kind, _ in blocks):
        c1, c2 = h[0], h[2]
        V = np.array([[c1, -c2], [c1, c2], [-c1, c2], [-c1, -c2]]) @ T.T  # CCW box corners, mapped
        return Polytope.from_vertices(V)
    if all(kind == "real" for kind, _ in blocks) and n <= 10 and np.all(h > 0):
        half = h[::2]  # box in modal coordinates: its 2^n corners mapped by T are the vertices
        corners = np.array(list(itertools.product(*[(-cj, cj) for cj in half])))
        return Polytope.from_vertices(corners @ T.T)
    return Polytope(G @ Tinv, h)


def _schur_z0(A_K: np.ndarray, W: Polytope, lam: np.ndarray) -> Polytope:
    """Defective A_K: box in scaled real-Schur coordinates, ||D^-1 T D||_inf < 1 (same RPI argument)."""
    from scipy.linalg import schur

    if np.any(np.abs(lam.imag) > 1e-9):
        raise ValueError("A_K has defective (repeated, non-diagonalizable) complex eigenvalues; "
                         "perturb the poles slightly so they are distinct")
    n = A_K.shape[0]
    T, Q = schur(A_K, output="real")
    rho = float(np.max(np.abs(lam)))
    target = 0.5 * (1.0 + rho)
    delta = 1.0
    for _ in range(200):
        D = delta ** np.arange(n)
        J = T * (D[None, :] / D[:, None])
        gamma = float(np.max(np.sum(np.abs(J), axis=1)))
        if gamma <= target:
            break
        delta *= 0.5
    else:
        raise ValueError("could not build an initial RPI set for this A_K; check that it is Schur")
    M = Q * D[None, :]
    Minv = np.linalg.inv(M)
    beta = float(np.max(np.abs(W.vertices @ Minv.T)))
    c = beta / (1.0 - gamma)
    G = np.vstack([Minv, -Minv])
    return Polytope(G, np.full(2 * n, c))


def rpi_sequence(A_K: ArrayLike, W: Polytope, k: int) -> list[Polytope]:
    """Nested RPI sets Z_0 ⊇ ... ⊇ Z_k with Z_{i+1} = A_K Z_i ⊕ W (Olaru et al. 2010; Figure 2).

    Z_0 = {x : |V^-1 x| <= (I - |Λ|)^-1 max_{w∈W} |V^-1 w|} for A_K = V Λ V^-1 (complex pairs: real
    2x2 blocks bounded by a regular polygon; defective A_K: a box in scaled real-Schur coordinates).
    Raises ValueError if A_K is not Schur.  In 2-D a vertex is merged once it lies within
    REL_TOL * scale of its neighbours' chord, so for a box W and real poles the vertex count is
    exactly 4(k+1) while A_K^k W stays resolvable in double precision (k <= 43 for the paper's
    double integrator, poles {0.7, 0.6}) and then saturates; the set stays correct (tests: k = 100).
    """
    A_K = _square(A_K, "A_K")
    n = A_K.shape[0]
    _bounded_nonempty(W, "W", n)
    if int(k) != k or k < 0:
        raise ValueError(f"k must be a nonnegative integer, got {k}")
    _spectral_radius_check(A_K)
    Z = [_modal_z0(A_K, W)]
    for _ in range(int(k)):
        Z.append(A_K @ Z[-1] + W)
    return Z


# ---------------------------------------------------------------------------- mRPI outer bound
@dataclass
class MRPIResult:
    """F(α, s) = (1 - α)^-1 ⊕_{i<s} A_K^i W of Raković et al. 2005; Z is RPI, F_∞ ⊆ Z ⊆ F_∞ ⊕ ε B."""

    Z: Polytope
    s: int
    alpha: float
    eps: float
    norm: str


def mrpi_outer(A_K: ArrayLike, W: Polytope, eps: float = 1e-3, norm: str = "inf",
               s_max: int = 10000) -> MRPIResult:
    """ε-outer RPI approximation of Z* = ⊕ A_K^i W (section 5.1), Raković et al. 2005 α/s/M(s) test.

    norm="inf": Raković's M(s) = max_j max(Σ h_W(±A_K^i^T e_j)), so Z ⊆ F_∞ ⊕ ε B_∞ (as in the paper).
    norm="2": M(s) = Σ_i max_{w∈vert W} ||A_K^i w||_2, so the Euclidean Hausdorff distance to F_∞ is <= ε.
    Returns MRPIResult(Z, s, alpha, eps, norm).  2-D: one edge merge of the s polygons (fast); n-D: s
    vertex-pair Minkowski sums with qhull, whose vertex count grows fast beyond 3-D (use per-axis sets).
    """
    A_K = _square(A_K, "A_K")
    n = A_K.shape[0]
    _bounded_nonempty(W, "W", n)
    if not (eps > 0 and np.isfinite(eps)):
        raise ValueError(f"eps must be a positive number, got {eps}")
    norm = str(norm)
    if norm not in ("inf", "2"):
        raise ValueError("norm must be 'inf' or '2'")
    _spectral_radius_check(A_K)
    F, g = W.hrep()
    if np.any(g <= 1e-12 * max(1.0, float(np.abs(g).max()))):
        raise ValueError("W must contain the origin in its interior (needed by the α/s criterion)")
    WV = W.vertices
    Ai = np.eye(n)  # A_K^i
    sum_pos = np.zeros(n)
    sum_neg = np.zeros(n)
    sum2 = 0.0
    for s in range(1, s_max + 1):  # noqa: B007 - s (the terms taken) is the result
        # add term i = s-1 to M(s)
        P = WV @ Ai.T  # vertices of A^i W
        sum_pos += P.max(axis=0)
        sum_neg += (-P).max(axis=0)
        sum2 += float(np.max(np.linalg.norm(P, axis=1)))
        Ai = A_K @ Ai  # A_K^s
        alpha = float(np.max((WV @ Ai.T @ F.T).max(axis=0) / g))
        alpha = max(alpha, 0.0)
        M = float(max(sum_pos.max(), sum_neg.max())) if norm == "inf" else sum2
        if alpha < 1.0 and alpha <= eps / (eps + M):
            break
    else:
        raise ValueError(f"mrpi_outer: no s <= {s_max} met the α/s criterion; increase s_max or eps")
    # F_s = ⊕_{i<s} A_K^i W (in 2-D one edge merge of all s polygons)
    terms = [W] if n != 2 else [np.eye(n) @ W]
    Ai = np.eye(n)
    for _ in range(1, s):
        Ai = A_K @ Ai
        terms.append(Ai @ W)
    Fs = Polytope.minkowski_sum(terms)
    Z = (1.0 / (1.0 - alpha)) * Fs
    return MRPIResult(Z=Z, s=s, alpha=alpha, eps=float(eps), norm=norm)


# ---------------------------------------------------------------------------- MPI set Ω
@dataclass
class MPIResult:
    """Ω iteration of section 6.2: the set, iterations done, which rule stopped it, and diagnostics."""

    set: Polytope
    iterations: int
    stopped_by: str  # "exact" | "hausdorff" | "max_iter" | "empty"
    invariant: bool
    distances: list[float] = field(default_factory=list)  # relative Hausdorff distance per iteration


def _size(P: Polytope) -> float:
    V = P.vertices
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) if len(V) else 0.0


def max_positive_invariant(A_cl: ArrayLike, X: Polytope, rule: str = "exact", tol: float = 1e-4,
                           max_iter: int = 500) -> MPIResult:
    """Maximal positively invariant Ω ⊆ X of x+ = A_cl x: Ω_{i+1} = Ω_i ∩ A_cl^-1 Ω_i (section 6.2).

    rule="exact" stops when Ω_{l+1} = Ω_l (i.e. A_cl Ω_l ⊆ Ω_l up to CONTAINS_TOL);
    rule="hausdorff" also stops when d_H(Ω_{i+1}, Ω_i) <= tol * diam(bounding box of Ω_i)
    (then the set need not be invariant: see .invariant). Both stop after max_iter iterations.
    """
    A_cl = _square(A_cl, "A_cl")
    n = A_cl.shape[0]
    if not isinstance(X, Polytope) or X.dim != n:
        raise ValueError(f"X must be a {n}-D Polytope")
    if rule not in ("exact", "hausdorff"):
        raise ValueError("rule must be 'exact' or 'hausdorff'")
    if rule == "hausdorff" and not X.is_bounded:
        raise ValueError("rule='hausdorff' needs a bounded X")
    omega = X
    dists: list[float] = []
    for it in range(max_iter + 1):
        if omega.is_empty:
            return MPIResult(omega, it, "empty", True, dists)
        if is_invariant(omega, A_cl):
            return MPIResult(omega, it, "exact", True, dists)
        if it == max_iter:
            break
        new = omega & omega.inverse_image(A_cl)  # inside the bounded Ω_i: no boundedness LP
        if rule == "hausdorff":
            if new.is_empty:
                return MPIResult(new, it + 1, "empty", True, dists)
            size = _size(omega)
            d = hausdorff_distance(new, omega) / size if size > 0 else 0.0
            dists.append(d)
            if d <= tol:
                return MPIResult(new, it + 1, "hausdorff", is_invariant(new, A_cl), dists)
        omega = new
    return MPIResult(omega, max_iter, "max_iter", is_invariant(omega, A_cl), dists)


# ---------------------------------------------------------------------------- N-step set X̄_N
@dataclass
class FeasibleSetResult:
    """X̄_N of section 5.2 and the whole sequence [X̄_1, ..., X̄_N]."""

    X_N: Polytope
    sequence: list[Polytope]


def _pre(A: np.ndarray, B: np.ndarray, X: Polytope, U: Polytope, S: Polytope, Ainv: np.ndarray | None) -> Polytope:
    """One-step set {x ∈ X : ∃u ∈ U, A x + B u ∈ S}."""
    n, m = B.shape
    if S.is_empty:
        return Polytope.empty(n)
    if Ainv is not None:
        image: Polytope = Ainv @ (S + (-B) @ U)
        return image & X
    FX, gX = X.hrep(minimal=False)
    FU, gU = U.hrep(minimal=False)
    FS, gS = S.hrep()
    H = np.vstack([np.hstack([FX, np.zeros((len(FX), m))]),
                   np.hstack([np.zeros((len(FU), n)), FU]),
                   np.hstack([FS @ A, FS @ B])])
    lifted = Polytope(H, np.concatenate([gX, gU, gS]))
    return lifted.project(list(range(n)))


def feasible_set(A: ArrayLike, B: ArrayLike, X: Polytope, U: Polytope, X_f: Polytope, N: int,
                 method: str = "auto") -> FeasibleSetResult:
    """X̄_1 = {x̄ ∈ X̄ | ∃ū ∈ Ū: A x̄ + B ū ∈ X̄_f}, X̄_{i+1} likewise from X̄_i (section 5.2).

    method="auto" uses X̄_{i+1} = X̄ ∩ A^-1 (X̄_i ⊕ (-B Ū)) when A is invertible (fast, 2-D path), else
    "projection": vertex enumeration of the lifted (x, u) polytope and projection onto x.
    """
    A = _square(A, "A")
    n = A.shape[0]
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B.reshape(n, -1)
    if B.ndim != 2 or B.shape[0] != n or not np.all(np.isfinite(B)):
        raise ValueError(f"B must be a finite ({n}, m) matrix, got shape {B.shape}")
    m = B.shape[1]
    _bounded_nonempty(X, "X", n)
    _bounded_nonempty(U, "U", m)
    if not isinstance(X_f, Polytope) or X_f.dim != n:
        raise ValueError(f"X_f must be a {n}-D Polytope")
    if int(N) != N or N < 1:
        raise ValueError(f"N must be a positive integer, got {N}")
    if method not in ("auto", "projection"):
        raise ValueError("method must be 'auto' or 'projection'")
    Ainv = None
    if method == "auto" and np.linalg.cond(A) < 1e10:
        Ainv = np.linalg.inv(A)
    seq = []
    S = X_f
    for _ in range(int(N)):
        S = _pre(A, B, X, U, S, Ainv)
        S.vertices  # noqa: B018 - computed now (what the next step and the caller use)
        seq.append(S)
    return FeasibleSetResult(X_N=seq[-1], sequence=seq)
