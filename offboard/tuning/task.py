"""One task of the tuning sweep: design a combination, report its set metrics or why it is infeasible, and run
its closed loops (both controllers) with the metrics of each run.

An infeasible combination (Z ⊄ X, Ū empty, X̄_f empty, x0 ∉ X_N) gives a result with status "infeasible" and a
reason, never an exception.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from offboard.control.axis_design import pv_plane
from offboard.control.scenario import AXES, Scenario
from offboard.errors import ConfigError
from offboard.tuning.columns import CONTROLLERS
from offboard.tuning.spec import Task, run_seed

IN_Z_TOL = 1e-7  # a state counts as inside Z when every facet margin is below this (m or m/s)


def axis_tube(scenario: Scenario, axis: int) -> dict:
    """K, Z, KZ and Ū of one axis (offboard.control.tubes.axis_tube, TubeDesign's own computation), and whether
    Z ⊂ X and Ū ≠ ∅ (11): a combination the design rejects still reports its Z metrics (and which condition
    failed on which axis)."""
    from offboard.control.tubes import axis_tube as design_axis_tube

    sc = scenario
    i = axis
    t = design_axis_tube(sc, i)
    Z, K = t.Z, t.K
    kz_lo, kz_hi = float(t.kz_lo[0]), float(t.kz_hi[0])
    ub_lo, ub_hi = float(t.u_bar_lo[0]), float(t.u_bar_hi[0])
    sx = [2 * i, 2 * i + 1]
    r = np.zeros(2)
    r[0] = sc.reference[i]
    upper = sc.x_upper[sx] - r
    lower = sc.x_lower[sx] - r
    pv = np.eye(Z.dim)[:2]  # the (p, v) directions (a lag axis' Z has a third state, a)
    z_hi = np.array([Z.support(e) for e in pv])
    z_lo = -np.array([Z.support(-e) for e in pv])
    return {"Z": Z, "K": K, "u_bar_bound": float(min(-ub_lo, ub_hi)), "u_bar_empty": not (ub_lo < 0 < ub_hi),
            "z_in_x": bool(np.all(z_hi < upper - 1e-9) and np.all(z_lo > lower + 1e-9)),
            "kz": (kz_lo, kz_hi), "z_box": (z_lo, z_hi), "x_box": (lower, upper)}


def _infeasibility(tubes: list) -> tuple[str, str]:
    """(reason, detail) from the per-axis tube checks; ("", "") when Z ⊂ X and Ū ≠ ∅ on every axis."""
    reasons, details = [], []
    for a, t in zip(AXES, tubes, strict=True):
        if t["u_bar_empty"]:
            reasons.append(f"U_bar_empty({a})")
            details.append(f"{a}: K Z spans [{t['kz'][0]:.3f}, {t['kz'][1]:.3f}] m/s^2, wider than U")
        if not t["z_in_x"]:
            reasons.append(f"Z_not_in_X({a})")
            (zl, zh), (xl, xh) = t["z_box"], t["x_box"]
            details.append(f"{a}: Z spans p [{zl[0]:.3f}, {zh[0]:.3f}] m, v [{zl[1]:.3f}, {zh[1]:.3f}] m/s; "
                           f"X is p [{xl[0]:g}, {xh[0]:g}], v [{xl[1]:g}, {xh[1]:g}]")
    return " ".join(reasons), "; ".join(details)


def evaluate_task(task: Task) -> dict:
    """Design one combination and run its closed loops run_start..run_stop-1 (both controllers)."""
    from offboard.control.closed_loop import simulate
    from offboard.control.design import TubeDesign

    comb = task.combination
    out: dict[str, Any] = {"index": comb.index, "run_start": task.run_start, "status": "ok", "reason": "", "detail": "",
           "sets": {}, "design_time_s": float("nan"), "x0_in_XN": None, "x0_in_XN_bar": None,
           "runs": {c: [] for c in CONTROLLERS}, "plot": None}
    try:
        sc = comb.scenario(task.scenario)
    except ConfigError as exc:
        return {**out, "status": "infeasible", "reason": "bad_poles", "detail": str(exc)}
    try:
        tubes = [axis_tube(sc, i) for i in range(3)]
    except ConfigError as exc:  # e.g. a template set that is not RPI
        return {**out, "status": "infeasible", "reason": "design_failed", "detail": str(exc).splitlines()[0]}
    for a, t in zip(AXES, tubes, strict=True):
        out["sets"][f"Z_area_{a}"] = float(t["Z"].volume)
        out["sets"][f"Z_vertices_{a}"] = int(len(t["Z"].vertices))
        out["sets"][f"u_bar_bound_{a}"] = t["u_bar_bound"]
    reason, detail = _infeasibility(tubes)
    ai = AXES.index(task.axis)
    if reason:
        out["plot"] = {"Z": pv_plane(tubes[ai]["Z"]).vertices, "X_f": None, "X_N": None}
        return {**out, "status": "infeasible", "reason": reason, "detail": detail}
    t0 = time.perf_counter()
    try:
        design = TubeDesign(sc)
    except (ConfigError, ValueError, ArithmeticError, RuntimeError) as exc:
        msg = str(exc)
        code = "Xf_empty" if "X̄_f is empty" in msg else "design_failed"
        out["plot"] = {"Z": pv_plane(tubes[ai]["Z"]).vertices, "X_f": None, "X_N": None}
        detail = msg.splitlines()[0] if msg else type(exc).__name__
        return {**out, "status": "infeasible", "reason": code, "detail": detail}
    out["design_time_s"] = time.perf_counter() - t0
    XN = []  # X̄_N of every axis (run_sweep refuses the coupled model, which has none)
    for ax in design.axes:
        assert ax.X_N is not None
        XN.append(ax.X_N)
    for ax, X_N in zip(design.axes, XN, strict=True):
        a = ax.name
        out["sets"][f"Z_area_{a}"] = float(ax.Z.volume)
        out["sets"][f"Z_vertices_{a}"] = int(len(ax.Z.vertices))
        out["sets"][f"u_bar_bound_{a}"] = float(ax.u_bar_bound[0])
        out["sets"][f"Xf_facets_{a}"] = int(len(ax.X_f.b))
        out["sets"][f"Xf_area_{a}"] = float(ax.X_f.volume)
        out["sets"][f"Xf_iterations_{a}"] = int(ax.mpi_iterations)
        out["sets"][f"XN_area_{a}"] = float(X_N.volume)
    pa = design.axes[ai]
    out["plot"] = {"Z": pv_plane(pa.Z).vertices, "X_f": pv_plane(pa.X_f).vertices,
                   "X_N": pv_plane(XN[ai]).vertices}  # the (p, v) plane (a lag axis's sets are 3-D)
    x0 = np.asarray(sc.x0, float)
    out["x0_in_XN"] = bool(design.contains_initial_state(x0))  # controller 2 feasible (4.2)
    # controller 1 starts its nominal system at x̄[0] = x0: feasible when x0 ∈ X̄_N (else it falls back)
    x0_full = design.full_state(x0)  # the lag states (0) too
    out["x0_in_XN_bar"] = all(bool(X.contains(x0_full[list(ax.full_index)], tol=1e-9))
                              for ax, X in zip(design.axes, XN, strict=True))
    if not out["x0_in_XN"]:
        return {**out, "status": "infeasible", "reason": "x0_not_in_XN",
                "detail": f"x0 = {x0.tolist()} is outside X_N = X̄_N ⊕ Z (4.2); use slower K_f poles or a longer "
                          "horizon"}
    for run in range(task.run_start, task.run_stop):
        s = run_seed(task.seed, comb.index, run)
        for c in CONTROLLERS:
            sim = simulate(design, c, x0=x0, steps=task.steps, seed=s)
            out["runs"][c].append(run_metrics(design, sim))
    return out


def run_metrics(design, sim: dict) -> dict:
    """Metrics of one closed-loop run (arrays of closed_loop.simulate, relative to the reference).

    cost: sum_k x_k' Q x_k + u_k' P u_k (the stage cost of (12) on the true state and input, all axes);
    settle_s: first time after which x stays in Z (every axis), NaN if x is not in Z at the end;
    x_margin: min over steps and X-box rows of b_i - a_i x (m for positions, m/s for velocities; < 0 is a
    violation); u_margin: same for the U box (m/s^2); x_violations: steps with x outside X; tube_exits: steps
    with x outside x̄ ⊕ Z; nonoptimal_steps: steps whose status is not "optimal"."""
    sc = design.scenario
    x, u = sim["x"], sim["u"]
    Q, P = sc.Q, sc.P
    cost = float(np.einsum("ki,ij,kj->", x[:-1], Q, x[:-1]) + np.einsum("ki,ij,kj->", u, P, u))
    in_z = np.ones(len(x), bool)
    for ax in design.axes:
        sx = list(ax.state_index)
        Z = pv_plane(ax.Z)  # (p, v): a lag axis's a is the controller's own state
        nrm = np.linalg.norm(Z.A, axis=1)
        m = ((x[:, sx] @ Z.A.T - Z.b) / nrm).max(axis=1)  # facet margins with unit normals
        in_z &= m <= IN_Z_TOL
    if in_z[-1]:
        out_idx = np.flatnonzero(~in_z)
        k = 0 if len(out_idx) == 0 else int(out_idx[-1]) + 1
        settle = float(k * sc.dt)
    else:
        settle = float("nan")
    r6 = np.zeros(6)
    r6[[0, 2, 4]] = design.reference
    xm = np.minimum(sc.x_upper - r6 - x, x - (sc.x_lower - r6))
    um = np.minimum(sc.u_upper - u, u - sc.u_lower)
    st = sim["solve_time_s"]
    return {"cost": cost, "settle_s": settle, "x_margin": float(xm.min()), "u_margin": float(um.min()),
            "x_violations": int(np.sum(xm.min(axis=1) < -1e-9)), "tube_exits": int(np.sum(~sim["in_tube"])),
            "nonoptimal_steps": int(np.sum(sim["status"] != "optimal")),
            "solve_time_sum": float(np.sum(st)), "solve_time_n": int(len(st)), "solve_time_max": float(np.max(st))}
