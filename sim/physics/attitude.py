"""Attitude layer: acceleration setpoint -> collective thrust and R_ref (paper eq. 5), then the geometric
SO(3) attitude controller of Lee, Leok and McClamroch (2010) -> body torque.

Frames: world NED, body FRD; rotor thrust pushes along -b3 (body up). The setpoint a_sp is a kinematic NED
acceleration with gravity excluded (as PX4 takes SET_POSITION_TARGET_LOCAL_NED type_mask 0x0C3F; negative
z is up). Eq. 5 in NED reads u = a_sp = g e3 + R_ref F_ref / m, so the specific force the rotors must make
is f_sp = R_ref F_ref / m = a_sp - g e3, which is limited (thrust floor and ceiling, tilt limit, with the
vertical component kept first) before b3_ref = -f_sp / |f_sp| and R_ref = [b1_ref, b2_ref, b3_ref] with
b1_ref in the plane of the yaw setpoint. The collective thrust is Lee's projection T = -m f_sp . (R e3).
Torque (regulation form, omega_ref = 0):
  e_R = 1/2 vee(R_ref^T R - R^T R_ref),  e_omega = omega,
  tau = J sat(-k_R e_R - k_omega e_omega) + omega x J omega,
sat clipping the roll/pitch angular acceleration to +-max_angular_accel (keeps the rotors off their limits);
yaw, whose authority is weak, as an angle error with a yaw-rate limit (see attitude_torque).
What this loop does not track, (R F - R_ref F_ref) / m, is the error the tube lumps into W.
"""

from __future__ import annotations

import math

import numpy as np

from ._kernel_jit import jit
from .params import VehicleParams, load_params
from .so3 import mat_mul


@jit
def limit_specific_force(ax, ay, az, g, tan_tilt_max, up_min, total_max):
    """f_sp = a_sp - g e3 (NED, per unit mass), limited: upward part in [up_min, total_max], tilt, |f_sp|."""
    up = g - az  # upward specific force (NED z down)
    if up < up_min:
        up = up_min
    if up > total_max:
        up = total_max
    horizontal = math.sqrt(ax * ax + ay * ay)
    h_max = up * tan_tilt_max
    h_norm = math.sqrt(max(total_max * total_max - up * up, 0.0))
    if h_norm < h_max:
        h_max = h_norm
    if horizontal > h_max:
        k = h_max / horizontal
        ax *= k
        ay *= k
    return ax, ay, -up


@jit
def reference_attitude(fx, fy, fz, yaw):
    """R_ref (row-major 9-tuple, FRD -> NED) with -b3_ref along f_sp and b1_ref in the yaw plane."""
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    b3x = -fx / n
    b3y = -fy / n
    b3z = -fz / n
    c1x = math.cos(yaw)
    c1y = math.sin(yaw)
    # b2 = b3 x c1 (c1z = 0), normalised
    b2x = -b3z * c1y
    b2y = b3z * c1x
    b2z = b3x * c1y - b3y * c1x
    m = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    b2x /= m
    b2y /= m
    b2z /= m
    # b1 = b2 x b3
    b1x = b2y * b3z - b2z * b3y
    b1y = b2z * b3x - b2x * b3z
    b1z = b2x * b3y - b2y * b3x
    return (b1x, b2x, b3x,
            b1y, b2y, b3y,
            b1z, b2z, b3z)


@jit
def collective_thrust(mass, fx, fy, fz, r02, r12, r22, thrust_min):
    """Lee's projection T = -m f_sp . b3 (b3 = R e3 = (r02, r12, r22)), floored at thrust_min (N)."""
    t = -mass * (fx * r02 + fy * r12 + fz * r22)
    if t < thrust_min:
        t = thrust_min
    return t


