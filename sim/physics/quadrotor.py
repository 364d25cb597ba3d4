"""The simulated vehicle (world NED, body FRD, SI units): a rigid body on SO(3) with four lagged,
saturating rotors, the acceleration-setpoint attitude layer and optional disturbances.

Equations (the paper's eqs. 1-4 written in NED, z down):
  p' = v,   m v' = m g e3 + R F + m a_ext,   R' = R Q(w),   J w' = -w x J w + tau,
with F = (0, 0, -T) the rotor thrust in the body, tau the rotor torque (sim/physics/rotors.py), the attitude layer
turning the kinematic acceleration setpoint (gravity excluded, PX4 type_mask 0x0C3F) and a yaw setpoint into
rotor commands (sim/physics/attitude.py, eq. 5), a_ext the disturbances per unit mass (sim/physics/disturbances.py).
The whole physics loop of one step(dt) call runs compiled (sim/physics/_kernel.py; numba if installed) at the
physics step of the parameter file (1 kHz default); R is advanced by the exponential map (Rodrigues).
"""

from __future__ import annotations

import math

import numpy as np

from . import _kernel as K
from ._kernel_jit import NUMBA
from .disturbances import DisturbanceConfig, seed_state
from .params import VehicleParams, load_params

GRAVITY = 9.80665  # m/s^2 (standard gravity; the parameter files use the same value)


