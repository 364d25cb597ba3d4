"""The simulated autopilot's setpoint intake: SET_POSITION_TARGET_LOCAL_NED checked and kept as a `Setpoint`.

Job: which setpoints are accepted (target ids, frame, type_mask, finite and sane values) and what is kept of
them (NaN on an ignored axis; body-aligned velocity/acceleration turned into NED); a rejection is said in a
rate-limited STATUSTEXT. Following the kept setpoint is sim/autopilot_control.py's job.
"""

from __future__ import annotations

import math

import numpy as np

from sim.autopilot_base import (
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_SEVERITY_WARNING,
    AutopilotBase,
    M,
    Setpoint,
)
from sim.modes import Flavour

# Setpoint sanity bounds (NED, SI): a used field beyond these is refused as absurd ("Setpoint rejected: absurd
# value", STATUSTEXT rate-limited), like NaN/inf. Far beyond any multirotor (10 g, 100 m/s, 10 km, two turns).
SETPOINT_POS_MAX_M = 10_000.0      # |x|, |y|, |z| of a position setpoint about the local origin
SETPOINT_VEL_MAX_MPS = 100.0       # |v| (Euclidean norm of the used components)
SETPOINT_ACCEL_MAX_MPS2 = 100.0    # |a| (Euclidean norm of the used components)
SETPOINT_YAW_MAX_RAD = 4 * math.pi
SETPOINT_YAW_RATE_MAX_RPS = 20.0

# SET_POSITION_TARGET_*.type_mask bits (set = ignore)
POS_IGNORE = (M.POSITION_TARGET_TYPEMASK_X_IGNORE, M.POSITION_TARGET_TYPEMASK_Y_IGNORE,
              M.POSITION_TARGET_TYPEMASK_Z_IGNORE)
VEL_IGNORE = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE, M.POSITION_TARGET_TYPEMASK_VY_IGNORE,
              M.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
ACC_IGNORE = (M.POSITION_TARGET_TYPEMASK_AX_IGNORE, M.POSITION_TARGET_TYPEMASK_AY_IGNORE,
              M.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
FORCE_SET = M.POSITION_TARGET_TYPEMASK_FORCE_SET
YAW_IGNORE, YAW_RATE_IGNORE = M.POSITION_TARGET_TYPEMASK_YAW_IGNORE, M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


class SetpointIntake(AutopilotBase):
    """SET_POSITION_TARGET_LOCAL_NED into `setpoint`."""

    def setpoint_local_ned(self, msg_time_boot_ms: int, target_system: int, target_component: int, frame: int,
                           type_mask: int, pos, vel, acc, yaw: float, yaw_rate: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED. Returns True if accepted; a rejection is said in STATUSTEXT (rate-limited)."""
        reason = ""
        if target_system not in (0, self.system_id) or target_component not in (0, self.component_id):
            reason = f"Setpoint rejected: target {target_system}/{target_component}"
        elif type_mask & FORCE_SET:
            reason = "Setpoint rejected: force setpoint unsupported"
        elif frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED):
            reason = f"Setpoint rejected: frame {frame} unsupported"
        if not reason:
            P = np.array([np.nan if type_mask & b else float(x) for b, x in zip(POS_IGNORE, pos, strict=True)])
            V = np.array([np.nan if type_mask & b else float(x) for b, x in zip(VEL_IGNORE, vel, strict=True)])
            A = np.array([np.nan if type_mask & b else float(x) for b, x in zip(ACC_IGNORE, acc, strict=True)])
            Y = None if type_mask & YAW_IGNORE else float(yaw)
            YR = None if type_mask & YAW_RATE_IGNORE else float(yaw_rate)
            used = [x for b, x in zip(POS_IGNORE + VEL_IGNORE + ACC_IGNORE, list(pos) + list(vel) + list(acc),
                                      strict=True)
                    if not type_mask & b]
            used += [v for v in (Y, YR) if v is not None]
            if not all(math.isfinite(float(x)) for x in used):
                reason = "Setpoint rejected: NaN or infinite value"
            elif _absurd(P, V, A, Y, YR):
                reason = "Setpoint rejected: absurd value " + _absurd(P, V, A, Y, YR)
            elif np.isnan(P).all() and np.isnan(V).all() and np.isnan(A).all():
                reason = "Setpoint rejected: no position, velocity or accel"
            elif np.isfinite(P).any() and frame == MAV_FRAME_BODY_NED:
                reason = "Setpoint rejected: body-frame position unsupported"
        if reason:
            self.counters.setpoints_rejected += 1
            key = reason.split(":")[1].split()[0]
            self._say_limited(reason if key == "absurd" else key, MAV_SEVERITY_WARNING, reason)  # absurd: per field
            return False
        if frame == MAV_FRAME_BODY_NED:  # body-aligned (yaw only) velocity/acceleration
            c, s = math.cos(self.quad.euler[2]), math.sin(self.quad.euler[2])
            Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            V = np.where(np.isnan(V), np.nan, Rz @ np.nan_to_num(V))
            A = np.where(np.isnan(A), np.nan, Rz @ np.nan_to_num(A))
        if self.flavour == Flavour.ARDUPILOT and self.guided_takeoff:
            # ArduCopter: any guided target ends NAV_TAKEOFF and is flown from here (on the ground: it stays there)
            self.guided_takeoff = False
            self.hold_point = np.array(self.quad.position_ned, dtype=float)
        accel_only = None
        if np.isnan(P).all() and np.isnan(V).all() and np.isfinite(A).all():
            accel_only = (float(A[0]), float(A[1]), float(A[2]))
        self.setpoint = Setpoint(self.now_us, int(msg_time_boot_ms), P, V, A, Y, YR, accel_only)
        self.counters.setpoints_accepted += 1
        if self.flies_setpoints:
            self.guided_stopped = False
            if Y is not None:
                self.yaw_sp = Y
        return True


def _absurd(P, V, A, Y, YR) -> str:
    """Which used setpoint field is beyond the sanity bounds ("" if none); NaN components are unused."""
    if np.nanmax(np.abs(P), initial=0.0) > SETPOINT_POS_MAX_M:
        return "pos"
    if math.sqrt(np.nansum(np.square(V))) > SETPOINT_VEL_MAX_MPS:
        return "vel"
    if math.sqrt(np.nansum(np.square(A))) > SETPOINT_ACCEL_MAX_MPS2:
        return "accel"
    if Y is not None and abs(Y) > SETPOINT_YAW_MAX_RAD:
        return "yaw"
    if YR is not None and abs(YR) > SETPOINT_YAW_RATE_MAX_RPS:
        return "yaw rate"
    return ""
