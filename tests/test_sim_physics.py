"""Physics of the simulated quadrotor (sim/physics/quadrotor.py and its parts): equilibrium, step response,
conservation laws, SO(3) integration, rotor saturation, ground contact, disturbances, parameter files."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.physics.attitude import AttitudeController, tracking_lag_s
from sim.physics.disturbances import DisturbanceConfig
from sim.physics.params import VehicleParams, available_vehicles, load_params
from sim.physics.quadrotor import GRAVITY, Quadrotor
from sim.physics.rotors import allocate_thrusts, mixer_matrix, wrench_of

ROOT = Path(__file__).resolve().parents[1]


def fly(q: Quadrotor, seconds: float, accel_sp=(0.0, 0.0, 0.0), yaw_sp=0.0, dt=0.001):
    """Step q for `seconds` at a constant setpoint; returns per-step thrust_accel_ned samples (n, 3)."""
    n = int(round(seconds / dt))
    out = np.empty((n, 3))
    for i in range(n):
        q.step(dt, accel_sp, yaw_sp)
        out[i] = q.thrust_accel_ned
    return out


@pytest.fixture(params=["x500", "crazyflie"])
def vehicle(request):
    return request.param


# --- equilibrium and response ---------------------------------------------------------------------

def test_hover_is_an_equilibrium(vehicle):
    q = Quadrotor((1.0, -2.0, -5.0), yaw=0.7, params=vehicle, hover=True, ground_z_ned=None)
    fly(q, 10.0, (0.0, 0.0, 0.0), 0.7, dt=0.01)
    p = q.params
    assert np.allclose(q.position_ned, (1.0, -2.0, -5.0), atol=1e-6)
    assert np.allclose(q.velocity_ned, 0.0, atol=1e-7)
    assert np.allclose(q.euler, (0.0, 0.0, 0.7), atol=1e-9)
    assert np.allclose(q.rotor_thrusts_n, p.mass_kg * p.gravity_mps2 / 4, rtol=1e-9)
    assert np.allclose(q.acceleration_ned, 0.0, atol=1e-9)
    assert not q.landed and q.armed


def test_takeoff_from_the_ground_and_hold():
    q = Quadrotor()
    assert q.landed and not q.armed
    q.armed = True
    fly(q, 1.0, (0.0, 0.0, 0.0), dt=0.01)  # thrust = weight: still resting
    assert q.landed and q.position_ned[2] == 0.0
    fly(q, 2.0, (0.0, 0.0, -1.0), dt=0.01)
    assert not q.landed
    z = q.position_ned[2]
    assert -2.3 < z < -1.6  # about -1/2 * 1 m/s^2 * (2 s)^2, minus the motor spin-up
    assert q.velocity_ned[2] == pytest.approx(-2.0, abs=0.1)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_acceleration_step_reached_within_attitude_time_constant(vehicle, axis):
    """A 0.5 m/s^2 step along N, E or D is reached with the loop's time constant.

    The lag of the horizontal response (integral of the error over the step size) is the attitude loop's
    time constant k_omega / k_R; vertically it is the motor time constant. Within 10 % after 0.3 s,
    within 2 % after 0.7 s.
    """
    q = Quadrotor((0, 0, -10), params=vehicle, hover=True, ground_z_ned=None)
    fly(q, 0.2)
    a_sp = np.zeros(3)
    a_sp[axis] = 0.5
    acc = fly(q, 1.0, a_sp)
    err = np.linalg.norm(acc - a_sp, axis=1)
    tau = tracking_lag_s(vehicle)[axis]
    lag = np.sum(a_sp[axis] - acc[:, axis]) * 0.001 / 0.5
    assert lag == pytest.approx(tau, rel=0.05)
    assert err[0] > 0.3  # a lagged response, not an instantaneous one
    assert err[300:].max() < 0.05
    assert err[700:].max() < 0.01
    # the measured kinematic acceleration agrees (no disturbance configured)
    assert np.allclose(q.acceleration_ned, a_sp, atol=2e-3)


def per_period_tracking_error(q: Quadrotor, accel_of_t, periods: int, dt: float = 0.1) -> np.ndarray:
    """Per control period, the mean of (g e3 + R F / m) - a_sp (eq. 5's (R F - R_ref F_ref) / m), (k, 3)."""
    n = int(round(dt / 0.001))
    out = np.zeros((periods, 3))
    for k in range(periods):
        for i in range(n):
            a = accel_of_t(k * dt + i * 0.001)
            q.step(0.001, a)
            out[k] += (q.thrust_accel_ned - a) / n
    return out


def test_tracking_error_within_the_tube_allowance_for_moderate_inputs():
    """The paper's W allows 0.2 m/s^2 of attitude-loop tracking error per period (x500 defaults).

    Holds for a 0.5 m/s^2 step in a period and for a smooth (0.5 Hz) input held per period; a full
    1 m/s^2 step exceeds it (about 0.45 m/s^2: the loop's lag k_omega / k_R over dt = 0.1 s).
    """
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None)
    step = per_period_tracking_error(q, lambda t: (0.5, 0.0, -0.5), 10)
    assert np.abs(step).max() < 0.2
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None)
    held = lambda t: math.floor(t / 0.1 + 1e-9) * 0.1  # noqa: E731  zero-order hold at the period
    sine = per_period_tracking_error(q, lambda t: (0.5 * math.sin(math.pi * held(t)), 0.0, 0.0), 40)
    assert np.abs(sine).max() < 0.1
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None)
    big = per_period_tracking_error(q, lambda t: (1.0, 0.0, 0.0), 3)
    assert 0.3 < np.abs(big[0, 0]) < 0.5  # honest: large steps are not absorbed by 0.2


