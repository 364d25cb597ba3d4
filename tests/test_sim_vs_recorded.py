"""The bundled vehicle (`--startup realistic`, the default) against the flights recorded with the real autopilots
(the repository's sibling folder shared/flights/, read with pymavlink; skipped when it is absent).

Recorded facts (vehicle time = the autopilot's time_boot_ms):
PX4 v1.15.2 SIH, UDP:
- LOCAL_POSITION_NED, ODOMETRY, ESTIMATOR_STATUS (1 Hz), SYS_STATUS (5 Hz), HOME_POSITION (0.5 Hz), TIMESYNC
  requests (10 Hz) flow from the first recorded frame (3.3 s / 4.2 s after boot); ATTITUDE, ATTITUDE_QUATERNION and
  GLOBAL_POSITION_INT only from 33.3-33.4 s; ESTIMATOR_STATUS flags 0xE4 -> 0x37F at 33.46 s.
- Arming retried every 2 s: MAV_RESULT_TEMPORARILY_REJECTED (1) at every try up to 34.13 s, accepted (0) at 36.12 s;
  HEARTBEAT system_status 0 (UNINIT) -> 3 (STANDBY) at 35.27 s; SYS_STATUS health gains PREARM_CHECK at 35.77 s.
- Each refusal: COMMAND_ACK, then STATUSTEXT severity 2 "Arming denied: Resolve system health failures first\\t"
  (52 chars) in two chunks of one id (a per-link counter that every text increments), chunk_seq 0 (50 bytes) and 1.
- Position hold, 6 s before the first doublet: estimate std position (0.067, 0.088, 0.016) m, velocity
  (0.077, 0.074, 0.030) m/s (N, E, D).
ArduCopter 4.7 SITL, TCP 5760 (boots when the client connects):
- unasked it sends HEARTBEAT, STATUSTEXT, PARAM_VALUE, TIMESYNC (every 10 s) only.
- EKF_STATUS_REPORT flags 0x400 (3.6 s) -> 0x0A7 (6.0 s) -> 0x33F (41.8 s); GPS_GLOBAL_ORIGIN and HOME_POSITION at
  20.02 s; "EKF3 IMU0 is using GPS" at 41.62 s and the first LOCAL_POSITION_NED at 41.624 s; arming in GUIDED
  accepted at 41.64 s (the first try, right after the first LOCAL_POSITION_NED).
- Position hold: estimate std <= 0.004 m, <= 0.004 m/s.
Tolerances: times within 1 s of vehicle time; arming results equal try by try; default message sets a subset of
the recorded ones (and holding the key ones); default rates within 30 %; the px4-sih noise within a factor 2.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from test_sim_realism import ACCEPTED, ARM, PX4_DENIED, SET_MESSAGE_INTERVAL, Peer, Sim, reassemble  # noqa: E402

FLIGHTS = Path(__file__).resolve().parents[2] / "shared" / "flights"
PX4_DIR, AP_DIR = FLIGHTS / "px4-1.15-sih", FLIGHTS / "arducopter-4.7-sitl"
pytestmark = pytest.mark.skipif(not (PX4_DIR / "doublets.tlog").exists() or not (AP_DIR / "doublets.tlog").exists(),
                                reason=f"recorded flights not found in {FLIGHTS}")


@functools.cache
def recorded(path: Path):
    """[(vehicle s, msg)] of the autopilot's (system 1) and the client's messages, vehicle time from the newest
    time_boot_ms / time_usec / TIMESYNC ts1 of the autopilot plus the tlog time since."""
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    out, base, base_wall = [], None, None
    while True:
        m = conn.recv_match()
        if m is None:
            break
        typ = m.get_type()
        if typ in ("BAD_DATA",) or typ.startswith("UNKNOWN"):
            continue
        if m.get_srcSystem() == 1:
            tb = getattr(m, "time_boot_ms", None)
            if typ == "TIMESYNC" and m.tc1 == 0:
                tb = m.ts1 / 1e6
            if tb is not None:
                base, base_wall = tb * 1e-3, m._timestamp
        vt = None if base is None else base + (m._timestamp - base_wall)
        out.append((vt, m))
    return out


def first(log, typ, cond=lambda m: True, src=1):
    for t, m in log:
        if t is not None and m.get_type() == typ and m.get_srcSystem() == src and cond(m):
            return t
    return None


def arm_results(log):
    """[(vehicle s of the request, result)] of the arm requests in a recorded log."""
    out, pending = [], None
    for t, m in log:
        if m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 255 and m.command == ARM and m.param1 == 1:
            pending = t
        elif m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 1 and m.command == ARM and pending is not None:
            out.append((pending, m.result))
            pending = None
    return out


def default_set(log, t_from, t_to):
    return {m.get_type() for t, m in log if t is not None and t_from <= t <= t_to and m.get_srcSystem() == 1}


def rate(log, typ, t_from, t_to, src=1):
    n = sum(1 for t, m in log if t is not None and t_from <= t <= t_to
            and m.get_type() == typ and m.get_srcSystem() == src)
    return n / (t_to - t_from)


# ------------------------------------------------------------------------------------------------ PX4
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_px4_startup_timeline_and_message_pattern_match_the_recorded_flight():
    rec = recorded(PX4_DIR / "doublets.tlog")
    tries = arm_results(rec)
    assert tries[-1][1] == ACCEPTED and all(r == 1 for _, r in tries[:-1])
    rec_att = first(rec, "ATTITUDE")
    rec_est = first(rec, "ESTIMATOR_STATUS", lambda m: m.flags == 0x37F)
    rec_standby = first(rec, "HEARTBEAT", lambda m: m.system_status == 3)
    rec_prearm = first(rec, "SYS_STATUS", lambda m: m.onboard_control_sensors_health & 0x10000000)
    with Sim("--autopilot", "px4", "--lockstep", "--quiet") as sim:
        peer = Peer(sim)
        times = [t for t, _ in tries]
        sent = []

        def hook(t_s):  # the recorded client's arm requests, at the same vehicle times
            while times and t_s >= times[0] - 0.05:
                sent.append(times.pop(0))
                peer.command(ARM, 1)
        peer.run(until=tries[-1][0] + 1.0, on_boundary=hook, wall_timeout=90)
        sim_tries = [r for _, m in peer.of("COMMAND_ACK") if m.command == ARM for r in [m.result]]
        assert sim_tries == [r for _, r in tries]  # same result at every try: refused to 34.1 s, accepted at 36.1 s
        log = peer.log
        assert first(log, "LOCAL_POSITION_NED") <= first(rec, "LOCAL_POSITION_NED")  # an estimate from boot on
        assert first(log, "ATTITUDE") == pytest.approx(rec_att, abs=1.0)
        assert first(log, "GLOBAL_POSITION_INT") == pytest.approx(first(rec, "GLOBAL_POSITION_INT"), abs=1.0)
        assert {m.flags for t, m in peer.of("ESTIMATOR_STATUS")} == {0xE4, 0x37F}
        assert first(log, "ESTIMATOR_STATUS", lambda m: m.flags == 0x37F) == pytest.approx(rec_est, abs=1.0)
        assert first(log, "HEARTBEAT", lambda m: m.system_status in (3, 4)) == pytest.approx(rec_standby, abs=1.0)
        assert first(log, "SYS_STATUS", lambda m: m.onboard_control_sensors_health & 0x10000000) == pytest.approx(
            rec_prearm, abs=1.0)
        warm = [m for t, m in peer.of("SYS_STATUS") if t < 30]
        assert {(m.onboard_control_sensors_present, m.onboard_control_sensors_health) for m in warm} == {
            (0x0220000D, 0x2220803F)}


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_px4_refusal_result_and_chunked_text_match_the_recorded_flight():
    rec = recorded(PX4_DIR / "fly-arming-refused.tlog")
    rec_ack = next(m for _, m in rec if m.get_type() == "COMMAND_ACK" and m.command == ARM)
    rec_texts = [m for _, m in rec if m.get_type() == "STATUSTEXT" and m.text.startswith("Arming denied")]
    rec_first = [m for _, m in rec if m.get_type() == "STATUSTEXT" and m.id == rec_texts[0].id]
    rec_full = reassemble([m for _, m in rec if m.get_type() == "STATUSTEXT"])
    assert (2, PX4_DENIED, 2) in rec_full
    with Sim("--autopilot", "px4", "--lockstep", "--quiet") as sim:
        peer = Peer(sim)
        state = {"sent": 0}

        def hook(t_s):
            if t_s >= 5.0 and state["sent"] < 2:
                state["sent"] += 1
                peer.command(ARM, 1)
        peer.run(until=7.0, on_boundary=hook, wall_timeout=30)
        ack = next(m for _, m in peer.of("COMMAND_ACK") if m.command == ARM)
        assert ack.result == rec_ack.result == 1
        texts = [m for _, m in peer.of("STATUSTEXT")]
        mine = [m for m in texts if m.id == next(x for x in texts if x.text.startswith("Arming denied")).id]
        assert [(m.severity, m.text, m.chunk_seq) for m in mine] == [(m.severity, m.text, m.chunk_seq)
                                                                     for m in rec_first]
        ids = sorted({m.id for m in texts})
        assert len(ids) == 2 and ids[1] == ids[0] + 1  # the next text takes the next id, as recorded
        assert [x for x in reassemble(texts)] == [(2, PX4_DENIED, 2)] * 2


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_px4_default_streams_match_the_recorded_set_and_rates():
    rec_logs = [recorded(PX4_DIR / n) for n in ("doublets.tlog", "fly-arming-refused.tlog", "fly-transit-timeout.tlog")]
    rec_set = set().union(*(default_set(log, 0, 1e9) for log in rec_logs))
    transit = rec_logs[2]  # the agent asked for LOCAL_POSITION_NED, POSITION_TARGET, EXTENDED_SYS_STATE, GLOBAL_POS
    t0, t1 = transit[0][0] + 1, transit[-1][0] - 1
    with Sim("--autopilot", "px4", "--lockstep", "--quiet") as sim:
        peer = Peer(sim)
        peer.run(until=40.0, wall_timeout=60)
        mine = default_set(peer.log, 0, 40) - {"TIMESYNC", "COMMAND_ACK", "STATUSTEXT"}
        assert mine <= rec_set, mine - rec_set
        assert {"HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "ESTIMATOR_STATUS", "HOME_POSITION",
                "LOCAL_POSITION_NED", "ODOMETRY", "ATTITUDE", "ATTITUDE_QUATERNION"} <= mine
        for typ in ("HEARTBEAT", "SYS_STATUS", "ESTIMATOR_STATUS", "ODOMETRY", "HOME_POSITION", "SYSTEM_TIME"):
            assert rate(peer.log, typ, 1, 39) == pytest.approx(rate(transit, typ, t0, t1), rel=0.3), typ
        assert rate(peer.log, "TIMESYNC", 1, 39) == pytest.approx(rate(transit, "TIMESYNC", t0, t1), rel=0.3)


# ------------------------------------------------------------------------------------------------ ArduPilot
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ardupilot_startup_timeline_matches_the_recorded_flight():
    rec = recorded(AP_DIR / "doublets.tlog")
    rec_lpn = first(rec, "LOCAL_POSITION_NED")
    rec_origin = first(rec, "GPS_GLOBAL_ORIGIN")
    rec_att = first(rec, "EKF_STATUS_REPORT", lambda m: m.flags == 0xA7)
    rec_pos = first(rec, "EKF_STATUS_REPORT", lambda m: m.flags == 0x33F)
    (rec_arm_t, rec_arm), = arm_results(rec)
    assert rec_arm == ACCEPTED and rec_arm_t - rec_lpn < 0.1
    with Sim("--autopilot", "ardupilot", "--lockstep", "--quiet", tcp=True) as sim:
        peer = Peer(sim, "tcp")
        for msg_id, us in ((32, 20_000), (193, 200_000), (242, 1_000_000), (1, 500_000)):
            peer.command(SET_MESSAGE_INTERVAL, msg_id, us)
        peer.mav.set_mode_send(1, 1, 4)  # GUIDED, as the recorded client
        state = {"next": 10.0, "after_lpn": False}

        def hook(t_s):  # an arm request every 10 s during the warm-up (refused), and one right after the estimate
            if t_s >= state["next"]:
                peer.command(ARM, 1)
                state["next"] = t_s + 10.0
            elif peer.of("LOCAL_POSITION_NED") and not state["after_lpn"]:
                state["after_lpn"] = True
                peer.command(ARM, 1)
        peer.run(until=rec_lpn + 2.0, on_boundary=hook, wall_timeout=60)
        log = peer.log
        assert first(log, "LOCAL_POSITION_NED") == pytest.approx(rec_lpn, abs=1.0)
        assert first(log, "GPS_GLOBAL_ORIGIN") == pytest.approx(rec_origin, abs=1.0)
        assert first(log, "EKF_STATUS_REPORT", lambda m: m.flags == 0xA7) == pytest.approx(rec_att, abs=1.0)
        assert first(log, "EKF_STATUS_REPORT", lambda m: m.flags == 0x33F) == pytest.approx(rec_pos, abs=1.0)
        results = [(t, m.result) for t, m in peer.of("COMMAND_ACK") if m.command == ARM]
        assert [r for _, r in results[:-1]] == [4] * (len(results) - 1) and len(results) >= 4  # FAILED
        assert results[-1][1] == ACCEPTED and results[-1][0] - first(log, "LOCAL_POSITION_NED") < 0.5
        texts = [m.text for _, m in peer.of("STATUSTEXT")]
        for want in ("Arm: AHRS: waiting for home", "Arm: Need Position Estimate", "EKF3 IMU0 origin set",
                     "EKF3 IMU0 is using GPS"):
            assert want in texts, texts
        assert all(m.id == 0 for _, m in peer.of("STATUSTEXT"))  # ArduPilot: short texts carry id 0


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_ardupilot_sends_only_what_the_recorded_one_sends_unasked():
    rec = recorded(AP_DIR / "fly-no-state-in-10s.tlog")
    asked = {"GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE", "COMMAND_ACK"}  # the recorded agent asked for these
    rec_set = default_set(rec, -1e9, 1e9) | {t for _, m in rec if m.get_srcSystem() == 1 for t in [m.get_type()]}
    with Sim("--autopilot", "ardupilot", "--lockstep", "--quiet", tcp=True) as sim:
        peer = Peer(sim, "tcp")
        peer.run(until=12.0, wall_timeout=30)
        mine = {m.get_type() for _, m in peer.log}
        assert mine <= (rec_set - asked), mine - (rec_set - asked)
        assert {"HEARTBEAT", "TIMESYNC", "STATUSTEXT"} <= mine and "LOCAL_POSITION_NED" not in mine


# ------------------------------------------------------------------------------------------------ noise
def _recorded_hold_std():
    """Std of the recorded PX4 estimate over the 6 s hold before the first doublet (acceleration-only setpoint)."""
    rec = recorded(PX4_DIR / "doublets.tlog")
    t_acc = first(rec, "SET_POSITION_TARGET_LOCAL_NED", lambda m: m.type_mask == 0x0C3F, src=255)
    x = np.array([[m.x, m.y, m.z, m.vx, m.vy, m.vz] for t, m in rec if m.get_type() == "LOCAL_POSITION_NED"
                  and m.get_srcSystem() == 1 and t_acc - 6.5 <= t <= t_acc - 0.5])
    assert len(x) > 250
    return x.std(axis=0)


def _sim_hold_std(preset: str, seconds: float = 60.0):
    """Mean over 6 s windows of the std of the vehicle's published estimate, hovering in Hold at 3 m."""
    with Sim("--autopilot", "px4", "--lockstep", "--startup", "instant", "--start-ned", "0,0,-3",
             "--estimate-noise", preset, "--seed", "3", "--quiet") as sim:
        peer = Peer(sim)
        peer.run(until=seconds + 1.0, wall_timeout=90)
        lpn = [(m.time_boot_ms * 1e-3, [m.x, m.y, m.z, m.vx, m.vy, m.vz]) for _, m in peer.of("LOCAL_POSITION_NED")]
    t = np.array([a for a, _ in lpn])
    x = np.array([b for _, b in lpn])
    stds = [x[(t >= a) & (t < a + 6.0)].std(axis=0) for a in np.arange(1.0, seconds - 5.0, 6.0)]
    return np.mean(stds, axis=0)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_px4_sih_noise_preset_within_a_factor_2_of_the_recorded_hold():
    rec = _recorded_hold_std()
    mine = _sim_hold_std("px4-sih")
    ratio = mine / rec
    print("recorded std", np.round(rec, 4), "sim std", np.round(mine, 4), "ratio", np.round(ratio, 2))
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    quiet = _sim_hold_std("mocap", 20.0)  # sigma 1 cm, 2 cm/s; a 6 s window sees a little less of it
    assert np.all(quiet[:3] < 0.015) and np.all(quiet[3:] < 0.03) and np.all(quiet > 0.001), quiet
    off = _sim_hold_std("off", 20.0)
    assert np.all(off < 1e-3), off  # the truth of a vehicle holding still
