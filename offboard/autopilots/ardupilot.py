"""ArduPilot (Copter): GUIDED, arm, MAV_CMD_NAV_TAKEOFF (height above home), and NO setpoint at all until
the height is reached (in GUIDED any SET_POSITION_TARGET_LOCAL_NED ends the take-off and the vehicle
follows it); then position setpoints; LAND mode to land.

Readiness, as ArduCopter 4.7 SITL shows it: the SITL boots when a client connects on TCP; it sends
LOCAL_POSITION_NED only once the EKF origin is set and it uses GPS (~41 s), with EKF_STATUS_REPORT flags
gaining POS_HORIZ_* and losing CONST_POS_MODE, GPS_GLOBAL_ORIGIN and HOME_POSITION once the origin is set;
before that arming fails with "PreArm: ..." texts. It arms in GUIDED (not in LAND, RTL, BRAKE or AUTO).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.autopilots.base import REPORT_WAIT_S, AutopilotSequence, Deadline, estimate_flags_ok, flags_text
from offboard.vocab import Phase

MODE_TIMEOUT_S = 10.0


class ArduPilotSequence(AutopilotSequence):
    name = "ArduPilot"
    offboard_mode = "GUIDED"
    silent_until_airborne = True

    def stream_requests(self) -> list[tuple[int, float]]:
        return [(mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2.0), (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
                (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0.5)]

    def estimate_ready(self) -> tuple[bool, str]:
        v = self.vehicle
        waits = []
        if not self.ctx.has_state():
            waits.append("no LOCAL_POSITION_NED yet" + ("" if v.origin_seen else " (EKF origin not set)"))
        if v.ekf_flags is None and self.ctx.has_state() and self.ctx.state_age_s() < REPORT_WAIT_S:
            waits.append("no EKF_STATUS_REPORT yet")
        elif not estimate_flags_ok(v.ekf_flags):
            waits.append(f"EKF_STATUS_REPORT flags {flags_text(v.ekf_flags)}")
        return not waits, "; ".join(waits)

    def arming_allowed_mode(self) -> str | None:
        return None if self.link.in_mode("GUIDED") else "GUIDED"

    async def prepare_arming(self, deadline: Deadline) -> None:
        if not self.link.in_mode("GUIDED"):
            self.ctx.event(f"mode {self.vehicle.mode}: switching to GUIDED")
            await self.set_mode("GUIDED", deadline)

    async def take_off(self, height_m: float, target_d: float) -> None:
        ctx = self.ctx
        ctx.phase = Phase.TAKEOFF
        ctx.stream_silent()  # any setpoint now would end ArduPilot's take-off
        await self.retry_command("take-off", mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height_m,
                                 deadline=Deadline(ctx, MODE_TIMEOUT_S), took=self.climbing)
        ctx.event(f"taking off to {height_m:.2f} m above the ground")
        await self.wait_altitude(height_m, target_d)

    async def enter_offboard(self) -> None:
        ctx = self.ctx
        ctx.phase = Phase.OFFBOARD
        if not self.link.in_mode("GUIDED"):
            await self.set_mode("GUIDED", Deadline(ctx, MODE_TIMEOUT_S))
        ctx.stream_hold()  # the take-off is over: from now on position setpoints (GUIDED follows the newest)

    async def land(self) -> None:
        self.ctx.phase = Phase.LAND  # from now on the autopilot has the vehicle (leaving GUIDED is expected)
        self.ctx.stream_hold()  # until ArduPilot takes the command: hold here, not at an older point
        await self.set_mode("LAND", Deadline(self.ctx, MODE_TIMEOUT_S))
