"""Any other qpsolvers backend ("clarabel", "osqp", "highs", "scs", "cvxopt") through qpsolvers.solve_problem,
the previous solution as initvals. Slower per step than daqp (a problem object per solve); useful as an
independent check of the default backend."""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import qpsolvers  # type: ignore[import-not-found, import-untyped, unused-ignore]
import scipy.sparse as sp  # type: ignore[import-not-found, import-untyped, unused-ignore]

from offboard.control.qp.problem import Array, ParametricQP, QPBackend, Solution, StepStatus

SPARSE = ("clarabel", "osqp", "scs", "highs")  # backends that take scipy sparse matrices


class QpsolversBackend(QPBackend):
    def __init__(self, qp: ParametricQP, eps: float = 1e-9, max_iter: int = 2000, solver: str = "clarabel"):
        super().__init__(qp, eps=eps, max_iter=max_iter, solver=solver)
        self._z: Array | None = None
        self._P: Any = sp.csc_matrix(qp.H) if solver in SPARSE else qp.H
        self._G: Any = sp.csc_matrix(qp.C) if solver in SPARSE else qp.C
        self._kw: dict[str, Any] = {}
        if solver == "clarabel":
            self._kw = dict(tol_feas=eps, tol_gap_abs=eps, tol_gap_rel=eps)
        elif solver == "osqp":
            self._kw = dict(eps_abs=max(eps, 1e-8), eps_rel=1e-8, polishing=True, max_iter=50000)

    def solve(self, p: Array) -> Solution:
        qp = self.qp
        self.calls += 1
        t0 = time.perf_counter()
        g = qp.G @ p
        ub = qp.d + qp.E @ p
        prob = qpsolvers.Problem(self._P, g, self._G, ub)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = qpsolvers.solve_problem(prob, solver=self.solver, initvals=self._z, **self._kw)
        except Exception:  # a solver crash is a failed solve, never an exception in the loop
            return Solution(None, StepStatus.FAILED, 0, time.perf_counter() - t0)
        dt = time.perf_counter() - t0
        if sol.found and sol.x is not None and np.all(np.isfinite(sol.x)):
            z = np.array(sol.x, float)
            self._z = z.copy()
            return self._checked(z, ub, 0, dt)
        self._z = None
        return Solution(None, StepStatus.FAILED, 0, dt)

    def _reject(self) -> None:
        self._z = None
