"""Set operations on polytopes, behind the operators and methods of Polytope: translation, Minkowski sums (pairwise
and of many sets, one edge merge in 2-D), the Pontryagin difference, linear images and preimages, intersection,
Cartesian products (of two sets, and of many by block-diagonal rows) and projection onto coordinates.

Each operation makes its result with the class of the polytope it is given (``type(P)``, or the class a
classmethod passes): polytope.py imports this module, never the other way round.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from . import _nd, _planar
from ._checks import as_matrix

if TYPE_CHECKING:
    from .polytope import Polytope


def translate(P: Polytope, t: ArrayLike) -> Polytope:
    """{x + t : x in P}."""
    t = P._vector(t, "translate")
    if P._V is not None and len(P._V) == 0:
        return type(P).empty(P._n)
    out = object.__new__(type(P))
    out._n = P._n
    out._bounded = P._bounded
    out._V = None if P._V is None else P._V + t
    out._feasible = P._feasible
    out._Araw = P._Araw
    out._braw = None if P._Araw is None or P._braw is None else P._braw + P._Araw @ t
    out._Amin = P._Amin
    out._bmin = None if P._Amin is None or P._bmin is None else P._bmin + P._Amin @ t
    return out


def minkowski_sum(P: Polytope, other: Polytope) -> Polytope:
    """P ⊕ Q."""
    P._check_same_dim(other, "Minkowski sum")
    V1 = P._need_vertices("Minkowski sum")
    V2 = other._need_vertices("Minkowski sum")
    if len(V1) == 0 or len(V2) == 0:
        return type(P).empty(P._n)
    if P._n == 2:
        return type(P)._from_loop(_planar.minkowski_sum(V1, V2))
    S = (V1[:, None, :] + V2[None, :, :]).reshape(-1, P._n)
    return type(P)._from_points(S, P._n)


def minkowski_sum_many(cls: type[Polytope], parts: Sequence[Polytope]) -> Polytope:
    """P_1 ⊕ ... ⊕ P_k; in 2-D one edge merge of all the polygons."""
    if not parts or not all(isinstance(p, cls) for p in parts):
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


def pontryagin_difference(P: Polytope, other: Polytope) -> Polytope:
    """P ⊖ Q = {x : x + Q ⊆ P}."""
    P._check_same_dim(other, "Pontryagin difference")
    if not other.is_bounded:
        raise ValueError("Pontryagin difference P - Q needs a bounded Q")
    if other.is_empty:
        raise ValueError("Pontryagin difference P - Q with an empty Q is all of R^n; pass a nonempty Q")
    if P._V is not None and len(P._V) == 0:
        return type(P).empty(P._n)
    A, b = P._any_hrep()  # any H-representation of P gives P ⊖ Q exactly
    return type(P)(A, b - other.support(A))


def linear_image(M: ArrayLike, P: Polytope) -> Polytope:
    """M P = {M x : x in P}."""
    M = as_matrix(M, "M")
    if M.shape[1] != P._n:
        raise ValueError(f"M @ P: M has {M.shape[1]} columns but P is {P._n}-D")
    m = M.shape[0]
    if P._V is not None or P.is_bounded:
        V = P._need_vertices("M @ P")
        if len(V) == 0:
            return type(P).empty(m)
        if m == 2 and P._n == 2:
            return type(P)._from_loop(_planar.linear_map(M, V))
        return type(P)._from_points(V @ M.T, m)
    if m == P._n and np.linalg.cond(M) < 1e12:
        A, b = P._any_hrep()
        return type(P)(A @ np.linalg.inv(M), b)
    raise ValueError("M @ P for an unbounded P needs an invertible square M")


def inverse_image(P: Polytope, M: ArrayLike) -> Polytope:
    """Preimage {x : M x in P}."""
    M = as_matrix(M, "M")
    if M.shape[0] != P._n:
        raise ValueError(f"inverse_image: M has {M.shape[0]} rows but P is {P._n}-D")
    A, b = P._any_hrep()
    return type(P)(A @ M, b)


def intersection(P: Polytope, other: Polytope) -> Polytope:
    """P ∩ Q from both sets' rows."""
    P._check_same_dim(other, "intersection")
    A1, b1 = P._any_hrep()
    A2, b2 = other._any_hrep()
    out = type(P)(np.vstack([A1, A2]), np.concatenate([b1, b2]))
    if _nd.KERNELS.fast and out._bounded is None and (P._bounded is True or other._bounded is True):
        out._bounded = True  # inside a bounded set (what lp_bounded would find, without its LP)
    return out