class Quadrotor:
    """A quadrotor that follows a kinematic NED acceleration setpoint (gravity excluded; negative z is up).

    Interface used by the autopilot (sim/autopilot/autopilot.py):
      step(dt, accel_sp_ned, yaw_sp)   advance dt seconds of simulated time (substeps of physics_step_s)
      armed (bool, settable)           rotors spinning; disarmed rotors spin down to no thrust
      time_s, position_ned, velocity_ned, acceleration_ned (m, m/s, m/s^2, NED; acceleration kinematic)
      R (body FRD -> NED), quaternion (w, x, y, z), euler (roll, pitch, yaw rad), yaw, angular_velocity_body
      landed (bool): resting on the ground at ground_z_ned (lifts off only when thrust exceeds weight)
      mass_kg, max_tilt_rad, max_accel_up_mps2
    Extra read-outs: rotor_thrusts_n (4,), thrust_accel_ned (g e3 + R F / m: what the rotors make of the
      setpoint), setpoint_limited_ned (the setpoint after thrust and tilt limits), params, disturbances.

    params: None (x500), a bundled vehicle name ('x500', 'crazyflie'), a .toml path, or VehicleParams.
    disturbances: None or DisturbanceConfig (NED). seed: the random disturbance sequence.
    ground_z_ned: ground plane (NED z, m); None = no ground. velocity_ned, angular_velocity_body: initial
    rates (ignored when starting on the ground). hover=True starts armed and in flight with
    the rotors at hover thrust. physics_step_s overrides the parameter file's step (<= 2 ms).
    """

    def __init__(self, position_ned=(0.0, 0.0, 0.0), yaw: float = 0.0, seed: int = 0,
                 ground_z_ned: float | None = 0.0, params: VehicleParams | str | None = None,
                 disturbances: DisturbanceConfig | None = None, *, velocity_ned=(0.0, 0.0, 0.0),
                 angular_velocity_body=(0.0, 0.0, 0.0),
                 hover: bool = False, physics_step_s: float | None = None):
        p = self.params = load_params(params)
        d = self.disturbances = disturbances if disturbances is not None else DisturbanceConfig()
        if not isinstance(d, DisturbanceConfig):
            raise ValueError("disturbances must be a sim.physics.disturbances.DisturbanceConfig or None")
        self._h = float(physics_step_s if physics_step_s is not None else p.step_s)
        if not 0.0 < self._h <= 0.002:
            raise ValueError(f"physics_step_s must be in (0, 0.002] s (got {self._h})")
        self._h_ns = max(1, round(self._h * 1e9))
        pos = _vec3(position_ned, "position_ned")
        vel = _vec3(velocity_ned, "velocity_ned")
        omega = _vec3(angular_velocity_body, "angular_velocity_body")
        if not math.isfinite(yaw):
            raise ValueError("yaw must be finite (rad)")
        self.ground_z_ned = math.inf if ground_z_ned is None else float(ground_z_ned)

        q = np.zeros(K.N_PARAM)
        q[K.P_MASS] = p.mass_kg
        q[K.P_G] = p.gravity_mps2
        q[K.P_J:K.P_J + 3] = p.inertia_kgm2
        q[K.P_S] = p.rotor_offset_m
        q[K.P_KAPPA] = p.moment_ratio_m
        q[K.P_FMIN] = p.thrust_min_n
        q[K.P_FMAX] = p.thrust_max_n
        q[K.P_TAU_UP] = p.time_constant_up_s
        q[K.P_TAU_DOWN] = p.time_constant_down_s
        q[K.P_KR:K.P_KR + 3] = p.k_R_per_s2
        q[K.P_KW:K.P_KW + 3] = p.k_omega_per_s
        q[K.P_TAN_TILT] = math.tan(p.max_tilt_rad)
        q[K.P_UP_MIN] = p.thrust_min_fraction * 4 * p.thrust_max_n / p.mass_kg
        q[K.P_TOTAL_MAX] = p.thrust_max_fraction * 4 * p.thrust_max_n / p.mass_kg
        q[K.P_GROUND] = self.ground_z_ned
        if d.wall_active:
            q[K.P_WALL_POINT:K.P_WALL_POINT + 3] = d.wall_point_ned
            q[K.P_WALL_NORMAL:K.P_WALL_NORMAL + 3] = d.wall_normal_ned
            q[K.P_WALL_ACCEL] = d.wall_accel_max_mps2
            q[K.P_WALL_DECAY] = d.wall_decay_m
        q[K.P_RANDOM] = d.random_accel_max_mps2
        q[K.P_HOLD] = d.random_hold_s
        if d.wind_ned_mps is not None:
            q[K.P_WIND:K.P_WIND + 3] = d.wind_ned_mps
        q[K.P_DRAG] = d.drag_coeff
        q[K.P_ALPHA_MAX] = p.max_angular_accel_radps2
        q[K.P_YAW_RATE_MAX] = p.max_yaw_rate_radps
        self._q = q

        x = np.zeros(K.N_STATE)
        x[K.S_POS:K.S_POS + 3] = pos
        x[K.S_VEL:K.S_VEL + 3] = vel
        x[K.S_OMEGA:K.S_OMEGA + 3] = omega
        c, s = math.cos(yaw), math.sin(yaw)
        x[K.S_R:K.S_R + 9] = (c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
        x[K.S_ACC + 2] = 0.0
        x[K.S_THRUST_ACC + 2] = p.gravity_mps2
        x[K.S_SETPOINT + 2] = p.gravity_mps2
        self._x = x
        self._rng = seed_state(seed)
        self._armed = False
        self._time_ns = 0
        if hover:
            self._armed = True
            x[K.S_ROTOR:K.S_ROTOR + 4] = p.hover_thrust_n / 4
            x[K.S_THRUST_ACC + 2] = 0.0
            x[K.S_SETPOINT + 2] = 0.0
        # load (or compile) the compiled loop now, not in the first step of a running clock
        _step(x.copy(), q, self._rng.copy(), 0, self._h, 0.0, 0.0, 0.0, 0.0, 0)
        x[K.S_LANDED] = 1.0 if pos[2] >= self.ground_z_ned - 1e-6 else 0.0
        if x[K.S_LANDED]:
            x[K.S_POS + 2] = min(pos[2], self.ground_z_ned)
            x[K.S_VEL:K.S_VEL + 3] = 0.0
            x[K.S_OMEGA:K.S_OMEGA + 3] = 0.0

    # --- stepping ---------------------------------------------------------------------------------
    def step(self, dt: float, accel_sp_ned, yaw_sp: float = 0.0) -> None:
        """Advance dt seconds under a constant acceleration setpoint (m/s^2, NED, gravity excluded) and yaw."""
        if not dt > 0.0:
            if dt == 0.0:
                return
            raise ValueError(f"dt must be >= 0 seconds (got {dt!r})")
        ax, ay, az = accel_sp_ned
        ax = float(ax)
        ay = float(ay)
        az = float(az)
        yaw_sp = float(yaw_sp)
        if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az) and math.isfinite(yaw_sp)):
            raise ValueError("accel_sp_ned and yaw_sp must be finite numbers (reject NaN setpoints upstream)")
        dt_ns = round(dt * 1e9)
        n, rem = divmod(dt_ns, self._h_ns)
        if rem:  # not a multiple of the physics step: n + 1 equal substeps
            n += 1
            h = dt / n
        else:  # the usual case: exactly the physics step (bit-identical however dt is chunked)
            h = self._h
        self._x[K.S_TIME] = self._time_ns * 1e-9  # exact clock (integer ns); substeps advance it by h
        self._time_ns += dt_ns
        _step(self._x, self._q, self._rng, n, h, ax, ay, az, yaw_sp, 1 if self._armed else 0)

    # --- state read-outs --------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._armed

    @armed.setter
    def armed(self, value: bool) -> None:
        self._armed = bool(value)

    @property
    def time_s(self) -> float:
        """Simulated seconds since construction (kept as integer nanoseconds: no drift)."""
        return self._time_ns * 1e-9

    @property
    def position_ned(self) -> np.ndarray:
        return self._x[K.S_POS:K.S_POS + 3].copy()

    @position_ned.setter
    def position_ned(self, value) -> None:
        self._x[K.S_POS:K.S_POS + 3] = _vec3(value, "position_ned")

    @property
    def velocity_ned(self) -> np.ndarray:
        return self._x[K.S_VEL:K.S_VEL + 3].copy()

    @velocity_ned.setter
    def velocity_ned(self, value) -> None:
        self._x[K.S_VEL:K.S_VEL + 3] = _vec3(value, "velocity_ned")

    @property
    def acceleration_ned(self) -> np.ndarray:
        """Kinematic acceleration v' (m/s^2, NED) of the last substep; zero at rest (hover reads ~0)."""
        return self._x[K.S_ACC:K.S_ACC + 3].copy()

    @property
    def thrust_accel_ned(self) -> np.ndarray:
        """g e3 + R F / m (m/s^2, NED): the acceleration the rotors produce, without a_ext."""
        return self._x[K.S_THRUST_ACC:K.S_THRUST_ACC + 3].copy()

    @property
    def setpoint_limited_ned(self) -> np.ndarray:
        """The acceleration setpoint after thrust and tilt limits, g e3 + R_ref F_ref / m (m/s^2, NED)."""
        return self._x[K.S_SETPOINT:K.S_SETPOINT + 3].copy()

    @property
    def R(self) -> np.ndarray:
        """Rotation body FRD -> world NED."""
        return self._x[K.S_R:K.S_R + 9].reshape(3, 3).copy()

    @property
    def quaternion(self) -> np.ndarray:
        """(w, x, y, z), w >= 0, of R (body FRD -> NED), as MAVLink ATTITUDE_QUATERNION."""
        return _quaternion_of(self._x[K.S_R:K.S_R + 9])

    @property
    def euler(self) -> np.ndarray:
        """(roll, pitch, yaw) rad, ZYX convention (as MAVLink ATTITUDE)."""
        return np.array(_euler_of(self._x[K.S_R:K.S_R + 9].tolist()))

    def telemetry_state(self) -> tuple[list, list, list, list, list]:
        """(position NED, velocity NED, quaternion (w, x, y, z), euler (roll, pitch, yaw), body rates FRD) as lists
        of Python floats, from one read of the state: what the vehicle's telemetry is made of at an event time."""
        x = self._x
        r = x[K.S_R:K.S_R + 9].tolist()
        return (x[K.S_POS:K.S_POS + 3].tolist(), x[K.S_VEL:K.S_VEL + 3].tolist(), list(_quaternion_tuple(r)),
                list(_euler_of(r)), x[K.S_OMEGA:K.S_OMEGA + 3].tolist())

    @property
    def yaw(self) -> float:
        r = self._x
        return math.atan2(r[K.S_R + 3], r[K.S_R])

    @property
    def angular_velocity_body(self) -> np.ndarray:
        """Body rates (rad/s, FRD)."""
        return self._x[K.S_OMEGA:K.S_OMEGA + 3].copy()

    @property
    def rotor_thrusts_n(self) -> np.ndarray:
        """Actual (lagged) rotor thrusts, N, PX4 quad-x order."""
        return self._x[K.S_ROTOR:K.S_ROTOR + 4].copy()

    @property
    def landed(self) -> bool:
        return bool(self._x[K.S_LANDED] > 0.5)

    @property
    def mass_kg(self) -> float:
        return self.params.mass_kg

    @property
    def max_tilt_rad(self) -> float:
        return self.params.max_tilt_rad

    @property
    def max_accel_up_mps2(self) -> float:
        """Largest upward kinematic acceleration the attitude layer commands (m/s^2)."""
        return self.params.max_accel_up_mps2

    @property
    def physics_step_s(self) -> float:
        return self._h

    @property
    def compiled(self) -> bool:
        """True when the inner loop runs compiled by numba."""
        return NUMBA


_step = K.step_kernel


def _vec3(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} must be a finite 3-vector (NED); got {value!r}")
    return v


def _euler_of(r: list) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad, ZYX, of a row-major rotation matrix given as 9 floats."""
    return math.atan2(r[7], r[8]), math.asin(max(-1.0, min(1.0, -r[6]))), math.atan2(r[3], r[0])


def _quaternion_of(r) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a row-major rotation matrix (Shepperd's method)."""
    return np.array(_quaternion_tuple([float(v) for v in r]))


def _quaternion_tuple(r: list) -> tuple[float, float, float, float]:
    """_quaternion_of on 9 Python floats, in Python floats."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0:
        n = -n
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n
