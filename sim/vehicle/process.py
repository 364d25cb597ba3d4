"""What the simulator process does around its loop: the start-up heap frozen out of the garbage collector's reach
before the loop starts, and SIGINT / SIGTERM asking the loop (one vehicle's or a fleet's) to stop."""

from __future__ import annotations

import gc
import signal
from typing import Any, Protocol

__all__ = ["freeze_heap", "install_signal_handlers"]


class Stoppable(Protocol):
    """A loop that a signal can ask to stop (sim.vehicle.vehicle.Vehicle, sim.vehicle.fleet.Fleet)."""

    def request_stop(self, *_args: Any) -> None: ...


def freeze_heap() -> None:
    """Before the loop: move everything built so far (modules, the MAVLink dialect, the physics) out of the
    garbage collector's reach (gc.freeze), so that a full collection scans only what the loop made since: it
    took ~0.1-0.3 s over the whole start-up heap, a stall the paced clock counts as an overrun."""
    gc.collect()
    gc.freeze()


def install_signal_handlers(loop: Stoppable) -> None:
    """SIGINT and SIGTERM end the loop cleanly (its exit lines are printed, exit 0)."""
    signal.signal(signal.SIGINT, loop.request_stop)
    signal.signal(signal.SIGTERM, loop.request_stop)
