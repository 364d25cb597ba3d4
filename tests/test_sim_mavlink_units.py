"""In-process checks of the sim's MAVLink-side parts: parameter encoding, clock and lockstep bookkeeping,
stream alignment, PX4 mode words, the autopilot's setpoint rules (no sockets)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from sim.autopilot.autopilot import Autopilot
from sim.autopilot.modes import px4_custom_mode, px4_decode_custom_mode
from sim.autopilot.numbers import MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED
from sim.autopilot.param_table import INT32, REAL32, ParamTable
from sim.clock.lockstep import Lockstep
from sim.clock.pacing import Clock
from sim.physics.quadrotor import Quadrotor
from sim.wire.streams import Stream


def test_px4_custom_mode_word_round_trip():
    assert px4_custom_mode(4, 3) == 0x03040000  # AUTO_LOITER (Hold)
    assert px4_custom_mode(6) == 6 << 16  # OFFBOARD
    assert px4_decode_custom_mode(px4_custom_mode(4, 6)) == (4, 6)


@pytest.mark.parametrize("value", [0, 1, -1, 894281, 2**31 - 1, -(2**31)])
def test_px4_int_params_are_bytewise(value):
    t = ParamTable("px4")
    p = t.get("CBRK_SUPPLY_CHK")
    p.maximum, p.minimum = 2**31 - 1, -(2**31)
    wire = struct.unpack("<f", struct.pack("<i", value))[0]
    t.set("CBRK_SUPPLY_CHK", wire, INT32)
    assert p.value == value
    assert struct.unpack("<i", struct.pack("<f", t.encode(p)))[0] == value


def test_ardupilot_int_params_are_c_cast_and_ranges_hold():
    t = ParamTable("ardupilot", system_id=3)
    p = t.get("SYSID_THISMAV")
    assert t.encode(p) == 3.0
    t.set("LAND_SPEED", 70.0)
    assert t.si("land_speed_mps") == pytest.approx(0.7)  # cm/s on the wire, m/s inside
    with pytest.raises(ValueError):
        t.set("LAND_SPEED", 5.0)  # below its range
    with pytest.raises(KeyError):
        t.set("NO_SUCH", 1.0)
    assert t.get("GUID_TIMEOUT").type == REAL32


def test_clock_paces_at_the_speedup_and_rebases():
    now = [100.0]
    c = Clock(speedup=10.0, now=lambda: now[0])
    c.rebase()
    now[0] += 0.5
    assert c.paced_target_us() == 5_000_000
    assert c.wall_delay_until(6_000_000) == pytest.approx(0.1)
    c.advance_to(5_000_000)
    now[0] += 3.0  # a long stall
    c.rebase()
    assert c.paced_target_us() == 5_000_000
    with pytest.raises(ValueError):
        Clock(speedup=0)
    with pytest.raises(ValueError):
        c.advance_to(1)


def test_lockstep_engages_holds_answers_and_misses():
    ls = Lockstep(period_us=100_000, timeout_s=0.5)
    assert ls.next_boundary_us(0) == 100_000 and ls.next_boundary_us(100_000) == 200_000
    assert ls.at_boundary(0, wall=0.0) is False  # nothing answered ever: runs free
    ls.answer(0, wall=0.01)
    assert ls.engaged
    assert ls.at_boundary(100, wall=1.0) is True and ls.holding
    ls.answer(50, wall=1.1)  # an old setpoint does not release it
    assert ls.holding
    ls.answer(100, wall=1.2)
    assert not ls.holding
    assert ls.at_boundary(200, wall=2.0) is True
    ls.timed_out(wall=2.5)
    assert ls.misses == 1 and not ls.engaged and not ls.holding
    assert ls.at_boundary(300, wall=3.0) is False  # free-running until answers come back
    ls.answer(300, wall=3.01)
    assert ls.engaged


def test_lockstep_timesync_reply_waits_for_the_live_streams_setpoint():
    """A TIMESYNC reply answers at once while no setpoint stream is live (take-off, landing); while one is (the
    previous boundary was answered by a setpoint) it answers only after sync_grace_s without the setpoint: on a
    reordering or lossy link the reply can overtake its setpoint, and the vehicle must not fly the old one."""
    ls = Lockstep(period_us=100_000, timeout_s=10.0, sync_grace_s=0.25)
    assert ls.at_boundary(0, wall=0.0) is False
    ls.answer(0, wall=0.0, setpoint=False)  # a reply, no stream: engages
    assert ls.engaged
    assert ls.at_boundary(100, wall=1.0) is True
    ls.answer(100, wall=1.01, setpoint=False)  # no setpoint ever: the reply answers at once
    assert not ls.holding
    assert ls.at_boundary(200, wall=2.0) is True
    ls.answer(200, wall=2.01)  # the setpoint answers boundary 200: the stream is live from here
    assert not ls.holding
    assert ls.at_boundary(300, wall=3.0) is True
    ls.answer(300, wall=3.01, setpoint=False)  # the reply overtook the setpoint: not yet
    assert ls.holding and ls.grace_deadline() == pytest.approx(3.26)
    assert ls.resend_due and ls.resend_interval() == pytest.approx(ls.resend_s / 4)  # the state may be lost
    ls.sync_grace_passed(wall=3.2)
    assert ls.holding
    ls.answer(300, wall=3.22)  # the setpoint arrives within the grace: it answers
    assert not ls.holding and ls.grace_deadline() is None
    assert ls.at_boundary(400, wall=4.0) is True
    ls.answer(400, wall=4.01, setpoint=False)  # the stream ended (a landing): the reply answers after the grace
    ls.sync_grace_passed(wall=4.2)
    assert ls.holding
    ls.sync_grace_passed(wall=4.27)
    assert not ls.holding and ls.misses == 0
    assert ls.at_boundary(500, wall=5.0) is True
    ls.answer(500, wall=5.01, setpoint=False)  # no setpoint answered 400: at once again
    assert not ls.holding
    assert ls.at_boundary(600, wall=6.0) is True
    ls.answer(600, wall=6.01)
    assert ls.at_boundary(700, wall=7.0) is True
    ls.answer(700, wall=7.01, setpoint=False, offboard=False)  # the client switched the mode (a landing): at once
    assert not ls.holding and ls.released == {"setpoint": 3, "timesync": 3, "timesync_after_grace": 1}
    assert Lockstep(timeout_s=0.5).grace_s == 0.25 and Lockstep(timeout_s=10.0).grace_s == 0.5  # before a miss


def test_streams_fall_on_multiples_of_their_interval():
    s = Stream("LOCAL_POSITION_NED", 20_000, -1)
    times = []
    for _ in range(5):
        times.append(s.next_us)
        s.advance()
    assert times == [0, 20_000, 40_000, 60_000, 80_000]
    s.set_interval(100_000, 130_000)
    assert s.next_us == 200_000
    odo = Stream("ODOMETRY", 33_333, -1)
    got = []
    for _ in range(4):
        got.append(odo.next_us)
        odo.advance()
    assert got == [0, 34_000, 67_000, 100_000]  # on the 1 ms physics grid
    s.set_interval(-1, 0)
    assert s.next_us == math.inf


def _autopilot(start=(0.0, 0.0, -2.0)):
    q = Quadrotor(position_ned=start, hover=start[2] < 0)
    ap = Autopilot(q, ParamTable("px4"), "px4")
    q.armed = True
    ap.has_flown = True
    ap.hold_point = np.array(start)
    return q, ap


def test_setpoint_rules():
    q, ap = _autopilot()
    ok = ap.setpoint_local_ned(0, 1, 1, 1, 0x0C3F, (0, 0, 0), (0, 0, 0), (0.5, 0, 0), 0, 0)
    assert ok and ap.setpoint.accel_only == (0.5, 0.0, 0.0)
    assert not ap.setpoint_local_ned(0, 1, 1, 1, 0x0C3F, (0, 0, 0), (0, 0, 0), (math.nan, 0, 0), 0, 0)
    assert ap.setpoint_local_ned(0, 1, 1, 1, 0x0C3F, (math.nan,) * 3,
                                 (math.nan,) * 3, (0, 0, 0), math.nan, 0)  # NaN only in ignored fields
    assert not ap.setpoint_local_ned(0, 1, 1, 1, 0x0C3F | 0x200, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0)  # FORCE
    assert not ap.setpoint_local_ned(0, 2, 1, 1, 0x0C3F, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0)  # other system
    assert not ap.setpoint_local_ned(0, 1, 1, 1, 0x0FFF, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0)  # nothing set
    assert not ap.setpoint_local_ned(0, 1, 1, 7, 0x0C3F, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0)  # LOCAL_OFFSET_NED
    assert ap.counters.setpoints_rejected == 5
    texts = [e.text for e in ap.events]
    assert any("NaN" in t for t in texts) and any("force" in t for t in texts)


def test_offboard_switch_needs_fresh_setpoints_and_loss_goes_to_hold():
    q, ap = _autopilot()
    ap.update(0, 0.01)
    assert ap.set_mode(1, 6, 0)[0] == MAV_RESULT_DENIED
    ap.setpoint_local_ned(0, 1, 1, 1, 0x0C3F, (0, 0, 0), (0, 0, 0), (0.2, 0, 0), 0, 0)
    assert ap.set_mode(1, 6, 0)[0] == MAV_RESULT_ACCEPTED and ap.mode == "OFFBOARD"
    a, _ = ap.update(500_000, 0.01)
    assert a == [0.2, 0.0, 0.0]  # acceleration passed through as given
    ap.update(1_000_000, 0.01)
    assert ap.mode == "OFFBOARD"  # COM_OF_LOSS_T = 1.0 s: still fresh
    ap.update(1_010_000, 0.01)
    assert ap.mode == "HOLD" and ap.counters.failsafes == 1
    assert any("Failsafe" in e.text for e in ap.events)


def test_commands_results():
    q, ap = _autopilot((0.0, 0.0, 0.0))
    q.armed = False
    ap.has_flown = False
    assert ap.command(22, [math.nan] * 7)[0] == MAV_RESULT_DENIED  # takeoff while disarmed
    assert ap.command(400, [1, 0, 0, 0, 0, 0, 0])[0] == MAV_RESULT_ACCEPTED
    assert ap.command(176, [1, 1, 0, 0, 0, 0, 0])[0] == MAV_RESULT_DENIED  # MANUAL: no RC
    assert ap.command(176, [0, 4, 3, 0, 0, 0, 0])[0] == MAV_RESULT_UNSUPPORTED  # not a custom mode
    assert ap.command(176, [1, 4, 3, 0, 0, 0, 0])[0] == MAV_RESULT_ACCEPTED
    assert ap.command(42424, [0] * 7)[0] == MAV_RESULT_UNSUPPORTED
    ap.battery_remaining = 0.05
    assert ap.command(400, [0, 0, 0, 0, 0, 0, 0])[0] == MAV_RESULT_ACCEPTED  # disarm on the ground
    assert ap.command(400, [1, 0, 0, 0, 0, 0, 0])[0] == MAV_RESULT_DENIED  # low battery pre-arm
    assert ap.command(400, [1, 21196, 0, 0, 0, 0, 0])[0] == MAV_RESULT_ACCEPTED  # forced
