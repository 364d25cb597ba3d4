"""The step both tube controllers share: setup from a design, the step, the safe fallback, reference changes.

TubeController is the common base of TubeMPC and ModifiedTubeMPC (in mpc); they differ only in the QPs'
parameter (x̄[k] or the measured x[k]) and in what they keep between steps. A step: predict the state to the
time its command takes effect (prediction.DelayPrediction), solve every block's QP, or reuse the blocks' last
active sets in one product (step_maps.StepMaps), post-process to u = ū_0 + K(x - x̄_0) clipped into U, and
record the command sent (for the prediction and the residual).

Safe fallback (never NaN, never an exception in the loop): when a block's QP is infeasible or the solver fails,
the controller uses the SHIFTED PREVIOUS PLAN, the standard recursive-feasibility candidate
    x̄_0 = x̄_1(prev),  ū = (ū_1(prev), ..., ū_{N-1}(prev), K_f x̄_N(prev)),
and u = ū_0 + K(x - x̄_0) clipped into U. Without a previous plan the candidate is the origin (x̄ = 0, ū = 0),
i.e. u = K x clipped into U. A non-finite x gives status "fallback" and u = the candidate's ū_0 (no feedback).
The result's status (StepStatus, a str) says which happened ("optimal" | "infeasible" | "failed" | "fallback").
The normal and the fallback step share one post-processing path.
"""

from __future__ import annotations

import copy
import math
import time
from typing import Any

import numpy as np
import scipy.linalg  # type: ignore[import-not-found, import-untyped, unused-ignore]

from offboard.control.design import TubeDesign
from offboard.control.prediction import ONE, DelayPrediction
from offboard.control.qp.problem import DEFAULT_SOLVER, SOLVERS, Array, Solution, StepStatus
from offboard.control.step_maps import QPBlock, StepMaps
from offboard.control.step_result import StepLayout, StepResult

__all__ = ["IN_TUBE_TOL", "TubeController"]

IN_TUBE_TOL = 1e-7  # m (or m/s): tube_distance below this counts as inside x̄ ⊕ Z
# what a step changes besides the caches (prediction maps, the solvers' warm starts): warm_up puts these back
_HISTORY = ("_times", "_uh", "_sorted", "_a", "_t_last", "_k", "_prev", "_irregular", "_regular", "_key", "_age",
            "_flags", "_w_out", "x_nominal", "_plan", "_plan_out", "_anchor_pending")


