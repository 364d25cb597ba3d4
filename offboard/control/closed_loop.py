"""Fast in-process closed loop of the sampled model (eq. 6) x+ = A x + B u + w with a tube MPC controller.

The disturbance follows the scenario's [disturbance] model (the one W is derived from): per axis an
acceleration d(t) = wall pull (at the state of the period start, toward the wall) + random term (uniform in
[-r, r], re-drawn every random_hold_s) + tracking error (uniform in [-t, t], re-drawn every random_hold_s),
integrated exactly over the zero-order-hold period. kind="extreme" instead draws w among the vertices of W
each step (the worst case for the tube). Both stay inside W as long as x stays in X. A scenario that gives W
directly as a box ([disturbance] w_lower / w_upper) draws w uniformly in that box (kind="extreme": a corner).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from offboard.control.design import TubeDesign
from offboard.control.disturbance import wall_pull_bound
from offboard.control.model import coupled_model
from offboard.control.mpc import ModifiedTubeMPC, TubeMPC


def _sub_intervals(dt: float, hold: float) -> tuple[np.ndarray, np.ndarray]:
    """Per hold interval k: (int (dt - s) ds, int ds) over [s_k, s_k+1] of one period."""
    n = max(1, int(np.ceil(dt / hold - 1e-9)))
    edges = np.minimum(np.arange(n + 1) * hold, dt)
    s0, s1 = edges[:-1], edges[1:]
    gp = dt * (s1 - s0) - 0.5 * (s1 ** 2 - s0 ** 2)
    gv = s1 - s0
    return gp, gv


class DisturbanceModel:
    """Draws w (6,) for one period from the scenario's disturbance model (see module docstring)."""

    def __init__(self, design: TubeDesign, seed: int = 0, kind: str = "model", tracking: bool = True):
        if kind not in ("model", "extreme", "none"):
            raise ValueError("kind must be 'model', 'extreme' or 'none'")
        self.kind = kind
        self.tracking = tracking  # False: no random tracking-error term (e.g. a simulated lag makes the real one)
        self.rng = np.random.default_rng(seed)
        sc = design.scenario
        self.d = sc.disturbance
        self.dt = sc.dt
        self.gp, self.gv = _sub_intervals(sc.dt, self.d.random_hold_s)
        self.ref6 = np.zeros(6)
        self.ref6[[0, 2, 4]] = design.reference
        self.g_max = wall_pull_bound(self.d, sc.x_lower, sc.x_upper)
        self.W_vertices: list[tuple[tuple[int, ...], np.ndarray]] | None = []
        for a in design.axes:
            parts = [a.W] if a.name != "coupled" else None
            if parts is None:  # coupled: W is the product of per-axis W; draw per axis
                self.W_vertices = None
                break
            self.W_vertices.append((a.state_index, (a.W_pv if a.W_pv is not None else a.W).vertices))
        self.design = design

    def sample(self, x: np.ndarray) -> np.ndarray:
        """w (6,) for the period starting at state x (relative to the reference)."""
        w = np.zeros(6)
        if self.kind == "none":
            return w
        if self.kind == "extreme" and self.W_vertices is not None:
            for sx, V in self.W_vertices:
                w[list(sx)] = V[self.rng.integers(len(V))]
            return w
        d = self.d
        if d.w_lower is not None:  # W given directly as a box: uniform inside it, or one of its corners
            u = self.rng.uniform(-1, 1, 6)
            if self.kind == "extreme":
                u = np.sign(u)
            return np.asarray(0.5 * (d.w_lower + d.w_upper) + 0.5 * (d.w_upper - d.w_lower) * u, float)
        k = len(self.gp)
        acc = (self.rng.uniform(-1, 1, (3, k)) * d.random_accel_max_mps2
               + self.rng.uniform(-1, 1, (3, k)) * (d.tracking_accel_max_mps2 if self.tracking else 0.0))
        if self.kind == "extreme":
            acc = np.sign(self.rng.uniform(-1, 1, (3, 1))) * (d.random_accel_max_mps2 + d.tracking_accel_max_mps2)
            acc = np.repeat(acc, k, axis=1)
        if d.wall_normal is not None and d.wall_accel_max_mps2 > 0:
            assert d.wall_point_m is not None  # the scenario sets the wall normal and point together
            p = (x + self.ref6)[[0, 2, 4]]  # position about the reference point
            dist = float(d.wall_normal @ (p - d.wall_point_m))
            pull = d.wall_accel_max_mps2 * np.exp(-max(dist, 0.0) / d.wall_decay_m)
            pull = min(pull, d.wall_accel_max_mps2)
            acc = acc - (pull * d.wall_normal)[:, None]
        w[[0, 2, 4]] = acc @ self.gp
        w[[1, 3, 5]] = acc @ self.gv
        return w


