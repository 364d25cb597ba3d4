"""Study (not timed): could an input-rate-limited tube hold W's link term for a jitter of ±j on this scenario?

    python benchmarks/study_input_rate_tube.py SCENARIO.toml [--jitter 0.01] [--deltas 0.1,0.2,0.3,0.5,0.8]

A setpoint that takes effect up to ±j off the time assumed moves the one-step residual by up to 2 j Δ on the
velocity (offboard/identify/link_timing.py), with Δ the largest change of command between two periods. The
paper's controllers bound Δ only by U's width; a controller whose input is the change of command would bound it
by construction. Per axis this builds that controller's tube: state (p, v, u_prev) (u_prev: the command of the
period before, known exactly), input Δ with |Δ| <= delta, W = the scenario's W (p, v) ⊕ the link term 2 j delta
(times dt on p), K placed on three poles (a grid), Z the template RPI set, and prints the best margins found:
delta - max |K z| (room for the nominal Δ̄), U's bound - max |u_prev| over Z, and X's bounds - Z on p and v.
The margins are necessary conditions only (E, the terminal set and x0 are left out, X is taken symmetric about
the reference): a negative one means that no such tube fits; a positive one that it might. Double-integrator
axes only (a lag axis is treated as one).
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from offboard.control import model  # noqa: E402
from offboard.control.scenario import load_scenario  # noqa: E402
from sets import Polytope, template_rpi  # noqa: E402

POLES = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def axis_margins(sc, i: int, jitter_s: float, delta: float, poles) -> tuple[float, ...] | None:
    dt = sc.dt
    A = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([[dt * dt / 2], [dt], [1.0]])
    wl = np.asarray(sc.disturbance.w_lower[2 * i:2 * i + 2], float)
    wu = np.asarray(sc.disturbance.w_upper[2 * i:2 * i + 2], float)
    lv = 2.0 * jitter_s * delta
    W = Polytope.box([wl[0] - lv * dt, wl[1] - lv, -1e-9], [wu[0] + lv * dt, wu[1] + lv, 1e-9])
    try:
        K = model.place_poles(A, B, poles)
        r = template_rpi(A + B @ K, W, K=K)
    except Exception:  # noqa: BLE001 - a pole set the placement or the template cannot take: skip it
        return None
    if not r.rpi:
        return None
    Z = r.Z

    def h(c) -> float:
        c = np.asarray(c, float)
        return max(Z.support(c), Z.support(-c))

    xl, xu = sc.x_lower[2 * i:2 * i + 2], sc.x_upper[2 * i:2 * i + 2]
    u_bound = min(-sc.u_lower[i], sc.u_upper[i])
    p_bound, v_bound = min(-xl[0], xu[0]), min(-xl[1], xu[1])
    return (delta - h(K[0]), u_bound - h([0, 0, 1]), p_bound - h([1, 0, 0]), v_bound - h([0, 1, 0]),
            delta, p_bound)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario")
    ap.add_argument("--jitter", type=float, default=0.01, help="link jitter j, s (default 0.01)")
    ap.add_argument("--deltas", default="0.1,0.2,0.3,0.5,0.8", help="bounds on the change of command, m/s^2")
    a = ap.parse_args()
    sc = load_scenario(a.scenario)
    deltas = [float(d) for d in a.deltas.split(",")]
    print(f"machine: {platform.node()} {platform.machine()} {os.cpu_count()} cpus; python "
          f"{platform.python_version()}; scenario {a.scenario}; jitter ±{1e3 * a.jitter:g} ms")
    t0 = time.monotonic()
    for i, ax in enumerate("xyz"):
        rows = []
        for delta in deltas:
            for poles in itertools.combinations(POLES, 3):
                m = axis_margins(sc, i, a.jitter, delta, poles)
                if m is not None:
                    # the worst margin, each relative to its bound (delta, U, X's p, X's v)
                    score = min(m[0] / m[4], m[1] / min(-sc.u_lower[i], sc.u_upper[i]), m[2] / m[5], m[3])
                    rows.append((score, delta, poles, *m[:4]))
        rows.sort(reverse=True)
        print(f"axis {ax}: {len(rows)} tubes; best (worst relative margin; > 0: fits):")
        for r in rows[:3]:
            print(f"  {r[0]:+.3f}  delta {r[1]:.2f} m/s^2  poles {r[2]}  margins: delta-|Kz| {r[3]:+.3f}, "
                  f"U-|u_prev| {r[4]:+.3f}, p {r[5]:+.3f} m, v {r[6]:+.3f} m/s")
    print(f"({time.monotonic() - t0:.0f} s)")


if __name__ == "__main__":
    main()