class TubeController(StepMaps, DelayPrediction):
    """What TubeMPC and ModifiedTubeMPC share (see the module docstring); a subclass gives _param."""

    modified = False

    def __init__(self, design: TubeDesign, solver: str = DEFAULT_SOLVER, eps: float = 1e-9):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.solver_name = solver
        self.eps = eps
        self.x_nominal: Array = np.zeros(design.n_full)
        self._plan: tuple[Array, Array] | None = None  # the last step's (x̄_0..x̄_N (N+1, n_full), ū (N, 3))
        self._plan_out: StepResult | None = None  # or the last step (the plan made from it when needed)
        self._clear_history()
        self._setup(design)

    def _setup(self, design: TubeDesign) -> None:
        self.design = design
        self.N = N = design.N
        self.reference: Array = design.reference.copy()
        self.blocks = [QPBlock(a, N, self.modified, self.solver_name, self.eps) for a in design.axes]
        self._batch = None
        self._steady = False  # the last step solved every block from its last active set (no solver call)
        self.n_full = design.n_full
        self.K = scipy.linalg.block_diag(*[a.K for a in design.axes])  # (3, n_full)
        self.u_lower: Array = design.scenario.u_lower.copy()
        self.u_upper: Array = design.scenario.u_upper.copy()
        self._lag = design.n_axis == 3
        self._post_setup(design)
        self._setup_prediction(design)

    def set_reference(self, r: Any) -> None:
        """Regulate to reference r (3,) (paper axes about the reference point) from now on. The QPs are rebuilt
        for the shifted constraints; raises ConfigError if they exclude r. States passed to step() must then
        be relative to r."""
        r = np.asarray(r, float).reshape(3)
        new = self.design.with_reference(r)  # raises ConfigError
        dx = np.zeros(self.n_full)
        dx[[0, 3, 6] if self.n_full == 9 else [0, 2, 4]] = self.reference - r
        self._prev = None  # the residual of the period across a reference change is not counted
        self._setup(new)
        plan = self._last_plan()
        if plan is not None:
            self._plan = (plan[0] + dx[None], plan[1])
            self._plan_out = None
        self._on_reference_shift(dx)

    def _on_reference_shift(self, dx: Array) -> None:
        pass

    def _param(self, x: Array) -> Array:
        """The QPs' parameter, all blocks (the full state, block by block)."""
        raise NotImplementedError

    def _last_plan(self) -> tuple[Array, Array] | None:
        """The last step's (x̄_0..x̄_N (N+1, n_full), ū (N, 3)), or None."""
        res = self._plan_out
        if res is not None:
            lay, tr = self._lay, res._trajectories()
            self._plan = (tr[lay.xs].reshape(lay.N + 1, lay.nf), tr[lay.ub].reshape(lay.N, 3))
            self._plan_out = None
        return self._plan

    def _candidate(self, b: QPBlock) -> tuple[Array, Array]:
        """Block b's shifted previous plan (x̄_0 = x̄_1(prev), ū with K_f x̄_N appended); the origin if none."""
        plan = self._last_plan()
        if plan is None:
            return np.zeros(b.n), np.zeros((self.N, b.m))
        xs, ub = plan
        us = np.vstack([ub[1:, b.su], (b.a.K_f @ xs[-1, b.sx])[None]])
        return xs[1, b.sx].copy(), us

    def warm_up(self, x: Any, *, t_s: float, age_s: float = 0.0, steps: int | None = None) -> float:
        """Do a first step's one-off work now, off the control path: `steps` throwaway steps at the state x (6,)
        relative to the reference, one period apart from vehicle time t_s (s), each age_s (s) old, build the
        prediction maps of the steps after a start (shared by the process's controllers of the model) and warm
        the QP solvers. The controller is then as before (its command history, plan and x̄; the caches only
        make the steps that count faster, never different). steps defaults to the periods after which the
        prediction's pattern repeats. Returns the last throwaway step's time (s), what a step costs once warm."""
        x6 = np.asarray(x, dtype=float).reshape(6)
        if not all(map(math.isfinite, x6.tolist())):
            raise ValueError("warm_up: x must be 6 finite numbers (p_x, v_x, p_y, v_y, p_z, v_z)")
        saved = {k: copy.copy(getattr(self, k)) for k in _HISTORY if hasattr(self, k)}
        n = steps if steps is not None else self._regular_need + 1
        took = 0.0
        try:
            for k in range(max(1, n)):
                t0 = time.perf_counter()
                self.step(x6, t_s=t_s + k * self.design.dt, age_s=age_s)
                took = time.perf_counter() - t0
        finally:
            for k, v in saved.items():
                setattr(self, k, v)
        return took

    # ------------------------------------------------------------------------------------------------ the step
    def step(self, x: Any, *, t_s: float | None = None, age_s: float = 0.0) -> StepResult:
        """One control step at the measured state x (6,) = (p, v) per axis relative to the reference, measured
        at vehicle time t_s (s; None: regular periods), taking effect age_s seconds after the measurement plus
        the model's delay_s; see the module docstring."""
        x6 = np.asarray(x, dtype=float).reshape(6)
        if not all(map(math.isfinite, x6.tolist())):
            return self._step(self._full(x6, self._a), np.inf, None)
        xf, t_eff, w = self._prepare(x6, t_s, age_s)
        return self._step(xf, t_eff, w)

    def _step(self, x: Array, t_eff: float, w: Array | None) -> StepResult:
        finite = all(map(math.isfinite, x.tolist()))
        return self._commit(self._solve_step(x, finite), x, t_eff, w, finite)

    def _solve_step(self, x: Array, finite: bool = True) -> StepResult:
        """Solve every block's QP at x (a full state) and post-process: the blocks whose QP has no solution
        (and all blocks when x is not finite) use their fallback candidate, in the same path."""
        status = StepStatus.OPTIMAL
        t_solve, iters = 0.0, 0
        reasons: list[str] = []
        pnom = None if self.modified else self.x_nominal
        reused = None
        p = self._param(x)
        if finite:
            t0 = time.perf_counter()
            reused = self._reused(x)
            t_solve = time.perf_counter() - t0
        if reused is not None:
            out, margin, gauge, lazy, v = reused
        else:
            # the blocks' active sets are solved for again; the next step batches them only if none changed here
            self._batch = None
            calls = sum(b.solver.calls for b in self.blocks)
            zs: list[Array] = []
            for b in self.blocks:
                sol: Solution | None = b.solver.solve(p[b.sx]) if finite else None
                if sol is not None:
                    t_solve += sol.solve_time_s
                    iters += sol.iterations
                    if sol.z is not None:
                        zs.append(sol.z)
                        continue
                st = sol.status if sol is not None else StepStatus.FALLBACK
                status = _worse(status, st)
                reasons.append(f"{b.a.name}: {st if sol is not None else 'non-finite state'}")
                xb0, ub = self._candidate(b)
                zs.append(np.concatenate([xb0, ub.ravel()]) if self.modified else ub.ravel())
                if pnom is not None:
                    pnom = pnom.copy() if pnom is self.x_nominal else pnom
                    pnom[b.sx] = xb0
            z = np.concatenate(zs) if len(zs) > 1 else zs[0]
            self._steady = calls == sum(b.solver.calls for b in self.blocks)
            if not finite:  # no feedback: u = ū_0 (x taken at x̄_0)
                x = pnom if pnom is not None else z[self._ix0]
            v = np.concatenate([x, ONE, z]) if pnom is None else np.concatenate([x, ONE, pnom, z])
            out, lazy = self._P @ v, self._Pl
            nZ = self._nZ
            margin, gauge = out[:2 * nZ].reshape(2, nZ).max(axis=1).tolist() if finite else (np.inf, np.inf)
            out = out[2 * nZ:]
        lay = self._lay
        self._plan = None
        self._advance(out, lay)
        uc = np.minimum(np.maximum(out[lay.u], self.u_lower), self.u_upper)
        res = self._plan_out = StepResult(uc, status, t_solve, margin, margin <= IN_TUBE_TOL, iters,
                                          "; ".join(reasons) if reasons else "", max(0.0, gauge), out, lay, lazy, v)
        return res

    def _advance(self, out: Array, lay: StepLayout) -> None:
        pass


_SEVERITY = {StepStatus.OPTIMAL: 0, StepStatus.FALLBACK: 1, StepStatus.FAILED: 2, StepStatus.INFEASIBLE: 3}


def _worse(a: StepStatus, b: StepStatus) -> StepStatus:
    """The step's status over its blocks: infeasible, else failed, else fallback, else optimal."""
    return a if _SEVERITY[a] >= _SEVERITY[b] else b
