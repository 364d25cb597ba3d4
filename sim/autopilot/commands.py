"""The simulated autopilot's answers to requests: mode changes per flavour (DO_SET_MODE, SET_MODE) and the flight
stack's commands (COMMAND_LONG / COMMAND_INT: arm/disarm, take-off, land, return, loiter, change speed).

Each handler takes the `Autopilot` (sim/autopilot/autopilot.py) and returns (MAV_RESULT, text for a STATUSTEXT or
''); the vehicle (sim/wire/dispatch.py) acks the command and says the text. The commands that are not the flight
stack's (message intervals, requests, reposition) are dispatch's own.
"""

from __future__ import annotations

import math

import numpy as np

from sim.autopilot.modes import (
    ARDUPILOT_MODES,
    PX4_MODES,
    PX4_RC_MAIN_MODES,
    Flavour,
    Mode,
    ardupilot_mode,
    px4_decode_custom_mode,
    px4_main_name,
    px4_mode,
)
from sim.autopilot.numbers import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    M,
)

FORCE_DISARM_MAGIC = 21196


# ---------------------------------------------------------------- mode requests
def request_mode_px4(ap, main: int, sub: int) -> tuple[int, str]:
    """DO_SET_MODE / SET_MODE for PX4: (MAV_RESULT, reason)."""
    target = px4_mode(main, sub)  # (AUTO / AUTO_READY: Hold, as PX4 treats them)
    if target is None:
        if main in PX4_RC_MAIN_MODES:
            return MAV_RESULT_DENIED, f"{px4_main_name(main)} denied: no RC input"
        return MAV_RESULT_UNSUPPORTED, f"mode {main}/{sub} not supported"
    if target == Mode.OFFBOARD and not ap.offboard_fresh():
        return MAV_RESULT_DENIED, "Switching to Offboard is currently not available"
    if target == Mode.TAKEOFF:
        if not ap.armed:
            return MAV_RESULT_DENIED, "Takeoff denied: disarmed"
        start_takeoff(ap, ap.params.si("takeoff_alt_m"))
        return MAV_RESULT_ACCEPTED, ""
    if target == Mode.LAND and not ap.armed:
        return MAV_RESULT_DENIED, "Land denied: disarmed"
    if target == Mode.RTL and not ap.armed:
        return MAV_RESULT_DENIED, "RTL denied: disarmed"
    ap.enter(target)
    return MAV_RESULT_ACCEPTED, ""


def request_mode_ardupilot(ap, number: int) -> tuple[int, str]:
    target = ardupilot_mode(number)
    if target is None:
        return MAV_RESULT_UNSUPPORTED, f"Mode change to {number} failed: unsupported"
    if target in (Mode.RTL, Mode.LAND) and not ap.armed and target == Mode.RTL:
        return MAV_RESULT_FAILED, "Mode change to RTL failed: disarmed"
    ap.enter(target)
    return MAV_RESULT_ACCEPTED, ""


def set_mode(ap, base_mode: float, custom_main_or_number: float, custom_sub: float = 0.0) -> tuple[int, str]:
    if not all(math.isfinite(float(v)) for v in (base_mode, custom_main_or_number, custom_sub)):
        return MAV_RESULT_DENIED, "Mode change denied: NaN parameter"
    if not int(base_mode) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return MAV_RESULT_UNSUPPORTED, "only custom modes are supported"
    if ap.flavour == Flavour.PX4:
        return request_mode_px4(ap, int(custom_main_or_number), int(custom_sub))
    return request_mode_ardupilot(ap, int(custom_main_or_number))


def set_mode_word(ap, base_mode: int, custom_mode: int) -> tuple[int, str]:
    """SET_MODE message (custom_mode as the 32-bit word)."""
    if ap.flavour == Flavour.PX4:
        main, sub = px4_decode_custom_mode(int(custom_mode))
        return set_mode(ap, base_mode, main, sub)
    return set_mode(ap, base_mode, custom_mode)


def request_mode(ap, mode: Mode) -> tuple[int, str]:
    """Switch to one of this flavour's modes as a mode-change request for its wire number would."""
    if ap.flavour == Flavour.PX4:
        return set_mode(ap, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *PX4_MODES[mode])
    return request_mode_ardupilot(ap, ARDUPILOT_MODES[mode])


