"""The four ways `offboard fly` failed against the real autopilots (PX4 v1.15 SIH, ArduCopter 4.7 SITL; the
recorded flights are in the shared flights folder), each reproduced by the bundled vehicle with its start-up
realism on (the default), and flown through now. Plus the start point's sanity bound and the transit's speed
limit. Lockstep, so each flight takes a few seconds of wall time whatever the vehicle's warm-up."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def design():
    from offboard import TubeDesign

    return TubeDesign.from_scenario(None)


def fly(tmp_path, design, **kw):
    from offboard.flights.demo import fly_demo

    status = []
    kw.setdefault("duration_s", 3.0)
    s = asyncio.run(fly_demo(out=tmp_path, design=design, plots=False, status=status.append, **kw))
    return s, status


def frames(tlog, src=None, types=None):
    from offboard.logs import read_tlog

    return [m for m in read_tlog(tlog) if (src is None or m.get_srcSystem() == src)
            and (types is None or m.get_type() in types)]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ardupilot_without_a_state_for_41_s_is_waited_for_not_given_up(tmp_path, design):
    """ArduPilot SITL boots when its TCP client connects and sends LOCAL_POSITION_NED only once its EKF origin
    is set and it uses GPS, ~41 s later. Before: "first state estimate: no progress in 10 s"."""
    s, status = fly(tmp_path, design, autopilot="ardupilot", transport="tcp")
    assert s["outcome"] == "completed", s["message"]
    assert any("awaiting a valid local position estimate" in line and "LOCAL_POSITION_NED" in line
               for line in status + s["events"]), s["events"]
    lpn = frames(s["tlog"], 1, ("LOCAL_POSITION_NED",))
    assert lpn[0].time_boot_ms > 30_000  # the vehicle really had no state for that long
    assert s["violations"] == {"state": 0, "input": 0}


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ardupilot_takeoff_is_not_cancelled_by_setpoints(tmp_path, design):
    """In GUIDED any SET_POSITION_TARGET_LOCAL_NED ends NAV_TAKEOFF. Before: zero-acceleration setpoints were
    streamed during the climb, the vehicle never left the ground and disarmed. (Instant start-up, so that the
    old agent got as far as the take-off.)"""
    s, _ = fly(tmp_path, design, autopilot="ardupilot", sim_extra=("--startup", "instant"))
    assert s["outcome"] == "completed", s["message"]
    ours = frames(s["tlog"], 255, ("COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"))
    i_to = next(i for i, m in enumerate(ours) if m.get_type() == "COMMAND_LONG"
                and m.command == mavlink.MAV_CMD_NAV_TAKEOFF)
    first_sp = next(m for m in ours[i_to:] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    assert not any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in ours[:i_to])
    lpn = {m.time_boot_ms: m.z for m in frames(s["tlog"], 1, ("LOCAL_POSITION_NED",))}
    z_then = lpn[max(t for t in lpn if t <= first_sp.time_boot_ms)]
    assert z_then < -2.2  # the first setpoint came once the climb had reached the height (2.5 m)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_px4_arming_retried_through_temporarily_rejected_and_its_text_whole(tmp_path, design):
    """PX4 refuses arming for ~35 s after boot (TEMPORARILY_REJECTED, "Arming denied: Resolve system health
    failures first" in two STATUSTEXT chunks). Before: given up at once, the text printed as two broken lines."""
    s, status = fly(tmp_path, design)
    assert s["outcome"] == "completed", s["message"]
    text = "Arming denied: Resolve system health failures first"
    assert f"vehicle: {text}" in s["events"]
    assert not any(e.endswith("firs") or e in ("vehicle: t", "vehicle: t\t") for e in s["events"]), s["events"]
    acks = [m.result for m in frames(s["tlog"], 1, ("COMMAND_ACK",))
            if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    # (it first waits for EKF2's horizontal solution, then PX4 still refuses for a second or two)
    assert acks.count(mavlink.MAV_RESULT_TEMPORARILY_REJECTED) >= 1 and acks[-1] == mavlink.MAV_RESULT_ACCEPTED
    assert (s.get("startup") or {}).get("refusals", {}).get(f"arming: {text}", 0) >= 1  # the reason, whole


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("controller,startup", [("tube", "realistic"), ("modified", "realistic"), ("tube", "instant")])
def test_px4_noisy_estimate_never_blocks_the_start(tmp_path, design, controller, startup):
    """PX4 SIH's estimate carries GPS-like noise (sigma ~0.1 m, 0.1 m/s), more than the whole tube. Before:
    "did not settle at x0 inside X_N within 30 s" (instant start-up: the old agent got as far as the transit).
    Now the MPC takes over as soon as the state is in its feasible set, at once after the take-off."""
    s, _ = fly(tmp_path, design, controller=controller,
               sim_extra=("--estimate-noise", "px4-sih", "--startup", startup))
    assert s["outcome"] == "completed", s["message"]
    sp = frames(s["tlog"], 255, ("SET_POSITION_TARGET_LOCAL_NED",))
    first_accel = next(m.time_boot_ms for m in sp if m.type_mask == 0x0C3F)
    offboard = [m for m in frames(s["tlog"], 1, ("HEARTBEAT",)) if (m.custom_mode >> 16) & 0xFF == 6]
    assert offboard
    assert s["tube_phase"]["start_boot_ms"] == first_accel
    lpn = frames(s["tlog"], 1, ("LOCAL_POSITION_NED",))
    v_std = np.std([m.vx for m in lpn if m.time_boot_ms > first_accel])
    assert v_std > 0.03  # the estimate really is noisy
    takeoff_done = next(m.time_boot_ms for m in lpn if m.z < -2.3)
    assert first_accel - takeoff_done < 5000  # vehicle ms: no settling on the raw estimate


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_start_point_far_from_home_is_refused_before_connecting(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for origin, extra in (("1e9,0,-2", ()), ("30,0,-2", ()), ("30,0,-2", ("--max-transit", "25"))):
        p = subprocess.run([sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{port}",
                            "--origin-ned", origin, *extra, "--tlog", str(tmp_path / "f.tlog"),
                            "--steps", str(tmp_path / "f.csv"), "--quiet"],
                           capture_output=True, text=True, timeout=50, cwd=ROOT)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1, (origin, p.stderr)
        if origin != "1e9,0,-2":  # (that one is already outside the flag's own range)
            assert "--max-transit" in lines[0] and "from home" in lines[0], lines[0]
        assert not (tmp_path / "f.tlog").exists() or (tmp_path / "f.tlog").stat().st_size == 0


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_start_point_far_from_the_vehicle_is_refused_before_arming(tmp_path, design):
    # home is at the NED origin, but the vehicle stands 30 m north of it: only the vehicle's estimate shows it
    s, _ = fly(tmp_path, design, start_ned=(30.0, 0.0, 0.0), sim_extra=("--startup", "instant"))
    assert s["outcome"] == "refused" and "--max-transit" in s["message"] and "from the vehicle" in s["message"]
    cmds = [m.command for m in frames(s["tlog"], 255, ("COMMAND_LONG",))]
    assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM not in cmds and mavlink.MAV_CMD_NAV_TAKEOFF not in cmds


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_transit_to_a_distant_start_is_speed_limited_without_overshoot(tmp_path, design):
    # the start point x0 is 8 m north of the take-off point: the autopilot's position control carries the
    # vehicle toward it at <= 1 m/s until the state is in the controller's feasible set
    s, _ = fly(tmp_path, design, agent_overrides={"reference_ned": (7.5, -0.5, -2.0)},
               sim_extra=("--startup", "instant"))
    assert s["outcome"] == "completed", s["message"]
    lpn = frames(s["tlog"], 1, ("LOCAL_POSITION_NED",))
    t0 = s["tube_phase"]["start_boot_ms"]
    before = [m for m in lpn if m.time_boot_ms < t0]
    speed = max(np.hypot(m.vx, m.vy) for m in before)
    assert 0.5 < speed <= 1.25  # it did travel, no faster than the carrot (1 m/s) and a little lag
    assert max(m.x for m in lpn) < 8.0 + 0.3  # no overshoot past the start point
    assert s["violations"] == {"state": 0, "input": 0}


FLIGHTS = Path(__file__).resolve().parents[2] / "shared" / "flights"


def test_recorded_px4_chunked_refusal_reassembles_whole():
    """The STATUSTEXT chunks PX4 v1.15 really sent (recorded tlog) give whole texts, once each."""
    tlog = FLIGHTS / "px4-1.15-sih" / "fly-arming-refused.tlog"
    if not tlog.exists():
        pytest.skip(f"the recorded flights are not here ({FLIGHTS})")
    from pymavlink import mavutil

    from offboard.link.statustext import StatusTextAssembler

    asm, texts = StatusTextAssembler(), []
    m = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    chunks = 0
    while (msg := m.recv_match(type="STATUSTEXT")) is not None:
        chunks += 1
        texts += [t.text for t in asm.feed(msg.severity, msg.text, msg.id, msg.chunk_seq)]
    texts += [t.text for t in asm.flush()]
    denied = [t for t in texts if t.startswith("Arming denied")]
    assert chunks > len(texts) and denied
    assert set(denied) == {"Arming denied: Resolve system health failures first"}
    assert not any(t in ("t", "") or t.endswith("firs") for t in texts), texts


def test_chunks_out_of_order_duplicated_or_lost():
    from offboard.link.statustext import StatusTextAssembler

    now = [0.0]
    asm = StatusTextAssembler(max_age_s=1.0, clock=lambda: now[0])
    a, b = "x" * 50, "y" * 50
    assert asm.feed(2, b, 7, 1) == [] and asm.feed(2, a, 7, 0) == [] and asm.feed(2, a, 7, 0) == []
    assert [t.text for t in asm.feed(2, "end", 7, 2)] == [a + b + "end"]
    assert asm.feed(4, a, 8, 0) == [] and asm.feed(4, "z", 8, 2) == []  # chunk 1 lost (or late): wait ...
    assert [t.text for t in asm.feed(4, "next", 9, 0)] == [a + "…z", "next"]  # ... until the next text
    assert [t.text for t in asm.feed(6, "short\t", 0, 0)] == ["short"]  # id 0, one chunk (ArduPilot, PX4's first)
    assert asm.feed(6, a, 0, 0) == []  # exactly 50 characters: no terminator ...
    now[0] = 1.5
    assert [t.text for t in asm.expire()] == [a]  # ... so it is completed after max_age_s


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_every_timesync_request_answered_after_the_boundarys_setpoint(tmp_path, design, autopilot):
    """The vehicle's TIMESYNC requests (tc1 = 0) each get one standard reply (tc1 != 0, ts1 echoed); at a
    boundary whose state the agent answers with a setpoint, the reply comes right after that setpoint."""
    s, _ = fly(tmp_path, design, autopilot=autopilot, duration_s=2.0)
    assert s["outcome"] == "completed", s["message"]
    seq = [m for m in frames(s["tlog"], None, ("TIMESYNC", "SET_POSITION_TARGET_LOCAL_NED"))
           if m.get_srcSystem() in (1, 255)]
    last_ours = max(i for i, m in enumerate(seq) if m.get_srcSystem() == 255)  # (after it the agent had ended)
    requests = [m.ts1 for m in seq[:last_ours] if m.get_srcSystem() == 1 and m.get_type() == "TIMESYNC"
                and m.tc1 == 0]
    replies = [m for m in seq if m.get_srcSystem() == 255 and m.get_type() == "TIMESYNC"]
    assert len(requests) > 300 and all(r.tc1 != 0 for r in replies)
    assert set(requests) <= {r.ts1 for r in replies} and len(replies) == len(set(r.ts1 for r in replies))
    answered = 0
    for i, m in enumerate(seq):
        if m.get_srcSystem() == 255 and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.time_boot_ms % 100 == 0:
            later = [x for x in seq[i + 1:] if x.get_srcSystem() == 255]
            first_reply = next((x for x in later if x.get_type() == "TIMESYNC"), None)
            if first_reply is not None and first_reply.ts1 == m.time_boot_ms * 1_000_000:
                answered += 1
    boundary_setpoints = {m.time_boot_ms for m in seq if m.get_srcSystem() == 255
                          and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.time_boot_ms % 100 == 0}
    assert answered >= 0.9 * len(boundary_setpoints)
