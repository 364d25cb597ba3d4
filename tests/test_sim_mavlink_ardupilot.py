"""The ArduPilot-copter flavour (`--autopilot ardupilot`) seen by a real pymavlink client (UDP and TCP)."""

from __future__ import annotations

import socket
import time

import pytest
from conftest import free_port
from pymavlink import mavutil
from test_sim_mavlink_support import Client, SimProcess

MAV_RESULT_ACCEPTED, MAV_RESULT_FAILED = 0, 4
GUIDED, LOITER, LAND, STABILIZE, BRAKE = 4, 5, 9, 0, 17


def _set_mode(c: Client, mode: int):
    c.mav.set_mode_send(1, 1, mode)  # SET_MODE message, as pymavlink's set_mode_apm does it
    return c.recv("COMMAND_ACK", cond=lambda a: a.command == 11)


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_ardupilot_guided_takeoff_acceleration_and_guided_timeout():
    with SimProcess("--autopilot", "ardupilot", "--speedup", "4", "--quiet") as sim:
        c = Client(sim.remote_port)
        hb = c.heartbeat()
        assert hb.autopilot == 3 and hb.type == 2 and hb.custom_mode == STABILIZE  # ARDUPILOTMEGA copter
        # streams only on request
        assert c.recv("LOCAL_POSITION_NED", 1.0) is None
        c.mav.request_data_stream_send(1, 1, 6, 10, 1)  # MAV_DATA_STREAM_POSITION at 10 Hz
        s = [c.recv("LOCAL_POSITION_NED", 5).time_boot_ms for _ in range(4)]
        assert min(b - a for a, b in zip(s, s[1:], strict=False)) == 100
        assert c.command(511, 31, 50_000).result == MAV_RESULT_ACCEPTED  # ATTITUDE_QUATERNION via SET_MESSAGE_INTERVAL
        assert c.recv("ATTITUDE_QUATERNION", 5) is not None
        # parameters: C-cast encoding (an int is sent as its float value)
        c.mav.param_request_read_send(1, 1, b"SYSID_THISMAV", -1)
        p = c.recv("PARAM_VALUE", cond=lambda m: m.param_id == "SYSID_THISMAV")
        assert p.param_value == 1.0 and p.param_type == 4  # INT16
        c.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
        assert c.recv("PARAM_VALUE", cond=lambda m: m.param_id == "GUID_TIMEOUT").param_value == pytest.approx(3.0)

        assert c.command(400, 1).result == MAV_RESULT_ACCEPTED  # arm in STABILIZE
        assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0).result == MAV_RESULT_FAILED  # takeoff needs GUIDED
        assert _set_mode(c, GUIDED).result == MAV_RESULT_ACCEPTED
        assert c.wait_mode(GUIDED) is not None
        assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0).result == MAV_RESULT_ACCEPTED  # 3 m above home
        p = c.recv("LOCAL_POSITION_NED", 30, cond=lambda m: m.z < -2.9 and abs(m.vz) < 0.2)
        assert p is not None
        assert c.wait_text("Takeoff complete") is not None
        # acceleration setpoints in GUIDED
        end = time.monotonic() + 0.6
        while time.monotonic() < end:
            c.accel(0.0, 1.5, 0.0)
            time.sleep(0.05)
        p = c.position()
        assert p.vy > 0.5
        # no setpoint for GUID_TIMEOUT (3 s): the vehicle stops, still in GUIDED
        stopped = c.recv("LOCAL_POSITION_NED", 20, cond=lambda m: abs(m.vy) < 0.05 and abs(m.vx) < 0.05)
        assert stopped is not None
        assert c.wait_text("timeout") is not None
        assert c.heartbeat().custom_mode == GUIDED
        # LAND disarms on touchdown
        assert _set_mode(c, LAND).result == MAV_RESULT_ACCEPTED
        assert c.recv("HEARTBEAT", 40, cond=lambda h: not h.base_mode & 128) is not None
        assert c.position().z == pytest.approx(0.0, abs=0.05)
        assert _set_mode(c, 99).result == 3  # no such copter mode: unsupported
        c.close()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_ardupilot_tcp_endpoint_speaks_mavlink():
    tcp = free_port(socket.SOCK_STREAM)
    with SimProcess("--autopilot", "ardupilot", "--tcp", f"127.0.0.1:{tcp}", "--speedup", "4", "--quiet") as sim:
        assert f"tcp listen 127.0.0.1:{tcp}" in sim.ready
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255, source_component=190)
        try:
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
            assert hb is not None and hb.autopilot == 3 and hb.get_srcSystem() == 1
            conn.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack is not None and ack.result == MAV_RESULT_ACCEPTED
            av = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=10)
            assert av.capabilities & 0x20000  # PARAM_ENCODE_C_CAST
        finally:
            conn.close()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_ardupilot_lockstep_over_tcp():
    """A controller on the TCP endpoint gets the boundary states and its setpoints advance the clock."""
    tcp = free_port(socket.SOCK_STREAM)
    args = ("--autopilot", "ardupilot", "--tcp", f"127.0.0.1:{tcp}", "--lockstep", "--lockstep-wait-start",
            "--lockstep-timeout", "5", "--start-ned", "0,0,-2")
    with SimProcess(*args) as sim:
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255, source_component=190)
        try:
            seen = []
            while len(seen) < 30:
                m = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10)
                assert m is not None
                if m.time_boot_ms % 100 or (seen and m.time_boot_ms <= seen[-1]):
                    continue
                seen.append(m.time_boot_ms)
                conn.mav.set_position_target_local_ned_send(m.time_boot_ms, 1, 1, 1, 0x0C3F, 0, 0, 0, 0, 0, 0,
                                                            0, 0, 0, 0, 0)
            assert seen == list(range(0, 3000, 100))
        finally:
            conn.close()
        assert sim.stop() == 0
        assert "misses 0" in sim.stderr()
