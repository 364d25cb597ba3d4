"""The free-running vehicle's autopilot tick at a setpoint's arrival: a new setpoint on the offboard link is acted
on when it arrives (the autopilot ticks then, off its 100 Hz grid), as PX4's and ArduPilot's position controllers
run on new data; a re-send (the same stamp and values) between control periods ticks nothing, a new step with
the same values does.

The vehicle runs in this process (its own loop, `step_once`, paced in real time); the setpoints come from a real
UDP socket on 127.0.0.1 in pymavlink's wire format."""

from __future__ import annotations

import io
import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

from conftest import free_port, run_vehicle_while  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sim.clock.grid import TICK_US  # noqa: E402
from sim.vehicle.config import SimConfig  # noqa: E402
from sim.vehicle.vehicle import Vehicle  # noqa: E402

ACCEL_ONLY = 0x0C3F


def test_a_new_setpoint_ticks_at_arrival_and_a_resent_one_does_not():
    listen, remote = free_port(), free_port()
    cfg = SimConfig(udp_listen=("127.0.0.1", listen), udp_remote=("127.0.0.1", remote), gcs_listen=("", 0),
                    startup="instant", quiet=True).resolved()
    v = Vehicle(cfg, out=io.StringIO())
    ticks: list[int] = []
    update = v.autopilot.update

    def counted(t_us, dt_s):
        ticks.append(t_us)
        return update(t_us, dt_s)
    v.autopilot.update = counted
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", remote))
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def send(afz: float, stamp_ms: int) -> None:
        m = mav.set_position_target_local_ned_encode(stamp_ms, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                     ACCEL_ONLY, 0, 0, 0, 0, 0, 0, 0.0, 0.0, afz, 0, 0)
        sock.sendto(m.pack(mav), ("127.0.0.1", listen))

    # new; then re-sent twice and a new step with the same values, each sent mid-way between two ticks of the
    # grid (which the first setpoint's arrival tick shifts), from another thread while the vehicle waits
    handled: list[tuple[int, int]] = []  # the next tick's time before and after each setpoint was handled
    arrived = v.setpoint_arrived

    def recorded(key):
        before = v._next_tick_us
        arrived(key)
        handled.append((before, v._next_tick_us))
    v.setpoint_arrived = recorded

    def mid_grid(after_us: int, grid: int) -> None:
        """Wait until the paced clock is past after_us and 4-6 ms past a tick of the grid through `grid`."""
        while True:
            t = v.clock.paced_target_us()
            if t >= after_us and 4_000 <= (t - grid) % TICK_US <= 6_000:
                return
            time.sleep(0.0002)

    def sender() -> None:
        mid_grid(200_000, 0)
        send(-0.5, 200)
        mid_grid(240_000, 0)
        for afz, stamp in ((-0.5, 200), (-0.5, 200), (-0.5, 300)):  # re-sent twice; then a new step, same values
            mid_grid(v.clock.paced_target_us() + 15_000, ticks[-1])
            send(afz, stamp)
    try:
        run_vehicle_while(v, sender, 450_000)
    finally:
        sock.close()
    assert len(handled) == 4, handled
    for (before, after), new in zip(handled, (True, False, False, True), strict=True):
        if new:  # acted on at its arrival: the tick moved sooner than the grid's next one, and it ran
            assert after < before and after in ticks, (handled, ticks)
        else:  # nothing moved: the grid's next tick stays
            assert after == before, handled
    gaps = [b - a for a, b in zip(ticks[:-1], ticks[1:], strict=True)]
    assert sum(g < TICK_US for g in gaps) == 2 and all(0 < g <= TICK_US for g in gaps), gaps
