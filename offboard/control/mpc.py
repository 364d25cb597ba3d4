"""The two tube MPC controllers of the paper: TubeMPC (4.1, controller 1) and ModifiedTubeMPC (4.2, controller 2).

Both take the measured state x (6,) = (p_x, v_x, p_y, v_y, p_z, v_z) in paper axes (z up) RELATIVE TO THE
CURRENT REFERENCE and return a StepResult with u = ū_0 + K(x - x̄_0) (eq. 8) inside U.

The step they share is tube_controller.TubeController: the delay compensation and the one-step residual
(prediction), the QPs and the post-processing product (step_maps), the safe fallback (the shifted previous
plan). Everything that depends only on the design is built once; the default QP backend reuses the last
optimal active set (see offboard.control.qp.daqp).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from offboard.control.design import TubeDesign
from offboard.control.qp.problem import DEFAULT_SOLVER, Array, StepStatus, build_qp
from offboard.control.step_result import StepLayout, StepResult
from offboard.control.tube_controller import TubeController

__all__ = ["ModifiedTubeMPC", "StepResult", "StepStatus", "TubeMPC"]


class TubeMPC(TubeController):
    """Controller 1 (paper 4.1): P_N(x̄[k]) along the nominal trajectory x̄[k+1] = A x̄[k] + B ū_0 (eq. 7),
    started at x̄[0] = x0; u = ū_0 + K(x - x̄[k]). The nominal problems do not depend on x (they could be
    precomputed); they are solved online here, warm-started.

    Start (reset): x̄[0] = x0 when x0 is in X̄_N (feasible for P_N). Otherwise, when x0 is in X_N = X̄_N ⊕ Z,
    x̄[0] is the optimal x̄_0 of the modified problem P̌_N(x0): then x0 ∈ x̄[0] ⊕ Z and P_N(x̄[0]) is feasible,
    so the tube guarantees hold from the first step. Outside X_N, x̄[0] = x0 and the first step falls back.
    After a step whose period was not one dt (a stale period: step's t_s), x̄ is anchored again the same way."""

    modified = False

    def __init__(self, design: TubeDesign, x0: Any, solver: str = DEFAULT_SOLVER, eps: float = 1e-9):
        super().__init__(design, solver=solver, eps=eps)
        self.reset(x0)

    def _setup(self, design: TubeDesign) -> None:
        super()._setup(design)
        self._helper: ModifiedTubeMPC | None = None  # P̌_N for an anchor outside X̄_N (built once per design)

    def _modified_helper(self) -> ModifiedTubeMPC:
        """The modified problem P̌_N of this design (built at its first use, or by warm_up)."""
        if self._helper is None:
            self._helper = ModifiedTubeMPC(self.design, solver=self.solver_name, eps=self.eps)
        return self._helper

    def warm_up(self, x: Any, *, t_s: float, age_s: float = 0.0, steps: int | None = None) -> float:
        """TubeController.warm_up, and P̌_N built and solved once (what a start or an anchor outside X̄_N
        uses), so that no first step or re-anchoring builds it."""
        self._modified_helper()._solve_step(self._full(np.asarray(x, dtype=float).reshape(6), self._a))
        return super().warm_up(x, t_s=t_s, age_s=age_s, steps=steps)

    def reset(self, x0: Any, *, anchor_at_first_step: bool = False) -> None:
        """Restart the nominal trajectory at the measured state x0 (6,) relative to the reference (see class).
        anchor_at_first_step: leave the anchor (its P̌_N solve, when x0 is outside X̄_N) to the first step, which
        anchors again anyway at the state it solves for (x̄ = x0 until then): a restart on the control path."""
        x0 = np.asarray(x0, float).reshape(6)
        if not np.all(np.isfinite(x0)):
            raise ValueError("x0 must be 6 finite numbers (p_x, v_x, p_y, v_y, p_z, v_z) relative to the reference")
        self._clear_history()
        if anchor_at_first_step:
            self.x_nominal = self._full(x0, self._a)
            self._plan = None
            self._plan_out = None
        else:
            self._anchor(self._full(x0, self._a))
        # the first step anchors x̄[0] again at the state it solves for (the measurement predicted to the time
        # its command takes effect, with the lag states): the tube then holds from that step on
        self._anchor_pending = True

    def _anchor(self, x0: Array) -> None:
        self.x_nominal = x0.copy()  # x̄[k], full state
        self._plan = None
        self._plan_out = None
        if not self._nominal_feasible(x0) and self.design.contains_initial_state(x0):
            r = self._modified_helper()._solve_step(x0)
            if r.status == StepStatus.OPTIMAL and r.x_bar_full is not None:
                self.x_nominal = r.x_bar_full.copy()

    def _step(self, x: Array, t_eff: float, w: Array | None) -> StepResult:
        # after a period that was not one dt long (a lost or late state: the vehicle held the last command, not
        # u = ū + K(x - x̄), so x - x̄ took a step no W bounds) x̄ is anchored again at the state, as at the start:
        # the tube then holds from this step on while the residuals stay in W. (The stale period is the
        # flight's to report; ModifiedTubeMPC re-chooses x̄_0 at every step anyway.)
        if self._anchor_pending or self._irregular:
            self._anchor_pending = False
            if np.all(np.isfinite(x)) and not np.array_equal(x, self.x_nominal):
                self._anchor(x)
        return super()._step(x, t_eff, w)

    def _nominal_feasible(self, x: Any) -> bool:
        """x̄ in X̄_N (per axis), i.e. P_N(x̄) feasible; x̄ a full state or (p, v) 6-vector (the lag states 0)."""
        x = self.design.full_state(x)
        for a in self.design.axes:
            xa = x[list(a.full_index)]
            if a.X_N is not None:
                if not a.X_N.contains(xa, tol=1e-9):
                    return False
            else:  # coupled: an LP on P_N's constraints
                from scipy.optimize import linprog  # type: ignore[import-not-found, import-untyped, unused-ignore]

                qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, a.X_bar.hrep(), a.U_bar.hrep(), a.X_f.hrep(), self.N)
                r = linprog(np.zeros(qp.C.shape[1]), A_ub=qp.C, b_ub=qp.d + qp.E @ xa,
                            bounds=[(None, None)] * qp.C.shape[1], method="highs")
                if r.status != 0 or not a.X_bar.contains(xa, tol=1e-9):
                    return False
        return True

    def _param(self, x: Array) -> Array:
        return self.x_nominal

    def _advance(self, out: Array, lay: StepLayout) -> None:
        self.x_nominal = out[lay.x1].copy()

    def _on_reference_shift(self, dx: Array) -> None:
        self.x_nominal = self.x_nominal + dx


class ModifiedTubeMPC(TubeController):
    """Controller 2 (paper 4.2): P̌_N(x[k]) with x̄_0 a decision variable and x[k] ∈ x̄_0 ⊕ Z;
    u = ū_0^0 + K(x - x̄_0^0). Feasible exactly on X_N = X̄_N ⊕ Z (design.contains_initial_state)."""

    modified = True

    def _param(self, x: Array) -> Array:
        return x
