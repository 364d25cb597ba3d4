"""What the agent needs of a design, of a controller and of a mission (``typing.Protocol``s: any object with
these members will do; TubeDesign, TubeMPC / ModifiedTubeMPC and TubeMission are the project's own).

Frames: states are the paper's (p_x, v_x, p_y, v_y, p_z, v_z), z up, relative to the current reference;
references are paper positions (x, y, z) about the scenario origin.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from offboard.agent.agent import Agent
    from offboard.agent.reader import State
    from offboard.control.mpc import StepResult
    from offboard.control.scenario import Scenario


@runtime_checkable
class Design(Protocol):
    """A tube design as the agent flies it (offboard.control.design.TubeDesign)."""

    scenario: Scenario       # x0, reference, u_lower, u_upper (paper axes)
    dt: float                # the control period (s)
    N: int                   # the horizon (steps)
    reference: np.ndarray    # the paper position the design's constraints are shifted to

    def check_reference(self, r) -> None:
        """Raise ValueError (saying why) when r is not admissible (outside X shrunk by the tube)."""

    def contains_initial_state(self, x) -> bool:
        """x (relative to the reference) lies in X_N, the set the tube MPC can start from."""

    def with_reference(self, r) -> Design:
        """The same design about reference r."""

    def z_gauge(self, x, x_bar) -> float:
        """The Minkowski gauge of x - x̄ in Z (<= 1 inside the tube)."""


@runtime_checkable
class Controller(Protocol):
    """A tube MPC as the agent steps it (offboard.control.mpc.TubeMPC / ModifiedTubeMPC)."""

    design: Design

    def step(self, x, *, t_s: float | None = None, age_s: float = 0.0) -> StepResult:
        """One control step for the state x measured at vehicle time t_s (s) and age_s (s) old."""

    def set_reference(self, r) -> None:
        """Regulate to the paper position r from the next step on (rebuilds the shifted constraints)."""


@runtime_checkable
class Mission(Protocol):
    """What a flight does (Agent(..., mission=...)): ``fly`` runs as the agent's mission task (the autopilot's
    sequence, the phases), ``step`` answers each control boundary while the phase is "tube" or "tube_done":
    returns (the NED acceleration to send, finite and inside U, e.g. from ``agent.safe_accel``; the step's
    record (x_rel, StepResult, reference) for the flight report, or None)."""

    async def fly(self, agent: Agent) -> None: ...

    def step(self, agent: Agent, state: State, time_boot_ms: int) -> tuple[tuple, Any]: ...
