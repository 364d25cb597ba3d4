"""Supervisor: the agent's watchdog task. Every 50 ms of wall time it checks that the state is fresh (no
LOCAL_POSITION_NED for more than ``stale_timeout_s`` wall seconds outside the connect, start-up and landed
phases is an abort: the MPC stops, zero acceleration, then Hold), and every 0.25 s it flushes the tlog, logs the
vehicle's complete texts (a chunked text whose last chunk never came is let go) and draws the live status line.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from offboard.vocab import Outcome, Phase

if TYPE_CHECKING:
    from offboard.agent.flight import FlightState
    from offboard.agent.reader import StateReader


class Supervisor:
    """The stale-state watchdog, the tlog flush, the vehicle's texts and the live status line."""

    def __init__(self, flight: FlightState, reader: StateReader, status_line: Callable[[], str]):
        self.flight = flight
        self.reader = reader
        self.status_line = status_line

    async def run(self) -> None:
        flight, link, cfg = self.flight, self.flight.link, self.flight.cfg
        last_flush = last_status = time.monotonic()
        while True:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            st = self.reader.state
            if st.time_boot_ms >= 0 and now - st.wall_s > cfg.stale_timeout_s and \
                    flight.phase not in (Phase.CONNECT, Phase.STARTUP, Phase.LANDED):
                flight.abort(Outcome.STALE_STATE, f"stale state: no LOCAL_POSITION_NED for {now - st.wall_s:.2f} s "
                             f"(> {cfg.stale_timeout_s:g} s): MPC stopped, zero acceleration, then Hold")
            if now - last_flush >= 0.25:
                link.expire_texts()  # a chunked text whose last chunk never came
                self.reader.log_new_texts()
                if link.tlog is not None:
                    link.tlog.flush()
                last_flush = now
            if cfg.status is not None and now - last_status >= 0.25:
                last_status = now
                cfg.status(self.status_line())