def cartesian_product(P: Polytope, other: Polytope) -> Polytope:
    """P × Q = {(x, y) : x in P, y in Q}, no hull needed (the vertices are all pairs)."""
    if not isinstance(other, type(P)):
        raise TypeError("cartesian_product needs a Polytope")
    n1, n2 = P._n, other._n
    if P.is_empty or other.is_empty:
        return type(P).empty(n1 + n2)
    A1, b1 = P._hrep() if P.is_bounded else P._any_hrep()
    A2, b2 = other._hrep() if other.is_bounded else other._any_hrep()
    A = np.block([[A1, np.zeros((len(A1), n2))], [np.zeros((len(A2), n1)), A2]])
    out = type(P)(A, np.concatenate([b1, b2]))
    if P.is_bounded and other.is_bounded:
        V1, V2 = P._need_vertices("cartesian_product"), other._need_vertices("cartesian_product")
        out._V = np.hstack([np.repeat(V1, len(V2), axis=0), np.tile(V2, (len(V1), 1))])
        out._Amin, out._bmin = out._Araw, out._braw
        out._bounded = True
    return out


def product(cls: type[Polytope], parts: Sequence[Polytope]) -> Polytope:
    """P_1 × ... × P_k from the parts' minimal H-representations (block-diagonal rows, no vertices)."""
    if not parts or not all(isinstance(p, cls) for p in parts):
        raise TypeError("product needs a nonempty sequence of Polytopes")
    reps = [p.hrep() for p in parts]
    n = sum(p.dim for p in parts)
    A = np.zeros((sum(len(a) for a, _ in reps), n))
    r = c = 0
    for (Ap, _), p in zip(reps, parts, strict=True):
        A[r:r + len(Ap), c:c + p.dim] = Ap
        r, c = r + len(Ap), c + p.dim
    return cls(A, np.concatenate([b for _, b in reps]))


def project(P: Polytope, dims: ArrayLike) -> Polytope:
    """Projection onto the coordinates dims: the vertices' coordinates, or Fourier-Motzkin (cdd) when unbounded."""
    dims = [int(i) for i in np.atleast_1d(dims)]
    if not dims or len(set(dims)) != len(dims) or any(i < 0 or i >= P._n for i in dims):
        raise ValueError(f"project: dims must be indices in 0..{P._n - 1}, got {dims}")
    if P.is_bounded:
        V = P._need_vertices("project")
        if len(V) == 0:
            return type(P).empty(len(dims))
        return type(P)._from_points(V[:, dims], len(dims))
    import cdd

    A, b = P._any_hrep()
    elim = [i + 1 for i in range(P._n) if i not in dims]
    mat = cdd.matrix_from_array(np.hstack([b[:, None], -A]).tolist(), rep_type=cdd.RepType.INEQUALITY)
    out = cdd.block_elimination(mat, set(elim))  # Fourier-Motzkin; drops the eliminated columns
    kept = sorted(set(dims))
    arr = np.array(out.array, dtype=float).reshape(-1, len(kept) + 1)
    if len(arr) == 0:
        return type(P)(np.zeros((0, len(dims))), np.zeros(0))
    cols = [kept.index(i) for i in dims]
    lin = sorted(out.lin_set)
    Ap, bp = -arr[:, 1:][:, cols], arr[:, 0]
    if lin:
        Ap, bp = np.vstack([Ap, -Ap[lin]]), np.concatenate([bp, -bp[lin]])
    return type(P)(Ap, bp)
