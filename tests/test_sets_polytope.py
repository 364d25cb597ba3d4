"""Polytope algebra: known answers, 2-D fast path against n-D (cdd/qhull) paths, error messages."""
import numpy as np
import pytest

from sets import Polytope, _nd, _planar, hausdorff_distance


def square(r=1.0):
    return Polytope.box([-r, -r], [r, r])


# ---------------------------------------------------------------- construction / representations
def test_box_representations_2d():
    P = Polytope.box([-1, -2], [3, 4])
    assert P.dim == 2
    assert P.volume == pytest.approx(24.0)
    assert len(P.vertices) == 4 and len(P.A) == 4
    assert np.allclose(np.linalg.norm(P.A, axis=1), 1.0)
    assert P.is_bounded and not P.is_empty
    assert P.contains([3, 4]) and not P.contains([3.01, 0])


def test_h_to_v_removes_redundant_rows():
    A = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [2, 0]], float)
    b = np.array([1, 1, 1, 1, 5, 7], float)
    P = Polytope(A, b)
    assert len(P.A) == 4
    assert sorted(map(tuple, np.round(P.vertices, 12))) == [(-1, -1), (-1, 1), (1, -1), (1, 1)]


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_box_volume_vertices_any_dim(n):
    lo, hi = -np.arange(1, n + 1) * 0.5, np.arange(1, n + 1) * 1.0
    P = Polytope.box(lo, hi)
    assert P.volume == pytest.approx(np.prod(hi - lo))
    assert len(P.vertices) == 2 ** n
    assert len(P.A) == 2 * n
    H = Polytope(P.A, P.b)  # from H only: cdd (n-D) or pairwise (2-D)
    assert H.volume == pytest.approx(P.volume)
    assert len(H.vertices) == 2 ** n


def test_from_vertices_drops_interior_and_duplicates():
    V = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [1, 1 + 1e-15], [0.5, 0]])
    P = Polytope.from_vertices(V)
    assert len(P.vertices) == 4
    assert P.volume == pytest.approx(1.0)


def test_ccw_loop_order():
    P = Polytope.from_vertices(np.random.default_rng(0).normal(size=(30, 2)))
    V = P.vertices
    E = np.roll(V, -1, 0) - V
    cross = E[:, 0] * np.roll(E, -1, 0)[:, 1] - E[:, 1] * np.roll(E, -1, 0)[:, 0]
    assert np.all(cross > 0)


def test_empty_and_unbounded():
    E = Polytope([[1, 0], [-1, 0], [0, 1], [0, -1]], [1, -2, 1, 1])
    assert E.is_empty and E.volume == 0 and E.vertices.shape == (0, 2)
    U = Polytope([[1, 0], [0, 1]], [1, 1])
    assert not U.is_bounded and not U.is_empty
    assert U.support([1, 1]) == pytest.approx(2.0)
    assert U.support([-1, 0]) == np.inf
    with pytest.raises(ValueError, match="bounded"):
        _ = U.vertices
    with pytest.raises(ValueError, match="bounded"):
        _ = U.volume
    E3 = Polytope(np.vstack([np.eye(3), -np.eye(3)]), [1, 1, 1, -2, 1, 1])
    assert E3.is_empty


def test_degenerate_sets():
    seg = Polytope.from_vertices([[0, 0], [1, 1]])
    assert seg.volume == 0 and len(seg.vertices) == 2
    assert seg.contains([0.5, 0.5]) and not seg.contains([0.5, 0.6])
    pt = Polytope.from_vertices([[2.0, 3.0]])
    assert pt.contains([2, 3]) and not pt.contains([2, 3.1])
    flat = Polytope.box([0, 0, 0], [1, 1, 0])
    assert flat.volume == 0 and len(flat.vertices) == 4
    assert flat.contains([0.5, 0.5, 0]) and not flat.contains([0.5, 0.5, 0.01])


# ---------------------------------------------------------------- algebra
def test_minkowski_and_pontryagin_boxes():
    P, Q = square(1.0), Polytope.box([-0.5, -0.2], [0.5, 0.2])
    S = P + Q
    assert S.equals(Polytope.box([-1.5, -1.2], [1.5, 1.2]))
    D = P - Q
    assert D.equals(Polytope.box([-0.5, -0.8], [0.5, 0.8]))
    assert (P - Polytope.box([-2, -2], [2, 2])).is_empty


