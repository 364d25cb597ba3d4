"""The daqp backend (the default): a dual active-set solver, with the optimal active set reused across steps.

A step's QP differs from the previous one only in its parameter p, and the optimal active set rarely changes
from one step to the next. For a fixed active set A (rows C_A, linearly independent, as daqp's working set
always is) the KKT conditions are linear in p:
    λ_A = -S⁻¹ (C_A H⁻¹ G + E_A) p - S⁻¹ d_A,   S = C_A H⁻¹ C_Aᵀ,
    z   = -H⁻¹ (G p + C_Aᵀ λ_A),
so z, λ_A and the slacks d + E p - C z are one affine map of p, built once per active set. solve(p) first
evaluates the map of the last optimal active set; when every slack and multiplier is >= -CHECK_TOL the
point satisfies the KKT conditions of the QP at p, so it is the (unique: H is positive definite) optimum,
and no solver call is needed (the controller evaluates the maps of all its blocks in one product). Otherwise
daqp solves the QP (its own working set warm-started from the last solve) and its active set (the
constraints with a positive multiplier) becomes the one to reuse once daqp returned it twice in a row (or its
map was built before): along a transient the set moves on by a stage at every step, and a map built for each
would never be used. A new map is accepted only if it reproduces daqp's solution to 1e-7.
"""

from __future__ import annotations

import math
import time

import daqp  # type: ignore[import-not-found, import-untyped, unused-ignore]
import numpy as np
from scipy.linalg.lapack import dgesv as _gesv  # type: ignore[import-not-found, import-untyped, unused-ignore]

from offboard.control.qp.problem import CHECK_TOL, AffineMap, Array, ParametricQP, QPBackend, Solution, StepStatus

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
        Hi = np.linalg.inv(qp.H)
        # for the maps: with R = (λ_A | 1) = -S_AA⁻¹ F1_A, z = -HiG1 - HiCt_A R and slacks = F1 + S_A R, where
        # S = C H⁻¹ Cᵀ, F1 = (E + C H⁻¹ G | d), HiG1 = (H⁻¹ G | 0), HiCt = H⁻¹ Cᵀ
        HiCt = Hi @ qp.C.T
        self._S = qp.C @ HiCt
        self._F1 = np.hstack([qp.E + qp.C @ Hi @ qp.G, qp.d[:, None]])
        # the map is (z, slacks, λ_A) = (base + T_A R, R) with T_A the columns A of T = (-HiCt; S)
        self._T = np.vstack([-HiCt, self._S])
        self._base = np.vstack([-np.hstack([Hi @ qp.G, np.zeros((len(qp.H), 1))]), self._F1])
        self._nz = nz
        self._maps: dict[bytes, AffineMap | None] = {}
        self._last_set: bytes | None = None  # the active set of daqp's last solution
        self.reused = 0  # solves answered by the reused active set

    def solve(self, p: Array) -> Solution:
        t0 = time.perf_counter()
        m = self.active_map  # (M, c): (z, slacks, λ_A) = M p + c of the last active set
        if m is not None:
            r = m.M @ p + m.c
            if r[self._nz:].min() >= -CHECK_TOL:
                self.reused += 1
                return Solution(r[:self._nz], StepStatus.OPTIMAL, 0, time.perf_counter() - t0)
        qp = self.qp
        self.calls += 1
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
            if all(map(math.isfinite, z.tolist())):
                sol = self._checked(z, ub, iters, dt)
                if sol.z is not None:
                    active = np.flatnonzero(np.asarray(info["lam"]) > 0)
                    key = active.tobytes()
                    # a map only for a set daqp returned twice in a row (or one already built): along a
                    # transient the set moves on at every step, and its map would never be used
                    self.active_map = self._affine_map(active, key, p, z) \
                        if key == self._last_set or key in self._maps else None
                    self._last_set = key
                return sol
        self.active_map = None
        return Solution(None, StepStatus.INFEASIBLE if flag == -1 else StepStatus.FAILED, iters, dt)

    def _reject(self) -> None:
        self.active_map = None

    def _affine_map(self, active: np.ndarray, key: bytes, p: Array, z: Array) -> AffineMap | None:
        """The map of active set `active` (key: its bytes; see the module docstring; None if its rows are
        dependent), checked against daqp's solution z at p."""
        if key in self._maps:
            return self._maps[key]
        na = len(active)
        nb = len(self._base)
        full = np.empty((nb + na, self._F1.shape[1]))
        ok = True
        if na:
            # λ_A rows: S_AA R = -F1_A (LAPACK gesv, as np.linalg.solve, without its wrapper's cost)
            _, _, R, info = _gesv(self._S.take(active, 0).take(active, 1), self._F1.take(active, 0),
                                  overwrite_a=1, overwrite_b=1)
            ok = info == 0
            if ok:
                np.negative(R, out=full[nb:])
                np.matmul(self._T.take(active, 1), full[nb:], out=full[:nb])
                full[:nb] += self._base
        else:
            full[:] = self._base
        out = None
        if ok:
            nz = self._nz
            m = AffineMap(full[:, :-1], full[:, -1], nz)
            if np.isfinite(full).all() and np.abs(m.M[:nz] @ p + m.c[:nz] - z).max() <= 1e-7:
                out = m
        if len(self._maps) < MAX_MAPS:
            self._maps[key] = out
        return out
