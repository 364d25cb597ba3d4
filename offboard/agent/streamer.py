"""SetpointStreamer: the agent's streamer task (each new setpoint at once, the last one re-sent at the
setpoint rate in between; a new acceleration setpoint optionally sent more than once, back to back, against a
lossy link)."""

from __future__ import annotations

import asyncio
import time

from offboard.link.connection import Link


class SetpointStreamer:
    """Sends each new setpoint at once; re-sends the last one at ``rate_hz`` (wall) until stopped or silenced.
    A setpoint is an acceleration (``publish``, sent ``copies`` times back to back: a datagram the link drops then
    costs nothing unless every copy is dropped, where a single one would act only at its re-send) or a position
    for the autopilot's own control (``publish_position``); ``silence`` sends nothing more until the next one."""

    def __init__(self, link: Link, rate_hz: float, copies: int = 1):
        self.link = link
        self.period = 1.0 / rate_hz
        self.copies = int(copies)
        self.time_boot_ms: int | None = None
        self.accel_ned = (0.0, 0.0, 0.0)
        self.position_ned: tuple | None = None  # set: the last setpoint was a position
        self.enabled = True
        self._last = 0.0
        self.resent = 0
        self.positions_sent = 0

    def publish(self, time_boot_ms: int, accel_ned) -> None:
        if not self.enabled:
            return
        self.time_boot_ms = time_boot_ms
        self.accel_ned = accel_ned
        self.position_ned = None
        for _ in range(self.copies):
            self.link.send_accel_setpoint(time_boot_ms, accel_ned)
        self._last = time.monotonic()

    def publish_position(self, time_boot_ms: int, pos_ned) -> None:
        if not self.enabled:
            return
        self.time_boot_ms = time_boot_ms
        self.position_ned = tuple(float(p) for p in pos_ned)
        self.link.send_position_setpoint(time_boot_ms, self.position_ned)
        self.positions_sent += 1
        self._last = time.monotonic()

    def silence(self) -> None:
        self.time_boot_ms = None

    def stop(self) -> None:
        self.enabled = False

    async def run(self) -> None:
        while True:
            await asyncio.sleep(max(0.001, self._last + self.period - time.monotonic()))
            if self.enabled and self.time_boot_ms is not None and time.monotonic() - self._last >= self.period * 0.99:
                if self.position_ned is not None:
                    self.link.send_position_setpoint(self.time_boot_ms, self.position_ned)
                else:
                    self.link.send_accel_setpoint(self.time_boot_ms, self.accel_ned)
                self._last = time.monotonic()
                self.resent += 1
