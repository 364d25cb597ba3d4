"""The offboard agent: flies a tube MPC over a MAVLink `Link`, one asyncio task per concern.

The Agent is made of parts, each an object that owns its state; what they share about the flight is one
FlightState (offboard.agent.flight: the link, the configuration, the design, the frame, the references, the phase,
the report and the abort):

  reader      StateReader (offboard.agent.reader) takes the link's messages; keeps only the newest state
              estimate by the vehicle's time and wakes the control task when vehicle time crosses the next dt
              boundary; answers every TIMESYNC request
  control     ControlLoop (offboard.agent.control) answers every boundary state: silence, a position setpoint for
              the autopilot's own position control (hold, the Transit to the start point), or in the tube phase
              the mission's acceleration; every acceleration sent is finite and inside U
  tube        TubePhase (offboard.agent.tube): the controller, the references, one MPC step per boundary and its
              record, with the state's age from StateAges (offboard.agent.ages)
  streamer    SetpointStreamer (offboard.agent.streamer) sends each new setpoint at once, stamped with the
              answered state's time_boot_ms, and re-sends the last one at `setpoint_rate_hz` (>= 10 Hz)
  supervisor  Supervisor (offboard.agent.supervisor): stale state (no fresh estimate within `stale_timeout_s`
              wall seconds), tlog flushing, status
  mission     the flight (offboard.agent.mission.TubeMission by default; any offboard.agent.protocols.Mission):
              the autopilot's own sequence (offboard.autopilots), the transit, the tube phase, the landing

The Agent itself wires them and is the one object a mission and an autopilot sequence talk to: the waits on
the state, the setpoint modes, the events, start-up, arming's bookkeeping and the landing.

Safety: a stale state stops the MPC, commands zero acceleration, then Hold; an infeasible QP uses the
controller's safe fallback and says so; a vehicle that leaves OFFBOARD (GUIDED on ArduPilot) is not fought:
the agent stops commanding and reports (offboard.agent.safe_stop). Ctrl-C (``interrupt()``) commands zero
acceleration and Hold (PX4) / Brake (ArduPilot).

The flight's record is a FlightReport (offboard.agent.report); a flight with any MPC step outside Z or
residual outside W ends "completed, tube NOT held on N steps (...)".

Frames: the controller's state is the paper's (p_x, v_x, p_y, v_y, p_z, v_z), z up, relative to the
current reference; the wire is local NED (offboard.frames).
"""

from __future__ import annotations

import asyncio
import contextlib
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.agent.ages import StateAges
from offboard.agent.config import AgentConfig
from offboard.agent.control import ControlLoop
from offboard.agent.flight import FlightState
from offboard.agent.mission import TubeMission
from offboard.agent.protocols import Design, Mission
from offboard.agent.reader import State, StateReader
from offboard.agent.report import FlightReport
from offboard.agent.safe_stop import safe_stop
from offboard.agent.streamer import SetpointStreamer
from offboard.agent.streams import request_streams, restore_streams
from offboard.agent.supervisor import Supervisor
from offboard.agent.tube import TubePhase
from offboard.autopilots import Deadline, NotReady, sequence_for
from offboard.errors import FlightRefused
from offboard.frames import paper_state_relative
from offboard.link.connection import Link, LinkError
from offboard.vocab import MPC_PHASES, Outcome, Phase, SetpointMode, hold_mode


