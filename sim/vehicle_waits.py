"""How the vehicle waits (a mixin of sim.app.Vehicle): the lockstep boundary's hold for the client's answer,
the hold at t = 0 for the first setpoint (--lockstep-wait-start), ArduPilot's boot held until its first TCP
client, and the paced clock's wait for the next event (a quiet event, the bare autopilot tick, does not wake the
process), with the overrun when the process is starved of CPU."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

from sim import telemetry
from sim.autopilot import MAV_SEVERITY_WARNING
from sim.clock import wall_now
from sim.config import MAX_LAG_S, TICK_US
from sim.modes import Flavour
from sim.streams import LinkKind

if TYPE_CHECKING:
    from sim.app import SimStats
    from sim.clock import Clock, Lockstep
    from sim.config import SimConfig
    from sim.streams import LinkState

__all__ = ["VehicleWaits"]


class VehicleWaits:
    """The waits of the vehicle loop (see the module docstring); sim.app.Vehicle holds the state they use."""

    if TYPE_CHECKING:
        cfg: SimConfig
        clock: Clock
        lockstep: Lockstep
        stats: SimStats
        links: list[LinkState]
        flavour: Flavour
        startup: Any
        tcp_server: Any
        autopilot: Any
        truth: Any
        truth_log: Any
        _stop: bool
        _boundary_done_us: int | None
        _lpn_sent_at: dict[int, int]
        _next_tick_us: int
        _streams_due_us: float

        def _control_links(self) -> list[LinkState]: ...
        def send(self, ls: LinkState, msg: Any) -> None: ...
        def encode(self, name: str, mav: Any) -> Any: ...
        def poll(self, timeout_s: float = 0.0, until_answer: bool = False) -> int: ...
        def _read(self, timeout_s: float) -> None: ...
        def flush_events(self) -> None: ...
        def advance(self, t_next: int) -> None: ...
        def event(self, read: bool = True) -> int: ...
        def next_event_us(self) -> int: ...
        def end_us(self) -> int | None: ...

    def _lockstep_boundary(self) -> None:
        t = self.clock.t_us
        if not (self.cfg.lockstep and self.lockstep.is_boundary(t)) or self._boundary_done_us == t:
            return
        self._boundary_done_us = t
        self._send_boundary_state()
        if t == 0 and self.cfg.lockstep_wait_start:
            self._wait_for_first_setpoint()
        if not self.lockstep.at_boundary(t // 1000, wall_now()):
            self._count_stale_setpoint(t)
            return
        self.stats.lockstep_holds += 1
        ls_ = self.lockstep
        next_send = wall_now() + ls_.resend_s
        while ls_.holding and not self._stop:
            now = wall_now()
            remaining = ls_.wall_deadline() - now
            ls_.sync_grace_passed(now)
            if not ls_.holding:
                break
            if ls_.resend_due or now >= next_send:  # a lost state (or TIMESYNC request) would hold until the timeout
                ls_.resend_due = False
                self._lpn_sent_at.clear()
                self._send_boundary_state()
                self.stats.lockstep_resends += 1
                next_send = now + ls_.resend_interval()
            if remaining <= 0:
                self.lockstep.timed_out(wall_now())
                self.stats.lockstep_misses += 1
                self.clock.rebase()
                self.autopilot._say_limited("lockstep", MAV_SEVERITY_WARNING,
                                            f"Lockstep: no setpoint for t={t // 1000} ms, real time", every_s=5.0)
                self.flush_events()
                break
            grace = ls_.grace_deadline()
            wake = min(next_send, grace if grace is not None else next_send) - now
            self.poll(max(0.0, min(remaining, wake, 0.05)), until_answer=True)
        self._count_stale_setpoint(t)

    def _count_stale_setpoint(self, t: int) -> None:
        """A boundary the vehicle flies on from while its setpoint stream is live (offboard mode, a setpoint
        answered the boundary before) with an older setpoint than the boundary's: the period no tube model
        covers; counted (sim: stats lockstep_stale_setpoint), as it should never happen in lockstep."""
        sp, ls_ = self.autopilot.setpoint, self.lockstep
        if (ls_.engaged and sp is not None and sp.time_boot_ms < t // 1000 <= ls_.setpoint_ms + ls_.period_us // 1000
                and self.autopilot.flies_setpoints):
            self.stats.lockstep_stale_setpoint += 1

    def _send_boundary_state(self) -> None:
        """On every control link: the boundary LOCAL_POSITION_NED (once the estimator offers one), then a TIMESYNC
        request (tc1 = 0, ts1 = the boundary's sim time in ns) that the client may answer instead of a setpoint."""
        t = self.clock.t_us
        for ls in self._control_links():
            if self._lpn_sent_at.get(id(ls)) != t and not telemetry.withheld(self, "LOCAL_POSITION_NED", t):
                self.send(ls, self.encode("LOCAL_POSITION_NED", ls.link.mav))
                self._lpn_sent_at[id(ls)] = t
            self.send(ls, ls.link.mav.timesync_encode(0, (t // 1000) * 1_000_000))

    def _wait_for_first_setpoint(self) -> None:
        """--lockstep-wait-start: hold at t = 0 (no wall timeout) until the first answer (a setpoint or a TIMESYNC
        reply) arrives, re-sending a HEARTBEAT, the t = 0 state and the TIMESYNC request every 0.1 s of wall time for
        a client that is still starting up."""
        next_send = wall_now() + 0.1
        ls_ = self.lockstep
        ls_.engaged, ls_.waiting_ms, ls_.wait_started = True, 0, wall_now()  # a hold at t = 0 with no timeout
        while ls_.holding and not self._stop:
            now = wall_now()
            if now >= next_send:
                for ls in self._control_links():
                    self.send(ls, self.encode("HEARTBEAT", ls.link.mav))
                self._lpn_sent_at.clear()
                self._send_boundary_state()
                next_send = now + 0.1
            self.poll(max(0.0, min(next_send - now, 0.05)), until_answer=True)
        self.clock.rebase()

    def _waits_for_tcp(self) -> bool:
        """ArduPilot SITL does not boot until a client connects on its TCP port (realistic start-up, TCP on)."""
        return self.flavour == Flavour.ARDUPILOT and self.startup.realistic and self.tcp_server is not None

    def _wait_for_tcp_client(self) -> None:
        """Hold the clock at t = 0, sending nothing, until the first TCP client connects (or a stop is asked).
        Whatever arrives on the UDP links meanwhile is dropped: the autopilot is not up yet."""
        while not self._stop and not any(ls.kind == LinkKind.TCP for ls in self.links):
            self._read(0.05)
            for ls in self.links:
                if ls.kind != LinkKind.TCP:
                    ls.pending.clear()
        if not self.cfg.quiet and not self._stop:
            print("sim: first tcp client connected: the clock starts", file=sys.stderr)

    def _wait(self, t_next: int) -> int:
        """Paced clock: wait (select() on the sockets, handling what arrives) until the wall clock allows the event
        at t_next; returns the event time to step to (a handler may schedule something sooner).

        A quiet event (`quiet_until`: the bare autopilot tick, nothing to send) does not wake the process: it runs
        when the event after it is due, or as soon as a packet arrives after its own time, so that every packet
        is still handled between the same two events as if the process had woken for each (same messages, same
        values, same order; a STATUSTEXT the tick says goes out up to one tick later in wall time)."""
        while not self._stop:
            later = self.quiet_until(t_next)
            delay = self.clock.wall_delay_until(t_next if later is None else later)
            pending = any(ls.pending for ls in self.links)
            if later is not None and (delay <= 0 or pending) and self.clock.wall_delay_until(t_next) <= 0:
                self.advance(t_next)  # the quiet event is due and something follows it: run it first
                t_next = self.event(read=False)
                continue
            if delay < -MAX_LAG_S:  # starved of CPU: slow down rather than race to catch up
                self.overrun()
                break
            if delay <= 0:
                break
            if not pending:
                self._read(min(delay, 0.05))
                if later is not None or not any(ls.pending for ls in self.links):
                    continue  # (arrived during a quiet wait: before or after the quiet event's time?)
            if self.poll(0.0):
                t_next = min(t_next, self.next_event_us())  # a handler may have scheduled something sooner
        return t_next

    def quiet_until(self, t_next: int) -> int | None:
        """Paced clock, no lockstep: when the event at t_next is the bare autopilot tick (no stream due on any
        link, not the end, no truth outputs), the sim time (us) of the event after it, if that is at most one
        tick later; else None."""
        if self.cfg.lockstep or t_next != self._next_tick_us or self.truth is not None or self.truth_log is not None:
            return None
        due = self._streams_due_us  # as of the last next_event_us (streams change at events and in handlers,
        if due <= t_next:           # both followed by one); a stream missed here still goes out at the event
            return None
        after = t_next + TICK_US if due >= t_next + TICK_US else int(due)
        end = self.end_us()
        if end is not None:
            if t_next >= end:
                return None
            after = min(after, end)
        return after

    def overrun(self) -> None:
        """Behind the wall clock by more than MAX_LAG_S: drop the lag (pace from now), counted."""
        self.clock.rebase()
        self.stats.overruns += 1

