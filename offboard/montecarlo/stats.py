"""What a Monte Carlo run measured (`RunStats`) and its sum over the runs of one controller (`Summary`), with the
geometry they are measured by: margins to X and U and the gauge of a deviation in Z.

Per run (`RunStats`) and per controller (`Summary`):
  state_violations   samples of the state outside X (linear: x[0..n]; udp: the vehicle's LOCAL_POSITION_NED
                     in the tube window)
  input_violations   inputs outside U (linear: the u applied; udp: the setpoints sent in the tube window)
  outside_tube       steps with x - x̄_0 outside Z (the controller's own in_tube flag)
  worst_state_margin smallest distance (m or m/s, unit-normal facets) of a state sample to the boundary of X:
                     > 0 inside, < 0 outside
  worst_input_margin the same for the inputs and U (m/s^2)
  infeasible         controller steps whose status was not "optimal" (infeasible, failed or fallback)
  max_z_gauge        max over steps of the Minkowski gauge of x - x̄_0 in Z, max_i (a_i . z) / b_i per axis
                     block: <= 1 exactly when x - x̄_0 is in Z (udp: the controller's own StepResult.z_gauge
                     when it gives one)
  in_tube_fraction   steps inside the tube / steps
  residual_steps     steps with a one-step residual w (linear: the w drawn; udp: the controller's
                     StepResult.residual, x_hat_{k+1} - A x_hat_k - B u_k), residual_outside_W those outside W
  tube_broken        the run had a step outside the tube or a residual outside W ("tube NOT held")
  udp only, the link under the flight: loss_fraction (MAVLink sequence-number gaps of the vehicle's frames),
  latency_p50_ms / latency_p99_ms (one-way, RTT / 2 of the agent's TIMESYNC requests; None in lockstep, where
  the vehicle's clock waits for each answer), stale_periods (control periods with no fresh state)
All in paper axes (x, y, z up) relative to the reference; the udp loop converts the NED telemetry.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class RunStats:
    """One closed loop's worst cases (see the module docstring)."""

    controller: str
    loop: str
    seed: int
    steps: int = 0
    state_violations: int = 0
    input_violations: int = 0
    outside_tube: int = 0
    worst_state_margin: float = math.inf
    worst_input_margin: float = math.inf
    infeasible: int = 0
    max_z_gauge: float = 0.0
    completed: bool = True
    message: str = ""
    final_error_m: float | None = None
    outcome: str = "completed"
    in_tube_fraction: float | None = None
    residual_steps: int = 0
    residual_outside_W: int = 0
    tube_not_held_steps: int = 0
    loss_fraction: float | None = None
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    stale_periods: int = 0
    outcome_line: str = ""

    @property
    def tube_broken(self) -> bool:
        return self.tube_not_held_steps > 0


@dataclass
class Summary:
    """All runs of one controller: sums of counts, worst of margins and gauges."""

    controller: str
    loop: str
    disturbance: str
    runs: int = 0
    failed_runs: int = 0
    steps: int = 0
    state_violations: int = 0
    input_violations: int = 0
    outside_tube: int = 0
    worst_state_margin: float = math.inf
    worst_input_margin: float = math.inf
    infeasible: int = 0
    max_z_gauge: float = 0.0
    worst_gauge_seed: int | None = None
    residual_steps: int = 0
    residual_outside_W: int = 0
    tube_broken_runs: int = 0
    worst_loss_fraction: float | None = None
    worst_latency_p99_ms: float | None = None
    stale_periods: int = 0
    runs_detail: list = field(default_factory=list)

    def add(self, r: RunStats) -> None:
        self.runs += 1
        self.failed_runs += int(not r.completed)
        self.steps += r.steps
        self.state_violations += r.state_violations
        self.input_violations += r.input_violations
        self.outside_tube += r.outside_tube
        self.worst_state_margin = min(self.worst_state_margin, r.worst_state_margin)
        self.worst_input_margin = min(self.worst_input_margin, r.worst_input_margin)
        self.infeasible += r.infeasible
        if r.max_z_gauge > self.max_z_gauge or self.worst_gauge_seed is None:
            self.max_z_gauge = max(self.max_z_gauge, r.max_z_gauge)
            self.worst_gauge_seed = r.seed
        self.residual_steps += r.residual_steps
        self.residual_outside_W += r.residual_outside_W
        self.tube_broken_runs += int(r.tube_broken)
        self.stale_periods += r.stale_periods
        if r.loss_fraction is not None:
            self.worst_loss_fraction = max(self.worst_loss_fraction or 0.0, r.loss_fraction)
        if r.latency_p99_ms is not None:
            self.worst_latency_p99_ms = max(self.worst_latency_p99_ms or 0.0, r.latency_p99_ms)
        self.runs_detail.append(r)

    @property
    def in_tube_fraction(self) -> float | None:
        return 1.0 - self.outside_tube / self.steps if self.steps else None

    @property
    def tube_held(self) -> bool:
        """No run had a step outside the tube or a one-step residual outside W."""
        return self.tube_broken_runs == 0

    @property
    def clean(self) -> bool:
        """No state or input violation and every run completed."""
        return self.failed_runs == 0 and self.state_violations == 0 and self.input_violations == 0

    def as_dict(self, detail: bool = True) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "runs_detail"}
        for k in ("worst_state_margin", "worst_input_margin", "max_z_gauge"):
            if not math.isfinite(d[k]):
                d[k] = None
        d["in_tube_fraction"] = self.in_tube_fraction
        d["tube_held"] = self.tube_held
        if detail:
            d["runs_detail"] = [finite_fields({**asdict(r), "tube_broken": r.tube_broken}) for r in self.runs_detail]
        return d


def finite_fields(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


# ------------------------------------------------------------------------------------------ geometry
def _unit_rows(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(A, axis=1)
    return A / n[:, None], b / n


def state_margins(design, X: np.ndarray) -> np.ndarray:
    """Per sample (m, 6) relative to the reference: min over X's unit-normal facets of b_i - a_i . x
    (> 0 inside X)."""
    X = np.atleast_2d(np.asarray(X, float))
    out = np.full(len(X), np.inf)
    for a in design.axes:
        Xp = a.X_pv  # X on (p, v) (a lag model's third state is the controller's own)
        A, b = _unit_rows(Xp.A, Xp.b)
        out = np.minimum(out, np.min(b[None, :] - X[:, list(a.state_index)] @ A.T, axis=1))
    return out


def input_margins(design, U: np.ndarray) -> np.ndarray:
    """Per input sample (m, 3), paper axes: min over U's faces of the distance to the boundary (> 0 inside)."""
    U = np.atleast_2d(np.asarray(U, float))
    lo, hi = np.asarray(design.scenario.u_lower), np.asarray(design.scenario.u_upper)
    return np.min(np.minimum(U - lo[None, :], hi[None, :] - U), axis=1)


def z_gauge(design, D: np.ndarray) -> np.ndarray:
    """Minkowski gauge of each deviation x - x̄ (m, 6) in Z (per block, max over blocks): <= 1 iff in Z."""
    D = np.atleast_2d(np.asarray(D, float))
    out = np.zeros(len(D))
    for a in design.axes:
        Zp = a.Z_pv  # Z on (p, v): the gauge of a (p, v) deviation (the steps' own z_gauge is on the full state)
        A, b = _unit_rows(Zp.A, Zp.b)
        if np.any(b <= 0):
            raise ValueError("Z must contain the origin in its interior for its gauge to be defined")
        out = np.maximum(out, np.max((D[:, list(a.state_index)] @ A.T) / b[None, :], axis=1))
    return out

