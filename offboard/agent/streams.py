"""The telemetry streams the agent asks the vehicle for (MAV_CMD_SET_MESSAGE_INTERVAL), at start-up.

  LOCAL_POSITION_NED        the state, at ``state_rate_hz`` (and ODOMETRY too with ``state_source="odometry"``)
  POSITION_TARGET_LOCAL_NED the input's echo (the input check), two a control period (``target_rate_hz``)
  EXTENDED_SYS_STATE        the landed state, 5 Hz
  GLOBAL_POSITION_INT       home's altitude, 5 Hz
  + what the autopilot's sequence asks for (offboard.autopilots)

With ``quiet_streams``, the high-rate streams the agent never reads (ATTITUDE, ATTITUDE_QUATERNION, HIGHRES_IMU,
ODOMETRY) are asked to stop: half the traffic of a PX4 link. An autopilot applies the interval to the MAVLink
instance the command came in on (PX4, ArduPilot, the bundled vehicle), so a ground station on another link keeps
its streams; one behind the same instance (mavlink-router, a shared radio) would lose them, so at the end of
the flight ``restore_streams`` asks for each stream that was stopped at its default rate again (interval 0).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink

if TYPE_CHECKING:
    from offboard.agent.config import AgentConfig
    from offboard.link.connection import Link


def target_rate_hz(cfg: AgentConfig, dt_ms: int) -> float:
    """The POSITION_TARGET_LOCAL_NED rate to ask for: the input changes once per control period, so two echoes
    a period see every setpoint's value (the state stream's 50 Hz would send 2.5 times the frames for nothing)."""
    if cfg.target_rate_hz is not None:
        return float(cfg.target_rate_hz)
    return min(cfg.state_rate_hz, max(10.0, 2000.0 / dt_ms))


async def request_streams(link: Link, cfg: AgentConfig, dt_ms: int, odometry: bool, event: Callable[[str], None],
                          extra: Iterable[tuple[int, float]] = ()) -> list[int]:
    """Ask for the streams (see the module docstring); a refusal is said as an event, never a failure. Returns
    the ids of the streams the vehicle stopped at our request (for restore_streams)."""
    want = [(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, cfg.state_rate_hz),
            (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, target_rate_hz(cfg, dt_ms)),
            *([(mavlink.MAVLINK_MSG_ID_ODOMETRY, cfg.state_rate_hz)] if odometry else []),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0), *extra]
    for msg_id, hz in want:
        if not await link.set_message_interval(msg_id, hz):
            name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else msg_id
            event(f"the vehicle refused SET_MESSAGE_INTERVAL for {name} at {hz:g} Hz")
    stopped = []
    if cfg.quiet_streams:
        for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                       mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, *([] if odometry else [mavlink.MAVLINK_MSG_ID_ODOMETRY])):
            if await link.set_message_interval(msg_id, 0):  # refused (not streamed anyway): fine
                stopped.append(msg_id)
    return stopped


async def restore_streams(link: Link, stopped: Iterable[int], event: Callable[[str], None]) -> None:
    """The streams ``request_streams`` stopped, at the vehicle's default rate again (interval 0), said once."""
    back: list[str] = []
    refused: list[str] = []
    for msg_id in stopped:
        name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else str(msg_id)
        (back if await link.default_message_interval(msg_id) else refused).append(name)
    if back:
        event(f"streams stopped for the flight back at their default rates: {', '.join(back)}")
    if refused:
        event(f"could not restore the default rate of {', '.join(refused)} (no COMMAND_ACK)")
