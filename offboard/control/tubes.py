"""The reference-independent part of a design: per paper axis K, W, Z, KZ and Ū; per block K_f, Q_f and E.

axis_tube: K (pole placement or LQR), W, Z (the scenario's [tube] method: rpi_sequence Z_i, mrpi_outer or the
template set) and the boxes of KZ and Ū = U ⊖ KZ (11) of one paper axis. tube_blocks: one TubeBlock per axis
with K_f and Q_f (condition 14), or the coupled 6-D block: K = diag(K_x, K_y, K_z) (the same poles on each
axis) and Z = Z_x × Z_y × Z_z with Z_i the per-axis set of the per-axis disturbance box of W: A_K is block
diagonal, so the product is RPI for the product W, which contains the coupled W (conservative when W is truly
coupled, exact for a box scenario). state_constraints: a block's X relative to a reference.

The axis model ([model] kind) is the paper's double integrator (state (p, v)) or the first-order lag (state
(p, v, a), a the achieved acceleration, see model.first_order_lag). For the lag the disturbance enters (p, v)
only (the lag state is the controller's own, computed from its commands), and the 3-D sets carry a
1e-6 m/s^2 thickness in a (W_A_THICKNESS) so that they stay full-dimensional for the set library.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import scipy.linalg

from offboard.control import model
from offboard.control.axis_design import SupportFn
from offboard.control.disturbance import axis_W
from offboard.control.model import AXES, AXIS_STATES
from offboard.control.scenario import Scenario
from offboard.errors import ConfigError
from sets import Polytope, mrpi_outer, rpi_sequence, template_rpi

__all__ = ["Q_A_WEIGHT", "W_A_THICKNESS", "AxisTube", "TubeBlock", "axis_tube", "state_constraints", "tube_blocks"]

W_A_THICKNESS = 1e-6  # m/s^2: half-width of the lag models' W along a (keeps Z full-dimensional)
Q_A_WEIGHT = 1e-3  # weight on the lag state a in the axis Q (keeps Q positive definite; a is not a goal)

T = TypeVar("T")


def _poles(poles: tuple[float, ...], extra: list[float]) -> tuple[float, ...]:
    """The scenario's two poles of A + BK, plus the lag's own pole for a 3-state axis."""
    return tuple(poles) + tuple(extra)


def _timed(timings: dict[str, float], key: str, fn: Callable[[], T]) -> T:
    t0 = time.perf_counter()
    out = fn()
    timings[key] = time.perf_counter() - t0
    return out


@dataclass(frozen=True)
class AxisTube:
    """The reference-independent tube of one paper axis (sections 3 and 6.1): the axis model (A, B), its cost
    (Q, P), K, W, Z, the box [kz_lo, kz_hi] of KZ and the box of Ū = U ⊖ KZ (11), which is empty unless
    u_bar_lo < 0 < u_bar_hi. Nothing is checked here: tube_blocks (so TubeDesign) refuses an empty Ū, the tuning
    sweep reports it."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    K: np.ndarray
    W_pv: Polytope  # W in (w_p, w_v)
    W: Polytope  # W_pv, times a thin interval in a for the lag model
    Z: Polytope
    kz_lo: np.ndarray  # (1,)
    kz_hi: np.ndarray
    u_bar_lo: np.ndarray  # (1,): U's bounds less KZ's
    u_bar_hi: np.ndarray
    timings: dict[str, float]


