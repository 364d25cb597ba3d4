"""Benchmark of sets on the paper's double integrator (section 6.1, Figure 2), against a baseline.

Baseline = what a user writes without this library: vertices in numpy, pycddlib `matrix_canonicalize`
(redundancy removal of the V-representation) after every Minkowski step, scipy ConvexHull for areas,
scipy linprog for the invariance checks of the Ω iteration.  Both run in the same process, same data.

3-D case: one axis of the first-order-lag model (p, v, a), W 1e-6 thick along a; the whole design chain
(Z_6, X̄, Ω, X̄_15, X̄_15 ⊕ Z) with the fast n-D kernels against the reference loops of the same library
(``sets._nd.reference_path()``: one LP per row, Python loops), in the same run.

    python benchmarks/bench_sets.py [--repeat 50] [--repeat-3d 5]
"""
from __future__ import annotations

import argparse
import statistics
import time

import cdd
import numpy as np
from scipy.linalg import expm
from scipy.optimize import linprog
from scipy.signal import place_poles
from scipy.spatial import ConvexHull

from sets import Polytope, _nd, feasible_set, max_positive_invariant, mrpi_outer, rpi_sequence

DT = 0.1
A = np.array([[1.0, DT], [0.0, 1.0]])
B = np.array([[DT * DT / 2], [DT]])
W_LO, W_HI = np.array([-0.005, -0.025]), np.array([0.005, 0.025])  # chosen W (position m, velocity m/s)


def gain(poles):
    return -place_poles(A, B, poles).gain_matrix


# ------------------------------------------------------------------------------ baseline (user code)
def _cdd_reduce(V):
    mat = cdd.matrix_from_array(np.hstack([np.ones((len(V), 1)), V]), rep_type=cdd.RepType.GENERATOR)
    cdd.matrix_canonicalize(mat)
    return np.array(mat.array)[:, 1:]


def _box_vertices(lo, hi):
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])


def baseline_fig2(A_K, k):
    Wv = _box_vertices(W_LO, W_HI)
    lam, V = np.linalg.eig(A_K)
    V = V.real
    Vinv = np.linalg.inv(V)
    c = np.abs(Wv @ Vinv.T).max(axis=0) / (1 - np.abs(lam.real))
    Z = np.array([[c[0], c[1]], [-c[0], c[1]], [-c[0], -c[1]], [c[0], -c[1]]]) @ V.T
    out = [(ConvexHull(Z).volume, len(Z))]
    for _ in range(k):
        S = (Z @ A_K.T)[:, None, :] + Wv[None, :, :]
        Z = _cdd_reduce(S.reshape(-1, 2))
        out.append((ConvexHull(Z).volume, len(Z)))
    return out


def baseline_mrpi(A_K, eps):
    Wv = _box_vertices(W_LO, W_HI)
    F = np.array([[1, 0], [-1, 0], [0, 1], [0, -1.0]])
    g = np.array([W_HI[0], -W_LO[0], W_HI[1], -W_LO[1]])
    Ai, sp, sn = np.eye(2), np.zeros(2), np.zeros(2)
    for s in range(1, 10000):  # noqa: B007 - the last s is the result, used below
        P = Wv @ Ai.T
        sp += P.max(0)
        sn += (-P).max(0)
        Ai = A_K @ Ai
        alpha = max(0.0, float(((Wv @ Ai.T @ F.T).max(0) / g).max()))
        if alpha <= eps / (eps + max(sp.max(), sn.max())):
            break
    Z, Ai = Wv, np.eye(2)
    for _ in range(1, s):
        Ai = A_K @ Ai
        S = Z[:, None, :] + (Wv @ Ai.T)[None, :, :]
        Z = _cdd_reduce(S.reshape(-1, 2))
    return Z / (1 - alpha), s


def baseline_mpi(A_cl, F, g, max_iter=500):
    for it in range(max_iter):
        ok = True
        for f, gi in zip(F, g, strict=True):
            r = linprog(-(f @ A_cl), A_ub=F, b_ub=g, bounds=[(None, None)] * 2, method="highs")
            if -r.fun > gi + 1e-9:
                ok = False
                break
        if ok:
            return F, g, it
        mat = cdd.matrix_from_array(np.hstack([np.r_[g, g][:, None], -np.vstack([F, F @ A_cl])]),
                                    rep_type=cdd.RepType.INEQUALITY)
        cdd.matrix_canonicalize(mat)
        arr = np.array(mat.array)
        g, F = arr[:, 0], -arr[:, 1:]
    return F, g, max_iter


