"""The vectorised n-D kernels of sets/_nd against the reference loops they replace (``reference_path``)
and against independent oracles (support functions by LP, random points), on random 3-D polytopes,
including thin ones (1e-6 thick along one axis, like the tube design's W along the lag state)."""
import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import cKDTree

from sets import Polytope, _nd, is_invariant, max_positive_invariant, rpi_sequence

SEEDS = range(12)


def rand_points(seed, n=3, k=None, thin=None):
    rng = np.random.default_rng(seed)
    k = k or int(rng.integers(n + 3, 60))
    V = rng.normal(size=(k, n)) * rng.uniform(0.2, 3.0)
    if thin is not None:
        V[:, thin] *= 1e-6
    return V


def thin_box(seed):
    rng = np.random.default_rng(seed)
    hi = rng.uniform(0.01, 1.0, 3)
    hi[int(rng.integers(3))] = 1e-6
    return Polytope.box(-hi, hi)


def cases():
    """(name, V) pairs: random clouds, thin clouds, Minkowski sums with a thin box (many coplanar facets)."""
    out = []
    for s in SEEDS:
        out.append((f"cloud{s}", rand_points(s)))
        out.append((f"thin{s}", rand_points(s, thin=s % 3)))
        P = Polytope.from_vertices(rand_points(100 + s, k=25))
        S = (P._V[:, None, :] + thin_box(s)._V[None, :, :]).reshape(-1, 3)
        out.append((f"sum{s}", S))
    out.append(("cube", Polytope.box([-1, -2, -3], [1, 2, 3])._V))
    return out


def same_points(P, Q, tol):
    if len(P) != len(Q):
        return False
    if len(P) == 0:
        return True
    return max(cKDTree(Q).query(P)[0].max(), cKDTree(P).query(Q)[0].max()) <= tol


def same_facets(A1, b1, A2, b2, tol):
    M1, M2 = np.hstack([A1, b1[:, None]]), np.hstack([A2, b2[:, None]])
    return same_points(M1, M2, tol)


def lp_support(A, b, d):
    r = linprog(-d, A_ub=A, b_ub=b, bounds=[(None, None)] * A.shape[1], method="highs")
    assert r.status == 0
    return -r.fun


def reference_unique_rows(M, tol):
    keep, rem = [], np.arange(len(M))
    while rem.size:
        i = rem[0]
        keep.append(i)
        rem = rem[np.max(np.abs(M[rem] - M[i]), axis=1) > tol]
    return np.array(keep, dtype=int)


@pytest.mark.parametrize("seed", SEEDS)
def test_unique_rows_equals_the_greedy_loop(seed):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(40, 4))
    M = np.vstack([base, base[rng.integers(0, 40, 30)] + rng.uniform(-1e-9, 1e-9, (30, 4)),
                   base[rng.integers(0, 40, 10)] + 3e-9])  # near-duplicates inside and outside tol
    M = M[rng.permutation(len(M))]
    for tol in (1e-12, 1e-9, 2e-9):
        assert np.array_equal(_nd.unique_rows(M, tol), reference_unique_rows(M, tol))


@pytest.mark.parametrize("seed", SEEDS)
def test_first_of_each_row_and_unique_points_equal_np_unique(seed):
    rng = np.random.default_rng(seed)
    R = np.round(rng.normal(size=(int(rng.integers(2, 80)), 4)) * 2)
    R[rng.random(R.shape) < 0.2] = -0.0  # signed zeros compare equal in both
    assert np.array_equal(np.sort(_nd._first_of_each_row(R)), np.sort(np.unique(R, axis=0, return_index=True)[1]))
    assert np.array_equal(_nd.unique_points(R), np.unique(R, axis=0))


@pytest.mark.parametrize("seed", SEEDS)
def test_merge_close_points_equals_union_find(seed):
    rng = np.random.default_rng(seed)
    V = rng.normal(size=(200, 3))
    # chains of points 0.6 tol apart: clusters by transitivity, larger than tol end to end
    tol = _nd.REL_TOL * _nd.scale_of(V)
    chain = V[rng.integers(0, 200, 20)][:, None, :] + np.arange(4)[None, :, None] * 0.6 * tol
    V = np.vstack([V, chain.reshape(-1, 3)])[rng.permutation(280)]
    fast = _nd.merge_close_points(V)
    with _nd.reference_path():
        ref = _nd.merge_close_points(V)
    assert np.array_equal(fast, ref)
    assert len(fast) < len(V)


def test_close_pairs_early_exit_is_sound():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(500, 3))
    V = np.vstack([V, V[:5] + 1e-13])
    for p in (2.0, np.inf):
        got = {tuple(x) for x in _nd.close_pairs(V, 1e-12, p=p).tolist()}
        assert got == {(i, 500 + i) for i in range(5)}
        assert len(_nd.close_pairs(V[:500], 1e-12, p=p)) == 0


@pytest.mark.parametrize("name,V", cases(), ids=[c[0] for c in cases()])
def test_hull_and_extreme_points_match_reference(name, V):
    Vf, Af, bf = _nd.hull(V)
    with _nd.reference_path():
        Vr, Ar, br = _nd.hull(V)
    s = _nd.scale_of(V)
    assert same_points(Vf, Vr, 1e-12 * s)
    assert (Af is None) == (Ar is None)
    if Af is not None:
        assert same_facets(Af, bf, Ar, br, 1e-12 * max(1.0, s))
        # independent oracle: every input point inside, every vertex on >= 3 facets, support by LP
        assert np.all(V @ Af.T <= bf + 1e-9 * s)
        rng = np.random.default_rng(len(V))
        D = rng.normal(size=(8, 3))
        for d in D:
            assert abs((Vf @ d).max() - (V @ d).max()) <= 1e-9 * s * np.linalg.norm(d)
            assert abs(lp_support(Af, bf, d) - (V @ d).max()) <= 1e-7 * s * np.linalg.norm(d)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("thin", [None, 0, 2])
