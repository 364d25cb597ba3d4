"""The offboard agent: flies a tube MPC over a MAVLink `Link`, one asyncio task per concern.

Tasks (all explicit, all cancelled cleanly on exit):
  reader      (offboard.agent_reader) takes the link's messages; keeps only the newest state estimate by the
              vehicle's time and wakes the control task when vehicle time crosses the next dt boundary;
              answers every TIMESYNC request
  control     (offboard.agent_control, offboard.agent_tube) answers every boundary state: silence, a position
              setpoint for the autopilot's own position control (hold, the transit to the start point), or in
              the tube phase the mission's acceleration (a TubeMPC / ModifiedTubeMPC step); every acceleration
              sent is finite and inside U
  streamer    (offboard.agent_stream) sends each new setpoint at once, stamped with the answered state's
              time_boot_ms, and re-sends the last one at `setpoint_rate_hz` (>= 10 Hz) in between
  supervisor  stale state (no fresh estimate within `stale_timeout_s` wall seconds), tlog flushing, status
  mission     the flight (offboard.agent_mission.TubeMission by default; any offboard.agent_types.Mission):
              the autopilot's own sequence (offboard.autopilots), the transit, the tube phase, the landing

Safety: a stale state stops the MPC, commands zero acceleration, then Hold; an infeasible QP uses the
controller's safe fallback and says so; a vehicle that leaves OFFBOARD (GUIDED on ArduPilot) is not fought:
the agent stops commanding and reports. Ctrl-C (``interrupt()``) commands zero acceleration and Hold (PX4) /
Brake (ArduPilot).

The flight's record is a FlightReport (offboard.agent_report); a flight with any MPC step outside Z or
residual outside W ends "completed, tube NOT held on N steps (...)".

Frames: the controller's state is the paper's (p_x, v_x, p_y, v_y, p_z, v_z), z up, relative to the
current reference; the wire is local NED (offboard.frames).

Importable from here as before: Agent, AgentConfig, FlightRefused, FlightReport, Record, State,
SetpointStreamer, TubeMission, default_reference_ned, outcome_line, COMMANDING_PHASES.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.agent_config import AgentConfig, default_reference_ned
from offboard.agent_control import ControlMixin
from offboard.agent_mission import TubeMission
from offboard.agent_reader import ReaderMixin, State
from offboard.agent_report import FlightReport, Record, outcome_line
from offboard.agent_stream import SetpointStreamer
from offboard.agent_tube import TubeMixin
from offboard.agent_types import Design, Mission
from offboard.autopilots.base import Deadline, NotReady, sequence_for
from offboard.errors import FlightRefused
from offboard.frames import ReferenceFrame, paper_state_relative
from offboard.link import Link, LinkError
from offboard.vocab import COMMANDING_PHASES, MPC_PHASES, Outcome, Phase, hold_mode

__all__ = ["Agent", "AgentConfig", "COMMANDING_PHASES", "FlightRefused", "FlightReport", "Record", "SetpointStreamer",
           "State", "TubeMission", "default_reference_ned", "outcome_line"]


class Agent(ReaderMixin, ControlMixin, TubeMixin):
    """Flies one flight over ``link`` (opened by the caller) with ``design`` (a TubeDesign, or any
    offboard.agent_types.Design); ``mission`` says what the flight does (default: TubeMission, the tube MPC
    over the references). The reader, control and tube parts live in offboard.agent_reader,
    offboard.agent_control and offboard.agent_tube."""

    def __init__(self, link: Link, design: Design, config: AgentConfig | None = None, steplog=None,
                 mission: Mission | None = None):
        self.link = link
        self.design = design
        self.design0 = design  # the design for the first reference (set by preflight_check)
        self.cfg = config or AgentConfig()
        self.steplog = steplog
        self.mission: Mission = mission if mission is not None else TubeMission()
        sc = design.scenario
        self.dt_ms = int(round(sc.dt * 1000))
        self.x0 = np.asarray(sc.x0, dtype=float)
        refs = self.cfg.references if self.cfg.references else [np.asarray(sc.reference, dtype=float)]
        self.references = [np.asarray(r, dtype=float).reshape(3) for r in refs]
        ref_ned = self.cfg.reference_ned or default_reference_ned(self.x0, self.cfg.altitude_m)
        self.frame = ReferenceFrame((float(ref_ned[0]), float(ref_ned[1]), float(ref_ned[2])))
        self.x0_ned = self.frame.paper_position_to_ned(self.x0[0::2])  # the start point's position, NED
        self.u_lo = np.asarray(sc.u_lower, dtype=float)
        self.u_hi = np.asarray(sc.u_upper, dtype=float)
        self.report = FlightReport(controller=self.cfg.controller, reference_ned=self.frame.reference_ned)
        self.report.references_ned = [tuple(self.frame.paper_position_to_ned(r)) for r in self.references]
        self.phase = Phase.CONNECT
        self.streamer = SetpointStreamer(link, self.cfg.setpoint_rate_hz, copies=self.cfg.setpoint_copies)
        self.sequence = None           # the autopilot's sequence (offboard.autopilots), once the heartbeat is in
        self.awaiting = ""             # what the live status says is awaited
        self.ground_d = None           # NED down of the ground where the vehicle was armed (None: picked up)
        self._awaiting_stage = ""
        self._abort_reason = None
        self._abort_event = asyncio.Event()
        self._releasing = False        # True once the vehicle is handed to its own LAND mode
        self._t0 = time.monotonic()
        self._init_reader()
        self._init_control()
        self._init_tube()
        if self.cfg.timesync_probe_hz and self.cfg.timesync_probe_hz > 0:
            link.timesync_probe_hz = float(self.cfg.timesync_probe_hz)

    # ------------------------------------------------------------------ checks
    def preflight_check(self) -> None:
        """Refuse (FlightRefused) before anything is armed when the flight cannot start safely: every
        reference admissible (inside X shrunk by the tube), x0 inside X_N for the first reference."""
        d = self.design
        for r in self.references:
            try:
                d.check_reference(r)
            except ValueError as exc:
                raise FlightRefused(str(exc)) from None
        r0 = self.references[0]
        self.design0 = d if np.allclose(r0, d.reference) else d.with_reference(r0)
        x0_rel = paper_state_relative(self.x0, r0)
        if not self.design0.contains_initial_state(x0_rel):
            raise FlightRefused(
                f"x0 = {tuple(round(float(v), 3) for v in self.x0)} (paper axes; relative to the reference "
                f"{tuple(float(v) for v in r0)}: {tuple(round(float(v), 3) for v in x0_rel)}) is outside X_N, "
                "the set the tube MPC can start from: refusing before arming; choose an x0 inside X_N "
                "(see `offboard design`)")

    # ------------------------------------------------------------------ events
    def _event(self, text: str) -> None:
        self.report.events.append((time.monotonic() - self._t0, text))
        if self.cfg.log is not None:
            self.cfg.log(text)

    def abort(self, reason: Outcome | str, message: str) -> None:
        """End the flight for ``reason`` (an Outcome: stale_state, left_offboard, interrupted, error, ...);
        idempotent."""
        if self._abort_reason is None:
            self._abort_reason = Outcome(reason)
            if reason == Outcome.LEFT_OFFBOARD:
                self.streamer.stop()  # not one more setpoint: the pilot/failsafe has the vehicle
            self.report.message = message
            if reason in (Outcome.REFUSED, Outcome.NOT_READY):  # the caller says it, once (one line, nothing was flown)
                self.report.events.append((time.monotonic() - self._t0, message))
            else:
                self._event(message)
            self._abort_event.set()

    def interrupt(self) -> None:
        """Ctrl-C: stop the MPC, zero acceleration, Hold/Brake, exit with a clear message."""
        self.abort(Outcome.INTERRUPTED, "interrupted by the operator: stopping the MPC and commanding "
                   + hold_mode(self.link.vehicle.autopilot))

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
        self._pending_reference = np.asarray(r, dtype=float).reshape(3)

    def request_land(self) -> None:
        """End the tube phase at the next boundary, then land."""
        self._land_requested = True

    def request_hold(self) -> None:
        """Stop the MPC, zero acceleration, Hold/Brake (like Ctrl-C, but the agent reports "hold")."""
        self.abort(Outcome.HOLD, "Hold requested: stopping the MPC and commanding "
                   + hold_mode(self.link.vehicle.autopilot))

    # ------------------------------------------------- the context the autopilot sequences use
    # (and from offboard.agent_reader: state, has_state, state_age_s, wait_state, wait_until, vehicle_sleep;
    #  from offboard.agent_control: stream_silent, stream_hold)
    @property
    def home_amsl_m(self):
        return self._home_amsl_m

    def event(self, text: str) -> None:
        self._event(text)

    def set_awaiting(self, text: str) -> None:
        """What the live status line says is awaited; each new kind of wait is also logged once."""
        self.awaiting = text
        stage = text.split(":", 1)[0]
        if text.startswith("awaiting") and stage != self._awaiting_stage:
            self._event(text)
        self._awaiting_stage = stage if text else ""

    def note_refusal(self, what: str, reason: str) -> None:
        key = f"{what}: {reason}"
        self.report.refusals[key] = self.report.refusals.get(key, 0) + 1
        if self.report.refusals[key] == 1:
            self._event(f"{what} refused by the autopilot: {reason} (trying again)")

    # -------------------------------------------------------------- supervisor
    async def _supervisor(self) -> None:
        last_flush = last_status = time.monotonic()
        while True:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            st = self.state
            if st.time_boot_ms >= 0 and now - st.wall_s > self.cfg.stale_timeout_s and \
                    self.phase not in (Phase.CONNECT, Phase.STARTUP, Phase.LANDED):
                self.abort(Outcome.STALE_STATE, f"stale state: no LOCAL_POSITION_NED for {now - st.wall_s:.2f} s "
                           f"(> {self.cfg.stale_timeout_s:g} s): MPC stopped, zero acceleration, then Hold")
            if now - last_flush >= 0.25:
                self.link.expire_texts()  # a chunked text whose last chunk never came
                self._log_new_texts()
                if self.link.tlog is not None:
                    self.link.tlog.flush()
                last_flush = now
            if self.cfg.status is not None and now - last_status >= 0.25:
                last_status = now
                self.cfg.status(self.status_line())

    def status_line(self) -> str:
        v, st = self.link.vehicle, self.state
        p = st.pos
        s = f"[{self.phase:>9}] {v.mode or '?':>8} {'ARMED' if v.armed else 'disarmed':>8} " \
            f"t={max(st.time_boot_ms, v.vehicle_ms, 0) / 1000:7.2f}s NED=({p[0]:+6.2f},{p[1]:+6.2f},{p[2]:+6.2f})"
        if self.awaiting:
            s += f" {self.awaiting}"
        elif self._last_step is not None and self.phase in MPC_PHASES:
            _, x_rel, res = self._last_step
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
        self._event(f"connected: system {v.system}, {v.autopilot}, mode {v.mode}, "
                    f"{'armed' if v.armed else 'disarmed'}")
        seq = self.sequence = sequence_for(v.autopilot, self)
        self.phase = Phase.STARTUP
        if seq.silent_until_airborne:
            self.stream_silent()
        else:
            self.stream_hold()  # PX4: a live position stream from the start (OFFBOARD needs one)
        deadline = Deadline(self, cfg.ready_timeout_s)
        await self._request_streams(seq.stream_requests())
        await seq.wait_ready(deadline)
        return seq, deadline

    def is_airborne(self) -> bool:
        v = self.link.vehicle
        return v.armed and (v.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                                               mavlink.MAV_LANDED_STATE_LANDING)
                            or (v.landed_state == 0 and self.state.pos[2] < -0.3))

    def mark_ready(self) -> None:
        """Arming accepted (or an airborne vehicle picked up): the report's time to ready."""
        self.report.ready_wall_s = time.monotonic() - self._t0
        self.report.ready_boot_ms = max(self.link.vehicle.vehicle_ms, self.state.time_boot_ms)

    def release_control(self) -> None:
        """From now on the autopilot has the vehicle (its own LAND): leaving offboard control is no abort."""
        self._releasing = True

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
        ground = self.ground_d if self.ground_d is not None else 0.0
        ok = await self.wait_state(
            lambda s: (not link.vehicle.armed) or link.vehicle.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            or (s.pos[2] > ground - 0.05 and abs(s.vel[2]) < 0.05),
            cfg.land_timeout_s, "landing")
        if not ok:
            raise failure(f"not landed within {cfg.land_timeout_s:g} s")
        self.phase = Phase.LANDED
        await seq.release()
        self.event("landed")

    def target_rate_hz(self) -> float:
        """The POSITION_TARGET_LOCAL_NED rate to ask for: the input changes once per control period, so two echoes
        a period see every setpoint's value (the state stream's 50 Hz would send 2.5 times the frames for nothing)."""
        if self.cfg.target_rate_hz is not None:
            return float(self.cfg.target_rate_hz)
        return min(self.cfg.state_rate_hz, max(10.0, 2000.0 / self.dt_ms))

    async def _request_streams(self, extra=()) -> None:
        L = self.link
        want = [(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.cfg.state_rate_hz),
                (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, self.target_rate_hz()),
                *([(mavlink.MAVLINK_MSG_ID_ODOMETRY, self.cfg.state_rate_hz)] if self._odometry else []),
                (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
                (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0), *extra]
        for msg_id, hz in want:
            if not await L.set_message_interval(msg_id, hz):
                name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else msg_id
                self._event(f"the vehicle refused SET_MESSAGE_INTERVAL for {name} at {hz:g} Hz")
        if self.cfg.quiet_streams:  # high-rate streams the agent never reads: off (half the traffic of a PX4 link)
            for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                           mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
                           *([] if self._odometry else [mavlink.MAVLINK_MSG_ID_ODOMETRY])):
                await L.set_message_interval(msg_id, 0)  # refused (not streamed anyway): fine

    # ---------------------------------------------------------------- run/stop
    async def _safe_stop(self, reason: Outcome) -> None:
        """The documented safe action for an abort."""
        v = self.link.vehicle
        phase = self.phase
        self.link.defer_commands = False  # the safe action must not wait for a boundary
        self.link.flush_deferred()
        if reason == Outcome.LEFT_OFFBOARD:
            self.streamer.stop()
            return
        self.phase = Phase.STOPPED
        if not v.system or self.state.time_boot_ms < 0:
            self.streamer.stop()  # never connected: nothing to command
            return
        if phase in MPC_PHASES:
            self.streamer.publish(self.state.time_boot_ms, (0.0, 0.0, 0.0))
        elif v.armed:  # outside the tube phase the autopilot's own position control holds it where it is
            self.streamer.publish_position(self.state.time_boot_ms, self.state.pos)
        airborne = v.armed and v.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND
        if phase in COMMANDING_PHASES or (reason in (Outcome.INTERRUPTED, Outcome.HOLD) and airborne
                                          and phase not in (Phase.LANDED, Phase.LAND)):
            target = hold_mode(v.autopilot)
            try:
                await self.link.hold()
                self._event(f"vehicle commanded to {target}")
                deadline = time.monotonic() + 2.0  # confirm from the vehicle's heartbeat (1 Hz)
                while v.mode != target and time.monotonic() < deadline:  # noqa: ASYNC110 - polled for <= 2 s
                    await asyncio.sleep(0.02)
                self._event(f"vehicle in {target}" if v.mode == target else
                            f"{target} accepted but not yet shown in the heartbeat (mode {v.mode})")
            except LinkError as exc:
                self._event(f"could not command {target}: {exc}")
        self.streamer.stop()

    def _start_tasks(self) -> list:
        return [asyncio.create_task(self._reader(), name="reader"),
                asyncio.create_task(self._control(), name="control"),
                asyncio.create_task(self.streamer.run(), name="streamer"),
                asyncio.create_task(self._supervisor(), name="supervisor")]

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
        aborted = asyncio.create_task(self._abort_event.wait(), name="abort")
        try:
            done, _ = await asyncio.wait([mission, aborted, *tasks], return_when=asyncio.FIRST_COMPLETED)
            def failed(t):
                return t.done() and not t.cancelled() and t.exception() is not None

            if mission in done and not mission.cancelled() and not failed(mission) and self._abort_reason is None:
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
                self.report.outcome = self._abort_reason or Outcome.ERROR
                try:
                    async with asyncio.timeout(10.0):
                        await self._safe_stop(self.report.outcome)
                except TimeoutError:
                    self._event("the safe stop did not finish within 10 s")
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
            rep.tube_end_ms = self._last_step[0] if self._last_step else rep.tube_start_ms
        return rep
