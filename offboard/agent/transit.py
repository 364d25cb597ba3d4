"""Transit: the carrot the autopilot's own position control follows from where the vehicle is to the start point.

The carrot starts where the vehicle is and runs to x0, then on to the first reference (a point inside every
feasible set), at no more than ``speed_mps``. Each boundary moves it on by at most speed x the vehicle time since
the last one (two periods at most: a gap in the states does not make it jump). All points are local NED (m).
"""

from __future__ import annotations

import itertools

import numpy as np


class Transit:
    """The transit's carrot (NED, m) along its path, moved on at each boundary."""

    def __init__(self, speed_mps: float, dt_ms: int):
        self.speed_mps = float(speed_mps)
        self.dt_ms = int(dt_ms)
        self.carrot: np.ndarray | None = None
        self._path: list[np.ndarray] = []  # the points still ahead of the carrot
        self._last_tb: int | None = None

    @property
    def started(self) -> bool:
        return self.carrot is not None

    def start(self, from_ned, via_ned, to_ned) -> float:
        """The carrot at ``from_ned``, then to ``via_ned`` (x0) and on to ``to_ned`` (the first reference).
        Returns the path's length (m)."""
        start = np.array(from_ned, dtype=float)
        self.carrot = start
        self._path = [np.array(via_ned, dtype=float), np.array(to_ned, dtype=float)]
        self._last_tb = None
        return float(sum(np.linalg.norm(b - a) for a, b in itertools.pairwise([start, *self._path])))

    def advance(self, tb: int) -> np.ndarray:
        """The position setpoint at vehicle time tb (ms): the carrot moved on by at most speed_mps x (tb - the
        last tb) along its path."""
        assert self.carrot is not None, "Transit.start first"
        dt = self.dt_ms / 1000.0 if self._last_tb is None else min(max(tb - self._last_tb, 0) / 1000.0,
                                                                    2.0 * self.dt_ms / 1000.0)
        self._last_tb = tb
        step = self.speed_mps * dt
        c = self.carrot
        while step > 0 and self._path:
            d = self._path[0] - c
            n = float(np.linalg.norm(d))
            if n <= step:
                c, step = self._path.pop(0), step - n
            else:
                c, step = c + d * (step / n), 0.0
        self.carrot = c
        return c