# ------------------------------------------------------------------------------ ours
def ours_fig2(A_K, W, k):
    Z = rpi_sequence(A_K, W, k)
    return [(z.volume, len(z.vertices)) for z in Z]


def _stats(ts):
    ts = sorted(ts)
    return statistics.median(ts), ts[min(len(ts) - 1, int(0.99 * len(ts)))]


def compare(ours, base, repeat, base_repeat=None):
    """Time both, interleaved (ours, baseline, ours, ...) so machine load hits them alike."""
    ours(), base()  # warm-up
    base_repeat = base_repeat or repeat
    to, tb = [], []
    for i in range(max(repeat, base_repeat)):
        if i < repeat:
            t0 = time.perf_counter()
            ours()
            to.append(time.perf_counter() - t0)
        if i < base_repeat:
            t0 = time.perf_counter()
            base()
            tb.append(time.perf_counter() - t0)
    return _stats(to), _stats(tb)


def row(name, pair):
    (mo, po), (mb, pb) = pair
    print(f"{name:<28} ours median {mo * 1e3:8.3f} ms (p99 {po * 1e3:8.3f})   "
          f"baseline median {mb * 1e3:8.3f} ms (p99 {pb * 1e3:8.3f})   ratio {mb / mo:6.1f}x")


# ------------------------------------------------------------------------------ 3-D: first-order lag axis
TAU = 0.05


def lag_model(dt=DT, tau=TAU):
    """Exact zero-order-hold discretisation of p' = v, v' = a, a' = (u - a) / tau."""
    Ac = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    Bc = np.array([[0.0], [0.0], [1.0 / tau]])
    M = expm(np.block([[Ac, Bc], [np.zeros((1, 4))]]) * dt)
    return M[:3, :3], M[:3, 3:]


def lag_design(N=15):
    """The tube design chain on one lag axis; returns the sets (for the equality check)."""
    A3, B3 = lag_model()
    lag = float(A3[2, 2])
    K = -place_poles(A3, B3, [0.7, 0.6, lag]).gain_matrix
    Kf = -place_poles(A3, B3, [0.95, 0.90, lag]).gain_matrix
    W = Polytope.box(np.r_[W_LO, -1e-6], np.r_[W_HI, 1e-6])
    Z = rpi_sequence(A3 + B3 @ K, W, 6)[-1]
    X = Polytope.box([-0.5, -1.0, -1.0], [1.0, 1.0, 1.0])
    Xbar = X - Z
    kz = np.array([Z.support(K[0]), Z.support(-K[0])])
    Ubar = Polytope.box([-1.0 + kz[1]], [1.0 - kz[0]])
    F0 = np.vstack([Xbar.A, Kf, -Kf])
    g0 = np.concatenate([Xbar.b, [1.0 - kz[0], 1.0 - kz[1]]])
    Omega = max_positive_invariant(A3 + B3 @ Kf, Polytope(F0, g0)).set
    XN = feasible_set(A3, B3, Xbar, Ubar, Omega, N).X_N
    return Z, Omega, XN, XN + Z


