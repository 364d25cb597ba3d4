"""Estimator warm-up and readiness as the real autopilots show it over MAVLink (`--startup realistic`).

Times are VEHICLE time (sim microseconds since boot), so lockstep runs through a warm-up as fast as the CPU allows.
The milestones are those of the recorded flights against the real autopilots (default parameters, SITL):

PX4 v1.15 (SIH), ready at W = 35.0 s by default:
  from boot       LOCAL_POSITION_NED, ODOMETRY, ESTIMATOR_STATUS, SYS_STATUS, HOME_POSITION are streamed (the local
                  estimate is there but unusable; LOCAL_POSITION_NED alone does not mean ready); HEARTBEAT
                  system_status UNINIT; ESTIMATOR_STATUS flags 0xE4; SYS_STATUS without GPS and without PREARM_CHECK
  0.954 W         EKF2 attitude and global position valid: ATTITUDE, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT start;
                  ESTIMATOR_STATUS flags 0x37F
  W               pre-flight checks pass: system_status STANDBY, SYS_STATUS GPS present and PREARM_CHECK healthy;
                  arming accepted. Before: COMMAND_ACK MAV_RESULT_TEMPORARILY_REJECTED with STATUSTEXT (CRITICAL)
                  "Arming denied: Resolve system health failures first\\t" (52 chars: PX4 sends it in two chunks).
ArduCopter 4.7 SITL (EKF3), ready at W = 41.6 s by default (the clock starts when the first TCP client connects):
  from boot       HEARTBEAT system_status BOOT; EKF_STATUS_REPORT flags 0x400 (uninitialised); no LOCAL_POSITION_NED
  0.072 W         system_status STANDBY ("ArduPilot Ready")
  0.144 W         EKF attitude: EKF_STATUS_REPORT 0xA7; arming possible in STABILIZE / ALT_HOLD
  0.240 W         GPS fix: GLOBAL_POSITION_INT carries a position (before: zeros)
  0.481 W         EKF origin set: GPS_GLOBAL_ORIGIN and HOME_POSITION, "EKF3 IMU0 origin set"
  W               "EKF3 IMU0 is using GPS": EKF_STATUS_REPORT 0x33F, LOCAL_POSITION_NED starts, arming in the
                  position modes (GUIDED, LOITER, ...) accepted. Before: COMMAND_ACK MAV_RESULT_FAILED with
                  STATUSTEXT (CRITICAL) "Arm: GPS 1: Bad fix" / "Arm: AHRS: waiting for home" /
                  "Arm: Need Position Estimate" (the checks ArduCopter runs on a MAVLink arm request).
`--estimator-warmup S` sets W; the other milestones scale with it. `--startup instant` (or a vehicle that starts in
the air) is ready at t = 0. This module only answers questions about time; sim/wire/telemetry.py and
sim/vehicle/vehicle.py send the messages.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from sim.autopilot.modes import Flavour, Mode, mavlink


class StartupKind(StrEnum):
    """--startup: the real autopilot's warm-up, or ready at t = 0."""

    REALISTIC = "realistic"
    INSTANT = "instant"


STARTUP_MODES = tuple(StartupKind)
DEFAULT_WARMUP_S = {Flavour.PX4: 35.0, Flavour.ARDUPILOT: 41.6}

MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_FAILED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_FAILED
MAV_SEVERITY_CRITICAL, MAV_SEVERITY_INFO = mavlink.MAV_SEVERITY_CRITICAL, mavlink.MAV_SEVERITY_INFO
MAV_STATE_UNINIT, MAV_STATE_BOOT = mavlink.MAV_STATE_UNINIT, mavlink.MAV_STATE_BOOT

PX4_ARMING_DENIED = "Arming denied: Resolve system health failures first\t"

# ESTIMATOR_STATUS flags (PX4) and EKF_STATUS_REPORT flags (ArduPilot) as recorded
PX4_EST_FLAGS_WARMUP, PX4_EST_FLAGS_VALID = 0x0E4, 0x37F
AP_EKF_UNINITIALISED, AP_EKF_ATTITUDE, AP_EKF_POSITION = 0x400, 0x0A7, 0x33F
# PX4 SYS_STATUS words (present, enabled, health) as recorded, during the warm-up and once ready
PX4_SYS_STATUS_WARMUP = (0x0220000D, 0x0221000D, 0x2220803F)
PX4_SYS_STATUS_READY = (0x0220002D, 0x0221002D, 0x3220803F)

# ArduCopter modes that need a position estimate to arm (Mode::requires_GPS)
AP_GPS_MODES = (Mode.GUIDED, Mode.LOITER, Mode.RTL, Mode.BRAKE, "POSHOLD", "AUTO")  # (the last two: not flown here)

# fractions of W (from the recorded flights: PX4 33.4 / 35.0; ArduPilot 3.0, 6.0, 10.0, 20.0 / 41.6)
_PX4_ATTITUDE = 33.4 / 35.0
_AP_STANDBY, _AP_ATTITUDE, _AP_GPS, _AP_ORIGIN = 3.0 / 41.6, 6.0 / 41.6, 10.0 / 41.6, 20.0 / 41.6


def check_startup(mode: str, warmup_s: float | None) -> None:
    """ValueError (one line, naming the flag) for a bad --startup / --estimator-warmup."""
    if mode not in STARTUP_MODES:
        raise ValueError(f"--startup: {mode!r} is not one of {', '.join(STARTUP_MODES)}")
    if warmup_s is not None and not (0.0 <= warmup_s <= 3600.0):
        raise ValueError(f"--estimator-warmup: {warmup_s!r} must be in 0..3600 vehicle seconds (e.g. 35)")


