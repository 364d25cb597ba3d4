"""Property-based tests (hypothesis) of the polytope algebra and invariant sets, with independent
cross-checks: 2-D fast path vs qhull/cdd, support-function Hausdorff vs vertex/QP Hausdorff, Monte Carlo."""
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from sets import (
    Polytope,
    _nd,
    _planar,
    hausdorff_distance,
    is_invariant,
    is_rpi,
    max_positive_invariant,
    mrpi_outer,
    rpi_sequence,
)

# modest by default (suite < 60 s); SETS_HYPOTHESIS_EXAMPLES=500 for a long search
SETTINGS = settings(max_examples=int(os.environ.get("SETS_HYPOTHESIS_EXAMPLES", "25")), deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def points(n, k_min=None, k_max=None):
    k_min = k_min or n + 2
    k_max = k_max or n + 8
    return st.integers(0, 2**31 - 1).flatmap(
        lambda seed: st.just(np.random.default_rng(seed).normal(size=(np.random.default_rng(seed).integers(
            k_min, k_max + 1), n)) * np.random.default_rng(seed + 1).uniform(0.2, 3.0)))


def full_dim(P):
    return P.volume > 1e-6


seeds = st.integers(0, 2**31 - 1)


def rand_poly(seed, n, k=None, scale=1.0, center=None):
    rng = np.random.default_rng(seed)
    k = k or int(rng.integers(n + 2, n + 9))
    V = rng.normal(size=(k, n)) * scale
    if center is not None:
        V = V + center
    return Polytope.from_vertices(V)


# ------------------------------------------------------------------------ Minkowski / support
@SETTINGS
@given(seed=seeds, n=st.sampled_from([1, 2, 3, 4]))
def test_support_of_minkowski_sum_is_sum(seed, n):
    P, Q = rand_poly(seed, n), rand_poly(seed + 7, n, scale=0.5)
    S = P + Q
    D = np.random.default_rng(seed + 3).normal(size=(20, n))
    assert np.allclose(S.support(D), P.support(D) + Q.support(D), atol=1e-9)
    # every vertex of S is the sum of a vertex of P and a vertex of Q
    sums = (P.vertices[:, None, :] + Q.vertices[None, :, :]).reshape(-1, n)
    for v in S.vertices:
        assert np.min(np.abs(sums - v).max(axis=1)) < 1e-9


@pytest.mark.slow
def test_support_of_minkowski_sum_6d():
    P = rand_poly(1, 6, k=9)
    Q = Polytope.box(-0.1 * np.ones(6), 0.1 * np.ones(6))
    S = P + Q
    D = np.random.default_rng(2).normal(size=(30, 6))
    assert np.allclose(S.support(D), P.support(D) + Q.support(D), atol=1e-9)
    assert S.contains(P) and not P.contains(S)


@SETTINGS
@given(seed=seeds)
def test_planar_minkowski_vs_qhull(seed):
    P, Q = rand_poly(seed, 2, k=12), rand_poly(seed + 1, 2, k=9, scale=0.3)
    S = _planar.minkowski_sum(P.vertices, Q.vertices)
    sums = (P.vertices[:, None, :] + Q.vertices[None, :, :]).reshape(-1, 2)
    h = ConvexHull(sums)
    assert len(S) == len(h.vertices)
    assert _planar.area(S) == pytest.approx(h.volume, rel=1e-10)
    assert sorted(map(tuple, np.round(S, 9))) == sorted(map(tuple, np.round(sums[h.vertices], 9)))


# ------------------------------------------------------------------------ Pontryagin
@pytest.mark.slow
@SETTINGS
@given(seed=seeds, n=st.sampled_from([1, 2, 3, 4]))
def test_pontryagin_then_minkowski_is_inside(seed, n):
    P = rand_poly(seed, n, scale=2.0)
    Q = rand_poly(seed + 5, n, scale=0.2)
    D = P - Q
    assume(not D.is_empty)
    R = D + Q
    assert P.contains(R, tol=1e-8)
    # definition: x in P - Q  <=>  x + Q ⊆ P (checked on D's vertices and on points just outside D)
    for x in D.vertices:
        assert P.contains(x + Q.vertices, tol=1e-8).all()
    c = D.chebyshev_center().center
    for x in D.vertices:
        y = c + 1.05 * (x - c)
        if np.linalg.norm(y - x) > 1e-6 and not D.contains(y, tol=1e-9):
            assert not P.contains(y + Q.vertices, tol=1e-12).all()


# ------------------------------------------------------------------------ linear maps
@SETTINGS
@given(seed=seeds, n=st.sampled_from([1, 2, 3, 4]), m=st.sampled_from([1, 2, 3]))
def test_linear_map_vertices(seed, n, m):
    P = rand_poly(seed, n)
    M = np.random.default_rng(seed + 2).normal(size=(m, n))
    img = M @ P
    assert img.dim == m
    MV = P.vertices @ M.T
    for v in img.vertices:  # every vertex of M P is M times a vertex of P
        assert np.min(np.abs(MV - v).max(axis=1)) < 1e-9
    assert img.contains(MV, tol=1e-8).all()
    D = np.random.default_rng(seed).normal(size=(10, m))
    assert np.allclose(img.support(D), P.support(D @ M), atol=1e-9)


@SETTINGS
@given(seed=seeds, n=st.sampled_from([2, 3]))
def test_inverse_image_matches_map(seed, n):
    P = rand_poly(seed, n)
    M = np.random.default_rng(seed + 2).normal(size=(n, n)) + 2 * np.eye(n)
    pre = P.inverse_image(M)
    assert (M @ pre).equals(P, tol=1e-7)


# ------------------------------------------------------------------------ H <-> V, volume
@SETTINGS
@given(seed=seeds, n=st.sampled_from([1, 2, 3, 4, 6]))
def test_h_v_roundtrip(seed, n):
    P = rand_poly(seed, n, k=n + 4)
    H = Polytope(P.A, P.b)  # recomputes vertices from facets (pairwise 2-D / cdd n-D)
    assert len(H.vertices) == len(P.vertices)
    assert hausdorff_distance(H, P) < 1e-8
    assert H.volume == pytest.approx(P.volume, rel=1e-8, abs=1e-12)


@SETTINGS
@given(seed=seeds, n=st.sampled_from([2, 3]))
def test_volume_monte_carlo(seed, n):
    P = rand_poly(seed, n)
    rng = np.random.default_rng(seed + 9)
    V = P.vertices
    lo, hi = V.min(0), V.max(0)
    N = 20000
    X = rng.uniform(lo, hi, size=(N, n))
    frac = P.contains(X, tol=0).mean()
    box = np.prod(hi - lo)
    sigma = box * np.sqrt(frac * (1 - frac) / N)
    assert abs(frac * box - P.volume) <= 5 * sigma + 1e-9
    assert P.volume == pytest.approx(ConvexHull(V).volume, rel=1e-9)


def test_planar_hull_vs_qhull_and_cdd():
    rng = np.random.default_rng(0)
    for _ in range(30):
        V = rng.normal(size=(40, 2))
        L = _planar.hull(V)
        h = ConvexHull(V)
        assert len(L) == len(h.vertices)
        A1, b1 = _planar.loop_to_hrep(L)
        A2, b2 = _nd.cdd_v_to_h(V)
        assert len(A1) == len(A2)
        for a, bb in zip(A1, b1, strict=True):
            assert np.min(np.abs(A2 - a).max(axis=1) + np.abs(b2 - bb)) < 1e-9


# ------------------------------------------------------------------------ Hausdorff
@SETTINGS
@given(seed=seeds, n=st.sampled_from([1, 2, 3]))
def test_hausdorff_of_translate_is_shift_length(seed, n):
    P = rand_poly(seed, n)
    t = np.random.default_rng(seed).normal(size=n)
    assert hausdorff_distance(P, P + t) == pytest.approx(np.linalg.norm(t), rel=1e-6, abs=1e-7)


@SETTINGS
@given(seed=seeds)
def test_hausdorff_equals_support_function_formula_2d(seed):
    # independent method: d_H(P, Q) = max_{|u|=1} |h_P(u) - h_Q(u)|.  On each arc between facet normals of
    # P and Q, h_P - h_Q = (v_p - v_q).u, maximal at an arc end or at u ∥ ±(v_p - v_q): evaluate them all.
    P, Q = rand_poly(seed, 2), rand_poly(seed + 1, 2, scale=1.3)
    D = (P.vertices[:, None, :] - Q.vertices[None, :, :]).reshape(-1, 2)
    D = D[np.linalg.norm(D, axis=1) > 0]
    U = np.vstack([P.A, Q.A, D, -D])
    U /= np.linalg.norm(U, axis=1)[:, None]
    d_sup = np.max(np.abs(P.support(U) - Q.support(U)))
    assert hausdorff_distance(P, Q) == pytest.approx(d_sup, rel=1e-9, abs=1e-12)


@pytest.mark.slow
def test_hausdorff_support_formula_3d_qp():
    rng = np.random.default_rng(5)
    for s in range(3):
        P, Q = rand_poly(s, 3), rand_poly(s + 10, 3, scale=1.5)
        U = rng.normal(size=(200000, 3))
        U /= np.linalg.norm(U, axis=1)[:, None]
        d_sup = np.max(np.abs(P.support(U) - Q.support(U)))
        d = hausdorff_distance(P, Q)
        assert d_sup <= d + 1e-7
        assert d <= d_sup * 1.02 + 1e-6


# ------------------------------------------------------------------------ intersection
@pytest.mark.slow
@SETTINGS
@given(seed=seeds, n=st.sampled_from([2, 3]))
def test_intersection_pointwise(seed, n):
    P, Q = rand_poly(seed, n), rand_poly(seed + 1, n, center=0.5)
    inter = P & Q
    X = np.random.default_rng(seed).normal(size=(500, n)) * 2
    inI = inter.contains(X, tol=1e-9)
    both = P.contains(X, tol=1e-9) & Q.contains(X, tol=1e-9)
    assert np.array_equal(inI, both)
    if not inter.is_empty:
        assert P.contains(inter, tol=1e-8) and Q.contains(inter, tol=1e-8)


# ------------------------------------------------------------------------ invariant sets
def random_schur(seed, complex_poles=False):
    rng = np.random.default_rng(seed)
    if complex_poles:
        r, th = rng.uniform(0.2, 0.9), rng.uniform(0.2, 2.5)
        J = r * np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
    else:
        J = np.diag(rng.uniform(-0.9, 0.9, size=2))
    T = rng.normal(size=(2, 2)) + 2 * np.eye(2)
    return T @ J @ np.linalg.inv(T)


@SETTINGS
@given(seed=seeds, cplx=st.booleans())
def test_rpi_sequence_random(seed, cplx):
    A_K = random_schur(seed, cplx)
    rng = np.random.default_rng(seed)
    W = Polytope.box(-rng.uniform(0.01, 0.1, 2), rng.uniform(0.01, 0.1, 2))
    Z = rpi_sequence(A_K, W, 6)
    for i, z in enumerate(Z):
        assert is_rpi(z, A_K, W, tol=1e-9)
        if i:  # nested (a theorem); to round-off relative to the rows' scale (A is not unit-normalised)
            assert Z[i - 1].contains(z, tol=1e-9 * max(1.0, float(np.abs(Z[i - 1].b).max())))


@pytest.mark.slow
@SETTINGS
@given(seed=seeds)
def test_mrpi_outer_random(seed):
    A_K = random_schur(seed, complex_poles=bool(seed % 2))
    assume(max(abs(np.linalg.eigvals(A_K))) < 0.8)
    W = rand_poly(seed, 2, scale=0.05)
    assume(W.contains(np.zeros(2), tol=-1e-3))  # origin well inside W
    eps = 1e-3
    r = mrpi_outer(A_K, W, eps, norm="2")
    assert is_rpi(r.Z, A_K, W, tol=1e-9)
    F, M = W, np.eye(2)
    for _ in range(150):
        M = A_K @ M
        F = F + M @ W
    assert r.Z.contains(F, tol=1e-9)
    assert hausdorff_distance(r.Z, F) <= eps


@pytest.mark.slow
@SETTINGS
@given(seed=seeds)
def test_mpi_is_finitely_determined_intersection(seed):
    # exact MPI: Ω = ∩_{j<=l} A^-j X, so x ∈ Ω  <=>  A^j x ∈ X for all j <= l (and beyond)
    rng = np.random.default_rng(seed)
    A_cl = random_schur(seed, complex_poles=bool(seed % 2))
    X = Polytope.box(-rng.uniform(0.5, 2, 2), rng.uniform(0.5, 2, 2))
    res = max_positive_invariant(A_cl, X)
    assert res.stopped_by == "exact" and res.invariant
    assert is_invariant(res.set, A_cl) and X.contains(res.set)
    pts = rng.uniform(-2, 2, size=(400, 2))
    inside = res.set.contains(pts, tol=1e-9)
    stays = np.ones(len(pts), dtype=bool)
    Y = pts.copy()
    for _ in range(res.iterations + 30):
        stays &= X.contains(Y, tol=1e-9)
        Y = Y @ A_cl.T
    margin = np.array([hausdorff_distance(Polytope.from_vertices(p[None]), res.set) > 1e-6
                       if not i else 1.0 for p, i in zip(pts, inside, strict=True)]) > 0
    assert np.array_equal(inside[margin], stays[margin])


@pytest.mark.slow
@SETTINGS
@given(seed=seeds, n=st.sampled_from([3, 4]))
def test_qhull_halfspace_vs_cdd_vertices(seed, n):
    # random bounded H-polytope: qhull halfspace intersection (the library's path) against cdd
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3 * n + 2, n))
    A /= np.linalg.norm(A, axis=1)[:, None]
    b = rng.uniform(0.5, 2.0, size=len(A))
    assume(_nd.lp_bounded(A))
    Vq, bq = _nd.h_to_v(A, b)
    Vc, bc = _nd.cdd_h_to_v(A, b)
    assert bq and bc
    assert len(Vq) == len(Vc)
    for v in Vq:
        assert np.min(np.linalg.norm(Vc - v, axis=1)) < 1e-9


