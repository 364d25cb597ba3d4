"""The simulated 4S pack: what is left of it (a fraction), drained while armed (about 30 minutes of flight)."""

from __future__ import annotations

ENDURANCE_S = 1800.0  # armed time from full to empty


class Battery:
    """The fraction of the pack left (1 full, 0 empty); telemetry turns it into volts, amps and percent."""

    def __init__(self) -> None:
        self.remaining = 1.0

    def drain(self, dt_s: float, armed: bool) -> None:
        if armed:
            self.remaining = max(0.0, self.remaining - dt_s / ENDURANCE_S)
