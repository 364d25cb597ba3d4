"""The result of one controller step (StepResult) and where its arrays sit in the step's output (StepLayout).

A step's post-processing is one product out = P v (see step_maps); StepResult keeps out and makes the nominal
arrays (ū_0, x̄_0, the trajectories x̄_0..x̄_N and ū_0..ū_{N-1}) as views of it when read. Paper axes, relative
to the reference.
"""

from __future__ import annotations

from offboard.control.qp.problem import Array, StepStatus

__all__ = ["StepLayout", "StepResult"]


class StepLayout:
    """Where a step's arrays are in its post-processing outputs (see StepMaps._post_setup): the eager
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
                 iterations: int, fallback: str, z_gauge: float, out: Array, layout: StepLayout, lazy: Array,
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
