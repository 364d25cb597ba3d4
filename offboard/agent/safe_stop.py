"""The documented safe action for an abort: what the agent commands when a flight ends early.

  left_offboard      nothing more: the pilot or a failsafe has the vehicle (the streamer stops at once)
  never connected    nothing to command
  in the MPC phases  zero acceleration, then Hold (PX4) / Brake (ArduPilot), confirmed from the heartbeat
  armed otherwise    a position setpoint where the vehicle is (the autopilot's own position control holds it),
                     then Hold / Brake while the agent was commanding it, or on Ctrl-C / a Hold request in the air
  armed on the ground  (a flight that gave up after arming, e.g. every COMMAND_ACK of the take-off lost) disarm,
                     confirmed from the HEARTBEAT's armed flag (the truth when an ACK is lost): never left armed
                     and idle on the ground because of us
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.link.transport import LinkError
from offboard.vocab import COMMANDING_PHASES, MPC_PHASES, Outcome, Phase, hold_mode

if TYPE_CHECKING:
    from offboard.agent.flight import FlightState
    from offboard.agent.reader import State
    from offboard.agent.streamer import SetpointStreamer


async def safe_stop(flight: FlightState, state: State, streamer: SetpointStreamer, reason: Outcome) -> None:
    """Command the safe action for ``reason`` (see the module docstring); the streamer is stopped at the end."""
    link = flight.link
    v = link.vehicle
    phase = flight.phase
    link.defer_commands = False  # the safe action must not wait for a boundary
    link.flush_deferred()
    if reason == Outcome.LEFT_OFFBOARD:
        streamer.stop()
        return
    flight.phase = Phase.STOPPED
    if not v.system or state.time_boot_ms < 0:
        streamer.stop()  # never connected: nothing to command
        return
    if phase in MPC_PHASES:
        streamer.publish(state.time_boot_ms, (0.0, 0.0, 0.0))
    elif v.armed:  # outside the tube phase the autopilot's own position control holds it where it is
        streamer.publish_position(state.time_boot_ms, state.pos)
    airborne = v.armed and v.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND
    if v.armed and on_ground(flight, state) and phase not in (Phase.LAND, Phase.LANDED):
        await disarm_confirmed(flight)  # on the ground, a Hold would leave it armed and idle
    elif phase in COMMANDING_PHASES or (reason in (Outcome.INTERRUPTED, Outcome.HOLD) and airborne
                                        and phase not in (Phase.LANDED, Phase.LAND)):
        target = hold_mode(v.autopilot)
        try:
            await link.hold()
            flight.event(f"vehicle commanded to {target}")
            deadline = time.monotonic() + 2.0  # confirm from the vehicle's heartbeat (1 Hz)
            while v.mode != target and time.monotonic() < deadline:  # noqa: ASYNC110 - polled for <= 2 s
                await asyncio.sleep(0.02)
            flight.event(f"vehicle in {target}" if v.mode == target else
                         f"{target} accepted but not yet shown in the heartbeat (mode {v.mode})")
        except LinkError as exc:
            flight.event(f"could not command {target}: {exc}")
    streamer.stop()


def on_ground(flight: FlightState, state: State) -> bool:
    """The vehicle is on the ground: its EXTENDED_SYS_STATE says so, or (none yet) it is within 0.3 m of where
    it was armed and not moving vertically."""
    v = flight.link.vehicle
    if v.landed_state:
        return v.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    ground = flight.ground_d
    return ground is not None and state.time_boot_ms >= 0 and abs(float(state.pos[2]) - ground) < 0.3 \
        and abs(float(state.vel[2])) < 0.2


async def disarm_confirmed(flight: FlightState, confirm_s: float = 3.0) -> bool:
    """Disarm, and confirm it from the vehicle's HEARTBEAT (its armed flag is the truth when the ACK is lost):
    the command is sent again until the heartbeat shows the vehicle disarmed, for at most ``confirm_s`` s. Says
    which it was."""
    link = flight.link
    v = link.vehicle
    deadline = time.monotonic() + confirm_s
    while v.armed and time.monotonic() < deadline:
        try:
            await link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, retries=0, timeout_s=0.5)
        except LinkError:
            pass  # no ACK: the heartbeat says whether it took
        end = min(deadline, time.monotonic() + 1.2)  # a heartbeat comes at 1 Hz
        while v.armed and time.monotonic() < end:  # noqa: ASYNC110 - polled for <= 1.2 s
            await asyncio.sleep(0.02)
    if v.armed:
        flight.event("the vehicle is still ARMED on the ground: disarm was not confirmed by its heartbeat within "
                     f"{confirm_s:g} s; its own auto-disarm is the backstop")
        return False
    flight.event("disarmed on the ground (confirmed by the vehicle's heartbeat): the flight gave up after arming")
    return True
