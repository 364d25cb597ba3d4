"""Noise on the published state estimate (`--estimate-noise off|px4-sih|mocap`), NED, SI units.

The vehicle flies on its true state; only what it publishes as its estimate (LOCAL_POSITION_NED, ODOMETRY,
GLOBAL_POSITION_INT) carries the error, as an EKF's estimate does.

The error is SMOOTH, as a Kalman filter's output error is: each of the six components (position N, E, D,
velocity N, E, D) is an independent second-order Gauss-Markov process, white noise through two equal first-order
stages of time constant tau,
    ds = -s / tau dt + q dW,    de = (s - e) / tau dt,
whose autocorrelation is rho(t) = (1 + t / tau) exp(-t / tau) and whose standard deviation is sigma. A first-order
process (rho = exp(-t / tau)) is far rougher at a control period: it would put most of the error into the one-step
change that the tube's W must bound, which an EKF's estimate does not do. It is stepped on the autopilot's 10 ms tick
in vehicle time with the exact discretisation (stationary covariance P = sigma^2 [[2, 1], [1, 1]] of (s, e), step
noise covariance P - Phi P Phi^T), so its statistics depend neither on the stream rates nor on lockstep. Seeded by
--seed (its own stream), started from the stationary distribution.

Presets (sigma; tau per component, N/E/D):
  px4-sih  position 0.08 / 0.08 / 0.018 m, velocity 0.08 / 0.08 / 0.03 m/s, tau 0.8 s on every component: the
           PX4 v1.15 SIH estimate. Recorded against its ground truth (the ULog's vehicle_local_position_groundtruth)
           and in its telemetry: a 6 s hold has position std 0.069, 0.089, 0.016 m and velocity 0.079, 0.077,
           0.030 m/s; during doublets the autocorrelation at 0.1 / 1 / 2 s is 0.997 / 0.78 / 0.50 (position N)
           and 0.992 / 0.66 / 0.29 (velocity N). With tau 0.8 s the process gives 0.993 / 0.65 / 0.29 and keeps
           the hold's std in a 6 s window (a longer tau fits the 1 s value of the position better but leaves
           less of sigma inside 6 s). A first-order process cannot match the short lags: matched at 1 s it gives
           0.976 at 0.1 s, eight times the recorded one-step variance
  mocap    position 0.01 m, velocity 0.02 m/s, tau 1.0 s on every component: an EKF fusing motion capture (the
           recorded EKF's smooth shape and correlation time, at motion-capture accuracy)
  off      no noise (default)
"""

from __future__ import annotations

import numpy as np

PRESETS: dict[str, dict[str, tuple[float, ...]] | None] = {
    "off": None,
    "px4-sih": {"sigma": (0.08, 0.08, 0.018, 0.08, 0.08, 0.03), "tau": (0.8,) * 6},
    "mocap": {"sigma": (0.01, 0.01, 0.01, 0.02, 0.02, 0.02), "tau": (1.0,) * 6},
}


def check_preset(name: str) -> None:
    if name not in PRESETS:
        raise ValueError(f"--estimate-noise: {name!r} is not one of {', '.join(PRESETS)}")


def autocorrelation(t_s: float, tau_s: float) -> float:
    """rho(t) of the second-order process with time constant tau: (1 + t / tau) exp(-t / tau)."""
    x = abs(t_s) / tau_s
    return float((1.0 + x) * np.exp(-x))


class EstimateNoise:
    """The estimate error process; `position` / `velocity` are the current NED offsets (zeros when off)."""

    def __init__(self, preset: str = "off", seed: int = 0):
        check_preset(preset)
        self.preset = preset
        spec = PRESETS[preset]
        self.enabled = spec is not None
        self._e = np.zeros(6)
        if spec is not None:
            self._sigma = np.asarray(spec["sigma"], float)
            self._tau = np.asarray(spec["tau"], float)
            self._rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5E57])
            # stationary start: (s, e) ~ N(0, sigma^2 [[2, 1], [1, 1]]) per component
            w = self._rng.standard_normal((2, 6))
            self._s = self._sigma * (np.sqrt(2.0) * w[0])
            self._e = self._sigma * (w[0] / np.sqrt(2.0) + w[1] / np.sqrt(2.0))
            self._dt: float | None = None

    def _discretise(self, dt_s: float) -> None:
        a = np.exp(-dt_s / self._tau)
        c = a * dt_s / self._tau  # Phi = [[a, 0], [c, a]]
        s2 = self._sigma ** 2
        # Q = P - Phi P Phi^T with P = s2 [[2, 1], [1, 1]]
        q11 = s2 * (2.0 - 2.0 * a * a)
        q21 = s2 * (1.0 - (2.0 * a * c + a * a))
        q22 = s2 * (1.0 - (2.0 * c * c + 2.0 * a * c + a * a))
        l11 = np.sqrt(q11)
        l21 = q21 / l11
        l22 = np.sqrt(np.maximum(q22 - l21 * l21, 0.0))
        self._dt, self._a, self._c, self._l = dt_s, a, c, (l11, l21, l22)

    def step(self, dt_s: float) -> None:
        if not self.enabled:
            return
        if dt_s != self._dt:
            self._discretise(dt_s)
        w = self._rng.standard_normal((2, 6))
        l11, l21, l22 = self._l
        s = self._s
        self._s = self._a * s + l11 * w[0]
        self._e = self._c * s + self._a * self._e + l21 * w[0] + l22 * w[1]

    @property
    def position(self) -> list[float]:
        return [float(v) for v in self._e[:3]]

    @property
    def velocity(self) -> list[float]:
        return [float(v) for v in self._e[3:]]
