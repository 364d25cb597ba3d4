"""The tuning study of the paper (sections 5-6) as a sweep: every (K poles, K_f poles, Z setting) combination.

For each combination: the set metrics per paper axis x, y, z (area and vertex count of Z, the bound |ū| of
Ū = U ⊖ KZ (11), facets, area and iterations of X̄_f (6.2), area of X̄_N (5.2), design time) and the closed-loop
metrics of both controllers (TubeMPC = controller 1 of 4.1, ModifiedTubeMPC = controller 2 of 4.2) over N
seeded disturbance runs of the sampled model (eq. 6) from the scenario's x0 (6.3).

Pure computation: no CLI, no files. `run_sweep(spec)` evaluates the tasks serially, on local processes
or on a dask.distributed cluster (offboard.processes.runner, shared with `offboard montecarlo`), with the same rows
whatever the backend or worker count: each run's disturbance seed comes from numpy's SeedSequence(seed,
spawn_key=(combination, run)) and the aggregation is in run order. Columns whose name contains "_time_" hold
wall-clock timings (they differ from run to run; `TIMING_COLUMNS`); every other column is deterministic for a seed.

Closed-loop metrics are over the whole vehicle (all three axes, the 6-D state relative to the reference);
set metrics are per axis (suffix _x, _y, _z). An infeasible combination (Z ⊄ X, Ū empty, X̄_f empty,
x0 ∉ X_N) is a row with status "infeasible" and a reason, never an exception. COLUMN_HELP says what every
column of COLUMNS means, with units.

The parts: tuning_spec (the grid, the spec, tasks, seeds), tuning_task (one task: design and closed loops),
tuning_rows (aggregation, Pareto choice), tuning_columns (the CSV), tuning_args (the command-line values);
the names used through `offboard.tuning.sweep` are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from offboard.errors import ConfigError
from offboard.processes.runner import cpu_count
from offboard.tuning.args import parse_eps, parse_iterations, parse_pole_pairs
from offboard.tuning.columns import COLUMN_HELP, COLUMNS, TIMING_COLUMNS, csv_text, without_timing
from offboard.tuning.rows import assemble, non_dominated
from offboard.tuning.spec import SweepResult, SweepSpec, Task, grid, run_seed
from offboard.tuning.task import axis_tube, evaluate_task

__all__ = ["COLUMNS", "COLUMN_HELP", "TIMING_COLUMNS", "SweepSpec", "assemble", "axis_tube", "cpu_count", "csv_text",
           "evaluate_task", "grid", "make_tasks", "non_dominated", "parse_eps", "parse_iterations",
           "parse_pole_pairs", "run_seed", "run_sweep", "submission_order", "without_timing"]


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
    from offboard.processes.runner import Runner

    if scheduler is None and workers is not None and workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {workers}")
    with Runner(workers=workers, scheduler=scheduler, connect_timeout_s=connect_timeout_s,
                preload=["offboard.tuning.sweep", "offboard.control.closed_loop"]) as runner:
        tasks = make_tasks(spec, runner.parallelism)
        results = [r for _, r in runner.map(evaluate_task, submission_order(tasks), on_done=on_task_done)]
    return assemble(spec, results)
