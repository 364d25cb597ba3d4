"""The feedback gains a calibration chooses, per axis, so that nobody guesses poles.

The criterion: **the largest guaranteed margin.** For each paper axis and each pole pair (p, p - 0.1) of the
family p = 0.40, 0.45, ..., 0.95 (the lag's own pole is kept on a 3-state axis), the tube of that axis gives two
rooms, each as a share of its box's half-width:
  state room  how far Z ⊕ (-E) (the true state's excursion about the nominal) stays inside X, the worse side
              of p and v;
  input room  how far KZ (the feedback's share of the input) stays inside U, the worse side.
The axis takes the pair whose worse room is largest: fast poles shrink Z but spend U on K z; slow ones the
reverse, and this is the pair between. An axis where no pair leaves both rooms positive has no tube in this X
and U: the certificate says so, with the tightest X the best pair guarantees.

K_f is chosen after K: the first of KF_FAMILY with which the whole design is accepted (Z ⊂ X, KZ ⊂ U, X̄_f
invariant, x0 in X_N).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from offboard.errors import ConfigError
from offboard.identify.check import POLE_FAMILY, _tube_facts, check_design

AXES = ("x", "y", "z")
KF_FAMILY: tuple[tuple[float, float] | None, ...] = ((0.95, 0.9), (0.9, 0.8), (0.8, 0.7), (0.7, 0.6), None)


@dataclass
class GainChoice:
    """What the calibration chose and why: per axis the poles, their rooms; K_f; the design's verdict."""

    k_poles: list[tuple[float, float]]
    kf_poles: tuple[float, float] | None
    rooms: dict[str, dict[str, Any]]
    scenario: Any                       # the scenario with the chosen gains
    check: dict[str, Any] = field(default_factory=dict)  # offboard.identify.check.check_design on it

    @property
    def accepted(self) -> bool:
        return bool(self.check.get("accepted"))


def rooms(sc, i: int, f: dict[str, Any]) -> tuple[float, float]:
    """(state room, input room) of axis i for its tube facts f (module docstring)."""
    xl, xu = np.asarray(sc.x_lower[2 * i:2 * i + 2], float), np.asarray(sc.x_upper[2 * i:2 * i + 2], float)
    half_x = 0.5 * (xu - xl)
    state = float(np.min(np.minimum(f["g_lower"] - xl, xu - f["g_upper"]) / half_x))
    ul, uu = float(sc.u_lower[i]), float(sc.u_upper[i])
    lo, hi = f["kz"]
    inp = float(min(uu - hi, lo - ul) / (0.5 * (uu - ul)))
    return state, inp


def choose_gains(sc) -> GainChoice:
    """Per axis the K poles of the largest guaranteed margin, then K_f (module docstring)."""
    family: dict[float, dict | None] = {}
    for p in POLE_FAMILY:
        try:
            family[p] = _tube_facts(sc, (p, round(p - 0.1, 2)))
        except (ConfigError, ValueError):
            family[p] = None
    chosen: list[tuple[float, float]] = []
    report: dict[str, dict[str, Any]] = {}
    for i, ax in enumerate(AXES):
        scored = []
        for p, facts in family.items():
            if facts is None:
                continue
            s, u = rooms(sc, i, facts[ax])
            scored.append((min(s, u), p, s, u, facts[ax]))
        if not scored:
            raise ConfigError(f"no tube can be built on {ax} for this W with any K poles (p, p - 0.1), p in "
                              f"[{POLE_FAMILY[0]}, {POLE_FAMILY[-1]}]: the model or W is degenerate there")
        best = max(scored, key=lambda c: c[0])
        score, p, s, u, f = best
        chosen.append((p, round(p - 0.1, 2)))
        report[ax] = {"k_poles": [p, round(p - 0.1, 2)], "state_room": s, "input_room": u, "margin": score,
                      "fits": bool(score > 0), "guaranteed_lower": f["g_lower"].tolist(),
                      "guaranteed_upper": f["g_upper"].tolist(), "kz": list(f["kz"]),
                      "candidates": [{"k_poles": [q, round(q - 0.1, 2)], "state_room": a, "input_room": b}
                                     for _, q, a, b, _ in sorted(scored, key=lambda c: c[1])]}
    with_k = sc.with_axis_poles(k_poles=chosen)
    check: dict[str, Any] = {}
    kf_used = with_k.kf_poles
    for kf in KF_FAMILY:
        trial = with_k.with_poles(kf_poles=kf) if kf is not None else _lqr_kf(with_k)
        check = check_design(trial)
        if check["accepted"]:
            with_k, kf_used = trial, kf
            break
    else:
        check = check_design(with_k)
    return GainChoice(k_poles=chosen, kf_poles=kf_used, rooms=report, scenario=with_k, check=check)


def _lqr_kf(sc):
    from dataclasses import replace

    return replace(sc, kf_poles=None, kf_poles_axis=(None, None, None))
