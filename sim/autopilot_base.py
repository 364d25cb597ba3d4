"""The simulated autopilot's state and what it shows: the MAVLink words of HEARTBEAT/EXTENDED_SYS_STATE, the
STATUSTEXT queue and entering a flight mode.

Job: `AutopilotBase` holds every piece of flight state (mode, setpoint, hold point, take-off target, RTL phase,
arming times, counters) and turns it into telemetry numbers; the jobs that change it are its subclasses'
(sim/autopilot_arming.py, sim/autopilot_setpoints.py, sim/autopilot_control.py), put together with the mode
machine and the commands in `Autopilot` (sim/autopilot.py). One class serves both flavours ("px4",
"ardupilot"): the two differ in a few answers and texts per job, each kept next to its counterpart.

Frames: NED (local origin at the start position's ground point), SI units. `now_us`: sim time in microseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np

from sim.modes import ARDUPILOT_MODES, PX4_MODES, Flavour, Mode, mavlink, px4_custom_mode
from sim.params_mavlink import ParamTable

if TYPE_CHECKING:
    from sim.startup import Startup

# MAVLink numbers: the dialect's own (named here for the autopilot's modules, the app and the tests)
M = mavlink
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED = M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED
MAV_RESULT_FAILED = M.MAV_RESULT_FAILED
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED = M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED
MAV_SEVERITY_CRITICAL, MAV_SEVERITY_WARNING = M.MAV_SEVERITY_CRITICAL, M.MAV_SEVERITY_WARNING
MAV_SEVERITY_NOTICE, MAV_SEVERITY_INFO = M.MAV_SEVERITY_NOTICE, M.MAV_SEVERITY_INFO
MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_ARDUPILOTMEGA = M.MAV_AUTOPILOT_PX4, M.MAV_AUTOPILOT_ARDUPILOTMEGA

# modes that hold a position point
HOLDING_MODES = frozenset((Mode.POSCTL, Mode.HOLD, Mode.LOITER, Mode.BRAKE))
# HEARTBEAT base_mode flags per mode
_MANUAL_INPUT = frozenset((Mode.POSCTL, Mode.ALT_HOLD, Mode.LOITER, Mode.STABILIZE))
_GUIDED = frozenset((Mode.POSCTL, Mode.HOLD, Mode.TAKEOFF, Mode.RTL, Mode.LAND, Mode.OFFBOARD, Mode.GUIDED,
                     Mode.LOITER, Mode.BRAKE))
_AUTO = frozenset((Mode.HOLD, Mode.TAKEOFF, Mode.RTL, Mode.LAND, Mode.OFFBOARD))
# modes that fly the companion's setpoints (PX4 Offboard, ArduPilot Guided)
SETPOINT_MODES = frozenset((Mode.OFFBOARD, Mode.GUIDED))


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


class AutopilotBase:
    """Flight state of a PX4-like (flavour "px4") or ArduPilot-copter-like (flavour "ardupilot") autopilot."""

    home_alt_amsl_m: float = 488.0  # set by the app from --home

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
    def flies_setpoints(self) -> bool:
        """In a mode that flies the companion's setpoints (SETPOINT_MODES)."""
        return self.mode in SETPOINT_MODES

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
        if mode in HOLDING_MODES or mode in (Mode.GUIDED, Mode.ALT_HOLD):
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
