"""In-process speed of the simulated vehicle (physics + attitude loop at 1 kHz) against RotorPy flying the
same hover and acceleration step, and the attitude loop's acceleration tracking error (what the tube
lumps into W).

    python benchmarks/bench_sim.py                       # x500, everything
    python benchmarks/bench_sim.py --vehicle crazyflie --rotorpy-seconds 1 --no-mpc

Scenario flown by both simulators: hover 1 s, then a kinematic acceleration step of 0.5 m/s^2 north
(gravity excluded) for the rest; the same vehicle (RotorPy's parameter dict is built from ours: mass,
inertia, rotor geometry and spin, thrust and moment coefficients, motor time constant, attitude gains),
no aerodynamics, no ground. RotorPy runs its usual loop at 1 kHz: SE3Control.update (Lee's controller,
position gains zeroed so that it follows the acceleration feed-forward) and Multirotor.step with motor
speed commands (scipy solve_ivp); a second RotorPy variant uses its built-in 'cmd_acc' abstraction.
Ours: Quadrotor.step(0.001, ...) per physics step (one compiled call each), and Quadrotor.step(0.1, ...)
(100 physics steps in one compiled call, as the vehicle process does between events).

Tracking error: per control period dt = 0.1 s, e = mean over the period of (g e3 + R F / m) - a_sp, i.e.
the integrated acceleration error (R F - R_ref F_ref) / m of eq. 5 divided by dt; the worst |e| per axis
over the run. Inputs: steps of 0.5 and 1.0 m/s^2 (aligned with a period), the same 0.5 m/s^2 sine at
0.5 Hz held per period (zero-order hold, as the MPC sends it) and continuous, and the paper scenario's
ModifiedTubeMPC flying the vehicle in closed loop (if `offboard` imports).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim.physics.params import load_params  # noqa: E402
from sim.physics.quadrotor import Quadrotor  # noqa: E402

STEP = 0.001
HOVER_S = 1.0
STEP_ACCEL = 0.5


def setpoint(t: float) -> tuple[float, float, float]:
    return (STEP_ACCEL, 0.0, 0.0) if t >= HOVER_S else (0.0, 0.0, 0.0)


def pct(a, q):
    return float(np.percentile(np.asarray(a), q))


# --- our simulator ------------------------------------------------------------------------------------

def bench_ours(vehicle: str, seconds: float, repeats: int) -> dict:
    t0 = time.perf_counter()
    q = Quadrotor((0.0, 0.0, -10.0), params=vehicle, hover=True, ground_z_ned=None)
    q.step(STEP, (0.0, 0.0, 0.0))
    first_call = time.perf_counter() - t0
    n = int(round(seconds / STEP))
    per_call, rates = [], []
    for _ in range(repeats):
        q = Quadrotor((0.0, 0.0, -10.0), params=vehicle, hover=True, ground_z_ned=None)
        sps = [setpoint(i * STEP) for i in range(n)]
        times = np.empty(n)
        step, clock = q.step, time.perf_counter
        start = clock()
        for i in range(n):
            a = clock()
            step(STEP, sps[i], 0.0)
            times[i] = clock() - a
        wall = clock() - start
        per_call.append(times)
        rates.append(seconds / wall)
    final_1k = (q.position_ned, q.velocity_ned)
    # 10 Hz calls of 100 physics steps each
    rates_100 = []
    m = int(round(seconds / 0.1))
    for _ in range(repeats):
        q = Quadrotor((0.0, 0.0, -10.0), params=vehicle, hover=True, ground_z_ned=None)
        start = time.perf_counter()
        for i in range(m):
            q.step(0.1, setpoint(i * 0.1), 0.0)
        rates_100.append(seconds / (time.perf_counter() - start))
    calls = np.concatenate(per_call)
    return {"first_call_s": first_call, "rate_1k": float(np.median(rates)), "rate_100": float(np.median(rates_100)),
            "call_median_us": pct(calls, 50) * 1e6, "call_p99_us": pct(calls, 99) * 1e6,
            "final": final_1k, "final_100": (q.position_ned, q.velocity_ned), "compiled": q.compiled}


# --- RotorPy ------------------------------------------------------------------------------------------

def rotorpy_params(vehicle: str) -> dict:
    """RotorPy quad_params (body FLU, z up) for our vehicle (FRD): same mass, inertia, rotors, gains."""
    p = load_params(vehicle)
    s = p.rotor_offset_m
    omega_max = 1000.0 if p.name == "x500" else 2500.0
    k_eta = p.thrust_max_n / omega_max ** 2
    # FRD (x, y) -> FLU (x, -y); PX4 order 1 FR CCW, 2 RL CCW, 3 FL CW, 4 RR CW; RotorPy: +1 = CW rotor
    pos = {"r1": (s, -s), "r2": (-s, s), "r3": (s, s), "r4": (-s, -s)}
    return {
        "mass": p.mass_kg, "Ixx": p.inertia_kgm2[0], "Iyy": p.inertia_kgm2[1], "Izz": p.inertia_kgm2[2],
        "Ixy": 0.0, "Ixz": 0.0, "Iyz": 0.0, "num_rotors": 4,
        "rotor_pos": {k: np.array([x, y, 0.0]) for k, (x, y) in pos.items()},
        "rotor_directions": np.array([-1, -1, 1, 1]), "rI": np.zeros(3),
        "c_Dx": 0.0, "c_Dy": 0.0, "c_Dz": 0.0, "k_eta": k_eta, "k_m": p.moment_ratio_m * k_eta,
        "k_d": 0.0, "k_z": 0.0, "k_h": 0.0, "k_flap": 0.0, "tau_m": p.time_constant_up_s,
        "rotor_speed_min": 0.0, "rotor_speed_max": omega_max, "motor_noise_std": 0.0,
        "kp_att": p.k_R_per_s2[0], "kd_att": p.k_omega_per_s[0], "k_w": 1.0, "k_v": 1.0,
    }


def bench_rotorpy(vehicle: str, seconds: float, mode: str) -> dict | None:
    try:
        # optional dependency without type information
        from rotorpy.controllers.quadrotor_control import SE3Control  # type: ignore[import-not-found]
        from rotorpy.vehicles.multirotor import Multirotor  # type: ignore[import-not-found]
    except Exception as e:  # pragma: no cover - optional dependency
        print(f"  RotorPy not available: {e}")
        return None
    qp = rotorpy_params(vehicle)
    g = 9.81  # RotorPy's gravity
    hover_speed = math.sqrt(qp["mass"] * g / 4 / qp["k_eta"])
    state = {"x": np.array([0.0, 0.0, 10.0]), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]),
             "w": np.zeros(3), "wind": np.zeros(3), "rotor_speeds": np.full(4, hover_speed)}
    abstraction = "cmd_motor_speeds" if mode == "se3" else "cmd_acc"
    vehicle_model = Multirotor(qp, initial_state=state, control_abstraction=abstraction, aero=False)
    ctrl = SE3Control(qp)
    ctrl.kp_pos = np.zeros(3)
    ctrl.kd_pos = np.zeros(3)
    n = int(round(seconds / STEP))
    times = np.empty(n)
    start = time.perf_counter()
    for i in range(n):
        a_ned = setpoint(i * STEP)
        a_up = np.array([a_ned[0], -a_ned[1], -a_ned[2]])  # NED -> RotorPy world (x, y, z up) with body FLU
        a = time.perf_counter()
        if mode == "se3":
            flat = {"x": state["x"], "x_dot": state["v"], "x_ddot": a_up, "x_dddot": np.zeros(3),
                    "x_ddddot": np.zeros(3), "yaw": 0.0, "yaw_dot": 0.0}
            control = ctrl.update(i * STEP, state, flat)
        else:
            control = {"cmd_acc": a_up + np.array([0.0, 0.0, g])}
        state = vehicle_model.step(state, control, STEP)
        times[i] = time.perf_counter() - a
    wall = time.perf_counter() - start
    x, v = state["x"], state["v"]
    return {"rate": seconds / wall, "call_median_us": pct(times, 50) * 1e6, "call_p99_us": pct(times, 99) * 1e6,
            "final": (np.array([x[0], -x[1], -x[2]]), np.array([v[0], -v[1], -v[2]]))}


# --- tracking error -----------------------------------------------------------------------------------

def per_period_error(vehicle: str, accel_of_t, seconds: float, period: float = 0.1) -> np.ndarray:
    """Per-period mean of thrust acceleration minus setpoint (m/s^2, NED), shape (periods, 3)."""
    q = Quadrotor((0.0, 0.0, -10.0), params=vehicle, hover=True, ground_z_ned=None)
    n_per = int(round(period / STEP))
    periods = int(round(seconds / period))
    out = np.zeros((periods, 3))
    for k in range(periods):
        acc = np.zeros(3)
        for i in range(n_per):
            a = accel_of_t((k * n_per + i) * STEP)
            q.step(STEP, a, 0.0)
            acc += q.thrust_accel_ned - a
        out[k] = acc / n_per
    return out


def mpc_closed_loop_error(vehicle: str, periods: int = 60):
    """The paper scenario's ModifiedTubeMPC flying our vehicle (no disturbance): per-period tracking error."""
    try:
        from offboard import ModifiedTubeMPC, TubeDesign
    except Exception as e:  # pragma: no cover
        print(f"  tube MPC not available: {e}")
        return None
    design = TubeDesign.from_scenario()
    dt = design.scenario.dt
    ctrl = ModifiedTubeMPC(design)
    ref = np.array([0.0, 0.0, -10.0])
    x0 = np.asarray(design.scenario.x0, dtype=float)  # paper axes (x, y, z up) about the reference
    start = ref + np.array([x0[0], x0[2], -x0[4]])
    q = Quadrotor(tuple(start), params=vehicle, hover=True, ground_z_ned=None)
    n_per = int(round(dt / STEP))
    errs, us = [], []
    for _ in range(periods):
        p, v = q.position_ned - ref, q.velocity_ned
        x = np.array([p[0], v[0], p[1], v[1], -p[2], -v[2]])
        u = np.asarray(ctrl.step(x).u, dtype=float)
        a_ned = (float(u[0]), float(u[1]), float(-u[2]))
        acc = np.zeros(3)
        for _ in range(n_per):
            q.step(STEP, a_ned, 0.0)
            acc += q.thrust_accel_ned - a_ned
        errs.append(acc / n_per)
        us.append(a_ned)
    return np.array(errs), np.array(us)


