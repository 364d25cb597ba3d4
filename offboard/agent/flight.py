"""FlightState: what the agent's parts share about one flight, named once.

Every part (the state reader, the control loop, the tube phase, the supervisor, the mission) gets this object
and nothing of the others' state. It holds what is the flight's rather than any one part's: the link and the
configuration, the design and its scenario in the controller's frame, the references, the phase, the flight
report and its events, and the abort. An abort is said once (``abort``); the parts that must act on it at once
(the streamer: not one more setpoint after the pilot took over) register with ``on_abort``.

Frames: ``x0`` and ``references`` are paper axes (z up) about the scenario origin; ``frame`` maps them to the
wire's local NED; ``x0_ned`` is the start point's NED position; ``u_lower``/``u_upper`` are U in paper axes (m/s²).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from offboard.agent.config import AgentConfig, default_reference_ned
from offboard.agent.report import FlightReport
from offboard.frames import ReferenceFrame, paper_accel_to_ned
from offboard.vocab import Outcome, Phase

if TYPE_CHECKING:
    from offboard.agent.protocols import Design
    from offboard.link.connection import Link


class FlightState:
    """The flight's shared state: link, configuration, design, frame, references, phase, report and abort."""

    def __init__(self, link: Link, design: Design, cfg: AgentConfig):
        self.link = link
        self.cfg = cfg
        self.design = design
        self.design0 = design  # the design for the first reference (set by the preflight check)
        sc = design.scenario
        self.dt_ms = int(round(sc.dt * 1000))
        self.x0 = np.asarray(sc.x0, dtype=float)
        refs = cfg.references if cfg.references else [np.asarray(sc.reference, dtype=float)]
        self.references = [np.asarray(r, dtype=float).reshape(3) for r in refs]
        ref_ned = cfg.reference_ned or default_reference_ned(self.x0, cfg.altitude_m)
        self.frame = ReferenceFrame((float(ref_ned[0]), float(ref_ned[1]), float(ref_ned[2])))
        self.x0_ned = self.frame.paper_position_to_ned(self.x0[0::2])
        self.u_lower = np.asarray(sc.u_lower, dtype=float)
        self.u_upper = np.asarray(sc.u_upper, dtype=float)
        self.report = FlightReport(controller=cfg.controller, reference_ned=self.frame.reference_ned)
        self.report.references_ned = [tuple(self.frame.paper_position_to_ned(r)) for r in self.references]
        self.phase = Phase.CONNECT
        self.ground_d: float | None = None  # NED down of the ground where the vehicle was armed (None: picked up)
        self.releasing = False              # True once the vehicle is handed to its own LAND mode
        self.abort_reason: Outcome | None = None
        self.aborted = asyncio.Event()
        self.t0 = time.monotonic()
        self._abort_listeners: list[Callable[[Outcome], None]] = []
        self._heartbeat_ms = -10**9         # vehicle time of our last heartbeat

    # ------------------------------------------------------------------ events and the abort
    def event(self, text: str) -> None:
        self.report.events.append((time.monotonic() - self.t0, text))
        if self.cfg.log is not None:
            self.cfg.log(text)

    def on_abort(self, listener: Callable[[Outcome], None]) -> None:
        """``listener(reason)`` is called once, at the abort, before anything else happens."""
        self._abort_listeners.append(listener)

    def abort(self, reason: Outcome | str, message: str) -> None:
        """End the flight for ``reason`` (stale_state, left_offboard, interrupted, error, ...); idempotent."""
        if self.abort_reason is not None:
            return
        self.abort_reason = Outcome(reason)
        for listener in self._abort_listeners:
            listener(self.abort_reason)
        self.report.message = message
        if reason in (Outcome.REFUSED, Outcome.NOT_READY):  # the caller says it, once (one line, nothing was flown)
            self.report.events.append((time.monotonic() - self.t0, message))
        else:
            self.event(message)
        self.aborted.set()

    def raise_if_aborted(self) -> None:
        """Belt and braces for every wait: never go on after an abort."""
        if self.abort_reason is not None:
            raise asyncio.CancelledError()

    # ------------------------------------------------------------------ shared helpers
    def count(self, name: str, n: int = 1) -> int:
        """Add n to the report's counter ``name``; returns its value before."""
        before = self.report.counters.get(name, 0)
        self.report.counters[name] = before + n
        return before

    def safe_accel(self, u) -> tuple[float, float, float]:
        """u (paper axes, m/s²) -> NED acceleration, finite and inside U (a non-finite u becomes zero)."""
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)):
            self.count("nonfinite_u")
            u = np.zeros(3)
        a = paper_accel_to_ned(np.minimum(np.maximum(u, self.u_lower), self.u_upper))
        return (float(a[0]), float(a[1]), float(a[2]))

    def keep_heartbeat(self, vehicle_ms: int) -> None:
        """Our HEARTBEAT at 1 Hz of vehicle time (a lockstep vehicle runs faster than the wall clock)."""
        if vehicle_ms - self._heartbeat_ms >= 1000:
            self._heartbeat_ms = vehicle_ms
            self.link.send_heartbeat()
