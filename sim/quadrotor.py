"""The simulated vehicle's public interface (NED world frame, FRD body frame, SI units).

INTERIM STUB: a point mass with a first-order lag on acceleration, so that the autopilot and MAVLink
layers can be built against the final interface. The rigid body with rotation matrix, rotors, mixer,
geometric attitude controller and disturbances replace the internals; the interface stays.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY = 9.80665  # m/s^2


class Quadrotor:
    """A quadrotor that follows a kinematic NED acceleration setpoint (gravity excluded; negative z is up).

    Interface used by the autopilot (sim/autopilot.py):
      step(dt, accel_sp_ned, yaw_sp)   advance dt seconds of simulated time
      armed (bool, settable)           rotors spinning; disarmed rotors give no thrust
      time_s, position_ned, velocity_ned, acceleration_ned (m, m/s, m/s^2, NED)
      R (body FRD -> NED), quaternion (w, x, y, z), euler (roll, pitch, yaw rad), angular_velocity_body (rad/s, FRD)
      landed (bool): resting on the ground (z_ned >= ground_z_ned with no upward thrust surplus)
      mass_kg, max_tilt_rad, max_accel_up_mps2
    """

    def __init__(self, position_ned=(0.0, 0.0, 0.0), yaw: float = 0.0, seed: int = 0, ground_z_ned: float = 0.0):
        self.time_s = 0.0
        self.position_ned = np.array(position_ned, dtype=float)
        self.velocity_ned = np.zeros(3)
        self.acceleration_ned = np.zeros(3)
        self.yaw = float(yaw)
        self.ground_z_ned = float(ground_z_ned)
        self.armed = False
        self.landed = self.position_ned[2] >= self.ground_z_ned - 1e-6
        self.mass_kg = 2.0
        self.max_tilt_rad = math.radians(35.0)
        self.max_accel_up_mps2 = 8.0
        self._tau = 0.05
        self._rng = np.random.default_rng(seed)

    @property
    def R(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def quaternion(self) -> np.ndarray:
        return np.array([math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2)])

    @property
    def euler(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.yaw])

    @property
    def angular_velocity_body(self) -> np.ndarray:
        return np.zeros(3)

    def step(self, dt: float, accel_sp_ned, yaw_sp: float = 0.0) -> None:
        a_sp = np.asarray(accel_sp_ned, dtype=float)
        if not self.armed:
            a_sp = np.array([0.0, 0.0, GRAVITY])  # no thrust: free fall (stopped by the ground)
        n = max(1, int(math.ceil(dt / 0.001 - 1e-9)))
        h = dt / n
        for _ in range(n):
            self.acceleration_ned += (a_sp - self.acceleration_ned) * (h / self._tau)
            acc = self.acceleration_ned.copy()
            if self.landed and acc[2] >= -1e-9:
                self.velocity_ned[:] = 0.0
                self.acceleration_ned[:2] = 0.0
            else:
                self.landed = False
                self.velocity_ned += acc * h
                self.position_ned += self.velocity_ned * h
                if self.position_ned[2] >= self.ground_z_ned:
                    self.position_ned[2] = self.ground_z_ned
                    self.velocity_ned[:] = 0.0
                    self.landed = True
            self.time_s += h
        self.yaw = float(yaw_sp)
