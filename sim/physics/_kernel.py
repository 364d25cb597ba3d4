"""The compiled inner loop: all physics substeps of one Quadrotor.step(dt) call in one call.

Per substep h (default 1 ms), world NED, body FRD:
  1. attitude layer (if armed): collective thrust by projection, Lee torque, mixer -> rotor commands
  2. body wrench of the actual rotor thrusts; first-order motor lag toward the commands
  3. translation  m v' = m g e3 + R F + m a_ext,  F = (0, 0, -T)   (eq. 2 in NED; a_ext per unit mass)
     p += h v + h^2/2 v',  v += h v';  ground contact (rest, no sinking, lift-off when thrust > weight)
  4. rotation  J w' = -w x J w + tau  by classical RK4 on w (tau held over the substep), then
     R <- R exp(Omega^) (Rodrigues) with the 4th-order Magnus/Hermite increment
     Omega = h/2 (w0 + w1) + h^2/12 (w0' - w1') + h^2/12 (w0 x w1)  (exactly on SO(3)).
State and parameters travel in flat float64 arrays (layouts below) so the same scalar code runs compiled
by numba or as plain Python.
"""

from __future__ import annotations

import math

from ._kernel_jit import jit
from .attitude import attitude_torque, collective_thrust, limit_specific_force, reference_attitude
from .disturbances import uniform_draw, wall_pull
from .rotors import allocate, body_wrench, motor_lag
from .so3 import exp_map, mat_mul

# state layout
S_POS, S_VEL, S_R, S_OMEGA, S_ROTOR = 0, 3, 6, 15, 18
S_RAND, S_TIME, S_NEXT_DRAW, S_ACC, S_LANDED, S_THRUST_ACC, S_SETPOINT = 22, 25, 26, 27, 30, 31, 34
N_STATE = 37
# parameter layout
P_MASS, P_G, P_J, P_S, P_KAPPA, P_FMIN, P_FMAX, P_TAU_UP, P_TAU_DOWN = 0, 1, 2, 5, 6, 7, 8, 9, 10
P_KR, P_KW, P_TAN_TILT, P_UP_MIN, P_TOTAL_MAX, P_GROUND = 11, 14, 17, 18, 19, 20
P_WALL_POINT, P_WALL_NORMAL, P_WALL_ACCEL, P_WALL_DECAY = 21, 24, 27, 28
P_RANDOM, P_HOLD, P_WIND, P_DRAG, P_ALPHA_MAX, P_YAW_RATE_MAX = 29, 30, 31, 34, 35, 36
N_PARAM = 37


@jit
def omega_dot(wx, wy, wz, jx, jy, jz, tx, ty, tz):
    """J^-1 (tau - w x J w), J diagonal (rad/s^2, FRD)."""
    lx = jx * wx
    ly = jy * wy
    lz = jz * wz
    return ((tx - (wy * lz - wz * ly)) / jx,
            (ty - (wz * lx - wx * lz)) / jy,
            (tz - (wx * ly - wy * lx)) / jz)


