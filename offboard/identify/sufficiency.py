"""Can these logs bound W? The excitation each axis got, against what a W that holds in the next flight needs.

A one-step residual set is only as good as the flights it came from. An axis that was barely commanded (a demo
flight's tube phase, a hover) shows the vehicle's noise and none of its response to a change of command, so the
W fitted there is too small: the next flight, which commands more, leaves it (a tube broken, and nothing said).
Per paper axis, over the intervals flown on acceleration setpoints:

  used     the largest |u| as a share of U's half-width on that axis                at least MIN_U_SHARE (0.5)
  switches sign changes of the command among its large values (> 0.2 x the largest): a doublet (+a, -a, +a)
           has two, and the response to a change of command is what W must hold    at least MIN_SWITCHES (2)
  excited  time with |u| above a fifth of U's half-width                            at least MIN_EXCITED_S (3 s)

`offboard calibrate` (or `identify --connect`) flies doublets that meet all three on every axis.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from offboard.errors import ConfigError

MIN_U_SHARE = 0.5
MIN_SWITCHES = 2  # one doublet: a regulation's transient has one (the demo's tube phase)
MIN_EXCITED_S = 3.0
AXES = ("x", "y", "z")


def axis_excitation(u: np.ndarray, segment: np.ndarray, dt: float, u_half: float) -> dict[str, Any]:
    """The three figures of one axis from its interval commands u (n,) (m/s²), each interval's segment index."""
    peak = float(np.max(np.abs(u))) if len(u) else 0.0
    big = np.abs(u) > 0.2 * peak if peak > 0 else np.zeros(len(u), bool)
    switches = 0
    for s in np.unique(segment):
        signs = np.sign(u[(segment == s) & big])
        switches += int(np.count_nonzero(signs[1:] != signs[:-1]))
    excited = float(np.count_nonzero(np.abs(u) > 0.2 * u_half) * dt)
    share = peak / u_half if u_half > 0 else 0.0
    ok = share >= MIN_U_SHARE and switches >= MIN_SWITCHES and excited >= MIN_EXCITED_S
    return {"used_share": share, "switches": switches, "excited_s": excited, "sufficient": bool(ok)}


def check_excitation(data, base, refuse: bool = True) -> dict[str, dict[str, Any]]:
    """Per axis the figures (module docstring); with ``refuse``, ConfigError naming the first axis short of them
    and what to fly instead."""
    from offboard.identify.fit import command_per_interval

    u = command_per_interval(data)  # (n, 3) over the valid intervals
    seg = np.repeat(np.arange(data.role.shape[0])[:, None], data.role.shape[1], axis=1)[data.valid]
    half = np.minimum(-np.asarray(base.u_lower, float), np.asarray(base.u_upper, float))
    out = {ax: axis_excitation(u[:, i], seg, data.dt, float(half[i])) for i, ax in enumerate(AXES)}
    weak = [ax for ax in AXES if not out[ax]["sufficient"]]
    if weak and refuse:
        ax = weak[0]
        f = out[ax]
        raise ConfigError(
            f"the logs do not excite {'/'.join(weak)} enough to bound W there ({ax}: {100 * f['used_share']:.0f} % "
            f"of U used, {f['switches']} switches, {f['excited_s']:.1f} s excited; a W needs {100 * MIN_U_SHARE:.0f} "
            f"%, {MIN_SWITCHES} and {MIN_EXCITED_S:g} s): fly `offboard calibrate --connect URL` (or identify "
            "--connect) for doublets that do, or give --allow-weak-excitation to write this W anyway")
    return out
