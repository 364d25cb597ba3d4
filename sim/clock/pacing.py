"""The simulator's paced clock: simulated time in integer microseconds, paced against the wall clock.

Three ways to run:
  real time       sim time follows the wall clock (speedup 1)
  speedup S       sim time runs S times faster than the wall clock
  lockstep        between lockstep boundaries sim time runs as fast as the CPU allows; at each boundary the vehicle
                  holds its clock until the offboard link answers the boundary state (the gate: sim/clock/lockstep.py,
                  the hold: sim/vehicle/lockstep_hold.py), or a wall-clock timeout passes, after which it free-runs at
                  the pace above until the setpoints come back.

Sim time is an integer count of microseconds so that stream schedules (multiples of their interval in
time_boot_ms) never drift (the grid: sim/clock/grid.py). Nothing here reads sockets.
"""

from __future__ import annotations

import time

MAX_LAG_S = 0.05  # paced clock: behind the wall clock by more than this, the sim drops the lag (counted)


def wall_now() -> float:
    """Monotonic wall-clock seconds."""
    return time.monotonic()


class Clock:
    """Simulated time (us) paced at `speedup` x wall clock; `rebase` restarts pacing from the current sim time."""

    def __init__(self, speedup: float = 1.0, now=wall_now):
        if not speedup > 0.0:
            raise ValueError("speedup must be > 0; use e.g. --speedup 10 for ten times real time")
        self.speedup = float(speedup)
        self._now = now
        self.t_us = 0
        self._wall0 = now()
        self._sim0_us = 0

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    @property
    def time_boot_ms(self) -> int:
        return self.t_us // 1000

    def rebase(self, wall: float | None = None) -> None:
        """Pace from here: the current sim time corresponds to the wall time `wall` (default: now; a fleet passes
        one time to all its vehicles, so that their events fall due together)."""
        self._wall0 = self._now() if wall is None else wall
        self._sim0_us = self.t_us

    def paced_target_us(self) -> int:
        """The sim time (us) the wall clock allows right now (real time x speedup since the last rebase)."""
        return self._sim0_us + int((self._now() - self._wall0) * self.speedup * 1e6)

    def wall_delay_until(self, t_us: int) -> float:
        """Wall seconds until paced sim time reaches t_us (<= 0: already due)."""
        return (t_us - self._sim0_us) * 1e-6 / self.speedup - (self._now() - self._wall0)

    def advance_to(self, t_us: int) -> None:
        if t_us < self.t_us:
            raise ValueError("sim time cannot go backwards")
        self.t_us = int(t_us)