def test_minkowski_triangle_square_known():
    T = Polytope.from_vertices([[0, 0], [1, 0], [0, 1]])
    S = T + Polytope.box([0, 0], [1, 1])
    assert len(S.vertices) == 5
    assert S.volume == pytest.approx(0.5 + 1 + 1 + 1)  # area(T) + mixed area + area(square)


def test_translation_and_scaling():
    P = square()
    T = Polytope(P.A, P.b) + np.array([1.0, 0.0])  # H-only translate
    assert T.equals(Polytope.box([0, -1], [2, 1]))
    T3 = Polytope.box(np.zeros(3), np.ones(3)) + np.ones(3)
    assert T3.contains(np.full(3, 1.5)) and not T3.contains(np.full(3, 0.5))
    assert T3.support(np.ones(3)) == pytest.approx(6.0)
    assert (P + np.array([1.0, 2.0])).equals(Polytope.box([0, 1], [2, 3]))
    assert (P - np.array([1.0, 2.0])).equals(Polytope.box([-2, -3], [0, -1]))
    assert (2.0 * P).volume == pytest.approx(16.0)
    assert (-Polytope.box([0, 0], [1, 2])).equals(Polytope.box([-1, -2], [0, 0]))


def test_linear_map_numpy_left_operand():
    M = np.array([[2.0, 1.0], [0.0, 1.0]])
    img = M @ square()
    assert isinstance(img, Polytope)
    assert img.volume == pytest.approx(4 * 2.0)
    assert img.contains(M @ np.array([1.0, 1.0]))
    # reflection keeps the loop counter-clockwise
    R = np.array([[1.0, 0.0], [0.0, -1.0]]) @ Polytope.from_vertices([[0, 0], [2, 0], [0, 1]])
    assert R.volume == pytest.approx(1.0)
    # singular map collapses to a segment; map to 1-D
    seg = np.array([[1.0, 1.0], [1.0, 1.0]]) @ square()
    assert seg.volume == 0 and len(seg.vertices) == 2
    K = np.array([[-12.0, -6.4]])
    KZ = K @ square(0.1)
    assert KZ.dim == 1 and np.allclose(sorted(KZ.vertices.ravel()), [-1.84, 1.84])


def test_inverse_image_and_intersection():
    M = np.array([[2.0, 0.0], [0.0, 0.5]])
    P = square().inverse_image(M)
    assert P.equals(Polytope.box([-0.5, -2], [0.5, 2]))
    inter = square() & Polytope.box([0, 0], [3, 3])
    assert inter.equals(Polytope.box([0, 0], [1, 1]))
    assert (square() & Polytope.box([2, 2], [3, 3])).is_empty


def test_hrep_minimal_and_cheapest():
    P = Polytope(np.vstack([np.eye(2), -np.eye(2), [[1.0, 1.0]]]), [1, 1, 1, 1, 5])  # last row redundant
    A, b = P.hrep(minimal=False)
    assert A.shape == (5, 2) and np.allclose(np.linalg.norm(A, axis=1), 1.0)
    A, b = P.hrep()
    assert A.shape == (4, 2) and np.allclose(np.linalg.norm(A, axis=1), 1.0)
    assert np.allclose(A, P.A) and np.allclose(b, P.b)
    A[:] = 0.0  # a copy: the polytope is unchanged
    assert P.contains([0.5, 0.5]) and np.allclose(np.abs(P.A).sum(axis=1), 1.0)


def test_product_of_many_is_the_pairwise_cartesian_product():
    parts = [Polytope.box([-1, -2], [1, 2]), Polytope.from_vertices([[0, 0], [1, 0], [0, 1]]),
             Polytope.box([3], [4])]
    P = Polytope.product(parts)
    Q = parts[0].cartesian_product(parts[1]).cartesian_product(parts[2])
    assert P.dim == 5 and P.equals(Q)
    assert P.volume == pytest.approx(4 * 2 * 0.5 * 1)
    with pytest.raises(TypeError):
        Polytope.product([])


def test_minkowski_sum_of_many_is_the_pairwise_sum():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3):
        parts = [Polytope.from_vertices(rng.normal(size=(6, n))) for _ in range(4)]
        S = Polytope.minkowski_sum(parts)
        T = parts[0] + parts[1] + parts[2] + parts[3]
        assert S.equals(T, tol=1e-9)
    one = Polytope.box([0, 0], [1, 2])
    assert Polytope.minkowski_sum([one]).equals(one)
    assert Polytope.minkowski_sum([one, Polytope.empty(2)]).is_empty
    with pytest.raises(ValueError, match="dimension"):
        Polytope.minkowski_sum([one, Polytope.box([0], [1])])


