"""The agent's reader task: the vehicle's messages in, the newest state kept, and everything that waits on them.

Only the newest state estimate (LOCAL_POSITION_NED by the vehicle's time_boot_ms, or ODOMETRY) is kept;
duplicates and older ones are dropped and counted. A state that crosses the next dt boundary of vehicle time
wakes the control task. Every TIMESYNC request (tc1 = 0) is answered with tc1 = our monotonic clock (ns), ts1
echoed: while a boundary state waits for the control task, right after that state's setpoint (or deliberate
silence), so that a lockstep vehicle, which takes either as the boundary's answer, runs reproducibly;
otherwise at once.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.frames import body_frd_to_ned
from offboard.link.transport import LinkError
from offboard.vocab import COMMANDING_PHASES, Outcome

if TYPE_CHECKING:
    from offboard.agent.flight import FlightState


@dataclass
class State:
    """The newest vehicle state: LOCAL_POSITION_NED (NED, m, m/s) and its time_boot_ms."""

    time_boot_ms: int = -1
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wall_s: float = 0.0
    rx_ns: int = 0


class StateReader:
    """The reader task (``run``) and the waits on its state: wait_state (a predicate on each new state),
    wait_until / vehicle_sleep (on each message, in vehicle time with a wall-time backstop). It owns the newest
    state, the control boundaries (``boundary`` is set when a state crosses the next one; the control loop takes
    it with ``take_boundary``), the TIMESYNC replies held for a boundary's answer, and what the vehicle said."""

    def __init__(self, flight: FlightState):
        self.flight = flight
        self.link = flight.link
        self.report = flight.report
        self.state = State()
        self.stale_drops = 0                # duplicate or older states dropped
        self.odometry = flight.cfg.state_source == "odometry"
        self._odometry_seen = False         # until the first ODOMETRY, LOCAL_POSITION_NED stands in
        self._first_state_ms: int | None = None
        self.boundary = asyncio.Event()     # a state crossed the next dt boundary: the control task answers
        self._next_boundary_ms = 0
        self._waiters: list = []            # wait_state: (pred, deadline_ms, future)
        self._msg_waiters: list = []        # wait_until: [pred, deadline_ms, future, span_ms]
        self._timesync_pending: list = []   # ts1 of requests to answer after the boundary's setpoint
        self._texts_logged = 0
        self._last_text_logged = None
        self.home_amsl_m: float | None = None  # from GLOBAL_POSITION_INT (m above mean sea level)
        self.offboard_seen = False          # the vehicle has been in offboard control (leaving it now is an abort)

    @property
    def waiting(self) -> int:
        """How many waits on the state are pending."""
        return len(self._waiters) + len(self._msg_waiters)

    def take_boundary(self, tb: int, dt_ms: int) -> bool:
        """The state at vehicle time tb (ms) answers the next boundary: True, and the one after it is next."""
        if tb < self._next_boundary_ms:
            return False
        self._next_boundary_ms = (tb // dt_ms + 1) * dt_ms
        return True

    def has_state(self) -> bool:
        return self.state.time_boot_ms >= 0

    def state_age_s(self) -> float:
        if self._first_state_ms is None or self.state.time_boot_ms < 0:
            return 0.0
        return max(0.0, (self.state.time_boot_ms - self._first_state_ms) / 1000.0)

    async def wait_until(self, pred, vehicle_s: float, wall_s: float | None = None) -> bool:
        """Until pred() holds, checked on every message from the vehicle; False after ``vehicle_s`` of vehicle
        time or ``wall_s`` (default: vehicle_s) of wall time, whichever comes first."""
        if pred():
            return True
        fut = asyncio.get_running_loop().create_future()
        v0 = self.link.vehicle.vehicle_ms
        entry = [pred, v0 + int(vehicle_s * 1000) if v0 >= 0 else None, fut, int(vehicle_s * 1000)]
        self._msg_waiters.append(entry)
        try:
            async with asyncio.timeout(max(0.0, wall_s if wall_s is not None else vehicle_s)):
                ok = await fut
        except TimeoutError:
            ok = bool(pred())
        finally:
            if entry in self._msg_waiters:
                self._msg_waiters.remove(entry)
        self.flight.raise_if_aborted()
        return ok

    async def vehicle_sleep(self, seconds: float) -> None:
        """``seconds`` of vehicle time, with a wall-time backstop of 3 x seconds + 5 s (a silent vehicle).

        Once a state estimate has come, on the state's clock: the sleep ends at the first state stamped
        ``seconds`` after the current one, i.e. at a control boundary. A lockstep vehicle then wakes the caller at
        the same boundary whatever the machine's load or how the datagrams were batched (on any message's clock,
        a stream message mid-period ends it, and the state the caller then reads is the boundary before it or
        after it, depending on which datagrams were read together). Before any state, on any message's clock."""
        wall = 3.0 * seconds + 5.0
        if self.state.time_boot_ms < 0:
            await self.wait_until(lambda: False, seconds, wall)
            return
        target = self.state.time_boot_ms + int(round(seconds * 1000))
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((lambda s: s.time_boot_ms >= target, target, fut))
        try:
            async with asyncio.timeout(wall):
                await fut
        except TimeoutError:
            pass
        self.flight.raise_if_aborted()

    def _check_msg_waiters(self) -> None:
        vms = self.link.vehicle.vehicle_ms
        keep = []
        for entry in self._msg_waiters:
            pred, deadline_ms, fut, span_ms = entry
            if fut.done():
                continue
            if deadline_ms is None and vms >= 0:  # the vehicle's clock became known only now
                deadline_ms = entry[1] = vms + span_ms
            if pred():
                fut.set_result(True)
            elif deadline_ms is not None and vms >= deadline_ms:
                fut.set_result(False)
            else:
                keep.append(entry)
        self._msg_waiters[:] = keep

    def log_new_texts(self) -> None:
        v = self.link.vehicle
        new = v.text_count - self._texts_logged
        if new > 0:
            for _, txt in list(v.texts)[-min(new, len(v.texts)):]:
                if txt.text != self._last_text_logged:  # a refusal repeated at every retry is said once
                    self.flight.event(f"vehicle: {txt.text}")
                    self._last_text_logged = txt.text
            self._texts_logged = v.text_count

    def _on_timesync_request(self, ts1: int) -> None:
        """Answer now, or (a boundary state is waiting for the control task) right after its setpoint."""
        if self.boundary.is_set():
            self._timesync_pending.append(ts1)
            return
        if self.link.has_deferred():
            self.link.flush_deferred()  # this reply is the boundary's answer: commands go first
        self.link.send_timesync_reply(ts1)
        self.flight.keep_heartbeat(self.link.vehicle.vehicle_ms)  # our heartbeat also at 1 Hz of vehicle time

    def flush_timesync(self) -> None:
        """The TIMESYNC replies held for this boundary's answer: now, right after it."""
        pending, self._timesync_pending = self._timesync_pending, []
        for ts1 in pending:
            self.link.send_timesync_reply(ts1)

    async def run(self) -> None:
        link = self.link
        while True:
            m = await link.recv()
            while m is not None:
                try:
                    self.dispatch(m)
                    if self._msg_waiters:
                        self._check_msg_waiters()
                except Exception as exc:  # noqa: BLE001 - bad traffic is dropped and counted, never a crash
                    if self.flight.count("dispatch_errors") == 0:
                        self.flight.event(f"dropped a {m._type} the agent could not use: {exc!r}")
                m = link.recv_nowait()
            if link.closed_by_peer:
                self.flight.abort(Outcome.STALE_STATE, "the vehicle closed the connection")
                return

    def dispatch(self, m) -> None:
        """One message from the vehicle (the state, its mode, the input's echo, texts, TIMESYNC)."""
        t = m._type
        if t == "LOCAL_POSITION_NED":
            tb = m.time_boot_ms
            if self._odometry_seen:  # telemetry only (for the violation count); the state comes from ODOMETRY
                if not self.report.lpn or tb > self.report.lpn[-1][0]:
                    self.report.lpn.append((tb, m.x, m.y, m.z, m.vx, m.vy, m.vz))
                return
            if self.on_state(tb, np.array((m.x, m.y, m.z)), np.array((m.vx, m.vy, m.vz)), m._rx_ns):
                self.report.lpn.append((tb, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif t == "ODOMETRY" and self.odometry:
            self._odometry_seen = True  # until the first ODOMETRY, LOCAL_POSITION_NED stands in
            if m.frame_id != mavlink.MAV_FRAME_LOCAL_NED:
                self.flight.count("odometry_frame_unsupported")
                return
            vel = np.array((m.vx, m.vy, m.vz))
            if m.child_frame_id in (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_NED):
                vel = body_frd_to_ned(m.q, vel)
            elif m.child_frame_id != mavlink.MAV_FRAME_LOCAL_NED:
                return
            self.on_state(int(m.time_usec // 1000), np.array((m.x, m.y, m.z)), vel, m._rx_ns)
        elif t == "HEARTBEAT":
            v, flight = self.link.vehicle, self.flight
            if m._header.srcComponent == 1 and flight.phase in COMMANDING_PHASES and not flight.releasing:
                if v.is_offboard():
                    self.offboard_seen = True
                elif self.offboard_seen:
                    flight.abort(Outcome.LEFT_OFFBOARD, f"the vehicle left offboard control (now {v.mode}): "
                               "not fighting it; MPC stopped, no more setpoints")
        elif t == "POSITION_TARGET_LOCAL_NED":
            self.report.targets.append((m.time_boot_ms, m.afx, m.afy, m.afz, m.type_mask))
        elif t == "GLOBAL_POSITION_INT":
            self.home_amsl_m = (m.alt - m.relative_alt) / 1000.0
        elif t == "STATUSTEXT":
            self.log_new_texts()  # complete texts only (the link reassembles the chunks)
        elif t == "TIMESYNC":
            if m.tc1 == 0:
                self._on_timesync_request(m.ts1)

    def on_state(self, tb: int, pos, vel, rx_ns: int) -> bool:
        """A state estimate stamped with vehicle time tb (ms): keep it only if it is the newest."""
        st = self.state
        if tb <= st.time_boot_ms and st.time_boot_ms - tb < 10_000:
            self.stale_drops += 1  # duplicate or older: keep only the newest
            return False
        if tb < st.time_boot_ms:  # the vehicle rebooted: its clock restarted
            self._next_boundary_ms = 0
        if self._first_state_ms is None or tb < st.time_boot_ms:
            self._first_state_ms = tb
        st.time_boot_ms = tb
        st.pos = pos
        st.vel = vel
        st.wall_s = time.monotonic()
        st.rx_ns = rx_ns
        if tb >= self._next_boundary_ms:
            self.boundary.set()
        if self._waiters:
            self._check_waiters()
        return True

    def _check_waiters(self) -> None:
        st = self.state
        keep = []
        for pred, deadline_ms, fut in self._waiters:
            if fut.done():
                continue
            if pred(st):
                fut.set_result(True)
            elif st.time_boot_ms >= deadline_ms:
                fut.set_result(False)
            else:
                keep.append((pred, deadline_ms, fut))
        self._waiters = keep

    async def wait_state(self, pred, timeout_vehicle_s: float, what: str, wall_timeout_s: float | None = None) -> bool:
        """Wait (no polling) until ``pred(state)`` holds, checked on every new state; False after
        ``timeout_vehicle_s`` of vehicle time (or the wall timeout, a backstop when the vehicle is silent)."""
        if self.state.time_boot_ms >= 0 and pred(self.state):
            return True
        fut = asyncio.get_running_loop().create_future()
        start = max(self.state.time_boot_ms, 0)
        self._waiters.append((pred, start + int(timeout_vehicle_s * 1000), fut))
        wall = wall_timeout_s if wall_timeout_s is not None else 3.0 * timeout_vehicle_s + 10.0
        try:
            # asyncio.timeout, not wait_for: Python 3.11's wait_for loses a cancellation that arrives as the
            # future completes (the mission would fly on after Ctrl-C)
            async with asyncio.timeout(wall):
                ok = await fut
        except TimeoutError:
            raise LinkError(f"{what}: no progress in {wall:g} s of wall time") from None
        self.flight.raise_if_aborted()
        return ok

    async def wait_vehicle_time(self, seconds: float) -> None:
        target = self.state.time_boot_ms + int(seconds * 1000)
        await self.wait_state(lambda s: s.time_boot_ms >= target, seconds + 1.0, f"waiting {seconds:g} s")

