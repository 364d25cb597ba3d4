"""The simulator as a PX4 SITL vehicle, seen by a real pymavlink client over UDP on 127.0.0.1.

Every test runs `python -m sim` as a subprocess on free ports (faster than real time where the test does not
care). Rates are checked on the sim-time stamps (time_boot_ms), never on the wall clock.
"""

from __future__ import annotations

import math
import struct
import time
from typing import Any

import pytest
from test_sim_mavlink_support import HOLD, LAND, NAN, OFFBOARD, TAKEOFF, Client, SimProcess, px4_mode

MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED = 0, 2, 3


@pytest.fixture(scope="module")
def idle_sim():
    """One PX4 vehicle on the ground for the read-only protocol checks."""
    with SimProcess("--speedup", "4", "--quiet") as sim:
        client = Client(sim.remote_port)
        assert client.heartbeat() is not None
        yield sim, client
        client.close()


def _stamps(client: Client, mtype: str, n: int) -> list[int]:
    client.drain()
    out: list[int] = []
    while len(out) < n:
        m = client.recv(mtype, 10)
        assert m is not None, f"no {mtype}"
        out.append(m.time_boot_ms if hasattr(m, "time_boot_ms") else m.time_usec // 1000)
    return out


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_heartbeat_identifies_a_px4_quadrotor_in_hold(idle_sim):
    sim, c = idle_sim
    hb = c.heartbeat()
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.autopilot == 12 and hb.type == 2  # MAV_AUTOPILOT_PX4, MAV_TYPE_QUADROTOR
    assert hb.base_mode & 1 and not hb.base_mode & 128  # custom mode enabled, disarmed
    assert hb.custom_mode == HOLD and (hb.custom_mode >> 16) & 0xFF == 4 and hb.custom_mode >> 24 == 3
    assert hb.system_status == 3  # STANDBY
    assert hb.get_header().mlen if hasattr(hb.get_header(), "mlen") else True
    assert c.conn.WIRE_PROTOCOL_VERSION == "2.0"
    es = c.recv("EXTENDED_SYS_STATE")
    assert es.landed_state == 1  # ON_GROUND


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_streams_at_px4_rates_aligned_to_their_interval(idle_sim):
    sim, c = idle_sim
    for mtype, interval in (("LOCAL_POSITION_NED", 20), ("ATTITUDE_QUATERNION", 20), ("GLOBAL_POSITION_INT", 20)):
        s = _stamps(c, mtype, 6)
        d = [b - a for a, b in zip(s, s[1:], strict=False)]
        assert min(d) == interval and all(x % interval == 0 for x in d), (mtype, s)  # (a UDP drop skips one)
        assert all(t % interval == 0 for t in s), (mtype, s)
    odo = _stamps(c, "ODOMETRY", 5)
    assert min(b - a for a, b in zip(odo, odo[1:], strict=False)) in (33, 34), odo
    hb_boot = [c.recv("SYS_STATUS") for _ in range(2)]
    assert all(m is not None for m in hb_boot)
    for mtype in ("ATTITUDE", "BATTERY_STATUS", "SYS_STATUS", "HOME_POSITION", "EXTENDED_SYS_STATE"):
        assert c.recv(mtype, 10) is not None, mtype
    gp = c.recv("GLOBAL_POSITION_INT")
    assert abs(gp.lat - 473977420) < 5 and abs(gp.lon - 85455940) < 5 and abs(gp.alt - 488000) < 5
    odo = c.recv("ODOMETRY")
    assert odo.frame_id == 1 and odo.child_frame_id == 12
    q = c.recv("ATTITUDE_QUATERNION")
    assert abs(q.q1 ** 2 + q.q2 ** 2 + q.q3 ** 2 + q.q4 ** 2 - 1) < 1e-5


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_set_message_interval_changes_and_stops_a_stream(idle_sim):
    sim, c = idle_sim
    ack = c.command(511, 32, 100_000)  # LOCAL_POSITION_NED every 100 ms
    assert ack.result == MAV_RESULT_ACCEPTED
    c.recv("LOCAL_POSITION_NED")
    s = _stamps(c, "LOCAL_POSITION_NED", 4)
    assert min(b - a for a, b in zip(s, s[1:], strict=False)) == 100 and all(t % 100 == 0 for t in s), s
    ack = c.command(510, 32)  # GET_MESSAGE_INTERVAL
    assert ack.result == MAV_RESULT_ACCEPTED
    mi = c.recv("MESSAGE_INTERVAL")
    assert mi.message_id == 32 and mi.interval_us == 100_000
    assert c.command(511, 32, -1).result == MAV_RESULT_ACCEPTED  # off
    c.recv("HEARTBEAT")
    c.recv("HEARTBEAT")
    assert c.recv("LOCAL_POSITION_NED", 1.0) is None
    assert c.command(511, 32, 0).result == MAV_RESULT_ACCEPTED  # back to the default 50 Hz
    s = _stamps(c, "LOCAL_POSITION_NED", 4)
    assert min(b - a for a, b in zip(s, s[1:], strict=False)) == 20, s
    assert c.command(511, 9999, 1000).result == MAV_RESULT_UNSUPPORTED


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_request_message_timesync_and_unsupported_commands(idle_sim):
    sim, c = idle_sim
    assert c.command(512, 148).result == MAV_RESULT_ACCEPTED  # REQUEST_MESSAGE AUTOPILOT_VERSION
    av = c.recv("AUTOPILOT_VERSION")
    assert av.capabilities & 0x10 and not av.capabilities & 0x20000  # PARAM_ENCODE_BYTEWISE, not C_CAST (PX4)
    assert av.capabilities & 0x2000  # MAVLINK2
    assert c.command(512, 242).result == MAV_RESULT_ACCEPTED  # HOME_POSITION
    assert c.recv("HOME_POSITION").altitude == 488000
    assert c.command(520, 1).result == MAV_RESULT_ACCEPTED  # REQUEST_AUTOPILOT_CAPABILITIES
    assert c.recv("AUTOPILOT_VERSION") is not None
    assert c.command(512, 395).result == MAV_RESULT_UNSUPPORTED  # COMPONENT_INFORMATION: not here
    assert c.command(31000).result == MAV_RESULT_UNSUPPORTED  # a command nobody implements
    c.mav.timesync_send(0, 123456789)
    ts = c.recv("TIMESYNC", cond=lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 > 0
    # a command for another component (a camera) is not ours to acknowledge
    c.mav.command_long_send(1, 100, 512, 0, 148, 0, 0, 0, 0, 0, 0)
    assert c.recv("COMMAND_ACK", 1.0) is None


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_parameter_protocol(idle_sim):
    sim, c = idle_sim
    c.mav.param_request_list_send(1, 1)
    values = {}
    while True:
        m = c.recv("PARAM_VALUE", 2.0)
        if m is None:
            break
        values[m.param_id] = m
        if len(values) == m.param_count:
            break
    assert "COM_OF_LOSS_T" in values and len(values) == values["COM_OF_LOSS_T"].param_count
    loss = values["COM_OF_LOSS_T"]
    assert loss.param_type == 9 and loss.param_value == pytest.approx(1.0)  # REAL32, PX4 default 1 s
    sysid = values["MAV_SYS_ID"]
    assert sysid.param_type == 6  # INT32, bytewise (PX4)
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1
    c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.8, 9)
    m = c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "COM_OF_LOSS_T")
    assert m.param_value == pytest.approx(0.8)
    c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    assert c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "COM_OF_LOSS_T").param_value == pytest.approx(0.8)
    c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1e9, 9)  # out of range: rejected, current value echoed
    m = c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "COM_OF_LOSS_T")
    assert m.param_value == pytest.approx(0.8)
    c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 1.0, 9)
    c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "COM_OF_LOSS_T")


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_garbage_and_bad_messages_do_not_stop_the_vehicle(idle_sim):
    sim, c = idle_sim
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for junk in (b"", b"\xfd" * 300, b"\xfe\x09" + bytes(range(20)), bytes(2000)):
            s.sendto(junk, ("127.0.0.1", sim.listen_port))
    c.mav.command_long_send(1, 1, 176, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN)  # set mode with NaNs
    assert c.recv("COMMAND_ACK", cond=lambda a: a.command == 176) is not None
    c.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, 9)
    c.mav.param_request_read_send(1, 1, b"", 999)
    assert c.heartbeat() is not None and sim.proc.poll() is None
    assert c.command(512, 148).result == MAV_RESULT_ACCEPTED


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_arm_takeoff_hold_land_disarm():
    with SimProcess("--speedup", "6", "--quiet") as sim:
        c = Client(sim.remote_port)
        c.heartbeat()
        assert c.command(22, NAN, 0, 0, NAN, NAN, NAN, NAN).result == MAV_RESULT_DENIED  # takeoff disarmed
        assert c.command(400, 1).result == MAV_RESULT_ACCEPTED
        assert c.recv("HEARTBEAT", cond=lambda h: h.base_mode & 128) is not None
        assert c.command(22, NAN, 0, 0, NAN, NAN, NAN, NAN).result == MAV_RESULT_ACCEPTED
        assert c.wait_mode(TAKEOFF) is not None
        es = c.recv("EXTENDED_SYS_STATE", cond=lambda m: m.landed_state == 3)  # TAKEOFF
        assert es is not None
        assert c.wait_mode(HOLD, 20) is not None
        p = c.position()
        assert p.z == pytest.approx(-2.5, abs=0.2)  # MIS_TAKEOFF_ALT
        assert c.recv("EXTENDED_SYS_STATE", cond=lambda m: m.landed_state == 2) is not None  # IN_AIR
        gp = c.recv("GLOBAL_POSITION_INT")
        assert gp.relative_alt == pytest.approx(2500, abs=200)
        assert c.command(400, 0).result == MAV_RESULT_DENIED  # disarm in the air
        assert c.wait_text("Disarming denied")
        assert c.command(400, 1).result == MAV_RESULT_ACCEPTED  # arming when armed: fine
        assert c.command(21).result == MAV_RESULT_ACCEPTED
        assert c.wait_mode(LAND) is not None
        assert c.recv("EXTENDED_SYS_STATE", cond=lambda m: m.landed_state == 4) is not None  # LANDING
        hb = c.recv("HEARTBEAT", 30, cond=lambda h: not h.base_mode & 128)  # auto-disarm after landing
        assert hb is not None
        assert c.position().z == pytest.approx(0.0, abs=0.05)
        assert c.wait_text("Landing detected")
        assert c.command(400, 1).result == MAV_RESULT_DENIED  # Land mode is not armable
        assert c.set_mode_px4(4, 3).result == MAV_RESULT_ACCEPTED
        assert c.command(400, 1).result == MAV_RESULT_ACCEPTED
        assert c.command(400, 0).result == MAV_RESULT_ACCEPTED  # on the ground: disarm is fine
        c.close()


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_offboard_rules_acceleration_and_failsafe():
    with SimProcess("--speedup", "4", "--start-ned", "0,0,-3", "--quiet") as sim:
        c = Client(sim.remote_port)
        hb = c.heartbeat()
        assert hb.custom_mode == HOLD and hb.base_mode & 128  # started in the air: armed, Hold
        # no setpoint yet: the switch is denied and said
        assert c.set_mode_px4(6).result == MAV_RESULT_DENIED
        assert c.wait_text("Offboard") is not None
        # rejected setpoints do not count: NaN, FORCE bit, wrong target, wrong frame
        c.accel(NAN, 0, 0)
        c.accel(0, 0, 0, type_mask=0x0C3F | 0x200)
        c.accel(0, 0, 0, target=(7, 1))
        c.accel(0, 0, 0, frame=6)
        assert c.wait_text("NaN") and c.wait_text("force") and c.wait_text("target") and c.wait_text("frame")
        assert c.set_mode_px4(6).result == MAV_RESULT_DENIED
        # one good setpoint and the switch is accepted at once (as MAVSDK does it)
        c.accel(1.0, 0, 0)
        assert c.set_mode_px4(6).result == MAV_RESULT_ACCEPTED
        p0 = c.position()
        seen_offboard = False
        end = time.monotonic() + 0.8
        while time.monotonic() < end:  # keep the setpoints coming (the sim runs 4x real time)
            c.accel(1.0, 0, 0)
            hb = c.recv("HEARTBEAT", 0.05)
            seen_offboard |= hb is not None and hb.custom_mode == OFFBOARD
        p1 = c.position()
        assert seen_offboard
        assert p1.vx > 0.3 and p1.x > p0.x + 0.1, (str(p0), str(p1), c.texts)  # moving north as commanded
        assert abs(p1.vy) < 0.2 and abs(p1.z + 3.0) < 0.3
        c.accel(1.0, 0, 0)
        tgt = c.recv("POSITION_TARGET_LOCAL_NED", 5)  # the vehicle echoes what it flies
        assert tgt.afx == pytest.approx(1.0) and tgt.afy == 0.0 and tgt.type_mask & 0x3F == 0x3F
        # stop sending: COM_OF_LOSS_T later the failsafe switches to Hold and says so
        assert c.wait_mode(HOLD, 10) is not None
        assert c.wait_text("Failsafe") is not None
        c.close()


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_velocity_and_position_setpoints_in_offboard():
    with SimProcess("--speedup", "8", "--start-ned", "0,0,-3", "--quiet") as sim:
        c = Client(sim.remote_port)
        c.heartbeat()
        vel_mask = 0x0C07 | 0x1C0  # ignore position, accel, yaw, yaw rate
        pos_mask = 0x0C38 | 0x1C0  # ignore velocity, accel, yaw, yaw rate

        def velocity(n, e, d):
            c.mav.set_position_target_local_ned_send(0, 1, 1, 1, vel_mask, 0, 0, 0, n, e, d, 0, 0, 0, 0, 0)

        def position(n, e, d):
            c.mav.set_position_target_local_ned_send(0, 1, 1, 1, pos_mask, n, e, d, 0, 0, 0, 0, 0, 0, 0, 0)

        velocity(0, 1.0, 0)
        assert c.set_mode_px4(6).result == MAV_RESULT_ACCEPTED
        end = time.monotonic() + 0.8
        while time.monotonic() < end:
            velocity(0, 1.0, 0)
            time.sleep(0.05)
        p = c.position()
        assert p.vy == pytest.approx(1.0, abs=0.3) and abs(p.vx) < 0.2
        end = time.monotonic() + 1.6
        while time.monotonic() < end:
            position(2.0, 0.0, -4.0)
            time.sleep(0.05)
        p = c.position()
        assert p.x == pytest.approx(2.0, abs=0.5) and p.z == pytest.approx(-4.0, abs=0.5)
        c.close()