@pytest.mark.slow
@SETTINGS
@given(seed=seeds, n=st.sampled_from([2, 3, 4, 6]))
def test_point_distance_wolfe_vs_qp(seed, n):
    # two independent exact-distance methods: Wolfe's min-norm point on vertices vs QP on facets
    from sets.distance import _qp_distance, _wolfe_distance, _wolfe_nearest

    P = rand_poly(seed, n, k=n + 6)
    rng = np.random.default_rng(seed + 4)
    A, b = P.A, P.b
    V = P.vertices
    for x in rng.normal(size=(5, n)) * 3:
        dw = _wolfe_distance(x, V)
        dq = _qp_distance(x, A, b)
        assert dw is not None
        if P.contains(x, tol=0):
            assert dw < 1e-9
            continue
        # optimality certificate: y ∈ P and, with u = (x - y)/|x - y|, the lower bound u.x - h_P(u)
        # (valid for every unit u) equals |x - y|
        y = _wolfe_nearest(x, V)
        u = (x - y) / np.linalg.norm(x - y)
        assert P.contains(y, tol=1e-9)
        assert dw - (u @ x - P.support(u)) <= 1e-9
        assert dq >= dw - 1e-9          # the QP cannot beat the exact distance
        assert dq <= dw * (1 + 1e-6) + 1e-9  # and interior-point round-off stays small


@pytest.mark.slow
@SETTINGS
@given(seed=seeds)
def test_feasible_set_minkowski_path_vs_lifted_projection(seed):
    # X̄_{i+1} = X̄ ∩ A^-1 (X̄_i ⊕ -B Ū) against vertex enumeration of the lifted (x, u) set + projection
    from sets import feasible_set

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(2, 2)) * 0.6 + np.eye(2)
    assume(abs(np.linalg.det(A)) > 0.2)
    B = rng.normal(size=(2, 1))
    X = Polytope.box(-rng.uniform(0.5, 2, 2), rng.uniform(0.5, 2, 2))
    U = Polytope.box([-rng.uniform(0.1, 1)], [rng.uniform(0.1, 1)])
    Xf = Polytope.box(-rng.uniform(0.05, 0.3, 2), rng.uniform(0.05, 0.3, 2))
    r1 = feasible_set(A, B, X, U, Xf, 3)
    r2 = feasible_set(A, B, X, U, Xf, 3, method="projection")
    for s1, s2 in zip(r1.sequence, r2.sequence, strict=True):
        assert s1.is_empty == s2.is_empty
        if not s1.is_empty:
            assert hausdorff_distance(s1, s2) < 1e-8
