"""The sampled double integrator of eq. (6) and its gains: pole placement / LQR for K and K_f, Q_f of (14).

Paper state order x = (p_x, v_x, p_y, v_y, p_z, v_z), input u = (u_x, u_y, u_z) in m/s^2, paper axes (z up).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

AXES = ("x", "y", "z")
AXIS_STATES = {"x": (0, 1), "y": (2, 3), "z": (4, 5)}  # indices of (p, v) of each axis in the 6-vector


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One axis of eq. (6): zero-order hold of p' = v, v' = u with period dt -> (A (2,2), B (2,1))."""
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[dt * dt / 2.0], [dt]])
    return A, B


MODEL_KINDS = ("double_integrator", "first_order_lag")


def first_order_lag(dt: float, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One axis with a lagged attitude loop: p' = v, v' = a, a' = (u - a) / tau (the achieved acceleration a
    follows the commanded u with time constant tau_s), zero-order hold of u over dt -> (A (3,3), B (3,1)) on the
    state (p [m], v [m/s], a [m/s^2]). Exact: with alpha = exp(-dt / tau),
        a+ = alpha a + (1 - alpha) u,
        v+ = v + tau (1 - alpha) a + (dt - tau (1 - alpha)) u,
        p+ = p + dt v + (tau dt - tau^2 (1 - alpha)) a + (dt^2 / 2 - tau dt + tau^2 (1 - alpha)) u.
    tau_s = 0 is that limit exactly: the double integrator in (p, v), with a = the last u (an axis with no lag
    in a scenario whose other axes have one)."""
    if not tau_s >= 0:
        raise ValueError(f"tau_s must be >= 0 s for the first-order lag, got {tau_s!r}")
    al = float(np.exp(-dt / tau_s)) if tau_s > 0 else 0.0
    c = tau_s * (1.0 - al)
    A = np.array([[1.0, dt, tau_s * dt - tau_s * c], [0.0, 1.0, c], [0.0, 0.0, al]])
    B = np.array([[dt * dt / 2.0 - tau_s * dt + tau_s * c], [dt - c], [1.0 - al]])
    return A, B


def axis_model(dt: float, kind: str = "double_integrator", tau_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of one axis for a scenario's [model] kind: the paper's double integrator (2 states) or the
    first-order lag (3 states, see first_order_lag)."""
    if kind == "double_integrator":
        return double_integrator(dt)
    if kind == "first_order_lag":
        return first_order_lag(dt, tau_s)
    raise ValueError(f"model kind must be one of {', '.join(MODEL_KINDS)}, got {kind!r}")


def coupled_model(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (6) for the three axes together: (A (6,6), B (6,3)), block diagonal in the paper's order."""
    A2, B2 = double_integrator(dt)
    return scipy.linalg.block_diag(A2, A2, A2), scipy.linalg.block_diag(B2, B2, B2)


def place_poles(A: np.ndarray, B: np.ndarray, poles: ArrayLike) -> np.ndarray:
    """K with eig(A + B K) = poles (u = K x convention of eq. 8); single input by Ackermann's formula."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n, m = B.shape
    poles = np.asarray(poles, float)
    if m == 1:
        C = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n)])
        coeffs = np.real(np.poly(poles))
        phi = sum(c * np.linalg.matrix_power(A, n - i) for i, c in enumerate(coeffs))
        e = np.zeros((1, n))
        e[0, -1] = 1.0
        K: np.ndarray = -e @ np.linalg.solve(C, phi)
        return K
    import scipy.signal  # here, not at the top: it costs about 1 s of every command's start-up

    Km: np.ndarray = -scipy.signal.place_poles(A, B, poles).gain_matrix
    return Km


def block_gain(K_axis: np.ndarray) -> np.ndarray:
    """The 3x6 gain that applies the same 1x2 per-axis gain on each axis."""
    K: np.ndarray = scipy.linalg.block_diag(K_axis, K_axis, K_axis)
    return K


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete LQR gain K (u = K x) from the Riccati equation with weights (Q, R)."""
    S = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K: np.ndarray = -np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
    return K


def terminal_cost(A: np.ndarray, B: np.ndarray, K_f: np.ndarray, Q: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Q_f of condition (14): the Lyapunov solution A_f' Q_f A_f - Q_f + Q + K_f' P K_f = 0, A_f = A + B K_f.

    Then (A_f x)' Q_f (A_f x) + (K_f x)' P (K_f x) - x' Q_f x = -x' Q x <= 0 for every x (so on X_f too).
    """
    Af = A + B @ K_f
    if np.max(np.abs(np.linalg.eigvals(Af))) >= 1.0:
        raise ValueError("A + B K_f must be Schur (all eigenvalues inside the unit circle)")
    Qf = scipy.linalg.solve_discrete_lyapunov(Af.T, Q + K_f.T @ P @ K_f)
    sym: np.ndarray = 0.5 * (Qf + Qf.T)
    return sym
