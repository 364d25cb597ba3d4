"""Frames: the paper's axes about the reference point <-> MAVLink local NED.

The scenario (and the paper) use axes (x, y, z up) with the origin at the reference point, and order
the state as x = (p_x, v_x, p_y, v_y, p_z, v_z), the input as u = (u_x, u_y, u_z).
On the wire everything is MAVLink local NED (north, east, down), SI units.

Mapping: x -> north, y -> east, z -> -down, about ``reference_ned`` (the absolute
NED position of the paper's origin). Every function says which way it converts in its name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# paper axis index (x, y, z) -> (NED axis index, sign)
_NED_AXIS = (0, 1, 2)
_NED_SIGN = np.array([1.0, 1.0, -1.0])
AXIS_NAMES = ("x", "y", "z")


def paper_vector_to_ned(v) -> np.ndarray:
    """A free vector (velocity, acceleration, offset) in paper axes (x, y, z up) -> NED."""
    return np.asarray(v, dtype=float) * _NED_SIGN


def ned_vector_to_paper(v) -> np.ndarray:
    """A free vector in NED -> paper axes (x, y, z up). The map is its own inverse."""
    return np.asarray(v, dtype=float) * _NED_SIGN


def paper_accel_to_ned(u) -> np.ndarray:
    """The input u = (u_x, u_y, u_z) in paper axes -> a kinematic NED acceleration (a_n, a_e, a_d)."""
    return paper_vector_to_ned(u)


def paper_box_to_ned(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """A box on a free vector (lower, upper per paper axis) -> the same box in NED (z flips, bounds swap)."""
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    a, b = lo * _NED_SIGN, hi * _NED_SIGN
    return np.minimum(a, b), np.maximum(a, b)


def axis_to_ned(axis: str) -> tuple[int, float]:
    """A paper axis name ("x", "y" or "z") -> (NED index, sign): x -> (0, +1), y -> (1, +1), z -> (2, -1)."""
    if axis not in AXIS_NAMES:
        raise ValueError(f"axis must be one of x, y, z (got {axis!r})")
    i = AXIS_NAMES.index(axis)
    return _NED_AXIS[i], float(_NED_SIGN[i])


@dataclass(frozen=True)
class ReferenceFrame:
    """The paper's axes (x, y, z up) with origin at ``reference_ned`` (absolute local NED, metres)."""

    reference_ned: tuple[float, float, float]

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.reference_ned, dtype=float)

    def paper_position_to_ned(self, p) -> np.ndarray:
        """A position (x, y, z up) about the reference -> absolute NED (north, east, down)."""
        return self.origin + paper_vector_to_ned(p)

    def ned_position_to_paper(self, p_ned) -> np.ndarray:
        """An absolute NED position -> (x, y, z up) about the reference."""
        return ned_vector_to_paper(np.asarray(p_ned, dtype=float) - self.origin)

    def ned_to_paper_state(self, p_ned, v_ned) -> np.ndarray:
        """NED position and velocity -> the paper state (p_x, v_x, p_y, v_y, p_z, v_z) about the reference."""
        p = self.ned_position_to_paper(p_ned)
        v = ned_vector_to_paper(v_ned)
        return np.array([p[0], v[0], p[1], v[1], p[2], v[2]])

    def paper_state_to_ned(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The paper state (p_x, v_x, p_y, v_y, p_z, v_z) about the reference -> (position NED, velocity NED)."""
        x = np.asarray(x, dtype=float)
        return self.paper_position_to_ned(x[0::2]), paper_vector_to_ned(x[1::2])

    def paper_state_box_to_ned(self, lower, upper) -> tuple[np.ndarray, np.ndarray]:
        """The state box X (paper order, about the reference) -> absolute NED box ordered
        (north, east, down, v_north, v_east, v_down)."""
        lo = np.asarray(lower, dtype=float)
        hi = np.asarray(upper, dtype=float)
        plo, phi = paper_box_to_ned(lo[0::2], hi[0::2])
        vlo, vhi = paper_box_to_ned(lo[1::2], hi[1::2])
        return np.concatenate([plo + self.origin, vlo]), np.concatenate([phi + self.origin, vhi])

    def wall_to_ned(self, axis: str, position_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The scenario's wall (a plane normal to paper ``axis`` at ``position_m`` about the reference) ->
        (a point on the plane in absolute NED, the unit normal in NED pointing from the wall into free
        space, i.e. toward the reference)."""
        i, sign = axis_to_ned(axis)
        if position_m == 0.0:
            raise ValueError("wall_position_m must be non-zero: the wall cannot pass through the reference")
        offset = np.zeros(3)
        offset[i] = sign * position_m
        point = self.origin + offset
        normal = np.zeros(3)
        normal[i] = -np.sign(sign * position_m)  # from the wall toward the origin
        return point, normal


def body_frd_to_ned(q, v_body) -> np.ndarray:
    """A vector in the body frame (FRD) -> NED, with the attitude quaternion q = (w, x, y, z) body -> NED
    (MAVLink ATTITUDE_QUATERNION / ODOMETRY convention)."""
    w, x, y, z = (float(c) for c in q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return R @ np.asarray(v_body, dtype=float)


def paper_plane_to_ned(frame: ReferenceFrame, point, normal) -> tuple[np.ndarray, np.ndarray]:
    """A plane given in paper axes about the reference (a point, a normal) -> (point in absolute NED,
    unit normal in NED)."""
    n = paper_vector_to_ned(normal)
    return frame.paper_position_to_ned(point), n / np.linalg.norm(n)


def paper_state_relative(x, reference) -> np.ndarray:
    """The paper state about the scenario origin -> the state relative to a reference position r (x, y, z)."""
    x = np.asarray(x, dtype=float).copy()
    r = np.asarray(reference, dtype=float)
    x[0::2] -= r
    return x
