"""The telemetry streams the agent asks the vehicle for (MAV_CMD_SET_MESSAGE_INTERVAL), at start-up.

  LOCAL_POSITION_NED        the state, at ``state_rate_hz`` (and ODOMETRY too with ``state_source="odometry"``)
  POSITION_TARGET_LOCAL_NED the input's echo (the input check), two a control period (``target_rate_hz``)
  EXTENDED_SYS_STATE        the landed state, 5 Hz
  GLOBAL_POSITION_INT       home's altitude, 5 Hz
  + what the autopilot's sequence asks for (offboard.autopilots)

With ``quiet_streams``, the high-rate streams the agent never reads (ATTITUDE, ATTITUDE_QUATERNION, HIGHRES_IMU,
ODOMETRY) are asked to stop: half the traffic of a PX4 link.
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
                          extra: Iterable[tuple[int, float]] = ()) -> None:
    """Ask for the streams (see the module docstring); a refusal is said as an event, never a failure."""
    want = [(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, cfg.state_rate_hz),
            (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, target_rate_hz(cfg, dt_ms)),
            *([(mavlink.MAVLINK_MSG_ID_ODOMETRY, cfg.state_rate_hz)] if odometry else []),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0), *extra]
    for msg_id, hz in want:
        if not await link.set_message_interval(msg_id, hz):
            name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else msg_id
            event(f"the vehicle refused SET_MESSAGE_INTERVAL for {name} at {hz:g} Hz")
    if cfg.quiet_streams:
        for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                       mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, *([] if odometry else [mavlink.MAVLINK_MSG_ID_ODOMETRY])):
            await link.set_message_interval(msg_id, 0)  # refused (not streamed anyway): fine
