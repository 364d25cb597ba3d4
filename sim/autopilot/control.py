"""The simulated autopilot's flight control: the acceleration and yaw setpoints it flies from a point to hold, a
take-off or landing, the return to launch, or an offboard/guided setpoint.

Job: cascaded P position / P velocity control (PX4 MPC style) with the autopilot's speed and acceleration
limits, and the pass-through of acceleration-only setpoints. Output: a kinematic NED acceleration setpoint
(gravity excluded, negative z is up) for `Quadrotor.step`. Which of these runs is the mode machine's choice
(`Autopilot.update`, sim/autopilot/autopilot.py). `FlightControl` owns the speed limit a command may set and the
return to launch's phase and altitude.
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np

from sim.autopilot.param_table import ParamTable
from sim.autopilot.setpoints import Setpoint

GRAVITY = 9.80665
TICK_S = 0.01  # the autopilot's control period (the vehicle calls update() at 100 Hz, sim/clock/grid.py TICK_US)


class RtlPhase(StrEnum):
    """Return to launch: climb to the return altitude, fly home at it, land there."""

    NONE = ""
    CLIMB = "climb"
    RETURN = "return"
    LAND = "land"


class FlightControl:
    """Acceleration setpoints from hold points, targets and setpoints, for one vehicle (`quad`)."""

    def __init__(self, quad, params: ParamTable):
        self.quad = quad
        self.params = params
        self.speed_limit_mps: float | None = None  # MAV_CMD_DO_CHANGE_SPEED; None: the parameter's
        self.rtl_phase = RtlPhase.NONE
        self._rtl_z = math.nan  # the return altitude (NED z), fixed when the climb starts

    def _limits(self):
        vxy = self.params.si("xy_vel_max_mps")
        if self.speed_limit_mps is not None:
            vxy = min(vxy, self.speed_limit_mps)
        return vxy, self.params.si("z_vel_max_up_mps"), self.params.si("z_vel_max_dn_mps")

    def _gains(self):
        si = self.params.si
        kxy, kz = si("xy_pos_gain"), si("z_pos_gain")
        vxy, vz = si("xy_vel_gain"), si("z_vel_gain")
        return (kxy, kxy, kz), (vxy, vxy, vz)

    def _limit(self, a: list[float]) -> list[float]:
        """Position/velocity-control acceleration limits (MPC_ACC_HOR horizontally; -4..+3 m/s^2 vertically)."""
        a_hor = self.params.si("acc_hor_max_mps2")
        h = math.hypot(a[0], a[1])
        if h > a_hor:
            a[0] *= a_hor / h
            a[1] *= a_hor / h
        a[2] = min(max(a[2], -4.0), 3.0)
        return a

    def track(self, p_sp, v_ff=None, a_ff=None, vz_up=None, vz_dn=None) -> list[float]:
        """Cascaded P position / P velocity control (PX4 MPC style): NED acceleration setpoint.
        p_sp entries may be NaN (that axis: velocity v_ff only)."""
        q = self.quad
        p = np.asarray(q.position_ned).tolist()
        v = np.asarray(q.velocity_ned).tolist()
        vxy_max, vup, vdn = self._limits()
        vup = vup if vz_up is None else vz_up
        vdn = vdn if vz_dn is None else vz_dn
        kp, kv = self._gains()
        p_sp = p_sp.tolist() if hasattr(p_sp, "tolist") else p_sp
        v_sp = [kp[i] * (p_sp[i] - p[i]) if math.isfinite(p_sp[i]) else 0.0 for i in range(3)]
        if v_ff is not None:
            v_sp = [v_sp[i] + v_ff[i] for i in range(3)]
        hxy = math.hypot(v_sp[0], v_sp[1])
        if hxy > vxy_max > 0:
            v_sp[0] *= vxy_max / hxy
            v_sp[1] *= vxy_max / hxy
        v_sp[2] = min(max(v_sp[2], -vup), vdn)
        a = [kv[i] * (v_sp[i] - v[i]) for i in range(3)]
        if a_ff is not None:
            a = [a[i] + a_ff[i] for i in range(3)]
        return self._limit(a)

    def idle(self) -> list[float]:
        return [0.0, 0.0, GRAVITY]  # rotors at idle on the ground: no net thrust

    def follow(self, sp: Setpoint | None, hold_point, yaw_sp: float) -> tuple[list[float], float]:
        """Fly an offboard/guided setpoint (None: hold at hold_point): (acceleration, yaw setpoint); a yaw-rate
        setpoint turns yaw_sp by one tick's worth."""
        if sp is None:
            return self.track(hold_point), yaw_sp
        if sp.yaw is None and sp.yaw_rate is not None:
            yaw_sp = _wrap(yaw_sp + sp.yaw_rate * TICK_S)
        if sp.accel_only is not None:  # the usual offboard case (type_mask 0x0C3F): passed through as given
            return list(sp.accel_only), yaw_sp
        P, V, A = sp.position.tolist(), sp.velocity.tolist(), sp.acceleration.tolist()
        q = self.quad
        p = np.asarray(q.position_ned).tolist()
        v = np.asarray(q.velocity_ned).tolist()
        kp, kv = self._gains()
        a = [0.0, 0.0, 0.0]
        for i in range(3):
            aff = A[i] if math.isfinite(A[i]) else 0.0
            if math.isfinite(P[i]):
                v_sp = kp[i] * (P[i] - p[i]) + (V[i] if math.isfinite(V[i]) else 0.0)
                a[i] = kv[i] * (v_sp - v[i]) + aff
            elif math.isfinite(V[i]):
                a[i] = kv[i] * (V[i] - v[i]) + aff
            elif math.isfinite(A[i]):
                a[i] = A[i]
            else:
                a[i] = -kv[i] * v[i]  # uncontrolled axis: damp
        if sp.kind != "acceleration":  # position/velocity control keeps the autopilot's limits
            a = self._limit(a)
        return a, yaw_sp

    def start_rtl(self) -> None:
        self.rtl_phase = RtlPhase.CLIMB

    def rtl(self, home_ned) -> list[float]:
        """Return to launch: climb to the return altitude above home (or stay higher), fly home at it, land there."""
        q = self.quad
        p = np.asarray(q.position_ned, dtype=float)
        if self.rtl_phase == RtlPhase.CLIMB:
            self._rtl_z = min(home_ned[2] - self.params.si("rtl_alt_m"), p[2])
            self.rtl_phase = RtlPhase.RETURN
        if self.rtl_phase == RtlPhase.RETURN:
            tgt = np.array([home_ned[0], home_ned[1], self._rtl_z])
            if np.linalg.norm(p - tgt) < 0.5 and np.linalg.norm(q.velocity_ned) < 0.5:
                self.rtl_phase = RtlPhase.LAND
            return self.track(tgt)
        if q.landed:
            return self.idle()
        return self.track((home_ned[0], home_ned[1], math.nan),
                          v_ff=(0.0, 0.0, self.params.si("land_speed_mps")),
                          vz_dn=self.params.si("land_speed_mps"))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