def lag_model(dt: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretization of one axis p' = v, v' = a, a' = (u - a) / tau: (A (3,3), B (3,1)); tau = 0: no
    lag (a = u)."""
    from offboard.control.model import first_order_lag

    return first_order_lag(dt, tau)


def simulate(design: TubeDesign, controller_kind: str = "modified", x0: ArrayLike | None = None, steps: int = 60,
             seed: int = 0, disturbance: str = "model", solver: str = "daqp",
             actuator_lag_s: float = 0.0) -> dict[str, Any]:
    """Run the closed loop for `steps` periods; returns arrays (paper axes, relative to the reference):
    t (steps+1,), x (steps+1, 6), u, u_bar (steps, 3), x_bar (steps, 6), w (steps, 6), status (steps,) str,
    tube_distance, solve_time_s (steps,), in_tube (steps,) bool, x_bar_traj (steps, N+1, 6).

    actuator_lag_s > 0: the applied acceleration follows u through a first-order lag of that time constant
    (a crude attitude loop) instead of instantly; the random tracking-error term of the disturbance model is
    then left out (the lag makes the real one), so runs show whether the scenario's tracking allowance covers
    it (see in_tube). Also returned then: a (steps+1, 3), the applied acceleration at each sample. A design on
    the first-order lag model ([model] kind) is simulated on that lag (its tau_s) with the disturbance model as
    given."""
    if controller_kind not in ("tube", "modified"):
        raise ValueError("controller_kind must be 'tube' (TubeMPC) or 'modified' (ModifiedTubeMPC)")
    x = np.array(design.scenario.x0 if x0 is None else x0, float).reshape(6)
    ctrl = TubeMPC(design, x, solver=solver) if controller_kind == "tube" else ModifiedTubeMPC(design, solver=solver)
    if actuator_lag_s < 0:
        raise ValueError("actuator_lag_s must be >= 0")
    A, B = coupled_model(design.dt)
    dm = DisturbanceModel(design, seed=seed, kind=disturbance, tracking=actuator_lag_s == 0)
    lags = np.full(3, float(actuator_lag_s))
    if actuator_lag_s == 0 and design.n_axis == 3:  # the design's own lag model is the plant (w in W as given)
        lags = np.asarray(design.scenario.tau_s, float)
        actuator_lag_s = float(lags.max())
    if actuator_lag_s > 0:
        lag_AB = [lag_model(design.dt, float(t)) for t in lags]
        acc = np.zeros(3)
    N = design.N
    out = {
        "t": np.arange(steps + 1) * design.dt, "x": np.zeros((steps + 1, 6)), "u": np.zeros((steps, 3)),
        "u_bar": np.zeros((steps, 3)), "x_bar": np.zeros((steps, 6)), "w": np.zeros((steps, 6)),
        "status": np.empty(steps, dtype=object), "tube_distance": np.zeros(steps),
        "solve_time_s": np.zeros(steps), "in_tube": np.zeros(steps, bool),
        "x_bar_traj": np.zeros((steps, N + 1, 6)),
    }
    out["x"][0] = x
    if actuator_lag_s > 0:
        out["a"] = np.zeros((steps + 1, 3))
    for k in range(steps):
        r = ctrl.step(x)
        w = dm.sample(x)
        out["u"][k], out["u_bar"][k], out["x_bar"][k] = r.u, r.u_bar, r.x_bar
        out["status"][k], out["tube_distance"][k], out["solve_time_s"][k] = r.status, r.tube_distance, r.solve_time_s
        out["in_tube"][k] = r.in_tube
        out["x_bar_traj"][k] = r.x_bar_traj
        out["w"][k] = w
        if actuator_lag_s > 0:
            for i in range(3):
                Al, Bl = lag_AB[i]
                s3 = Al @ np.array([x[2 * i], x[2 * i + 1], acc[i]]) + Bl[:, 0] * r.u[i]
                x[2 * i], x[2 * i + 1], acc[i] = s3
            x = x + w
            out["a"][k + 1] = acc
        else:
            x = A @ x + B @ r.u + w
        out["x"][k + 1] = x
    return out
