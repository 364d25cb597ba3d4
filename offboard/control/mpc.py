"""The two tube MPC controllers of the paper: TubeMPC (4.1, controller 1) and ModifiedTubeMPC (4.2, controller 2).

Both take the measured state x (6,) = (p_x, v_x, p_y, v_y, p_z, v_z) in paper axes (z up) RELATIVE TO THE
CURRENT REFERENCE and return a StepResult with u = ū_0 + K(x - x̄_0) (eq. 8) inside U.

Safe fallback (never NaN, never an exception in the loop): when a block's QP is infeasible or the solver fails,
the controller uses the SHIFTED PREVIOUS PLAN, the standard recursive-feasibility candidate
    x̄_0 = x̄_1(prev),  ū = (ū_1(prev), ..., ū_{N-1}(prev), K_f x̄_N(prev)),
and u = ū_0 + K(x - x̄_0) clipped into U. Without a previous plan the candidate is the origin (x̄ = 0, ū = 0),
i.e. u = K x clipped into U. A non-finite x gives status "fallback" and u = the candidate's ū_0 (no feedback).
The result's status (StepStatus, a str) says which happened ("optimal" | "infeasible" | "failed" | "fallback").

The full state. With the paper's double integrator the controller's state is x itself. With the first-order lag
([model] kind = "first_order_lag") each axis has a third state, the achieved acceleration a, which no vehicle
reports: the controller computes it from its own commands (the lag filter of what it sent), so its state is
(p, v, a) per axis, with (p, v) measured. Delay compensation: a command computed at the measurement time t takes
effect at t + lead, lead = [model] delay_s + age_s (step's argument: measurement age + uplink latency). The
controller predicts the state to t + lead from the measurement with the commands already sent (exact zero-order
hold segments of the model), and solves for that state. The one-step residual w (StepResult.residual) is then
the predicted state minus the model's prediction of it from the previous step's state and command: over a
regular period exactly x̂_{k+1} - A x̂_k - B u_k, the quantity W bounds.

Cost per step. Everything that depends only on the design is built once: the condensed QPs, the solution
layout, and for the prediction one affine map per distinct pattern of zero-order-hold segments (the segment
lengths and which past command acts on each: with regular periods the same few patterns recur), so that a
prediction is two small matrix-vector products. The default QP backend reuses the last optimal active set
(see qp_daqp). The normal and the fallback step share one post-processing path.
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg  # type: ignore[import-not-found, import-untyped, unused-ignore]

from offboard.control.design import AxisDesign, TubeDesign, _hrep
from offboard.control.model import axis_model
from offboard.control.qp import (
    DEFAULT_SOLVER,
    SOLVERS,
    Array,
    QPBackend,
    Solution,
    StepStatus,
    build_qp,
    make_solver,
    prediction_matrices,
)

__all__ = ["IN_TUBE_TOL", "ModifiedTubeMPC", "StepResult", "StepStatus", "TubeMPC"]

IN_TUBE_TOL = 1e-7  # m (or m/s): tube_distance below this counts as inside x̄ ⊕ Z
SCHEDULE_LEN = 64  # commands kept for the prediction (the newest first)
MAX_MAPS = 512  # prediction maps (and ZOH segments) cached per controller
_PV9 = np.array([0, 1, 3, 4, 6, 7])  # the (p, v) entries of a lag model's full state (n_full = 9)
_A9 = np.array([2, 5, 8])  # its lag states a


@dataclass(slots=True)
class StepResult:
    """One control step. Arrays are in paper axes relative to the reference."""

    u: Array  # (3,) command (m/s^2), always finite and inside U
    u_bar: Array  # (3,) nominal input ū_0
    x_bar: Array  # (6,) nominal state x̄_0 of u = ū_0 + K(x - x̄_0)
    x_bar_traj: Array  # (N+1, 6) predicted nominal trajectory x̄_0..x̄_N
    u_bar_traj: Array  # (N, 3) nominal input sequence ū_0..ū_{N-1}
    status: StepStatus  # "optimal" | "infeasible" | "failed" | "fallback"
    solve_time_s: float  # time in the QP solver(s), all axes
    tube_distance: float  # max facet margin of x - x̄_0 to Z (<= 0 inside the tube x̄_0 ⊕ Z)
    in_tube: bool
    iterations: int = 0  # solver iterations, summed over axes (0 when the last active set was reused)
    fallback: str = ""  # "" or why the fallback command was used, per block
    residual: Array | None = None  # (6,) last period's one-step residual w in (p, v) per axis (None: no
    #                                regular previous period: first step, reset, reference change, stale)
    residual_in_W: bool | None = None  # residual inside W (None when residual is None)
    z_gauge: float = 0.0  # min lambda with x - x̄_0 in lambda Z (<= 1 inside the tube); inf for a non-finite x
    x_bar_full: Array | None = None  # x̄_0 as a full state (with the lag states), (n_full,)


class _Block:
    """One QP block (an axis, or the coupled 6-D model) with its solver and last plan."""

    def __init__(self, a: AxisDesign, N: int, modified: bool, solver: str, eps: float):
        self.a = a
        # the blocks are contiguous in the full state and in u: slices index fastest
        fi = a.full_index or a.state_index
        self.sx = slice(fi[0], fi[-1] + 1)
        self.su = slice(a.input_index[0], a.input_index[-1] + 1)
        assert list(range(9))[self.sx] == list(fi) and list(range(3))[self.su] == list(a.input_index)
        self.n, self.m = a.B.shape
        self.qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, _hrep(a.X_bar), _hrep(a.U_bar), _hrep(a.X_f), N,
                           Z=_hrep(a.Z) if modified else None)
        self.solver: QPBackend = make_solver(self.qp, solver=solver, eps=eps)
        self.N = N
        self.Ak: Array = a.A + a.B @ a.K_f
        self.plan_x: Array | None = None  # (N+1, n)
        self.plan_u: Array | None = None  # (N, m)

    def candidate(self) -> tuple[Array, Array]:
        """Shifted previous plan (x̄_0 = x̄_1(prev), ū with K_f x̄_N appended); the origin when there is none."""
        if self.plan_x is None or self.plan_u is None:
            return np.zeros(self.n), np.zeros((self.N, self.m))
        us = np.vstack([self.plan_u[1:], (self.a.K_f @ self.plan_x[-1])[None]])
        return self.plan_x[1].copy(), us

    def shift(self, dx: Array) -> None:
        """Re-express the stored plan after a reference change (x_new = x_old + dx)."""
        if self.plan_x is not None:
            self.plan_x = self.plan_x + dx[None]


class _TubeController:
    modified = False

    def __init__(self, design: TubeDesign, solver: str = DEFAULT_SOLVER, eps: float = 1e-9):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.solver_name = solver
        self.eps = eps
        self.x_nominal: Array = np.zeros(design.n_full)
        self._zoh_cache: dict[tuple[float, int], tuple[Array, Array]] = {}
        self._maps: dict[tuple[Any, ...], tuple[Array, Array, Array]] = {}
        self._clear_history()
        self._setup(design)

    def _setup(self, design: TubeDesign) -> None:
        self.design = design
        self.N = N = design.N
        self.reference: Array = design.reference.copy()
        self.blocks = [_Block(a, N, self.modified, self.solver_name, self.eps) for a in design.axes]
        self.n_full = nf = design.n_full
        A6 = scipy.linalg.block_diag(*[a.A for a in design.axes])
        B6 = scipy.linalg.block_diag(*[a.B for a in design.axes])
        self.K: Array = scipy.linalg.block_diag(*[a.K for a in design.axes])  # (3, n_full)
        self.u_lower: Array = design.scenario.u_lower.copy()
        self.u_upper: Array = design.scenario.u_upper.copy()
        # where each block's solution sits in the concatenated z = (z_x, z_y, z_z) (or z_coupled), so that
        # the post-processing is a handful of full-state matrix products for all blocks at once
        nz = [b.qp.C.shape[1] for b in self.blocks]
        self._zoff = np.concatenate([[0], np.cumsum(nz)]).astype(int)
        self._ix0 = np.zeros(nf, dtype=int)  # z[ix0] = x̄_0 (modified controller)
        self._iu = np.zeros((N, 3), dtype=int)  # z[iu] = ū (N, 3)
        for k, b in enumerate(self.blocks):
            off = int(self._zoff[k])
            if self.modified:
                self._ix0[b.sx] = off + np.arange(b.n)
                off += b.n
            for i in range(N):
                self._iu[i, b.su] = off + i * b.m + np.arange(b.m)
        Phi, Gam = prediction_matrices(A6, B6, N)
        self._M: Array = np.hstack([Phi, Gam])  # (x̄_0..x̄_N) = M (x̄_0, ū), eq. (7) stacked
        self._ZA: Array = scipy.linalg.block_diag(*[b.a._ZA for b in self.blocks])  # unit-normal facets of Z
        self._Zb: Array = np.concatenate([b.a._Zb for b in self.blocks])
        sc = design.scenario
        self._kind = sc.axis_model
        self._tau: Array = np.broadcast_to(np.asarray(sc.tau_s, float), (3,)).copy()  # per axis (s)
        self.delay_s: Array = np.broadcast_to(np.asarray(sc.delay_s, float), (3,)).copy()  # per axis (s)
        self._delays = [float(d) for d in self.delay_s]
        self._any_delay = bool(np.any(self.delay_s > 0))
        self._lag = design.n_axis == 3
        self._zoh_cache.clear()
        self._maps.clear()
        # W on (p, v) of every block as one H-representation of the 6-vector residual (unit rows, 1e-9 tolerance)
        WA = np.zeros((0, 6))
        Wb = np.zeros(0)
        for a in design.axes:
            Wp = a.W_pv if a.W_pv is not None else a.W
            An, bn = _hrep(Wp)
            rows = np.zeros((len(bn), 6))
            rows[:, list(a.state_index)] = An
            WA, Wb = np.vstack([WA, rows]), np.concatenate([Wb, bn + 1e-9])
        self._WA: Array = WA
        self._Wb: Array = Wb

    # ----------------------------------------------------------------------------------- time and prediction
    def _clear_history(self) -> None:
        """Forget the command schedule and the lag states (a reset: the vehicle's acceleration is taken as 0)."""
        self._times: list[float] = []  # base times (measurement time + age, s) of the commands sent, in order
        self._uh: Array = np.zeros((SCHEDULE_LEN, 3))  # their commands, the newest first; axis i meets u
        #                                                 delay_s[i] after its base time
        self._sorted = True  # the base times never went backwards (then the schedule is searched by bisection)
        self._a: Array = np.zeros(3)  # lag states at the last measurement time
        self._t_last: float | None = None  # last measurement time (s)
        self._k = 0  # steps since the reset (the clock when t_s is not given)
        self._prev: tuple[Array, float] | None = None  # (predicted full state, its base time) of the last step

    def _schedule(self, t_base: float, u: Array) -> None:
        if self._times and t_base < self._times[-1]:
            self._sorted = False
        self._times.append(t_base)
        if len(self._times) > SCHEDULE_LEN:
            del self._times[0]
        self._uh[1:] = self._uh[:-1]
        self._uh[0] = u

    def _zoh(self, h: float, i: int) -> tuple[Array, Array]:
        """(A, B) of axis i's model over a segment of h seconds (cached)."""
        key = (round(h, 9), i)
        m = self._zoh_cache.get(key)
        if m is None:
            m = axis_model(h, self._kind, float(self._tau[i]))
            if len(self._zoh_cache) < MAX_MAPS:
                self._zoh_cache[key] = m
        return m

    def _at(self, t: float) -> int:
        """How many commands back (0: the newest) the command in effect at base time t is; -1: none yet."""
        times = self._times
        if self._sorted:
            j = bisect_right(times, t + 1e-9) - 1
        else:  # the schedule's order, up to the first later entry
            j = -1
            for k, te in enumerate(times):
                if te > t + 1e-9:
                    break
                j = k
        return len(times) - 1 - j if j >= 0 else -1

    def _segments(self, b0: float, b1: float) -> tuple[tuple[float, float, int], ...]:
        """The zero-order-hold segments of base times [b0, b1], cut at the commands' base times inside it:
        (rounded length, length, command index as in _at) each."""
        times = self._times
        if self._sorted:
            inside = times[bisect_right(times, b0):bisect_left(times, b1)]
        else:
            inside = [te for te in times if b0 < te < b1]
        if not inside:
            return ((round(b1 - b0, 9), b1 - b0, self._at(b0)),) if b1 - b0 > 1e-12 else ()
        cuts = [b0, *inside, b1]
        return tuple((round(b - a, 9), b - a, self._at(a)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)
                     if b - a > 1e-12)

    def _evolve(self, x: Array, windows: Sequence[tuple[float, float] | None]) -> Array:
        """The full state x evolved on axis i over its window of base times (b0, b1) (None: left as it is),
        each segment under the command in effect at its start (exact zero-order hold)."""
        segs = tuple(None if w is None else self._segments(*w) for w in windows)
        key = tuple(None if s is None else tuple((h, j) for h, _, j in s) for s in segs)
        m = self._maps.get(key)
        if m is None:
            m = self._map(segs)
            if len(self._maps) < MAX_MAPS:
                self._maps[key] = m
        Mx, Mu, cols = m
        out = Mx @ x
        if len(cols):
            out += Mu @ self._uh.ravel()[cols]
        return out

    def _map(self, segs: Sequence[tuple[tuple[float, float, int], ...] | None]) -> tuple[Array, Array, Array]:
        """(Mx, Mu, cols): x(b1) = Mx x(b0) + Mu uh.ravel()[cols] for the segments of each axis."""
        n, nf = self.design.n_axis, self.n_full
        Mx = np.eye(nf)
        cols: list[int] = []
        gam: list[Array] = []
        for i, s in enumerate(segs):
            if not s:
                continue
            sl = slice(n * i, n * i + n)
            Phi = np.eye(n)
            parts: list[tuple[int, Array]] = []
            for _, h, j in s:
                Ah, Bh = self._zoh(h, i)
                Phi = Ah @ Phi
                parts = [(c, Ah @ g) for c, g in parts]
                if j >= 0:
                    parts.append((3 * j + i, Bh[:, 0].copy()))
            Mx[sl, sl] = Phi
            for c, g in parts:
                col = np.zeros(nf)
                col[sl] = g
                cols.append(c)
                gam.append(col)
        Mu = np.array(gam).T if gam else np.zeros((nf, 0))
        return Mx, np.ascontiguousarray(Mu), np.array(cols, dtype=int)

    def _full(self, x6: Array, a: Array) -> Array:
        if not self._lag:
            return x6.copy()
        xf = np.empty(9)
        xf[_PV9] = x6
        xf[_A9] = a
        return xf

    def _pv(self, xf: Array) -> Array:
        return xf if not self._lag else xf[..., _PV9]

    def _prepare(self, x6: Array, t_s: float | None, age_s: float) -> tuple[Array, float, Array | None]:
        """(full state when the command takes effect on each axis, its base time, last period's residual)."""
        t = float(t_s) if t_s is not None else self._k * self.design.dt
        age = max(0.0, float(age_s)) if np.isfinite(age_s) else 0.0
        d = self._delays
        if self._lag and self._t_last is not None and t > self._t_last:
            # the lag states at the measurement time: their evolution from the last one (base times shifted back
            # by each axis's delay, so the window is [t_last - delay_i, t - delay_i] in effect time)
            t0 = self._t_last
            win = [(t0 - d[i], t - d[i]) if t > t0 + 1e-12 else None for i in range(3)]
            a_full = np.zeros(9)
            a_full[_A9] = self._a
            self._a = self._evolve(a_full, win)[_A9]
        xf = self._full(x6, self._a)
        if age > 0 or self._any_delay:  # to the time the next command takes effect on axis i: t + age + delay_i
            win = [(t - d[i], (t + age + d[i]) - d[i]) if t + age + d[i] > t + 1e-12 else None for i in range(3)]
            xf = self._evolve(xf, win)
        t_base = t + age
        w = None
        if self._prev is not None:
            xp, tp = self._prev
            if abs(t_base - tp - self.design.dt) <= 0.25 * self.design.dt:
                pred = self._evolve(xp, [(tp, t_base)] * 3) if t_base > tp + 1e-12 else xp
                w = self._pv(xf - pred)
        self._t_last = t
        self._k += 1
        return xf, t_base, w

    def _commit(self, res: StepResult, xf: Array, t_base: float, w: Array | None) -> StepResult:
        """Record the command sent (for the lag states and the prediction) and fill the residual fields."""
        if np.isfinite(xf).all():
            self._schedule(t_base, res.u)
            self._prev = (xf, t_base)
        if w is not None:
            res.residual = w
            res.residual_in_W = bool((self._WA @ w <= self._Wb).all())
        return res

    def set_reference(self, r: Any) -> None:
        """Regulate to reference r (3,) (paper axes about the reference point) from now on. The QPs are rebuilt
        for the shifted constraints; raises ConfigError if they exclude r. States passed to step() must then
        be relative to r."""
        r = np.asarray(r, float).reshape(3)
        new = self.design.with_reference(r)  # raises ConfigError
        dx = np.zeros(self.n_full)
        dx[[0, 3, 6] if self.n_full == 9 else [0, 2, 4]] = self.reference - r
        plans = [(b.plan_x, b.plan_u) for b in self.blocks]
        self._prev = None  # the residual of the period across a reference change is not counted
        self._setup(new)
        for b, (px, pu) in zip(self.blocks, plans, strict=True):
            b.plan_x, b.plan_u = px, pu
            b.shift(dx[b.sx])
        self._on_reference_shift(dx)

    def _on_reference_shift(self, dx: Array) -> None:
        pass

    def _param(self, b: _Block, xb: Array) -> Array:
        raise NotImplementedError

    def _advance(self, b: _Block, xs: Array, us: Array) -> None:
        b.plan_x, b.plan_u = xs, us

    # ------------------------------------------------------------------------------------------------ the step
    def step(self, x: Any, *, t_s: float | None = None, age_s: float = 0.0) -> StepResult:
        """One control step at the measured state x (6,) = (p, v) per axis relative to the reference, measured
        at vehicle time t_s (s; None: regular periods), taking effect age_s seconds after the measurement plus
        the model's delay_s; see the module docstring."""
        x6 = np.asarray(x, dtype=float).reshape(6)
        if not np.isfinite(x6).all():
            return self._step(self._full(x6, self._a), np.inf, None)
        xf, t_eff, w = self._prepare(x6, t_s, age_s)
        return self._step(xf, t_eff, w)

    def _step(self, x: Array, t_eff: float, w: Array | None) -> StepResult:
        return self._commit(self._solve_step(x), x, t_eff, w)

    def _solve_step(self, x: Array) -> StepResult:
        """Solve every block's QP at x (a full state) and post-process: the blocks whose QP has no solution
        (and all blocks when x is not finite) use their fallback candidate, in the same path."""
        finite = bool(np.isfinite(x).all())
        sols: list[Solution | None] = [b.solver.solve(self._param(b, x[b.sx])) for b in self.blocks] if finite \
            else [None] * len(self.blocks)
        zs: list[Array] = []
        cands: list[tuple[int, Array]] = []
        reasons: list[str] = []
        status = StepStatus.OPTIMAL
        t_solve, iters = 0.0, 0
        for k, (b, sol) in enumerate(zip(self.blocks, sols, strict=True)):
            if sol is not None:
                t_solve += sol.solve_time_s
                iters += sol.iterations
                if sol.z is not None:
                    zs.append(sol.z)
                    continue
            st = sol.status if sol is not None else StepStatus.FALLBACK
            status = _worse(status, st)
            reasons.append(f"{b.a.name}: {st if sol is not None else 'non-finite state'}")
            xb0, ub = b.candidate()
            zs.append(np.concatenate([xb0, ub.ravel()]) if self.modified else ub.ravel())
            cands.append((k, xb0))
        z = np.concatenate(zs) if len(zs) > 1 else zs[0]
        xb0 = z[self._ix0] if self.modified else self.x_nominal.copy()
        if not self.modified:
            for k, c in cands:
                xb0[self.blocks[k].sx] = c
        ub = z[self._iu]
        xs = (self._M @ np.concatenate([xb0, ub.ravel()])).reshape(self.N + 1, self.n_full)
        if finite:
            e = x - xb0
            u = ub[0] + self.K @ e
            ze = self._ZA @ e
            margin = float((ze - self._Zb).max())
            gauge = max(0.0, float((ze / self._Zb).max()))
        else:
            u = ub[0].copy()
            margin = gauge = np.inf
        for b in self.blocks:
            self._advance(b, xs[:, b.sx], ub[:, b.su])
        uc = np.minimum(np.maximum(u, self.u_lower), self.u_upper)
        return StepResult(u=uc, u_bar=ub[0].copy(), x_bar=self._pv(xb0), x_bar_traj=self._pv(xs), u_bar_traj=ub,
                          status=status, solve_time_s=t_solve, tube_distance=margin, in_tube=margin <= IN_TUBE_TOL,
                          iterations=iters, fallback="; ".join(reasons), z_gauge=gauge, x_bar_full=xb0)


_SEVERITY = {StepStatus.OPTIMAL: 0, StepStatus.FALLBACK: 1, StepStatus.FAILED: 2, StepStatus.INFEASIBLE: 3}


def _worse(a: StepStatus, b: StepStatus) -> StepStatus:
    """The step's status over its blocks: infeasible, else failed, else fallback, else optimal."""
    return a if _SEVERITY[a] >= _SEVERITY[b] else b


class TubeMPC(_TubeController):
    """Controller 1 (paper 4.1): P_N(x̄[k]) along the nominal trajectory x̄[k+1] = A x̄[k] + B ū_0 (eq. 7),
    started at x̄[0] = x0; u = ū_0 + K(x - x̄[k]). The nominal problems do not depend on x (they could be
    precomputed); they are solved online here, warm-started.

    Start (reset): x̄[0] = x0 when x0 is in X̄_N (feasible for P_N). Otherwise, when x0 is in X_N = X̄_N ⊕ Z,
    x̄[0] is the optimal x̄_0 of the modified problem P̌_N(x0): then x0 ∈ x̄[0] ⊕ Z and P_N(x̄[0]) is feasible,
    so the tube guarantees hold from the first step. Outside X_N, x̄[0] = x0 and the first step falls back."""

    modified = False

    def __init__(self, design: TubeDesign, x0: Any, solver: str = DEFAULT_SOLVER, eps: float = 1e-9):
        super().__init__(design, solver=solver, eps=eps)
        self.reset(x0)

    def reset(self, x0: Any) -> None:
        """Restart the nominal trajectory at the measured state x0 (6,) relative to the reference (see class)."""
        x0 = np.asarray(x0, float).reshape(6)
        if not np.all(np.isfinite(x0)):
            raise ValueError("x0 must be 6 finite numbers (p_x, v_x, p_y, v_y, p_z, v_z) relative to the reference")
        self._clear_history()
        self._anchor(self._full(x0, self._a))
        # the first step anchors x̄[0] again at the state it solves for (the measurement predicted to the time
        # its command takes effect, with the lag states): the tube then holds from that step on
        self._anchor_pending = True

    def _anchor(self, x0: Array) -> None:
        self.x_nominal = x0.copy()  # x̄[k], full state
        for b in self.blocks:
            b.plan_x = b.plan_u = None
        if not self._nominal_feasible(x0) and self.design.contains_initial_state(x0):
            m = ModifiedTubeMPC(self.design, solver=self.solver_name, eps=self.eps)
            r = m._solve_step(x0)
            if r.status == StepStatus.OPTIMAL and r.x_bar_full is not None:
                self.x_nominal = r.x_bar_full.copy()

    def _step(self, x: Array, t_eff: float, w: Array | None) -> StepResult:
        if self._anchor_pending:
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

                qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, _hrep(a.X_bar), _hrep(a.U_bar), _hrep(a.X_f), self.N)
                r = linprog(np.zeros(qp.C.shape[1]), A_ub=qp.C, b_ub=qp.d + qp.E @ xa,
                            bounds=[(None, None)] * qp.C.shape[1], method="highs")
                if r.status != 0 or not a.X_bar.contains(xa, tol=1e-9):
                    return False
        return True

    def _param(self, b: _Block, xb: Array) -> Array:
        return self.x_nominal[b.sx]

    def _advance(self, b: _Block, xs: Array, us: Array) -> None:
        b.plan_x, b.plan_u = xs, us
        self.x_nominal[b.sx] = xs[1]

    def _on_reference_shift(self, dx: Array) -> None:
        self.x_nominal = self.x_nominal + dx


class ModifiedTubeMPC(_TubeController):
    """Controller 2 (paper 4.2): P̌_N(x[k]) with x̄_0 a decision variable and x[k] ∈ x̄_0 ⊕ Z;
    u = ū_0^0 + K(x - x̄_0^0). Feasible exactly on X_N = X̄_N ⊕ Z (design.contains_initial_state)."""

    modified = True

    def _param(self, b: _Block, xb: Array) -> Array:
        return xb
