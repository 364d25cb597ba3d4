"""The sim's closed vocabularies (autopilot flavour, flight mode) and their MAVLink numbers, taken from pymavlink.

Flight modes are named as the sim's autopilot flies them (`Mode`); their wire numbers come from pymavlink:
  PX4      custom_mode word = main mode in bits 16-23, sub mode in bits 24-31 (`mavutil.px4_map`,
           `mavutil.interpret_px4_mode`, `mavutil.PX4_CUSTOM_MAIN_MODE_*`). PX4's AUTO_LOITER is the sim's HOLD
           (QGroundControl's "Hold"): pymavlink calls it LOITER.
  ArduPilot copter custom_mode = the mode number (`mavlink.COPTER_MODE_*`, `mavutil.mode_mapping_acm`).
The strings are those of the command line (`--autopilot px4`) and of the mode names the sim reports (MQTT truth,
STATUSTEXT), so a member compares equal to its plain string.
"""

from __future__ import annotations

import os
from enum import StrEnum

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing; before pymavlink is imported

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402


class Flavour(StrEnum):
    """Whose autopilot the sim shows on the wire (`--autopilot`)."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class Mode(StrEnum):
    """The flight modes the sim's autopilot flies (PX4 names for PX4, ArduCopter names for ArduPilot)."""

    POSCTL = "POSCTL"
    HOLD = "HOLD"
    TAKEOFF = "TAKEOFF"
    RTL = "RTL"
    LAND = "LAND"
    OFFBOARD = "OFFBOARD"
    STABILIZE = "STABILIZE"
    ALT_HOLD = "ALT_HOLD"
    GUIDED = "GUIDED"
    LOITER = "LOITER"
    BRAKE = "BRAKE"


# PX4: the sim's modes by pymavlink's PX4 mode name, and their (main, sub) numbers from mavutil.px4_map
_PX4_BY_PYMAVLINK_NAME = {"POSCTL": Mode.POSCTL, "LOITER": Mode.HOLD, "TAKEOFF": Mode.TAKEOFF, "RTL": Mode.RTL,
                          "LAND": Mode.LAND, "OFFBOARD": Mode.OFFBOARD}
PX4_MODES: dict[Mode, tuple[int, int]] = {mode: tuple(mavutil.px4_map[name][1:])
                                          for name, mode in _PX4_BY_PYMAVLINK_NAME.items()}
PX4_MAIN_AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
PX4_AUTO_READY = mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY
# PX4 main modes that need RC input (refused with "<NAME> denied: no RC input")
PX4_RC_MAIN_MODES = (mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL, mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL,
                     mavutil.PX4_CUSTOM_MAIN_MODE_ACRO, mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED,
                     mavutil.PX4_CUSTOM_MAIN_MODE_RATTITUDE)

# ArduPilot copter: the sim's modes and their numbers (mavlink.COPTER_MODE_*)
ARDUPILOT_MODES: dict[Mode, int] = {mode: getattr(mavlink, f"COPTER_MODE_{mode.value}")
                                    for mode in (Mode.STABILIZE, Mode.ALT_HOLD, Mode.GUIDED, Mode.LOITER, Mode.RTL,
                                                 Mode.LAND, Mode.BRAKE)}
_ARDUPILOT_BY_NUMBER = {number: mode for mode, number in ARDUPILOT_MODES.items()}
assert all(mavutil.mode_mapping_acm[n] == m.value for n, m in _ARDUPILOT_BY_NUMBER.items())


# modes that hold a position point
HOLDING_MODES = frozenset((Mode.POSCTL, Mode.HOLD, Mode.LOITER, Mode.BRAKE))
# modes that fly the companion's setpoints (PX4 Offboard, ArduPilot Guided)
SETPOINT_MODES = frozenset((Mode.OFFBOARD, Mode.GUIDED))
# HEARTBEAT base_mode flags per mode
_MANUAL_INPUT = frozenset((Mode.POSCTL, Mode.ALT_HOLD, Mode.LOITER, Mode.STABILIZE))
_GUIDED = frozenset((Mode.POSCTL, Mode.HOLD, Mode.TAKEOFF, Mode.RTL, Mode.LAND, Mode.OFFBOARD, Mode.GUIDED,
                     Mode.LOITER, Mode.BRAKE))
_AUTO = frozenset((Mode.HOLD, Mode.TAKEOFF, Mode.RTL, Mode.LAND, Mode.OFFBOARD))


def base_mode_flags(mode: Mode, armed: bool) -> int:
    """HEARTBEAT base_mode: custom mode and stabilize always, then manual input, guided, auto and armed."""
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if mode in _MANUAL_INPUT:
        flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if mode in _GUIDED:
        flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if mode in _AUTO:
        flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if armed:
        flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return flags


def custom_mode_word(flavour: Flavour, mode: Mode) -> int:
    """HEARTBEAT custom_mode: PX4's (main, sub) word, or ArduCopter's mode number."""
    if flavour == Flavour.PX4:
        return px4_custom_mode(*PX4_MODES[mode])
    return ARDUPILOT_MODES[mode]


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode word: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def px4_decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """custom_mode word -> (main, sub)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode(main: int, sub: int) -> Mode | None:
    """The sim's mode for a PX4 (main, sub) pair, or None. AUTO with sub 0 or AUTO_READY is Hold (as PX4 treats
    it); outside AUTO the sub mode must be 0."""
    if main == PX4_MAIN_AUTO and sub in (0, PX4_AUTO_READY):
        return Mode.HOLD
    if main != PX4_MAIN_AUTO and sub != 0:
        return None
    name = mavutil.interpret_px4_mode(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(main, sub))
    return _PX4_BY_PYMAVLINK_NAME.get(name)


def px4_main_name(main: int) -> str:
    """PX4's name of a main mode ("MANUAL", "ALTCTL", ...) as pymavlink knows it."""
    name = mavutil.interpret_px4_mode(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(main))
    return f"main mode {main}" if name == "UNKNOWN" else name


def ardupilot_mode(number: int) -> Mode | None:
    """The sim's mode for an ArduCopter mode number, or None (a mode the sim does not fly)."""
    return _ARDUPILOT_BY_NUMBER.get(int(number))
