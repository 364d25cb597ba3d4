"""What the link sends on its own or for every control step: our HEARTBEAT, TIMESYNC requests (for the
latency and clock map in ``link.stats``) and replies, and the position or acceleration setpoints (NED).
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # mavutil's connections frame MAVLink 2; before mavutil is imported

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.link.receive import LinkReceiver  # noqa: E402

TYPE_MASK_ACCEL = 0x0C3F  # ignore position, velocity, yaw, yaw rate: acceleration-only setpoint
TYPE_MASK_POSITION = 0x0DF8  # ignore velocity, acceleration, yaw, yaw rate: position-only setpoint


class LinkSender(LinkReceiver):
    """The sending side of a Link: heartbeat and TIMESYNC loops, setpoints, single messages."""

    def __init__(self, url: str, *, heartbeat_hz: float = 1.0, **receiver: Any):
        super().__init__(url, **receiver)
        self.heartbeat_hz = heartbeat_hz
        self.timesync_probe_hz = 0.0  # our own TIMESYNC requests for the latency and clock map (0: none)
        self._hb_task: asyncio.Task | None = None
        self._probe_task: asyncio.Task | None = None
        self._last_own_heartbeat = 0.0

    def send(self, msg) -> None:
        self.mav.send(msg)

    def send_heartbeat(self) -> None:
        self._last_own_heartbeat = time.monotonic()
        self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_hz
        while True:
            await asyncio.sleep(max(0.0, self._last_own_heartbeat + period - time.monotonic()))
            if time.monotonic() - self._last_own_heartbeat >= period * 0.999:
                self.send_heartbeat()

    def send_timesync_probe(self) -> None:
        """Our own TIMESYNC request (tc1 = 0, ts1 = our monotonic clock, ns): the vehicle's reply gives one round
        trip (LinkStats)."""
        ts1 = max(1, time.monotonic_ns())
        self.mav.send(mavlink.MAVLink_timesync_message(0, ts1))
        self.stats.probe_sent(ts1, self.last_tx_ns)

    async def _probe_loop(self) -> None:
        while True:
            hz = self.timesync_probe_hz
            if not (hz and hz > 0):
                await asyncio.sleep(0.2)
                continue
            await asyncio.sleep(1.0 / hz)
            if self.vehicle.system and (self._peer is not None or self.kind not in ("udpin", "udpout")):
                self.send_timesync_probe()

    def vehicle_time_s(self) -> float | None:
        """The vehicle's clock now (s), from the TIMESYNC round trips; None while unknown."""
        return self.stats.vehicle_time_s()

    def send_accel_setpoint(self, time_boot_ms: int, accel_ned) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 0x0C3F: a kinematic NED acceleration.
        A non-finite acceleration is never sent (counted ``setpoints_refused_nonfinite``; the agent's own
        _safe_accel already makes every command finite and inside U)."""
        if not all(math.isfinite(float(a)) for a in accel_ned[:3]):
            self.counters["setpoints_refused_nonfinite"] += 1
            return
        v = self.vehicle
        self.mav.send(mavlink.MAVLink_set_position_target_local_ned_message(
            int(time_boot_ms) & 0xFFFFFFFF, v.system, v.component, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_ACCEL,
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(accel_ned[0]), float(accel_ned[1]), float(accel_ned[2]), 0.0, 0.0))

    def send_position_setpoint(self, time_boot_ms: int, pos_ned) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 0x0DF8: a NED position (m) for the
        autopilot's own position control (velocity, acceleration and yaw ignored). Never non-finite."""
        if not all(math.isfinite(float(p)) for p in pos_ned[:3]):
            self.counters["setpoints_refused_nonfinite"] += 1
            return
        v = self.vehicle
        self.mav.send(mavlink.MAVLink_set_position_target_local_ned_message(
            int(time_boot_ms) & 0xFFFFFFFF, v.system, v.component, mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION,
            float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def send_timesync_reply(self, ts1: int) -> None:
        """The standard TIMESYNC reply to a request (tc1 = 0): tc1 = our monotonic clock in ns (never 0),
        ts1 echoed."""
        self.mav.send(mavlink.MAVLink_timesync_message(max(1, time.monotonic_ns()), int(ts1)))
        self.counters["timesync_replies"] += 1