def test_acceleration_goes_the_commanded_way_in_ned_and_frd():
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None)
    fly(q, 0.5, (1.0, 0.0, 0.0))
    assert q.euler[1] < -0.05  # nose down to accelerate north
    assert q.velocity_ned[0] > 0.2
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None)
    fly(q, 0.5, (0.0, 1.0, 0.0))
    assert q.euler[0] > 0.05  # right side down to accelerate east
    assert q.velocity_ned[1] > 0.2
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None)
    fly(q, 0.5, (0.0, 0.0, -1.0))
    assert q.velocity_ned[2] < -0.2  # negative z is up


def test_yaw_setpoint_and_quaternion_agree_with_R():
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None)
    fly(q, 4.0, (0.3, -0.2, 0.0), yaw_sp=1.0, dt=0.01)
    assert q.euler[2] == pytest.approx(1.0, abs=2e-3)
    w, x, y, z = q.quaternion
    R_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R_q, q.R, atol=1e-12)
    roll, pitch, yaw = q.euler
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R_e = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                    [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                    [-sp, cp * sr, cp * cr]])
    assert np.allclose(R_e, q.R, atol=1e-12)


@pytest.mark.parametrize("turn", [1.0, -2.5, math.pi])
def test_heading_turns_including_half_a_turn(vehicle, turn):
    """Yaw has little authority: the turn is rate limited, converges, and 180 deg is not stuck."""
    q = Quadrotor((0, 0, -10), hover=True, ground_z_ned=None, params=vehicle)
    rate = q.params.max_yaw_rate_radps
    for _ in range(int(abs(turn) / rate / 0.1) + 30):
        q.step(0.1, (0.2, 0.0, 0.0), turn)
        assert abs(q.angular_velocity_body[2]) < 1.1 * rate
    err = (q.euler[2] - turn + math.pi) % (2 * math.pi) - math.pi
    assert abs(err) < 2e-3
    assert abs(q.position_ned[2] + 10) < 0.02  # height kept while turning


def test_tilt_and_thrust_limits_of_the_attitude_layer():
    q = Quadrotor((0, 0, -50), hover=True, ground_z_ned=None)
    fly(q, 2.0, (30.0, 0.0, 0.0), dt=0.01)  # far beyond the tilt limit
    tilt = math.acos(q.R[2, 2])
    assert tilt == pytest.approx(q.max_tilt_rad, abs=0.01)
    sp = q.setpoint_limited_ned
    assert math.atan2(sp[0], GRAVITY - sp[2]) == pytest.approx(q.max_tilt_rad, abs=1e-9)
    q = Quadrotor((0, 0, -50), hover=True, ground_z_ned=None)
    fly(q, 1.0, (0.0, 0.0, -100.0), dt=0.01)
    assert q.acceleration_ned[2] == pytest.approx(-q.max_accel_up_mps2, rel=1e-6)


# --- conservation and SO(3) -----------------------------------------------------------------------

