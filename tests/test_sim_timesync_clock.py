"""The free-running vehicle answers a TIMESYNC request with its clock at the moment it handles it (tc1), as PX4
and ArduPilot do, not with the time of its last loop event: the loop handles packets while it waits for its next
event (up to a 100 Hz tick or more later), and a tc1 from the last event put the client's clock map several
milliseconds behind the vehicle (the measured age of every state then read 0).

The vehicle runs in this process (its own loop, `step_once`, paced in real time); the requests come from a real
UDP socket on 127.0.0.1 in pymavlink's wire format, each sent 4-6 ms after a tick of the grid, while the loop
waits."""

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


def test_timesync_reply_stamps_the_clock_when_handled_not_the_last_event():
    listen, remote = free_port(), free_port()
    cfg = SimConfig(udp_listen=("127.0.0.1", listen), udp_remote=("127.0.0.1", remote), gcs_listen=("", 0),
                    startup="instant", quiet=True).resolved()
    v = Vehicle(cfg, out=io.StringIO())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", remote))
    sock.settimeout(0.01)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sent: dict[int, int] = {}  # ts1 -> the vehicle's paced clock (us) when sent

    def sender() -> None:
        for k in range(10):
            while True:  # 4-6 ms past a tick of the 100 Hz grid: the loop is waiting for its next event
                t = v.clock.paced_target_us()
                if t >= 100_000 + k * 30_000 and 4_000 <= t % TICK_US <= 6_000:
                    break
                time.sleep(0.0002)
            ts1 = k + 1
            sent[ts1] = v.clock.paced_target_us()
            sock.sendto(mav.timesync_encode(0, ts1).pack(mav), ("127.0.0.1", listen))
    run_vehicle_while(v, sender, 450_000)
    parser = mavlink.MAVLink(None)
    replies: dict[int, int] = {}
    try:
        while True:
            data = sock.recv(65535)
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "TIMESYNC" and m.tc1 != 0:
                    replies[m.ts1] = m.tc1 // 1000
    except TimeoutError:
        pass
    finally:
        sock.close()
    assert sorted(replies) == sorted(sent), (replies, sent)
    # tc1 is not before the vehicle's clock when the request left (the former reply, the last event's time, was
    # 4-6 ms before it); after it by the handling's time (a few ms, more on a loaded machine: only bounded here)
    late = {ts1: replies[ts1] - sent[ts1] for ts1 in sent}
    assert all(0 <= d <= 50_000 for d in late.values()), late