def tracking_report(vehicle: str, with_mpc: bool) -> None:
    def hold(f):
        return lambda t: f(math.floor(t / 0.1 + 1e-9) * 0.1)

    sine = lambda t: (0.5 * math.sin(math.pi * t), 0.0, 0.0)  # noqa: E731  0.5 m/s^2 at 0.5 Hz
    cases = [
        ("step 0.5 m/s^2 north", lambda t: (0.5, 0.0, 0.0), 1.0),
        ("step 1.0 m/s^2 north", lambda t: (1.0, 0.0, 0.0), 1.0),
        ("step 1.0 m/s^2 each axis", lambda t: (1.0, 1.0, -1.0), 1.0),
        ("step 0.5 m/s^2 up", lambda t: (0.0, 0.0, -0.5), 1.0),
        ("sine 0.5 m/s^2 0.5 Hz, ZOH 0.1 s", hold(sine), 4.0),
        ("sine 0.5 m/s^2 0.5 Hz, continuous", sine, 4.0),
    ]
    print(f"\nTracking error of the attitude loop, {vehicle}: worst per-period (0.1 s) mean |(RF - R_ref F_ref)/m|")
    print(f"  {'input':36s} {'north':>7s} {'east':>7s} {'down':>7s} {'|e|':>7s}  (m/s^2)")
    for name, f, T in cases:
        e = per_period_error(vehicle, f, T)
        worst = np.abs(e).max(axis=0)
        print(f"  {name:36s} {worst[0]:7.3f} {worst[1]:7.3f} {worst[2]:7.3f} {np.linalg.norm(e, axis=1).max():7.3f}")
    if with_mpc:
        r = mpc_closed_loop_error(vehicle)
        if r is not None:
            e, u = r
            worst = np.abs(e).max(axis=0)
            du = np.abs(np.diff(np.vstack([np.zeros(3), u]), axis=0)).max()
            print(f"  {'ModifiedTubeMPC closed loop, 6 s':36s} {worst[0]:7.3f} {worst[1]:7.3f} {worst[2]:7.3f} "
                  f"{np.linalg.norm(e, axis=1).max():7.3f}  (largest per-period |du| {du:.2f})")
            later = np.abs(e[1:]).max(axis=0)
            print(f"  {'  same, periods after the first':36s} {later[0]:7.3f} {later[1]:7.3f} {later[2]:7.3f} "
                  f"{np.linalg.norm(e[1:], axis=1).max():7.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicle", default="x500")
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run of ours")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rotorpy-seconds", type=float, default=3.0, help="simulated seconds of each RotorPy run")
    ap.add_argument("--no-rotorpy", action="store_true")
    ap.add_argument("--no-tracking", action="store_true")
    ap.add_argument("--no-mpc", action="store_true")
    args = ap.parse_args(argv)

    print(f"Vehicle {args.vehicle}: hover {HOVER_S:.0f} s then {STEP_ACCEL} m/s^2 north step, 1 kHz physics")
    ours = bench_ours(args.vehicle, args.seconds, args.repeats)
    print(f"ours (compiled={ours['compiled']}): first step call in this process {ours['first_call_s'] * 1e3:.0f} ms "
          "(numba cache load or compile)")
    print(f"  step(0.001) per physics step: {ours['rate_1k']:8.0f} sim s / wall s   per call median "
          f"{ours['call_median_us']:.2f} us, p99 {ours['call_p99_us']:.2f} us   ({args.repeats} x {args.seconds:g} s)")
    print(f"  step(0.1), 100 steps per call: {ours['rate_100']:8.0f} sim s / wall s "
          f"({1e6 / (ours['rate_100'] * 1000):.3f} us per physics step)")
    if not args.no_rotorpy:
        for mode, label in (("se3", "RotorPy SE3Control + Multirotor(cmd_motor_speeds)"),
                            ("acc", "RotorPy Multirotor(cmd_acc)")):
            r = bench_rotorpy(args.vehicle, args.rotorpy_seconds, mode)
            if r is None:
                break
            print(f"{label}: {r['rate']:8.2f} sim s / wall s   per step median {r['call_median_us']:.0f} us, "
                  f"p99 {r['call_p99_us']:.0f} us   ({args.rotorpy_seconds:g} s)")
            print(f"  ratio ours/RotorPy: step(0.001) {ours['rate_1k'] / r['rate']:7.0f}x   "
                  f"step(0.1) {ours['rate_100'] / r['rate']:7.0f}x")
            if args.rotorpy_seconds == args.seconds:
                print(f"  final velocity NED: ours {np.round(ours['final'][1], 4)}  "
                      f"RotorPy {np.round(r['final'][1], 4)}")
        # same flight, same length, to compare outcomes
        t = args.rotorpy_seconds
        q = Quadrotor((0.0, 0.0, -10.0), params=args.vehicle, hover=True, ground_z_ned=None)
        for i in range(int(round(t / STEP))):
            q.step(STEP, setpoint(i * STEP), 0.0)
        r = bench_rotorpy(args.vehicle, t, "se3")
        if r is not None:
            print(f"same flight after {t:g} s, NED: ours p {np.round(q.position_ned, 4)} "
                  f"v {np.round(q.velocity_ned, 4)}"
                  f" | RotorPy p {np.round(r['final'][0], 4)} v {np.round(r['final'][1], 4)}")
    if not args.no_tracking:
        tracking_report(args.vehicle, not args.no_mpc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
