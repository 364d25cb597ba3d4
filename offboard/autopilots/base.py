"""The common part of the autopilot sequences: readiness, commands retried while the autopilot refuses them
(with its own reason, from its reassembled STATUSTEXT), deadlines counted in vehicle time with a wall-time
backstop (so that retries are paced the same at 1x real time and against a fast lockstep vehicle).

The context (the agent, offboard.agent.Agent) gives a sequence:
  link, cfg, state, phase (settable, an offboard.vocab.Phase), report, ground_d, home_amsl_m
  has_state()                          a LOCAL_POSITION_NED (or ODOMETRY) stream exists
  state_age_s()                        vehicle seconds since the first state (0 without one)
  set_awaiting(text)                   what the live status line says is awaited ("" when nothing)
  event(text)                          a log line
  wait_state(pred, vehicle_s, what)    until pred(state) holds on a new state (False after vehicle_s)
  wait_until(pred, vehicle_s, wall_s)  until pred() holds, checked on every message (False on timeout)
  vehicle_sleep(s)                     s seconds of vehicle time (a wall backstop of 3 x s + 5 s: a silent vehicle)
  stream_silent()                      no setpoints at all (lockstep boundaries answered by TIMESYNC replies)
  stream_hold(pos_ned=None)            a position setpoint (default: where the vehicle is now), re-sent
"""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.link.commands import CommandRejected
from offboard.link.transport import LinkError
from offboard.vocab import Phase

RETRY_RESULTS = (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED)
RETRY_EVERY_S = 1.0  # vehicle seconds between tries of a refused command
REPORT_WAIT_S = 2.5  # vehicle seconds of state stream after which an estimator report that never came is
                     # taken as not streamed (the state stream itself is then the evidence)

# ESTIMATOR_STATUS (PX4) and EKF_STATUS_REPORT (ArduPilot) share these bits (ESTIMATOR_STATUS_FLAGS)
EST_VEL_HORIZ = mavlink.ESTIMATOR_VELOCITY_HORIZ
EST_POS_HORIZ_REL = mavlink.ESTIMATOR_POS_HORIZ_REL
EST_POS_HORIZ_ABS = mavlink.ESTIMATOR_POS_HORIZ_ABS
EST_CONST_POS_MODE = mavlink.ESTIMATOR_CONST_POS_MODE
EST_BAD = mavlink.ESTIMATOR_GPS_GLITCH | mavlink.ESTIMATOR_ACCEL_ERROR


class NotReady(LinkError):
    """The autopilot did not become ready (or kept refusing) within the deadline; the message names its reason."""


def result_name(result: int) -> str:
    e = mavlink.enums["MAV_RESULT"]
    return e[result].name.replace("MAV_RESULT_", "") if result in e else str(result)


def estimate_flags_ok(flags: int | None) -> bool:
    """Horizontal velocity and position valid, not in constant-position mode, no glitch."""
    if flags is None:
        return True  # the autopilot does not report it: the state stream itself is the evidence
    return bool(flags & EST_VEL_HORIZ) and bool(flags & (EST_POS_HORIZ_REL | EST_POS_HORIZ_ABS)) \
        and not flags & EST_CONST_POS_MODE and not flags & EST_BAD


def flags_text(flags: int) -> str:
    names = [n.replace("ESTIMATOR_", "").lower() for v, n in
             ((EST_VEL_HORIZ, "ESTIMATOR_VEL_HORIZ"), (EST_POS_HORIZ_REL, "ESTIMATOR_POS_HORIZ_REL"),
              (EST_POS_HORIZ_ABS, "ESTIMATOR_POS_HORIZ_ABS"), (EST_CONST_POS_MODE, "ESTIMATOR_CONST_POS_MODE"))
             if flags & v]
    ok = estimate_flags_ok(flags)
    return f"0x{flags:04x} ({', '.join(names) or 'none'}{'' if ok else ': no horizontal solution yet'})"


