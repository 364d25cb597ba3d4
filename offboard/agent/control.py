"""The agent's control task: one answer to every boundary state (each dt of vehicle time).

The answer depends on the phase: nothing at all while the autopilot's sequence wants silence (ArduPilot until
its take-off has reached the height), a position setpoint for the autopilot's own position control (the hold,
and in the transit a carrot that moves from the vehicle toward the start point x0 and on to the first reference
at no more than transit_speed_mps), and in the tube phases the mission's acceleration (the tube MPC's, see
offboard.agent.tube). The transit ends as soon as the measured state lies in the controller's feasible set
around the first reference (X̄_N for TubeMPC, X_N for ModifiedTubeMPC); a noisy estimate never blocks it.
With a model that has a delay or a lag, a hand-over comes first: zero acceleration for the periods that cover
the delay and three lag time constants, so that the commands the controller's prediction assumes were sent
before its first step (none) are the ones the vehicle received; the autopilot's position control had commanded
accelerations no model knows. If the state has left the feasible set by then, the carrot goes on.
Every acceleration sent is finite and inside U. Commands deferred to a boundary go out just before its answer.
The controller is built and does its first step's one-off work (warm_up) before arming (offboard.agent.mission),
and again at the hand-over's age after the hand-over's first answer, off the latency path, so that its first
steps take what a step takes. Neither the hand-over nor the tube starts on a state that waited in the socket
while the agent was busy (StateAges.is_fresh).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from offboard.agent.transit import Transit
from offboard.frames import paper_state_relative
from offboard.vocab import MPC_PHASES, Outcome, Phase, SetpointMode, hold_mode

if TYPE_CHECKING:
    from offboard.agent.ages import StateAges
    from offboard.agent.flight import FlightState
    from offboard.agent.reader import State, StateReader
    from offboard.agent.streamer import SetpointStreamer
    from offboard.agent.tube import TubePhase

MissionStep = Callable[["State", int], tuple[Any, Any]]  # (state, time_boot_ms) -> (NED accel, the step's record)


class ControlLoop:
    """The control task (``run``): one answer to every boundary state. It owns what is answered outside the
    tube (``sp_mode``: silence or a position hold), the transit's carrot and the hand-over; in the MPC phases it
    asks ``mission_step`` (the mission's ``step``) and has the tube phase record the step."""

    def __init__(self, flight: FlightState, reader: StateReader, streamer: SetpointStreamer, ages: StateAges,
                 tube: TubePhase, mission_step: MissionStep):
        self.flight = flight
        self.reader = reader
        self.streamer = streamer
        self.ages = ages
        self.tube = tube
        self.mission_step = mission_step
        self.sp_mode = SetpointMode.SILENT  # what the control task answers outside the transit and the tube
        self.sp_pos: np.ndarray | None = None  # NED hold point (None: the next state's position)
        self.transit = Transit(flight.cfg.transit_speed_mps, flight.dt_ms)
        self._first_answer_ms: int | None = None
        sc = flight.design0.scenario
        dt_ms = flight.dt_ms
        lead_s = float(np.max(sc.delay_s)) + 3.0 * float(np.max(sc.tau_s))
        self._handover_ms = int(np.ceil(lead_s * 1000.0 / dt_ms - 1e-9)) * dt_ms if lead_s > 0 else 0
        self._handover_end_ms: int | None = None  # the hand-over's end (vehicle ms) while it runs
        self._warm_due = False  # warm the controller up after this boundary's answer (see answer_boundary)

    def stream_silent(self) -> None:
        """No setpoint at all from the next boundary on (the streamer stops re-sending too)."""
        self.sp_mode = SetpointMode.SILENT
        self.streamer.silence()

    def stream_hold(self, pos_ned=None) -> None:
        """A position setpoint: ``pos_ned``, or where the vehicle is at the next boundary."""
        self.sp_pos = None if pos_ned is None else np.asarray(pos_ned, dtype=float).reshape(3)
        self.sp_mode = SetpointMode.HOLD

    async def run(self) -> None:
        ev = self.reader.boundary
        while True:
            await ev.wait()
            ev.clear()
            try:
                self.answer_boundary()
            finally:
                self.reader.flush_timesync()  # right after the setpoint (or the deliberate silence): see above

    def answer_boundary(self) -> None:
        flight, link = self.flight, self.flight.link
        st = self.reader.state
        tb = st.time_boot_ms
        if not self.reader.take_boundary(tb, flight.dt_ms):
            return
        if not self.streamer.enabled:
            return
        self.ages.note(tb)  # every phase's: the tube's ages are the median of a long window (offboard.agent.ages)
        phase = flight.phase
        if phase in MPC_PHASES and flight.cfg.abort_outside_x is not None and self.left_x(st):
            return  # aborted: the safe stop sends zero acceleration, then Hold
        accel = pos = log = None
        if phase in MPC_PHASES or (phase == Phase.TRANSIT and self.takeover(st, tb)):
            accel, log = self.mission_step(st, tb)
        elif phase == Phase.TRANSIT and self._handover_end_ms is not None:
            accel = (0.0, 0.0, 0.0)  # the hand-over: no acceleration, what the controller will assume was sent
        elif phase == Phase.TRANSIT:
            pos = self.advance_carrot(st, tb)
        elif self.sp_mode == SetpointMode.HOLD:
            if self.sp_pos is None:
                self.sp_pos = np.array(st.pos, dtype=float)
            pos = self.sp_pos
        if link.has_deferred():
            link.flush_deferred()  # commands first: a lockstep vehicle takes them at this boundary
        if accel is not None:
            self.streamer.publish(tb, accel)
        elif pos is not None:
            self.streamer.publish_position(tb, pos)
        else:
            self.streamer.silence()  # deliberately nothing (e.g. ArduPilot's take-off): TIMESYNC answers
        # --- after the setpoint left: bookkeeping off the latency path
        report = flight.report
        if accel is not None or pos is not None:
            report.latency_ns.append((phase, link.last_tx_ns - st.rx_ns))
        if accel is not None:
            report.sent.append((tb, accel[0], accel[1], accel[2]))
        if self._first_answer_ms is None:
            self._first_answer_ms = tb
            report.first_answer = (tb, time.monotonic())
        flight.keep_heartbeat(tb)  # also 1 Hz in vehicle time (lockstep runs fast)
        if self._warm_due and phase == Phase.TRANSIT and flight.phase == Phase.TRANSIT:
            self._warm_due = False
            self.tube.warm_up(st, tb)
        if log is not None:
            x_rel, res, ref = log
            self.tube.log_step(tb, x_rel, res, ref, accel)
            if flight.cfg.telemetry is not None:
                self.tube.send_telemetry(tb, st, log, accel)

    def left_x(self, st: State) -> bool:
        """The estimate beyond X by more than cfg.abort_outside_x of X's half-width on some component: abort
        (Outcome.LEFT_X) and say which component, by how much. X is the scenario's box about its origin."""
        flight = self.flight
        sc = flight.design0.scenario
        x = flight.frame.ned_to_paper_state(st.pos, st.vel)
        lo, hi = np.asarray(sc.x_lower, dtype=float), np.asarray(sc.x_upper, dtype=float)
        half = 0.5 * (hi - lo)
        beyond = np.maximum(lo - x, x - hi) / half
        k = int(np.argmax(beyond))
        limit = float(flight.cfg.abort_outside_x or 0.0)
        if not (np.isfinite(beyond[k]) and beyond[k] > limit):
            return False
        name = ("p_x", "v_x", "p_y", "v_y", "p_z", "v_z")[k]
        unit = "m" if k % 2 == 0 else "m/s"
        flight.abort(Outcome.LEFT_X, f"left X at t_boot = {st.time_boot_ms / 1000:.2f} s: {name} = {x[k]:.3f} {unit}, "
                   f"beyond X's [{lo[k]:g}, {hi[k]:g}] by {beyond[k]:.2f} of its half-width (> --abort-outside-x "
                   f"{limit:g}): MPC stopped, zero acceleration, then {hold_mode(flight.link.vehicle.autopilot)}")
        return True

    def start_transit(self) -> float:
        """The carrot from where the vehicle is to x0, then on to the first reference. Returns the path's length."""
        flight = self.flight
        return self.transit.start(self.reader.state.pos, flight.x0_ned,
                                  flight.frame.paper_position_to_ned(flight.references[0]))

    def advance_carrot(self, st: State, tb: int):
        """The transit's position setpoint at vehicle time tb."""
        if not self.transit.started:
            self.start_transit()
        return self.transit.advance(tb)

    def takeover(self, st: State, tb: int) -> bool:
        """In the controller's feasible set around the first reference: start the tube phase now (the hand-over
        first, when the model asks for one). Neither starts on a state that waited (StateAges.is_fresh)."""
        if self._handover_end_ms is not None and tb < self._handover_end_ms:
            return False  # the hand-over goes on
        flight = self.flight
        if not self.ages.is_fresh(tb, flight.dt_ms / 1000.0):
            return False  # a backlog (the agent was busy): the transit or the hand-over goes on
        x_rel = paper_state_relative(flight.frame.ned_to_paper_state(st.pos, st.vel), flight.references[0])
        if not self.tube.feasible_start(x_rel):
            self._handover_end_ms = None  # (drifted out during the hand-over: the carrot goes on)
            return False
        if self._handover_end_ms is None and self._handover_ms > 0:
            self._handover_end_ms = tb + self._handover_ms
            self._warm_due = True  # again at the state and age of the hand-over's start
            flight.event(f"hand-over: zero acceleration for {self._handover_ms} ms (the model's delay and lag) "
                        "before the MPC's first step")
            return False
        self._handover_end_ms = None
        self.tube.start(x_rel, tb)
        return True