def axis_tube(sc: Scenario, i: int) -> AxisTube:
    """K, W, Z (the scenario's [tube] method) and the KZ and Ū boxes of paper axis i (0, 1, 2).

    Raises ConfigError when the template method's set is not RPI."""
    ax = AXES[i]
    A2, B2 = model.axis_model(sc.dt, sc.axis_model, float(sc.tau_s[i]))
    n = A2.shape[0]
    lag_pole = [float(A2[2, 2])] if n == 3 else []  # the lag's own mode is kept by K and K_f
    tm: dict[str, float] = {}
    sx = AXIS_STATES[ax]
    Q = sc.Q[np.ix_(sx, sx)]
    if n == 3:
        Q = scipy.linalg.block_diag(Q, [[Q_A_WEIGHT * float(np.min(np.diag(Q)))]])
    P = sc.P[i:i + 1, i:i + 1]
    k_poles = sc.axis_k_poles(i)
    K = _timed(tm, "K", lambda: model.place_poles(A2, B2, _poles(k_poles, lag_pole)) if k_poles else
               model.lqr_gain(A2, B2, Q, P))
    W_pv = axis_W(sc, i)
    W = W_pv if n == 2 else W_pv.cartesian_product(Polytope.box([-W_A_THICKNESS], [W_A_THICKNESS]))
    AK = A2 + B2 @ K
    if sc.tube_method == "template":
        res = _timed(tm, "Z", lambda: template_rpi(AK, W, K=K))
        if not res.rpi:
            raise ConfigError(f"scenario {sc.source}: [tube] method = \"template\": the template set is not "
                              f"RPI on axis {ax} (slack {res.slack:.3g}); use method = \"rpi_sequence\"")
        Z = res.Z
    elif sc.tube_method == "rpi_sequence":
        Z = _timed(tm, "Z", lambda: rpi_sequence(AK, W, sc.tube_iterations)[-1])
    else:
        Z = _timed(tm, "Z", lambda: mrpi_outer(AK, W, sc.tube_eps).Z)
    kz_hi = np.array([Z.support(K[0])])
    kz_lo = np.array([-Z.support(-K[0])])
    ul, uu = sc.u_lower[i:i + 1], sc.u_upper[i:i + 1]
    return AxisTube(A=A2, B=B2, Q=Q, P=P, K=K, W_pv=W_pv, W=W, Z=Z, kz_lo=kz_lo, kz_hi=kz_hi, u_bar_lo=ul - kz_lo,
                    u_bar_hi=uu - kz_hi, timings=tm)


@dataclass
class TubeBlock:
    """Reference-independent part of a block: model, gains, W, Z, KZ, Ū."""

    name: str
    sx: tuple[int, ...]
    su: tuple[int, ...]
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    K_f: np.ndarray
    Q: np.ndarray
    P: np.ndarray
    Q_f: np.ndarray
    W: Polytope
    Z: Polytope
    Z_support: SupportFn
    kz_lo: np.ndarray
    kz_hi: np.ndarray
    U: Polytope
    ul: np.ndarray
    uu: np.ndarray
    timings: dict[str, float]
    Z_parts: list[Polytope]
    E_lower: np.ndarray | None = None  # (p, v) box of E for this block
    E_upper: np.ndarray | None = None
    W_pv: Polytope | None = None

    def E_support(self, D: np.ndarray) -> np.ndarray:
        """Support of -E along the rows of D (k, n): max over e in E of -d.e (0 when E = {0}); a lag state
        has no estimation error (it is the controller's own)."""
        D = np.atleast_2d(D)
        if self.E_lower is None or self.E_upper is None:
            return np.zeros(len(D))
        pv = [k for k in range(D.shape[1]) if not (D.shape[1] == 3 and k == 2)]
        Dp = D[:, pv]
        h: np.ndarray = np.sum(np.maximum(-Dp * self.E_lower[None], -Dp * self.E_upper[None]), axis=1)
        return h

    def tight_support(self, D: np.ndarray) -> np.ndarray:
        """Support of Z ⊕ (-E): the amount X ⊖ (Z ⊕ (-E)) takes off each constraint row."""
        h: np.ndarray = self.Z_support(D) + self.E_support(D)
        return h