def test_support_batch_and_single():
    P = Polytope.box([-1, -2], [3, 4])
    assert P.support([1, 0]) == pytest.approx(3)
    assert np.allclose(P.support(np.array([[1, 0], [0, -1], [1, 1]])), [3, 2, 7])


def test_contains_batch_and_polytope():
    P = square()
    X = np.array([[0, 0], [1, 1], [1.1, 0], [-1, -1.0000001]])
    assert list(P.contains(X)) == [True, True, False, False]
    assert P.contains(square(0.5)) and not P.contains(square(1.5))


def test_chebyshev_center():
    c, r = Polytope.box([0, 0], [4, 2]).chebyshev_center()
    assert r == pytest.approx(1.0) and c[1] == pytest.approx(1.0) and 1 <= c[0] <= 3
    c, r = Polytope.box(np.zeros(4), 2 * np.ones(4)).chebyshev_center()
    assert r == pytest.approx(1.0) and np.allclose(c, 1.0)
    with pytest.raises(ValueError, match="empty"):
        Polytope([[1.0], [-1.0]], [-1, -1]).chebyshev_center()


def test_project_6d_to_2d():
    lo, hi = -np.arange(1, 7.0), np.arange(1, 7.0)
    P = Polytope.box(lo, hi)
    pr = P.project([2, 3])
    assert pr.equals(Polytope.box(lo[2:4], hi[2:4]))
    # unbounded projection via Fourier-Motzkin (cdd block elimination)
    U = Polytope([[1, 1, 0], [-1, 0, 0], [0, -1, 0]], [1, 0, 0])  # z is free: unbounded
    assert not U.is_bounded
    assert U.project([0]).equals(Polytope.box([0], [1]))
    assert U.project([0, 1]).equals(Polytope.from_vertices([[0, 0], [1, 0], [0, 1]]))
    assert not U.project([2]).is_bounded
    assert U.project([1, 0]).equals(Polytope.from_vertices([[0, 0], [1, 0], [0, 1]]))
    V = Polytope([[1, 2, 0], [-1, 0, 0], [0, -1, 0]], [2, 0, 0])
    assert V.project([1, 0]).equals(Polytope.from_vertices([[0, 0], [0, 2], [1, 0]]))
    S = Polytope([[1, 0], [0, 1], [-1, -1]], [1, 1, 1])  # a triangle given by H only
    assert S.project([1]).equals(Polytope.box([-2], [1]))


def test_hausdorff_known():
    assert hausdorff_distance(square(1), square(2)) == pytest.approx(np.sqrt(2))
    assert hausdorff_distance(Polytope.box([0, 0, 0], [1, 1, 1]), Polytope.box([0, 0, 0], [1, 1, 2])) \
        == pytest.approx(1.0, abs=1e-6)
    assert hausdorff_distance(Polytope.box([0], [1]), Polytope.box([0.5], [3])) == pytest.approx(2.0)
    assert square().equals(Polytope(square().A, square().b + 1e-10))
    assert not square().equals(square(1.01))


# ---------------------------------------------------------------- errors
def test_errors_are_value_errors():
    with pytest.raises(ValueError, match="NaN or inf"):
        Polytope([[1, np.nan]], [1])
    with pytest.raises(ValueError, match="NaN or inf"):
        Polytope([[1, 0]], [np.inf])
    with pytest.raises(ValueError, match="rows"):
        Polytope(np.eye(2), [1, 2, 3])
    with pytest.raises(ValueError, match="dimension mismatch"):
        square() + Polytope.box([0], [1])
    with pytest.raises(ValueError, match="columns"):
        np.eye(3) @ square()
    with pytest.raises(ValueError, match="lower <= upper"):
        Polytope.box([1, 0], [0, 1])
    with pytest.raises(ValueError, match="NaN or inf"):
        Polytope.from_vertices([[0, np.inf]])
    with pytest.raises(ValueError, match="bounded"):
        square() - Polytope([[1, 0]], [1])
    with pytest.raises(ValueError, match="bounded"):
        square() + Polytope([[1, 0]], [1])


