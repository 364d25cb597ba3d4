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
    px = x[0]
    py = x[1]
    pz = x[2]
    vx = x[3]
    vy = x[4]
    vz = x[5]
    r00 = x[6]
    r01 = x[7]
    r02 = x[8]
    r10 = x[9]
    r11 = x[10]
    r12 = x[11]
    r20 = x[12]
    r21 = x[13]
    r22 = x[14]
    wx = x[15]
    wy = x[16]
    wz = x[17]
    f1 = x[18]
    f2 = x[19]
    f3 = x[20]
    f4 = x[21]
    drx = x[22]
    dry = x[23]
    drz = x[24]
    t = x[25]
    t_next = x[26]
    accx = x[27]
    accy = x[28]
    accz = x[29]
    landed = x[30] > 0.5
    atx = x[31]
    aty = x[32]
    atz = x[33]
    s1 = int(rng[0])
    s2 = int(rng[1])

    mass = q[0]
    g = q[1]
    jx = q[2]
    jy = q[3]
    jz = q[4]
    s = q[5]
    kappa = q[6]
    fmin = q[7]
    fmax = q[8]
    alpha_up = 1.0 - math.exp(-h / q[9])
    alpha_down = 1.0 - math.exp(-h / q[10])
    krx = q[11]
    kry = q[12]
    krz = q[13]
    kwx = q[14]
    kwy = q[15]
    kwz = q[16]
    ground = q[20]
    wall_on = q[27] > 0.0
    random_on = q[29] > 0.0
    r_max = q[29]
    hold = q[30]
    drag = q[34]
    alpha_max = q[35]
    yaw_rate_max = q[36]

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
    thrust_min = q[18] * mass
    if armed != 0:
        fx, fy, fz = limit_specific_force(ax_sp, ay_sp, az_sp, g, q[17], q[18], q[19])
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
            ex, ey, ez = wall_pull(px, py, pz, q[21], q[22], q[23], q[24], q[25], q[26], q[27], q[28])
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
            ex -= drag * (vx - q[31])
            ey -= drag * (vy - q[32])
            ez -= drag * (vz - q[33])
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
            th2 = ox * ox + oy * oy + oz * oz
            if th2 < 1e-12:
                a = 1.0 - th2 / 6.0
                b = 0.5 - th2 / 24.0
            else:
                th = math.sqrt(th2)
                a = math.sin(th) / th
                b = (1.0 - math.cos(th)) / th2
            # E = exp(Omega^) = I + a K + b K^2,  K^2 = Omega Omega^T - th2 I
            dg = 1.0 - b * th2
            e00 = dg + b * ox * ox
            e11 = dg + b * oy * oy
            e22 = dg + b * oz * oz
            e01 = b * ox * oy - a * oz
            e10 = b * ox * oy + a * oz
            e02 = b * ox * oz + a * oy
            e20 = b * ox * oz - a * oy
            e12 = b * oy * oz - a * ox
            e21 = b * oy * oz + a * ox
            n00 = r00 * e00 + r01 * e10 + r02 * e20
            n01 = r00 * e01 + r01 * e11 + r02 * e21
            n02 = r00 * e02 + r01 * e12 + r02 * e22
            n10 = r10 * e00 + r11 * e10 + r12 * e20
            n11 = r10 * e01 + r11 * e11 + r12 * e21
            n12 = r10 * e02 + r11 * e12 + r12 * e22
            n20 = r20 * e00 + r21 * e10 + r22 * e20
            n21 = r20 * e01 + r21 * e11 + r22 * e21
            n22 = r20 * e02 + r21 * e12 + r22 * e22
            r00 = n00
            r01 = n01
            r02 = n02
            r10 = n10
            r11 = n11
            r12 = n12
            r20 = n20
            r21 = n21
            r22 = n22
        t += h

    x[0] = px
    x[1] = py
    x[2] = pz
    x[3] = vx
    x[4] = vy
    x[5] = vz
    x[6] = r00
    x[7] = r01
    x[8] = r02
    x[9] = r10
    x[10] = r11
    x[11] = r12
    x[12] = r20
    x[13] = r21
    x[14] = r22
    x[15] = wx
    x[16] = wy
    x[17] = wz
    x[18] = f1
    x[19] = f2
    x[20] = f3
    x[21] = f4
    x[22] = drx
    x[23] = dry
    x[24] = drz
    x[25] = t
    x[26] = t_next
    x[27] = accx
    x[28] = accy
    x[29] = accz
    x[30] = 1.0 if landed else 0.0
    x[31] = atx
    x[32] = aty
    x[33] = atz
    x[34] = fx
    x[35] = fy
    x[36] = fz + g
    rng[0] = s1
    rng[1] = s2