def _lockstep_run(seed: int, n_answers: int, jitter_s: float = 0.0) -> list[tuple]:
    """Fly a lockstep run from t = 0 answering every boundary state, with mode commands sent right after some
    answers (and, with jitter, random wall-clock delays everywhere); return the boundary states seen."""
    import random

    rnd = random.Random(seed + 1000)
    args = ("--lockstep", "--lockstep-wait-start", "--lockstep-timeout", "5", "--start-ned", "0,0,-2",
            "--seed", str(seed),
            "--random-accel", "0.3", "--quiet")
    with SimProcess(*args) as sim:
        c = Client(sim.remote_port)
        states: list[Any] = []
        while len(states) < n_answers:
            m = c.recv("LOCAL_POSITION_NED", 10, cond=lambda p: p.time_boot_ms % 100 == 0
                       and (not states or p.time_boot_ms > states[-1][0]))
            assert m is not None
            states.append((m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz))
            if jitter_s:
                time.sleep(rnd.uniform(0, jitter_s))
            a = 0.5 * math.sin(m.time_boot_ms / 700.0)
            c.accel(a, -a, 0.0, time_boot_ms=m.time_boot_ms)
            if jitter_s:
                time.sleep(rnd.uniform(0, jitter_s))
            if len(states) in (3, 25):
                c.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)  # OFFBOARD
            if len(states) == 18:
                c.mav.command_long_send(1, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)  # HOLD
        assert sim.stop() == 0
        assert "misses 0" in sim.stderr()
        c.close()
    return states


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_lockstep_is_reproducible_from_a_seed():
    a = _lockstep_run(7, 40)
    b = _lockstep_run(7, 40, jitter_s=0.004)  # different wall-clock timing, same messages in the same order
    c = _lockstep_run(8, 40)
    # every boundary from t = 0 on, none skipped, and both runs see the same states bit for bit
    assert [s[0] for s in a] == list(range(0, 4000, 100))
    assert a == b
    assert max(abs(s[1]) for s in a) > 0.05  # the vehicle really moved
    assert a != c  # another seed, another random disturbance sequence


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_lockstep_holds_then_times_out_and_runs_on():
    with SimProcess("--lockstep", "--lockstep-timeout", "0.3", "--start-ned", "0,0,-2") as sim:
        c = Client(sim.remote_port)
        m = c.recv("LOCAL_POSITION_NED", 10, cond=lambda p: p.time_boot_ms % 100 == 0)
        c.accel(0, 0, 0, time_boot_ms=m.time_boot_ms)  # engages lockstep
        nxt = c.recv("LOCAL_POSITION_NED", 10,
                     cond=lambda p: p.time_boot_ms % 100 == 0 and p.time_boot_ms > m.time_boot_ms)
        assert nxt.time_boot_ms == m.time_boot_ms + 100
        # no answer for that boundary: the clock holds (no newer state) ...
        assert c.recv("LOCAL_POSITION_NED", 0.15, cond=lambda p: p.time_boot_ms > nxt.time_boot_ms) is None
        # ... until the timeout, then it runs on in real time
        later = c.recv("LOCAL_POSITION_NED", 5, cond=lambda p: p.time_boot_ms >= nxt.time_boot_ms + 500)
        assert later is not None
        assert sim.stop() == 0
        assert "misses 1" in sim.stderr()
        c.close()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_gcs_link_and_instance_offsets_system_id():
    with SimProcess("--instance", "3", "--speedup", "2", "--quiet", gcs=True) as sim:
        assert "sysid 4" in sim.ready
        c = Client(sim.remote_port, system_id=4)
        g = Client(sim.gcs_remote_port, system_id=4)
        hb, ghb = c.heartbeat(), g.heartbeat()
        assert hb.get_srcSystem() == 4 and ghb.get_srcSystem() == 4
        assert g.command(512, 148).result == MAV_RESULT_ACCEPTED  # the GCS link answers too
        assert c.command(400, 1, target=(1, 1), timeout=1.0) is None  # addressed to system 1: not us, no ack
        assert c.command(400, 1).result == MAV_RESULT_ACCEPTED
        assert g.recv("HEARTBEAT", cond=lambda h: h.base_mode & 128) is not None  # state shared by both links
        assert g.wait_text("Armed") is not None  # STATUSTEXT goes to every link
        c.close()
        g.close()