@pytest.mark.slow
def test_plot_runs():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    assert square().plot(ax, color="r") is not None
    with pytest.raises(ValueError, match="project"):
        Polytope.box(np.zeros(3), np.ones(3)).plot(ax)
    plt.close(fig)


# ---------------------------------------------------------------- cross-checks of independent methods
def test_2d_pairwise_vs_cdd_vertices():
    rng = np.random.default_rng(3)
    for _ in range(20):
        A = rng.normal(size=(12, 2))
        b = rng.uniform(0.5, 2, size=12)
        A, b, _ = _nd.normalize_rows(A, b)
        if not _planar.normals_bounded(A):
            continue
        V1 = _planar.hrep_to_loop(A, b)
        V2, bounded = _nd.cdd_h_to_v(A, b)
        assert bounded
        P1, P2 = Polytope._from_loop(V1), Polytope.from_vertices(V2)
        assert len(P1.vertices) == len(P2.vertices)
        assert hausdorff_distance(P1, P2) < 1e-9


def test_qhull_vs_cdd_facets_nd():
    rng = np.random.default_rng(4)
    for n in (3, 4):
        V = rng.normal(size=(25, n))
        Vq, Aq, bq = _nd.hull(V)
        Ac, bc = _nd.cdd_v_to_h(V)
        assert len(Aq) == len(Ac)
        # same facets: each qhull row matches a cdd row
        for a, bb in zip(Aq, bq, strict=True):
            assert np.min(np.abs(Ac - a).max(axis=1) + np.abs(bc - bb)) < 1e-8
        Vc, _ = _nd.cdd_h_to_v(Ac, bc)
        assert len(Vc) == len(Vq)


# ---------------------------------------------------------------- numerics: documented merge tolerance
def test_near_duplicate_vertices_are_merged():
    rng = np.random.default_rng(0)
    V = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    jitter = np.vstack([V + 1e-14 * rng.normal(size=V.shape) for _ in range(5)])
    assert len(Polytope.from_vertices(jitter).vertices) == 4
    V3 = Polytope.box(np.zeros(3), np.ones(3)).vertices
    jitter3 = np.vstack([V3 + 1e-14 * rng.normal(size=V3.shape) for _ in range(4)])
    P3 = Polytope.from_vertices(jitter3)
    assert len(P3.vertices) == 8 and len(P3.A) == 6


def test_near_parallel_facets_are_merged():
    A = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1e-14], [1e-14, 1]], float)
    b = np.array([1, 1, 1, 1, 1, 1 + 1e-14])
    P = Polytope(A, b)
    assert len(P.vertices) == 4 and len(P.A) == 4
    A3 = np.vstack([np.eye(3), -np.eye(3), np.eye(3) + 1e-14])
    P3 = Polytope(A3, np.ones(9))
    assert len(P3.vertices) == 8 and len(P3.A) == 6


def test_nearly_collinear_points_on_an_edge():
    t = np.linspace(0, 1, 50)
    edge = np.column_stack([t, 1e-15 * np.sin(7 * t)])  # on the bottom edge up to 1e-15
    P = Polytope.from_vertices(np.vstack([edge, [[0, 1], [1, 1]]]))
    assert len(P.vertices) == 4
    assert P.volume == pytest.approx(1.0)


def test_tiny_and_huge_scales():
    for s in (1e-9, 1e6):
        P = Polytope.box([-s, -s], [s, s]) + Polytope.from_vertices([[0, 0], [s, 0], [0, s]])
        assert len(P.vertices) == 5
        assert P.volume == pytest.approx(4 * s * s + 4 * s * s + 0.5 * s * s)


def test_numpy_operands_defer_to_polytope():
    P = square()
    assert isinstance(np.float64(2.0) * P, Polytope) and (np.float64(2.0) * P).volume == pytest.approx(16)
    assert isinstance(np.eye(2) @ P, Polytope)
    assert (np.array([1.0, 1.0]) + P).equals(Polytope.box([0, 0], [2, 2]))
    with pytest.raises(TypeError):
        P @ np.eye(2)


def test_pickle_roundtrip_keeps_both_representations():
    import pickle

    for P in (square() + Polytope.from_vertices([[0, 0], [1, 2]]), Polytope.box(np.zeros(4), np.ones(4)),
              Polytope([[1, 0], [0, 1]], [1, 1])):
        Q = pickle.loads(pickle.dumps(P))
        assert Q.dim == P.dim and Q.is_bounded == P.is_bounded
        if P.is_bounded:
            assert Q.equals(P)