@jit
def attitude_torque(r00, r01, r02, r10, r11, r12, r20, r21, r22,
                    d00, d01, d02, d10, d11, d12, d20, d21, d22,
                    wx, wy, wz, jx, jy, jz, krx, kry, krz, kwx, kwy, kwz, alpha_max, yaw_rate_max):
    """Lee et al. (2010) torque (N m, FRD) for R, R_ref (row-major) and body rate omega; omega_ref = 0.

    Roll and pitch: u = sat(-k_R e_R - k_omega omega), clipped to +-alpha_max (rad/s^2) so that large steps
    do not drive the rotors into saturation. Yaw (weak authority): the heading error is taken as an angle,
    e_psi = atan2(M10 - M01, M00 + M11) (equal to the e_R component for small errors, but nonzero at
    180 deg), and flown as a rate loop u_z = k_omega (sat(-k_R / k_omega e_psi, yaw_rate_max) - omega_z),
    the same PD law while the rate stays under yaw_rate_max.
    """
    # M = R_ref^T R; e_R = 1/2 vee(M - M^T)
    m00, m01, m02, m10, m11, m12, m20, m21, _ = mat_mul(d00, d10, d20, d01, d11, d21, d02, d12, d22,
                                                       r00, r01, r02, r10, r11, r12, r20, r21, r22)
    ex = 0.5 * (m21 - m12)
    ey = 0.5 * (m02 - m20)
    ez = math.atan2(m10 - m01, m00 + m11)
    lx = jx * wx
    ly = jy * wy
    lz = jz * wz
    ux = min(max(-krx * ex - kwx * wx, -alpha_max), alpha_max)
    uy = min(max(-kry * ey - kwy * wy, -alpha_max), alpha_max)
    rate_sp = min(max(-krz / kwz * ez, -yaw_rate_max), yaw_rate_max)
    uz = kwz * (rate_sp - wz)
    tx = jx * ux + (wy * lz - wz * ly)
    ty = jy * uy + (wz * lx - wx * lz)
    tz = jz * uz + (wx * ly - wy * lx)
    return tx, ty, tz


def tracking_lag_s(params: VehicleParams | str | None = None) -> tuple[float, float, float]:
    """Lag (s) of the thrust acceleration behind an acceleration step, per NED axis, small steps.

    Horizontal: the attitude loop's time constant k_omega / k_R (integral of the error over the step
    size); vertical: the motor time constant. A setpoint change du at a period start thus leaves a
    period-mean tracking error of about (lag / dt) * du in that period (eq. 5's (R F - R_ref F_ref)/m).
    """
    p = load_params(params)
    return (p.k_omega_per_s[1] / p.k_R_per_s2[1], p.k_omega_per_s[0] / p.k_R_per_s2[0], p.time_constant_up_s)


class AttitudeController:
    """numpy front end of the attitude layer for one vehicle (the compiled loop calls the scalar functions)."""

    def __init__(self, params: VehicleParams | str | None = None):
        p = self.params = load_params(params)
        self.tan_tilt_max = math.tan(p.max_tilt_rad)
        total = 4 * p.thrust_max_n
        self.up_min = p.thrust_min_fraction * total / p.mass_kg
        self.total_max = p.thrust_max_fraction * total / p.mass_kg

    def specific_force(self, accel_sp_ned) -> np.ndarray:
        """Limited f_sp = a_sp - g e3 (m/s^2, NED): what R_ref F_ref / m is asked to be."""
        ax, ay, az = (float(v) for v in accel_sp_ned)
        return np.array(limit_specific_force(ax, ay, az, self.params.gravity_mps2, self.tan_tilt_max,
                                             self.up_min, self.total_max))

    def reference(self, accel_sp_ned, yaw_sp: float) -> tuple[float, np.ndarray]:
        """(|F_ref| in N, R_ref 3x3 FRD -> NED) for an acceleration setpoint (NED, gravity excluded)."""
        f = self.specific_force(accel_sp_ned)
        R_ref = np.array(reference_attitude(f[0], f[1], f[2], float(yaw_sp))).reshape(3, 3)
        return float(self.params.mass_kg * np.linalg.norm(f)), R_ref

    def thrust(self, accel_sp_ned, R) -> float:
        """Collective thrust (N) by projection of m f_sp on the current body up axis."""
        f = self.specific_force(accel_sp_ned)
        R = np.asarray(R, dtype=float)
        return collective_thrust(self.params.mass_kg, f[0], f[1], f[2], R[0, 2], R[1, 2], R[2, 2],
                                 self.up_min * self.params.mass_kg)

    def torque(self, R, omega_body, R_ref) -> np.ndarray:
        """Body torque (N m, FRD) of the geometric controller."""
        p = self.params
        r = [float(v) for v in np.asarray(R, dtype=float).ravel()]
        d = [float(v) for v in np.asarray(R_ref, dtype=float).ravel()]
        w = [float(v) for v in omega_body]
        return np.array(attitude_torque(*r, *d, *w, *p.inertia_kgm2, *p.k_R_per_s2, *p.k_omega_per_s,
                                       p.max_angular_accel_radps2, p.max_yaw_rate_radps))
