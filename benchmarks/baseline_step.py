# ruff: noqa  (a frozen copy: kept as it was)
"""A frozen copy of the controller step path as it was before the fast step (TubeMPC, ModifiedTubeMPC, their
QPSolver), kept as the baseline of benchmarks/bench_honest_step.py so that its ratio compares against the same
code in the same run. Not used by the package; do not change it (it is the reference point)."""

from __future__ import annotations

import time
import warnings
from collections import deque
from dataclasses import dataclass

import numpy as np

from offboard.control.design import AxisDesign, TubeDesign, _hrep
from offboard.control.model import axis_model
from offboard.control.qp import ParametricQP, build_qp, prediction_matrices

INF = 1e20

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


IN_TUBE_TOL = 1e-7  # m (or m/s): tube_distance below this counts as inside x̄ ⊕ Z


@dataclass
class StepResult:
    """One control step. Arrays are in paper axes relative to the reference."""

    u: np.ndarray  # (3,) command (m/s^2), always finite and inside U
    u_bar: np.ndarray  # (3,) nominal input ū_0
    x_bar: np.ndarray  # (6,) nominal state x̄_0 of u = ū_0 + K(x - x̄_0)
    x_bar_traj: np.ndarray  # (N+1, 6) predicted nominal trajectory x̄_0..x̄_N
    u_bar_traj: np.ndarray  # (N, 3) nominal input sequence ū_0..ū_{N-1}
    status: str  # "optimal" | "infeasible" | "failed" | "fallback"
    solve_time_s: float  # time in the QP solver(s), all axes
    tube_distance: float  # max facet margin of x - x̄_0 to Z (<= 0 inside the tube x̄_0 ⊕ Z)
    in_tube: bool
    iterations: int = 0  # solver iterations, summed over axes
    saturated: bool = False  # u had to be clipped into U (only possible outside the tube or in fallback)
    fallback: str = ""  # "" or why the fallback command was used, per block
    residual: np.ndarray | None = None  # (6,) last period's one-step residual w in (p, v) per axis (None: no
    #                                     regular previous period: first step, reset, reference change, stale)
    residual_in_W: bool | None = None  # residual inside W (None when residual is None)
    z_gauge: float = 0.0  # min lambda with x - x̄_0 in lambda Z (<= 1 inside the tube); inf for a non-finite x
    x_full: np.ndarray | None = None  # the full (predicted) state the controller solved for, (n_full,)
    x_bar_full: np.ndarray | None = None  # x̄_0 as a full state

    @property
    def u_tube(self) -> np.ndarray:
        """The tube feedback part K(x - x̄_0) = u - ū_0 (before clipping)."""
        return self.u - self.u_bar


