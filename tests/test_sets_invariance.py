"""Invariant sets: RPI sequence (Figure 2), mRPI outer bound, MPI set Ω, feasible sets X̄_N."""
import numpy as np
import pytest
from scipy.signal import place_poles

from sets import (
    Polytope,
    feasible_set,
    hausdorff_distance,
    is_invariant,
    is_rpi,
    max_positive_invariant,
    mrpi_outer,
    rpi_sequence,
)

DT = 0.1
A = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[DT * DT / 2], [DT]])


def gain(poles):
    return -place_poles(A, B, poles).gain_matrix


K = gain([0.7, 0.6])
A_K = A + B @ K
W = Polytope.box([-0.01, -0.02], [0.01, 0.02])


def truncated_sum(A_K, W, k):
    S, M = W, np.eye(len(A_K))
    for _ in range(k - 1):
        M = A_K @ M
        S = S + M @ W
    return S


def test_rpi_sequence_nested_rpi_and_vertex_count():
    Z = rpi_sequence(A_K, W, 12)
    assert len(Z) == 13
    for i, z in enumerate(Z):
        assert is_rpi(z, A_K, W)
        assert len(z.vertices) == 4 * (i + 1)
        if i:
            assert Z[i - 1].contains(z)
            assert z.volume < Z[i - 1].volume
    # Z_i contains the mRPI set F_inf (approximated from inside by a long truncated sum)
    assert Z[-1].contains(truncated_sum(A_K, W, 60))


def test_rpi_sequence_100_iterations_stays_correct():
    Z = rpi_sequence(A_K, W, 100)
    counts = [len(z.vertices) for z in Z]
    assert counts[:41] == [4 * (k + 1) for k in range(41)]  # exact while vertices are resolvable
    assert all(c <= 4 * (k + 1) for k, c in enumerate(counts))
    assert counts[-1] >= 100
    z = Z[-1]
    assert is_rpi(z, A_K, W)
    Fk = truncated_sum(A_K, W, 100)
    # Z_100 = A^100 Z_0 + F_100 differs from F_100 by at most ||A^100 Z_0|| (tiny)
    assert hausdorff_distance(z, Fk) < 1e-9
    assert z.contains(Fk, tol=1e-10)


def test_rpi_sequence_complex_poles():
    Kc = gain([0.6 + 0.3j, 0.6 - 0.3j])
    AKc = A + B @ Kc
    Z = rpi_sequence(AKc, W, 6)
    for i, z in enumerate(Z):
        assert is_rpi(z, AKc, W)
        if i:
            assert Z[i - 1].contains(z)


def test_rpi_sequence_not_schur():
    with pytest.raises(ValueError, match="not Schur"):
        rpi_sequence(A, W, 3)
    with pytest.raises(ValueError, match="2-D"):
        rpi_sequence(A_K, Polytope.box([-1], [1]), 3)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("n,k", [(4, 3), pytest.param(6, 1, marks=pytest.mark.slow)])
