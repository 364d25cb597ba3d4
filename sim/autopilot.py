"""Autopilot behaviour as PX4 (or ArduPilot copter) shows it over MAVLink: modes, arming, commands, setpoints.

The autopilot turns flight modes and offboard/guided setpoints into the vehicle's inputs: a kinematic NED
acceleration setpoint (gravity excluded, negative z is up) and a yaw setpoint for `Quadrotor.step`.
It knows MAVLink numbers (commands, custom modes, type_mask bits) but does no I/O: the vehicle process
(sim/app.py, sim/dispatch.py) decodes messages, calls the handlers here, and sends the acks and STATUSTEXTs queued in
`events`.

One job per module, put together in `Autopilot` here:
  sim/autopilot_base.py       the flight state, its telemetry words, the STATUSTEXT queue, entering a mode
  sim/autopilot_arming.py     arming, pre-arm checks, realistic refusals, auto-disarm
  sim/autopilot_setpoints.py  SET_POSITION_TARGET_LOCAL_NED intake (checks, type_mask, frames)
  sim/autopilot_control.py    the position/velocity cascade, RTL flight, following a setpoint
  sim/autopilot.py (this)     the mode machine: mode requests per flavour, commands, take-off/land, the 100 Hz
                              update and its failsafes
The split is by job, not by flavour: the app builds one `Autopilot` for either flavour, and PX4 and ArduCopter
differ in a few answers and texts per job, each kept next to its counterpart.

Frames: everything here is NED (local origin at the start position's ground point), SI units.
Times: `now_us` is sim time in microseconds (sim/clock.py).

Modes and their wire numbers: sim/modes.py (pymavlink's PX4 and ArduCopter tables); MAVLink numbers
(MAV_CMD_*, MAV_RESULT_*, ...) are the dialect's own constants.
"""

from __future__ import annotations

import math

import numpy as np

from sim.autopilot_arming import Arming
from sim.autopilot_base import (
    HOLDING_MODES,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    M,
)
from sim.autopilot_base import MAV_SEVERITY_WARNING as MAV_SEVERITY_WARNING  # re-exported: sim/app.py imports it here
from sim.autopilot_control import FlightControl
from sim.autopilot_setpoints import SetpointIntake
from sim.modes import (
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

FORCE_DISARM_MAGIC = 21196


class Autopilot(Arming, SetpointIntake, FlightControl):
    """PX4-like (flavour "px4") or ArduPilot-copter-like (flavour "ardupilot") flight modes for a Quadrotor."""

    # ---------------------------------------------------------------- mode requests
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

    # ---------------------------------------------------------------- take-off and landing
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

    # ---------------------------------------------------------------- the 100 Hz step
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
        if m in HOLDING_MODES:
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
