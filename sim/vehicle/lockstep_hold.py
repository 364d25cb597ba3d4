"""The lockstep hold (--lockstep): at each boundary the vehicle sends its state and waits, reading its sockets,
until the client answers (a setpoint or a TIMESYNC reply stamped at or after the boundary) or the wall timeout
passes; with --lockstep-wait-start it also holds at t = 0, with no timeout, until the first answer.

While a hold waits it sends the boundary's LOCAL_POSITION_NED and TIMESYNC request again every `resend_s` of wall
time (a lossy link must not hold it until the timeout). The gate's bookkeeping (engaged, answered, missed) is
sim/clock/lockstep.py's `Lockstep`; this module is the vehicle's side of it: what it sends and how it waits.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

from sim.autopilot.numbers import MAV_SEVERITY_WARNING
from sim.clock.pacing import wall_now
from sim.wire import telemetry

if TYPE_CHECKING:
    from sim.autopilot.autopilot import Autopilot
    from sim.clock.lockstep import Lockstep
    from sim.clock.pacing import Clock
    from sim.vehicle.config import SimConfig
    from sim.vehicle.radio import Radio
    from sim.vehicle.report import SimStats

__all__ = ["LockstepHold"]


class HeldVehicle(Protocol):
    """What the hold uses of the vehicle it holds (sim/vehicle/vehicle.py `Vehicle`)."""

    cfg: SimConfig
    clock: Clock
    lockstep: Lockstep
    stats: SimStats
    radio: Radio
    autopilot: Autopilot
    stop_requested: bool

    def encode(self, name: str, mav: Any) -> Any: ...
    def poll(self, timeout_s: float = 0.0, until_answer: bool = False) -> int: ...
    def flush_events(self) -> None: ...


class LockstepHold:
    """The vehicle's holds at lockstep boundaries; remembers the last boundary it handled."""

    def __init__(self, vehicle: HeldVehicle):
        self.vehicle = vehicle
        self._done_us = -1  # the last boundary handled (an event may run twice at one time)

    def at_event(self) -> None:
        """At a lockstep boundary (once each): send the boundary state and, if the gate holds, wait for the answer."""
        v = self.vehicle
        t = v.clock.t_us
        if not (v.cfg.lockstep and v.lockstep.is_boundary(t)) or self._done_us == t:
            return
        self._done_us = t
        self._send_boundary_state()
        if t == 0 and v.cfg.lockstep_wait_start:
            self._wait_for_first_setpoint()
        if not v.lockstep.at_boundary(t // 1000, wall_now()):
            self._count_stale_setpoint(t)
            return
        v.stats.lockstep_holds += 1
        gate = v.lockstep
        next_send = wall_now() + gate.resend_s
        while gate.holding and not v.stop_requested:
            now = wall_now()
            remaining = gate.wall_deadline() - now
            gate.sync_grace_passed(now)
            if not gate.holding:
                break
            if gate.resend_due or now >= next_send:  # a lost state (or TIMESYNC request) would hold until the timeout
                gate.resend_due = False
                self._send_boundary_state(again=True)
                v.stats.lockstep_resends += 1
                next_send = now + gate.resend_interval()
            if remaining <= 0:
                gate.timed_out(wall_now())
                v.stats.lockstep_misses += 1
                v.clock.rebase()
                v.autopilot.say_limited("lockstep", MAV_SEVERITY_WARNING,
                                        f"Lockstep: no setpoint for t={t // 1000} ms, real time", every_s=5.0)
                v.flush_events()
                break
            grace = gate.grace_deadline()
            wake = min(next_send, grace if grace is not None else next_send) - now
            v.poll(max(0.0, min(remaining, wake, 0.05)), until_answer=True)
        self._count_stale_setpoint(t)

    def _count_stale_setpoint(self, t: int) -> None:
        """A boundary the vehicle flies on from while its setpoint stream is live (offboard mode, a setpoint
        answered the boundary before) with an older setpoint than the boundary's: the period no tube model
        covers; counted (sim: stats lockstep_stale_setpoint), as it should never happen in lockstep."""
        v = self.vehicle
        sp, gate = v.autopilot.setpoint, v.lockstep
        if (gate.engaged and sp is not None and sp.time_boot_ms < t // 1000 <= gate.setpoint_ms + gate.period_us // 1000
                and v.autopilot.flies_setpoints):
            v.stats.lockstep_stale_setpoint += 1

    def _send_boundary_state(self, again: bool = False) -> None:
        """On every control link: the boundary LOCAL_POSITION_NED (once the estimator offers one; again: even if a
        stream sent it at this time already), then a TIMESYNC request (tc1 = 0, ts1 = the boundary's sim time in
        ns) that the client may answer instead of a setpoint."""
        v = self.vehicle
        t = v.clock.t_us
        for ls in v.radio.control_links():
            if (again or ls.state_sent_us != t) and not telemetry.withheld(v, "LOCAL_POSITION_NED", t):
                v.radio.send(ls, v.encode("LOCAL_POSITION_NED", ls.link.mav))
                ls.state_sent_us = t
            v.radio.send(ls, ls.link.mav.timesync_encode(0, (t // 1000) * 1_000_000))

    def _wait_for_first_setpoint(self) -> None:
        """--lockstep-wait-start: hold at t = 0 (no wall timeout) until the first answer (a setpoint or a TIMESYNC
        reply) arrives, re-sending a HEARTBEAT, the t = 0 state and the TIMESYNC request every 0.1 s of wall time for
        a client that is still starting up."""
        v = self.vehicle
        next_send = wall_now() + 0.1
        gate = v.lockstep
        gate.engaged, gate.waiting_ms, gate.wait_started = True, 0, wall_now()  # a hold at t = 0 with no timeout
        while gate.holding and not v.stop_requested:
            now = wall_now()
            if now >= next_send:
                for ls in v.radio.control_links():
                    v.radio.send(ls, v.encode("HEARTBEAT", ls.link.mav))
                self._send_boundary_state(again=True)
                next_send = now + 0.1
            v.poll(max(0.0, min(next_send - now, 0.05)), until_answer=True)
        v.clock.rebase()
