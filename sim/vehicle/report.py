"""What the vehicle process says when it stops: its counters (`SimStats`) and the exit lines "sim: stopped at
t=..." and "sim: stats {JSON}" on stderr (`RunReport`)."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sim.clock.lockstep import Lockstep
    from sim.clock.pacing import Clock
    from sim.vehicle.config import SimConfig
    from sim.vehicle.radio import Radio

__all__ = ["RunReport", "SimStats"]


@dataclass
class SimStats:
    """The vehicle loop's counters (every part of the vehicle counts into the one instance it is given)."""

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


class RunReport:
    """The exit lines of one vehicle's run, from its counters, its clock and lockstep gate, and its links."""

    def __init__(self, cfg: SimConfig, clock: Clock, lockstep: Lockstep, stats: SimStats, radio: Radio):
        self._cfg, self._clock, self._lockstep, self._stats, self._radio = cfg, clock, lockstep, stats, radio

    def print_exit_lines(self, wall: float, cpu: float) -> None:
        """The exit lines on stderr: the one-line summary and "sim: stats {JSON}"."""
        self._stats.lockstep_misses = self._lockstep.misses
        s = self._stats
        print(f"sim: stopped at t={self._clock.t_s:.3f} s; loop wall {wall:.3f} s "
              f"cpu {cpu:.3f} s; messages in {s.messages_in} out {s.messages_out}; "
              f"lockstep holds {s.lockstep_holds} misses {s.lockstep_misses} resends {s.lockstep_resends}; "
              f"overruns {s.overruns}; "
              f"handler errors {s.handler_errors}", file=sys.stderr, flush=True)
        if self._radio.signing is not None:
            print(f"sim: {self._radio.signing.summary()}", file=sys.stderr, flush=True)
        print("sim: stats " + json.dumps(self.record(wall, cpu), separators=(",", ":")), file=sys.stderr,
              flush=True)

    def record(self, wall_s: float, cpu_s: float) -> dict:
        """The run's statistics as one JSON-ready object (the `sim: stats {...}` exit line)."""
        s = self._stats
        g = self._radio.signing
        links: dict[str, dict[str, int]] = {}
        for ls in self._radio.all_links:
            c = links.setdefault(ls.link.name, {"in": 0, "out": 0})
            c["in"] += ls.packets_in
            c["out"] += ls.packets_out
        cfg = self._cfg
        record = {"t_s": self._clock.t_s, "wall_s": wall_s, "cpu_s": cpu_s, "overruns": s.overruns,
                  "signing": None if g is None else {
                      "rejected": g.rejected, "unsigned": g.rejected_unsigned, "bad": g.rejected_bad_signature,
                      "old": g.rejected_replay, "accepted": g.accepted, "unsigned_allowed": g.unsigned_allowed},
                  "links": links, "autopilot": str(cfg.autopilot), "lockstep": bool(cfg.lockstep),
                  "instance": int(cfg.instance), "system_id": cfg.system_id}
        record.update({k: val for k, val in asdict(s).items() if k != "overruns"})
        record["lockstep_released_by"] = dict(self._lockstep.released)  # what ended each hold
        return record
