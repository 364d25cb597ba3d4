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

import math
import time
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg  # type: ignore[import-not-found, import-untyped, unused-ignore]

from offboard.control.design import AxisDesign, TubeDesign
from offboard.control.model import axis_model
from offboard.control.qp import (
    CHECK_TOL,
    DEFAULT_SOLVER,
    SOLVERS,
    AffineMap,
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
MAX_MAPS = 512  # prediction maps (and ZOH segments) cached per model (shared by the controllers of a process)
_PV9 = np.array([0, 1, 3, 4, 6, 7])  # the (p, v) entries of a lag model's full state (n_full = 9)
_A9 = np.array([2, 5, 8])  # its lag states a
_ONE = np.ones(1)
MAX_SHARED = 32  # models whose prediction maps are shared by the controllers of a process
_SHARED: dict[tuple[Any, ...], tuple[dict[tuple[float, int], tuple[Array, Array]],
                                     dict[tuple[Any, ...], tuple[Array, Array]]]] = {}


class _Layout:
    """Where a step's arrays are in its post-processing outputs (see _TubeController._post_setup): the eager
    one (u, ū_0, x̄_0 in (p, v), x̄_0 and x̄_1 full) and the one computed when read (the trajectories)."""

    __slots__ = ("N", "nf", "xs", "pv", "ub", "u", "x0", "x1", "pv0", "ub0")

    def __init__(self, N: int, nf: int, lag: bool):
        self.N, self.nf = N, nf
        self.u, self.ub0, self.pv0 = slice(0, 3), slice(3, 6), slice(6, 12)
        self.x0, self.x1 = slice(12, 12 + nf), slice(12 + nf, 12 + 2 * nf)
        self.xs = slice(0, (N + 1) * nf)
        r = (N + 1) * nf
        self.pv = slice(r, r + (N + 1) * 6) if lag else self.xs
        r += (N + 1) * 6 if lag else 0
        self.ub = slice(r, r + 3 * N)


class StepResult:
    """One control step. Arrays are in paper axes relative to the reference.

    u (3,): the command (m/s^2), always finite and inside U; status: "optimal" | "infeasible" | "failed" |
    "fallback"; solve_time_s: time in the QP solver(s), all axes; tube_distance: max facet margin of x - x̄_0
    to Z (<= 0 inside the tube x̄_0 ⊕ Z); in_tube; iterations: solver iterations, summed over axes (0 when the
    last active sets were reused); fallback: "" or why the fallback command was used, per block; residual (6,):
    last period's one-step residual w in (p, v) per axis (None: no regular previous period: first step, reset,
    reference change, stale); residual_in_W: the residual inside W (None when residual is None); z_gauge: min
    lambda with x - x̄_0 in lambda Z (<= 1 inside the tube), inf for a non-finite x. The nominal arrays u_bar
    (3,) = ū_0, x_bar (6,) = x̄_0 of u = ū_0 + K(x - x̄_0), x_bar_traj (N+1, 6) = x̄_0..x̄_N, u_bar_traj (N, 3)
    = ū_0..ū_{N-1} and x_bar_full (n_full,) = x̄_0 with the lag states are views of the step's output, made
    when read."""

    __slots__ = ("u", "status", "solve_time_s", "tube_distance", "in_tube", "iterations", "fallback", "residual",
                 "residual_in_W", "z_gauge", "_out", "_lay", "_lazy", "_v", "_traj")

    def __init__(self, u: Array, status: StepStatus, solve_time_s: float, tube_distance: float, in_tube: bool,
                 iterations: int, fallback: str, z_gauge: float, out: Array, layout: _Layout, lazy: Array,
                 v: Array):
        self.u = u
        self.status = status
        self.solve_time_s = solve_time_s
        self.tube_distance = tube_distance
        self.in_tube = in_tube
        self.iterations = iterations
        self.fallback = fallback
        self.residual: Array | None = None
        self.residual_in_W: bool | None = None
        self.z_gauge = z_gauge
        self._out = out
        self._lay = layout
        self._lazy = lazy  # the trajectories are lazy @ v
        self._v = v
        self._traj: Array | None = None

    def _trajectories(self) -> Array:
        t = self._traj
        if t is None:
            t = self._traj = self._lazy @ self._v
        return t

    @property
    def u_bar(self) -> Array:
        return self._out[self._lay.ub0]

    @property
    def x_bar(self) -> Array:
        return self._out[self._lay.pv0]

    @property
    def x_bar_traj(self) -> Array:
        return self._trajectories()[self._lay.pv].reshape(self._lay.N + 1, 6)

    @property
    def u_bar_traj(self) -> Array:
        return self._trajectories()[self._lay.ub].reshape(self._lay.N, 3)

    @property
    def x_bar_full(self) -> Array:
        return self._out[self._lay.x0]

    def __repr__(self) -> str:
        return (f"StepResult(u={self.u!r}, status={self.status!r}, tube_distance={self.tube_distance!r}, "
                f"in_tube={self.in_tube!r}, z_gauge={self.z_gauge!r}, iterations={self.iterations!r}, "
                f"fallback={self.fallback!r}, residual={self.residual!r}, residual_in_W={self.residual_in_W!r})")


class _Block:
    """One QP block (an axis, or the coupled 6-D model) with its solver."""

    def __init__(self, a: AxisDesign, N: int, modified: bool, solver: str, eps: float):
        self.a = a
        # the blocks are contiguous in the full state and in u, in order: slices index fastest
        fi = a.full_index or a.state_index
        self.sx = slice(fi[0], fi[-1] + 1)
        self.su = slice(a.input_index[0], a.input_index[-1] + 1)
        assert list(range(9))[self.sx] == list(fi) and list(range(3))[self.su] == list(a.input_index)
        self.n, self.m = a.B.shape
        self.qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, a.X_bar.hrep(), a.U_bar.hrep(), a.X_f.hrep(), N,
                           Z=a.Z.hrep() if modified else None)
        self.solver: QPBackend = make_solver(self.qp, solver=solver, eps=eps)
        self.N = N
        self.nz = self.qp.C.shape[1]