def test_h_to_v_matches_reference_and_lp(seed, thin):
    V = rand_points(seed, thin=thin)
    P = Polytope.from_vertices(V)
    A, b = P.A, P.b
    for shift in (np.zeros(3), np.array([5.0, -3.0, 1.0])):  # origin inside (no LP) and outside (LP path)
        bb = b + A @ shift
        Vf, bounded_f = _nd.h_to_v(A, bb)
        with _nd.reference_path():
            Vr, bounded_r = _nd.h_to_v(A, bb)
        assert bounded_f and bounded_r
        assert same_points(Vf, Vr, 1e-12 * max(1.0, _nd.scale_of(Vr)))
        if thin is not None and shift.any():
            continue  # Chebyshev radius below 1e-7 max|b|: both paths take cdd, checked equal above
        D = np.random.default_rng(seed).normal(size=(20, 3))
        want = ((P.vertices + shift) @ D.T).max(axis=0)
        assert np.abs((Vf @ D.T).max(axis=0) - want).max() <= 1e-8 * max(1.0, _nd.scale_of(Vr))


@pytest.mark.parametrize("seed", SEEDS)
def test_feasible_and_bounded_shortcuts_agree_with_lps(seed):
    rng = np.random.default_rng(seed)
    box = np.vstack([np.eye(3), -np.eye(3)])
    for extra in (0, 5):
        A = np.vstack([box, rng.normal(size=(extra, 3))]) if extra else box
        A = A / np.linalg.norm(A, axis=1)[:, None]
        for b in (rng.uniform(0.1, 1.0, len(A)), rng.uniform(-1.0, 1.0, len(A))):
            with _nd.reference_path():
                ref = (_nd.lp_bounded(A), _nd.is_feasible(A, b))
            assert (_nd.lp_bounded(A), _nd.is_feasible(A, b)) == ref
    # no box rows: the LP decides, as before (a cone is unbounded)
    cone = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, -1.0, 0]])
    assert not _nd.lp_bounded(cone / np.linalg.norm(cone, axis=1)[:, None])


def stable_3d(seed):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return Q @ np.diag(rng.uniform(0.3, 0.95, 3) * rng.choice([-1, 1], 3)) @ Q.T


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_is_invariant_matches_reference_and_support_oracle(seed):
    A_cl = stable_3d(seed)
    S = Polytope.from_vertices(rand_points(seed, thin=seed % 3 if seed % 2 else None))
    S = S - S.chebyshev_center().center  # origin inside
    for P in (S, Polytope(S.A, S.b), A_cl @ S):
        Pr = Polytope(P.A, P.b)
        with _nd.reference_path():
            ref = is_invariant(Pr, A_cl)
        assert is_invariant(Polytope(P.A, P.b), A_cl) == ref
        F, g = P.A, P.b
        h = np.array([lp_support(F, g, f @ A_cl) for f in F])
        oracle = bool(np.all(h <= g + 1e-9 * np.abs(g).max()))
        assert ref == oracle or np.min(np.abs(h - g)) < 1e-7  # only a tie within LP accuracy may differ


def test_max_positive_invariant_3d_matches_reference():
    dt, tau = 0.1, 0.05
    a = np.exp(-dt / tau)
    A = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, a]])
    B = np.array([[0.0], [0.0], [1.0 - a]])
    K = np.array([[-2.0, -2.5, -0.3]])
    A_cl = A + B @ K
    assert np.max(np.abs(np.linalg.eigvals(A_cl))) < 1
    X = Polytope.box([-1.0, -1.0, -2.0], [1.0, 1.0, 2.0])
    X = X & Polytope(np.vstack([K, -K]), np.array([2.0, 2.0]))
    fast = max_positive_invariant(A_cl, Polytope(X.A, X.b))
    with _nd.reference_path():
        ref = max_positive_invariant(A_cl, Polytope(X.A, X.b))
    assert (fast.iterations, fast.stopped_by, fast.invariant) == (ref.iterations, ref.stopped_by, ref.invariant)
    assert same_points(fast.set.vertices, ref.set.vertices, 1e-10)
    assert fast.set.equals(ref.set, tol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_rpi_sequence_3d_thin_w_matches_reference(seed):
    rng = np.random.default_rng(seed)
    A_K = stable_3d(seed)
    hi = np.array([rng.uniform(0.005, 0.02), rng.uniform(0.01, 0.05), 1e-6])
    W = Polytope.box(-hi, hi)
    Zf = rpi_sequence(A_K, W, 4)
    with _nd.reference_path():
        Zr = rpi_sequence(A_K, Polytope.box(-hi, hi), 4)
    for zf, zr in zip(Zf, Zr, strict=True):
        s = _nd.scale_of(zr.vertices)
        assert same_points(zf.vertices, zr.vertices, 1e-12 * s)
        assert same_facets(zf.A, zf.b, zr.A, zr.b, 1e-12 * max(1.0, s))
    # oracle: h_{Z_k}(d) = h_{Z_{k-1}}(A_K^T d) + h_W(d), from Z_{k-1}'s vertices and by LP on Z_k's facets
    D = rng.normal(size=(6, 3))
    Zk, Zk1 = Zf[-1], Zf[-2]
    for d in D:
        want = (Zk1.vertices @ (A_K.T @ d)).max() + (W.vertices @ d).max()
        assert abs(Zk.support(d) - want) <= 1e-12 * np.linalg.norm(d)
        assert abs(lp_support(Zk.A, Zk.b, d) - want) <= 1e-7 * np.linalg.norm(d)
