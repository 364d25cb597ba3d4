"""The vehicle's time grid, in integer microseconds of sim time: the physics step (the event grid every stream,
tick and lockstep boundary falls on) and the autopilot's control period."""

from __future__ import annotations

STEP_US = 1_000  # event grid: the physics step
TICK_US = 10_000  # autopilot (position controller / mode logic) at 100 Hz