def test_torque_free_rigid_body_conserves_angular_momentum_and_energy():
    """No input, no gravity: world angular momentum R J w and rotational energy stay (tumbling body)."""
    p = load_params().with_(gravity_mps2=0.0, inertia_kgm2=(0.02, 0.03, 0.045))
    J = np.diag(p.inertia_kgm2)
    q = Quadrotor((0, 0, -10), params=p, ground_z_ned=None, velocity_ned=(0.3, -0.2, 0.1),
                  angular_velocity_body=(3.0, 0.3, 2.0))  # close to the unstable middle axis
    w0 = q.angular_velocity_body
    L0, E0 = q.R @ J @ w0, 0.5 * w0 @ J @ w0
    Rs = []
    for _ in range(20):
        q.step(1.0, (0.0, 0.0, 0.0))
        Rs.append(q.R)
    w = q.angular_velocity_body
    assert np.linalg.norm(q.R @ J @ w - L0) / np.linalg.norm(L0) < 1e-9
    assert abs(0.5 * w @ J @ w - E0) / E0 < 1e-9
    assert np.ptp([R[0, 0] for R in Rs]) > 0.5  # it really tumbled
    # linear momentum: constant velocity, straight line
    assert np.allclose(q.velocity_ned, (0.3, -0.2, 0.1), atol=1e-12)
    assert np.allclose(q.position_ned, np.array([0, 0, -10]) + 20 * np.array([0.3, -0.2, 0.1]), atol=1e-9)


def test_free_fall_is_exact_when_disarmed():
    q = Quadrotor((0, 0, -100), ground_z_ned=None, velocity_ned=(1.0, 0.0, -2.0))
    q.step(2.0, (0.0, 0.0, 0.0))
    t = 2.0
    assert q.time_s == pytest.approx(t, abs=1e-15)
    expected = np.array([t, 0.0, -100 - 2 * t + 0.5 * GRAVITY * t * t])
    assert np.allclose(q.position_ned, expected, atol=1e-9)
    assert np.allclose(q.velocity_ned, (1.0, 0.0, -2.0 + GRAVITY * t), atol=1e-9)


@pytest.mark.timeout(60)
def test_rotation_stays_orthogonal_over_a_long_flight():
    """One hour of manoeuvres at 1 kHz (3.6 million exponential-map steps): ||R^T R - I|| < 1e-9."""
    q = Quadrotor((0, 0, -1000), hover=True, ground_z_ned=None)
    rng = np.random.default_rng(1)
    for _k in range(3600):
        a = rng.uniform(-3, 3, 3)
        q.step(1.0, a, yaw_sp=rng.uniform(-math.pi, math.pi))
    R = q.R
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-9
    assert abs(np.linalg.det(R) - 1.0) < 1e-9
    assert q.time_s == pytest.approx(3600.0, abs=1e-9)


# --- rotors ---------------------------------------------------------------------------------------

def test_mixer_round_trip_inside_the_limits(vehicle):
    p = load_params(vehicle)
    f = np.array([0.3, 0.45, 0.4, 0.35]) * p.thrust_max_n
    T, tau = wrench_of(p, f)
    assert np.allclose(mixer_matrix(p) @ f, np.r_[T, tau])
    assert np.allclose(allocate_thrusts(p, T, tau), f, atol=1e-12)


def test_rotor_saturation_really_happens():
    p = load_params()
    f_max = p.thrust_max_n
    # collective beyond four rotors at full thrust: all pinned at the limit, wrench short of the command
    f = allocate_thrusts(p, 10 * f_max, (0.0, 0.0, 0.0))
    assert np.allclose(f, f_max)
    # roll torque beyond the authority: rotors at both limits, torque capped
    f = allocate_thrusts(p, 2 * f_max, (-50.0, 0.0, 0.0))
    assert f.max() == pytest.approx(f_max) and f.min() == pytest.approx(p.thrust_min_n)
    T, tau = wrench_of(p, f)
    assert abs(tau[0]) < 50.0 and tau[0] < 0
    # yaw gives way first: a huge yaw demand with a roll demand keeps the roll torque
    f = allocate_thrusts(p, 2 * f_max, (0.5, 0.0, 100.0))
    T, tau = wrench_of(p, f)
    assert tau[0] == pytest.approx(0.5, rel=1e-9) and 0 < tau[2] < 100.0
    assert (f <= f_max + 1e-12).all() and (f >= p.thrust_min_n - 1e-12).all()
    # in flight: with the attitude layer's ceiling at 100 %, a huge climb command pins all rotors
    q = Quadrotor((0, 0, -50), hover=True, ground_z_ned=None, params=p.with_(thrust_max_fraction=1.0))
    fly(q, 0.5, (0.0, 0.0, -1e3), dt=0.01)
    assert np.allclose(q.rotor_thrusts_n, f_max, rtol=1e-6)
    assert q.acceleration_ned[2] == pytest.approx(g_max := -(4 * f_max / p.mass_kg - GRAVITY), rel=1e-5)
    assert g_max < 0


