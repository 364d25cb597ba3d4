"""How the free-running vehicle waits for its next event on the paced clock (real time or --speedup S), and the
ArduPilot flavour's hold at t = 0 until its first TCP client connects (realistic start-up, as ArduPilot SITL does).

The wait selects on the sockets, handling what arrives, until the wall clock allows the next event. A quiet event
(the bare autopilot tick, nothing to send) does not wake the process: it runs when the event after it is due, or
as soon as a packet arrives after its own time, so that every packet is still handled between the same two events
as if the process had woken for each. Starved of CPU (behind the wall clock by more than MAX_LAG_S) the clock
drops the lag: an overrun, counted.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Protocol

from sim.autopilot.modes import Flavour
from sim.clock.grid import TICK_US
from sim.clock.pacing import MAX_LAG_S
from sim.wire.streams import LinkKind

if TYPE_CHECKING:
    from sim.autopilot.startup import Startup
    from sim.clock.pacing import Clock
    from sim.vehicle.config import SimConfig
    from sim.vehicle.radio import Radio
    from sim.vehicle.report import SimStats

__all__ = ["PacedWait"]


class PacedVehicle(Protocol):
    """What the paced wait uses of its vehicle (sim/vehicle/vehicle.py `Vehicle`): its clock and links, and its
    loop's steps."""

    cfg: SimConfig
    clock: Clock
    radio: Radio
    stats: SimStats
    flavour: Flavour
    startup: Startup
    stop_requested: bool
    streams_due_us: float

    @property
    def truth(self) -> object: ...  # the MQTT truth publisher, or None
    @property
    def truth_log(self) -> object: ...  # the CSV truth log, or None
    @property
    def next_tick_us(self) -> int: ...
    def event(self, read: bool = True) -> int: ...
    def advance(self, t_next: int) -> None: ...
    def poll(self, timeout_s: float = 0.0, until_answer: bool = False) -> int: ...
    def next_event_us(self) -> int: ...
    def end_us(self) -> int | None: ...


class PacedWait:
    """The paced clock's waits of one vehicle."""

    def __init__(self, vehicle: PacedVehicle):
        self.vehicle = vehicle

    def until(self, t_next: int) -> int:
        """Wait (select() on the sockets, handling what arrives) until the wall clock allows the event at t_next;
        returns the event time to step to (a handler may schedule something sooner). A quiet event due on the way
        runs first (`quiet_until`)."""
        v = self.vehicle
        clock, radio = v.clock, v.radio
        while not v.stop_requested:
            later = self.quiet_until(t_next)
            delay = clock.wall_delay_until(t_next if later is None else later)
            pending = radio.pending
            if later is not None and (delay <= 0 or pending) and clock.wall_delay_until(t_next) <= 0:
                v.advance(t_next)  # the quiet event is due and something follows it: run it first
                t_next = v.event(read=False)
                continue
            if delay < -MAX_LAG_S:  # starved of CPU: slow down rather than race to catch up
                self.overrun()
                break
            if delay <= 0:
                break
            if not pending:
                radio.read(min(delay, 0.05))
                if later is not None or not radio.pending:
                    continue  # (arrived during a quiet wait: before or after the quiet event's time?)
            if v.poll(0.0):
                t_next = min(t_next, v.next_event_us())  # a handler may have scheduled something sooner
        return t_next

    def quiet_until(self, t_next: int) -> int | None:
        """Paced clock, no lockstep: when the event at t_next is the bare autopilot tick (no stream due on any
        link, not the end, no truth outputs), the sim time (us) of the event after it, if that is at most one
        tick later; else None."""
        v = self.vehicle
        if v.cfg.lockstep or t_next != v.next_tick_us or v.truth is not None or v.truth_log is not None:
            return None
        due = v.streams_due_us  # as of the last next_event_us (streams change at events and in handlers,
        if due <= t_next:       # both followed by one); a stream missed here still goes out at the event
            return None
        after = t_next + TICK_US if due >= t_next + TICK_US else int(due)
        end = v.end_us()
        if end is not None:
            if t_next >= end:
                return None
            after = min(after, end)
        return after

    def overrun(self) -> None:
        """Behind the wall clock by more than MAX_LAG_S: drop the lag (pace from now), counted."""
        self.vehicle.clock.rebase()
        self.vehicle.stats.overruns += 1

    def waits_for_tcp(self) -> bool:
        """ArduPilot SITL does not boot until a client connects on its TCP port (realistic start-up, TCP on)."""
        v = self.vehicle
        return v.flavour == Flavour.ARDUPILOT and v.startup.realistic and v.radio.tcp_server is not None

    def wait_for_tcp_client(self) -> None:
        """Hold the clock at t = 0, sending nothing, until the first TCP client connects (or a stop is asked).
        Whatever arrives on the UDP links meanwhile is dropped: the autopilot is not up yet."""
        v = self.vehicle
        while not v.stop_requested and not any(ls.kind == LinkKind.TCP for ls in v.radio.links):
            v.radio.read(0.05)
            for ls in v.radio.links:
                if ls.kind != LinkKind.TCP:
                    ls.pending.clear()
        if not v.cfg.quiet and not v.stop_requested:
            print("sim: first tcp client connected: the clock starts", file=sys.stderr)
