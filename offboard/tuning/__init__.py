"""The paper's tuning study (sections 5-6) as a sweep over (K poles, K_f poles, Z setting) combinations.

Its job: the sweep's specification, its tasks, the set and closed-loop metrics of each combination, the rows
and the Pareto-best choices (offboard.tuning.sweep says how). Pure computation: no CLI, no files.
May import: offboard.errors, offboard.control, offboard.processes.runner.
Imported by: offboard.commands.tune, benchmarks.
"""

from offboard.tuning.sweep import (
    COLUMN_HELP,
    COLUMNS,
    TIMING_COLUMNS,
    SweepSpec,
    assemble,
    axis_tube,
    cpu_count,
    csv_text,
    evaluate_task,
    grid,
    make_tasks,
    non_dominated,
    parse_eps,
    parse_iterations,
    parse_pole_pairs,
    run_seed,
    run_sweep,
    submission_order,
    without_timing,
)

__all__ = ["COLUMNS", "COLUMN_HELP", "TIMING_COLUMNS", "SweepSpec", "assemble", "axis_tube", "cpu_count", "csv_text",
           "evaluate_task", "grid", "make_tasks", "non_dominated", "parse_eps", "parse_iterations", "parse_pole_pairs",
           "run_seed", "run_sweep", "submission_order", "without_timing"]