@jit
def step_kernel(x, q, rng, n, h, ax_sp, ay_sp, az_sp, yaw_sp, armed):
    """Advance the state x (in place) by n substeps of h seconds under a constant setpoint."""
    px, py, pz = x[S_POS], x[S_POS + 1], x[S_POS + 2]
    vx, vy, vz = x[S_VEL], x[S_VEL + 1], x[S_VEL + 2]
    r00, r01, r02 = x[S_R], x[S_R + 1], x[S_R + 2]
    r10, r11, r12 = x[S_R + 3], x[S_R + 4], x[S_R + 5]
    r20, r21, r22 = x[S_R + 6], x[S_R + 7], x[S_R + 8]
    wx, wy, wz = x[S_OMEGA], x[S_OMEGA + 1], x[S_OMEGA + 2]
    f1, f2, f3, f4 = x[S_ROTOR], x[S_ROTOR + 1], x[S_ROTOR + 2], x[S_ROTOR + 3]
    drx, dry, drz = x[S_RAND], x[S_RAND + 1], x[S_RAND + 2]
    t = x[S_TIME]
    t_next = x[S_NEXT_DRAW]
    accx, accy, accz = x[S_ACC], x[S_ACC + 1], x[S_ACC + 2]
    landed = x[S_LANDED] > 0.5
    atx, aty, atz = x[S_THRUST_ACC], x[S_THRUST_ACC + 1], x[S_THRUST_ACC + 2]
    s1 = int(rng[0])
    s2 = int(rng[1])

    mass = q[P_MASS]
    g = q[P_G]
    jx, jy, jz = q[P_J], q[P_J + 1], q[P_J + 2]
    s = q[P_S]
    kappa = q[P_KAPPA]
    fmin = q[P_FMIN]
    fmax = q[P_FMAX]
    alpha_up = 1.0 - math.exp(-h / q[P_TAU_UP])
    alpha_down = 1.0 - math.exp(-h / q[P_TAU_DOWN])
    krx, kry, krz = q[P_KR], q[P_KR + 1], q[P_KR + 2]
    kwx, kwy, kwz = q[P_KW], q[P_KW + 1], q[P_KW + 2]
    ground = q[P_GROUND]
    wall_on = q[P_WALL_ACCEL] > 0.0
    random_on = q[P_RANDOM] > 0.0
    r_max = q[P_RANDOM]
    hold = q[P_HOLD]
    drag = q[P_DRAG]
    alpha_max = q[P_ALPHA_MAX]
    yaw_rate_max = q[P_YAW_RATE_MAX]

    # the setpoint is constant over the call: limits and R_ref once
    fx = 0.0
    fy = 0.0
    fz = 0.0
    d00 = 1.0
    d01 = 0.0
    d02 = 0.0
    d10 = 0.0
    d11 = 1.0
    d12 = 0.0
    d20 = 0.0
    d21 = 0.0
    d22 = 1.0
    thrust_min = q[P_UP_MIN] * mass
    if armed != 0:
        fx, fy, fz = limit_specific_force(ax_sp, ay_sp, az_sp, g, q[P_TAN_TILT], q[P_UP_MIN], q[P_TOTAL_MAX])
        d00, d01, d02, d10, d11, d12, d20, d21, d22 = reference_attitude(fx, fy, fz, yaw_sp)
    hh = h * h
    c1 = 0.0
    c2 = 0.0
    c3 = 0.0
    c4 = 0.0

    for _ in range(n):
        # 1. attitude layer -> rotor commands
        if armed != 0:
            thrust_cmd = collective_thrust(mass, fx, fy, fz, r02, r12, r22, thrust_min)
            tx, ty, tz = attitude_torque(r00, r01, r02, r10, r11, r12, r20, r21, r22,
                                         d00, d01, d02, d10, d11, d12, d20, d21, d22,
                                         wx, wy, wz, jx, jy, jz, krx, kry, krz, kwx, kwy, kwz, alpha_max,
                                         yaw_rate_max)
            c1, c2, c3, c4 = allocate(thrust_cmd, tx, ty, tz, s, kappa, fmin, fmax)
        else:
            c1 = 0.0
            c2 = 0.0
            c3 = 0.0
            c4 = 0.0
        # 2. wrench of the actual rotors, then their lag toward the commands
        thrust, mx, my, mz = body_wrench(f1, f2, f3, f4, s, kappa)
        f1 = motor_lag(f1, c1, alpha_up, alpha_down)
        f2 = motor_lag(f2, c2, alpha_up, alpha_down)
        f3 = motor_lag(f3, c3, alpha_up, alpha_down)
        f4 = motor_lag(f4, c4, alpha_up, alpha_down)

        # 3. translation: thrust + gravity, external
        k = -thrust / mass
        atx = k * r02
        aty = k * r12
        atz = k * r22 + g
        ex = 0.0
        ey = 0.0
        ez = 0.0
        if wall_on:
            ex, ey, ez = wall_pull(px, py, pz, q[P_WALL_POINT], q[P_WALL_POINT + 1], q[P_WALL_POINT + 2],
                                   q[P_WALL_NORMAL], q[P_WALL_NORMAL + 1], q[P_WALL_NORMAL + 2], q[P_WALL_ACCEL],
                                   q[P_WALL_DECAY])
        if random_on:
            while t >= t_next - 1e-9:
                s1, s2, u = uniform_draw(s1, s2)
                drx = r_max * (2.0 * u - 1.0)
                s1, s2, u = uniform_draw(s1, s2)
                dry = r_max * (2.0 * u - 1.0)
                s1, s2, u = uniform_draw(s1, s2)
                drz = r_max * (2.0 * u - 1.0)
                t_next += hold
            ex += drx
            ey += dry
            ez += drz
        if drag > 0.0:
            ex -= drag * (vx - q[P_WIND])
            ey -= drag * (vy - q[P_WIND + 1])
            ez -= drag * (vz - q[P_WIND + 2])
        accx = atx + ex
        accy = aty + ey
        accz = atz + ez

        if landed:
            if armed != 0 and accz < 0.0:
                landed = False  # thrust exceeds weight (and any downward push): lift off
            else:
                accx = 0.0
                accy = 0.0
                accz = 0.0
        if not landed:
            px += h * vx + 0.5 * hh * accx
            py += h * vy + 0.5 * hh * accy
            pz += h * vz + 0.5 * hh * accz
            vx += h * accx
            vy += h * accy
            vz += h * accz
            if pz >= ground:  # touchdown: no sinking, the ground stops the vehicle
                pz = ground
                landed = True

        if landed:
            # resting on the ground: level, still, keeps its heading
            accx = 0.0
            accy = 0.0
            accz = 0.0
            vx = 0.0
            vy = 0.0
            vz = 0.0
            wx = 0.0
            wy = 0.0
            wz = 0.0
            psi = math.atan2(r10, r00)
            cp = math.cos(psi)
            sp = math.sin(psi)
            r00 = cp
            r01 = -sp
            r02 = 0.0
            r10 = sp
            r11 = cp
            r12 = 0.0
            r20 = 0.0
            r21 = 0.0
            r22 = 1.0
        else:
            # 4. rotation: RK4 on omega, Magnus increment, exponential map
            k1x, k1y, k1z = omega_dot(wx, wy, wz, jx, jy, jz, mx, my, mz)
            k2x, k2y, k2z = omega_dot(wx + 0.5 * h * k1x, wy + 0.5 * h * k1y, wz + 0.5 * h * k1z,
                                      jx, jy, jz, mx, my, mz)
            k3x, k3y, k3z = omega_dot(wx + 0.5 * h * k2x, wy + 0.5 * h * k2y, wz + 0.5 * h * k2z,
                                      jx, jy, jz, mx, my, mz)
            k4x, k4y, k4z = omega_dot(wx + h * k3x, wy + h * k3y, wz + h * k3z, jx, jy, jz, mx, my, mz)
            nx = wx + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
            ny = wy + h / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
            nz = wz + h / 6.0 * (k1z + 2.0 * k2z + 2.0 * k3z + k4z)
            k5x, k5y, k5z = omega_dot(nx, ny, nz, jx, jy, jz, mx, my, mz)
            ox = 0.5 * h * (wx + nx) + hh / 12.0 * (k1x - k5x) + hh / 12.0 * (wy * nz - wz * ny)
            oy = 0.5 * h * (wy + ny) + hh / 12.0 * (k1y - k5y) + hh / 12.0 * (wz * nx - wx * nz)
            oz = 0.5 * h * (wz + nz) + hh / 12.0 * (k1z - k5z) + hh / 12.0 * (wx * ny - wy * nx)
            wx = nx
            wy = ny
            wz = nz
            e00, e01, e02, e10, e11, e12, e20, e21, e22 = exp_map(ox, oy, oz)
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = mat_mul(r00, r01, r02, r10, r11, r12, r20, r21, r22,
                                                                  e00, e01, e02, e10, e11, e12, e20, e21, e22)
        t += h

    x[S_POS], x[S_POS + 1], x[S_POS + 2] = px, py, pz
    x[S_VEL], x[S_VEL + 1], x[S_VEL + 2] = vx, vy, vz
    x[S_R], x[S_R + 1], x[S_R + 2] = r00, r01, r02
    x[S_R + 3], x[S_R + 4], x[S_R + 5] = r10, r11, r12
    x[S_R + 6], x[S_R + 7], x[S_R + 8] = r20, r21, r22
    x[S_OMEGA], x[S_OMEGA + 1], x[S_OMEGA + 2] = wx, wy, wz
    x[S_ROTOR], x[S_ROTOR + 1], x[S_ROTOR + 2], x[S_ROTOR + 3] = f1, f2, f3, f4
    x[S_RAND], x[S_RAND + 1], x[S_RAND + 2] = drx, dry, drz
    x[S_TIME] = t
    x[S_NEXT_DRAW] = t_next
    x[S_ACC], x[S_ACC + 1], x[S_ACC + 2] = accx, accy, accz
    x[S_LANDED] = 1.0 if landed else 0.0
    x[S_THRUST_ACC], x[S_THRUST_ACC + 1], x[S_THRUST_ACC + 2] = atx, aty, atz
    x[S_SETPOINT], x[S_SETPOINT + 1], x[S_SETPOINT + 2] = fx, fy, fz + g
    rng[0] = s1
    rng[1] = s2