def test_motor_lag_is_first_order():
    p = load_params()
    q = Quadrotor((0, 0, -50), hover=True, ground_z_ned=None, params=p.with_(thrust_max_fraction=1.0))
    f0 = p.mass_kg * GRAVITY / 4
    q.step(p.time_constant_up_s, (0.0, 0.0, -1e3))
    f = q.rotor_thrusts_n
    # after one time constant, 1 - 1/e of the way to the limit (exact discrete lag, command held)
    expected = f0 + (p.thrust_max_n - f0) * (1 - math.exp(-1.0))
    assert np.allclose(f, expected, rtol=2e-3)


# --- ground ---------------------------------------------------------------------------------------

def test_ground_contact_rest_no_sinking_lift_off_only_above_weight():
    q = Quadrotor((0, 0, -3.0), ground_z_ned=-1.0)
    assert not q.landed
    fly(q, 2.0, dt=0.01)  # disarmed: falls and lands on the ground plane
    assert q.landed
    assert q.position_ned[2] == -1.0
    assert np.allclose(q.velocity_ned, 0.0) and np.allclose(q.angular_velocity_body, 0.0)
    q.armed = True
    fly(q, 1.0, (0.0, 0.0, 3.0), dt=0.01)  # pushing down: no sinking
    assert q.landed and q.position_ned[2] == -1.0
    fly(q, 1.0, (2.0, -1.0, 0.0), dt=0.01)  # thrust = weight, horizontal command: still resting, level
    assert q.landed and q.position_ned[2] == -1.0 and np.allclose(q.euler[:2], 0.0)
    fly(q, 0.5, (0.0, 0.0, -0.5), dt=0.01)  # thrust above weight: lifts off
    assert not q.landed and q.position_ned[2] < -1.0
    fly(q, 3.0, (0.0, 0.0, 0.3), dt=0.01)  # descend: touches down and rests again
    assert q.landed and q.position_ned[2] == -1.0 and np.allclose(q.velocity_ned, 0.0)


def test_disarm_in_flight_falls_to_ground():
    q = Quadrotor((0, 0, -2.0), hover=True)
    q.armed = False
    fly(q, 1.5, dt=0.01)
    assert q.landed and q.position_ned[2] == 0.0
    assert np.allclose(q.rotor_thrusts_n, 0.0, atol=1e-6)


# --- disturbances ---------------------------------------------------------------------------------

def test_wall_pull_formula_bound_and_direction():
    d = DisturbanceConfig(wall_point_ned=(0.0, -0.8, 0.0), wall_normal_ned=(0.0, 2.0, 0.0),
                          wall_accel_max_mps2=0.25, wall_decay_m=0.3)
    assert d.wall_normal_ned == (0.0, 1.0, 0.0)  # normalised
    for y in (-0.8, -0.5, 0.0, 1.0, 5.0):
        a = d.wall_accel((3.0, y, -2.0))
        dist = y + 0.8
        assert a == pytest.approx([0.0, -0.25 * math.exp(-dist / 0.3), 0.0], abs=1e-15)
    assert d.wall_accel((0.0, -2.0, 0.0))[1] == pytest.approx(-0.25)  # behind the plane: clamped at d = 0
    # oblique normal: the pull is along -n, magnitude bounded by the maximum
    d2 = DisturbanceConfig(wall_point_ned=(1.0, 1.0, 1.0), wall_normal_ned=(1.0, 1.0, 0.0),
                           wall_accel_max_mps2=0.5, wall_decay_m=1.0)
    a = d2.wall_accel((2.0, 3.0, 0.0))
    n = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    assert np.allclose(a / np.linalg.norm(a), -n)
    assert np.linalg.norm(a) == pytest.approx(0.5 * math.exp(-3 / math.sqrt(2)))