# ---------------------------------------------------------------- take-off and landing
def start_takeoff(ap, alt_above_home_m: float) -> None:
    q = ap.quad
    p = np.array(q.position_ned, dtype=float)
    z = ap.home_ned[2] - max(alt_above_home_m, 0.5)
    ap.takeoff_target_ned = np.array([p[0], p[1], min(z, p[2])])
    ap.has_flown = True
    if ap.flavour == Flavour.PX4:
        ap.enter(Mode.TAKEOFF)
    else:
        ap.guided_takeoff = True
        ap.setpoint = None
    ap.say(MAV_SEVERITY_INFO, f"Takeoff to {max(alt_above_home_m, 0.5):.1f} m above home")


def takeoff_command(ap, param7: float) -> tuple[int, str]:
    """MAV_CMD_NAV_TAKEOFF. PX4: param7 = altitude AMSL (NaN: MIS_TAKEOFF_ALT above home); ArduPilot: param7
    = altitude above home (GUIDED only)."""
    if not ap.armed:
        ap.say(MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed" if ap.flavour == Flavour.PX4 else "Takeoff: disarmed")
        return MAV_RESULT_DENIED, ""
    if ap.flavour == Flavour.PX4:
        default = ap.params.si("takeoff_alt_m")
        alt = default
        if math.isfinite(param7):
            rel = param7 - ap.home_alt_amsl_m
            alt = rel if rel >= 0.5 else default
        start_takeoff(ap, alt)
        return MAV_RESULT_ACCEPTED, ""
    if ap.mode != Mode.GUIDED:
        return MAV_RESULT_FAILED, "Takeoff: only in GUIDED"
    if not ap.quad.landed:
        return MAV_RESULT_FAILED, "Takeoff: already flying"
    alt = param7 if math.isfinite(param7) and param7 > 0 else ap.params.si("takeoff_alt_m")
    start_takeoff(ap, alt)
    return MAV_RESULT_ACCEPTED, ""


def land_command(ap) -> tuple[int, str]:
    if not ap.armed:
        return MAV_RESULT_DENIED, "Land denied: disarmed"
    ap.enter(Mode.LAND)
    ap.hold_point = np.array(ap.quad.position_ned, dtype=float)
    ap.say(MAV_SEVERITY_INFO, "Landing at current position")
    return MAV_RESULT_ACCEPTED, ""


# ---------------------------------------------------------------- the flight stack's commands
def command(ap, cmd: int, p: list[float]) -> tuple[int, str]:
    """A COMMAND_LONG/COMMAND_INT for the flight stack: (MAV_RESULT, text for STATUSTEXT or '')."""
    ap.counters.commands += 1
    handler = COMMANDS.get(cmd)
    if handler is None:
        ap.counters.commands_unsupported += 1
        return MAV_RESULT_UNSUPPORTED, ""
    result = handler(ap, p)
    if result[0] != MAV_RESULT_ACCEPTED:
        ap.counters.commands_denied += 1
    return result


def _arm_disarm(ap, p: list[float]) -> tuple[int, str]:
    return ap.arm(p[0] > 0.5, int(round(p[1])) == FORCE_DISARM_MAGIC if math.isfinite(p[1]) else False)


def _set_mode(ap, p: list[float]) -> tuple[int, str]:
    return set_mode(ap, p[0], p[1], p[2] if math.isfinite(p[2]) else 0.0)


def _return_to_launch(ap, p: list[float]) -> tuple[int, str]:
    return request_mode(ap, Mode.RTL)


def _loiter(ap, p: list[float]) -> tuple[int, str]:
    return request_mode(ap, Mode.HOLD if ap.flavour == Flavour.PX4 else Mode.LOITER)


def _change_speed(ap, p: list[float]) -> tuple[int, str]:
    speed = p[1]
    if not (math.isfinite(speed) and speed != 0.0):
        return MAV_RESULT_DENIED, "Change speed denied: bad speed"
    ap.control.speed_limit_mps = None if speed < 0 else float(speed)
    return MAV_RESULT_ACCEPTED, ""


# the flight stack's commands (COMMAND_LONG / COMMAND_INT), one handler each: (autopilot, params) -> (MAV_RESULT, text)
COMMANDS = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: _arm_disarm,
    M.MAV_CMD_DO_SET_MODE: _set_mode,
    M.MAV_CMD_NAV_TAKEOFF: lambda ap, p: takeoff_command(ap, p[6]),
    M.MAV_CMD_NAV_LAND: lambda ap, p: land_command(ap),
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _return_to_launch,
    M.MAV_CMD_NAV_LOITER_UNLIM: _loiter,
    M.MAV_CMD_DO_CHANGE_SPEED: _change_speed,
}
