"""The tuning sweep's rows: task results (in any order) aggregated over runs into one row per combination, and
the Pareto-best rows flagged (non-dominated over pareto_objectives among the feasible rows).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from offboard.tuning.columns import COLUMNS, CONTROLLERS, RUN_METRICS
from offboard.tuning.spec import SweepResult, SweepSpec


def _aggregate(runs: list) -> dict:
    """RUN_METRICS of one controller from its runs (in run order)."""
    nan = float("nan")
    if not runs:
        return {m: None for m in RUN_METRICS}
    cost = [r["cost"] for r in runs]
    settled = [r["settle_s"] for r in runs if not math.isnan(r["settle_s"])]
    n_steps = sum(r["solve_time_n"] for r in runs)
    return {
        "cost_mean": float(np.mean(cost)), "cost_max": float(np.max(cost)),
        "settle_s_mean": float(np.mean(settled)) if settled else nan,
        "settle_s_max": float(np.max(settled)) if settled else nan,
        "unsettled_runs": len(runs) - len(settled),
        "x_margin_min": float(min(r["x_margin"] for r in runs)),
        "u_margin_min": float(min(r["u_margin"] for r in runs)),
        "x_violations": int(sum(r["x_violations"] for r in runs)),
        "tube_exits": int(sum(r["tube_exits"] for r in runs)),
        "nonoptimal_steps": int(sum(r["nonoptimal_steps"] for r in runs)),
        "solve_time_mean_s": sum(r["solve_time_sum"] for r in runs) / max(n_steps, 1),
        "solve_time_max_s": float(max(r["solve_time_max"] for r in runs)),
    }


def assemble(spec: SweepSpec, results: list) -> SweepResult:
    """Task results (any order) -> rows in combination order, with the Pareto-best flagged."""
    by_comb: dict = {}
    for r in results:
        by_comb.setdefault(r["index"], []).append(r)
    rows, plot_data = [], []
    for comb in spec.combinations:
        parts = sorted(by_comb.get(comb.index, []), key=lambda r: r["run_start"])
        if not parts:
            raise RuntimeError(f"combination {comb.index} has no result (a task was lost)")
        first = parts[0]
        row: dict[str, Any] = {c: None for c in COLUMNS}
        row.update({
            "combination": comb.index, "k_poles": _poles_text(comb.k_poles, spec.scenario.k_poles),
            "kf_poles": _poles_text(comb.kf_poles, spec.scenario.kf_poles), "tube_method": comb.tube_method,
            "z_iterations": comb.z_iterations if comb.tube_method == "rpi_sequence" else None,
            "z_eps": comb.z_eps if comb.tube_method == "mrpi_outer" else None, "runs": spec.runs,
            "steps": spec.steps, "seed": spec.seed, "status": first["status"], "reason": first["reason"],
            "detail": first["detail"], "design_time_s": first["design_time_s"], "x0_in_XN": first["x0_in_XN"],
            "x0_in_XN_bar": first["x0_in_XN_bar"],
        })
        row.update(first["sets"])
        if first["status"] == "ok":
            for c in CONTROLLERS:
                runs = [m for p in parts for m in p["runs"][c]]
                for k, v in _aggregate(runs).items():
                    row[f"{c}_{k}"] = v
        rows.append(row)
        plot_data.append(first["plot"])
    pareto = pareto_best(rows, spec.axis, with_cost=spec.runs > 0)
    for i, row in enumerate(rows):
        row["pareto_best"] = int(i in pareto)
    return SweepResult(rows=rows, pareto=pareto, plot_data=plot_data, spec=spec)


def _poles_text(p, base) -> str:
    p = p if p is not None else base
    return "lqr" if p is None else ",".join(f"{v:g}" for v in p)


def pareto_objectives(axis: str, with_cost: bool = True) -> tuple:
    """(column, sense) of the Pareto choice: small Z, large |ū| room, large X̄_N, small closed-loop cost of
    controller 2 (ModifiedTubeMPC; left out when there are no runs)."""
    obj = ((f"Z_area_{axis}", "min"), (f"u_bar_bound_{axis}", "max"), (f"XN_area_{axis}", "max"))
    return obj + (("modified_cost_mean", "min"),) if with_cost else obj


def non_dominated(points: np.ndarray) -> np.ndarray:
    """Boolean mask of the rows of points (n, m) that no other row dominates (all <=, one <; minimised)."""
    P = np.asarray(points, float)
    n = len(P)
    keep = np.ones(n, bool)
    for i in range(n):
        le = np.all(P <= P[i], axis=1)
        lt = np.any(P < P[i], axis=1)
        if np.any(le & lt):
            keep[i] = False
    return keep


def pareto_best(rows: list, axis: str, with_cost: bool = True) -> list:
    """Indices of the feasible rows without state-constraint violations (in the runs, when there are runs)
    that are non-dominated over pareto_objectives(axis, with_cost)."""
    obj = pareto_objectives(axis, with_cost)
    cand = [i for i, r in enumerate(rows)
            if r["status"] == "ok" and (not with_cost or (r["tube_x_violations"] == 0
                                                          and r["modified_x_violations"] == 0))
            and all(r[c] is not None and not math.isnan(r[c]) for c, _ in obj)]
    if not cand:
        return []
    pts = np.array([[rows[i][c] if s == "min" else -rows[i][c] for c, s in obj] for i in cand])
    mask = non_dominated(pts)
    return [i for i, k in zip(cand, mask, strict=True) if k]
