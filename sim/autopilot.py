"""Autopilot behaviour as PX4 (or ArduPilot copter) shows it over MAVLink: modes, arming, commands, setpoints.

The autopilot turns flight modes and offboard/guided setpoints into the vehicle's inputs: a kinematic NED
acceleration setpoint (gravity excluded, negative z is up) and a yaw setpoint for `Quadrotor.step`.
It knows MAVLink numbers (commands, custom modes, type_mask bits) but does no I/O: the vehicle process
(sim/app.py, sim/dispatch.py) decodes messages, calls the handlers here, and sends the acks and STATUSTEXTs queued in
`events`.

Frames: everything here is NED (local origin at the start position's ground point), SI units.
Times: `now_us` is sim time in microseconds (sim/clock.py).

Modes and their wire numbers: sim/modes.py (pymavlink's PX4 and ArduCopter tables); MAVLink numbers
(MAV_CMD_*, MAV_RESULT_*, ...) are the dialect's own constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from sim.modes import (
    ARDUPILOT_MODES,
    PX4_MODES,
    PX4_RC_MAIN_MODES,
    Flavour,
    Mode,
    ardupilot_mode,
    mavlink,
    px4_custom_mode,
    px4_decode_custom_mode,
    px4_main_name,
    px4_mode,
)
from sim.params_mavlink import ParamTable

if TYPE_CHECKING:
    from sim.startup import Startup

GRAVITY = 9.80665
TICK_S = 0.01  # the autopilot's control period (sim/app.py calls update() at 100 Hz)

# MAVLink numbers: the dialect's own (re-exported here for the app and the tests)
M = mavlink
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED = M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED
MAV_RESULT_FAILED = M.MAV_RESULT_FAILED
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED = M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED
MAV_SEVERITY_CRITICAL, MAV_SEVERITY_WARNING = M.MAV_SEVERITY_CRITICAL, M.MAV_SEVERITY_WARNING
MAV_SEVERITY_NOTICE, MAV_SEVERITY_INFO = M.MAV_SEVERITY_NOTICE, M.MAV_SEVERITY_INFO
MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_ARDUPILOTMEGA = M.MAV_AUTOPILOT_PX4, M.MAV_AUTOPILOT_ARDUPILOTMEGA
FORCE_DISARM_MAGIC = 21196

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

# modes that hold a position point
_HOLDING = frozenset((Mode.POSCTL, Mode.HOLD, Mode.LOITER, Mode.BRAKE))
# HEARTBEAT base_mode flags per mode
_MANUAL_INPUT = frozenset((Mode.POSCTL, Mode.ALT_HOLD, Mode.LOITER, Mode.STABILIZE))
_GUIDED = frozenset((Mode.POSCTL, Mode.HOLD, Mode.TAKEOFF, Mode.RTL, Mode.LAND, Mode.OFFBOARD, Mode.GUIDED,
                     Mode.LOITER, Mode.BRAKE))
_AUTO = frozenset((Mode.HOLD, Mode.TAKEOFF, Mode.RTL, Mode.LAND, Mode.OFFBOARD))


class RtlPhase(StrEnum):
    """Return to launch: climb to the return altitude, fly home at it, land there."""

    NONE = ""
    CLIMB = "climb"
    RETURN = "return"
    LAND = "land"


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


@dataclass
class Event:
    """A STATUSTEXT to send."""

    severity: int
    text: str


@dataclass
class AutopilotCounters:
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    commands: int = 0
    commands_denied: int = 0
    commands_unsupported: int = 0
    failsafes: int = 0


class Autopilot:
    """PX4-like (flavour "px4") or ArduPilot-copter-like (flavour "ardupilot") flight modes for a Quadrotor."""

    def __init__(self, quad, params: ParamTable, flavour: str = "px4", system_id: int = 1, component_id: int = 1):
        if flavour not in tuple(Flavour):
            raise ValueError(f"autopilot flavour must be 'px4' or 'ardupilot', not {flavour!r}")
        self.quad = quad
        self.params = params
        self.flavour = Flavour(flavour)
        self.system_id = system_id
        self.component_id = component_id
        self.mode = Mode.HOLD if self.flavour == Flavour.PX4 else Mode.STABILIZE
        self.events: list[Event] = []
        self.counters = AutopilotCounters()
        self.setpoint: Setpoint | None = None
        self.home_ned = np.array(quad.position_ned, dtype=float)
        self.hold_point = np.array(quad.position_ned, dtype=float)
        self.yaw_sp = float(quad.euler[2])
        self.takeoff_target_ned: np.ndarray | None = None
        self.guided_takeoff = False
        self.guided_stopped = False
        self.rtl_phase = RtlPhase.NONE
        self.battery_remaining = 1.0
        self.armed_since_us: int | None = None
        self.landed_since_us: int | None = 0
        self.has_flown = False
        self.now_us = 0
        self._last_reject_text_us: dict[str, int] = {}
        self.speed_limit_mps: float | None = None
        self.startup: Startup | None = None  # set by the app: estimator readiness; None: ready at once

    # ---------------------------------------------------------------- state for telemetry
    @property
    def armed(self) -> bool:
        return bool(self.quad.armed)

    @property
    def custom_mode(self) -> int:
        if self.flavour == Flavour.PX4:
            return px4_custom_mode(*PX4_MODES[self.mode])
        return ARDUPILOT_MODES[self.mode]

    @property
    def base_mode(self) -> int:
        flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in _MANUAL_INPUT:
            flags |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in _GUIDED:
            flags |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode in _AUTO:
            flags |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            flags |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    @property
    def system_status(self) -> int:
        return M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY

    @property
    def landed_state(self) -> int:
        if self.quad.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode == Mode.TAKEOFF or self.guided_takeoff:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode == Mode.LAND or (self.mode == Mode.RTL and self.rtl_phase == RtlPhase.LAND):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    @property
    def mode_name(self) -> str:
        return self.mode

    def say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (cut to 50 characters or sent in chunks, see sim/telemetry.py `send_texts`)."""
        self.events.append(Event(severity, text[:200]))

    def _say_limited(self, key: str, severity: int, text: str, every_s: float = 2.0) -> None:
        last = self._last_reject_text_us.get(key)
        if last is None or self.now_us - last >= every_s * 1e6:
            self._last_reject_text_us[key] = self.now_us
            self.say(severity, text)

    # ---------------------------------------------------------------- mode changes
    def _offboard_fresh(self) -> bool:
        sp = self.setpoint
        return sp is not None and (self.now_us - sp.received_us) <= self.params.si("offboard_loss_s") * 1e6

    def _enter(self, mode: Mode) -> None:
        q = self.quad
        p = np.array(q.position_ned, dtype=float)
        v = np.array(q.velocity_ned, dtype=float)
        if mode in _HOLDING or mode in (Mode.GUIDED, Mode.ALT_HOLD):
            gain = max(self.params.si("xy_pos_gain"), 0.1)
            self.hold_point = p + np.clip(v / gain, -5.0, 5.0)  # the stopping point: no lurch back
            if q.landed:
                self.hold_point = p.copy()
        if mode == Mode.RTL:
            self.rtl_phase = RtlPhase.CLIMB
        self.guided_takeoff = False if mode != Mode.GUIDED else self.guided_takeoff
        self.guided_stopped = False
        if mode != self.mode:
            self.yaw_sp = float(q.euler[2])
        self.mode = mode

    def request_mode_px4(self, main: int, sub: int) -> tuple[int, str]:
        """DO_SET_MODE / SET_MODE for PX4: (MAV_RESULT, reason)."""
        target = px4_mode(main, sub)  # (AUTO / AUTO_READY: Hold, as PX4 treats them)
        if target is None:
            if main in PX4_RC_MAIN_MODES:
                return MAV_RESULT_DENIED, f"{px4_main_name(main)} denied: no RC input"
            return MAV_RESULT_UNSUPPORTED, f"mode {main}/{sub} not supported"
        if target == Mode.OFFBOARD and not self._offboard_fresh():
            return MAV_RESULT_DENIED, "Switching to Offboard is currently not available"
        if target == Mode.TAKEOFF:
            if not self.armed:
                return MAV_RESULT_DENIED, "Takeoff denied: disarmed"
            self._start_takeoff(self.params.si("takeoff_alt_m"))
            return MAV_RESULT_ACCEPTED, ""
        if target == Mode.LAND and not self.armed:
            return MAV_RESULT_DENIED, "Land denied: disarmed"
        if target == Mode.RTL and not self.armed:
            return MAV_RESULT_DENIED, "RTL denied: disarmed"
        self._enter(target)
        return MAV_RESULT_ACCEPTED, ""

    def request_mode_ardupilot(self, number: int) -> tuple[int, str]:
        target = ardupilot_mode(number)
        if target is None:
            return MAV_RESULT_UNSUPPORTED, f"Mode change to {number} failed: unsupported"
        if target in (Mode.RTL, Mode.LAND) and not self.armed and target == Mode.RTL:
            return MAV_RESULT_FAILED, "Mode change to RTL failed: disarmed"
        self._enter(target)
        return MAV_RESULT_ACCEPTED, ""

    def set_mode(self, base_mode: float, custom_main_or_number: float, custom_sub: float = 0.0) -> tuple[int, str]:
        if not all(math.isfinite(float(v)) for v in (base_mode, custom_main_or_number, custom_sub)):
            return MAV_RESULT_DENIED, "Mode change denied: NaN parameter"
        if not int(base_mode) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MAV_RESULT_UNSUPPORTED, "only custom modes are supported"
        if self.flavour == Flavour.PX4:
            return self.request_mode_px4(int(custom_main_or_number), int(custom_sub))
        return self.request_mode_ardupilot(int(custom_main_or_number))

    def set_mode_word(self, base_mode: int, custom_mode: int) -> tuple[int, str]:
        """SET_MODE message (custom_mode as the 32-bit word)."""
        if self.flavour == Flavour.PX4:
            main, sub = px4_decode_custom_mode(int(custom_mode))
            return self.set_mode(base_mode, main, sub)
        return self.set_mode(base_mode, custom_mode)

    # ---------------------------------------------------------------- commands
    def request_mode(self, mode: Mode) -> tuple[int, str]:
        """Switch to one of this flavour's modes as a mode-change request for its wire number would."""
        if self.flavour == Flavour.PX4:
            return self.set_mode(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *PX4_MODES[mode])
        return self.request_mode_ardupilot(ARDUPILOT_MODES[mode])

    def command(self, command: int, p: list[float]) -> tuple[int, str]:
        """A COMMAND_LONG/COMMAND_INT for the flight stack: (MAV_RESULT, text for STATUSTEXT or '')."""
        self.counters.commands += 1
        handler = _COMMANDS.get(command)
        if handler is None:
            self.counters.commands_unsupported += 1
            return MAV_RESULT_UNSUPPORTED, ""
        result = handler(self, p)
        if result[0] != MAV_RESULT_ACCEPTED:
            self.counters.commands_denied += 1
        return result

    def _cmd_arm_disarm(self, p: list[float]) -> tuple[int, str]:
        return self.arm(p[0] > 0.5, int(round(p[1])) == FORCE_DISARM_MAGIC if math.isfinite(p[1]) else False)

    def _cmd_set_mode(self, p: list[float]) -> tuple[int, str]:
        return self.set_mode(p[0], p[1], p[2] if math.isfinite(p[2]) else 0.0)

    def _cmd_rtl(self, p: list[float]) -> tuple[int, str]:
        return self.request_mode(Mode.RTL)

    def _cmd_loiter(self, p: list[float]) -> tuple[int, str]:
        return self.request_mode(Mode.HOLD if self.flavour == Flavour.PX4 else Mode.LOITER)

    def _cmd_change_speed(self, p: list[float]) -> tuple[int, str]:
        speed = p[1]
        if not (math.isfinite(speed) and speed != 0.0):
            return MAV_RESULT_DENIED, "Change speed denied: bad speed"
        self.speed_limit_mps = None if speed < 0 else float(speed)
        return MAV_RESULT_ACCEPTED, ""

    def arm(self, arm: bool, force: bool = False) -> tuple[int, str]:
        q = self.quad
        if arm:
            if self.armed:
                return MAV_RESULT_ACCEPTED, ""
            if not force:
                refusal = self._realistic_arming_refusal()
                if refusal is not None:
                    self.say(MAV_SEVERITY_CRITICAL, refusal[1])
                    return refusal[0], ""
                reason = self.prearm_failure()
                if reason:
                    self.say(MAV_SEVERITY_CRITICAL, reason)
                    return MAV_RESULT_DENIED, ""
            q.armed = True
            self.armed_since_us = self.now_us
            self.has_flown = False
            self.hold_point = np.array(q.position_ned, dtype=float)
            self.yaw_sp = float(q.euler[2])
            self.say(MAV_SEVERITY_INFO, "Armed by external command")
            return MAV_RESULT_ACCEPTED, ""
        if not self.armed:
            return MAV_RESULT_ACCEPTED, ""
        if not q.landed and not force:
            text = "Disarming denied: not landed" if self.flavour == Flavour.PX4 else "PreArm: Disarm denied: flying"
            self.say(MAV_SEVERITY_CRITICAL, text)
            return MAV_RESULT_DENIED, ""
        self._disarm("Disarmed by external command")
        return MAV_RESULT_ACCEPTED, ""

    def _realistic_arming_refusal(self) -> tuple[int, str] | None:
        """Realistic start-up: the real autopilot's result and text for an arm request it refuses (estimator not
        ready, a mode that cannot arm, any other pre-arm failure), or None. PX4 answers every refusal with
        TEMPORARILY_REJECTED and "Arming denied: Resolve system health failures first"; ArduCopter with FAILED
        and an "Arm: ..." text."""
        st = self.startup
        if st is None or not st.realistic:
            return None
        refusal = st.arming_refusal(self.now_us, self.mode)
        if refusal is not None:
            return refusal
        if self.flavour == Flavour.PX4:
            if self.mode in (Mode.LAND, Mode.RTL) or self.prearm_failure():
                return MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: Resolve system health failures first\t"
            return None
        if self.mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):
            return MAV_RESULT_FAILED, f"Arm: {self.mode} mode not armable"
        reason = self.prearm_failure()
        if reason:
            return MAV_RESULT_FAILED, "Arm: " + reason.removeprefix("PreArm: ")
        return None

    def _disarm(self, text: str) -> None:
        self.quad.armed = False
        self.armed_since_us = None
        self.guided_takeoff = False
        self.say(MAV_SEVERITY_INFO, text)

    def prearm_failure(self) -> str:
        """'' when arming is allowed, else the PX4/ArduPilot-style reason."""
        q = self.quad
        ap = self.flavour == Flavour.ARDUPILOT
        prefix = "PreArm: " if ap else "Arming denied: "
        if not q.landed:
            return prefix + "vehicle not landed"
        roll, pitch, _ = q.euler
        if abs(roll) > math.radians(50) or abs(pitch) > math.radians(50):
            return prefix + "vehicle not level"
        if self.battery_remaining < self.params.si("battery_low_frac"):
            return prefix + "battery low"
        if not np.all(np.isfinite(q.position_ned)):
            return prefix + "no position estimate"
        if not ap:
            if self.mode == Mode.OFFBOARD and not self._offboard_fresh():
                return prefix + "offboard signal lost"
            if self.mode in (Mode.LAND, Mode.RTL):
                return prefix + f"not allowed in {self.mode.title()} mode"
        else:
            if self.mode in (Mode.LAND, Mode.RTL, Mode.BRAKE):
                return prefix + f"Mode not armable ({self.mode})"
        return ""

    def _start_takeoff(self, alt_above_home_m: float) -> None:
        q = self.quad
        p = np.array(q.position_ned, dtype=float)
        z = self.home_ned[2] - max(alt_above_home_m, 0.5)
        self.takeoff_target_ned = np.array([p[0], p[1], min(z, p[2])])
        self.has_flown = True
        if self.flavour == Flavour.PX4:
            self._enter(Mode.TAKEOFF)
        else:
            self.guided_takeoff = True
            self.setpoint = None
        self.say(MAV_SEVERITY_INFO, f"Takeoff to {max(alt_above_home_m, 0.5):.1f} m above home")

    def takeoff_command(self, param7: float) -> tuple[int, str]:
        """MAV_CMD_NAV_TAKEOFF. PX4: param7 = altitude AMSL (NaN: MIS_TAKEOFF_ALT above home); ArduPilot: param7
        = altitude above home (GUIDED only)."""
        if not self.armed:
            self.say(MAV_SEVERITY_CRITICAL,
                     "Takeoff denied: disarmed" if self.flavour == Flavour.PX4 else "Takeoff: disarmed")
            return MAV_RESULT_DENIED, ""
        if self.flavour == Flavour.PX4:
            default = self.params.si("takeoff_alt_m")
            alt = default
            if math.isfinite(param7):
                rel = param7 - self.home_alt_amsl_m
                alt = rel if rel >= 0.5 else default
            self._start_takeoff(alt)
            return MAV_RESULT_ACCEPTED, ""
        if self.mode != Mode.GUIDED:
            return MAV_RESULT_FAILED, "Takeoff: only in GUIDED"
        if not self.quad.landed:
            return MAV_RESULT_FAILED, "Takeoff: already flying"
        alt = param7 if math.isfinite(param7) and param7 > 0 else self.params.si("takeoff_alt_m")
        self._start_takeoff(alt)
        return MAV_RESULT_ACCEPTED, ""

    def land_command(self) -> tuple[int, str]:
        if not self.armed:
            return MAV_RESULT_DENIED, "Land denied: disarmed"
        self._enter(Mode.LAND)
        self.hold_point = np.array(self.quad.position_ned, dtype=float)
        self.say(MAV_SEVERITY_INFO, "Landing at current position")
        return MAV_RESULT_ACCEPTED, ""

    home_alt_amsl_m: float = 488.0  # set by the app from --home

    # ---------------------------------------------------------------- setpoints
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
        if self.mode in (Mode.OFFBOARD, Mode.GUIDED):
            self.guided_stopped = False
            if Y is not None:
                self.yaw_sp = Y
        return True

    # ---------------------------------------------------------------- control
    def _limits(self):
        vxy = self.params.si("xy_vel_max_mps")
        if self.speed_limit_mps is not None:
            vxy = min(vxy, self.speed_limit_mps)
        return vxy, self.params.si("z_vel_max_up_mps"), self.params.si("z_vel_max_dn_mps")

    def _gains(self):
        si = self.params.si
        kxy, kz = si("xy_pos_gain"), si("z_pos_gain")
        vxy, vz = si("xy_vel_gain"), si("z_vel_gain")
        return (kxy, kxy, kz), (vxy, vxy, vz)

    def _limit(self, a: list[float]) -> list[float]:
        """Position/velocity-control acceleration limits (MPC_ACC_HOR horizontally; -4..+3 m/s^2 vertically)."""
        a_hor = self.params.si("acc_hor_max_mps2")
        h = math.hypot(a[0], a[1])
        if h > a_hor:
            a[0] *= a_hor / h
            a[1] *= a_hor / h
        a[2] = min(max(a[2], -4.0), 3.0)
        return a

    def _track(self, p_sp, v_ff=None, a_ff=None, vz_up=None, vz_dn=None) -> list[float]:
        """Cascaded P position / P velocity control (PX4 MPC style): NED acceleration setpoint.
        p_sp entries may be NaN (that axis: velocity v_ff only)."""
        q = self.quad
        p = np.asarray(q.position_ned).tolist()
        v = np.asarray(q.velocity_ned).tolist()
        vxy_max, vup, vdn = self._limits()
        vup = vup if vz_up is None else vz_up
        vdn = vdn if vz_dn is None else vz_dn
        kp, kv = self._gains()
        p_sp = p_sp.tolist() if hasattr(p_sp, "tolist") else p_sp
        v_sp = [kp[i] * (p_sp[i] - p[i]) if math.isfinite(p_sp[i]) else 0.0 for i in range(3)]
        if v_ff is not None:
            v_sp = [v_sp[i] + v_ff[i] for i in range(3)]
        hxy = math.hypot(v_sp[0], v_sp[1])
        if hxy > vxy_max > 0:
            v_sp[0] *= vxy_max / hxy
            v_sp[1] *= vxy_max / hxy
        v_sp[2] = min(max(v_sp[2], -vup), vdn)
        a = [kv[i] * (v_sp[i] - v[i]) for i in range(3)]
        if a_ff is not None:
            a = [a[i] + a_ff[i] for i in range(3)]
        return self._limit(a)

    def _idle(self) -> list[float]:
        return [0.0, 0.0, GRAVITY]  # rotors at idle on the ground: no net thrust

    def _offboard_accel(self) -> list[float]:
        sp = self.setpoint
        if sp is None:
            return self._track(self.hold_point)
        if sp.yaw is None and sp.yaw_rate is not None:
            self.yaw_sp = _wrap(self.yaw_sp + sp.yaw_rate * TICK_S)
        if sp.accel_only is not None:  # the usual offboard case (type_mask 0x0C3F): passed through as given
            return list(sp.accel_only)
        P, V, A = sp.position.tolist(), sp.velocity.tolist(), sp.acceleration.tolist()
        q = self.quad
        p = np.asarray(q.position_ned).tolist()
        v = np.asarray(q.velocity_ned).tolist()
        kp, kv = self._gains()
        a = [0.0, 0.0, 0.0]
        for i in range(3):
            aff = A[i] if math.isfinite(A[i]) else 0.0
            if math.isfinite(P[i]):
                v_sp = kp[i] * (P[i] - p[i]) + (V[i] if math.isfinite(V[i]) else 0.0)
                a[i] = kv[i] * (v_sp - v[i]) + aff
            elif math.isfinite(V[i]):
                a[i] = kv[i] * (V[i] - v[i]) + aff
            elif math.isfinite(A[i]):
                a[i] = A[i]
            else:
                a[i] = -kv[i] * v[i]  # uncontrolled axis: damp
        if sp.kind != "acceleration":  # position/velocity control keeps the autopilot's limits
            a = self._limit(a)
        return a

    def update(self, now_us: int, dt_s: float) -> tuple[list[float], float]:
        """Advance the flight logic to now_us; returns (accel_sp_ned, yaw_sp) for the next dt_s of physics."""
        self.now_us = int(now_us)
        q = self.quad
        self._battery(dt_s)
        self._failsafes()
        self._landing_logic()
        if not self.armed:
            return self._idle(), self.yaw_sp
        m = self.mode
        if m in _HOLDING:
            a = self._idle() if (q.landed and not self.has_flown) else self._track(self.hold_point)
            if q.landed and self.has_flown:
                a = self._idle()
        elif m == Mode.TAKEOFF or (m == Mode.GUIDED and self.guided_takeoff):
            tgt = self.takeoff_target_ned
            assert tgt is not None  # set by every way into TAKEOFF and the guided takeoff
            a = self._track(tgt, vz_up=self.params.si("takeoff_speed_mps"))
            if abs(q.position_ned[2] - tgt[2]) < 0.1 and abs(q.velocity_ned[2]) < 0.3:
                if m == Mode.TAKEOFF:
                    self._enter(Mode.HOLD)
                    self.hold_point = np.array(tgt, dtype=float)
                else:
                    self.guided_takeoff = False
                    self.hold_point = np.array(tgt, dtype=float)
                self.say(MAV_SEVERITY_INFO, "Takeoff complete")
        elif m == Mode.LAND:
            a = self._idle() if q.landed else self._track(
                (self.hold_point[0], self.hold_point[1], math.nan),
                v_ff=(0.0, 0.0, self.params.si("land_speed_mps")), vz_dn=self.params.si("land_speed_mps"))
        elif m == Mode.RTL:
            a = self._rtl()
        elif m == Mode.OFFBOARD:
            a = self._offboard_accel()
        elif m == Mode.GUIDED:
            if q.landed:  # ArduPilot: on the ground GUIDED waits for MAV_CMD_NAV_TAKEOFF (setpoints don't lift off)
                a = self._idle()
            elif self.setpoint is None or self.guided_stopped:
                a = self._idle() if q.landed else self._track(self.hold_point)
            else:
                a = self._offboard_accel()
        elif m == Mode.ALT_HOLD:
            a = self._track((math.nan, math.nan, self.hold_point[2]))
            a[0] = a[1] = 0.0
        else:  # STABILIZE with no pilot throttle: motors at idle
            a = self._idle()
        if not q.landed:
            self.has_flown = True
        return a, self.yaw_sp

    def _rtl(self) -> list[float]:
        q = self.quad
        p = np.asarray(q.position_ned, dtype=float)
        rtl_z = min(self.home_ned[2] - self.params.si("rtl_alt_m"), p[2]) if self.rtl_phase == RtlPhase.CLIMB else None
        if self.rtl_phase == RtlPhase.CLIMB:
            self.rtl_z = rtl_z
            self.rtl_phase = RtlPhase.RETURN
        if self.rtl_phase == RtlPhase.RETURN:
            tgt = np.array([self.home_ned[0], self.home_ned[1], self.rtl_z])
            if np.linalg.norm(p - tgt) < 0.5 and np.linalg.norm(q.velocity_ned) < 0.5:
                self.rtl_phase = RtlPhase.LAND
            return self._track(tgt)
        if q.landed:
            return self._idle()
        return self._track((self.home_ned[0], self.home_ned[1], math.nan),
                           v_ff=(0.0, 0.0, self.params.si("land_speed_mps")),
                           vz_dn=self.params.si("land_speed_mps"))

    def _failsafes(self) -> None:
        if self.mode == Mode.OFFBOARD and not self._offboard_fresh():
            self.counters.failsafes += 1
            self._enter(Mode.HOLD)
            self.say(MAV_SEVERITY_CRITICAL, "Failsafe: offboard control lost, switching to Hold")
        if self.mode == Mode.GUIDED and self.setpoint is not None and not self.guided_stopped:
            sp = self.setpoint
            if sp.kind != "position" and self.now_us - sp.received_us > self.params.si("guided_timeout_s") * 1e6:
                self.guided_stopped = True
                gain = max(self.params.si("xy_pos_gain"), 0.1)
                self.hold_point = np.asarray(self.quad.position_ned) + np.clip(
                    np.asarray(self.quad.velocity_ned) / gain, -5.0, 5.0)
                self.say(MAV_SEVERITY_INFO, "Guided: setpoint timeout, stopping")

    def _landing_logic(self) -> None:
        q = self.quad
        if q.landed:
            if self.landed_since_us is None:
                self.landed_since_us = self.now_us
                if self.armed and self.has_flown:
                    self.say(MAV_SEVERITY_INFO, "Landing detected")
        else:
            self.landed_since_us = None
        if not self.armed:
            return
        since = self.landed_since_us
        if since is not None and self.armed_since_us is not None:
            since = max(since, self.armed_since_us)  # on the ground since arming (a take-off that never lifted)
        landed_for = (self.now_us - since) * 1e-6 if since is not None else -1.0
        if q.landed and self.has_flown and not (self.mode == Mode.TAKEOFF or self.guided_takeoff):
            delay = self.params.si("disarm_land_s")
            if self.flavour == Flavour.ARDUPILOT and self.mode in (Mode.LAND, Mode.RTL):
                delay = min(delay, 1.0) if delay > 0 else 1.0
            if delay > 0 and landed_for >= delay:
                self._disarm("Disarmed by landing")
                return
        if not self.has_flown and self.armed_since_us is not None:
            prflt = self.params.si("disarm_preflight_s")
            if prflt > 0 and (self.now_us - self.armed_since_us) * 1e-6 >= prflt:
                self._disarm("Disarmed: no takeoff after arming")

    def _battery(self, dt_s: float) -> None:
        if self.armed:
            self.battery_remaining = max(0.0, self.battery_remaining - dt_s / 1800.0)  # ~30 min endurance


# the flight stack's commands (COMMAND_LONG / COMMAND_INT), one handler each: (autopilot, params) -> (MAV_RESULT, text)
_COMMANDS = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: Autopilot._cmd_arm_disarm,
    M.MAV_CMD_DO_SET_MODE: Autopilot._cmd_set_mode,
    M.MAV_CMD_NAV_TAKEOFF: lambda ap, p: ap.takeoff_command(p[6]),
    M.MAV_CMD_NAV_LAND: lambda ap, p: ap.land_command(),
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: Autopilot._cmd_rtl,
    M.MAV_CMD_NAV_LOITER_UNLIM: Autopilot._cmd_loiter,
    M.MAV_CMD_DO_CHANGE_SPEED: Autopilot._cmd_change_speed,
}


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


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
