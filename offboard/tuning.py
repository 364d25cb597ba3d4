"""The tuning study of the paper (sections 5-6) as a sweep: every (K poles, K_f poles, Z setting) combination.

For each combination: the set metrics per paper axis x, y, z (area and vertex count of Z, the bound |ū| of
Ū = U ⊖ KZ (11), facets, area and iterations of X̄_f (6.2), area of X̄_N (5.2), design time) and the closed-loop
metrics of both controllers (TubeMPC = controller 1 of 4.1, ModifiedTubeMPC = controller 2 of 4.2) over N
seeded disturbance runs of the sampled model (eq. 6) from the scenario's x0 (6.3).

Pure computation: no CLI, no files. `run_sweep(spec)` evaluates the tasks serially, on local processes
or on a dask.distributed cluster (offboard.runner, shared with `offboard montecarlo`), with the same rows whatever
the backend or worker count: each run's disturbance seed comes from numpy's SeedSequence(seed,
spawn_key=(combination, run)) and the aggregation is in run order. Columns whose name contains "_time_" hold
wall-clock timings (they differ from run to run; `TIMING_COLUMNS`); every other column is deterministic for a seed.

Closed-loop metrics are over the whole vehicle (all three axes, the 6-D state relative to the reference);
set metrics are per axis (suffix _x, _y, _z). An infeasible combination (Z ⊄ X, Ū empty, X̄_f empty,
x0 ∉ X_N) is a row with status "infeasible" and a reason, never an exception. COLUMN_HELP says what every
column of COLUMNS means, with units.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from offboard.control.scenario import AXES, Scenario
from offboard.errors import ConfigError
from offboard.runner import cpu_count  # noqa: F401 - offboard.tuning.cpu_count, as before

CONTROLLERS = ("tube", "modified")  # TubeMPC (4.1), ModifiedTubeMPC (4.2)
IN_Z_TOL = 1e-7  # a state counts as inside Z when every facet margin is below this (m or m/s)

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


# --------------------------------------------------------------------------------------------- the sweep
@dataclass(frozen=True)
class Combination:
    """One point of the grid: poles of A + BK and A + BK_f (None: the scenario's, possibly LQR) and the Z rule."""

    index: int
    k_poles: tuple | None
    kf_poles: tuple | None
    tube_method: str  # "rpi_sequence" (Z = Z_i, i = z_iterations) | "mrpi_outer" (eps = z_eps)
    z_iterations: int
    z_eps: float

    def scenario(self, base: Scenario) -> Scenario:
        """The base scenario with this combination's poles and Z rule."""
        sc = base.with_poles(self.k_poles, self.kf_poles)
        return replace(sc, tube_method=self.tube_method, tube_iterations=self.z_iterations, tube_eps=self.z_eps)


@dataclass(frozen=True)
class SweepSpec:
    """The whole study: a base scenario, the grid, and the closed-loop runs of every combination."""

    scenario: Scenario
    combinations: tuple
    runs: int = 10
    steps: int = 60
    seed: int = 0
    axis: str = "y"  # the axis of the plots' sets and of the Pareto choice (the wall axis in the paper)


@dataclass(frozen=True)
class Task:
    """A unit of work: one combination's design plus its runs run_start..run_stop-1 (picklable)."""

    scenario: Scenario
    combination: Combination
    run_start: int
    run_stop: int
    steps: int
    seed: int
    axis: str


@dataclass
class SweepResult:
    rows: list  # one dict per combination (keys COLUMNS), in combination order
    pareto: list  # indices of the Pareto-best rows
    plot_data: list  # per combination: {"Z": V, "X_f": V, "X_N": V} vertex arrays on spec.axis (or None)
    spec: SweepSpec | None = field(repr=False, default=None)


def grid(k_poles: list, kf_poles: list, z_iterations: list | None = None, z_eps: list | None = None,
         base: Scenario | None = None) -> tuple:
    """All combinations K x K_f x Z-rule in a fixed order (K outermost, then K_f, then the Z rule).

    Empty/None lists mean "the base scenario's value"; give z_iterations (rpi_sequence) or z_eps
    (mrpi_outer), not both."""
    if z_iterations and z_eps:
        raise ConfigError("--z-iterations/--eps: give one of them, not both")
    ks = list(k_poles) or [None]
    kfs = list(kf_poles) or [None]
    if z_eps:
        zs = [("mrpi_outer", base.tube_iterations if base else 6, float(e)) for e in z_eps]
    elif z_iterations:
        zs = [("rpi_sequence", int(i), base.tube_eps if base else 0.01) for i in z_iterations]
    else:
        zs = [(base.tube_method, base.tube_iterations, base.tube_eps) if base else ("rpi_sequence", 6, 0.01)]
    out: list[Combination] = []
    for k in ks:
        for kf in kfs:
            for method, it, eps in zs:
                out.append(Combination(len(out), k, kf, method, it, eps))
    return tuple(out)


def run_seed(seed: int, combination: int, run: int) -> int:
    """The disturbance seed of one run: SeedSequence(seed, spawn_key=(combination, run)) -> a 64-bit int."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(combination), int(run)))
    return int(ss.generate_state(1, np.uint64)[0])


def make_tasks(spec: SweepSpec, parallelism: int = 1) -> list:
    """Split the sweep into tasks; runs of one combination are split only when there are few combinations.

    The rows do not depend on the split (seeds are per run, aggregation is in run order)."""
    n = len(spec.combinations)
    chunks = max(1, min(spec.runs, math.ceil(2 * parallelism / max(n, 1))))
    size = max(1, math.ceil(spec.runs / chunks)) if spec.runs else 1
    tasks = []
    for c in spec.combinations:
        starts = range(0, max(spec.runs, 1), size)
        for s in starts:
            tasks.append(Task(spec.scenario, c, s, min(s + size, spec.runs), spec.steps, spec.seed, spec.axis))
    return tasks


def submission_order(tasks: list) -> list:
    """Tasks with the slowest first (longest-processing-time rule for a better balance over workers):
    K_f poles near 1 give large X̄_f and X̄_N (slow designs), then more runs."""
    def hint(t: Task):
        kf = t.combination.kf_poles
        return (-(max(abs(v) for v in kf) if kf else 0.0), -(t.run_stop - t.run_start), t.combination.index)
    return sorted(tasks, key=hint)


def run_sweep(spec: SweepSpec, workers: int | None = None, scheduler: str | None = None,
              on_task_done: Callable[[int, int], None] | None = None, connect_timeout_s: float = 10.0) -> SweepResult:
    """Evaluate every combination of the spec; rows in combination order (see the module docstring).

    workers: local processes (None: all cores; 1: in this process). scheduler: the address of a running
    dask.distributed scheduler (e.g. "tcp://10.0.0.5:8786") instead of local processes. on_task_done(done,
    total) is called after each finished task (for a progress bar); connect_timeout_s bounds the wait for
    the scheduler (ConfigError when it does not answer)."""
    if spec.runs < 0 or spec.steps < 1:
        raise ConfigError("--runs/--steps: need runs >= 0 and steps >= 1")
    if spec.scenario.coupled:
        raise ConfigError(f"--scenario: {spec.scenario.source} uses the coupled 6-D model; `offboard tune` "
                          "sweeps per-axis scenarios (box X and U) only")
    if not spec.combinations:
        raise ConfigError("--k-poles/--kf-poles: the grid is empty; give at least one pole pair")
    from offboard.runner import Runner

    if scheduler is None and workers is not None and workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {workers}")
    with Runner(workers=workers, scheduler=scheduler, connect_timeout_s=connect_timeout_s,
                preload=["offboard.tuning", "offboard.control.closed_loop"]) as runner:
        tasks = make_tasks(spec, runner.parallelism)
        results = [r for _, r in runner.map(evaluate_task, submission_order(tasks), on_done=on_task_done)]
    return assemble(spec, results)


# --------------------------------------------------------------------------------------------- one task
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
        out["plot"] = {"Z": tubes[ai]["Z"].vertices, "X_f": None, "X_N": None}
        return {**out, "status": "infeasible", "reason": reason, "detail": detail}
    t0 = time.perf_counter()
    try:
        design = TubeDesign(sc)
    except (ConfigError, ValueError, ArithmeticError, RuntimeError) as exc:
        msg = str(exc)
        code = "Xf_empty" if "X̄_f is empty" in msg else "design_failed"
        out["plot"] = {"Z": tubes[ai]["Z"].vertices, "X_f": None, "X_N": None}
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
    out["plot"] = {"Z": pa.Z.vertices, "X_f": pa.X_f.vertices, "X_N": XN[ai].vertices}
    x0 = np.asarray(sc.x0, float)
    out["x0_in_XN"] = bool(design.contains_initial_state(x0))  # controller 2 feasible (4.2)
    # controller 1 starts its nominal system at x̄[0] = x0: feasible when x0 ∈ X̄_N (else it falls back)
    out["x0_in_XN_bar"] = all(bool(X.contains(x0[list(ax.state_index)], tol=1e-9))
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
        nrm = np.linalg.norm(ax.Z.A, axis=1)
        m = ((x[:, sx] @ ax.Z.A.T - ax.Z.b) / nrm).max(axis=1)  # facet margins with unit normals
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


# --------------------------------------------------------------------------------------------- rows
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


# --------------------------------------------------------------------------------------------- text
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


# --------------------------------------------------------------------------------------------- arguments
def parse_pole_pairs(text: str, option: str) -> list:
    """'0.3,0.2 0.7,0.6' -> [(0.3, 0.2), (0.7, 0.6)]; each pair real, distinct, inside (-1, 1)."""
    pairs = []
    for group in str(text).replace(";", " ").split():
        parts = [p for p in group.split(",") if p != ""]
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise ConfigError(f"{option}: {group!r} is not a pole pair; write pairs like \"0.7,0.6 0.9,0.8\"") from None
        if len(vals) != 2 or not all(math.isfinite(v) for v in vals):
            raise ConfigError(f"{option}: {group!r} must be two finite numbers a,b; write pairs like \"0.7,0.6\"")
        if not all(-1.0 < v < 1.0 for v in vals):
            raise ConfigError(f"{option}: poles {group} must lie in (-1, 1) (Schur closed loop); e.g. \"0.7,0.6\"")
        if vals[0] == vals[1]:
            raise ConfigError(f"{option}: poles {group} must be distinct; e.g. \"0.7,0.6\"")
        pairs.append(vals)
    if not pairs:
        raise ConfigError(f"{option}: no pole pair given; write pairs like \"0.7,0.6 0.9,0.8\"")
    return pairs


def parse_iterations(text: str) -> list:
    """'6' | '0..8' | '2,4,6' -> sorted unique ints in [0, 50] (Z_i of the RPI sequence)."""
    s = str(text).strip()
    try:
        if ".." in s:
            a_text, b_text = s.split("..", 1)
            a, b = int(a_text), int(b_text)
            if not (0 <= a <= 50 and 0 <= b <= 50):  # before building the range (0..10**12 would not fit)
                raise ConfigError(f"--z-iterations: {text!r}: iterations must be in 0..50; write 6, 0..8 or 2,4,6")
            vals = list(range(a, b + 1))
            if not vals:
                raise ValueError
        else:
            vals = [int(v) for v in s.split(",") if v.strip() != ""]
    except ConfigError:
        raise
    except ValueError:
        raise ConfigError(f"--z-iterations: {text!r} is not an iteration list; write 6, 0..8 or 2,4,6") from None
    if not vals or any(v < 0 or v > 50 for v in vals):
        raise ConfigError(f"--z-iterations: {text!r}: iterations must be in 0..50; write 6, 0..8 or 2,4,6")
    return sorted(set(vals))


def parse_eps(text: str) -> list:
    """'0.01' | '0.05,0.01' -> floats in (0, 1] (mrpi_outer precision)."""
    try:
        vals = [float(v) for v in str(text).split(",") if v.strip() != ""]
    except ValueError:
        raise ConfigError(f"--eps: {text!r} is not a list of numbers; write 0.01 or 0.05,0.01") from None
    if not vals or any(not (0 < v <= 1) or not math.isfinite(v) for v in vals):
        raise ConfigError(f"--eps: {text!r}: each eps must be in (0, 1]; write 0.01 or 0.05,0.01")
    return vals
