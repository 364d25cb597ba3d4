"""StateAges: how old each boundary state is when its command takes effect on the vehicle.

The age of the state at vehicle time tb is (the vehicle's clock now - tb) + the uplink latency (RTT / 2), both
from the link's TIMESYNC round trips (offboard.link.stats). The controller's delay compensation gets the median
of the last AGE_MEDIAN_PERIODS boundaries' estimates, every phase's (the take-off's and the transit's too: a
state that waited in the socket while the agent built its controller is one outlier of many), so that the
controller's states lie one dt apart. A per-state age would shift each predicted state along its path by v
times the change of age, a jump of x - x̄ no W of a lockstep identification holds; the link's jitter about the
median acts only through the change of command (the vehicle flies the last command that much longer or shorter).

An estimate that is negative beyond the clock map's error, or beyond ``max_age_s``, is untrusted: the
controller then gets 0 and the report counts it (``age_untrusted``).
"""

from __future__ import annotations

import collections
import statistics
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from offboard.agent.report import FlightReport
    from offboard.link.stats import LinkStats

AGE_MEDIAN_PERIODS = 51  # the age given to the controller: the median of this many boundaries' estimates


class StateAges:
    """The age estimates of the boundary states (s) and their median window."""

    def __init__(self, stats: LinkStats, max_age_s: float, report: FlightReport):
        self.stats = stats
        self.max_age_s = float(max_age_s)
        self.report = report
        self._window: collections.deque[float] = collections.deque(maxlen=AGE_MEDIAN_PERIODS)
        self._noted_ms: int | None = None  # the state whose age was noted last
        self._untrusted = False
        self._last: float | None = None    # the last noted state's own estimate (None: untrusted)

    def median_s(self) -> float | None:
        """The median of the noted age estimates (s), None before the first."""
        return float(statistics.median(self._window)) if self._window else None

    def note(self, tb: int) -> None:
        """The age estimate of the state at vehicle time tb into the median's window (at every boundary, as the
        state is answered; an unknown one adds nothing, an untrusted one is remembered for ``controller_age_s``)."""
        self._noted_ms = tb
        age = self._last = self.estimate_s(tb)
        self._untrusted = age is None
        if age is not None and self.stats.vehicle_time_s() is not None and self.stats.one_way_s() is not None:
            self._window.append(age)

    def estimate_s(self, tb: int) -> float | None:
        """One state's estimate; None when it is untrusted (negative beyond the clock map's error, or beyond
        max_age_s); 0 while the clock map or the latency is unknown."""
        stats = self.stats
        now = stats.vehicle_time_s()
        up = stats.one_way_s()
        if now is None or up is None:
            return 0.0
        age = now - tb / 1000.0 + up * (stats.clock_rate() or 1.0)
        if -stats.CLOCK_TOLERANCE_S <= age < 0.0:  # within the clock map's own error of "no age"
            return 0.0
        if not (0.0 <= age <= self.max_age_s):
            return None
        return float(age)

    def controller_age_s(self, tb: int) -> float:
        """The age_s the controller gets for the state at tb: the window's median; 0 while unknown, or when this
        state's own estimate is untrusted (counted: the clock map is off)."""
        if self._noted_ms != tb:
            self.note(tb)
        if self._untrusted:
            self.report.counters["age_untrusted"] = self.report.counters.get("age_untrusted", 0) + 1
            return 0.0
        age = self.median_s()
        return 0.0 if age is None else age

    def is_fresh(self, tb: int, dt_s: float) -> bool:
        """The state at tb is no older than the usual age (the median) plus a quarter period: not one of a
        backlog of states read after the agent was busy (the vehicle flew them under other commands than the
        controller's prediction would assume). True while the age is unknown."""
        raw = self._last if self._noted_ms == tb else self.estimate_s(tb)
        median = self.median_s()
        if raw is None or median is None:
            return True
        return raw <= median + 0.25 * dt_s

    def warm_up_age_s(self, tb: int) -> float:
        """The age to warm a controller up at: the median, else this state's own estimate, else 0."""
        age = self.median_s()
        if age is None:
            age = self.estimate_s(tb)
        return age if age is not None else 0.0