class _Batch:
    """The step when every block's last active set still holds: the blocks' active-set maps (z, checks) =
    M p + c composed with the post-processing, one product Q v with v = (x, 1) (ModifiedTubeMPC, p = x) or
    (x, 1, x̄_0) (TubeMPC, p = x̄_0): it holds the checks (all >= -CHECK_TOL: the maps hold) and
    out = P (x, 1, [x̄_0,] z) of the post-processing; Ql v is the lazy part Pl (x, 1, [x̄_0,] z). Each map's
    product with its block's columns of (P; Pl) is kept with the map, so a batch is assembled from parts."""

    def __init__(self, ctrl: _TubeController, maps: list[AffineMap]):
        blocks, nf, P = ctrl.blocks, ctrl.n_full, ctrl._Pall
        nzt = sum(b.nz for b in blocks)
        nck = sum(len(m.c) - m.nz for m in maps)
        ncol = nf + 1 if ctrl.modified else 2 * nf + 1
        top = np.zeros((nck, ncol))
        post = np.zeros((P.shape[0], ncol))
        post[:, :nf + 1] = P[:, :nf + 1]
        if not ctrl.modified:
            post[:, nf + 1:] = P[:, nf + 1:2 * nf + 1]
        zc = P.shape[1] - nzt  # where z starts in P's columns
        pc = 0 if ctrl.modified else nf + 1  # where p starts in v
        rc = 0
        for b, m in zip(blocks, maps, strict=True):
            comp = m.cache.get("post")
            if comp is None:
                Pb = P[:, zc:zc + b.nz]
                comp = m.cache["post"] = (Pb @ m.M[:m.nz], Pb @ m.c[:m.nz])
            sl = slice(pc + b.sx.start, pc + b.sx.stop)
            post[:, sl] += comp[0]
            post[:, nf] += comp[1]
            k = len(m.c) - m.nz
            top[rc:rc + k, sl] = m.M[m.nz:]
            top[rc:rc + k, nf] = m.c[m.nz:]
            rc += k
            zc += b.nz
        # one reduction for the checks, the margins and the gauges: k rows of L = len(b_Z) values, the first
        # k - 2 the negated checks (padded with a constant -1e300), then the margins, then the gauges
        L = len(ctrl._Zb)
        kc = -(-nck // L)
        ne = len(ctrl._P)
        Q = np.zeros((kc * L + ne, ncol))
        Q[nck:kc * L, nf] = -1e300
        Q[:nck] = -top
        Q[kc * L:] = post[:ne]
        self.Q: Array = Q
        self.Ql: Array = np.ascontiguousarray(post[ne:])
        self.L, self.k = L, kc + 2


class _TubeController:
    modified = False

    def __init__(self, design: TubeDesign, solver: str = DEFAULT_SOLVER, eps: float = 1e-9):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.solver_name = solver
        self.eps = eps
        self.x_nominal: Array = np.zeros(design.n_full)
        self._zoh_cache: dict[tuple[float, int], tuple[Array, Array]] = {}
        self._maps: dict[tuple[Any, ...], tuple[Array, Array]] = {}
        self._plan: tuple[Array, Array] | None = None  # the last step's (x̄_0..x̄_N (N+1, n_full), ū (N, 3))
        self._plan_out: StepResult | None = None  # or the last step (the plan made from it when needed)
        self._clear_history()
        self._setup(design)

    def _setup(self, design: TubeDesign) -> None:
        self.design = design
        self.N = N = design.N
        self.reference: Array = design.reference.copy()
        self.blocks = [_Block(a, N, self.modified, self.solver_name, self.eps) for a in design.axes]
        self._batch: _Batch | None = None
        self._steady = False  # the last step solved every block from its last active set (no solver call)
        self.n_full = nf = design.n_full
        A6 = scipy.linalg.block_diag(*[a.A for a in design.axes])
        B6 = scipy.linalg.block_diag(*[a.B for a in design.axes])
        self.K: Array = scipy.linalg.block_diag(*[a.K for a in design.axes])  # (3, n_full)
        self.u_lower: Array = design.scenario.u_lower.copy()
        self.u_upper: Array = design.scenario.u_upper.copy()
        self._lag = design.n_axis == 3
        self._post_setup(design)
        sc = design.scenario
        self._kind = sc.axis_model
        self._tau: Array = np.broadcast_to(np.asarray(sc.tau_s, float), (3,)).copy()  # per axis (s)
        self.delay_s: Array = np.broadcast_to(np.asarray(sc.delay_s, float), (3,)).copy()  # per axis (s)
        self._delays = sorted({float(d) for d in self.delay_s})  # the distinct delays
        self._group = [self._delays.index(float(d)) for d in self.delay_s]  # axis -> its delay's index
        self._any_delay = bool(np.any(self.delay_s > 0))
        # W on (p, v) of every block as one H-representation of the 6-vector residual (unit rows, 1e-9 tolerance)
        WA = np.zeros((0, 6))
        Wb = np.zeros(0)
        for a in design.axes:
            Wp = a.W_pv if a.W_pv is not None else a.W
            An, bn = Wp.hrep()
            rows = np.zeros((len(bn), 6))
            rows[:, list(a.state_index)] = An
            WA, Wb = np.vstack([WA, rows]), np.concatenate([Wb, bn + 1e-9])
        self._WA: Array = WA
        self._Wb: Array = Wb
        # the ZOH segments and prediction maps depend only on the model, the delays and W: shared by the
        # controllers of this process with the same ones (a new controller does not build them again)
        mk = (self._kind, tuple(self._tau.tolist()), tuple(self.delay_s.tolist()), design.n_axis, nf, WA.shape,
              WA.tobytes(), Wb.tobytes())
        shared = _SHARED.get(mk)
        if shared is None:
            shared = ({}, {})
            if len(_SHARED) < MAX_SHARED:
                _SHARED[mk] = shared
        self._zoh_cache, self._maps = shared
        self._o_w = nf + (3 if self._lag else 0)  # where w starts in the prediction's output
        self._w_out: Array | None = None
        del A6, B6

    def _post_setup(self, design: TubeDesign) -> None:
        """The post-processing of a step as one product: with v = (x, 1, z) (ModifiedTubeMPC: x̄_0 is part of
        z) or v = (x, 1, x̄_0, z) (TubeMPC), out = P v holds the nominal trajectory x̄_0..x̄_N (full and (p, v)),
        ū (N, 3), the unclipped u = ū_0 + K(x - x̄_0), and per facet of Z its margin A_Z (x - x̄_0) - b_Z and
        gauge A_Z (x - x̄_0) / b_Z."""
        N, nf = self.N, design.n_full
        nzt = sum(b.nz for b in self.blocks)
        zoff = np.concatenate([[0], np.cumsum([b.nz for b in self.blocks])]).astype(int)
        Sx0 = np.zeros((nf, nzt))  # x̄_0 = Sx0 z = z[ix0] (ModifiedTubeMPC)
        self._ix0 = np.zeros(nf, dtype=int)
        Su = np.zeros((3 * N, nzt))  # ū (N, 3) flattened = Su z
        for k, b in enumerate(self.blocks):
            off = int(zoff[k])
            if self.modified:
                Sx0[b.sx, off:off + b.n] = np.eye(b.n)
                self._ix0[b.sx] = off + np.arange(b.n)
                off += b.n
            for i in range(N):
                for j in range(b.m):
                    Su[3 * i + b.su.start + j, off + i * b.m + j] = 1.0
        A6 = scipy.linalg.block_diag(*[a.A for a in design.axes])
        B6 = scipy.linalg.block_diag(*[a.B for a in design.axes])
        Phi, Gam = prediction_matrices(A6, B6, N)  # (x̄_0..x̄_N) = Phi x̄_0 + Gam ū, eq. (7) stacked
        ZA = scipy.linalg.block_diag(*[b.a._ZA for b in self.blocks])  # unit-normal facets of Z
        self._Zb: Array = np.concatenate([b.a._Zb for b in self.blocks])
        K = self.K
        # columns: x, (x̄_0 for TubeMPC), z; x̄_0 = X0 (x̄_0 or z)
        nc = 2 * nf + 1 + nzt - (nf if self.modified else 0)  # columns: x, 1, (x̄_0 for TubeMPC), z
        X0m = np.zeros((nf, nc))  # x̄_0 = X0m v
        if self.modified:
            X0m[:, nf + 1:] = Sx0
        else:
            X0m[:, nf + 1:2 * nf + 1] = np.eye(nf)
        Um = np.zeros((3 * N, nc))
        Um[:, nc - nzt:] = Su
        Xm = np.zeros((nf, nc))
        Xm[:, :nf] = np.eye(nf)
        one = np.zeros(nc)
        one[nf] = 1.0
        xs = Phi @ X0m + Gam @ Um
        pv = xs.reshape(N + 1, nf, -1)[:, _PV9].reshape((N + 1) * 6, -1) if self._lag else xs
        u = Um[:3] + K @ (Xm - X0m)
        ze = ZA @ (Xm - X0m)
        # margins to Z, gauges, then the eager outputs (see _Layout); the trajectories are computed when read
        rows = [ze - self._Zb[:, None] * one, ze / self._Zb[:, None], u, Um[:3], pv[:6], xs[:2 * nf]]
        self._P: Array = np.ascontiguousarray(np.vstack(rows))
        self._Pl: Array = np.ascontiguousarray(np.vstack([xs, pv, Um] if self._lag else [xs, Um]))
        self._Pall: Array = np.vstack([self._P, self._Pl])
        self._nZ = len(self._Zb)
        self._nzt = nzt
        self._lay = _Layout(N, nf, self._lag)

    # ----------------------------------------------------------------------------------- time and prediction
    def _clear_history(self) -> None:
        """Forget the command schedule and the lag states (a reset: the vehicle's acceleration is taken as 0)."""
        self._times: list[float] = []  # base times (measurement time + age, s) of the commands sent, in order
        self._uh: Array = np.zeros(3 * SCHEDULE_LEN)  # their commands (3 each), the newest first; axis i meets
        #                                              u delay_s[i] after its base time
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
        self._uh[3:] = self._uh[:-3]
        self._uh[:3] = u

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
        cuts = [b0, *inside, b1]
        return tuple((round(b - a, 9), b - a, self._at(a)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)
                     if b - a > 1e-12)

    def _sig(self, b0: float, b1: float) -> tuple[tuple[float, int], ...]:
        """_segments without the exact lengths (the cache key); the common single segment without a list."""
        times = self._times
        if self._sorted:
            lo = bisect_right(times, b0)
            if lo == bisect_left(times, b1):
                h = b1 - b0
                if h <= 1e-12:
                    return ()
                # no base time in (b0, b1): the last one <= b0 + 1e-9 is the last one <= b0 when h > 1e-9
                j = lo - 1 if h > 1e-9 else bisect_right(times, b0 + 1e-9) - 1
                return ((round(h, 9), len(times) - 1 - j if j >= 0 else -1),)
            # as _segments, inline: the cuts are b0, the base times inside, b1
            n, a, sg = len(times), b0, []
            for b in [*times[lo:bisect_left(times, b1)], b1]:
                if b - a > 1e-12:
                    j = bisect_right(times, a + 1e-9) - 1
                    sg.append((round(b - a, 9), n - 1 - j if j >= 0 else -1))
                a = b
            return tuple(sg)
        return tuple((h, j) for h, _, j in self._segments(b0, b1))

    def _evolution(self, windows: Sequence[tuple[float, float] | None]) -> tuple[Array, dict[int, Array]]:
        """(Phi, {command column: its effect}) of the full state evolved on axis i over its window of base
        times (b0, b1) (None: left as it is), each segment under the command in effect at its start (exact
        zero-order hold): x(b1) = Phi x(b0) + sum of effect * uh[column]."""
        n, nf = self.design.n_axis, self.n_full
        Mx = np.eye(nf)
        gam: dict[int, Array] = {}
        for i, w in enumerate(windows):
            if w is None:
                continue
            sl = slice(n * i, n * i + n)
            Phi = np.eye(n)
            parts: list[tuple[int, Array]] = []
            for _, h, j in self._segments(*w):
                Ah, Bh = self._zoh(h, i)
                Phi = Ah @ Phi
                parts = [(c, Ah @ g) for c, g in parts]
                if j >= 0:
                    parts.append((3 * j + i, Bh[:, 0].copy()))
            Mx[sl, sl] = Phi
            for c, g in parts:
                col = gam.setdefault(c, np.zeros(nf))
                col[sl] += g
        return Mx, gam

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
        """(full state when the command takes effect on each axis, its base time, last period's residual).

        Three evolutions, each exact zero-order-hold segments under the commands sent: the lag states from the
        last measurement time to this one (axis i's window [t_last - delay_i, t - delay_i] in base times); the
        state to the time the next command takes effect on axis i, t + age + delay_i; and the last step's state
        over the period, for the residual. All three are one affine map of (x, a, last state, commands),
        cached by the pattern of segments."""
        t = float(t_s) if t_s is not None else self._k * self.design.dt
        age = max(0.0, float(age_s)) if math.isfinite(age_s) else 0.0
        t0 = self._t_last
        lag = self._lag and t0 is not None and t > t0 + 1e-12
        lead = age > 0 or self._any_delay
        t_base = t + age
        prev = self._prev
        res = prev is not None and abs(t_base - prev[1] - self.design.dt) <= 0.25 * self.design.dt
        delays = self._delays
        sig = self._sig
        lag_sig = tuple([sig(t0 - d, t - d) for d in delays]) if lag and t0 is not None else None
        lead_sig = tuple([sig(t - d, (t + age + d) - d) if t + age + d > t + 1e-12 else None for d in delays]) \
            if lead else None
        res_sig: Any = False
        if res and prev is not None:
            tp = prev[1]
            if t_base <= tp + 1e-12:
                res_sig = None
            elif lag_sig is not None and delays[0] == 0.0 and t0 == tp and t == t_base:
                res_sig = lag_sig[0]  # the same window as the lag states' on the undelayed axes
            else:
                res_sig = sig(tp, t_base)
        key = (lag_sig, lead_sig, res_sig)
        m = self._maps.get(key)
        if m is None:
            m = self._prepare_map(key, t, age)
            if len(self._maps) < MAX_MAPS:
                self._maps[key] = m
        P, cols = m
        parts = [x6, self._a] if self._lag else [x6]
        if prev is not None and res:
            parts.append(prev[0])
        if len(cols):
            parts.append(self._uh[cols])
        parts.append(_ONE)
        out = P @ np.concatenate(parts)
        nf = self.n_full
        if self._lag:
            self._a = out[nf:nf + 3]
        self._w_out = out[self._o_w:] if res else None  # (w (6), A_W w - b_W)
        self._t_last = t
        self._k += 1
        return out[:nf], t_base, out[self._o_w:self._o_w + 6] if res else None

    def _prepare_map(self, key: tuple[Any, ...], t: float, age: float) -> tuple[Array, Array]:
        """(P, cols): (x_f, [a], [w, A_W w - b_W]) = P (x6, [a], [x_prev], uh[cols], 1) for this step's
        pattern."""
        nf, lag = self.n_full, self._lag
        lagk, leadk, resk = key
        t0, prev = self._t_last, self._prev
        g = self._group
        d = [float(x) for x in self.delay_s]
        evo: list[tuple[Array, dict[int, Array]]] = []
        if lagk is not None and t0 is not None:
            evo.append(self._evolution([(t0 - d[i], t - d[i]) for i in range(3)]))
        if leadk is not None:
            evo.append(self._evolution([(t - d[i], (t + age + d[i]) - d[i]) if leadk[g[i]] is not None else None
                                        for i in range(3)]))
        if resk is not False and prev is not None:
            evo.append(self._evolution([(prev[1], t + age)] * 3) if resk is not None else (np.eye(nf), {}))
        cols = sorted({c for _, gm in evo for c in gm})
        na = 3 if lag else 0
        nv = 6 + na + (nf if resk is not False else 0) + len(cols) + 1  # the last: a constant 1
        cu = {c: 6 + na + (nf if resk is not False else 0) + k for k, c in enumerate(cols)}

        def apply(e: tuple[Array, dict[int, Array]], X: Array) -> Array:
            out = e[0] @ X
            for c, v in e[1].items():
                out[:, cu[c]] += v
            return out

        ev = iter(evo)
        A_in = np.zeros((3, nv))  # a at the last measurement time
        if lag:
            A_in[:, 6:9] = np.eye(3)
        if lagk is not None:
            afull = np.zeros((nf, nv))
            afull[_A9] = A_in
            A_in = apply(next(ev), afull)[_A9]
        X = np.zeros((nf, nv))  # full(x6, a)
        if lag:
            X[_PV9, :6] = np.eye(6)
            X[_A9] = A_in
        else:
            X[:, :6] = np.eye(6)
        if leadk is not None:
            X = apply(next(ev), X)
        rows = [X] + ([A_in] if lag else [])
        if resk is not False:
            Xp = np.zeros((nf, nv))
            Xp[:, 6 + na:6 + na + nf] = np.eye(nf)
            W = X - apply(next(ev), Xp)
            W = W[_PV9] if lag else W
            WAb = self._WA @ W
            WAb[:, -1] -= self._Wb
            rows += [W, WAb]  # w, and A_W w - b_W (<= 0 inside W)
        return np.ascontiguousarray(np.vstack(rows)), np.array(cols, dtype=int)

    def _commit(self, res: StepResult, xf: Array, t_base: float, w: Array | None, finite: bool) -> StepResult:
        """Record the command sent (for the lag states and the prediction) and fill the residual fields."""
        if finite:
            self._schedule(t_base, res.u)
            self._prev = (xf, t_base)
        if w is not None:
            res.residual = w
            res.residual_in_W = bool(self._w_out[6:].max() <= 0.0) if self._w_out is not None else None
        return res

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

    def _candidate(self, b: _Block) -> tuple[Array, Array]:
        """Block b's shifted previous plan (x̄_0 = x̄_1(prev), ū with K_f x̄_N appended); the origin if none."""
        plan = self._last_plan()
        if plan is None:
            return np.zeros(b.n), np.zeros((self.N, b.m))
        xs, ub = plan
        us = np.vstack([ub[1:, b.su], (b.a.K_f @ xs[-1, b.sx])[None]])
        return xs[1, b.sx].copy(), us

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

    def _reused(self, x: Array) -> tuple[Array, float, float, Array, Array] | None:
        """(out, margin, gauge, lazy, v) of the post-processing (see _post_setup; out without the margins and
        gauges; the trajectories are lazy @ v) at x when every block's last active set still holds, from one
        product (None: a block has no map or its active set changed)."""
        bt = self._batch
        if bt is None:
            maps = [b.solver.active_map for b in self.blocks]
            if not self._steady or any(m is None for m in maps):
                return None
            bt = self._batch = _Batch(self, [m for m in maps if m is not None])
        v = np.concatenate([x, _ONE]) if self.modified else np.concatenate([x, _ONE, self.x_nominal])
        out = bt.Q @ v
        L, k = bt.L, bt.k
        red = out[:k * L].reshape(k, L).max(axis=1).tolist()
        if max(red[:-2]) <= CHECK_TOL:
            return out[k * L:], red[-2], red[-1], bt.Ql, v
        return None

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
            v = np.concatenate([x, _ONE, z]) if pnom is None else np.concatenate([x, _ONE, pnom, z])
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

    def _advance(self, out: Array, lay: _Layout) -> None:
        pass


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
        self._plan = None
        self._plan_out = None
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

                qp = build_qp(a.A, a.B, a.Q, a.P, a.Q_f, a.X_bar.hrep(), a.U_bar.hrep(), a.X_f.hrep(), self.N)
                r = linprog(np.zeros(qp.C.shape[1]), A_ub=qp.C, b_ub=qp.d + qp.E @ xa,
                            bounds=[(None, None)] * qp.C.shape[1], method="highs")
                if r.status != 0 or not a.X_bar.contains(xa, tol=1e-9):
                    return False
        return True

    def _param(self, x: Array) -> Array:
        return self.x_nominal

    def _advance(self, out: Array, lay: _Layout) -> None:
        self.x_nominal = out[lay.x1].copy()

    def _on_reference_shift(self, dx: Array) -> None:
        self.x_nominal = self.x_nominal + dx


class ModifiedTubeMPC(_TubeController):
    """Controller 2 (paper 4.2): P̌_N(x[k]) with x̄_0 a decision variable and x[k] ∈ x̄_0 ⊕ Z;
    u = ū_0^0 + K(x - x̄_0^0). Feasible exactly on X_N = X̄_N ⊕ Z (design.contains_initial_state)."""

    modified = True

    def _param(self, x: Array) -> Array:
        return x
