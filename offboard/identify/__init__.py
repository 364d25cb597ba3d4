"""`offboard identify`: per-axis prediction models and the one-step disturbance set W from recorded flights.

One job per module:
  readers/         flight logs (our tlogs, PX4 ULog, ArduPilot DataFlash .bin) -> time series in paper axes
  fit.py           per-axis models: double integrator, + first-order lag tau, + pure delay; residuals
  residual_set.py  W (and the estimation-error set E) as polytopes from residuals, with coverage
  check.py         the design check on the identified scenario (and what would fit when it refuses)
  report.py        scenario TOML text, the readable report and the JSON object

Frames: every log is NED on the wire or on disk; the readers convert to the paper's axes (x = N, y = E,
z = up) at their boundary, so everything after them is in paper axes, SI units.

May import: offboard.control (the scenario and the design check), offboard.agent, offboard.link and
offboard.autopilots (the excitation flight of `identify --connect`), offboard.logs, offboard.errors.
Imported by: offboard.commands.identify.
"""
