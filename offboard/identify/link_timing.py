"""W's term for the link's timing: a setpoint that takes effect up to ±j seconds off the time assumed.

The controller predicts each state to the time its command takes effect on the vehicle (the state's age, from
the vehicle's clock and the link's latency: offboard.agent.tube). On a link whose latency varies, or that drops
a setpoint until its re-send, a command takes effect up to j seconds earlier or later than that. Over one period
the vehicle then flies the previous command for up to j at its start, and the next one for up to j at its end,
so the acceleration differs from the model's by at most the change of command Δ on each: per axis

    |w_v| <= 2 j Δ c,    |w_p| <= 2 j Δ dt c,

with Δ = u_upper - u_lower (any two commands inside U), and c = 1 / (1 - exp(-dt / tau)) on a lag axis (a
first-order lag spreads the same area over the periods after: at most c of it in one period; c = 1 without a
lag; a pure delay shifts the switch but not its area). Both bounds are worst cases, not fits: no flight can
break them as long as the arrival stays within ±j of the assumed time. This term enters W as a box sum
(W ⊕ W_link), so that the tube's guarantee covers the link as well as the vehicle.

The price is large: Δ spans all of U. On the paper's geometry (|u| <= 1 m/s², dt 0.1 s) 1 ms of jitter adds
4 mm/s, about a tenth of a mocap-noise W. `jitter_budget` finds the largest j a scenario's design still
accepts: the link a tube built on this W can be flown over with its guarantee whole.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

BUDGET_MAX_S = 0.05  # s: the search range of jitter_budget
BUDGET_RESOLUTION_S = 1e-4  # s


def link_timing_box(dt: float, tau_s, u_lower, u_upper, jitter_s: float) -> np.ndarray:
    """The half-widths (6,) = (p_x, v_x, p_y, v_y, p_z, v_z) of W_link for a jitter of ±jitter_s (module
    docstring): m and m/s, paper axes."""
    if not (math.isfinite(jitter_s) and jitter_s >= 0.0):
        raise ValueError(f"jitter_s must be finite and >= 0, got {jitter_s!r}")
    tau = np.broadcast_to(np.asarray(tau_s, dtype=float), (3,))
    span = np.asarray(u_upper, dtype=float) - np.asarray(u_lower, dtype=float)
    out = np.zeros(6)
    for i in range(3):
        c = 1.0 / (1.0 - math.exp(-dt / tau[i])) if tau[i] > 0 else 1.0
        dv = 2.0 * jitter_s * float(span[i]) * c
        out[2 * i], out[2 * i + 1] = dv * dt, dv
    return out


def half_widths_text(half) -> str:
    """W_link's half-widths (6,) as one phrase: "x 0.0012 m, 0.012 m/s, y ..."."""
    return ", ".join(f"{ax} {half[2 * i]:.3g} m, {half[2 * i + 1]:.3g} m/s" for i, ax in enumerate(("x", "y", "z")))


def _shifted(sc, jitter_s: float, sign: float):
    d = sc.disturbance
    if d.w_lower is None or d.w_upper is None:
        raise ValueError("the scenario's W is not a box (w_lower/w_upper): no link term can be added to it")
    half = sign * link_timing_box(sc.dt, sc.tau_s, sc.u_lower, sc.u_upper, jitter_s)
    dist = replace(d, w_lower=np.asarray(d.w_lower, float) - half, w_upper=np.asarray(d.w_upper, float) + half,
                   link_jitter_s=d.link_jitter_s + sign * jitter_s)
    return replace(sc, disturbance=dist)


def widened(sc, jitter_s: float):
    """Scenario sc (its W given as a box) with W ⊕ W_link for ±jitter_s."""
    return _shifted(sc, jitter_s, 1.0)


def without_link(sc):
    """Scenario sc with the link term its W holds (its link_jitter_s) taken out again: the W of the flights."""
    return _shifted(sc, sc.disturbance.link_jitter_s, -1.0)


def accepts(sc) -> bool:
    """The design accepts sc: the tube and the terminal set exist, and x0 lies in X_N."""
    from offboard.control.design import TubeDesign
    from offboard.errors import ConfigError

    try:
        d = TubeDesign(sc)
        d.require_invariant_terminal_set()
        return bool(d.contains_initial_state(sc.x0))
    except (ConfigError, ValueError):
        return False


def jitter_budget(sc, hi_s: float = BUDGET_MAX_S, resolution_s: float = BUDGET_RESOLUTION_S) -> float | None:
    """The largest link jitter j (s, to resolution_s) with which the design of sc, its W widened by W_link(j),
    still accepts; None when it refuses sc itself. hi_s when even that is accepted. Bisection: the design's
    acceptance only gets harder as W grows."""
    if not accepts(sc):
        return None
    if accepts(widened(sc, hi_s)):
        return hi_s
    lo, hi = 0.0, hi_s
    while hi - lo > resolution_s:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if accepts(widened(sc, mid)) else (lo, mid)
    return lo