def test_px4_mode_encoding_helper():
    assert px4_mode(4, 3) == 0x03040000 and px4_mode(6) == 0x00060000


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_frames_carry_consecutive_sequence_numbers(idle_sim):
    sim, c = idle_sim
    c.drain()
    seqs = []
    while len(seqs) < 40:
        m = c.recv(None, 5)
        assert m is not None
        seqs.append(m.get_seq())
    steps = [(b - a) % 256 for a, b in zip(seqs, seqs[1:], strict=False)]
    assert steps.count(1) >= len(steps) - 2, seqs  # (a UDP drop may skip one)


def test_fast_framing_is_byte_identical_to_pymavlink():
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from sim.wire.mavlink_io import MAVLink, pack_v2

    a, b = MAVLink(None, 1, 1), MAVLink(None, 1, 1)
    msgs = [a.local_position_ned_encode(100, 1.5, 2, 3, 4, 5, 6), a.heartbeat_encode(2, 12, 157, 50593792, 4, 3),
            a.odometry_encode(123456, 1, 12, 1, 2, 3, [1, 0, 0, 0], 0.1, 0.2, 0.3, 0, 0, 0, [math.nan] + [0] * 20,
                              [math.nan] + [0] * 20, 0, 8, 100),
            a.statustext_encode(6, b"hello"), a.command_ack_encode(400, 0, 0, 0, 255, 190),
            a.param_value_encode(b"COM_OF_LOSS_T", 1.0, 9, 22, 0), a.timesync_encode(0, 0),
            a.attitude_quaternion_encode(20, 1, 0, 0, 0, 0, 0, 0, (0, 0, 0, 0))]
    for seq, m in enumerate(msgs, start=250):
        a.seq = b.seq = seq % 256
        assert pack_v2(m, a) == m.pack(b), m.get_type()


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_reposition_then_return_to_launch_lands_at_home():
    with SimProcess("--speedup", "8", "--start-ned", "0,0,-3", "--quiet") as sim:
        c = Client(sim.remote_port)
        c.heartbeat()
        c.mav.param_set_send(1, 1, b"RTL_RETURN_ALT", 4.0, 9)
        assert c.recv("PARAM_VALUE", cond=lambda p: p.param_id == "RTL_RETURN_ALT").param_value == pytest.approx(4.0)
        lat = 47.397742 + math.degrees(4.0 / 6378137.0)  # 4 m north of home
        c.mav.command_int_send(1, 1, 6, 192, 0, 0, -1, 1, 0, NAN,
                               int(round(lat * 1e7)), int(round(8.545594 * 1e7)), 3.0)
        ack = c.recv("COMMAND_ACK", cond=lambda a: a.command == 192)
        assert ack.result == MAV_RESULT_ACCEPTED
        there = c.recv("LOCAL_POSITION_NED", 30, cond=lambda p: abs(p.x - 4.0) < 0.2 and abs(p.vx) < 0.1)
        assert there is not None and abs(there.z + 3.0) < 0.3
        assert c.command(20).result == MAV_RESULT_ACCEPTED  # MAV_CMD_NAV_RETURN_TO_LAUNCH
        assert c.wait_mode(px4_mode(4, 5)) is not None
        climbed = c.recv("LOCAL_POSITION_NED", 30, cond=lambda p: p.z < -3.8)
        assert climbed is not None
        hb = c.recv("HEARTBEAT", 60, cond=lambda h: not h.base_mode & 128)  # landed at home and disarmed
        assert hb is not None
        p = c.position()
        assert abs(p.x) < 0.3 and abs(p.y) < 0.3 and abs(p.z) < 0.05
        c.close()
