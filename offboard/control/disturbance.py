"""The disturbance set W of eq. (6), derived from the scenario's [disturbance] acceleration bounds.

Per unit mass the disturbance acceleration on a paper axis is d(t) = wall pull + random + tracking error. Over
one zero-order-hold period the sampled model sees w = (dp, dv) = int_0^dt ((dt - s), 1) d(s) ds. Only a box
d(s) in [lo, hi] is assumed (d may change inside the period), so the exact per-axis set is
    W_exact = { int_0^dt g(s) d(s) ds : lo <= d(s) <= hi },   g(s) = (dt - s, 1),
whose support function is h(c) = m c.B + rho int_0^dt |c.g(s)| ds with m = (lo+hi)/2, rho = (hi-lo)/2 and
B = (dt^2/2, dt). W is the outer polytope {w : c_k.w <= h(c_k)} for the normals c_k = +-(1, -(dt - s_k)),
s_k = k dt / n (k = 0..n): the tangents where the bang-bang switch happens at s_k; k = 0 and k = n are the
edges of the normal cones at the two corners (d constant at lo, at hi), so both corners are vertices of W.

A scenario may instead give W directly as a box in (w_p, w_v) per axis ([disturbance] w_lower / w_upper): a W
identified on the vehicle (offboard identify, calibrate) or fitted to a published result (see axis_W). With
``box_plus_forces = true`` the accelerations above act on top of it: W = the box ⊕ their set. That is sound
because the one-step residual is linear in the disturbance acceleration: the vehicle's own residual (in the box,
as identified without these forces) plus int g(s) d(s) ds of the external forces (in their set) is in the sum.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from offboard.control.scenario import Disturbance, Scenario
from sets import Polytope


def _abs_linear_integral(a: float, b: float, T: float) -> float:
    """int_0^T |a (T - s) + b| ds (exact; the integrand is linear in s)."""
    # substitute t = T - s: int_0^T |a t + b| dt
    f0, f1 = b, a * T + b
    if f0 * f1 >= 0:
        return 0.5 * T * (abs(f0) + abs(f1))
    t0 = -b / a  # the zero inside (0, T)
    return 0.5 * t0 * abs(f0) + 0.5 * (T - t0) * abs(f1)


def zoh_support(c: Sequence[float] | np.ndarray, lo: float, hi: float, dt: float) -> float:
    """Exact support function of W_exact in direction c = (c_p, c_v) for d(s) in [lo, hi]."""
    m, rho = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return float(m * (c[0] * dt * dt / 2.0 + c[1] * dt) + rho * _abs_linear_integral(c[0], c[1], dt))


def zoh_disturbance_hrep(lo: float, hi: float, dt: float, arc_facets: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of the outer polytope of W_exact for an acceleration disturbance in [lo, hi] (module docstring)."""
    if not lo < 0 < hi:
        raise ValueError(f"the disturbance box [{lo}, {hi}] must contain 0 in its interior (W needs the origin "
                         "inside)")
    rows = []
    for k in range(arc_facets + 1):
        s = k * dt / arc_facets
        c = np.array([1.0, -(dt - s)])
        c /= np.linalg.norm(c)
        rows += [c, -c]
    A = np.array(rows)
    b = np.array([zoh_support(a, lo, hi, dt) for a in A])
    return A, b


def wall_pull_bound(dist: Disturbance, x_lower: np.ndarray, x_upper: np.ndarray) -> float:
    """Largest wall pull (m/s^2) anywhere in the state box X: wall_accel_max exp(-dmin / wall_decay) (or the
    scenario's wall_pull_max_mps2 when it sets one)."""
    if dist.wall_normal is None or dist.wall_accel_max_mps2 == 0:
        return 0.0
    if dist.wall_pull_max_mps2 is not None:
        return float(dist.wall_pull_max_mps2)
    n = dist.wall_normal
    dmin = sum(min(n[k] * x_lower[2 * k], n[k] * x_upper[2 * k]) for k in range(3)) - float(n @ dist.wall_point_m)
    if dmin <= 0:
        raise ValueError("the state box X reaches the wall: the wall pull is unbounded there")
    return dist.wall_accel_max_mps2 * float(np.exp(-dmin / dist.wall_decay_m))


def accel_bounds(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis acceleration disturbance box (lo (3,), hi (3,)), paper axes, valid while x stays in X.

    random + tracking allowance on every axis, plus the largest wall pull inside X along -wall_normal
    (toward the wall), split onto the axes.
    """
    d = scenario.disturbance
    s = d.random_accel_max_mps2 + d.tracking_accel_max_mps2
    lo, hi = -s * np.ones(3), s * np.ones(3)
    g = wall_pull_bound(d, scenario.x_lower, scenario.x_upper)
    if g > 0 and d.wall_normal is not None:
        pull = -g * d.wall_normal  # toward the wall
        lo += np.minimum(pull, 0.0)
        hi += np.maximum(pull, 0.0)
    return lo, hi


def axis_W(scenario: Scenario, i: int) -> Polytope:
    """W of paper axis i (0, 1, 2) in (w_p [m], w_v [m/s]): the scenario's box if it gives w_lower / w_upper,
    else the outer polytope of the sampled acceleration box (module docstring)."""
    d = scenario.disturbance
    if d.w_lower is not None and d.w_upper is not None:
        box = Polytope.box(d.w_lower[2 * i:2 * i + 2], d.w_upper[2 * i:2 * i + 2])
        if not d.box_plus_forces:
            return box
        lo, hi = accel_bounds(scenario)
        return box + Polytope(*zoh_disturbance_hrep(lo[i], hi[i], scenario.dt, d.arc_facets))
    lo, hi = accel_bounds(scenario)
    return Polytope(*zoh_disturbance_hrep(lo[i], hi[i], scenario.dt, d.arc_facets))