def test_wall_pull_acts_on_the_vehicle():
    d = DisturbanceConfig(wall_point_ned=(0.0, -0.8, 0.0), wall_normal_ned=(0.0, 1.0, 0.0),
                          wall_accel_max_mps2=0.25, wall_decay_m=0.3)
    q = Quadrotor((0, 0, -5), hover=True, ground_z_ned=None, disturbances=d)
    q.step(0.001, (0.0, 0.0, 0.0))
    ext = q.acceleration_ned - q.thrust_accel_ned
    assert ext == pytest.approx([0.0, -0.25 * math.exp(-0.8 / 0.3), 0.0], abs=1e-6)
    fly(q, 2.0, dt=0.01)
    assert q.velocity_ned[1] < 0  # drawn toward the wall


def test_random_accel_bounded_held_and_seeded():
    r, hold = 0.1, 0.02
    d = DisturbanceConfig(random_accel_max_mps2=r, random_hold_s=hold)

    def series(seed):
        q = Quadrotor((0, 0, -5), hover=True, ground_z_ned=None, disturbances=d, seed=seed)
        out = []
        for _ in range(4000):
            q.step(0.001, (0.0, 0.0, 0.0))
            out.append(q.acceleration_ned - q.thrust_accel_ned)
        return np.array(out)

    a = series(7)
    assert np.abs(a).max() <= r + 1e-12
    assert np.abs(a).max() > 0.95 * r and a.min() < -0.95 * r  # spans the interval
    assert np.abs(a.mean(0)).max() < 0.015
    blocks = a.reshape(-1, 20, 3)  # held for hold_s = 20 physics steps
    assert np.allclose(blocks, blocks[:, :1, :])
    assert (np.abs(np.diff(blocks[:, 0, :], axis=0)) > 0).all(axis=1).mean() > 0.9
    assert np.array_equal(a, series(7))
    assert not np.allclose(a, series(8))


def test_wind_with_linear_drag_carries_the_vehicle_to_wind_speed():
    d = DisturbanceConfig(wind_ned_mps=(2.0, -1.0, 0.0), drag_coeff=0.5)
    q = Quadrotor((0, 0, -5), hover=True, ground_z_ned=None, disturbances=d)
    q.step(0.001, (0.0, 0.0, 0.0))
    ext = q.acceleration_ned - q.thrust_accel_ned
    assert ext == pytest.approx([1.0, -0.5, 0.0], abs=1e-3)  # -c (v - wind) at v = 0
    fly(q, 20.0, dt=0.05)
    assert np.allclose(q.velocity_ned, (2.0, -1.0, 0.0), atol=1e-3)


def test_disturbances_from_paper_axes():
    d = DisturbanceConfig.from_paper_axes(
        {"wall_axis": "y", "wall_position_m": -0.8, "wall_accel_max_mps2": 0.25, "wall_decay_m": 0.3,
         "random_accel_max_mps2": 0.1, "random_hold_s": 0.02, "tracking_accel_max_mps2": 0.2},
        reference_ned=(1.0, 2.0, -3.0))
    assert d.wall_point_ned == pytest.approx((1.0, 1.2, -3.0))
    assert d.wall_normal_ned == pytest.approx((0.0, 1.0, 0.0))
    assert d.random_accel_max_mps2 == 0.1
    dz = DisturbanceConfig.from_paper_axes({"wall_axis": "z", "wall_position_m": -0.2,
                                            "wall_accel_max_mps2": 0.3, "wall_decay_m": 0.1})
    assert dz.wall_point_ned == pytest.approx((0.0, 0.0, 0.2))  # 0.2 m below the reference (z up)
    assert dz.wall_normal_ned == pytest.approx((0.0, 0.0, -1.0))  # free space is up
    with pytest.raises(ValueError, match="wall_decay_m"):
        DisturbanceConfig(wall_point_ned=(0, 0, 0), wall_normal_ned=(0, 1, 0), wall_accel_max_mps2=0.2)
    with pytest.raises(ValueError, match="random_hold_s"):
        DisturbanceConfig(random_accel_max_mps2=0.1, random_hold_s=0.0)


# --- parameters, interface, fallback ----------------------------------------------------------------

