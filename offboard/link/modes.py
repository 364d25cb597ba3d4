"""Flight modes by name, for PX4 and ArduCopter: a HEARTBEAT's custom_mode read as a name, a name turned into
the MAV_CMD_DO_SET_MODE that selects it, and whether the last heartbeat shows a given mode.

Flight modes are pymavlink's: PX4 name -> (base_mode, main, sub) in mavutil.px4_map and the reverse in
mavutil.interpret_px4_mode (custom_mode = main << 16 | sub << 24); ArduCopter custom_mode -> name in
mavutil.mode_mapping_acm. PX4's AUTO.LOITER is called HOLD here, as PX4 and QGroundControl show it.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # mavutil's connections frame MAVLink 2; before mavutil is imported

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

PX4_HOLD = "LOITER"
ARDUCOPTER_MODES = {name: number for number, name in mavutil.mode_mapping_acm.items()}  # name -> custom_mode


def px4_mode(name: str) -> tuple[int, int] | None:
    """(main, sub) of a PX4 mode name (HOLD for AUTO.LOITER), None when pymavlink does not know it."""
    m = mavutil.px4_map.get(PX4_HOLD if name == "HOLD" else name)
    return None if m is None else (m[1], m[2])


def px4_mode_name(custom_mode: int, base_mode: int = 0) -> str:
    """A PX4 heartbeat's mode name (pymavlink's, HOLD for AUTO.LOITER); "PX4(main,sub)" when unknown."""
    name = mavutil.interpret_px4_mode(base_mode, custom_mode)
    if name == "UNKNOWN":
        return f"PX4({(custom_mode >> 16) & 0xFF},{(custom_mode >> 24) & 0xFF})"
    return "HOLD" if name == PX4_HOLD else name


def mode_command(autopilot: str, name: str) -> tuple:
    """(MAV_CMD_DO_SET_MODE, params) for a mode name of ``autopilot`` ("ardupilot", else PX4; ValueError if
    unknown)."""
    flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if autopilot == "ardupilot":
        if name not in ARDUCOPTER_MODES:
            raise ValueError(f"unknown ArduCopter mode {name!r}")
        return mavlink.MAV_CMD_DO_SET_MODE, (flag, ARDUCOPTER_MODES[name])
    main_sub = px4_mode(name)
    if main_sub is None:
        raise ValueError(f"unknown PX4 mode {name!r}")
    return mavlink.MAV_CMD_DO_SET_MODE, (flag, *main_sub)


def in_mode(autopilot: str, custom_mode: int, name: str) -> bool:
    """A heartbeat's ``custom_mode`` of ``autopilot`` is mode ``name`` (PX4 names as in mavutil.px4_map and HOLD,
    ArduCopter as in mavutil.mode_mapping_acm)."""
    if autopilot == "ardupilot":
        return custom_mode == ARDUCOPTER_MODES.get(name, -2)
    main_sub = px4_mode(name)
    if main_sub is None:
        return False
    main, sub = main_sub
    return ((custom_mode >> 16) & 0xFF) == main and (main != mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
                                                     or ((custom_mode >> 24) & 0xFF) == sub)
