"""The Polytope class: convex polytopes {x : A x <= b} with lazy H- and V-representations (2-D fast path, n-D via
cdd/qhull), their construction, conversions (sets/_convert.py) and predicates.  The set operations behind its
operators live in sets/_algebra.py, distances and the Chebyshev ball in sets/distance.py, drawing in sets/_plot.py;
all of them take the Polytope they work on and make new ones with its class, so none of them imports this module.

Tolerances: rows of A are scaled to unit norm, so b and every ``tol`` below are Euclidean distances.
Vertices closer than ``REL_TOL * scale`` and facets within that of each other are merged
(``scale`` = largest absolute vertex coordinate); see sets/_planar.py.  Membership tests default to
an absolute slack of ``CONTAINS_TOL``.
"""
from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from . import _algebra, _convert, _nd, _planar, _plot, distance
from ._checks import as_matrix
from .distance import ChebyshevBall, distance_to_polytope

__all__ = ["CONTAINS_TOL", "REL_TOL", "ChebyshevBall", "Polytope", "distance_to_polytope", "hausdorff_distance"]

REL_TOL = _planar.REL_TOL
CONTAINS_TOL = 1e-9
"""Default absolute slack (distance units) of contains / is_rpi / is_invariant."""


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
        A = as_matrix(A, "A")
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
        return _algebra.product(cls, parts)

    @classmethod
    def minkowski_sum(cls, parts: Sequence[Polytope]) -> Polytope:
        """P_1 ⊕ ... ⊕ P_k (e.g. F_s = ⊕_{i<s} A_K^i W of mrpi_outer); in 2-D one edge merge of all the
        polygons, which is cheaper than k - 1 pairwise sums."""
        return _algebra.minkowski_sum_many(cls, parts)

    # ------------------------------------------------------------------ representations
    @property
    def dim(self) -> int:
        """Dimension n of the ambient space R^n."""
        return self._n

    def _compute_vertices(self) -> None:
        V, facets = _convert.vertices(*self._raw(), self._bounded)
        self._bounded = V is not None
        if V is None:
            return
        if len(V) == 0:
            self._set_empty()
            return
        self._V = V
        if facets is not None:
            self._Amin, self._bmin = facets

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
        if self._feasible and _nd.KERNELS.fast:  # an earlier LP found a point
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
            if len(V) != 0:
                self._Amin, self._bmin = _convert.facets(V)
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
        return _algebra.translate(self, t)

    def __add__(self, other: Polytope | ArrayLike) -> Polytope:
        """Minkowski sum P ⊕ Q (paper eq. (9) tube {x̄} ⊕ Z); a vector is a translation."""
        if not isinstance(other, Polytope):
            return self.translate(other)
        return _algebra.minkowski_sum(self, other)

    def __radd__(self, other: Polytope | ArrayLike) -> Polytope:
        return self.__add__(other)

    def __sub__(self, other: Polytope | ArrayLike) -> Polytope:
        """Pontryagin difference P ⊖ Q = {x : x + Q ⊆ P} (paper eqs. (10), (11)); a vector translates."""
        if not isinstance(other, Polytope):
            return self.translate(-self._vector(other, "translate"))
        return _algebra.pontryagin_difference(self, other)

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
        return _algebra.linear_image(M, self)

    def __matmul__(self, other: object) -> Any:
        return NotImplemented

    def inverse_image(self, M: ArrayLike) -> Polytope:
        """Preimage {x : M x in P} (the Ω iteration's A(Ω) A_cl x <= b(Ω), section 6.2)."""
        return _algebra.inverse_image(self, M)

    def __and__(self, other: Polytope) -> Polytope:
        """Intersection P ∩ Q."""
        return _algebra.intersection(self, other)

    def cartesian_product(self, other: Polytope) -> Polytope:
        """P × Q = {(x, y) : x in P, y in Q} (e.g. the 6-D Z from three 2-D axis sets), no hull needed."""
        return _algebra.cartesian_product(self, other)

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
        return distance.chebyshev_ball(self)

    def project(self, dims: ArrayLike) -> Polytope:
        """Projection onto the coordinates dims (e.g. (2, 3) for (p_y, v_y) of the 6-D state)."""
        return _algebra.project(self, dims)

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
        return _plot.plot(self, ax, **kwargs)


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
