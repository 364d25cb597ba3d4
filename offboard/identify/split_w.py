"""W from a flight with truth, in two parts: the model's error and the estimator's one-step change.

The controller acts on the estimate x̂ = x + e (e: the estimator's error). Under the model x⁺ = A x + B u + w the
estimate's one-step residual is

    ŵ = x̂⁺ - A x̂ - B u = w + (e⁺ - A e),

with u and the model's own lag states the same in both (they come from the commands), so the two parts separate
exactly where the log has truth:

- the MODEL part w, the residual of the true state: what the attitude loop, the lag and the delay leave. It is
  bounded (the vehicle's own dynamics under bounded commands) and is measured as an empirical set (coverage
  quantile plus margin, as for any W);
- the ESTIMATION part d = e⁺ - A e, in (p, v): d_p = e_p⁺ - e_p - dt e_v, d_v = e_v⁺ - e_v. An estimator's
  error is a smooth random process, not a bounded one: a short flight samples only the middle of its
  distribution, and the largest value of one flight says little about the next fifty. It is measured over the
  whole airborne flight (every sample of the truth log as a start, so thousands of steps, not the few hundred of
  the acceleration segments) and bounded at `sigmas` standard deviations about its median. For a Gaussian
  error 5 standard deviations leave 5.7e-7 of the steps of one component outside.

W = W_model ⊕ W_estimation (a box: the sum of the two boxes, sound whatever the correlation of the parts).
Paper axes x = N, y = E, z = up; metres and m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from offboard.identify.residual_set import ResidualSet

DEFAULT_SIGMAS = 5.0
BOX_NORMALS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


@dataclass
class EstimationStep:
    """The estimation part d = e⁺ - A e of one axis: its median and standard deviation in (p, v)."""

    median: np.ndarray  # (2,) m, m/s
    sigma: np.ndarray  # (2,)
    n: int  # samples
    lower: np.ndarray  # (2,) median - sigmas * sigma (at most 0)
    upper: np.ndarray  # (2,) median + sigmas * sigma (at least 0)

    def to_dict(self) -> dict:
        return {"median": self.median.tolist(), "sigma": self.sigma.tolist(), "n": self.n,
                "lower": self.lower.tolist(), "upper": self.upper.tolist()}


def estimation_steps(flights, dt: float, sigmas: float = DEFAULT_SIGMAS, min_height_m: float = 1.0):
    """Per paper axis, the estimation part d over every airborne start time of every flight with truth.

    Returns {axis: EstimationStep}, or None when no flight has truth (with its origin known) or too few samples."""
    parts = []
    for fl in flights:
        tr = fl.truth
        if tr is None or not tr.origin_known or len(tr.t) < 4:
            continue
        t0 = tr.t[(tr.t >= fl.estimate.t[0]) & (tr.t + dt <= min(fl.estimate.t[-1], tr.t[-1]))]
        if len(t0) < 4:
            continue
        e0 = _error(fl, t0)
        e1 = _error(fl, t0 + dt)
        hp, _ = tr.at(t0)
        air = hp[:, 2] - tr.p[0, 2] >= min_height_m
        d = np.empty_like(e0)
        d[:, :, 0] = e1[:, :, 0] - e0[:, :, 0] - dt * e0[:, :, 1]
        d[:, :, 1] = e1[:, :, 1] - e0[:, :, 1]
        parts.append(d[air])
    if not parts:
        return None
    d = np.concatenate(parts)
    if len(d) < 50:
        return None
    out = {}
    for i, ax in enumerate(("x", "y", "z")):
        med = np.median(d[:, i, :], axis=0)
        sig = np.std(d[:, i, :], axis=0)
        out[ax] = EstimationStep(median=med, sigma=sig, n=len(d), lower=np.minimum(med - sigmas * sig, 0.0),
                                 upper=np.maximum(med + sigmas * sig, 0.0))
    return out


def _error(fl, t: np.ndarray) -> np.ndarray:
    """estimate - truth at times t: (n, 3, 2) per axis (p, v), paper axes."""
    pe = np.column_stack([np.interp(t, fl.estimate.t, fl.estimate.p[:, i]) for i in range(3)])
    ve = np.column_stack([np.interp(t, fl.estimate.t, fl.estimate.v[:, i]) for i in range(3)])
    pt, vt = fl.truth.at(t)
    return np.stack([pe - pt, ve - vt], axis=2)


def summed_box(model: ResidualSet, est: EstimationStep, w_held: np.ndarray | None, coverage: float,
               margin: float) -> ResidualSet:
    """W = (the bounding box of the model part) ⊕ (the estimation box), checked on the held-out residuals of the
    estimate (n, 2)."""
    lower = np.minimum(model.lower + est.lower, -1e-9)
    upper = np.maximum(model.upper + est.upper, 1e-9)
    b = np.concatenate([upper, -lower])
    s = ResidualSet(A=BOX_NORMALS.copy(), b=b, coverage=coverage, margin=margin, fit_share=model.fit_share,
                    held_share=None, n_fit=model.n_fit, n_held=0, lower=lower, upper=upper,
                    median=model.median + est.median, area=float(np.prod(upper - lower)))
    if w_held is not None and len(w_held):
        w_held = np.asarray(w_held, float).reshape(-1, 2)
        s.held_share = float(np.mean(s.contains(w_held)))
        s.n_held = len(w_held)
    return s


def gaussian_tail(sigmas: float) -> float:
    """P(|N(0, 1)| > sigmas): the share of one component's steps outside a box at that many sigmas."""
    return math.erfc(sigmas / math.sqrt(2.0))


def error_box(e_fit: np.ndarray, e_held: np.ndarray | None, sigmas: float, coverage: float,
              margin: float) -> ResidualSet:
    """E for one axis: the estimation error (estimate - truth, (n, 2) in (p, v)) at its median ± `sigmas` standard
    deviations, as a box containing the origin; the share of the held-out errors inside is its checked coverage.
    An estimator's error drifts slowly (seconds), so one flight's extremes understate the next flight's; its
    spread is what one flight measures well."""
    e_fit = np.asarray(e_fit, float).reshape(-1, 2)
    med, sig = np.median(e_fit, axis=0), np.std(e_fit, axis=0)
    lower = np.minimum(med - sigmas * sig, -1e-9)
    upper = np.maximum(med + sigmas * sig, 1e-9)
    s = ResidualSet(A=BOX_NORMALS.copy(), b=np.concatenate([upper, -lower]), coverage=coverage, margin=margin,
                    fit_share=0.0, held_share=None, n_fit=len(e_fit), n_held=0, lower=lower, upper=upper,
                    median=med, area=float(np.prod(upper - lower)))
    s.fit_share = float(np.mean(s.contains(e_fit)))
    if e_held is not None and len(e_held):
        e_held = np.asarray(e_held, float).reshape(-1, 2)
        s.held_share = float(np.mean(s.contains(e_held)))
        s.n_held = len(e_held)
    return s
