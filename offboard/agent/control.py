"""The agent's control task: one answer to every boundary state (each dt of vehicle time).

The answer depends on the phase: nothing at all while the autopilot's sequence wants silence (ArduPilot until
its take-off has reached the height), a position setpoint for the autopilot's own position control (the hold,
and in the transit a carrot that moves from the vehicle toward the start point x0 and on to the first reference
at no more than transit_speed_mps), and in the tube phases the mission's acceleration (the tube MPC's, see
offboard.agent_tube). The transit ends as soon as the measured state lies in the controller's feasible set
around the first reference (X̄_N for TubeMPC, X_N for ModifiedTubeMPC); a noisy estimate never blocks it.
With a model that has a delay or a lag, a hand-over comes first: zero acceleration for the periods that cover
the delay and three lag time constants, so that the commands the controller's prediction assumes were sent
before its first step (none) are the ones the vehicle received; the autopilot's position control had commanded
accelerations no model knows. If the state has left the feasible set by then, the carrot goes on.
Every acceleration sent is finite and inside U. Commands deferred to a boundary go out just before its answer.
The controller is built and does its first step's one-off work (warm_up) before arming (offboard.agent_mission),
and again at the hand-over's age after the hand-over's first answer, off the latency path, so that its first
steps take what a step takes. Neither the hand-over nor the tube starts on a state that waited in the socket
while the agent was busy (_fresh).
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from offboard.agent_base import AgentBase
from offboard.agent_reader import State
from offboard.frames import paper_accel_to_ned, paper_state_relative
from offboard.vocab import MPC_PHASES, Outcome, Phase, SetpointMode, hold_mode


class ControlMixin(AgentBase):
    """The control task of offboard.agent.Agent, the setpoint modes the autopilot sequences ask for
    (stream_silent, stream_hold) and the transit to the start point."""

    def _init_control(self) -> None:
        self.sp_mode = SetpointMode.SILENT  # what the control task answers outside the transit and the tube
        self.sp_pos: np.ndarray | None = None  # NED hold point (None: the next state's position)
        self._carrot: np.ndarray | None = None  # NED carrot point of the transit
        self._carrot_path: list = []        # NED points still ahead of the carrot
        self._carrot_tb: int | None = None
        self._first_answer_ms: int | None = None
        self._last_hb_vehicle_ms = 0
        sc = self.design0.scenario
        lead_s = float(np.max(sc.delay_s)) + 3.0 * float(np.max(sc.tau_s))
        self._handover_ms = int(np.ceil(lead_s * 1000.0 / self.dt_ms - 1e-9)) * self.dt_ms if lead_s > 0 else 0
        self._handover_end_ms: int | None = None  # the hand-over's end (vehicle ms) while it runs
        self._warm_due = False  # warm the controller up after this boundary's answer (see _answer_boundary)

    def stream_silent(self) -> None:
        """No setpoint at all from the next boundary on (the streamer stops re-sending too)."""
        self.sp_mode = SetpointMode.SILENT
        self.streamer.silence()

    def stream_hold(self, pos_ned=None) -> None:
        """A position setpoint: ``pos_ned``, or where the vehicle is at the next boundary."""
        self.sp_pos = None if pos_ned is None else np.asarray(pos_ned, dtype=float).reshape(3)
        self.sp_mode = SetpointMode.HOLD

    async def _control(self) -> None:
        ev = self._boundary
        dt_ms = self.dt_ms
        while True:
            await ev.wait()
            ev.clear()
            try:
                self._answer_boundary(dt_ms)
            finally:
                self._flush_timesync()  # right after the setpoint (or the deliberate silence): see the docstring

    def _answer_boundary(self, dt_ms: int) -> None:
        st = self.state
        tb = st.time_boot_ms
        if tb < self._next_boundary_ms:
            return
        self._next_boundary_ms = (tb // dt_ms + 1) * dt_ms
        if not self.streamer.enabled:
            return
        self.note_age(tb)  # every phase's: the tube's ages are the median of a long window (agent_tube)
        phase = self.phase
        if phase in MPC_PHASES and self.cfg.abort_outside_x is not None and self._left_x(st):
            return  # aborted: the safe stop sends zero acceleration, then Hold
        accel = pos = log = None
        if phase in MPC_PHASES or (phase == Phase.TRANSIT and self._takeover(st, tb)):
            accel, log = self.mission.step(self, st, tb)  # type: ignore[arg-type]  # self is the Agent
        elif phase == Phase.TRANSIT and self._handover_end_ms is not None:
            accel = (0.0, 0.0, 0.0)  # the hand-over: no acceleration, what the controller will assume was sent
        elif phase == Phase.TRANSIT:
            pos = self._advance_carrot(st, tb)
        elif self.sp_mode == SetpointMode.HOLD:
            if self.sp_pos is None:
                self.sp_pos = np.array(st.pos, dtype=float)
            pos = self.sp_pos
        if self.link.has_deferred():
            self.link.flush_deferred()  # commands first: a lockstep vehicle takes them at this boundary
        if accel is not None:
            self.streamer.publish(tb, accel)
        elif pos is not None:
            self.streamer.publish_position(tb, pos)
        else:
            self.streamer.silence()  # deliberately nothing (e.g. ArduPilot's take-off): TIMESYNC answers
        # --- after the setpoint left: bookkeeping off the latency path
        if accel is not None or pos is not None:
            self.report.latency_ns.append((phase, self.link.last_tx_ns - st.rx_ns))
        if accel is not None:
            self.report.sent.append((tb, accel[0], accel[1], accel[2]))
        if self._first_answer_ms is None:
            self._first_answer_ms = tb
            self.report.first_answer = (tb, time.monotonic())
        if tb - self._last_hb_vehicle_ms >= 1000:  # also 1 Hz in vehicle time (lockstep runs fast)
            self._last_hb_vehicle_ms = tb
            self._hb_vehicle_ms = tb
            self.link.send_heartbeat()
        if self._warm_due and phase == Phase.TRANSIT and self.phase == Phase.TRANSIT:
            self._warm_due = False
            self._warm_up_controller(st, tb)
        if log is not None:
            self._log_step(tb, *log, accel)
            if self.cfg.telemetry is not None:
                self._telemetry(tb, st, log, accel)

    def _left_x(self, st: State) -> bool:
        """The estimate beyond X by more than cfg.abort_outside_x of X's half-width on some component: abort
        (Outcome.LEFT_X) and say which component, by how much. X is the scenario's box about its origin."""
        sc = self.design0.scenario
        x = self.frame.ned_to_paper_state(st.pos, st.vel)
        lo, hi = np.asarray(sc.x_lower, dtype=float), np.asarray(sc.x_upper, dtype=float)
        half = 0.5 * (hi - lo)
        beyond = np.maximum(lo - x, x - hi) / half
        k = int(np.argmax(beyond))
        limit = float(self.cfg.abort_outside_x or 0.0)
        if not (np.isfinite(beyond[k]) and beyond[k] > limit):
            return False
        name = ("p_x", "v_x", "p_y", "v_y", "p_z", "v_z")[k]
        unit = "m" if k % 2 == 0 else "m/s"
        self.abort(Outcome.LEFT_X, f"left X at t_boot = {st.time_boot_ms / 1000:.2f} s: {name} = {x[k]:.3f} {unit}, "
                   f"beyond X's [{lo[k]:g}, {hi[k]:g}] by {beyond[k]:.2f} of its half-width (> --abort-outside-x "
                   f"{limit:g}): MPC stopped, zero acceleration, then {hold_mode(self.link.vehicle.autopilot)}")
        return True

    def safe_accel(self, u) -> tuple:
        """u (paper axes) -> NED acceleration, finite and inside U (a non-finite u becomes zero)."""
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)):
            self.report.counters["nonfinite_u"] = self.report.counters.get("nonfinite_u", 0) + 1
            u = np.zeros(3)
        a = paper_accel_to_ned(np.minimum(np.maximum(u, self.u_lo), self.u_hi))
        return (float(a[0]), float(a[1]), float(a[2]))

    _safe_accel = safe_accel  # the former name

    def _start_transit(self) -> float:
        """The carrot starts where the vehicle is and runs to x0, then on to the first reference (a point inside
        every feasible set), at transit_speed_mps. Returns the path length (m)."""
        start = np.array(self.state.pos, dtype=float)
        ref_ned = self.frame.paper_position_to_ned(self.references[0])
        self._carrot = start
        self._carrot_path = [np.array(self.x0_ned, dtype=float), np.array(ref_ned, dtype=float)]
        self._carrot_tb = None
        pts = [start, *self._carrot_path]
        return float(sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(pts)))

    def _advance_carrot(self, st: State, tb: int):
        """The transit's position setpoint at vehicle time tb: the carrot moved on by at most
        transit_speed_mps * (tb - last tb) along its path (a gap in the states does not make it jump)."""
        if self._carrot is None:
            self._start_transit()
        dt = self.dt_ms / 1000.0 if self._carrot_tb is None else min(max(tb - self._carrot_tb, 0) / 1000.0,
                                                                      2.0 * self.dt_ms / 1000.0)
        self._carrot_tb = tb
        step = self.cfg.transit_speed_mps * dt
        c = self._carrot
        while step > 0 and self._carrot_path:
            d = self._carrot_path[0] - c
            n = float(np.linalg.norm(d))
            if n <= step:
                c, step = self._carrot_path.pop(0), step - n
            else:
                c, step = c + d * (step / n), 0.0
        self._carrot = c
        return c

    def _fresh(self, tb: int) -> bool:
        """The state at tb is no older than the link's usual age (the median) plus a quarter period: not one
        of a backlog of states read after the agent was busy (the vehicle flew them under other commands than
        the controller's prediction would assume). True while the age is unknown."""
        raw = self._age_last if self._age_noted_ms == tb else self._age_estimate_s(tb)
        median = self.median_age_s()
        if raw is None or median is None:
            return True
        return raw <= median + 0.25 * self.dt_ms / 1000.0

    def _feasible_start(self, x_rel) -> bool:
        """x_rel in the controller's feasible set: X̄_N (TubeMPC, x̄_0 = x) or X_N (ModifiedTubeMPC)."""
        x_rel = np.asarray(x_rel, dtype=float)
        if not np.all(np.isfinite(x_rel)):
            return False
        if self.cfg.controller == "tube":
            from offboard.control.mpc import TubeMPC  # loaded already: by _make_controller or for _prebuilt

            ctrl = self._prebuilt if self._prebuilt is not None else self._make_controller(x_rel)
            assert isinstance(ctrl, TubeMPC)  # controller "tube"
            self._prebuilt = ctrl
            return bool(ctrl._nominal_feasible(x_rel))
        return bool(self.design0.contains_initial_state(x_rel))

    def _takeover(self, st: State, tb: int) -> bool:
        """In the controller's feasible set around the first reference: start the tube phase now (the hand-over
        first, when the model asks for one). Neither starts on a state that waited (see _fresh)."""
        if self._handover_end_ms is not None and tb < self._handover_end_ms:
            return False  # the hand-over goes on
        if not self._fresh(tb):
            return False  # a backlog (the agent was busy): the transit or the hand-over goes on
        x_rel = paper_state_relative(self.frame.ned_to_paper_state(st.pos, st.vel), self.references[0])
        if not self._feasible_start(x_rel):
            self._handover_end_ms = None  # (drifted out during the hand-over: the carrot goes on)
            return False
        if self._handover_end_ms is None and self._handover_ms > 0:
            self._handover_end_ms = tb + self._handover_ms
            self._warm_due = True  # again at the state and age of the hand-over's start
            self._event(f"hand-over: zero acceleration for {self._handover_ms} ms (the model's delay and lag) "
                        "before the MPC's first step")
            return False
        self._handover_end_ms = None
        self._start_tube(x_rel, tb)
        return True