class Deadline:
    """Passed when ``seconds`` of vehicle time OR of wall time have gone by since it was made."""

    def __init__(self, ctx, seconds: float):
        self.ctx = ctx
        self.seconds = float(seconds)
        self.wall0 = time.monotonic()
        self.vehicle0 = ctx.link.vehicle.vehicle_ms

    def elapsed_s(self) -> float:
        wall = time.monotonic() - self.wall0
        vms = self.ctx.link.vehicle.vehicle_ms
        if self.vehicle0 < 0 and vms >= 0:
            self.vehicle0 = vms  # the vehicle's clock became known only now: count from here
        veh = (vms - self.vehicle0) / 1000.0 if self.vehicle0 >= 0 and vms >= self.vehicle0 else 0.0
        return max(wall, veh)

    def passed(self) -> bool:
        return self.elapsed_s() >= self.seconds

    def remaining_s(self) -> float:
        return max(0.0, self.seconds - self.elapsed_s())


class AutopilotSequence:
    """Start-up, take-off, enter offboard control, land, release: the steps the agent runs, in order.
    Subclasses (px4.Px4Sequence, ardupilot.ArduPilotSequence) say how their autopilot does each one."""

    name = "autopilot"
    offboard_mode = ""               # the mode in which the agent commands the vehicle
    silent_until_airborne = False    # no setpoint at all until the take-off has reached its height

    def __init__(self, ctx):
        self.ctx = ctx
        self.link = ctx.link
        self.arming_tries = 0
        self.last_reason = ""

    # ------------------------------------------------------------------ helpers
    @property
    def vehicle(self):
        return self.link.vehicle

    def stream_requests(self) -> list[tuple[int, float]]:
        """(message id, Hz) to ask for with SET_MESSAGE_INTERVAL besides the agent's own."""
        return []

    def estimate_ready(self) -> tuple[bool, str]:
        """(ready, what is still awaited) for a valid local position estimate."""
        raise NotImplementedError

    def arming_allowed_mode(self) -> str | None:
        """The mode to switch to before arming (None: the current one allows it)."""
        return None

    def _reason_since(self, wall0: float) -> str:
        """The autopilot's newest warning-or-worse text received since wall0 (else any text, else "")."""
        texts = [t for w, t in self.vehicle.texts if w >= wall0]
        bad = [t for t in texts if t.severity <= mavlink.MAV_SEVERITY_WARNING]
        pick = bad or texts
        return pick[-1].text if pick else ""

    async def retry_command(self, what: str, command: int, *params: float, deadline: Deadline,
                            until=None, confirm_s: float = 3.0, count_arming: bool = False, took=None) -> int:
        """Send ``command`` until the autopilot accepts it (and, with ``until``, until until() holds, e.g. the
        heartbeat shows the new mode), trying again every RETRY_EVERY_S vehicle seconds while it answers
        TEMPORARILY_REJECTED, DENIED or FAILED. Returns the number of tries. Raises NotReady at the deadline
        with the autopilot's own last reason, CommandRejected on any other refusal. When every ACK is lost, the
        vehicle's own telemetry is the truth: ``until`` (or ``took``, a check for that case only, e.g. the
        vehicle climbing after a take-off) holding means the command took."""
        ctx = self.ctx
        tries = 0
        while True:
            tries += 1
            if count_arming:
                self.arming_tries = tries
            wall0 = time.monotonic()
            try:
                result = await self.link.command_once(command, *params)
            except LinkError:
                # every ACK lost (a lossy link): the HEARTBEAT (armed flag, mode) is the truth of whether it took
                check = took or until
                if check is not None and (check() or await ctx.wait_until(check, 3.0, 4.0)):  # 1 Hz heartbeats
                    ctx.event(f"{what}: no COMMAND_ACK came, but the vehicle's heartbeat shows it took")
                    ctx.set_awaiting("")
                    return tries
                raise
            if result == mavlink.MAV_RESULT_ACCEPTED:
                if until is None or until() or await ctx.wait_until(until, confirm_s, confirm_s + 2.0):
                    ctx.set_awaiting("")
                    return tries
                reason = f"accepted, but the heartbeat still shows {self.vehicle.mode or '?'}"
            elif result in RETRY_RESULTS:
                # the autopilot says why in a STATUSTEXT sent with (or just before) the ACK
                await ctx.wait_until(lambda wall0=wall0: bool(self._reason_since(wall0)), 0.2, 0.3)
                reason = self._reason_since(wall0) or result_name(result)
                ctx.note_refusal(what, reason)
            else:
                raise CommandRejected(command, result)
            self.last_reason = reason
            ctx.set_awaiting(f"{what}: {self.name} refused {tries}x ({result_name(result)}): {reason}")
            if deadline.passed():
                raise NotReady(f"{what}: {self.name} still refuses after {deadline.elapsed_s():.0f} s and {tries} "
                               f"tries; its reason: \"{reason}\"")
            await ctx.vehicle_sleep(min(RETRY_EVERY_S, max(0.05, deadline.remaining_s())))

    async def set_mode(self, name: str, deadline: Deadline) -> int:
        cmd, params = self.link.mode_command(name)
        return await self.retry_command(f"mode {name}", cmd, *params, deadline=deadline,
                                        until=lambda: self.link.in_mode(name))

    # ------------------------------------------------------------------ the steps
    async def wait_ready(self, deadline: Deadline) -> None:
        """A valid local position estimate (the live status says what is still awaited)."""
        ctx = self.ctx
        while True:
            ok, awaited = self.estimate_ready()
            if ok:
                ctx.set_awaiting("")
                return
            ctx.set_awaiting(f"awaiting a valid local position estimate: {awaited}")
            if deadline.passed():
                text = self._reason_since(0.0)
                raise NotReady(f"no valid local position estimate from {self.name} within {deadline.seconds:g} s "
                               f"({awaited})" + (f"; its last text: \"{text}\"" if text else "")
                               + "; raise --ready-timeout if it is still starting")
            await ctx.wait_until(lambda: self.estimate_ready()[0], min(1.0, deadline.remaining_s() + 0.05),
                                 min(1.0, deadline.remaining_s() + 0.05))

    async def prepare_arming(self, deadline: Deadline) -> None:
        mode = self.arming_allowed_mode()
        if mode is not None:
            self.ctx.event(f"mode {self.vehicle.mode}: switching to {mode}, where {self.name} can arm")
            await self.set_mode(mode, deadline)

    async def arm(self, deadline: Deadline) -> int:
        self.ctx.phase = Phase.ARM
        tries = await self.retry_command("arming", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, deadline=deadline,
                                         until=lambda: self.vehicle.armed, count_arming=True)
        return tries

    async def take_off(self, height_m: float, target_d: float) -> None:
        raise NotImplementedError

    def climbing(self) -> bool:
        """The vehicle is 0.2 m above where it was armed, or its landed state says it is taking off or in the air:
        a take-off took (the truth when its ACK is lost)."""
        ctx, v = self.ctx, self.vehicle
        if v.landed_state in (mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_IN_AIR):
            return True
        ground = ctx.ground_d
        return ground is not None and ctx.has_state() and float(ctx.state.pos[2]) < ground - 0.2

    async def wait_altitude(self, height_m: float, target_d: float) -> None:
        ctx = self.ctx
        ctx.set_awaiting(f"take-off to {height_m:.2f} m")
        ok = await ctx.wait_state(lambda s: abs(s.pos[2] - target_d) < 0.2 and abs(s.vel[2]) < 0.25,
                                  ctx.cfg.takeoff_timeout_s, "take-off")
        ctx.set_awaiting("")
        if not ok:
            raise LinkError(f"take-off did not reach {height_m:.2f} m in {ctx.cfg.takeoff_timeout_s:g} s "
                            f"(at {-(ctx.state.pos[2] - (ctx.ground_d or 0.0)):.2f} m, mode {self.vehicle.mode})")

    async def enter_offboard(self) -> None:
        raise NotImplementedError

    async def pick_up(self) -> None:
        """An airborne vehicle: hold where it is and take offboard control (no arming, no take-off)."""
        await self.enter_offboard()

    async def land(self) -> None:
        raise NotImplementedError

    async def release(self) -> None:
        """After landing: wait for the autopilot's own disarm, else disarm."""
        ctx = self.ctx
        if self.vehicle.armed:
            await ctx.wait_until(lambda: not self.vehicle.armed, 3.0, 5.0)
        if self.vehicle.armed:
            try:
                await self.link.arm(False)
            except LinkError as exc:
                ctx.event(f"disarm: {exc}")


def finite(x) -> bool:
    return all(math.isfinite(float(v)) for v in x)
