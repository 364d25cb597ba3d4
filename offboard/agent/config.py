"""AgentConfig: how the agent flies (the scenario says what to regulate; this says how to get there), and the
default scenario origin in NED."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from offboard.errors import ConfigError


@dataclass
class AgentConfig:
    """How the agent flies (the scenario says what to regulate; this says how to get there)."""

    controller: str = "tube"                 # "tube" (TubeMPC) | "modified" (ModifiedTubeMPC)
    references: list | None = None           # paper positions (x, y, z) about the scenario origin; None: scenario's
    hold_s: float = 10.0                     # vehicle seconds of tube MPC per reference
    reference_ned: tuple | None = None       # absolute NED of the scenario origin; None: see default_reference_ned
    altitude_m: float = 2.0                  # default origin: this high above the local NED origin
    setpoint_rate_hz: float = 20.0           # re-send rate of the last setpoint (>= 10 Hz)
    setpoint_copies: int = 1                 # each new acceleration setpoint sent this many times back to back
                                             # (a link losing a share p of datagrams loses all of them p^N)
    stale_timeout_s: float = 1.0             # wall seconds without a fresh state -> zero accel, then Hold
    state_rate_hz: float = 50.0              # state stream rate requested
    target_rate_hz: float | None = None      # POSITION_TARGET_LOCAL_NED (the input check's echo) rate requested;
                                             # None: two per control period, at least 10 Hz, at most state_rate_hz
    state_source: str = "local_position_ned"  # or "odometry" (ODOMETRY, pose in LOCAL_NED, time_usec clock)
    pre_offboard_stream_s: float = 1.0       # vehicle seconds of the hold stream before switching to OFFBOARD
    ready_timeout_s: float = 120.0           # heartbeat, valid estimate, arming accepted: within this (s)
    transit_speed_mps: float = 1.0           # the transit carrot's speed (the autopilot's position control)
    max_transit_m: float = 20.0              # refuse before arming when the start point is farther away
    transit_timeout_s: float = 30.0          # vehicle seconds beyond the carrot's travel time
    takeoff_timeout_s: float = 40.0
    land_timeout_s: float = 60.0
    land: bool = True
    heartbeat_timeout_s: float | None = None  # None: ready_timeout_s
    quiet_streams: bool = True               # ask the vehicle to stop high-rate streams the agent does not read
    status: Callable[[str], None] | None = None  # the live one-line status, or None
    log: Callable[[str], None] | None = None     # events, or None
    commands_at_boundaries: bool = True     # send COMMAND_LONGs just before a boundary answer (<= 0.2 s late)
    telemetry: Callable[[dict], None] | None = None  # after each MPC step (e.g. MQTT), never blocking
    timesync_probe_hz: float = 0.0           # our own TIMESYNC requests (latency, clock map, state age); 0: none
    max_age_s: float = 0.5                   # a state age estimated beyond this is not trusted (0 is given)
    abort_outside_x: float | None = None     # in the tube phase, an estimate beyond X by more than this share of
                                             # X's half-width on any component: MPC stopped, zero acceleration,
                                             # then Hold (outcome left_x); None: fly on and report the violation

    def __post_init__(self):
        if self.controller not in ("tube", "modified"):
            raise ConfigError(f"controller must be 'tube' or 'modified' (got {self.controller!r})")
        if not self.setpoint_rate_hz >= 10.0:
            raise ConfigError("setpoint_rate_hz must be >= 10 (PX4 needs a steady setpoint stream)")
        if not (isinstance(self.setpoint_copies, int) and 1 <= self.setpoint_copies <= 5):
            raise ConfigError(f"setpoint_copies must be an integer 1..5 (got {self.setpoint_copies!r})")
        if self.target_rate_hz is not None and not (math.isfinite(self.target_rate_hz) and self.target_rate_hz > 0):
            raise ConfigError("target_rate_hz must be > 0 Hz (or None: two per control period)")
        if self.state_source not in ("local_position_ned", "odometry"):
            raise ConfigError("state_source must be 'local_position_ned' or 'odometry'")
        if not self.hold_s > 0:
            raise ConfigError("hold_s must be > 0 vehicle seconds")
        if not (math.isfinite(self.ready_timeout_s) and self.ready_timeout_s > 0):
            raise ConfigError("ready_timeout_s must be > 0 seconds")
        if not (math.isfinite(self.transit_speed_mps) and 0 < self.transit_speed_mps <= 5.0):
            raise ConfigError("transit_speed_mps must be in (0, 5] m/s")
        if not (math.isfinite(self.max_transit_m) and self.max_transit_m > 0):
            raise ConfigError("max_transit_m must be > 0 m")
        if self.abort_outside_x is not None and not (math.isfinite(self.abort_outside_x)
                                                     and self.abort_outside_x >= 0):
            raise ConfigError("abort_outside_x must be >= 0 (a share of X's half-width), or None")


def default_reference_ned(x0, altitude_m: float) -> tuple[float, float, float]:
    """The scenario origin in absolute NED when none is given: chosen so that x0's position lies straight
    above the local NED origin (the usual take-off point), with the origin ``altitude_m`` above it."""
    x0 = np.asarray(x0, dtype=float)
    return (float(-x0[0]), float(-x0[2]), float(-altitude_m))

