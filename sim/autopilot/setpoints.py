"""The simulated autopilot's setpoint intake: SET_POSITION_TARGET_LOCAL_NED checked and kept as a `Setpoint`.

Job: which setpoints are accepted (target ids, frame, type_mask, finite and sane values) and what is kept of
them (NaN on an ignored axis; body-aligned velocity/acceleration turned into NED); a rejection is counted and said
in a rate-limited STATUSTEXT. What the autopilot does with the kept setpoint is the mode machine's
(sim/autopilot/autopilot.py); following it is sim/autopilot/control.py's job.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.autopilot.counters import AutopilotCounters
from sim.autopilot.numbers import MAV_FRAME_BODY_NED, MAV_FRAME_LOCAL_NED, MAV_SEVERITY_WARNING, M
from sim.autopilot.status_texts import StatusTexts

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


@dataclass
class Setpoint:
    """An offboard/guided setpoint in NED (NaN entries: not controlled on that axis)."""

    received_us: int
    time_boot_ms: int
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw: float | None
    yaw_rate: float | None
    accel_only: tuple[float, float, float] | None = None  # set when only accelerations are given, all 3 axes

    @property
    def kind(self) -> str:
        if np.isfinite(self.position).any():
            return "position"
        if np.isfinite(self.velocity).any():
            return "velocity"
        return "acceleration"


class SetpointIntake:
    """SET_POSITION_TARGET_LOCAL_NED into a `Setpoint` (or a rejection, counted and said)."""

    def __init__(self, quad, texts: StatusTexts, counters: AutopilotCounters, system_id: int, component_id: int):
        self.quad = quad  # its heading turns body-aligned setpoints into NED
        self.texts = texts
        self.counters = counters
        self.system_id = system_id
        self.component_id = component_id

    def take(self, now_us: int, msg_time_boot_ms: int, target_system: int, target_component: int,
             frame: int, type_mask: int, pos, vel, acc, yaw: float, yaw_rate: float) -> Setpoint | None:
        """The setpoint to keep, or None: rejected (counted, said in a STATUSTEXT,
        rate-limited per reason)."""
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
            kind = reason if key == "absurd" else key  # absurd: rate-limited per field
            self.texts.say_limited(kind, MAV_SEVERITY_WARNING, reason, now_us)
            return None
        if frame == MAV_FRAME_BODY_NED:  # body-aligned (yaw only) velocity/acceleration
            c, s = math.cos(self.quad.euler[2]), math.sin(self.quad.euler[2])
            Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            V = np.where(np.isnan(V), np.nan, Rz @ np.nan_to_num(V))
            A = np.where(np.isnan(A), np.nan, Rz @ np.nan_to_num(A))
        accel_only = None
        if np.isnan(P).all() and np.isnan(V).all() and np.isfinite(A).all():
            accel_only = (float(A[0]), float(A[1]), float(A[2]))
        self.counters.setpoints_accepted += 1
        return Setpoint(now_us, int(msg_time_boot_ms), P, V, A, Y, YR, accel_only)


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