def tube_blocks(sc: Scenario) -> list[TubeBlock]:
    """The reference-independent blocks of a scenario: one per paper axis, or the coupled 6-D product.

    Raises ConfigError when Ū = U ⊖ KZ is empty on an axis, or for an LQR K with the coupled model."""
    per_axis = []
    for i, ax in enumerate(AXES):
        t = axis_tube(sc, i)
        A2, B2, Q, P, Z = t.A, t.B, t.Q, t.P, t.Z
        lag_pole = [float(A2[2, 2])] if A2.shape[0] == 3 else []  # the lag's own mode is kept by K_f
        kf_poles = sc.axis_kf_poles(i)
        K_f = (model.place_poles(A2, B2, _poles(kf_poles, lag_pole)) if kf_poles else
               model.lqr_gain(A2, B2, Q, P))
        ul, uu = sc.u_lower[i:i + 1], sc.u_upper[i:i + 1]
        if not (t.u_bar_lo[0] < 0 < t.u_bar_hi[0]):
            raise ConfigError(
                f"scenario {sc.source}: KZ ⊄ U on axis {ax}: K(x - x̄) spans [{t.kz_lo[0]:.3f}, {t.kz_hi[0]:.3f}] "
                f"m/s^2 but U is [{ul[0]}, {uu[0]}]; use slower [feedback] k_poles, a larger U or a smaller "
                "[disturbance]")
        Q_f = model.terminal_cost(A2, B2, K_f, Q, P)
        sx = AXIS_STATES[ax]
        el = eu = None
        if sc.e_lower is not None and sc.e_upper is not None:
            el, eu = sc.e_lower[list(sx)], sc.e_upper[list(sx)]
        per_axis.append(TubeBlock(
            name=ax, sx=sx, su=(i,), A=A2, B=B2, K=t.K, K_f=K_f, Q=Q, P=P, Q_f=Q_f, W=t.W, Z=Z,
            Z_support=Z.support, kz_lo=t.kz_lo, kz_hi=t.kz_hi, U=Polytope.box(ul, uu), ul=t.u_bar_lo,
            uu=t.u_bar_hi, timings=dict(t.timings), Z_parts=[Z], E_lower=el, E_upper=eu, W_pv=t.W_pv))
    if not sc.coupled:
        return per_axis
    # coupled 6-D model (double integrator only: the scenario refuses the lag with it)
    A6, B6 = model.coupled_model(sc.dt)
    tm = {k: sum(s.timings.get(k, 0.0) for s in per_axis) for k in ("K", "Z")}
    if all(sc.axis_k_poles(i) for i in range(3)):
        K6 = scipy.linalg.block_diag(*[s.K for s in per_axis])
    else:
        raise ConfigError(f"scenario {sc.source}: [feedback] k: \"lqr\" is not supported by the coupled model "
                          "(its Z is the product of per-axis sets); give k_poles")
    if all(sc.axis_kf_poles(i) for i in range(3)):
        Kf6 = scipy.linalg.block_diag(*[s.K_f for s in per_axis])
    else:
        Kf6 = model.lqr_gain(A6, B6, sc.Q, sc.P)
    Z6 = Polytope.product([s.Z for s in per_axis])
    W6 = Polytope.product([s.W for s in per_axis])
    supports = [s.Z_support for s in per_axis]

    def z6_support(D: np.ndarray) -> np.ndarray:
        D = np.atleast_2d(D)
        h: np.ndarray = supports[0](D[:, 0:2]) + supports[1](D[:, 2:4]) + supports[2](D[:, 4:6])
        return h

    Q_f6 = model.terminal_cost(A6, B6, Kf6, sc.Q, sc.P)
    kz_lo = np.concatenate([s.kz_lo for s in per_axis])
    kz_hi = np.concatenate([s.kz_hi for s in per_axis])
    return [TubeBlock(
        name="coupled", sx=tuple(range(6)), su=(0, 1, 2), A=A6, B=B6, K=K6, K_f=Kf6, Q=sc.Q, P=sc.P,
        Q_f=Q_f6, W=W6, Z=Z6, Z_support=z6_support, kz_lo=kz_lo, kz_hi=kz_hi,
        U=Polytope.box(sc.u_lower, sc.u_upper), ul=sc.u_lower - kz_lo, uu=sc.u_upper - kz_hi, timings=tm,
        Z_parts=[s.Z for s in per_axis], E_lower=sc.e_lower, E_upper=sc.e_upper, W_pv=W6)]

def state_constraints(sc: Scenario, st: TubeBlock, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H-rep (A, b) of X for this block, relative to the reference (x - r)."""
    r6 = np.zeros(6)
    r6[[0, 2, 4]] = reference
    idx = list(st.sx)
    n = len(idx)
    A = np.vstack([np.eye(n), -np.eye(n)])
    b = np.concatenate([sc.x_upper[idx] - r6[idx], -(sc.x_lower[idx] - r6[idx])])
    if st.A.shape[0] == 3:  # the lag state: a follows u in U, so a in [u_lower, u_upper] always
        i = st.su[0]
        A = np.vstack([np.hstack([A, np.zeros((2 * n, 1))]), [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
        b = np.concatenate([b, [sc.u_upper[i], -sc.u_lower[i]]])
    if st.name == "coupled" and len(sc.halfspaces_b):
        A = np.vstack([A, sc.halfspaces_A])
        b = np.concatenate([b, sc.halfspaces_b - sc.halfspaces_A @ r6])
    return A, b
