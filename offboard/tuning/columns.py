"""The tuning study's CSV: its columns in a fixed order, what each one means (with units), and the text.

One row per combination of the sweep (tuning_rows): the head (the combination, its status and reason), the set
metrics per paper axis (suffix _x, _y, _z) and the closed-loop metrics of both controllers (prefix tube_ for
TubeMPC, controller 1 of 4.1, modified_ for ModifiedTubeMPC, controller 2 of 4.2). Columns whose name contains
"_time_" hold wall-clock timings (TIMING_COLUMNS); every other column is deterministic for a seed.
"""

from __future__ import annotations

from offboard.control.scenario import AXES

CONTROLLERS = ("tube", "modified")  # TubeMPC (4.1), ModifiedTubeMPC (4.2)

SET_METRICS = ("Z_area", "Z_vertices", "u_bar_bound", "Xf_facets", "Xf_area", "Xf_iterations", "XN_area")
RUN_METRICS = ("cost_mean", "cost_max", "settle_s_mean", "settle_s_max", "unsettled_runs", "x_margin_min",
               "u_margin_min", "x_violations", "tube_exits", "nonoptimal_steps", "solve_time_mean_s",
               "solve_time_max_s")
HEAD_COLUMNS = ("combination", "k_poles", "kf_poles", "tube_method", "z_iterations", "z_eps", "runs", "steps",
                "seed", "status", "reason", "detail", "pareto_best", "design_time_s")
COLUMNS = (HEAD_COLUMNS + tuple(f"{m}_{a}" for m in SET_METRICS for a in AXES) + ("x0_in_XN", "x0_in_XN_bar")
           + tuple(f"{c}_{m}" for c in CONTROLLERS for m in RUN_METRICS))
TIMING_COLUMNS = tuple(c for c in COLUMNS if "_time_" in c)

_HEAD_HELP = {
    "combination": "index in the grid (K outermost, then K_f, then the Z rule); part of every run's seed",
    "k_poles": "eigenvalues of A + BK (\"lqr\": the scenario's LQR gain)",
    "kf_poles": "eigenvalues of A + BK_f",
    "tube_method": "rpi_sequence (Z = Z_i of Olaru et al.) or mrpi_outer",
    "z_iterations": "i of Z_i (rpi_sequence)", "z_eps": "precision of mrpi_outer",
    "runs": "closed-loop runs per controller", "steps": "control periods per run", "seed": "base seed",
    "status": "ok | infeasible",
    "reason": ("space-separated codes: U_bar_empty(axis), Z_not_in_X(axis), Xf_empty, x0_not_in_XN, "
               "design_failed, bad_poles"),
    "detail": "the numbers behind the reason",
    "pareto_best": "1 if non-dominated over pareto_objectives(axis) among feasible rows without violations",
    "design_time_s": "wall-clock time of TubeDesign (s; timing column)",
    "x0_in_XN": "x0 in X_N = X̄_N ⊕ Z (controller 2 feasible)",
    "x0_in_XN_bar": "x0 in X̄_N (controller 1, started at x̄[0] = x0, feasible)",
}
_SET_HELP = {
    "Z_area": "area of Z on the axis' (p, v) plane (m^2/s)", "Z_vertices": "vertices of Z",
    "u_bar_bound": "b of |ū| <= b, Ū = U ⊖ KZ (m/s^2; < 0: Ū empty)", "Xf_facets": "facets of X̄_f",
    "Xf_area": "area of X̄_f (m^2/s)", "Xf_iterations": "iterations of the X̄_f algorithm (6.2)",
    "XN_area": "area of X̄_N (m^2/s)",
}
_RUN_HELP = {
    "cost_mean": "mean over runs of sum_k x'Qx + u'Pu (true state and input, all axes)",
    "cost_max": "largest run cost", "settle_s_mean": "mean over settled runs of the time after which x stays in Z "
    "(every axis; s)", "settle_s_max": "largest settling time of the settled runs (s)",
    "unsettled_runs": "runs not in Z at the end", "x_margin_min": "min over runs, steps and X-box rows of "
    "b_i - a_i x (m or m/s; < 0: violation)", "u_margin_min": "same for the U box (m/s^2)",
    "x_violations": "steps with x outside X, all runs", "tube_exits": "steps with x outside x̄ ⊕ Z, all runs",
    "nonoptimal_steps": "steps whose QP status was not optimal (fallback used), all runs",
    "solve_time_mean_s": "mean QP solve time per step (s; timing column)",
    "solve_time_max_s": "largest QP solve time of a step (s; timing column)",
}
COLUMN_HELP = {**_HEAD_HELP, **{f"{m}_{a}": f"{_SET_HELP[m]}, axis {a}" for m in SET_METRICS for a in AXES},
               **{f"{c}_{m}": f"{_RUN_HELP[m]}, {'TubeMPC' if c == 'tube' else 'ModifiedTubeMPC'}"
                  for c in CONTROLLERS for m in RUN_METRICS}}


def format_value(v) -> str:
    """CSV text of one cell: "" for missing, shortest round-trip repr for floats, ints and strings as is."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return repr(v)
    return str(v)


def csv_text(rows: list, columns: tuple = COLUMNS) -> str:
    """The CSV (header + one line per row, columns in the fixed order COLUMNS)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([format_value(r.get(c)) for c in columns])
    return buf.getvalue()


def without_timing(csv: str) -> str:
    """The CSV text without the timing columns (names containing "_time_"): equal for equal seeds."""
    import csv as _csv
    import io

    rows = list(_csv.reader(io.StringIO(csv)))
    keep = [i for i, c in enumerate(rows[0]) if "_time_" not in c]
    buf = io.StringIO()
    w = _csv.writer(buf, lineterminator="\n")
    for r in rows:
        w.writerow([r[i] for i in keep])
    return buf.getvalue()
