"""The proxsuite backend: one proxsuite.proxqp.dense.QP object per ParametricQP (update() + solve(), the
previous result as the initial guess). On the tube QPs it sometimes needs hundreds of iterations and can report
a feasible problem as primal infeasible, hence not the default (see benchmarks/bench_mpc.py)."""

from __future__ import annotations

import time

import numpy as np
import proxsuite  # type: ignore[import-not-found, import-untyped, unused-ignore]

from offboard.control.qp.problem import Array, ParametricQP, QPBackend, Solution, StepStatus

INF = 1e20  # proxsuite's "no lower bound" (it treats this as -infinity; -np.inf slows it down)


class ProxsuiteBackend(QPBackend):
    def __init__(self, qp: ParametricQP, eps: float = 1e-9, max_iter: int = 2000, solver: str = "proxsuite"):
        super().__init__(qp, eps=eps, max_iter=max_iter, solver=solver)
        nz, nc = qp.C.shape[1], qp.C.shape[0]
        # arrays handed to the compiled solver are kept alive here (proxsuite keeps references to some)
        self._g = np.zeros(nz)
        self._lower = -INF * np.ones(nc)
        self._ub = qp.d.copy()
        dense = proxsuite.proxqp.dense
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
        self._qp.init(qp.H, self._g, None, None, qp.C, self._lower, self._ub)
        self._solved_status = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        self._infeasible_status = proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE
        self._warm = False

    def solve(self, p: Array) -> Solution:
        qp = self.qp
        self.calls += 1
        t0 = time.perf_counter()
        self._g = qp.G @ p
        self._ub = qp.d + qp.E @ p
        q = self._qp
        if not self._warm:
            q.settings.initial_guess = proxsuite.proxqp.InitialGuess.NO_INITIAL_GUESS
        q.update(g=self._g, u=self._ub)
        q.solve()
        res = q.results
        if not self._warm:
            q.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        dt = time.perf_counter() - t0
        st = res.info.status
        z = np.array(res.x, float)
        iters = int(res.info.iter)
        if st == self._solved_status and np.all(np.isfinite(z)):
            self._warm = True
            return self._checked(z, self._ub, iters, dt)
        self._warm = False  # restart cold next time: a failed iterate is a poor warm start
        return Solution(None, StepStatus.INFEASIBLE if st == self._infeasible_status else StepStatus.FAILED, iters, dt)

    def _reject(self) -> None:
        self._warm = False
