"""The daqp backend (the default): a dual active-set solver, with the optimal active set reused across steps.

A step's QP differs from the previous one only in its parameter p, and the optimal active set rarely changes
from one step to the next. For a fixed active set A (rows C_A, linearly independent, as daqp's working set
always is) the KKT conditions are linear in p:
    λ_A = -S⁻¹ (C_A H⁻¹ G + E_A) p - S⁻¹ d_A,   S = C_A H⁻¹ C_Aᵀ,
    z   = -H⁻¹ (G p + C_Aᵀ λ_A),
so z, λ_A and the slacks d + E p - C z are one affine map of p, built once per active set. solve(p) first
evaluates the map of the last optimal active set; when every slack and multiplier is >= -ACTIVE_SET_TOL the
point satisfies the KKT conditions of the QP at p, so it is the (unique: H is positive definite) optimum,
and no solver call is needed (the controller evaluates the maps of all its blocks in one product). Otherwise daqp solves the QP (its own working set warm-started from the last
solve) and its active set (the constraints with a positive multiplier) becomes the one to reuse.
"""

from __future__ import annotations

import time

import daqp  # type: ignore[import-not-found, import-untyped, unused-ignore]
import numpy as np

from offboard.control.qp import CHECK_TOL, Array, ParametricQP, QPBackend, Solution, StepStatus

MAX_MAPS = 256  # affine maps kept per QP (one per active set seen)


class DaqpBackend(QPBackend):
    """daqp on one ParametricQP (one daqp.Model workspace; only f and the upper bounds change per step),
    behind the reused active set's affine map (see the module docstring)."""

    def __init__(self, qp: ParametricQP, eps: float = 1e-9, max_iter: int = 2000, solver: str = "daqp"):
        super().__init__(qp, eps=eps, max_iter=max_iter, solver=solver)
        nz, nc = qp.C.shape[1], qp.C.shape[0]
        self._dq = daqp.Model()
        self._ub = qp.d.copy()  # arrays handed to the workspace are kept alive here
        self._g = np.zeros(nz)
        self._lb = -1e30 * np.ones(nc)
        self._dq.setup(qp.H, self._g, qp.C, self._ub, self._lb)
        self._dq.settings = {"iter_limit": max_iter, "primal_tol": 1e-9}
        self._Hinv = np.linalg.inv(qp.H)
        self._nz = nz
        self._maps: dict[bytes, tuple[Array, Array] | None] = {}
        self.reused = 0  # steps solved by the reused active set
        self.solved = 0  # steps that called daqp

    def solve(self, p: Array) -> Solution:
        t0 = time.perf_counter()
        m = self.active_map  # (M, c): (z, slacks, λ_A) = M p + c of the last active set
        if m is not None:
            r = m[0] @ p + m[1]
            if r[self._nz:].min() >= -CHECK_TOL:
                self.reused += 1
                return Solution(r[:self._nz], StepStatus.OPTIMAL, 0, time.perf_counter() - t0)
        qp = self.qp
        self.solved += 1
        ub = qp.d + qp.E @ p
        self._ub = ub
        if qp.modified:  # G = 0: the linear cost does not change
            self._dq.update(bupper=ub)
        else:
            self._g = qp.G @ p
            self._dq.update(f=self._g, bupper=ub)
        z, _, flag, info = self._dq.solve()
        dt = time.perf_counter() - t0
        iters = int(info["iterations"])
        if flag in (1, 2):
            z = np.array(z, float)
            if np.isfinite(z).all():
                sol = self._checked(z, ub, iters, dt)
                if sol.z is not None:
                    self.active_map = self._affine_map(np.flatnonzero(np.asarray(info["lam"]) > 0))
                return sol
        self.active_map = None
        return Solution(None, StepStatus.INFEASIBLE if flag == -1 else StepStatus.FAILED, iters, dt)

    def _reject(self) -> None:
        self.active_map = None

    def _affine_map(self, active: np.ndarray) -> tuple[Array, Array] | None:
        """(M, c) with (z, slacks, λ_A) = M p + c for active set `active` (None if its rows are dependent)."""
        key = active.astype(np.int32).tobytes()
        if key in self._maps:
            return self._maps[key]
        qp, Hi = self.qp, self._Hinv
        CA = qp.C[active]
        if len(active):
            S = CA @ Hi @ CA.T
            try:
                L = np.linalg.cholesky(S)
                if np.diag(L).min() ** 2 < 1e-12 * np.diag(S).max():
                    raise np.linalg.LinAlgError("dependent active rows")
                Li = np.linalg.inv(L)
                Si = Li.T @ Li
            except np.linalg.LinAlgError:
                out = None
                if len(self._maps) < MAX_MAPS:
                    self._maps[key] = out
                return out
            Lp = -Si @ (CA @ Hi @ qp.G + qp.E[active])
            l0 = -Si @ qp.d[active]
        else:
            Lp = np.zeros((0, qp.G.shape[1]))
            l0 = np.zeros(0)
        Zp = -Hi @ (qp.G + CA.T @ Lp)
        z0 = -Hi @ (CA.T @ l0)
        M = np.ascontiguousarray(np.vstack([Zp, qp.E - qp.C @ Zp, Lp]))
        c = np.concatenate([z0, qp.d - qp.C @ z0, l0])
        if len(self._maps) < MAX_MAPS:
            self._maps[key] = (M, c)
        return M, c
