"""Autopilot behaviour as PX4 (or ArduPilot copter) shows it over MAVLink: modes, arming, commands, setpoints.

The autopilot turns flight modes and offboard/guided setpoints into the vehicle's inputs: a kinematic NED
acceleration setpoint (gravity excluded, negative z is up) and a yaw setpoint for `Quadrotor.step`.
It knows MAVLink numbers (commands, custom modes, type_mask bits) but does no I/O: the vehicle process
(sim/vehicle/vehicle.py, sim/wire/dispatch.py) decodes messages, calls the handlers here, and sends the acks and
the STATUSTEXTs queued in `events`.

`Autopilot` (this module) is the mode machine: it holds the flight state (mode, hold point, yaw setpoint, take-off
target, the kept setpoint), enters modes, runs the 100 Hz update and its failsafes, and shows its state in the
HEARTBEAT / EXTENDED_SYS_STATE words. It owns one object per job and delegates to it:
  texts     sim/autopilot/status_texts.py  the STATUSTEXT queue and its rate limit
  battery   sim/autopilot/battery.py       what is left of the pack
  arming    sim/autopilot/arming.py        arming, pre-arm checks, realistic refusals, auto-disarm
  intake    sim/autopilot/setpoints.py     SET_POSITION_TARGET_LOCAL_NED checks, type_mask, frames
  control   sim/autopilot/control.py       the position/velocity cascade, RTL flight, following a setpoint
and answers mode requests and commands with sim/autopilot/commands.py. The split is by job, not by flavour: the
vehicle builds one `Autopilot` for either flavour, and PX4 and ArduCopter differ in a few answers and texts per
job, each kept next to its counterpart.

Frames: everything here is NED (local origin at the start position's ground point), SI units.
Times: `now_us` is sim time in microseconds (sim/clock/pacing.py).

Modes and their wire numbers: sim/autopilot/modes.py (pymavlink's PX4 and ArduCopter tables); MAVLink numbers
(MAV_CMD_*, MAV_RESULT_*, ...) are the dialect's own constants (sim/autopilot/numbers.py).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from sim.autopilot import commands
from sim.autopilot.arming import Arming
from sim.autopilot.battery import Battery
from sim.autopilot.control import FlightControl, RtlPhase
from sim.autopilot.counters import AutopilotCounters
from sim.autopilot.modes import HOLDING_MODES, SETPOINT_MODES, Flavour, Mode, base_mode_flags, custom_mode_word
from sim.autopilot.numbers import MAV_SEVERITY_CRITICAL, MAV_SEVERITY_INFO, M
from sim.autopilot.param_table import ParamTable
from sim.autopilot.setpoints import Setpoint, SetpointIntake
from sim.autopilot.status_texts import Event, StatusTexts

if TYPE_CHECKING:
    from sim.autopilot.startup import Startup


class Autopilot:
    """PX4-like (flavour "px4") or ArduPilot-copter-like (flavour "ardupilot") flight modes for a Quadrotor."""

    home_alt_amsl_m: float = 488.0  # set by the vehicle from --home

    def __init__(self, quad, params: ParamTable, flavour: str = "px4", system_id: int = 1, component_id: int = 1,
                 startup: Startup | None = None):
        if flavour not in tuple(Flavour):
            raise ValueError(f"autopilot flavour must be 'px4' or 'ardupilot', not {flavour!r}")
        self.quad = quad
        self.params = params
        self.flavour = Flavour(flavour)
        self.system_id = system_id
        self.component_id = component_id
        self.counters = AutopilotCounters()
        self.texts = StatusTexts()
        self.events: list[Event] = self.texts.queue  # the STATUSTEXTs to send (the vehicle empties it)
        self.battery = Battery()
        self.arming = Arming(quad, params, self.flavour, self.texts, self.battery, startup)
        self.intake = SetpointIntake(quad, self.texts, self.counters, system_id, component_id)
        self.control = FlightControl(quad, params)
        self.mode = Mode.HOLD if self.flavour == Flavour.PX4 else Mode.STABILIZE
        self.setpoint: Setpoint | None = None
        self.home_ned = np.array(quad.position_ned, dtype=float)
        self.hold_point = np.array(quad.position_ned, dtype=float)
        self.yaw_sp = float(quad.euler[2])
        self.takeoff_target_ned: np.ndarray | None = None
        self.guided_takeoff = False
        self.guided_stopped = False
        self.now_us = 0

    def start_in_air(self, hold_point: np.ndarray) -> None:
        """A vehicle that starts in the air: armed, flying, holding there (PX4 Hold, ArduPilot Loiter)."""
        self.quad.armed = True
        self.arming.armed_since_us = 0
        self.arming.has_flown = True
        self.mode = Mode.HOLD if self.flavour == Flavour.PX4 else Mode.LOITER
        self.hold_point = np.array(hold_point, dtype=float)

    # ---------------------------------------------------------------- the parts' state, as the vehicle reads it
    @property
    def has_flown(self) -> bool:
        """Left the ground since arming (the auto-disarms and the hold on the ground read it)."""
        return self.arming.has_flown

    @has_flown.setter
    def has_flown(self, value: bool) -> None:
        self.arming.has_flown = bool(value)

    @property
    def battery_remaining(self) -> float:
        return self.battery.remaining

    @battery_remaining.setter
    def battery_remaining(self, value: float) -> None:
        self.battery.remaining = float(value)

    # ---------------------------------------------------------------- state for telemetry
    @property
    def armed(self) -> bool:
        return bool(self.quad.armed)

    @property
    def custom_mode(self) -> int:
        return custom_mode_word(self.flavour, self.mode)

    @property
    def base_mode(self) -> int:
        return base_mode_flags(self.mode, self.armed)

    @property
    def system_status(self) -> int:
        return M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY

    @property
    def landed_state(self) -> int:
        if self.quad.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode == Mode.TAKEOFF or self.guided_takeoff:
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode == Mode.LAND or (self.mode == Mode.RTL and self.control.rtl_phase == RtlPhase.LAND):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    @property
    def flies_setpoints(self) -> bool:
        """In a mode that flies the companion's setpoints (SETPOINT_MODES)."""
        return self.mode in SETPOINT_MODES

    @property
    def mode_name(self) -> str:
        return self.mode

    def prearm_failure(self) -> str:
        """'' when arming is allowed now, else the PX4/ArduPilot-style reason (SYS_STATUS's pre-arm bit)."""
        return self.arming.prearm_failure(self.mode, self.offboard_fresh())

    # ---------------------------------------------------------------- STATUSTEXT
    def say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (cut to 50 characters or sent in chunks, see sim/wire/telemetry.py `send_texts`)."""
        self.texts.say(severity, text)

    def say_limited(self, key: str, severity: int, text: str, every_s: float = 2.0) -> None:
        """Queue it unless a text of the same kind (`key`) was said less than every_s of sim time ago."""
        self.texts.say_limited(key, severity, text, self.now_us, every_s)

    # ---------------------------------------------------------------- mode changes
    def offboard_fresh(self) -> bool:
        """A setpoint arrived within the offboard loss timeout (PX4 COM_OF_LOSS_T)."""
        sp = self.setpoint
        return sp is not None and (self.now_us - sp.received_us) <= self.params.si("offboard_loss_s") * 1e6

    def enter(self, mode: Mode) -> None:
        q = self.quad
        p = np.array(q.position_ned, dtype=float)
        v = np.array(q.velocity_ned, dtype=float)
        if mode in HOLDING_MODES or mode in (Mode.GUIDED, Mode.ALT_HOLD):
            gain = max(self.params.si("xy_pos_gain"), 0.1)
            self.hold_point = p + np.clip(v / gain, -5.0, 5.0)  # the stopping point: no lurch back
            if q.landed:
                self.hold_point = p.copy()
        if mode == Mode.RTL:
            self.control.start_rtl()
        self.guided_takeoff = False if mode != Mode.GUIDED else self.guided_takeoff
        self.guided_stopped = False
        if mode != self.mode:
            self.yaw_sp = float(q.euler[2])
        self.mode = mode

    # ---------------------------------------------------------------- requests (sim/autopilot/commands.py)
    def set_mode(self, base_mode: float, custom_main_or_number: float, custom_sub: float = 0.0) -> tuple[int, str]:
        """DO_SET_MODE's parameters: (MAV_RESULT, reason)."""
        return commands.set_mode(self, base_mode, custom_main_or_number, custom_sub)

    def set_mode_word(self, base_mode: int, custom_mode: int) -> tuple[int, str]:
        """SET_MODE message (custom_mode as the 32-bit word)."""
        return commands.set_mode_word(self, base_mode, custom_mode)

    def request_mode(self, mode: Mode) -> tuple[int, str]:
        """Switch to one of this flavour's modes as a mode-change request for its wire number would."""
        return commands.request_mode(self, mode)

    def command(self, command: int, p: list[float]) -> tuple[int, str]:
        """A COMMAND_LONG/COMMAND_INT for the flight stack: (MAV_RESULT, text for STATUSTEXT or '')."""
        return commands.command(self, command, p)

    def arm(self, arm: bool, force: bool = False) -> tuple[int, str]:
        """Arm (hold where it stands, facing where it faces) or disarm: (MAV_RESULT, '')."""
        was_armed = self.armed
        result = self.arming.arm(arm, force, self.now_us, self.mode, self.offboard_fresh())
        if self.armed and not was_armed:
            self.hold_point = np.array(self.quad.position_ned, dtype=float)
            self.yaw_sp = float(self.quad.euler[2])
        self._after_disarm()
        return result

    def _after_disarm(self) -> None:
        if not self.armed:
            self.guided_takeoff = False

    def setpoint_local_ned(self, msg_time_boot_ms: int, target_system: int, target_component: int, frame: int,
                           type_mask: int, pos, vel, acc, yaw: float, yaw_rate: float) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED. Returns True if accepted; a rejection is said in STATUSTEXT (rate-limited)."""
        sp = self.intake.take(self.now_us, msg_time_boot_ms, target_system, target_component, frame, type_mask,
                              pos, vel, acc, yaw, yaw_rate)
        if sp is None:
            return False
        if self.flavour == Flavour.ARDUPILOT and self.guided_takeoff:
            # ArduCopter: any guided target ends NAV_TAKEOFF and is flown from here (on the ground: it stays there)
            self.guided_takeoff = False
            self.hold_point = np.array(self.quad.position_ned, dtype=float)
        self.setpoint = sp
        if self.flies_setpoints:
            self.guided_stopped = False
            if sp.yaw is not None:
                self.yaw_sp = sp.yaw
        return True

    # ---------------------------------------------------------------- the 100 Hz step
    def update(self, now_us: int, dt_s: float) -> tuple[list[float], float]:
        """Advance the flight logic to now_us; returns (accel_sp_ned, yaw_sp) for the next dt_s of physics."""
        self.now_us = int(now_us)
        q = self.quad
        ctl = self.control
        self.battery.drain(dt_s, self.armed)
        self._failsafes()
        self.arming.landing_logic(self.now_us, self.mode, self.mode == Mode.TAKEOFF or self.guided_takeoff)
        self._after_disarm()
        if not self.armed:
            return ctl.idle(), self.yaw_sp
        m = self.mode
        if m in HOLDING_MODES:
            a = ctl.idle() if (q.landed and not self.has_flown) else ctl.track(self.hold_point)
            if q.landed and self.has_flown:
                a = ctl.idle()
        elif m == Mode.TAKEOFF or (m == Mode.GUIDED and self.guided_takeoff):
            tgt = self.takeoff_target_ned
            assert tgt is not None  # set by every way into TAKEOFF and the guided takeoff
            a = ctl.track(tgt, vz_up=self.params.si("takeoff_speed_mps"))
            if abs(q.position_ned[2] - tgt[2]) < 0.1 and abs(q.velocity_ned[2]) < 0.3:
                if m == Mode.TAKEOFF:
                    self.enter(Mode.HOLD)
                    self.hold_point = np.array(tgt, dtype=float)
                else:
                    self.guided_takeoff = False
                    self.hold_point = np.array(tgt, dtype=float)
                self.say(MAV_SEVERITY_INFO, "Takeoff complete")
        elif m == Mode.LAND:
            a = ctl.idle() if q.landed else ctl.track(
                (self.hold_point[0], self.hold_point[1], math.nan),
                v_ff=(0.0, 0.0, self.params.si("land_speed_mps")), vz_dn=self.params.si("land_speed_mps"))
        elif m == Mode.RTL:
            a = ctl.rtl(self.home_ned)
        elif m == Mode.OFFBOARD:
            a, self.yaw_sp = ctl.follow(self.setpoint, self.hold_point, self.yaw_sp)
        elif m == Mode.GUIDED:
            if q.landed:  # ArduPilot: on the ground GUIDED waits for MAV_CMD_NAV_TAKEOFF (setpoints don't lift off)
                a = ctl.idle()
            elif self.setpoint is None or self.guided_stopped:
                a = ctl.idle() if q.landed else ctl.track(self.hold_point)
            else:
                a, self.yaw_sp = ctl.follow(self.setpoint, self.hold_point, self.yaw_sp)
        elif m == Mode.ALT_HOLD:
            a = ctl.track((math.nan, math.nan, self.hold_point[2]))
            a[0] = a[1] = 0.0
        else:  # STABILIZE with no pilot throttle: motors at idle
            a = ctl.idle()
        if not q.landed:
            self.has_flown = True
        return a, self.yaw_sp

    def _failsafes(self) -> None:
        if self.mode == Mode.OFFBOARD and not self.offboard_fresh():
            self.counters.failsafes += 1
            self.enter(Mode.HOLD)
            self.say(MAV_SEVERITY_CRITICAL, "Failsafe: offboard control lost, switching to Hold")
        if self.mode == Mode.GUIDED and self.setpoint is not None and not self.guided_stopped:
            sp = self.setpoint
            if sp.kind != "position" and self.now_us - sp.received_us > self.params.si("guided_timeout_s") * 1e6:
                self.guided_stopped = True
                gain = max(self.params.si("xy_pos_gain"), 0.1)
                self.hold_point = np.asarray(self.quad.position_ned) + np.clip(
                    np.asarray(self.quad.velocity_ned) / gain, -5.0, 5.0)
                self.say(MAV_SEVERITY_INFO, "Guided: setpoint timeout, stopping")