def test_rpi_sequence_4d_and_6d(n, k):
    if True:
        blocks = [A_K] * (n // 2)
        AK = np.zeros((n, n))
        for i, blk in enumerate(blocks):
            AK[2 * i:2 * i + 2, 2 * i:2 * i + 2] = blk
        Wn = Polytope.box(-0.01 * np.ones(n), 0.01 * np.ones(n))
        Z = rpi_sequence(AK, Wn, k)
        Z2 = rpi_sequence(A_K, Polytope.box([-0.01] * 2, [0.01] * 2), k)
        for i, z in enumerate(Z):
            assert is_rpi(z, AK, Wn)
            assert len(z.vertices) == (4 * (i + 1)) ** (n // 2)  # product of the 2-D axis sets
            if i:
                assert Z[i - 1].contains(z)
        # block structure: Z_k is the product of the 2-D results, and projects onto them
        prod = Z2[k]
        for _ in range(n // 2 - 1):
            prod = prod.cartesian_product(Z2[k])
        assert Z[k].project([0, 1]).equals(Z2[k], tol=1e-7)
        assert Z[k].equals(prod, tol=1e-7)
        assert Z[k].volume == pytest.approx(Z2[k].volume ** (n // 2), rel=1e-7)


@pytest.mark.parametrize("eps", [1e-2, 1e-4])
def test_mrpi_outer_rpi_and_close(eps):
    r = mrpi_outer(A_K, W, eps, norm="2")
    assert is_rpi(r.Z, A_K, W)
    F = truncated_sum(A_K, W, 80)
    assert r.Z.contains(F, tol=1e-10)
    assert hausdorff_distance(r.Z, F) <= eps
    rinf = mrpi_outer(A_K, W, eps)
    assert is_rpi(rinf.Z, A_K, W)
    # Raković's guarantee in the infinity norm: Z ⊆ F_inf ⊕ eps * box
    assert (F + Polytope.box([-eps, -eps], [eps, eps])).contains(rinf.Z, tol=1e-10)


def test_mrpi_needs_origin_in_interior():
    with pytest.raises(ValueError, match="interior"):
        mrpi_outer(A_K, Polytope.box([0, 0], [0.1, 0.1]), 1e-3)


def test_mpi_known_case_diagonal():
    # x+ = diag(0.5, 2) x in the unit box: Ω = {|x1| <= 1, x2 = 0}? No: x2 must stay bounded -> x2 = 0,
    # use a stable example with a known answer instead: A = [[0, 1],[0, 0]] (nilpotent), X = box.
    Acl = np.array([[0.0, 1.0], [0.0, 0.0]])
    X = Polytope.box([-1, -1], [1, 1])
    res = max_positive_invariant(Acl, X)
    assert res.stopped_by == "exact" and res.invariant
    assert res.set.equals(X)  # x+ = (x2, 0) stays in the box: the box itself is invariant
    Acl = np.array([[0.0, 2.0], [0.0, 0.0]])
    res = max_positive_invariant(Acl, X)
    assert res.stopped_by == "exact" and res.iterations == 1
    assert res.set.equals(Polytope.box([-1, -0.5], [1, 0.5]))


def test_mpi_rules_and_maximality():
    Kf = gain([0.95, 0.9])
    Acl = A + B @ Kf
    X = Polytope.box([-0.5, -1], [1, 1]) & Polytope(np.vstack([Kf, -Kf]), [1, 1])
    res = max_positive_invariant(Acl, X)
    assert res.stopped_by == "exact" and res.invariant and is_invariant(res.set, Acl)
    assert X.contains(res.set)
    # maximality: points of X just outside Ω leave X within a few steps
    V = res.set.vertices
    c = res.set.chebyshev_center().center
    outside = c + 1.02 * (V - c)
    for x in outside:
        if not X.contains(x):
            continue
        left = False
        for _ in range(2000):
            x = Acl @ x
            if not X.contains(x, tol=0):
                left = True
                break
        assert left
    rh = max_positive_invariant(Acl, X, rule="hausdorff", tol=1e-3)
    assert rh.stopped_by in ("hausdorff", "exact")
    assert rh.iterations <= res.iterations
    assert rh.set.contains(res.set)
    rc = max_positive_invariant(Acl, X, max_iter=2)
    assert rc.stopped_by == "max_iter" and rc.iterations == 2 and not rc.invariant


def test_feasible_set_both_methods_agree():
    Kf = gain([0.9, 0.8])
    Acl = A + B @ Kf
    Xbar = Polytope.box([-0.5, -1], [1, 1])
    Ubar = Polytope.box([-0.5], [0.5])
    Xf = max_positive_invariant(Acl, Xbar & Polytope(np.vstack([Kf, -Kf]), [0.5, 0.5])).set
    r1 = feasible_set(A, B, Xbar, Ubar, Xf, 6)
    r2 = feasible_set(A, B, Xbar, Ubar, Xf, 6, method="projection")
    assert len(r1.sequence) == 6 and r1.X_N is r1.sequence[-1]
    prev = Xf
    for s1, s2 in zip(r1.sequence, r2.sequence, strict=True):
        assert hausdorff_distance(s1, s2) < 1e-8
        assert s1.contains(prev)  # X_f is control invariant -> the sets grow
        assert Xbar.contains(s1)
        prev = s1
    # every vertex of X_1 is steerable into X_f with an admissible u (LP-free check by a 1-D search)
    for x in r1.sequence[0].vertices:
        us = np.linspace(-0.5, 0.5, 2001)
        nxt = (A @ x)[None, :] + us[:, None] * B[:, 0]
        assert Xf.contains(nxt, tol=1e-6).any()


@pytest.mark.parametrize("A_K", [
    np.array([[0.5, 1.0], [0.0, 0.5]]),            # defective (Jordan block): scaled real-Schur Z_0
    np.array([[0.0, 1.0], [0.0, 0.0]]),            # deadbeat / nilpotent: singular maps
    np.array([[0.9, 0.0], [0.0, -0.9]]),           # negative real pole
    0.5 * np.eye(2),                               # repeated but diagonalizable
])
def test_rpi_sequence_special_spectra(A_K):
    Z = rpi_sequence(A_K, W, 5)
    for i, z in enumerate(Z):
        assert is_rpi(z, A_K, W)
        if i:
            assert Z[i - 1].contains(z)
    assert Z[-1].contains(truncated_sum(A_K, W, 80), tol=1e-10)


def test_rpi_sequence_4d_complex_blocks():
    def rot(r: float, t: float) -> np.ndarray:
        return r * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])

    T = np.random.default_rng(0).normal(size=(4, 4)) + 3 * np.eye(4)
    J = np.zeros((4, 4))
    J[:2, :2], J[2:, 2:] = rot(0.8, 0.5), rot(0.5, 1.2)
    AK = T @ J @ np.linalg.inv(T)
    W4 = Polytope.box(-0.01 * np.ones(4), 0.01 * np.ones(4))
    Z = rpi_sequence(AK, W4, 1)
    assert is_rpi(Z[0], AK, W4) and is_rpi(Z[1], AK, W4)
    assert Z[0].contains(Z[1])


def test_bad_inputs_give_clear_errors():
    with pytest.raises(ValueError, match="square"):
        rpi_sequence(np.ones((2, 3)), W, 2)
    with pytest.raises(ValueError, match="empty"):
        rpi_sequence(A_K, Polytope([[1, 0], [-1, 0]], [-1, -1]), 2)
    with pytest.raises(ValueError, match="bounded"):
        rpi_sequence(A_K, Polytope([[1, 0]], [1]), 2)
    with pytest.raises(ValueError, match="NaN"):
        rpi_sequence(np.array([[np.nan, 0], [0, 0.5]]), W, 2)
    with pytest.raises(ValueError, match="nonnegative"):
        rpi_sequence(A_K, W, -1)
    with pytest.raises(ValueError, match="not Schur"):
        mrpi_outer(np.eye(2), W, 1e-3)
    with pytest.raises(ValueError, match="positive"):
        mrpi_outer(A_K, W, 0.0)
    with pytest.raises(ValueError, match="rule"):
        max_positive_invariant(A_K, W, rule="fast")
    with pytest.raises(ValueError, match="B must"):
        feasible_set(A, np.ones((3, 1)), W, Polytope.box([-1], [1]), W, 3)
    with pytest.raises(ValueError, match="U is 2-D"):
        feasible_set(A, B, W, W, W, 3)


def test_invariance_in_1d():
    a = np.array([[0.5]])
    W1 = Polytope.box([-1], [1])
    Z = rpi_sequence(a, W1, 3)
    assert Z[0].equals(Polytope.box([-2], [2]))  # |z| <= 1 / (1 - 0.5): the exact mRPI set here
    assert all(z.equals(Polytope.box([-2], [2])) for z in Z)
    r = mrpi_outer(a, W1, 1e-3)
    assert is_rpi(r.Z, a, W1) and hausdorff_distance(r.Z, Polytope.box([-2], [2])) <= 1e-3
    m = max_positive_invariant(np.array([[2.0]]), Polytope.box([-1], [1]), max_iter=50)
    # x+ = 2x: only the origin stays -> the iteration shrinks geometrically and hits the cap
    assert m.stopped_by == "max_iter" and m.set.volume < 1e-12
    fs = feasible_set(np.array([[1.0]]), np.array([[1.0]]), Polytope.box([-10], [10]),
                      Polytope.box([-1], [1]), Polytope.box([-0.5], [0.5]), 3)
    assert [s.volume for s in fs.sequence] == pytest.approx([3.0, 5.0, 7.0])


@pytest.mark.slow
def test_invariance_in_3d():
    rng = np.random.default_rng(2)
    T = rng.normal(size=(3, 3)) + 2 * np.eye(3)
    AK = T @ np.diag([0.6, -0.3, 0.2]) @ np.linalg.inv(T)
    W3 = Polytope.box(-0.1 * np.ones(3), 0.1 * np.ones(3))
    Z = rpi_sequence(AK, W3, 3)
    for i, z in enumerate(Z):
        assert is_rpi(z, AK, W3)
        if i:
            assert Z[i - 1].contains(z)
    r = mrpi_outer(AK, W3, 1e-2, norm="2")
    assert is_rpi(r.Z, AK, W3)
    assert hausdorff_distance(r.Z, truncated_sum(AK, W3, 12)) <= 1e-2
    X = Polytope.box(-np.ones(3), np.ones(3))
    m = max_positive_invariant(AK, X)
    assert m.stopped_by == "exact" and is_invariant(m.set, AK) and X.contains(m.set)
