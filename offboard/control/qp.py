"""The condensed QPs of P_N (paper 4.1) and of the modified problem P̌_N (paper 4.2), built once.

Both are written as one parametric QP
    minimize  1/2 z' H z + (G p)' z    subject to   C z <= d + E p,
where only p changes from step to step (x̄[k] for P_N, the measured x[k] for P̌_N): H, C, G, d and E are
built once; a step costs two small matrix-vector products and one warm-started solve.

Condensed (states eliminated, x̄_i = A^i x̄_0 + sum_j A^(i-1-j) B ū_j): per axis N = 15 gives 15 decision
variables for P_N and 17 for P̌_N (x̄_0 joins ū). benchmarks/bench_mpc.py compares it to cvxpy.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np

INF = 1e20  # proxsuite's "no lower bound" (it treats this as -infinity; -np.inf slows it down)


@dataclass
class ParametricQP:
    """min 1/2 z'Hz + (G p)'z  s.t.  C z <= d + E p  (z: decision, p: parameter)."""

    H: np.ndarray
    G: np.ndarray
    C: np.ndarray
    d: np.ndarray
    E: np.ndarray
    n: int  # state dimension of the block
    m: int  # input dimension of the block
    N: int  # horizon
    modified: bool  # True: z = (x̄_0, ū_0..ū_{N-1}), p = x; False: z = ū, p = x̄_0

    def split(self, z: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x̄_0, ū (N, m)) from a solution z at parameter p."""
        if self.modified:
            return z[: self.n], z[self.n:].reshape(self.N, self.m)
        return np.asarray(p, float), z.reshape(self.N, self.m)