def test_parameter_files_load_with_units():
    assert {"x500", "crazyflie"} <= set(available_vehicles())
    x5 = load_params("x500")
    assert x5.mass_kg == 2.0 and x5.step_s == 0.001
    cf = load_params("crazyflie")
    assert cf.mass_kg == 0.03
    for p in (x5, cf):
        assert 1.4 < 4 * p.thrust_max_n / (p.mass_kg * p.gravity_mps2) < 2.5  # thrust-to-weight
    assert load_params(None) == x5 and load_params(x5) is x5
    with pytest.raises(ValueError, match="unknown vehicle"):
        load_params("x501")
    with pytest.raises(ValueError, match="cannot hover"):
        x5.with_(thrust_max_n=4.0)


def test_bad_parameter_file_is_named(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text((ROOT / "sim/physics/vehicles/x500.toml").read_text().replace("mass_kg", "mass_lb"))
    with pytest.raises(ValueError, match="mass_lb"):
        load_params(str(f))


def test_stub_interface_is_kept():
    q = Quadrotor(position_ned=(0, 0, 0), yaw=0.0, seed=0, ground_z_ned=0.0)
    for name in ("time_s", "position_ned", "velocity_ned", "acceleration_ned", "R", "quaternion", "euler",
                 "angular_velocity_body", "landed", "mass_kg", "max_tilt_rad", "max_accel_up_mps2", "yaw",
                 "armed", "ground_z_ned"):
        getattr(q, name)
    assert q.R.shape == (3, 3) and q.quaternion.shape == (4,) and q.euler.shape == (3,)
    assert q.max_accel_up_mps2 > 3.0 and 0.3 < q.max_tilt_rad < 1.0
    with pytest.raises(ValueError, match="finite"):
        q.step(0.01, (float("nan"), 0.0, 0.0))
    q.step(0.0, (0.0, 0.0, 0.0))
    assert q.time_s == 0.0


def test_attitude_controller_reference_matches_eq5():
    ac = AttitudeController("x500")
    a_sp = np.array([0.4, -0.3, -0.5])
    thrust, R_ref = ac.reference(a_sp, 0.3)
    assert np.allclose(R_ref.T @ R_ref, np.eye(3))
    # g e3 + R_ref F_ref / m = a_sp with F_ref = (0, 0, -|F_ref|) in FRD
    assert np.allclose(np.array([0, 0, GRAVITY]) + R_ref @ np.array([0, 0, -thrust]) / ac.params.mass_kg, a_sp)
    c1 = np.array([math.cos(0.3), math.sin(0.3), 0.0])  # Lee's heading: b2_ref is normal to c1
    assert R_ref[:, 1] @ c1 == pytest.approx(0.0, abs=1e-12) and R_ref[:, 0] @ c1 > 0.9
    assert np.allclose(ac.torque(R_ref, np.zeros(3), R_ref), 0.0)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_pure_python_fallback_matches_the_compiled_loop():
    script = (
        "import json, numpy as np\n"
        "from sim.physics.quadrotor import Quadrotor\n"
        "from sim.physics.disturbances import DisturbanceConfig\n"
        "d = DisturbanceConfig(wall_point_ned=(0, -0.8, 0), wall_normal_ned=(0, 1, 0), wall_accel_max_mps2=0.25,"
        " wall_decay_m=0.3, random_accel_max_mps2=0.1, wind_ned_mps=(1, 0, 0), drag_coeff=0.1)\n"
        "q = Quadrotor(seed=3, disturbances=d); q.armed = True\n"
        "for i in range(150): q.step(0.01, (0.3 * np.sin(i * 0.05), 0.1, -1.0 if i < 60 else 0.3), 0.3)\n"
        "print(json.dumps({'compiled': q.compiled, 'x': q._x.tolist()}))\n")
    out = {}
    for flag in ("0", "1"):
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        env.pop("TUBEFLIGHT_NO_NUMBA", None)
        if flag == "1":
            env["TUBEFLIGHT_NO_NUMBA"] = "1"
        r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=ROOT,
                           timeout=110)
        assert r.returncode == 0, r.stderr
        out[flag] = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["1"]["compiled"] is False
    assert np.allclose(out["0"]["x"], out["1"]["x"], rtol=1e-9, atol=1e-9)


def test_vehicle_params_validation():
    p = load_params()
    with pytest.raises(ValueError, match="step_s"):
        p.with_(step_s=0.01)
    with pytest.raises(ValueError, match="max_tilt_deg"):
        p.with_(max_tilt_deg=95.0)
    assert isinstance(p, VehicleParams)
