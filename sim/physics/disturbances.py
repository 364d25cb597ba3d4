"""External disturbances on the simulated vehicle: NED world frame, per unit mass (m/s^2).

Each part is optional (None / 0 switches it off) and the random part is seeded (Quadrotor(seed=...)):
  wall proximity  a = -n * wall_accel_max * exp(-d / wall_decay),  d = max(0, (p - wall_point) . n),
                  n the unit normal from the wall into free space: a pull toward the wall, bounded by
                  wall_accel_max, strongest at the wall (the paper's scenario, after McKinnon 2015).
  random          each axis uniform in [-r, r], redrawn every random_hold_s of sim time (at multiples of
                  the hold time), so |a_i| <= r.
  wind and drag   a = -drag_coeff * (v - wind)  (linear drag on the air-relative velocity, 1/s).
Ground contact is part of the rigid body (sim/physics/quadrotor.py), not a force here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._kernel_jit import jit

_M1 = 2147483563
_M2 = 2147483399


@dataclass
class DisturbanceConfig:
    """Disturbances in NED per unit mass; every field optional (None or 0 = off)."""

    wall_point_ned: tuple[float, float, float] | None = None  # m, any point of the wall plane
    wall_normal_ned: tuple[float, float, float] | None = None  # unit normal, wall -> free space
    wall_accel_max_mps2: float = 0.0  # peak pull at the wall
    wall_decay_m: float = 0.0  # e-folding distance of the pull
    random_accel_max_mps2: float = 0.0  # r: per-axis bound of the random part
    random_hold_s: float | None = 0.02  # hold time of each random draw (None: 0.02 s)
    wind_ned_mps: tuple[float, float, float] | None = None  # constant wind velocity
    drag_coeff: float = 0.0  # 1/s, linear drag on air-relative velocity

    def __post_init__(self):
        for name in ("wall_accel_max_mps2", "wall_decay_m", "random_accel_max_mps2", "drag_coeff"):
            v = getattr(self, name)
            if v is None:
                setattr(self, name, 0.0)
            elif not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0 (got {v!r})")
        if self.random_hold_s is None:
            self.random_hold_s = 0.02
        if self.random_accel_max_mps2 > 0 and not (math.isfinite(self.random_hold_s) and self.random_hold_s >= 1e-6):
            raise ValueError(f"random_hold_s must be >= 1e-6 seconds (got {self.random_hold_s!r})")
        if self.wall_active:
            if self.wall_point_ned is None or self.wall_normal_ned is None:
                raise ValueError("wall_accel_max_mps2 > 0 needs wall_point_ned and wall_normal_ned")
            if not self.wall_decay_m > 0:
                raise ValueError("wall_accel_max_mps2 > 0 needs wall_decay_m > 0 (metres)")
            n = np.asarray(self.wall_normal_ned, dtype=float)
            norm = float(np.linalg.norm(n))
            if n.shape != (3,) or not np.isfinite(n).all() or norm < 1e-9:
                raise ValueError("wall_normal_ned must be a non-zero finite 3-vector (NED)")
            self.wall_normal_ned = tuple(float(v) for v in n / norm)
            self.wall_point_ned = tuple(float(v) for v in np.asarray(self.wall_point_ned, dtype=float))
        if self.wind_ned_mps is not None:
            w = np.asarray(self.wind_ned_mps, dtype=float)
            if w.shape != (3,) or not np.isfinite(w).all():
                raise ValueError("wind_ned_mps must be a finite 3-vector (m/s, NED)")
            self.wind_ned_mps = tuple(float(v) for v in w)

    @property
    def wall_active(self) -> bool:
        return self.wall_accel_max_mps2 > 0.0

    def wall_accel(self, position_ned) -> np.ndarray:
        """Wall-proximity acceleration (m/s^2, NED) at a position; zero when the wall is off."""
        if not self.wall_active or self.wall_point_ned is None or self.wall_normal_ned is None:
            return np.zeros(3)  # (__post_init__ makes an active wall have both)
        p = [float(v) for v in position_ned]
        return np.array(wall_pull(p[0], p[1], p[2], *self.wall_point_ned, *self.wall_normal_ned,
                                  self.wall_accel_max_mps2, self.wall_decay_m))

    def drag_accel(self, velocity_ned) -> np.ndarray:
        """Linear drag -c (v - wind) (m/s^2, NED)."""
        wind = np.zeros(3) if self.wind_ned_mps is None else np.asarray(self.wind_ned_mps)
        return -self.drag_coeff * (np.asarray(velocity_ned, dtype=float) - wind)

    @classmethod
    def from_paper_axes(cls, section: dict, reference_ned=(0.0, 0.0, 0.0)) -> DisturbanceConfig:
        """From a scenario [disturbance] table (paper axes x, y, z up, about the reference point).

        Paper axes map x -> north, y -> east, z -> -down. The wall is the plane `wall_axis` =
        wall_position_m; its normal points toward the reference (free space). tracking_accel_max_mps2 is
        not simulated here: the attitude loop produces that error itself.
        """
        ref = np.asarray(reference_ned, dtype=float)
        kw: dict = {}
        if section.get("wall_accel_max_mps2", 0.0):
            axis = section.get("wall_axis", "y")
            if axis not in ("x", "y", "z"):
                raise ValueError(f"wall_axis must be 'x', 'y' or 'z' (got {axis!r})")
            pos = float(section["wall_position_m"])
            if pos == 0.0:
                raise ValueError("wall_position_m must not be 0: the wall would pass through the reference")
            i = "xyz".index(axis)
            unit_ned = np.zeros(3)
            unit_ned[i] = -1.0 if axis == "z" else 1.0  # paper axis unit vector in NED
            kw["wall_point_ned"] = tuple(ref + pos * unit_ned)
            kw["wall_normal_ned"] = tuple(-math.copysign(1.0, pos) * unit_ned)
            kw["wall_accel_max_mps2"] = float(section["wall_accel_max_mps2"])
            kw["wall_decay_m"] = float(section["wall_decay_m"])
        if section.get("random_accel_max_mps2", 0.0):
            kw["random_accel_max_mps2"] = float(section["random_accel_max_mps2"])
            kw["random_hold_s"] = float(section.get("random_hold_s", 0.02))
        return cls(**kw)


@jit
def wall_pull(px, py, pz, wx, wy, wz, nx, ny, nz, a_max, decay):
    """a = -n a_max exp(-d / decay), d = max(0, (p - w) . n): pull toward the wall plane (NED, m/s^2)."""
    d = (px - wx) * nx + (py - wy) * ny + (pz - wz) * nz
    if d < 0.0:
        d = 0.0
    a = a_max * math.exp(-d / decay)
    return -a * nx, -a * ny, -a * nz


@jit
def uniform_draw(s1, s2):
    """L'Ecuyer (1988) combined LCG: returns (s1, s2, u) with u uniform in (0, 1); int64-safe."""
    s1 = (40014 * s1) % 2147483563
    s2 = (40692 * s2) % 2147483399
    z = s1 - s2
    if z < 1:
        z += 2147483562
    return s1, s2, z * 4.656613057391769e-10  # 1 / 2147483563


def seed_state(seed: int) -> np.ndarray:
    """The two int64 seeds of the combined generator, derived from an integer seed."""
    g = np.random.default_rng(seed)
    return np.array([g.integers(1, _M1), g.integers(1, _M2)], dtype=np.int64)