@dataclass
class Startup:
    """When the estimator of a `flavour` autopilot becomes usable, in vehicle microseconds."""

    flavour: str = Flavour.PX4
    mode: str = StartupKind.REALISTIC
    warmup_s: float | None = None
    in_air: bool = False  # a vehicle that starts flying has a converged estimator

    def __post_init__(self):
        check_startup(self.mode, self.warmup_s)
        w = DEFAULT_WARMUP_S[self.flavour] if self.warmup_s is None else float(self.warmup_s)
        if self.mode == StartupKind.INSTANT or self.in_air:
            w = 0.0
        self.realistic = self.mode == StartupKind.REALISTIC
        self.ready_us = int(round(w * 1e6))
        if self.flavour == Flavour.PX4:
            self.attitude_us = int(round(w * _PX4_ATTITUDE * 1e6))
            self.standby_us = self.ready_us
            self.gps_us = self.origin_us = self.attitude_us
        else:
            self.standby_us = int(round(w * _AP_STANDBY * 1e6))
            self.attitude_us = int(round(w * _AP_ATTITUDE * 1e6))
            self.gps_us = int(round(w * _AP_GPS * 1e6))
            self.origin_us = int(round(w * _AP_ORIGIN * 1e6))
        self._said: set[str] = set()

    @property
    def warmup_s_effective(self) -> float:
        return self.ready_us * 1e-6

    # ------------------------------------------------------------ what the estimator offers at t_us
    def local_position_valid(self, t_us: int) -> bool:
        """LOCAL_POSITION_NED (and ODOMETRY) are sent: PX4 always, ArduPilot once its EKF uses GPS."""
        return self.flavour == Flavour.PX4 or t_us >= self.ready_us

    def attitude_valid(self, t_us: int) -> bool:
        """ATTITUDE / ATTITUDE_QUATERNION are sent (PX4: once EKF2's attitude is valid)."""
        return self.flavour != Flavour.PX4 or t_us >= self.attitude_us

    def global_position_valid(self, t_us: int) -> bool:
        """PX4: GLOBAL_POSITION_INT is sent at all; ArduPilot: it carries a position (zeros before the GPS fix)."""
        return t_us >= (self.attitude_us if self.flavour == Flavour.PX4 else self.gps_us)

    def origin_set(self, t_us: int) -> bool:
        """ArduPilot: EKF origin and home are set (GPS_GLOBAL_ORIGIN, HOME_POSITION); PX4: home is valid at once."""
        return self.flavour == Flavour.PX4 or t_us >= self.origin_us

    def ready(self, t_us: int) -> bool:
        return t_us >= self.ready_us

    def system_status(self, t_us: int) -> int | None:
        """The HEARTBEAT system_status while starting up (None: the autopilot's own state applies)."""
        if self.flavour == Flavour.PX4:
            return MAV_STATE_UNINIT if t_us < self.standby_us else None
        return MAV_STATE_BOOT if t_us < self.standby_us else None

    def estimator_status_flags(self, t_us: int) -> int:
        return PX4_EST_FLAGS_VALID if t_us >= self.attitude_us else PX4_EST_FLAGS_WARMUP

    def ekf_status_flags(self, t_us: int) -> int:
        if t_us >= self.ready_us:
            return AP_EKF_POSITION
        return AP_EKF_ATTITUDE if t_us >= self.attitude_us else AP_EKF_UNINITIALISED

    def px4_sys_status(self, t_us: int) -> tuple[int, int, int]:
        return PX4_SYS_STATUS_READY if t_us >= self.ready_us else PX4_SYS_STATUS_WARMUP

    # ------------------------------------------------------------ arming
    def arming_refusal(self, t_us: int, mode: str) -> tuple[int, str] | None:
        """(MAV_RESULT, STATUSTEXT) the autopilot answers an arm request with before its estimator is ready,
        or None when the estimator does not stand in the way."""
        if self.flavour == Flavour.PX4:
            if t_us < self.ready_us:
                return MAV_RESULT_TEMPORARILY_REJECTED, PX4_ARMING_DENIED
            return None
        needs_position = mode in AP_GPS_MODES
        if needs_position and t_us < self.ready_us:
            if t_us < self.gps_us:
                return MAV_RESULT_FAILED, "Arm: GPS 1: Bad fix"
            if t_us < self.origin_us:
                return MAV_RESULT_FAILED, "Arm: AHRS: waiting for home"
            return MAV_RESULT_FAILED, "Arm: Need Position Estimate"
        if t_us < self.attitude_us:
            return MAV_RESULT_FAILED, "Arm: AHRS: EKF3 not started"
        return None

    # ------------------------------------------------------------ milestone texts
    def milestones(self, t_us: int) -> list[tuple[str, int, str]]:
        """(key, severity, STATUSTEXT) for the milestones passed by t_us and not yet reported (realistic only);
        key "origin" also asks the app to send GPS_GLOBAL_ORIGIN and HOME_POSITION."""
        if not self.realistic:
            return []
        if self.flavour == Flavour.PX4:
            # PX4 said nothing at these moments in the recorded flights
            table: tuple[tuple[str, int, int, str], ...] = ()
        else:
            table = (("standby", self.standby_us, MAV_SEVERITY_INFO, "ArduPilot Ready"),
                     ("attitude", self.attitude_us, MAV_SEVERITY_INFO, "EKF3 IMU0 tilt alignment complete"),
                     ("gps", self.gps_us, MAV_SEVERITY_INFO, "GPS 1: detected u-blox"),
                     ("origin", self.origin_us, MAV_SEVERITY_INFO, "EKF3 IMU0 origin set"),
                     ("ready", self.ready_us, MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS"))
        out: list[tuple[str, int, str]] = []
        for key, at_us, sev, text in table:
            if key not in self._said and t_us >= at_us:
                self._said.add(key)
                out.append((key, sev, text))
        return out
