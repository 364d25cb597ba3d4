"""The documented safe action for an abort: what the agent commands when a flight ends early.

  left_offboard      nothing more: the pilot or a failsafe has the vehicle (the streamer stops at once)
  never connected    nothing to command
  in the MPC phases  zero acceleration, then Hold (PX4) / Brake (ArduPilot), confirmed from the heartbeat
  armed otherwise    a position setpoint where the vehicle is (the autopilot's own position control holds it),
                     then Hold / Brake while the agent was commanding it, or on Ctrl-C / a Hold request in the air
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
    if phase in COMMANDING_PHASES or (reason in (Outcome.INTERRUPTED, Outcome.HOLD) and airborne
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