class _Block:
    """One QP block (an axis, or the coupled 6-D model) with its solver and last plan."""

    def __init__(self, a: AxisDesign, N: int, modified: bool, solver: str, eps: float):
        self.a = a
        # the blocks are contiguous in the 6-vector and in u: slices index fastest
        fi = a.full_index or a.state_index
        self.sx = slice(fi[0], fi[-1] + 1)
        self.su = slice(a.input_index[0], a.input_index[-1] + 1)
        assert list(range(9))[self.sx] == list(fi) and list(range(3))[self.su] == list(a.input_index)
        self.n, self.m = a.B.shape
        self.qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, _hrep(a.X_bar), _hrep(a.U_bar), _hrep(a.X_f), N,
                           Z=_hrep(a.Z) if modified else None)
        self.solver = QPSolver(self.qp, solver=solver, eps=eps)
        self.N = N
        self.Ak = a.A + a.B @ a.K_f
        self.ul = a.U.A, a.U.b
        self.u_lo = -np.asarray([a.U.support(-e) for e in np.eye(self.m)])
        self.u_hi = np.asarray([a.U.support(e) for e in np.eye(self.m)])
        self.plan_x = None  # (N+1, n)
        self.plan_u = None  # (N, m)
        Phi, Gam = prediction_matrices(a.A, a.B, N)
        self._M = np.hstack([Phi, Gam])  # (x̄_0..x̄_N) = M (x̄_0, ū) (eq. 7 stacked)
        self.K_axis = a.K
        self.ZA, self.Zb = a._ZA, a._Zb

    def trajectory(self, xb0: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """x̄_0..x̄_N (N+1, n) of eq. (7) from x̄_0 and ū (N, m)."""
        return (self._M @ np.concatenate([xb0, ub.ravel()])).reshape(self.N + 1, self.n)

    def candidate(self) -> tuple[np.ndarray, np.ndarray]:
        """Shifted previous plan (x̄ traj, ū) with K_f appended; the origin when there is none."""
        if self.plan_x is None:
            return np.zeros((self.N + 1, self.n)), np.zeros((self.N, self.m))
        xs = np.vstack([self.plan_x[1:], (self.Ak @ self.plan_x[-1])[None]])
        us = np.vstack([self.plan_u[1:], (self.a.K_f @ self.plan_x[-1])[None]])
        return xs, us

    def shift(self, dx: np.ndarray) -> None:
        """Re-express the stored plan after a reference change (x_new = x_old + dx)."""
        if self.plan_x is not None:
            self.plan_x = self.plan_x + dx[None]


class _Layout:
    """Where each block's solution sits in the concatenated solution vector z = (z_x, z_y, z_z) (or z_coupled),
    so that the step's post-processing is a handful of 6-D matrix products for all blocks at once."""

    def __init__(self, blocks: list[_Block], N: int, modified: bool, A6, B6, K6):
        import scipy.linalg

        nz = [b.qp.C.shape[1] for b in blocks]
        zoff = np.concatenate([[0], np.cumsum(nz)])
        self.ix0 = np.zeros(A6.shape[0], dtype=int)  # z[ix0] = x̄_0 (n_full,) (modified controller)
        self.iu = np.zeros((N, 3), dtype=int)  # z[iu] = ū (N, 3)
        for k, b in enumerate(blocks):
            off = zoff[k]
            if modified:
                self.ix0[b.sx] = off + np.arange(b.n)
                off += b.n
            for i in range(N):
                self.iu[i, b.su] = off + i * b.m + np.arange(b.m)
        Phi, Gam = prediction_matrices(A6, B6, N)
        self.M = np.hstack([Phi, Gam])  # (x̄_0..x̄_N) = M (x̄_0, ū), eq. (7) stacked
        self.K = K6
        self.ZA = scipy.linalg.block_diag(*[b.ZA for b in blocks])  # unit-normal facets of Z (block diagonal)
        self.Zb = np.concatenate([b.Zb for b in blocks])


class _TubeController:
    modified = False

    def __init__(self, design: TubeDesign, solver: str = DEFAULT_SOLVER, eps: float = 1e-9):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.solver_name = solver
        self.eps = eps
        self._setup(design)

    def _setup(self, design: TubeDesign) -> None:
        self.design = design
        self.N = design.N
        self.reference = design.reference.copy()
        self.blocks = [_Block(a, design.N, self.modified, self.solver_name, self.eps) for a in design.axes]
        import scipy.linalg

        self.n_full = design.n_full
        A6 = scipy.linalg.block_diag(*[a.A for a in design.axes])
        B6 = scipy.linalg.block_diag(*[a.B for a in design.axes])
        self.K = scipy.linalg.block_diag(*[a.K for a in design.axes])  # (3, n_full)
        self.u_lower = design.scenario.u_lower.copy()
        self.u_upper = design.scenario.u_upper.copy()
        self._layout = _Layout(self.blocks, design.N, self.modified, A6, B6, self.K)
        self.vectorized = True  # post-process all blocks at once when all are optimal (False: per block)
        sc = design.scenario
        self._kind = sc.axis_model
        self._tau = np.broadcast_to(np.asarray(sc.tau_s, float), (3,)).copy()  # per axis (s)
        self.delay_s = np.broadcast_to(np.asarray(sc.delay_s, float), (3,)).copy()  # per axis (s)
        self._any_delay = bool(np.any(self.delay_s > 0))
        self._lag = design.n_axis == 3
        self._zoh_cache: dict = {}
        # W on (p, v) of every block as one H-representation of the 6-vector residual (unit rows, 1e-9 tolerance)
        WA = np.zeros((0, 6))
        Wb = np.zeros(0)
        for a in design.axes:
            Wp = a.W_pv if a.W_pv is not None else a.W
            An, bn = _hrep(Wp)
            rows = np.zeros((len(bn), 6))
            rows[:, list(a.state_index)] = An
            WA, Wb = np.vstack([WA, rows]), np.concatenate([Wb, bn + 1e-9])
        self._WA, self._Wb = WA, Wb
        if not hasattr(self, "_t_last"):
            self._clear_history()

    # ----------------------------------------------------------------------------------- time and prediction
    def _clear_history(self) -> None:
        """Forget the command schedule and the lag states (a reset: the vehicle's acceleration is taken as 0)."""
        self._sched: deque = deque(maxlen=64)  # (measurement time + age [s], u (3,)); axis i meets u delay_s[i] later
        self._a = np.zeros(3)  # lag states at the last measurement time
        self._t_last = None  # last measurement time (s)
        self._k = 0  # steps since the reset (the clock when t_s is not given)
        self._prev = None  # (predicted full state, its base time) of the last step, for the residual

    def _zoh(self, h: float, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of axis i's model over a segment of h seconds (cached)."""
        key = (round(h, 9), i)
        m = self._zoh_cache.get(key)
        if m is None:
            n = self.design.n_axis
            m = axis_model(h, self._kind, float(self._tau[i])) if h > 0 else (np.eye(n), np.zeros((n, 1)))
            if len(self._zoh_cache) < 512:
                self._zoh_cache[key] = m
        return m

    def _zoh_full(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of the full model (all axes) over h seconds (cached)."""
        key = ("full", round(h, 9))
        m = self._zoh_cache.get(key)
        if m is None:
            import scipy.linalg

            parts = [self._zoh(h, i) for i in range(3)]
            m = (scipy.linalg.block_diag(*[p[0] for p in parts]), scipy.linalg.block_diag(*[p[1] for p in parts]))
            if len(self._zoh_cache) < 512:
                self._zoh_cache[key] = m
        return m

    def _evolve(self, xf: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """The full state from base time t0 to t1 (>= t0) under the scheduled commands: axis i from t0 + delay_i
        to t1 + delay_i, each command acting from its base time + delay_i (exact zero-order hold segments)."""
        if t1 <= t0 + 1e-12:
            return xf
        n = self.design.n_axis
        times = [te for te, _ in self._sched if t0 < te < t1]
        if not times:  # one segment (the regular period): the full block matrices at once
            Af, Bf = self._zoh_full(t1 - t0)
            return Af @ xf + Bf @ self._u_at(t0)
        out = xf.copy()
        for i in range(3):
            sl = slice(n * i, n * i + n)
            out[sl] = self._evolve_axis(out[sl], i, t0, t1, times)
        return out

    def _evolve_axis(self, xi: np.ndarray, i: int, b0: float, b1: float, times: list) -> np.ndarray:
        """Axis i's state over base times [b0, b1], cut at the schedule's base times `times` inside it."""
        cuts = [b0, *times, b1]
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b - a <= 1e-12:
                continue
            Ah, Bh = self._zoh(b - a, i)
            xi = Ah @ xi + Bh[:, 0] * self._u_at(a)[i]
        return xi

    def _u_at(self, t: float) -> np.ndarray:
        """The command in effect at base time t (0 before the first)."""
        u = np.zeros(3)
        for te, uj in self._sched:
            if te <= t + 1e-9:
                u = uj
            else:
                break
        return u

    def _full(self, x6: np.ndarray, a: np.ndarray) -> np.ndarray:
        if not self._lag:
            return x6.copy()
        xf = np.empty(9)
        xf[[0, 1, 3, 4, 6, 7]] = x6
        xf[[2, 5, 8]] = a
        return xf

    def _pv(self, xf: np.ndarray) -> np.ndarray:
        return xf if not self._lag else xf[..., [0, 1, 3, 4, 6, 7]]

    def _prepare(self, x6: np.ndarray, t_s, age_s: float) -> tuple[np.ndarray, float, np.ndarray | None]:
        """(full state when the command takes effect on each axis, its base time, last period's residual)."""
        t = float(t_s) if t_s is not None else self._k * self.design.dt
        age = max(0.0, float(age_s)) if np.isfinite(age_s) else 0.0
        if self._lag and self._t_last is not None and t > self._t_last:
            # the lag states at the measurement time: their evolution from the last one (base times shifted back
            # by each axis's delay, so the window is [t_last - delay_i, t - delay_i] in effect time)
            a_full = self._full(np.zeros(6), self._a)
            self._a = self._evolve_effect(a_full, self._t_last, t)[[2, 5, 8]]
        xf = self._full(x6, self._a)
        if age > 0 or self._any_delay:
            xf = self._evolve_effect(xf, t, t + age, lead=True)
        t_base = t + age
        w = None
        if self._prev is not None:
            xp, tp = self._prev
            if abs(t_base - tp - self.design.dt) <= 0.25 * self.design.dt:
                w = self._pv(xf - self._evolve(xp, tp, t_base))
        self._t_last = t
        self._k += 1
        return xf, t_base, w

    def _evolve_effect(self, xf: np.ndarray, t0: float, t1: float, lead: bool = False) -> np.ndarray:
        """Evolve a measured state from measurement time t0: lead=False to measurement time t1 (the commands in
        effect on axis i over [t0, t1] were sent delay_i earlier); lead=True to t1 + delay_i (the time the next
        command takes effect on axis i)."""
        n = self.design.n_axis
        out = xf.copy()
        for i in range(3):
            d = float(self.delay_s[i])
            e0, e1 = t0, (t1 + d if lead else t1)  # effect times
            if e1 <= e0 + 1e-12:
                continue
            b0, b1 = e0 - d, e1 - d  # the same window in base times
            times = [te for te, _ in self._sched if b0 < te < b1]
            sl = slice(n * i, n * i + n)
            out[sl] = self._evolve_axis(out[sl], i, b0, b1, times)
        return out

    def _commit(self, res: "StepResult", xf: np.ndarray, t_base: float, w) -> "StepResult":
        """Record the command sent (for the lag states and the prediction) and fill the residual fields."""
        if np.all(np.isfinite(xf)):
            self._sched.append((t_base, res.u.copy()))
            self._prev = (xf, t_base)
        if w is not None:
            res.residual = w
            res.residual_in_W = bool(np.all(self._WA @ w <= self._Wb))
        return res

    def set_reference(self, r) -> None:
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
        for b, (px, pu) in zip(self.blocks, plans):
            b.plan_x, b.plan_u = px, pu
            b.shift(dx[b.sx])
        self._on_reference_shift(dx)

    def _on_reference_shift(self, dx: np.ndarray) -> None:
        pass

    def _param(self, b: _Block, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _advance(self, b: _Block, xs: np.ndarray, us: np.ndarray) -> None:
        b.plan_x, b.plan_u = xs, us

    def _fast_step(self, x: np.ndarray, sols) -> StepResult:
        """The step's result when every block solved to optimality (vectorized over the blocks)."""
        st = self._layout
        z = np.concatenate([sol.z for sol in sols]) if len(sols) > 1 else sols[0].z
        xb0 = z[st.ix0] if self.modified else self.x_nominal.copy()
        ub = z[st.iu]
        xs = (st.M @ np.concatenate([xb0, ub.ravel()])).reshape(self.N + 1, self.n_full)
        e = x - xb0
        u = ub[0] + st.K @ e
        ze = st.ZA @ e
        margin = float((ze - st.Zb).max())
        for b in self.blocks:
            self._advance(b, xs[:, b.sx], ub[:, b.su])
        uc = np.minimum(np.maximum(u, self.u_lower), self.u_upper)
        return StepResult(u=uc, u_bar=ub[0].copy(), x_bar=self._pv(xb0), x_bar_traj=self._pv(xs), u_bar_traj=ub,
                          status="optimal", solve_time_s=sum(sol.solve_time_s for sol in sols), tube_distance=margin,
                          in_tube=margin <= IN_TUBE_TOL, iterations=sum(sol.iterations for sol in sols),
                          saturated=bool((np.abs(uc - u) > 1e-12).any()),
                          z_gauge=float(max(0.0, (ze / st.Zb).max())), x_full=x, x_bar_full=xb0)

    def step(self, x, *, t_s: float | None = None, age_s: float = 0.0) -> StepResult:
        """One control step at the measured state x (6,) = (p, v) per axis relative to the reference, measured
        at vehicle time t_s (s; None: regular periods), taking effect age_s seconds after the measurement plus
        the model's delay_s; see the module docstring."""
        x6 = np.asarray(x, dtype=float).reshape(6)
        if not np.isfinite(x6).all():
            return self._step(self._full(x6, self._a), np.inf, None)
        xf, t_eff, w = self._prepare(x6, t_s, age_s)
        return self._step(xf, t_eff, w)

    def _step(self, x: np.ndarray, t_eff: float, w) -> StepResult:
        res = self._solve_step(x)
        return self._commit(res, x, t_eff, w)

    def _solve_step(self, x: np.ndarray) -> StepResult:
        finite = bool(np.isfinite(x).all())
        sols = params = None
        if finite:
            params = [self._param(b, x[b.sx]) for b in self.blocks]
            sols = [b.solver.solve(p) for b, p in zip(self.blocks, params)]
            if self.vectorized and all(sol.status == "optimal" for sol in sols):
                return self._fast_step(x, sols)
        N = self.N
        u = np.zeros(3)
        u_bar = np.zeros(3)
        x_bar = np.zeros(self.n_full)
        x_traj = np.zeros((N + 1, self.n_full))
        u_traj = np.zeros((N, 3))
        statuses = []
        reasons = []
        t_solve = 0.0
        iters = 0
        margin = -np.inf
        gauge = 0.0
        for k, b in enumerate(self.blocks):
            xb = x[b.sx]
            if finite:
                p, sol = params[k], sols[k]
                t_solve += sol.solve_time_s
                iters += sol.iterations
                status = sol.status
            else:
                status = "fallback"
            if status == "optimal":
                xb0, ub = b.qp.split(sol.z, p)
                xs = b.trajectory(xb0, ub)
            else:
                xs, ub = b.candidate()
                xb0 = xs[0]
                reasons.append(f"{b.a.name}: {status if finite else 'non-finite state'}")
            statuses.append(status)
            ub0 = ub[0]
            if finite:
                z = xb - xb0
                ucmd = ub0 + b.K_axis @ z
                zz = b.ZA @ z
                margin = max(margin, float((zz - b.Zb).max()))
                gauge = max(gauge, float((zz / b.Zb).max()))
            else:
                ucmd = ub0.copy()
                margin = gauge = np.inf
            u[b.su] = ucmd
            u_bar[b.su] = ub0
            x_bar[b.sx] = xb0
            x_traj[:, b.sx] = xs
            u_traj[:, b.su] = ub
            self._advance(b, xs, ub)
        uc = np.minimum(np.maximum(u, self.u_lower), self.u_upper)
        saturated = bool((np.abs(uc - u) > 1e-12).any())
        if "infeasible" in statuses:
            status = "infeasible"
        elif "failed" in statuses:
            status = "failed"
        elif "fallback" in statuses:
            status = "fallback"
        else:
            status = "optimal"
        return StepResult(u=uc, u_bar=u_bar, x_bar=self._pv(x_bar), x_bar_traj=self._pv(x_traj), u_bar_traj=u_traj,
                          status=status, solve_time_s=t_solve, tube_distance=float(margin),
                          in_tube=bool(margin <= IN_TUBE_TOL), iterations=iters, saturated=saturated,
                          fallback="; ".join(reasons), z_gauge=float(gauge), x_full=x, x_bar_full=x_bar)


class TubeMPC(_TubeController):
    """Controller 1 (paper 4.1): P_N(x̄[k]) along the nominal trajectory x̄[k+1] = A x̄[k] + B ū_0 (eq. 7),
    started at x̄[0] = x0; u = ū_0 + K(x - x̄[k]). The nominal problems do not depend on x (they could be
    precomputed); they are solved online here, warm-started.

    Start (reset): x̄[0] = x0 when x0 is in X̄_N (feasible for P_N). Otherwise, when x0 is in X_N = X̄_N ⊕ Z,
    x̄[0] is the optimal x̄_0 of the modified problem P̌_N(x0): then x0 ∈ x̄[0] ⊕ Z and P_N(x̄[0]) is feasible,
    so the tube guarantees hold from the first step. Outside X_N, x̄[0] = x0 and the first step falls back."""

    modified = False

    def __init__(self, design: TubeDesign, x0, solver: str = DEFAULT_SOLVER, eps: float = 1e-9):
        super().__init__(design, solver=solver, eps=eps)
        self.reset(x0)

    def reset(self, x0) -> None:
        """Restart the nominal trajectory at the measured state x0 (6,) relative to the reference (see class)."""
        x0 = np.asarray(x0, float).reshape(6)
        if not np.all(np.isfinite(x0)):
            raise ValueError("x0 must be 6 finite numbers (p_x, v_x, p_y, v_y, p_z, v_z) relative to the reference")
        self._clear_history()
        self._anchor(self._full(x0, self._a))
        # the first step anchors x̄[0] again at the state it solves for (the measurement predicted to the time
        # its command takes effect, with the lag states): the tube then holds from that step on
        self._anchor_pending = True

    def _anchor(self, x0: np.ndarray) -> None:
        self.x_nominal = x0.copy()  # x̄[k], full state
        for b in self.blocks:
            b.plan_x = b.plan_u = None
        if not self._nominal_feasible(x0) and self.design.contains_initial_state(x0):
            m = ModifiedTubeMPC(self.design, solver=self.solver_name, eps=self.eps)
            r = m._solve_step(x0)
            if r.status == "optimal":
                self.x_nominal = r.x_bar_full.copy()

    def _step(self, x: np.ndarray, t_eff: float, w) -> StepResult:
        if getattr(self, "_anchor_pending", False):
            self._anchor_pending = False
            if np.all(np.isfinite(x)) and not np.allclose(x, self.x_nominal, atol=0, rtol=0):
                self._anchor(x)
        return super()._step(x, t_eff, w)

    def _nominal_feasible(self, x: np.ndarray) -> bool:
        """x̄ in X̄_N (per axis), i.e. P_N(x̄) feasible; x̄ a full state or (p, v) 6-vector (the lag states 0)."""
        x = self.design.full_state(x)
        for a in self.design.axes:
            xa = x[list(a.full_index)]
            if a.X_N is not None:
                if not a.X_N.contains(xa, tol=1e-9):
                    return False
            else:  # coupled: an LP on P_N's constraints
                from scipy.optimize import linprog

                qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, _hrep(a.X_bar), _hrep(a.U_bar), _hrep(a.X_f), self.N)
                r = linprog(np.zeros(qp.C.shape[1]), A_ub=qp.C, b_ub=qp.d + qp.E @ xa,
                            bounds=[(None, None)] * qp.C.shape[1], method="highs")
                if r.status != 0 or not a.X_bar.contains(xa, tol=1e-9):
                    return False
        return True

    def _param(self, b: _Block, xb: np.ndarray) -> np.ndarray:
        return self.x_nominal[b.sx]

    def _advance(self, b: _Block, xs: np.ndarray, us: np.ndarray) -> None:
        b.plan_x, b.plan_u = xs, us
        self.x_nominal[b.sx] = xs[1]

    def _on_reference_shift(self, dx: np.ndarray) -> None:
        self.x_nominal = self.x_nominal + dx


class ModifiedTubeMPC(_TubeController):
    """Controller 2 (paper 4.2): P̌_N(x[k]) with x̄_0 a decision variable and x[k] ∈ x̄_0 ⊕ Z;
    u = ū_0^0 + K(x - x̄_0^0). Feasible exactly on X_N = X̄_N ⊕ Z (design.contains_initial_state)."""

    modified = True

    def _param(self, b: _Block, xb: np.ndarray) -> np.ndarray:
        return xb
