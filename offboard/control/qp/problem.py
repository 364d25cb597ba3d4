"""The condensed QPs of P_N (paper 4.1) and of the modified problem P̌_N (paper 4.2), built once.

Both are written as one parametric QP
    minimize  1/2 z' H z + (G p)' z    subject to   C z <= d + E p,
where only p changes from step to step (x̄[k] for P_N, the measured x[k] for P̌_N): H, C, G, d and E are
built once; a step costs a few small matrix-vector products and one warm-started solve.

Condensed (states eliminated, x̄_i = A^i x̄_0 + sum_j A^(i-1-j) B ū_j): per axis N = 15 gives 15 decision
variables for P_N and 17 for P̌_N (x̄_0 joins ū). benchmarks/bench_mpc.py compares it to cvxpy.

The solvers are small classes behind one interface (QPBackend: built once on a ParametricQP, solve(p) ->
Solution), one module per backend: offboard.control.qp.daqp (the default), .proxsuite, .qpsolvers (any other
qpsolvers backend). make_solver(qp, name) builds one by name.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


class StepStatus(StrEnum):
    """How a QP (and a control step) ended; the values are the strings written to logs and JSON."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"
    FALLBACK = "fallback"  # a step only: the state was not finite, no QP was solved


@dataclass
class ParametricQP:
    """min 1/2 z'Hz + (G p)'z  s.t.  C z <= d + E p  (z: decision, p: parameter)."""

    H: Array
    G: Array
    C: Array
    d: Array
    E: Array
    n: int  # state dimension of the block
    m: int  # input dimension of the block
    N: int  # horizon
    modified: bool  # True: z = (x̄_0, ū_0..ū_{N-1}), p = x; False: z = ū, p = x̄_0

    def split(self, z: Array, p: Array) -> tuple[Array, Array]:
        """(x̄_0, ū (N, m)) from a solution z at parameter p."""
        if self.modified:
            return z[: self.n], z[self.n:].reshape(self.N, self.m)
        return np.asarray(p, float), z.reshape(self.N, self.m)


def prediction_matrices(A: Array, B: Array, N: int) -> tuple[Array, Array]:
    """Phi ((N+1)n, n), Gamma ((N+1)n, N m) with (x̄_0..x̄_N) = Phi x̄_0 + Gamma ū (eq. 7 stacked)."""
    n, m = B.shape
    Phi = np.zeros(((N + 1) * n, n))
    Gam = np.zeros(((N + 1) * n, N * m))
    Ai = np.eye(n)
    powers = [np.eye(n)]
    for _ in range(1, N + 1):
        Ai = A @ Ai
        powers.append(Ai)
    for i in range(N + 1):
        Phi[i * n:(i + 1) * n] = powers[i]
        for j in range(i):
            Gam[i * n:(i + 1) * n, j * m:(j + 1) * m] = powers[i - 1 - j] @ B
    return Phi, Gam


HRep = tuple[Array, Array]


def build_qp(A: Array, B: Array, Q: Array, P: Array, Q_f: Array, X_bar: HRep, U_bar: HRep, X_f: HRep, N: int,
             Z: HRep | None = None) -> ParametricQP:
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


@dataclass(slots=True, eq=False)
class AffineMap:
    """(z, checks) = M p + c: a QP's solution near a parameter where it is affine (a fixed active set), valid
    while every check is >= -CHECK_TOL. cache: what a user derived from it (kept with the map)."""

    M: Array
    c: Array
    nz: int  # the first nz rows are z
    cache: dict[str, Any] = field(default_factory=dict)


@dataclass(slots=True)
class Solution:
    z: Array | None
    status: StepStatus  # OPTIMAL | INFEASIBLE | FAILED
    iterations: int
    solve_time_s: float


FEAS_TOL = 1e-6  # a backend's solution is accepted only if it satisfies C z <= d + E p to this
CHECK_TOL = 1e-9  # slack and multiplier tolerance of an active set's affine map (daqp's primal_tol)


class QPBackend:
    """One QP solver on one ParametricQP: built once, then solve(p) at each step (warm-started by the backend
    from its previous solve). Subclasses implement _solve(p, g, ub); solve() never raises for a solver
    failure (it returns status FAILED) and accepts a solution only if it satisfies the constraints to FEAS_TOL."""

    def __init__(self, qp: ParametricQP, eps: float = 1e-9, max_iter: int = 2000, solver: str = ""):
        self.qp = qp
        self.eps = eps
        self.max_iter = max_iter
        self.solver = solver  # the name it was made under (one of SOLVERS)
        # (M, c) with (z, checks) = M p + c near the last solution, valid where every check is >= -CHECK_TOL
        # (a backend that knows its active set sets it; see offboard.control.qp.daqp); None: none
        self.active_map: AffineMap | None = None
        self.calls = 0  # solves that called the solver (not answered by active_map)

    def solve(self, p: Array) -> Solution:
        """The optimum at parameter p (status OPTIMAL), or why there is none (INFEASIBLE | FAILED)."""
        raise NotImplementedError

    def _checked(self, z: Array, ub: Array, iterations: int, dt: float) -> Solution:
        """Accept a solution only if it satisfies the constraints to FEAS_TOL (else: failed)."""
        viol = float((self.qp.C @ z - ub).max()) if len(ub) else 0.0
        if viol > FEAS_TOL or not np.isfinite(viol):
            self._reject()
            return Solution(None, StepStatus.FAILED, iterations, dt)
        return Solution(z, StepStatus.OPTIMAL, iterations, dt)

    def _reject(self) -> None:
        """Called when a returned solution was rejected (a backend drops its warm start)."""


# name -> (module, class); each module is imported when its backend is first used
_BACKENDS = {
    "daqp": ("offboard.control.qp.daqp", "DaqpBackend"),
    "proxsuite": ("offboard.control.qp.proxsuite", "ProxsuiteBackend"),
    "clarabel": ("offboard.control.qp.qpsolvers", "QpsolversBackend"),
    "osqp": ("offboard.control.qp.qpsolvers", "QpsolversBackend"),
    "highs": ("offboard.control.qp.qpsolvers", "QpsolversBackend"),
    "scs": ("offboard.control.qp.qpsolvers", "QpsolversBackend"),
    "cvxopt": ("offboard.control.qp.qpsolvers", "QpsolversBackend"),
}
SOLVERS = tuple(_BACKENDS)
DEFAULT_SOLVER = "daqp"


def make_solver(qp: ParametricQP, solver: str = DEFAULT_SOLVER, eps: float = 1e-9,
                max_iter: int = 2000) -> QPBackend:
    """The backend named `solver` (one of SOLVERS) built on qp."""
    if solver not in _BACKENDS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    module, cls = _BACKENDS[solver]
    backend: type[QPBackend] = getattr(importlib.import_module(module), cls)
    return backend(qp, eps=eps, max_iter=max_iter, solver=solver)

