"""The vehicle's MAVLink parameter table (PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET).

Each flavour has its own names, units and types, as the real autopilot does (PX4: MIS_TAKEOFF_ALT in m,
ArduPilot: PILOT_TKOFF_ALT in cm). The autopilot reads them through flavour-independent keys in SI units
(`ParamTable.si("takeoff_alt_m")`).

Wire encoding of integer parameters differs between the autopilots and MAVSDK/QGC follow it:
  PX4        bytewise: the int32 bits are copied into the float field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
  ArduPilot  C cast: the integer value converted to float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from sim.autopilot.modes import Flavour

# MAV_PARAM_TYPE
UINT8, INT8, UINT16, INT16, UINT32, INT32, REAL32 = 1, 2, 3, 4, 5, 6, 9
_INT_RANGES = {
    UINT8: (0, 255), INT8: (-128, 127), UINT16: (0, 65535), INT16: (-32768, 32767),
    UINT32: (0, 2**32 - 1), INT32: (-(2**31), 2**31 - 1),
}
_INT_FORMATS = {UINT8: "<B", INT8: "<b", UINT16: "<H", INT16: "<h", UINT32: "<I", INT32: "<i"}


@dataclass
class Param:
    name: str
    value: float | int
    type: int
    minimum: float = -math.inf
    maximum: float = math.inf
    si_key: str | None = None  # flavour-independent key the autopilot reads
    si_scale: float = 1.0  # SI value = value * si_scale
    doc: str = ""


def _px4_defaults(system_id: int) -> list[Param]:
    return [
        Param("COM_OF_LOSS_T", 1.0, REAL32, 0.0, 60.0, "offboard_loss_s", 1.0,
              "offboard setpoint timeout before the loss failsafe (s, sim time); PX4 default 1.0"),
        Param("COM_DISARM_LAND", 2.0, REAL32, -1.0, 20.0, "disarm_land_s", 1.0,
              "auto-disarm this long after landing (s); < 0 off"),
        Param("COM_DISARM_PRFLT", 10.0, REAL32, -1.0, 60.0, "disarm_preflight_s", 1.0,
              "auto-disarm if no takeoff this long after arming (s); < 0 off"),
        Param("MIS_TAKEOFF_ALT", 2.5, REAL32, 0.0, 100.0, "takeoff_alt_m", 1.0, "takeoff altitude above home (m)"),
        Param("MPC_TKO_SPEED", 1.5, REAL32, 0.5, 5.0, "takeoff_speed_mps", 1.0, "takeoff climb rate (m/s)"),
        Param("MPC_LAND_SPEED", 0.7, REAL32, 0.3, 3.0, "land_speed_mps", 1.0, "landing descent rate (m/s)"),
        Param("MPC_XY_VEL_MAX", 12.0, REAL32, 0.0, 20.0, "xy_vel_max_mps", 1.0, "max horizontal speed (m/s)"),
        Param("MPC_Z_VEL_MAX_UP", 3.0, REAL32, 0.5, 8.0, "z_vel_max_up_mps", 1.0, "max climb rate (m/s)"),
        Param("MPC_Z_VEL_MAX_DN", 1.5, REAL32, 0.5, 4.0, "z_vel_max_dn_mps", 1.0, "max descent rate (m/s)"),
        Param("MPC_ACC_HOR", 3.0, REAL32, 1.0, 15.0, "acc_hor_max_mps2", 1.0,
              "max horizontal acceleration in Position/Hold (m/s^2)"),
        Param("MPC_XY_P", 0.95, REAL32, 0.0, 2.0, "xy_pos_gain", 1.0, "horizontal position gain (1/s)"),
        Param("MPC_Z_P", 1.0, REAL32, 0.0, 2.0, "z_pos_gain", 1.0, "vertical position gain (1/s)"),
        Param("MPC_XY_VEL_P_ACC", 1.8, REAL32, 0.0, 10.0, "xy_vel_gain", 1.0, "horizontal velocity gain (1/s)"),
        Param("MPC_Z_VEL_P_ACC", 4.0, REAL32, 0.0, 10.0, "z_vel_gain", 1.0, "vertical velocity gain (1/s)"),
        Param("RTL_RETURN_ALT", 30.0, REAL32, 0.0, 150.0, "rtl_alt_m", 1.0, "return altitude above home (m)"),
        Param("BAT_LOW_THR", 0.15, REAL32, 0.0, 0.5, "battery_low_frac", 1.0,
              "battery fraction below which arming is denied"),
        Param("MAV_SYS_ID", system_id, INT32, 1, 250, None, 1.0, "system id (read only here)"),
        Param("SYS_AUTOSTART", 4001, INT32, 0, 9999999, None, 1.0, "airframe (4001: x500 SITL)"),
        Param("SYS_HITL", 0, INT32, 0, 2, None, 1.0, "HITL mode (0: off)"),
        Param("COM_RC_IN_MODE", 4, INT32, 0, 4, None, 1.0, "RC input mode (4: no RC checks)"),
        Param("NAV_DLL_ACT", 0, INT32, 0, 6, None, 1.0, "data-link loss action (0: off)"),
        Param("CBRK_SUPPLY_CHK", 894281, INT32, 0, 894281, None, 1.0, "circuit breaker"),
    ]


def _ardupilot_defaults(system_id: int) -> list[Param]:
    return [
        Param("GUID_TIMEOUT", 3.0, REAL32, 0.1, 5.0, "guided_timeout_s", 1.0,
              "GUIDED: stop if no velocity/acceleration setpoint for this long (s)"),
        Param("PILOT_TKOFF_ALT", 250.0, REAL32, 0.0, 1000.0, "takeoff_alt_m", 0.01, "default takeoff altitude (cm)"),
        Param("PILOT_SPEED_UP", 250, INT16, 50, 500, "takeoff_speed_mps", 0.01, "climb rate (cm/s)"),
        Param("LAND_SPEED", 50, INT16, 30, 200, "land_speed_mps", 0.01, "final landing descent rate (cm/s)"),
        Param("WPNAV_SPEED", 1000.0, REAL32, 20.0, 2000.0, "xy_vel_max_mps", 0.01, "horizontal speed (cm/s)"),
        Param("WPNAV_SPEED_UP", 250.0, REAL32, 10.0, 1000.0, "z_vel_max_up_mps", 0.01, "climb rate (cm/s)"),
        Param("WPNAV_SPEED_DN", 150.0, REAL32, 10.0, 500.0, "z_vel_max_dn_mps", 0.01, "descent rate (cm/s)"),
        Param("WPNAV_ACCEL", 250.0, REAL32, 50.0, 500.0, "acc_hor_max_mps2", 0.01, "horizontal acceleration (cm/s^2)"),
        Param("PSC_POSXY_P", 1.0, REAL32, 0.5, 2.0, "xy_pos_gain", 1.0, "horizontal position gain (1/s)"),
        Param("PSC_POSZ_P", 1.0, REAL32, 1.0, 3.0, "z_pos_gain", 1.0, "vertical position gain (1/s)"),
        Param("PSC_VELXY_P", 2.0, REAL32, 0.1, 6.0, "xy_vel_gain", 1.0, "horizontal velocity gain (1/s)"),
        Param("PSC_VELZ_P", 5.0, REAL32, 1.0, 8.0, "z_vel_gain", 1.0, "vertical velocity gain (1/s)"),
        Param("RTL_ALT", 1500, INT32, 200, 300000, "rtl_alt_m", 0.01, "return altitude (cm)"),
        Param("DISARM_DELAY", 10, INT16, 0, 127, "disarm_land_s", 1.0, "auto-disarm delay after landing (s); 0 off"),
        Param("BATT_LOW_VOLT", 14.0, REAL32, 0.0, 60.0, "battery_low_volt", 1.0, "low-battery voltage (V)"),
        Param("ARMING_CHECK", 1, INT32, 0, 2**31 - 1, None, 1.0, "pre-arm checks (1: all)"),
        Param("SYSID_THISMAV", system_id, INT16, 1, 255, None, 1.0, "system id (read only here)"),
        Param("FRAME_CLASS", 1, INT8, 0, 15, None, 1.0, "1: quad"),
        Param("FRAME_TYPE", 1, INT8, 0, 19, None, 1.0, "1: X"),
    ]


# keys with no parameter in a flavour get these SI defaults
_SI_FALLBACKS = {
    "offboard_loss_s": 1.0,
    "disarm_preflight_s": -1.0,
    "battery_low_frac": 0.15,
    "battery_low_volt": 0.0,
    "guided_timeout_s": math.inf,
}


class ParamTable:
    """Ordered parameters of one vehicle; values kept in the parameter's own units and type."""

    def __init__(self, flavour: str = "px4", system_id: int = 1):
        if flavour not in tuple(Flavour):
            raise ValueError(f"flavour must be 'px4' or 'ardupilot', not {flavour!r}")
        self.flavour = Flavour(flavour)
        self.bytewise = self.flavour == Flavour.PX4  # PX4 sends integers bytewise, ArduPilot as a C cast to float
        self._params = _px4_defaults(system_id) if self.bytewise else _ardupilot_defaults(system_id)
        self._by_name = {p.name: p for p in self._params}
        self._by_key = {p.si_key: p for p in self._params if p.si_key}

    def __len__(self) -> int:
        return len(self._params)

    def __iter__(self):
        return iter(self._params)

    def index(self, name: str) -> int:
        return self._params.index(self._by_name[name])

    def get(self, name: str) -> Param | None:
        return self._by_name.get(name)

    def at(self, index: int) -> Param | None:
        return self._params[index] if 0 <= index < len(self._params) else None

    def si(self, key: str) -> float:
        """A parameter's value in SI units by flavour-independent key."""
        p = self._by_key.get(key)
        if p is None:
            return _SI_FALLBACKS[key]
        return float(p.value) * p.si_scale

    def set(self, name: str, wire_value: float, wire_type: int | None = None) -> Param:
        """PARAM_SET: decode wire_value for the parameter's type, check its range, store. Raises KeyError/ValueError."""
        p = self._by_name.get(name)
        if p is None:
            raise KeyError(f"no parameter {name!r}")
        value = self.decode(wire_value, p.type)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{name}: value must be finite")
        if not (p.minimum <= value <= p.maximum):
            raise ValueError(f"{name}: {value} outside [{p.minimum}, {p.maximum}]")
        p.value = value
        return p

    def set_si(self, key: str, si_value: float) -> None:
        p = self._by_key[key]
        v = si_value / p.si_scale
        p.value = float(v) if p.type == REAL32 else int(round(v))

    def encode(self, p: Param) -> float:
        """Value for PARAM_VALUE.param_value in this flavour's encoding."""
        if p.type == REAL32:
            return float(p.value)
        if self.bytewise:
            raw = struct.pack(_INT_FORMATS[p.type], int(p.value)).ljust(4, b"\x00")
            return struct.unpack("<f", raw)[0]
        return float(p.value)

    def decode(self, wire_value: float, ptype: int) -> float | int:
        if ptype == REAL32:
            return float(wire_value)
        lo, hi = _INT_RANGES[ptype]
        if self.bytewise:
            raw = struct.pack("<f", wire_value)
            fmt = _INT_FORMATS[ptype]
            value = struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0]
        else:
            if not math.isfinite(wire_value):
                raise ValueError("integer parameter value must be finite")
            value = int(round(wire_value))
        if not lo <= value <= hi:
            raise ValueError(f"value {value} does not fit the parameter type")
        return value
