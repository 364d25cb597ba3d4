"""Convex polytopes {x : A x <= b} with lazy H- and V-representations (2-D fast path, n-D via cdd/qhull).

Tolerances: rows of A are scaled to unit norm, so b and every ``tol`` below are Euclidean distances.
Vertices closer than ``REL_TOL * scale`` and facets within that of each other are merged
(``scale`` = largest absolute vertex coordinate); see sets/_planar.py.  Membership tests default to
an absolute slack of ``CONTAINS_TOL``.
"""
from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from . import _nd, _planar

REL_TOL = _planar.REL_TOL
CONTAINS_TOL = 1e-9
"""Default absolute slack (distance units) of contains / is_rpi / is_invariant."""


class ChebyshevBall(NamedTuple):
    """Largest ball inside a polytope: center (n,) and radius."""

    center: np.ndarray
    radius: float


def _as_matrix(M: ArrayLike, name: str) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.ndim == 0:
        M = M.reshape(1, 1)
    if M.ndim == 1:
        M = M.reshape(1, -1) if name == "A" else M.reshape(-1, 1)
    if M.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains NaN or inf entries; pass finite numbers")
    return M


class Polytope:
    """Convex polyhedron P = {x : A x <= b} in R^n (bounded: a polytope); immutable."""

    __array_ufunc__ = None  # so that numpy_matrix @ P calls P.__rmatmul__

    _n: int
    _Araw: np.ndarray | None  # the given rows (unit norm), None for a set built from points
    _braw: np.ndarray | None
    _V: np.ndarray | None  # extreme points; CCW loop in 2-D
    _Amin: np.ndarray | None  # minimal H-representation, once known
    _bmin: np.ndarray | None
    _bounded: bool | None
    _feasible: bool  # an LP found a point

    # ------------------------------------------------------------------ construction
    def __init__(self, A: ArrayLike, b: ArrayLike) -> None:
        """P = {x : A x <= b}; A (m, n), b (m,), finite."""
        A = _as_matrix(A, "A")
        b = np.asarray(b, dtype=float).reshape(-1)
        if b.shape[0] != A.shape[0]:
            raise ValueError(f"A has {A.shape[0]} rows but b has {b.shape[0]} entries; they must match")
        if not np.all(np.isfinite(b)):
            raise ValueError("b contains NaN or inf entries; drop rows that do not constrain instead")
        if A.shape[1] == 0:
            raise ValueError("A must have at least one column (the dimension of the space)")
        self._n = A.shape[1]
        A, b, infeasible = _nd.normalize_rows(A, b)
        self._Araw, self._braw = A, b
        self._V = None
        self._Amin = None
        self._bmin = None
        self._bounded = None
        self._feasible = False
        if infeasible:
            self._set_empty()
        elif len(A) == 0:
            self._bounded = False

    @classmethod
    def _from_points(cls, V: np.ndarray, n: int | None = None) -> Polytope:
        """conv(V), with V already validated; hull computed now."""
        self = object.__new__(cls)
        self._n = V.shape[1] if n is None else n
        self._Araw = self._braw = None
        self._Amin = self._bmin = None
        self._bounded = True
        self._feasible = False
        if len(V) == 0:
            self._set_empty()
            return self
        if self._n == 2:
            self._V = _planar.hull(V)
        else:
            Vh, A, b = _nd.hull(V)
            self._V = Vh
            if A is not None:
                self._Amin, self._bmin = A, b
        return self

    @classmethod
    def _from_loop(cls, V: np.ndarray) -> Polytope:
        """2-D polygon from a CCW vertex loop already cleaned by _planar."""
        self = object.__new__(cls)
        self._n = 2
        self._Araw = self._braw = None
        self._Amin = self._bmin = None
        self._bounded = True
        self._feasible = False
        self._V = V
        if len(V) == 0:
            self._set_empty()
        return self

    def _set_empty(self) -> None:
        n = self._n
        self._V = np.zeros((0, n))
        A = np.zeros((2, n))
        A[0, 0], A[1, 0] = 1.0, -1.0
        self._Amin, self._bmin = A, np.array([-1.0, -1.0])
        if self._Araw is None:
            self._Araw, self._braw = self._Amin, self._bmin
        self._bounded = True

    @classmethod
    def from_vertices(cls, V: ArrayLike) -> Polytope:
        """Convex hull conv{v_1..v_k} of the rows of V (k, n)."""
        V = np.asarray(V, dtype=float)
        if V.ndim == 1:
            V = V.reshape(1, -1)
        if V.ndim != 2 or V.shape[1] == 0:
            raise ValueError(f"V must have shape (number of vertices, n), got {V.shape}")
        if not np.all(np.isfinite(V)):
            raise ValueError("V contains NaN or inf entries; vertices must be finite")
        return cls._from_points(V)

    @classmethod
    def box(cls, lower: ArrayLike, upper: ArrayLike) -> Polytope:
        """Axis-aligned box {x : lower <= x <= upper}."""
        lo = np.asarray(lower, dtype=float).reshape(-1)
        hi = np.asarray(upper, dtype=float).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"lower has {lo.size} entries but upper has {hi.size}; they must match")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box bounds must be finite (no NaN or inf)")
        if np.any(lo > hi):
            raise ValueError(f"box needs lower <= upper, got lower={lo} upper={hi}")
        n = lo.size
        if n <= 12:
            V = np.array(list(itertools.product(*zip(lo, hi, strict=True))), dtype=float)
            return cls._from_points(V)
        return cls(np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([hi, -lo]))

    @classmethod
    def empty(cls, n: int) -> Polytope:
        """The empty set in R^n."""
        return cls._from_points(np.zeros((0, n)), n)

    @classmethod
    def product(cls, parts: Sequence[Polytope]) -> Polytope:
        """P_1 × ... × P_k from the parts' minimal H-representations (block-diagonal rows; no vertices
        are enumerated: for the 6-D Z and W of the coupled model). See cartesian_product for two sets."""
        if not parts or not all(isinstance(p, Polytope) for p in parts):
            raise TypeError("product needs a nonempty sequence of Polytopes")
        reps = [p.hrep() for p in parts]
        n = sum(p.dim for p in parts)
        A = np.zeros((sum(len(a) for a, _ in reps), n))
        r = c = 0
        for (Ap, _), p in zip(reps, parts, strict=True):
            A[r:r + len(Ap), c:c + p.dim] = Ap
            r, c = r + len(Ap), c + p.dim
        return cls(A, np.concatenate([b for _, b in reps]))

    @classmethod
    def minkowski_sum(cls, parts: Sequence[Polytope]) -> Polytope:
        """P_1 ⊕ ... ⊕ P_k (e.g. F_s = ⊕_{i<s} A_K^i W of mrpi_outer); in 2-D one edge merge of all the
        polygons, which is cheaper than k - 1 pairwise sums."""
        if not parts or not all(isinstance(p, Polytope) for p in parts):
            raise TypeError("minkowski_sum needs a nonempty sequence of Polytopes")
        first = parts[0]
        for p in parts[1:]:
            first._check_same_dim(p, "Minkowski sum")
        if first.dim == 2:
            loops = [p._need_vertices("Minkowski sum") for p in parts]
            if any(len(V) == 0 for V in loops):
                return cls.empty(2)
            return cls._from_loop(_planar.minkowski_sum_many(loops))
        out = first
        for p in parts[1:]:
            out = out + p
        return out

    # ------------------------------------------------------------------ representations
    @property
    def dim(self) -> int:
        """Dimension n of the ambient space R^n."""
        return self._n

    def _compute_vertices(self) -> None:
        A, b = self._raw()
        n = self._n
        if n == 2 and _planar.normals_bounded(A) and len(A) <= 150:  # pairwise O(m^3) path, else qhull
            self._V = _planar.hrep_to_loop(A, b)
            self._bounded = True
            if len(self._V) == 0:
                self._set_empty()
            return
        if n == 1:
            pos, neg = A[:, 0] > 0, A[:, 0] < 0
            hi = np.min(b[pos] / A[pos, 0]) if pos.any() else np.inf
            lo = np.max(b[neg] / A[neg, 0]) if neg.any() else -np.inf
            if lo > hi + 1e-9 * max(1.0, abs(lo), abs(hi)):
                self._set_empty()
                return
            if not (np.isfinite(lo) and np.isfinite(hi)):
                self._bounded = False
                return
            hi = max(hi, lo)
            self._V = np.array([[lo], [hi]]) if hi > lo else np.array([[lo]])
            self._bounded = True
            return
        V, bounded = _nd.h_to_v(A, b, bounded=self._bounded)  # n >= 3: _bounded True came from lp_bounded(A)
        if not bounded:
            self._bounded = False
            return
        self._bounded = True
        if len(V) == 0:
            self._set_empty()
            return
        if n == 2:
            self._V = _planar.hull(V)
        else:
            Vh, Am, bm = _nd.hull(V)
            self._V = Vh
            if Am is not None:
                self._Amin, self._bmin = Am, bm

    def _need_vertices(self, what: str) -> np.ndarray:
        if self._V is None and self._bounded is not False:
            self._compute_vertices()
        if self._V is None:
            raise ValueError(f"{what} needs a bounded polytope, but this one is unbounded; "
                             "add constraints that bound every direction")
        return self._V

    @property
    def vertices(self) -> np.ndarray:
        """Extreme points, shape (nv, n); counter-clockwise in 2-D; (0, n) if empty."""
        return self._need_vertices("vertices").copy()

    @property
    def is_bounded(self) -> bool:
        """True if P is bounded (the empty set counts as bounded)."""
        if self._bounded is None:
            A, b = self._raw()
            if self._n == 2 and _planar.normals_bounded(A):
                self._bounded = True
            elif self._n >= 3:
                if _nd.lp_bounded(A):
                    self._bounded = True
                elif not _nd.is_feasible(A, b):
                    self._set_empty()
                else:
                    self._bounded = False
                    self._feasible = True
            else:
                self._compute_vertices()
        return bool(self._bounded)

    @property
    def is_empty(self) -> bool:
        """True if P has no point."""
        if self._V is not None:
            return len(self._V) == 0
        if self.is_bounded and self._n <= 2:
            return len(self._need_vertices("is_empty")) == 0
        if self._V is not None:
            return len(self._V) == 0
        if self._feasible and _nd.FAST:  # an earlier LP found a point
            return False
        empty = not _nd.is_feasible(*self._raw())
        if empty:
            self._set_empty()
        else:
            self._feasible = True
        return empty

    def _compute_minimal_h(self) -> None:
        if self._V is not None:
            V = self._V
            if len(V) == 0:
                return
            if self._n == 2:
                self._Amin, self._bmin = _planar.loop_to_hrep(V)
                return
            Vh, A, b = _nd.hull(V)
            if A is None:
                A, b = _nd.cdd_v_to_h(V)
            self._Amin, self._bmin = A, b
            return
        if self.is_empty:
            self._set_empty()
            return
        if self._n >= 3:  # LP redundancy removal: no vertex enumeration (cheap for 6-D products)
            A, b = self._raw()
            keep = _nd.lp_minimal(A, b)
            self._Amin, self._bmin = A[keep], b[keep]
            return
        if self.is_bounded:
            self._need_vertices("A")
            self._compute_minimal_h()
            return
        self._Amin, self._bmin = _nd.cdd_minimal_h(*self._raw())

    def _raw(self) -> tuple[np.ndarray, np.ndarray]:
        """The rows P was built from (only a set built from points has none, and it has its vertices)."""
        assert self._Araw is not None and self._braw is not None
        return self._Araw, self._braw

    def _hrep(self) -> tuple[np.ndarray, np.ndarray]:
        if self._Amin is None:
            self._compute_minimal_h()
        assert self._Amin is not None and self._bmin is not None
        return self._Amin, self._bmin

    def _any_hrep(self) -> tuple[np.ndarray, np.ndarray]:
        """An H-representation, minimal if already known (cheapest available)."""
        if self._Amin is not None and self._bmin is not None:
            return self._Amin, self._bmin
        if self._Araw is not None and self._braw is not None:
            return self._Araw, self._braw
        return self._hrep()

    def hrep(self, minimal: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) with unit-norm rows, P = {x : A x <= b} (copies): the minimal (redundancy-free)
        representation, or with minimal=False the cheapest one at hand (the minimal one if known, else the
        rows P was built from: exact, possibly redundant, and free for intersections and preimages)."""
        A, b = self._hrep() if minimal else self._any_hrep()
        return A.copy(), b.copy()

    @property
    def A(self) -> np.ndarray:
        """Unit-norm rows of a minimal (redundancy-free) H-representation."""
        return self._hrep()[0].copy()

    @property
    def b(self) -> np.ndarray:
        """Offsets of the minimal H-representation: P = {x : A x <= b}."""
        return self._hrep()[1].copy()

    @property
    def volume(self) -> float:
        """Exact n-D volume (length in 1-D, shoelace area in 2-D, qhull in n-D); 0 if empty or flat."""
        V = self._need_vertices("volume")
        if len(V) == 0:
            return 0.0
        if self._n == 2:
            return _planar.area(V)
        return _nd.volume(V)

    def __repr__(self) -> str:
        if self._V is not None:
            return f"Polytope(dim={self._n}, vertices={len(self._V)})"
        return f"Polytope(dim={self._n}, inequalities={len(self._any_hrep()[0])})"

    # ------------------------------------------------------------------ helpers
    def _check_same_dim(self, other: Polytope, op: str) -> None:
        if not isinstance(other, Polytope):
            raise TypeError(f"{op} needs a Polytope, got {type(other).__name__}")
        if other._n != self._n:
            raise ValueError(f"{op}: dimension mismatch ({self._n}-D and {other._n}-D polytopes)")

    def _vector(self, x: ArrayLike, what: str) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape[0] != self._n:
            raise ValueError(f"{what}: vector has {x.shape[0]} entries, the polytope is {self._n}-D")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{what}: vector contains NaN or inf")
        return x

    # ------------------------------------------------------------------ algebra
    def translate(self, t: ArrayLike) -> Polytope:
        """{x + t : x in P}."""
        t = self._vector(t, "translate")
        if self._V is not None and len(self._V) == 0:
            return Polytope.empty(self._n)
        out = object.__new__(Polytope)
        out._n = self._n
        out._bounded = self._bounded
        out._V = None if self._V is None else self._V + t
        out._feasible = self._feasible
        out._Araw = self._Araw
        out._braw = None if self._Araw is None or self._braw is None else self._braw + self._Araw @ t
        out._Amin = self._Amin
        out._bmin = None if self._Amin is None or self._bmin is None else self._bmin + self._Amin @ t
        return out

    def __add__(self, other: Polytope | ArrayLike) -> Polytope:
        """Minkowski sum P ⊕ Q (paper eq. (9) tube {x̄} ⊕ Z); a vector is a translation."""
        if not isinstance(other, Polytope):
            return self.translate(other)
        self._check_same_dim(other, "Minkowski sum")
        V1 = self._need_vertices("Minkowski sum")
        V2 = other._need_vertices("Minkowski sum")
        if len(V1) == 0 or len(V2) == 0:
            return Polytope.empty(self._n)
        if self._n == 2:
            return Polytope._from_loop(_planar.minkowski_sum(V1, V2))
        S = (V1[:, None, :] + V2[None, :, :]).reshape(-1, self._n)
        return Polytope._from_points(S, self._n)

    def __radd__(self, other: Polytope | ArrayLike) -> Polytope:
        return self.__add__(other)

    def __sub__(self, other: Polytope | ArrayLike) -> Polytope:
        """Pontryagin difference P ⊖ Q = {x : x + Q ⊆ P} (paper eqs. (10), (11)); a vector translates."""
        if not isinstance(other, Polytope):
            return self.translate(-self._vector(other, "translate"))
        self._check_same_dim(other, "Pontryagin difference")
        if not other.is_bounded:
            raise ValueError("Pontryagin difference P - Q needs a bounded Q")
        if other.is_empty:
            raise ValueError("Pontryagin difference P - Q with an empty Q is all of R^n; pass a nonempty Q")
        if self._V is not None and len(self._V) == 0:
            return Polytope.empty(self._n)
        A, b = self._any_hrep()  # any H-representation of P gives P ⊖ Q exactly
        return Polytope(A, b - other.support(A))

    def __neg__(self) -> Polytope:
        return (-np.eye(self._n)) @ self

    def __mul__(self, s: float) -> Polytope:
        """Scaling s P for a real scalar s."""
        if not np.isscalar(s):
            return NotImplemented
        s = float(s)  # type: ignore[arg-type]  # a numpy scalar or a number (np.isscalar)
        if not np.isfinite(s):
            raise ValueError("scale factor must be finite")
        return (s * np.eye(self._n)) @ self

    __rmul__ = __mul__

    def __rmatmul__(self, M: ArrayLike) -> Polytope:
        """Linear image M P = {M x : x in P} (e.g. A_K Z, K Z of eq. (11))."""
        M = _as_matrix(M, "M")
        if M.shape[1] != self._n:
            raise ValueError(f"M @ P: M has {M.shape[1]} columns but P is {self._n}-D")
        m = M.shape[0]
        if self._V is not None or self.is_bounded:
            V = self._need_vertices("M @ P")
            if len(V) == 0:
                return Polytope.empty(m)
            if m == 2 and self._n == 2:
                return Polytope._from_loop(_planar.linear_map(M, V))
            return Polytope._from_points(V @ M.T, m)
        if m == self._n and np.linalg.cond(M) < 1e12:
            A, b = self._any_hrep()
            return Polytope(A @ np.linalg.inv(M), b)
        raise ValueError("M @ P for an unbounded P needs an invertible square M")

    def __matmul__(self, other: object) -> Any:
        return NotImplemented

    def inverse_image(self, M: ArrayLike) -> Polytope:
        """Preimage {x : M x in P} (the Ω iteration's A(Ω) A_cl x <= b(Ω), section 6.2)."""
        M = _as_matrix(M, "M")
        if M.shape[0] != self._n:
            raise ValueError(f"inverse_image: M has {M.shape[0]} rows but P is {self._n}-D")
        A, b = self._any_hrep()
        return Polytope(A @ M, b)

    def __and__(self, other: Polytope) -> Polytope:
        """Intersection P ∩ Q."""
        self._check_same_dim(other, "intersection")
        A1, b1 = self._any_hrep()
        A2, b2 = other._any_hrep()
        out = Polytope(np.vstack([A1, A2]), np.concatenate([b1, b2]))
        if _nd.FAST and out._bounded is None and (self._bounded is True or other._bounded is True):
            out._bounded = True  # inside a bounded set (what lp_bounded would find, without its LP)
        return out

    def cartesian_product(self, other: Polytope) -> Polytope:
        """P × Q = {(x, y) : x in P, y in Q} (e.g. the 6-D Z from three 2-D axis sets), no hull needed."""
        if not isinstance(other, Polytope):
            raise TypeError("cartesian_product needs a Polytope")
        n1, n2 = self._n, other._n
        if self.is_empty or other.is_empty:
            return Polytope.empty(n1 + n2)
        A1, b1 = self._hrep() if self.is_bounded else self._any_hrep()
        A2, b2 = other._hrep() if other.is_bounded else other._any_hrep()
        A = np.block([[A1, np.zeros((len(A1), n2))], [np.zeros((len(A2), n1)), A2]])
        out = Polytope(A, np.concatenate([b1, b2]))
        if self.is_bounded and other.is_bounded:
            V1, V2 = self._need_vertices("cartesian_product"), other._need_vertices("cartesian_product")
            out._V = np.hstack([np.repeat(V1, len(V2), axis=0), np.tile(V2, (len(V1), 1))])
            out._Amin, out._bmin = out._Araw, out._braw
            out._bounded = True
        return out

    # ------------------------------------------------------------------ queries
    def support(self, d: ArrayLike) -> Any:
        """Support function h_P(d) = max_{x in P} d^T x for d (n,) or a batch (m, n); -inf if empty."""
        D = np.asarray(d, dtype=float)
        single = D.ndim == 1
        D = D.reshape(1, -1) if single else D
        if D.ndim != 2 or D.shape[1] != self._n:
            raise ValueError(f"support: directions must have shape (n,) or (m, n) with n={self._n}")
        if not np.all(np.isfinite(D)):
            raise ValueError("support: directions contain NaN or inf")
        lp = self._V is None and (not self.is_bounded or (self._n >= 3 and len(D) <= 4 * self._n))
        if not lp:
            V = self._need_vertices("support")
            if len(V) == 0:
                h = np.full(len(D), -np.inf)
            else:
                h = (D @ V.T).max(axis=1)
        elif self.is_empty:
            h = np.full(len(D), -np.inf)
        else:
            A, b = self._any_hrep()
            h = np.array([_nd.lp_max(di, A, b)[1] for di in D])
        return float(h[0]) if single else h

    def contains(self, x: Polytope | ArrayLike, tol: float = CONTAINS_TOL) -> Any:
        """x ∈ P for a point (n,) -> bool, a batch (m, n) -> bool array, or Q ⊆ P for a Polytope Q."""
        A, b = self._any_hrep() if self._V is None else self._hrep()
        if isinstance(x, Polytope):
            self._check_same_dim(x, "contains")
            if x.is_empty:
                return True
            if self.is_empty:
                return False
            return bool(np.all(x.support(A) <= b + tol))
        X = np.asarray(x, dtype=float)
        single = X.ndim == 1
        X = X.reshape(1, -1) if single else X
        if X.ndim != 2 or X.shape[1] != self._n:
            raise ValueError(f"contains: points must have shape (n,) or (m, n) with n={self._n}")
        if not np.all(np.isfinite(X)):
            raise ValueError("contains: points contain NaN or inf")
        if self._V is not None and len(self._V) == 0:
            inside = np.zeros(len(X), dtype=bool)
        else:
            inside = np.all(X @ A.T <= b + tol, axis=1)
        return bool(inside[0]) if single else inside

    def chebyshev_center(self) -> ChebyshevBall:
        """Center and radius of the largest Euclidean ball inside P (LP)."""
        A, b = self._any_hrep() if self._Amin is None else self._hrep()
        n = self._n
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

    def project(self, dims: ArrayLike) -> Polytope:
        """Projection onto the coordinates dims (e.g. (2, 3) for (p_y, v_y) of the 6-D state)."""
        dims = [int(i) for i in np.atleast_1d(dims)]
        if not dims or len(set(dims)) != len(dims) or any(i < 0 or i >= self._n for i in dims):
            raise ValueError(f"project: dims must be indices in 0..{self._n - 1}, got {dims}")
        if self.is_bounded:
            V = self._need_vertices("project")
            if len(V) == 0:
                return Polytope.empty(len(dims))
            return Polytope._from_points(V[:, dims], len(dims))
        import cdd

        A, b = self._any_hrep()
        elim = [i + 1 for i in range(self._n) if i not in dims]
        mat = cdd.matrix_from_array(np.hstack([b[:, None], -A]).tolist(), rep_type=cdd.RepType.INEQUALITY)
        out = cdd.block_elimination(mat, set(elim))  # Fourier-Motzkin; drops the eliminated columns
        kept = sorted(set(dims))
        arr = np.array(out.array, dtype=float).reshape(-1, len(kept) + 1)
        if len(arr) == 0:
            return Polytope(np.zeros((0, len(dims))), np.zeros(0))
        cols = [kept.index(i) for i in dims]
        lin = sorted(out.lin_set)
        Ap, bp = -arr[:, 1:][:, cols], arr[:, 0]
        if lin:
            Ap, bp = np.vstack([Ap, -Ap[lin]]), np.concatenate([bp, -bp[lin]])
        return Polytope(Ap, bp)

    def equals(self, other: Polytope, tol: float = 1e-7) -> bool:
        """P = Q up to Hausdorff distance tol (unbounded sets: mutual inclusion with slack tol)."""
        self._check_same_dim(other, "equals")
        if self.is_empty or other.is_empty:
            return self.is_empty and other.is_empty
        if self.is_bounded and other.is_bounded:
            return hausdorff_distance(self, other) <= tol
        if self.is_bounded != other.is_bounded:
            return False
        return bool(self.contains(other, tol=tol) and other.contains(self, tol=tol))  # unbounded: both inclusions

    def plot(self, ax: Any = None, **kwargs: Any) -> Any:
        """Draw a 2-D polytope (filled) or a 1-D interval on a matplotlib axis; returns the artist."""
        if self._n not in (1, 2):
            raise ValueError(f"plot draws 1-D or 2-D polytopes; project this {self._n}-D one first")
        import matplotlib.pyplot as plt

        if ax is None:
            ax = plt.gca()
        V = self._need_vertices("plot")
        if len(V) == 0:
            return None
        if self._n == 1:
            (line,) = ax.plot([V.min(), V.max()], [0.0, 0.0], **kwargs)
            return line
        kwargs.setdefault("alpha", 0.4)
        if len(V) < 3:
            (line,) = ax.plot(V[:, 0], V[:, 1], **kwargs)
            return line
        (patch,) = ax.fill(V[:, 0], V[:, 1], **kwargs)
        return patch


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


def hausdorff_distance(P: Polytope, Q: Polytope) -> float:
    """Exact Hausdorff distance max(max_{v∈vert P} d(v, Q), max_{v∈vert Q} d(v, P)) (section 6.2 test)."""
    if not isinstance(P, Polytope) or not isinstance(Q, Polytope):
        raise TypeError("hausdorff_distance needs two Polytopes")
    P._check_same_dim(Q, "hausdorff_distance")
    VP = P._need_vertices("hausdorff_distance")
    VQ = Q._need_vertices("hausdorff_distance")
    if len(VP) == 0 or len(VQ) == 0:
        raise ValueError("hausdorff_distance needs nonempty polytopes")
    return float(max(distance_to_polytope(VP, Q).max(), distance_to_polytope(VQ, P).max()))
