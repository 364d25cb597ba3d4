"""AgentBase: what the parts of the agent (offboard.agent_reader, agent_control, agent_tube and offboard.agent
itself) share, declared once so that type checkers see every part's attributes. No behaviour here."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import asyncio

    import numpy as np

    from offboard.agent_config import AgentConfig
    from offboard.agent_reader import State
    from offboard.agent_report import FlightReport
    from offboard.agent_stream import SetpointStreamer
    from offboard.agent_types import Controller, Design, Mission
    from offboard.frames import ReferenceFrame
    from offboard.link import Link
    from offboard.vocab import Outcome, Phase, SetpointMode


class AgentBase:
    """The agent's shared state (set by Agent.__init__ and the parts' ``_init_*``)."""

    if TYPE_CHECKING:
        link: Link
        cfg: AgentConfig
        design: Design
        design0: Design
        mission: Mission
        steplog: Any
        report: FlightReport
        phase: Phase
        state: State
        streamer: SetpointStreamer
        frame: ReferenceFrame
        dt_ms: int
        x0: np.ndarray
        x0_ned: np.ndarray
        references: list[np.ndarray]
        u_lo: np.ndarray
        u_hi: np.ndarray
        ground_d: float | None
        sp_mode: SetpointMode
        sp_pos: np.ndarray | None
        ctrl: Controller | None
        _abort_reason: Outcome | None
        _releasing: bool
        _boundary: asyncio.Event
        _next_boundary_ms: int
        _hb_vehicle_ms: int
        _offboard_seen: bool
        _prebuilt: Any
        _tube_done: asyncio.Future | None
        _last_step: tuple | None

        def _event(self, text: str) -> None: ...
        def abort(self, reason: Outcome | str, message: str) -> None: ...
        def safe_accel(self, u) -> tuple: ...
        def _flush_timesync(self) -> None: ...
        def _start_tube(self, x_rel, tb: int) -> None: ...
        def _warm_up_controller(self, st: Any, tb: int, x_rel: Any = None) -> None: ...
        def _age_estimate_s(self, tb: int) -> float | None: ...
        _age_last: float | None
        _age_noted_ms: int | None

        def median_age_s(self) -> float | None: ...
        def note_age(self, tb: int) -> None: ...
        def _make_controller(self, x_rel) -> Controller: ...
        def _log_step(self, tb, *step) -> None: ...
        def _telemetry(self, tb, st, log, accel) -> None: ...