def lag_design_reference(N=15):
    with _nd.reference_path():
        return lag_design(N)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--repeat-3d", type=int, default=5, help="repetitions of the 3-D design chain (each path)")
    ap.add_argument("--only-3d", action="store_true", help="run the 3-D case only")
    args = ap.parse_args(argv)
    if not args.only_3d:
        planar(args)
    print("\n3-D: one first-order-lag axis (p, v, a), tau = 0.05 s, W 1e-6 thick along a: "
          "Z_6, X̄ = X ⊖ Z, Ω, X̄_15, X̄_15 ⊕ Z")
    fast, ref = lag_design(), lag_design_reference()
    for name, P, Q in zip(("Z_6", "Ω", "X̄_15", "X̄_15 ⊕ Z"), fast, ref, strict=True):
        D = np.vstack([np.eye(3), -np.eye(3), _DIRS])
        d = np.abs((P.vertices @ D.T).max(axis=0) - (Q.vertices @ D.T).max(axis=0)).max()
        print(f"  {name:<10} vertices fast {len(P.vertices):5d} reference {len(Q.vertices):5d}   "
              f"max support difference {d:.1e}")
    (mo, po), (mb, pb) = compare(lag_design, lag_design_reference, args.repeat_3d, max(2, args.repeat_3d // 2))
    print(f"{'  lag axis design (3-D)':<28} fast median {mo:7.3f} s (p99 {po:7.3f})   "
          f"reference path median {mb:7.3f} s (p99 {pb:7.3f})   ratio {mb / mo:6.1f}x")


_DIRS = np.random.default_rng(0).normal(size=(64, 3))


def planar(args):
    K = gain([0.7, 0.6])
    A_K = A + B @ K
    W = Polytope.box(W_LO, W_HI)
    print(f"double integrator dt={DT}, K={K.ravel()} (poles {np.linalg.eigvals(A_K).real})")
    print(f"W = box lower {W_LO} upper {W_HI}")

    print("\nFigure 2 data: Z_i = A_K Z_{i-1} (+) W")
    ours = ours_fig2(A_K, W, 8)
    base = baseline_fig2(A_K, 8)
    print(f"{'i':>2} {'area (ours)':>14} {'v (ours)':>8} {'area (baseline)':>16} {'v (baseline)':>12}")
    for i, ((a, v), (ab, vb)) in enumerate(zip(ours, base, strict=True)):
        print(f"{i:>2} {a:14.8f} {v:8d} {ab:16.8f} {vb:12d}")
    t_ours, t_base = compare(lambda: ours_fig2(A_K, W, 8), lambda: baseline_fig2(A_K, 8), args.repeat)
    print()
    row("Figure 2 (Z_0..Z_8)", (t_ours, t_base))
    print(f"  aim: ours < 5 ms -> {'MET' if t_ours[0] < 5e-3 else 'NOT MET'}; "
          f">= 10x -> {'MET' if t_base[0] / t_ours[0] >= 10 else 'NOT MET'}")

    print("\nmRPI outer approximation F(alpha, s) (Rakovic et al. 2005, inf-norm eps)")
    for eps in (1e-2, 1e-3, 1e-4, 1e-5, 1e-6):
        r = mrpi_outer(A_K, W, eps)
        Zb, sb = baseline_mrpi(A_K, eps)
        assert sb == r.s
        print(f"  eps={eps:.0e}: s={r.s:3d} alpha={r.alpha:.3e} vertices={len(r.Z.vertices):4d} "
              f"area={r.Z.volume:.8f} (baseline area {ConvexHull(Zb).volume:.8f}, vertices {len(Zb)})")
        row(f"  mrpi_outer eps={eps:.0e}", compare(lambda eps=eps: mrpi_outer(A_K, W, eps),
                                                   lambda eps=eps: baseline_mrpi(A_K, eps),
                                                   args.repeat, max(3, args.repeat // 10)))

    print("\nMaximal positively invariant set (section 6.2), K_f poles {0.95, 0.90}")
    Kf = gain([0.95, 0.90])
    A_cl = A + B @ Kf
    Z6 = rpi_sequence(A_K, W, 6)[6]
    Xbar = Polytope.box([-0.5, -1.0], [1.0, 1.0]) - Z6
    Ubar = Polytope.box([-1.0], [1.0]) - (K @ Z6)
    Omega0 = Xbar & Polytope(np.vstack([Kf, -Kf]), np.r_[Ubar.support(np.ones(1)), Ubar.support(-np.ones(1))])
    res = max_positive_invariant(A_cl, Omega0)
    F0, g0 = Omega0.A, Omega0.b
    Fb, gb, itb = baseline_mpi(A_cl, F0, g0)
    print(f"  ours: {res.iterations} iterations, stopped by {res.stopped_by}, {len(res.set.vertices)} vertices, "
          f"area {res.set.volume:.6f}; baseline: {itb} iterations, {len(Fb)} facets, "
          f"area {ConvexHull(Polytope(Fb, gb).vertices).volume:.6f}")
    row("  max_positive_invariant", compare(lambda: max_positive_invariant(A_cl, Omega0),
                                            lambda: baseline_mpi(A_cl, F0, g0), args.repeat, max(3, args.repeat // 5)))


if __name__ == "__main__":
    main()
