"""PX4: position setpoints streamed from the start (PX4 enters OFFBOARD only with a live stream), arm in a
mode that allows it (not AUTO.LAND / AUTO.RTL), MAV_CMD_NAV_TAKEOFF (AMSL altitude), hold the reached point
with position setpoints, OFFBOARD; MAV_CMD_NAV_LAND.

Readiness, as PX4 v1.15 shows it: LOCAL_POSITION_NED flows from boot, but EKF2 has no horizontal solution
for ~30 s (ESTIMATOR_STATUS flags without POS_HORIZ_*, CONST_POS_MODE set); HEARTBEAT system_status stays
UNINIT and SYS_STATUS lacks the pre-arm-check health bit until then, and arming is answered
TEMPORARILY_REJECTED with "Arming denied: Resolve system health failures first" (two STATUSTEXT chunks).
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.autopilots.base import REPORT_WAIT_S, AutopilotSequence, Deadline, estimate_flags_ok, flags_text
from offboard.vocab import Phase

PREARM_BIT = mavlink.MAV_SYS_STATUS_PREARM_CHECK
NO_ARMING_MODES = ("LAND", "RTL")          # PX4 refuses to arm in AUTO.LAND / AUTO.RTL
MODE_TIMEOUT_S = 10.0                        # vehicle seconds for a mode change in flight


class Px4Sequence(AutopilotSequence):
    name = "PX4"
    offboard_mode = "OFFBOARD"
    silent_until_airborne = False

    def estimate_ready(self) -> tuple[bool, str]:
        v = self.vehicle
        waits = []
        if not self.ctx.has_state():
            waits.append("no LOCAL_POSITION_NED yet")
        if v.estimator_flags is None and self.ctx.state_age_s() < REPORT_WAIT_S:
            waits.append("no ESTIMATOR_STATUS yet")  # PX4 streams it at 1 Hz: wait for one before trusting
        elif not estimate_flags_ok(v.estimator_flags):
            waits.append(f"ESTIMATOR_STATUS flags {flags_text(v.estimator_flags)}")
        ready = not waits
        if v.system_status in (mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_BOOT, mavlink.MAV_STATE_CALIBRATING):
            waits.append(f"HEARTBEAT state {mavlink.enums['MAV_STATE'][v.system_status].name[10:]}")
        if v.sensors_health is not None and not v.sensors_health & PREARM_BIT:
            waits.append("SYS_STATUS pre-arm checks failing")
        return ready, "; ".join(waits)

    def arming_allowed_mode(self) -> str | None:
        return "HOLD" if self.vehicle.mode in NO_ARMING_MODES else None

    async def take_off(self, height_m: float, target_d: float) -> None:
        ctx = self.ctx
        ctx.phase = Phase.TAKEOFF
        home = ctx.home_amsl_m
        alt = (home + height_m) if home is not None else math.nan
        await self.retry_command("take-off", mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                                 alt, deadline=Deadline(ctx, MODE_TIMEOUT_S), took=self.climbing)
        ctx.event(f"taking off to {height_m:.2f} m above the ground")
        await self.wait_altitude(height_m, target_d)

    async def enter_offboard(self) -> None:
        ctx = self.ctx
        ctx.stream_hold()  # hold the point reached, with PX4's own position control, then switch
        await ctx.vehicle_sleep(ctx.cfg.pre_offboard_stream_s)
        ctx.phase = Phase.OFFBOARD
        await self.set_mode("OFFBOARD", Deadline(ctx, MODE_TIMEOUT_S))

    async def land(self) -> None:
        ctx = self.ctx
        ctx.phase = Phase.LAND  # from now on the autopilot has the vehicle (leaving OFFBOARD is expected)
        ctx.stream_hold()  # until PX4 takes the command: hold here, not at an older point
        await self.retry_command("landing", mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan,
                                 math.nan, deadline=Deadline(ctx, MODE_TIMEOUT_S),
                                 took=lambda: self.link.in_mode("LAND")
                                 or self.vehicle.landed_state == mavlink.MAV_LANDED_STATE_LANDING)