def prediction_matrices(A: np.ndarray, B: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Phi ((N+1)n, n), Gamma ((N+1)n, N m) with (x̄_0..x̄_N) = Phi x̄_0 + Gamma ū (eq. 7 stacked)."""
    n, m = B.shape
    Phi = np.zeros(((N + 1) * n, n))
    Gam = np.zeros(((N + 1) * n, N * m))
    Ai = np.eye(n)
    powers = [np.eye(n)]
    for i in range(1, N + 1):
        Ai = A @ Ai
        powers.append(Ai)
    for i in range(N + 1):
        Phi[i * n:(i + 1) * n] = powers[i]
        for j in range(i):
            Gam[i * n:(i + 1) * n, j * m:(j + 1) * m] = powers[i - 1 - j] @ B
    return Phi, Gam


def build_qp(A, B, Q, P, Q_f, X_bar, U_bar, X_f, N, Z=None) -> ParametricQP:
    """The condensed QP of P_N (Z None) or of P̌_N (Z given): sets as (A, b) H-representations.

    Constraints: ū_i in Ū, x̄_i in X̄ (i = 0..N-1), x̄_N in X̄_f, and for P̌_N also x in x̄_0 (+) Z, i.e.
    -A_Z x̄_0 <= b_Z - A_Z x. For P_N the row of x̄_0 is dropped (x̄_0 is data, kept in X̄_N by recursion).
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n, m = B.shape
    Phi, Gam = prediction_matrices(A, B, N)
    Qbar = np.zeros(((N + 1) * n, (N + 1) * n))
    for i in range(N):
        Qbar[i * n:(i + 1) * n, i * n:(i + 1) * n] = Q
    Qbar[N * n:, N * n:] = Q_f
    Pbar = np.kron(np.eye(N), P)
    AX, bX = (np.asarray(a, float) for a in X_bar)
    AU, bU = (np.asarray(a, float) for a in U_bar)
    Af, bf = (np.asarray(a, float) for a in X_f)
    if Z is None:
        nz = N * m
        M = Gam  # stacked states = Phi p + Gam z
        Mp = Phi
        H = 2.0 * (Gam.T @ Qbar @ Gam + Pbar)
        G = 2.0 * Gam.T @ Qbar @ Phi
    else:
        nz = n + N * m
        M = np.hstack([Phi, Gam])
        Mp = np.zeros_like(Phi)
        H = 2.0 * (M.T @ Qbar @ M)
        H[n:, n:] += 2.0 * Pbar
        G = np.zeros((nz, n))
    rows_C, rows_d, rows_E = [], [], []
    first = 0 if Z is not None else 1
    for i in range(first, N):
        Mi, Mpi = M[i * n:(i + 1) * n], Mp[i * n:(i + 1) * n]
        rows_C.append(AX @ Mi)
        rows_d.append(bX)
        rows_E.append(-AX @ Mpi)
    MN, MpN = M[N * n:], Mp[N * n:]
    rows_C.append(Af @ MN)
    rows_d.append(bf)
    rows_E.append(-Af @ MpN)
    off = n if Z is not None else 0
    for i in range(N):
        Ci = np.zeros((AU.shape[0], nz))
        Ci[:, off + i * m: off + (i + 1) * m] = AU
        rows_C.append(Ci)
        rows_d.append(bU)
        rows_E.append(np.zeros((AU.shape[0], n)))
    if Z is not None:
        AZ, bZ = (np.asarray(a, float) for a in Z)
        Ci = np.zeros((AZ.shape[0], nz))
        Ci[:, :n] = -AZ
        rows_C.append(Ci)
        rows_d.append(bZ)
        rows_E.append(-AZ)
    C = np.vstack(rows_C)
    d = np.concatenate(rows_d)
    E = np.vstack(rows_E)
    # rows with an all-zero C row are constant (feasible by design); keep them out of the solver
    keep = np.linalg.norm(C, axis=1) > 1e-14
    return ParametricQP(H=0.5 * (H + H.T), G=G, C=C[keep], d=d[keep], E=E[keep], n=n, m=m, N=N,
                        modified=Z is not None)


SOLVERS = ("daqp", "proxsuite", "clarabel", "osqp", "highs", "scs", "cvxopt")
DEFAULT_SOLVER = "daqp"


@dataclass
class Solution:
    z: np.ndarray | None
    status: str  # "optimal" | "infeasible" | "failed"
    iterations: int
    solve_time_s: float


class QPSolver:
    """Solves a ParametricQP at a parameter p; warm-started from the previous solution.

    "daqp" (default) keeps one daqp.Model workspace (dual active-set; the working set of the previous
    step is the warm start; per step only f and the upper bounds change). "proxsuite" keeps one
    proxsuite.proxqp.dense.QP object (update() + solve(), previous result as the initial guess); on these
    QPs it sometimes needs hundreds of iterations and can report a feasible problem as primal infeasible,
    hence not the default (see benchmarks/bench_mpc.py). Any other name goes through qpsolvers.solve_problem
    with the previous solution as initvals.
    """

    def __init__(self, qp: ParametricQP, solver: str = DEFAULT_SOLVER, eps: float = 1e-9, max_iter: int = 2000):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.qp = qp
        self.solver = solver
        self.eps = eps
        self._z = None
        self._feas_tol = 1e-6
        nz, nc = qp.C.shape[1], qp.C.shape[0]
        # arrays handed to the compiled solvers are kept alive here (proxsuite keeps references to some)
        self._g0 = np.zeros(nz)
        self._lower = -INF * np.ones(nc)
        self._u0 = qp.d.copy()
        if solver == "daqp":
            import daqp

            self._dq = daqp.Model()
            self._dq.setup(qp.H, self._g0, qp.C, self._u0, -1e30 * np.ones(nc))
            self._dq.settings = {"iter_limit": max_iter, "primal_tol": 1e-9}
        elif solver == "proxsuite":
            import proxsuite

            dense = proxsuite.proxqp.dense
            self._px = proxsuite
            self._qp = dense.QP(nz, 0, nc, False, dense.HessianType.Dense, dense.DenseBackend.PrimalDualLDLT)
            st = self._qp.settings
            st.eps_abs = eps
            st.eps_rel = 0.0
            st.max_iter = max_iter
            st.verbose = False
            st.compute_timings = False
            st.eps_primal_inf = 1e-12  # the default 1e-4 declares feasible tube QPs infeasible
            st.eps_dual_inf = 1e-12
            st.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._qp.init(qp.H, self._g0, None, None, qp.C, self._lower, self._u0)
            self._solved_status = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
            self._infeasible_status = proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE
            self._warm = False

    def solve(self, p: np.ndarray) -> Solution:
        qp = self.qp
        t0 = time.perf_counter()
        g = qp.G @ p
        ub = qp.d + qp.E @ p
        if self.solver == "daqp":
            self._ub = ub  # kept alive for the workspace
            self._g = g
            if qp.modified:
                self._dq.update(bupper=ub)
            else:
                self._dq.update(f=g, bupper=ub)
            z, _, flag, info = self._dq.solve()
            dt = time.perf_counter() - t0
            iters = int(info["iterations"])
            if flag in (1, 2):
                z = np.asarray(z, float)
                if np.isfinite(z).all():
                    return self._checked(z.copy(), ub, iters, dt)
            return Solution(None, "infeasible" if flag == -1 else "failed", iters, dt)
        if self.solver == "proxsuite":
            q = self._qp
            if not self._warm:
                q.settings.initial_guess = self._px.proxqp.InitialGuess.NO_INITIAL_GUESS
            self._ub, self._g = ub, g  # kept alive for the solver
            q.update(g=g, u=ub)
            q.solve()
            res = q.results
            if not self._warm:
                q.settings.initial_guess = self._px.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            dt = time.perf_counter() - t0
            st = res.info.status
            z = res.x
            iters = int(res.info.iter)
            if st == self._solved_status and np.all(np.isfinite(z)):
                self._warm = True
                return self._checked(z.copy(), ub, iters, dt)
            self._warm = False  # restart cold next time: a failed iterate is a poor warm start
            return Solution(None, "infeasible" if st == self._infeasible_status else "failed", iters, dt)
        import qpsolvers

        if not hasattr(self, "_sparse"):
            import scipy.sparse as sp

            sparse = self.solver in ("clarabel", "osqp", "scs", "highs")
            self._sparse = (sp.csc_matrix(qp.H), sp.csc_matrix(qp.C)) if sparse else (qp.H, qp.C)
        prob = qpsolvers.Problem(self._sparse[0], g, self._sparse[1], ub)
        kw = {}
        if self.solver in ("clarabel",):
            kw = dict(tol_feas=self.eps, tol_gap_abs=self.eps, tol_gap_rel=self.eps)
        elif self.solver == "osqp":
            kw = dict(eps_abs=max(self.eps, 1e-8), eps_rel=1e-8, polishing=True, max_iter=50000)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(prob, solver=self.solver, initvals=self._z, **kw)
        except Exception:  # a solver crash is a failed solve, never an exception in the loop
            return Solution(None, "failed", 0, time.perf_counter() - t0)
        dt = time.perf_counter() - t0
        if sol.found and sol.x is not None and np.all(np.isfinite(sol.x)):
            self._z = sol.x.copy()
            return self._checked(sol.x.copy(), ub, 0, dt)
        self._z = None
        return Solution(None, "failed", 0, dt)

    def _checked(self, z, ub, iters, dt) -> Solution:
        """Accept a solution only if it satisfies the constraints to 1e-6 (else: failed)."""
        viol = float((self.qp.C @ z - ub).max()) if len(ub) else 0.0
        if viol > self._feas_tol:
            self._warm = False
            return Solution(None, "failed", iters, dt)
        return Solution(z, "optimal", iters, dt)
