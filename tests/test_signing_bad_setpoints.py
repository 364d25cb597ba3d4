"""Untrusted setpoint values: the vehicle refuses NaN/inf and absurd magnitudes (rate-limited
STATUSTEXT, the last good setpoint stays in force); the agent never sends a non-finite or out-of-U command.

Bounds (sim/autopilot/setpoints.py): |a| <= 100 m/s^2, |v| <= 100 m/s, each |position| <= 10 km, |yaw| <= 4 pi,
|yaw rate| <= 20 rad/s, on the fields the type_mask uses.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_sim_mavlink_support import HOLD, NAN, OFFBOARD, Client, SimProcess

MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED = 0, 2
INF = math.inf
POS_ONLY, VEL_ONLY = 0x0DF8, 0x0DC7  # type_mask: position only / velocity only (yaw, yaw rate ignored)


def _count(texts, fragment: str) -> int:
    return sum(fragment in t for t in texts)


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_vehicle_refuses_nan_inf_and_absurd_setpoints_rate_limited_and_keeps_the_last_good_one():
    with SimProcess("--speedup", "2", "--start-ned", "0,0,-3", "--quiet") as sim:
        c = Client(sim.remote_port)
        try:
            hb = c.heartbeat()
            assert hb.custom_mode == HOLD and hb.base_mode & 128
            c.accel(150.0, 0.0, 0.0)
            c.accel(0.0, 80.0, -80.0)  # each axis modest, the norm 113 m/s^2 is not
            c.accel(INF, 0.0, 0.0)
            c.accel(0.0, NAN, 0.0)
            c.mav.set_position_target_local_ned_send(0, 1, 1, 1, POS_ONLY, 2.0e4, 0, -3, 0, 0, 0, 0, 0, 0, 0, 0)
            c.mav.set_position_target_local_ned_send(0, 1, 1, 1, VEL_ONLY, 0, 0, 0, 150.0, 0, 0, 0, 0, 0, 0, 0)
            c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0C3F & ~0x400, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1e6, 0)
            for fragment in ("absurd value accel", "NaN or infinite", "absurd value pos", "absurd value vel",
                             "absurd value yaw"):
                assert c.wait_text(fragment, 5.0) is not None, (fragment, c.texts)
            # none of them counts as a setpoint: the switch to offboard is still refused
            assert c.set_mode_px4(6).result == MAV_RESULT_DENIED
            # a flood of absurd setpoints: refused, and said at most once per 2 s of vehicle time
            t0 = time.monotonic()
            before = _count(c.texts, "absurd value accel")
            i = 0
            while time.monotonic() - t0 < 2.5:  # 200 Hz for 2.5 s wall (5 s vehicle time)
                c.accel(0.0, 0.0, -500.0)
                i += 1
                if i % 20 == 0:
                    c.drain()
                time.sleep(0.005)
            time.sleep(0.3)
            c.drain()
            flood_sim_s = 2.0 * (time.monotonic() - t0)
            said = _count(c.texts, "absurd value accel") - before
            assert 1 <= said <= flood_sim_s / 2.0 + 1, (said, i, flood_sim_s)
            assert c.set_mode_px4(6).result == MAV_RESULT_DENIED
            # a good setpoint (norm 84.9 m/s^2 is inside the bound; the vehicle's own limits apply later)
            c.accel(1.0, 0.0, 0.0)
            assert c.set_mode_px4(6).result == MAV_RESULT_ACCEPTED
            assert c.wait_mode(OFFBOARD, 5.0) is not None
            # absurd setpoints in offboard do not replace the last good one: the vehicle still flies (1, 0, 0)
            c.accel(1.0, 0.0, 0.0)
            for _ in range(5):
                c.accel(0.0, 200.0, 0.0)
            c.drain()
            tgt = c.recv("POSITION_TARGET_LOCAL_NED", 3.0)
            assert tgt is not None and tgt.afy == pytest.approx(0.0, abs=1e-6), str(tgt)
            assert tgt.afx == pytest.approx(1.0, abs=1e-3), str(tgt)
            assert c.heartbeat(3.0) is not None  # alive and answering
        finally:
            c.close()
        sim.stop()
        err = sim.stderr()
    assert "handler errors 0" in err, err


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_vehicle_accepts_a_large_but_sane_setpoint():
    with SimProcess("--speedup", "2", "--start-ned", "0,0,-3", "--quiet") as sim:
        c = Client(sim.remote_port)
        try:
            assert c.heartbeat() is not None
            c.accel(60.0, 60.0, 0.0)  # |a| = 84.9 m/s^2 < 100: not refused (the attitude limits then apply)
            assert c.set_mode_px4(6).result == MAV_RESULT_ACCEPTED
            assert _count(c.texts, "absurd") == 0
            c.accel(0.0, 0.0, 0.0)
        finally:
            c.close()


# ------------------------------------------------------------------------------------------- the agent
@pytest.fixture(scope="module")
def agent():
    from offboard import TubeDesign
    from offboard.agent import Agent, AgentConfig
    from offboard.link.connection import Link

    return Agent(Link("udpin:127.0.0.1:9"), TubeDesign.from_scenario(None), AgentConfig())


def _u_box_ned(agent):
    from offboard.frames import paper_box_to_ned

    return paper_box_to_ned(agent.u_lo, agent.u_hi)


def _inside(a, lo, hi) -> bool:
    a = np.asarray(a, dtype=float)
    return bool(np.all(np.isfinite(a)) and np.all(a >= lo - 1e-12) and np.all(a <= hi + 1e-12))


wild = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([1e300, -1e300, 1e9, -1e9, 0.0, -0.0])


@settings(max_examples=100, deadline=None)  # (wild draws the special values often: 100 reach them all)
@given(st.tuples(wild, wild, wild))
def test_agent_command_is_finite_and_inside_U_whatever_the_controller_returns(agent, u):
    lo, hi = _u_box_ned(agent)
    assert _inside(agent.safe_accel(u), lo, hi)


@settings(max_examples=60, deadline=None)
@given(st.tuples(wild, wild, wild), st.tuples(wild, wild, wild))
def test_agent_transit_setpoint_is_finite_and_speed_limited_whatever_the_state(agent, pos, vel):
    """The transit is a position setpoint (the autopilot's own control) moving at <= transit_speed_mps from
    where the carrot is; the measured state (even a non-finite one) never moves it."""
    from offboard.agent import State

    s = State()
    s.pos, s.vel = np.array(pos, dtype=float), np.array(vel, dtype=float)
    agent.state.pos = np.zeros(3)
    agent.control.start_transit()
    prev = np.array(agent.control.transit.carrot)
    with np.errstate(all="ignore"):
        for k in range(3):
            c = np.asarray(agent.control.advance_carrot(s, 100 * (k + 1)), dtype=float)
            assert np.all(np.isfinite(c))
            assert np.linalg.norm(c - prev) <= agent.cfg.transit_speed_mps * agent.dt_ms / 1000.0 + 1e-9
            prev = c


@pytest.mark.parametrize("controller", ["tube", "modified"])
def test_agent_command_from_a_non_finite_state_is_finite_and_inside_U(agent, controller):
    from offboard import ModifiedTubeMPC, TubeMPC

    d = agent.design
    ctrl = TubeMPC(d, np.asarray(d.scenario.x0, dtype=float)) if controller == "tube" else ModifiedTubeMPC(d)
    lo, hi = _u_box_ned(agent)
    for x in (np.full(6, np.nan), np.array([np.inf, 0, 0, 0, 0, 0]), np.array([1e9, -1e9, 0, 0, 1e9, 0])):
        res = ctrl.step(x)
        assert _inside(agent.safe_accel(res.u), lo, hi), (x, res.u, res.status)


async def _send_through_link(port: int, accels) -> dict:
    from offboard.link.connection import Link

    link = Link(f"udpout:127.0.0.1:{port}")
    await link.open()
    link.vehicle.system, link.vehicle.component = 1, 1
    for a in accels:
        link.send_accel_setpoint(1000, a)
    await asyncio.sleep(0.2)
    counters = dict(link.counters)
    await link.close()
    return counters


def test_link_never_puts_a_non_finite_setpoint_on_the_wire():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    try:
        counters = asyncio.run(_send_through_link(rx.getsockname()[1], [
            (NAN, 0.0, 0.0), (0.0, INF, 0.0), (0.0, 0.0, -INF), np.array([0.5, -0.25, 0.1])]))
        parser = mavlink.MAVLink(None)
        setpoints = []
        while True:
            try:
                data = rx.recv(65535)
            except TimeoutError:
                break
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    setpoints.append((m.afx, m.afy, m.afz))
    finally:
        rx.close()
    assert counters["setpoints_refused_nonfinite"] == 3, counters
    assert setpoints == [pytest.approx((0.5, -0.25, 0.1))], setpoints
