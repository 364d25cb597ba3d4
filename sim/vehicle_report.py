"""What the vehicle process says when it stops (a mixin of sim.app.Vehicle), and what it does before its loop:
its counters (SimStats), the exit lines "sim: stopped at t=..." and "sim: stats {JSON}" on stderr, the start-up
heap frozen out of the garbage collector's reach, and the stop signals."""

from __future__ import annotations

import gc
import json
import signal
import sys
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim.app import Vehicle
    from sim.clock import Clock, Lockstep
    from sim.config import SimConfig
    from sim.modes import Flavour
    from sim.streams import LinkState

__all__ = ["SimStats", "VehicleReport", "freeze_heap", "install_signal_handlers"]


@dataclass
class SimStats:
    handler_errors: int = 0
    last_error: str = ""
    messages_in: int = 0
    messages_out: int = 0
    chunks: int = 0
    lockstep_holds: int = 0
    lockstep_misses: int = 0
    lockstep_resends: int = 0  # boundary states sent again while a hold waited for its answer
    lockstep_stale_setpoint: int = 0  # holds a live setpoint stream ended without the boundary's setpoint
    overruns: int = 0
    foreign_stamps: int = 0  # setpoints stamped later than the vehicle's clock (not lockstep answers)



class VehicleReport:
    """The exit lines of the vehicle loop (see the module docstring); sim.app.Vehicle holds the counters."""

    if TYPE_CHECKING:
        cfg: SimConfig
        clock: Clock
        lockstep: Lockstep
        stats: SimStats
        signing: Any
        flavour: Flavour
        system_id: int
        _all_links: list[LinkState]

    def report(self, wall: float, cpu: float) -> None:
        """The exit lines on stderr: the one-line summary and "sim: stats {JSON}"."""
        self.stats.lockstep_misses = self.lockstep.misses
        s = self.stats
        print(f"sim: stopped at t={self.clock.t_s:.3f} s; loop wall {wall:.3f} s "
              f"cpu {cpu:.3f} s; messages in {s.messages_in} out {s.messages_out}; "
              f"lockstep holds {s.lockstep_holds} misses {s.lockstep_misses} resends {s.lockstep_resends}; "
              f"overruns {s.overruns}; "
              f"handler errors {s.handler_errors}", file=sys.stderr, flush=True)
        if self.signing is not None:
            print(f"sim: {self.signing.summary()}", file=sys.stderr, flush=True)
        print("sim: stats " + json.dumps(self.stats_record(wall, cpu), separators=(",", ":")), file=sys.stderr,
              flush=True)

    def stats_record(self, wall_s: float, cpu_s: float) -> dict:
        """The run's statistics as one JSON-ready object (the `sim: stats {...}` exit line)."""
        s = self.stats
        g = self.signing
        links: dict[str, dict[str, int]] = {}
        for ls in self._all_links:
            c = links.setdefault(ls.link.name, {"in": 0, "out": 0})
            c["in"] += ls.packets_in
            c["out"] += ls.packets_out
        record = {"t_s": self.clock.t_s, "wall_s": wall_s, "cpu_s": cpu_s, "overruns": s.overruns,
                  "signing": None if g is None else {
                      "rejected": g.rejected, "unsigned": g.rejected_unsigned, "bad": g.rejected_bad_signature,
                      "old": g.rejected_replay, "accepted": g.accepted, "unsigned_allowed": g.unsigned_allowed},
                  "links": links, "autopilot": str(self.flavour), "lockstep": bool(self.cfg.lockstep),
                  "instance": int(self.cfg.instance), "system_id": self.system_id}
        record.update({k: val for k, val in asdict(s).items() if k != "overruns"})
        record["lockstep_released_by"] = dict(self.lockstep.released)  # what ended each hold
        return record

def freeze_heap() -> None:
    """Before the loop: move everything built so far (modules, the MAVLink dialect, the physics) out of the
    garbage collector's reach (gc.freeze), so that a full collection scans only what the loop made since: it
    took ~0.1-0.3 s over the whole start-up heap, a stall the paced clock counts as an overrun."""
    gc.collect()
    gc.freeze()


def install_signal_handlers(vehicle: Vehicle) -> None:
    signal.signal(signal.SIGINT, vehicle.request_stop)
    signal.signal(signal.SIGTERM, vehicle.request_stop)
