"""Monte Carlo proof that the tube holds: many seeded closed loops of a tube MPC, with their worst cases.

Its job: the campaign (offboard.montecarlo.campaign: options, picklable tasks, the runner), one run of either
loop (loops: "linear", the sampled model in this process; "udp", the simulator process in lockstep), the
metrics (stats) and the table and CSV (report).
May import: offboard.control, offboard.flights (the udp loop's flight), offboard.agent.report, offboard.netem,
offboard.processes, offboard.progress.
Imported by: offboard.commands.montecarlo, benchmarks.
"""

from offboard.montecarlo.campaign import RunTask, run_grid, run_montecarlo, run_task
from offboard.montecarlo.loops import linear_run, sample_initial_state, udp_run
from offboard.montecarlo.report import csv_text, format_table
from offboard.montecarlo.stats import RunStats, Summary

__all__ = ["RunStats", "RunTask", "Summary", "csv_text", "format_table", "linear_run", "run_grid", "run_montecarlo",
           "run_task", "sample_initial_state", "udp_run"]