class Agent:
    """Flies one flight over ``link`` (opened by the caller) with ``design`` (a TubeDesign, or any
    offboard.agent.protocols.Design); ``mission`` says what the flight does (default: TubeMission, the tube MPC
    over the references). Its parts: ``reader``, ``control``, ``tube``, ``ages``, ``streamer``, ``supervisor``,
    sharing ``flight``."""

    def __init__(self, link: Link, design: Design, config: AgentConfig | None = None, steplog=None,
                 mission: Mission | None = None):
        self.link = link
        self.cfg = cfg = config or AgentConfig()
        self.mission: Mission = mission if mission is not None else TubeMission()
        self.flight = flight = FlightState(link, design, cfg)
        self.streamer = SetpointStreamer(link, cfg.setpoint_rate_hz, copies=cfg.setpoint_copies)
        flight.on_abort(self._on_abort)
        self.reader = StateReader(flight)
        self.ages = StateAges(link.stats, cfg.max_age_s, flight.report)
        self.tube = TubePhase(flight, self.ages, steplog)
        self.control = ControlLoop(flight, self.reader, self.streamer, self.ages, self.tube,
                                   lambda st, tb: self.mission.step(self, st, tb))
        self.supervisor = Supervisor(flight, self.reader, self.status_line)
        self.steplog = steplog
        self.sequence = None           # the autopilot's sequence (offboard.autopilots), once the heartbeat is in
        self.awaiting = ""             # what the live status says is awaited
        self.stopped_streams: list[int] = []  # streams quiet_streams stopped (restored at the end)
        self._awaiting_stage = ""
        if cfg.timesync_probe_hz and cfg.timesync_probe_hz > 0:
            link.timesync_probe_hz = float(cfg.timesync_probe_hz)

    def _on_abort(self, reason: Outcome) -> None:
        if reason == Outcome.LEFT_OFFBOARD:
            self.streamer.stop()  # not one more setpoint: the pilot/failsafe has the vehicle

    # ------------------------------------------------------------------ the flight's shared state, by name
    @property
    def report(self) -> FlightReport:
        return self.flight.report

    @property
    def phase(self) -> Phase:
        return self.flight.phase

    @phase.setter
    def phase(self, value: Phase) -> None:
        self.flight.phase = value

    @property
    def state(self) -> State:
        """The newest state estimate (NED)."""
        return self.reader.state

    @property
    def design(self) -> Design:
        return self.flight.design

    @property
    def design0(self) -> Design:
        return self.flight.design0

    @property
    def references(self) -> list[np.ndarray]:
        return self.flight.references

    @property
    def frame(self):
        return self.flight.frame

    @property
    def x0(self) -> np.ndarray:
        return self.flight.x0

    @property
    def x0_ned(self) -> np.ndarray:
        return self.flight.x0_ned

    @property
    def dt_ms(self) -> int:
        return self.flight.dt_ms

    @property
    def u_lo(self) -> np.ndarray:
        """U's lower bound, paper axes (m/s²); a mission may widen it (the excitation flies its own amplitude)."""
        return self.flight.u_lower

    @u_lo.setter
    def u_lo(self, value) -> None:
        self.flight.u_lower = np.asarray(value, dtype=float)

    @property
    def u_hi(self) -> np.ndarray:
        return self.flight.u_upper

    @u_hi.setter
    def u_hi(self, value) -> None:
        self.flight.u_upper = np.asarray(value, dtype=float)

    @property
    def ground_d(self) -> float | None:
        return self.flight.ground_d

    @ground_d.setter
    def ground_d(self, value: float | None) -> None:
        self.flight.ground_d = value

    @property
    def sp_mode(self) -> SetpointMode:
        return self.control.sp_mode

    @property
    def home_amsl_m(self) -> float | None:
        return self.reader.home_amsl_m

    @property
    def stale_drops(self) -> int:
        return self.reader.stale_drops

    # ------------------------------------------------------------------ checks
    def preflight_check(self) -> None:
        """Refuse (FlightRefused) before anything is armed when the flight cannot start safely: every
        reference admissible (inside X shrunk by the tube), x0 inside X_N for the first reference."""
        flight = self.flight
        d = flight.design
        for r in flight.references:
            try:
                d.check_reference(r)
            except ValueError as exc:
                raise FlightRefused(str(exc)) from None
        r0 = flight.references[0]
        flight.design0 = d if np.allclose(r0, d.reference) else d.with_reference(r0)
        x0_rel = paper_state_relative(flight.x0, r0)
        if not flight.design0.contains_initial_state(x0_rel):
            raise FlightRefused(
                f"x0 = {tuple(round(float(v), 3) for v in flight.x0)} (paper axes; relative to the reference "
                f"{tuple(float(v) for v in r0)}: {tuple(round(float(v), 3) for v in x0_rel)}) is outside X_N, "
                "the set the tube MPC can start from: refusing before arming; choose an x0 inside X_N "
                "(see `offboard design`)")

    # ------------------------------------------------------------------ events
    def event(self, text: str) -> None:
        self.flight.event(text)

    def abort(self, reason: Outcome | str, message: str) -> None:
        """End the flight for ``reason`` (an Outcome: stale_state, left_offboard, interrupted, error, ...);
        idempotent."""
        self.flight.abort(reason, message)

    def interrupt(self) -> None:
        """Ctrl-C: stop the MPC, zero acceleration, Hold/Brake, exit with a clear message."""
        self.abort(Outcome.INTERRUPTED, "interrupted by the operator: stopping the MPC and commanding "
                   + hold_mode(self.link.vehicle.autopilot))

    def safe_accel(self, u) -> tuple[float, float, float]:
        """u (paper axes) -> NED acceleration, finite and inside U (a non-finite u becomes zero)."""
        return self.flight.safe_accel(u)

    # ---------------------------------------------------- runtime commands (e.g. from MQTT)
    def refuse_reason(self, kind: str, reference=None) -> str | None:
        """Why a runtime command cannot be applied now (None: it can)."""
        if kind in ("reference", "land") and self.phase != Phase.TUBE:
            return f"only in the tube phase (now {self.phase})"
        if kind == "reference":
            try:
                self.design.check_reference(np.asarray(reference, dtype=float))
            except ValueError as exc:
                return str(exc)
        if kind == "hold" and self.phase in (Phase.CONNECT, Phase.STARTUP, Phase.LANDED, Phase.STOPPED):
            return f"nothing to hold (phase {self.phase})"
        return None

    def request_reference(self, r) -> None:
        """Regulate to r (paper axes about the scenario origin) from the next boundary on, for hold_s."""
        self.tube.pending_reference = np.asarray(r, dtype=float).reshape(3)

    def request_land(self) -> None:
        """End the tube phase at the next boundary, then land."""
        self.tube.land_requested = True

    def request_hold(self) -> None:
        """Stop the MPC, zero acceleration, Hold/Brake (like Ctrl-C, but the agent reports "hold")."""
        self.abort(Outcome.HOLD, "Hold requested: stopping the MPC and commanding "
                   + hold_mode(self.link.vehicle.autopilot))

    # ------------------------------------------------- the context the autopilot sequences and missions use
    def has_state(self) -> bool:
        return self.reader.has_state()

    def state_age_s(self) -> float:
        return self.reader.state_age_s()

    async def wait_state(self, pred, timeout_vehicle_s: float, what: str, wall_timeout_s: float | None = None) -> bool:
        """Until ``pred(state)`` holds (offboard.agent.reader.StateReader.wait_state)."""
        return await self.reader.wait_state(pred, timeout_vehicle_s, what, wall_timeout_s)

    async def wait_until(self, pred, vehicle_s: float, wall_s: float | None = None) -> bool:
        """Until ``pred()`` holds, checked on every message (StateReader.wait_until)."""
        return await self.reader.wait_until(pred, vehicle_s, wall_s)

    async def vehicle_sleep(self, seconds: float) -> None:
        """``seconds`` of vehicle time (StateReader.vehicle_sleep)."""
        await self.reader.vehicle_sleep(seconds)

    async def wait_vehicle_time(self, seconds: float) -> None:
        await self.reader.wait_vehicle_time(seconds)

    def stream_silent(self) -> None:
        """No setpoint at all from the next boundary on."""
        self.control.stream_silent()

    def stream_hold(self, pos_ned=None) -> None:
        """A position setpoint: ``pos_ned``, or where the vehicle is at the next boundary."""
        self.control.stream_hold(pos_ned)

    def set_awaiting(self, text: str) -> None:
        """What the live status line says is awaited; each new kind of wait is also logged once."""
        self.awaiting = text
        stage = text.split(":", 1)[0]
        if text.startswith("awaiting") and stage != self._awaiting_stage:
            self.event(text)
        self._awaiting_stage = stage if text else ""

    def note_refusal(self, what: str, reason: str) -> None:
        key = f"{what}: {reason}"
        self.report.refusals[key] = self.report.refusals.get(key, 0) + 1
        if self.report.refusals[key] == 1:
            self.event(f"{what} refused by the autopilot: {reason} (trying again)")

    def status_line(self) -> str:
        v, st = self.link.vehicle, self.state
        p = st.pos
        s = f"[{self.phase:>9}] {v.mode or '?':>8} {'ARMED' if v.armed else 'disarmed':>8} " \
            f"t={max(st.time_boot_ms, v.vehicle_ms, 0) / 1000:7.2f}s NED=({p[0]:+6.2f},{p[1]:+6.2f},{p[2]:+6.2f})"
        if self.awaiting:
            s += f" {self.awaiting}"
        elif self.tube.last_step is not None and self.phase in MPC_PHASES:
            _, x_rel, res = self.tube.last_step
            s += f" |e|={np.linalg.norm(x_rel[0::2]):.3f}m tube={res.tube_distance:+.3f} " \
                 f"solve={res.solve_time_s * 1e3:.2f}ms {res.status}"
        return s

    # ------------------------------------------------- the steps every mission uses
    async def start_up(self):
        """Heartbeat, the autopilot's sequence, the streams, a valid local position estimate (the live status
        says what is awaited). Returns (sequence, the readiness deadline: arming must be accepted by then)."""
        link, cfg = self.link, self.cfg
        self.phase = Phase.CONNECT
        self.set_awaiting(f"awaiting the autopilot's heartbeat on {link.url}")
        v = await link.wait_heartbeat(cfg.heartbeat_timeout_s or cfg.ready_timeout_s)
        self.set_awaiting("")
        self.report.autopilot = v.autopilot
        self.event(f"connected: system {v.system}, {v.autopilot}, mode {v.mode}, "
                    f"{'armed' if v.armed else 'disarmed'}")
        seq = self.sequence = sequence_for(v.autopilot, self)
        self.phase = Phase.STARTUP
        if seq.silent_until_airborne:
            self.stream_silent()
        else:
            self.stream_hold()  # PX4: a live position stream from the start (OFFBOARD needs one)
        deadline = Deadline(self, cfg.ready_timeout_s)
        self.stopped_streams = await request_streams(self.link, self.cfg, self.dt_ms, self.reader.odometry,
                                                     self.event, seq.stream_requests())
        await seq.wait_ready(deadline)
        return seq, deadline

    def is_airborne(self) -> bool:
        v = self.link.vehicle
        return v.armed and (v.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                                               mavlink.MAV_LANDED_STATE_LANDING)
                            or (v.landed_state == 0 and self.state.pos[2] < -0.3))

    def mark_ready(self) -> None:
        """Arming accepted (or an airborne vehicle picked up): the report's time to ready."""
        self.report.ready_wall_s = time.monotonic() - self.flight.t0
        self.report.ready_boot_ms = max(self.link.vehicle.vehicle_ms, self.state.time_boot_ms)

    def release_control(self) -> None:
        """From now on the autopilot has the vehicle (its own LAND): leaving offboard control is no abort."""
        self.flight.releasing = True

    async def land_and_wait(self, failure: type[Exception] = LinkError) -> None:
        """Hand the vehicle to the autopilot's own landing and wait until it is down (disarmed, landed state
        on ground, or at the ground height and still), then release the autopilot's mode; `failure` (e.g.
        LinkError) is raised when it is not down within the landing timeout."""
        seq, link, cfg = self.sequence, self.link, self.cfg
        if seq is None:
            raise failure("cannot land: the autopilot is not known yet (no heartbeat)")
        self.release_control()
        await seq.land()
        self.phase = Phase.LAND
        self.event("landing")
        ground = self.flight.ground_d if self.flight.ground_d is not None else 0.0
        ok = await self.wait_state(
            lambda s: (not link.vehicle.armed) or link.vehicle.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            or (s.pos[2] > ground - 0.05 and abs(s.vel[2]) < 0.05),
            cfg.land_timeout_s, "landing")
        if not ok:
            raise failure(f"not landed within {cfg.land_timeout_s:g} s")
        self.phase = Phase.LANDED
        await seq.release()
        self.event("landed")

    def _start_tasks(self) -> list:
        return [asyncio.create_task(self.reader.run(), name="reader"),
                asyncio.create_task(self.control.run(), name="control"),
                asyncio.create_task(self.streamer.run(), name="streamer"),
                asyncio.create_task(self.supervisor.run(), name="supervisor")]

    @contextlib.asynccontextmanager
    async def tasks_running(self):
        """The reader, control, streamer and supervisor tasks without the mission: for driving an autopilot
        sequence (offboard.autopilots) step by step. Yields the agent."""
        self.link.defer_commands = self.cfg.commands_at_boundaries
        tasks = self._start_tasks()
        try:
            yield self
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def run(self) -> FlightReport:
        """Fly the whole sequence; always returns a report (outcome says how it ended)."""
        self.preflight_check()
        t_start = time.monotonic()
        self.link.defer_commands = self.cfg.commands_at_boundaries
        tasks = self._start_tasks()
        mission = asyncio.create_task(self.mission.fly(self), name="mission")
        aborted = asyncio.create_task(self.flight.aborted.wait(), name="abort")
        try:
            done, _ = await asyncio.wait([mission, aborted, *tasks], return_when=asyncio.FIRST_COMPLETED)
            def failed(t):
                return t.done() and not t.cancelled() and t.exception() is not None

            if mission in done and not mission.cancelled() and not failed(mission) and self.flight.abort_reason is None:
                pass
            else:
                if failed(mission):
                    exc = mission.exception()
                    kind = Outcome.REFUSED if isinstance(exc, FlightRefused) else \
                        Outcome.NOT_READY if isinstance(exc, NotReady) else Outcome.ERROR
                    self.abort(kind, str(exc) if kind == Outcome.REFUSED else f"flight stopped: {exc}")
                for t in tasks:
                    if failed(t):
                        self.abort(Outcome.ERROR, f"internal error in {t.get_name()}: {t.exception()!r}")
                mission.cancel()
                try:
                    await mission
                except (asyncio.CancelledError, Exception):
                    pass
                self.report.outcome = self.flight.abort_reason or Outcome.ERROR
                try:
                    async with asyncio.timeout(10.0):
                        await safe_stop(self.flight, self.state, self.streamer, self.report.outcome)
                except TimeoutError:
                    self.event("the safe stop did not finish within 10 s")
            if self.stopped_streams and self.link.vehicle.system:
                try:
                    async with asyncio.timeout(5.0):
                        await restore_streams(self.link, self.stopped_streams, self.event)
                except (TimeoutError, LinkError):
                    self.event("could not restore the streams stopped for the flight within 5 s")
        finally:
            for t in (mission, aborted, *tasks):
                t.cancel()
            await asyncio.gather(mission, aborted, *tasks, return_exceptions=True)
            if self.steplog is not None:
                self.steplog.close()
        rep = self.report
        rep.wall_s = time.monotonic() - t_start
        rep.autopilot = rep.autopilot or self.link.vehicle.autopilot
        rep.counters.update(dict(self.link.counters), stale_drops=self.stale_drops, resent=self.streamer.resent)
        rep.link = self.link.stats.as_dict()
        if rep.lpn:
            rep.first_boot_ms, rep.last_boot_ms = rep.lpn[0][0], rep.lpn[-1][0]
            rep.last_state = (self.state.time_boot_ms, self.state.wall_s)
        if rep.tube_start_ms is not None and rep.tube_end_ms is None:
            last = self.tube.last_step
            rep.tube_end_ms = last[0] if last else rep.tube_start_ms
        return rep
