"""The agent's safety paths against the real simulator process (loopback): infeasible start refused before
arming, stale state -> zero acceleration then Hold, offboard loss (agent killed) -> Hold and a restarted
agent picks the vehicle up, and a real-time (not lockstep) flight."""

import asyncio
import os
import re
import signal
import socket
import sys
from pathlib import Path

import pytest
from helpers import GcsListener, check_summary_against_tlog, tlog_facts
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.flights.demo import fly_demo
from offboard.processes.simulator import SimProcess

ROOT = Path(__file__).resolve().parents[1]
PX4_HOLD = (4 << 16) | (3 << 24)
PX4_OFFBOARD_MAIN = 6


@pytest.fixture(scope="module")
def design():
    from offboard import TubeDesign

    return TubeDesign.from_scenario(None)


def bad_scenario(tmp_path) -> Path:
    """The paper's scenario with x0 next to the wall and flying into it: inside X, outside X_N."""
    text = (ROOT / "offboard" / "scenarios" / "paper.toml").read_text()
    text, n = re.subn(r"^x0 = \[.*?\]", "x0 = [0.5, 0.0, -0.45, -0.9, 0.5, 0.0]", text, flags=re.M)
    assert n == 1
    p = tmp_path / "near_wall.toml"
    p.write_text(text)
    return p


def agent_cmd(url, tmp_path, name, *extra):
    return [sys.executable, "-m", "offboard", "fly", "--connect", url, "--quiet",
            "--tlog", str(tmp_path / f"{name}.tlog"),
            "--steps", str(tmp_path / f"{name}.csv"), *extra]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_infeasible_start_is_refused_before_arming(tmp_path):
    bad = bad_scenario(tmp_path)

    async def main():
        sim = SimProcess()
        gcs = GcsListener(sim.gcs_remote)
        await sim.start()
        try:
            p = await asyncio.create_subprocess_exec(*agent_cmd(sim.url, tmp_path, "bad", "--scenario", str(bad)),
                                                     stderr=asyncio.subprocess.PIPE, cwd=ROOT)
            _, err = await asyncio.wait_for(p.communicate(), 40)
            hb = await gcs.wait_heartbeat(lambda m: True, 5.0)
            return p.returncode, err.decode(), hb
        finally:
            gcs.close()
            await sim.stop()

    rc, err, hb = asyncio.run(main())
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert "outside X_N" in lines[0] and "refusing before arming" in lines[0] and "Traceback" not in err
    assert hb is not None and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # the vehicle never armed
    # the demo refuses the same way, before it starts a simulator
    import subprocess

    q = subprocess.run([sys.executable, "-m", "offboard", "demo", "--scenario", str(bad), "--out", str(tmp_path / "d")],
                       capture_output=True, text=True, timeout=40, cwd=ROOT)
    assert q.returncode == 2 and "outside X_N" in q.stderr and not (tmp_path / "d" / "flight.tlog").exists()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_stale_state_stops_mpc_commands_zero_then_hold(tmp_path, design):
    held = {}

    def on_sim(sim, agent):
        held["sim"] = sim

    def log(text):
        if text.startswith("tube phase:") and "pid" not in held:
            pid = held["pid"] = held["sim"].proc.pid
            os.kill(pid, signal.SIGSTOP)  # the vehicle goes silent mid-flight
            asyncio.get_running_loop().call_later(2.0, os.kill, pid, signal.SIGCONT)

    s = asyncio.run(fly_demo(out=tmp_path, design=design, plots=False, duration_s=5.0, on_sim=on_sim, log=log,
                             agent_overrides={"stale_timeout_s": 0.8}))
    assert s["outcome"] == "stale_state", s["message"]
    assert "stale state" in s["message"] and "Hold" in s["message"]
    w = s["tube_phase"]
    f = tlog_facts(s["tlog"], w["start_boot_ms"], w["end_boot_ms"], s["X_ned"], s["U_ned"], s["reference_ned"])
    # after the stale event: the last setpoint is zero acceleration, and Hold was commanded and accepted
    assert f["sent"][-1][1:4] == (0.0, 0.0, 0.0)
    hold = [c for c in f["commands"] if c[0] == mavlink.MAV_CMD_DO_SET_MODE and c[2:] == (4.0, 3.0)]
    assert hold, f["commands"]
    from offboard.logs import read_tlog

    acks = [m for m in read_tlog(s["tlog"], ["COMMAND_ACK"]) if m.command == mavlink.MAV_CMD_DO_SET_MODE]
    assert acks and acks[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert f["state"] == 0 and f["input"] == 0


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_offboard_loss_hold_then_restarted_agent_picks_up(tmp_path):
    async def main():
        # not about start-up: instant, so that the GCS socket's buffer is not filled by the warm-up's telemetry
        # before the heartbeats this test reads
        sim = SimProcess(startup="instant")
        gcs = GcsListener(sim.gcs_remote)
        await sim.start()
        try:
            a1 = await asyncio.create_subprocess_exec(*agent_cmd(sim.url, tmp_path, "a1", "--hold", "20"),
                                                      stderr=asyncio.subprocess.PIPE, cwd=ROOT)
            seen = []
            while True:
                line = (await asyncio.wait_for(a1.stderr.readline(), 40)).decode()
                assert line, "agent 1 ended before the tube phase: " + "".join(seen)
                seen.append(line)
                if "tube phase:" in line:
                    break
            # the MPC may take over within the heartbeat's 1 s of entering OFFBOARD: see OFFBOARD first, then kill
            armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            offb = await gcs.wait_heartbeat(lambda m: (m.custom_mode >> 16) & 0xFF == PX4_OFFBOARD_MAIN, 10.0)
            assert offb is not None, f"agent 1 had the vehicle in OFFBOARD: {gcs.heartbeats[-8:]}"
            a1.kill()  # SIGKILL mid-flight: no goodbye, no Hold from the agent
            await a1.wait()
            hb = await gcs.wait_heartbeat(lambda m: m.custom_mode == PX4_HOLD and m.base_mode & armed, 15.0)
            assert hb is not None, f"vehicle never went to Hold, armed: {gcs.heartbeats[-5:]}"
            a2 = await asyncio.create_subprocess_exec(*agent_cmd(sim.url, tmp_path, "a2", "--hold", "2"),
                                                      stderr=asyncio.subprocess.PIPE, cwd=ROOT)
            _, err = await asyncio.wait_for(a2.communicate(), 60)
            return a2.returncode, err.decode()
        finally:
            gcs.close()
            await sim.stop()

    rc, err = asyncio.run(main())
    assert rc == 0, err
    assert "picking it up" in err and "flight completed" in err
    f = tlog_facts(tmp_path / "a2.tlog", 0, 10**9, {"lower": [-1e9] * 6, "upper": [1e9] * 6},
                   {"lower": [-1] * 3, "upper": [1] * 3}, [0, 0, 0])
    modes = [hb[0] for hb in f["heartbeats"]]
    assert modes[0] == PX4_HOLD and any((m >> 16) & 0xFF == PX4_OFFBOARD_MAIN for m in modes)
    assert not any(c[0] == mavlink.MAV_CMD_NAV_TAKEOFF for c in f["commands"])  # picked up in the air
    assert any(c[0] == mavlink.MAV_CMD_NAV_LAND for c in f["commands"])


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_real_time_flight(tmp_path, design):
    """Not lockstep: the simulator runs on the wall clock; start hovering at x0, regulate 2 s, land."""
    s = asyncio.run(fly_demo(out=tmp_path, design=design, plots=False, speedup=1.0, duration_s=2.0,
                             start_ned=(0.0, 0.0, -2.5)))
    assert s["mode"] == "speedup 1"
    check_summary_against_tlog(s, design)
    assert 1.0 <= s["tube_wall_s"]  # it took real time (a lockstep run takes ~0.2 s; a loaded simulator catches up)
    assert s["link"]["resent"] > 0  # the streamer re-sent between boundaries
    assert any("picking it up" in e for e in s["events"])


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_vehicle_leaving_offboard_is_not_fought(tmp_path, design):
    """A GCS (a real pymavlink socket on the simulator's GCS link) switches the vehicle to Hold mid-flight:
    the agent notices, stops commanding at once and reports; it never switches back."""
    held = {}

    def on_sim(sim, agent):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", sim.gcs_remote))
        held["sock"], held["sim"] = s, sim

    def log(text):
        if text.startswith("tube phase:"):
            gcs = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
            msg = gcs.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
            held["sock"].sendto(msg.pack(gcs), ("127.0.0.1", held["sim"].gcs_listen))  # pilot takes over

    try:
        s = asyncio.run(fly_demo(out=tmp_path, design=design, plots=False, duration_s=5.0, on_sim=on_sim, log=log))
    finally:
        held["sock"].close()
    assert s["outcome"] == "left_offboard", s["message"]
    assert "not fighting" in s["message"] and "HOLD" in s["message"]
    from offboard.logs import read_tlog

    after_hold = offboard = False
    sent_after = []
    for m in read_tlog(s["tlog"]):
        if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and (m.custom_mode >> 16) & 0xFF == 6:
            offboard = True  # (armed in Hold before the take-off does not count)
        if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.custom_mode == PX4_HOLD \
                and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and offboard:
            after_hold = True
        elif after_hold and m.get_srcSystem() == 255 and m.get_type() not in ("HEARTBEAT", "TIMESYNC"):
            if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL \
                    and m.param2 == 0:
                continue  # the streams stopped for the flight, back at their default rates: a GCS wants them
            sent_after.append(m.get_type())
    assert after_hold and sent_after == []  # no setpoint, no mode switch after the vehicle left offboard


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_ctrl_c_commands_hold_and_exits_clearly(tmp_path):
    async def main():
        sim = SimProcess()
        gcs = GcsListener(sim.gcs_remote)
        await sim.start()
        try:
            a = await asyncio.create_subprocess_exec(*agent_cmd(sim.url, tmp_path, "c", "--hold", "20"),
                                                     stderr=asyncio.subprocess.PIPE, cwd=ROOT)
            while True:
                line = (await asyncio.wait_for(a.stderr.readline(), 40)).decode()
                assert line, "agent ended before the tube phase"
                if "tube phase:" in line:
                    break
            a.send_signal(signal.SIGINT)
            _, rest = await asyncio.wait_for(a.communicate(), 20)
            hb = await gcs.wait_heartbeat(
                lambda m: m.custom_mode == PX4_HOLD and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 10.0)
            return a.returncode, rest.decode(), hb, gcs.heartbeats[-5:]
        finally:
            gcs.close()
            await sim.stop()

    rc, err, hb, seen = asyncio.run(main())
    assert rc == 130, err
    assert "interrupted" in err and "vehicle commanded to HOLD" in err and "Traceback" not in err
    assert hb is not None, (seen, err)  # the vehicle holds, armed, in the air


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_abort_outside_x_stops_the_mpc_and_holds_at_the_first_boundary_beyond(tmp_path, capsys):
    """A wind the tube cannot fight (1.2 m/s² of drag against |u| <= 1) pushes the vehicle out of X. With
    `--abort-outside-x 0.1` the agent stops at the first boundary state beyond X by more than a tenth of its
    half-width (the boundary before was within it), names the component, commands zero acceleration and Hold, and
    exits 3 with outcome left_x; without it, the same flight flies its whole hold outside X and says so."""
    import csv
    import json

    import numpy as np

    from offboard.cli import main
    from offboard.control.scenario import load_scenario
    from offboard.processes.simulator import SimProcess as Sim

    lo, hi = (np.array(v) for v in (load_scenario(None).x_lower, load_scenario(None).x_upper))
    half = 0.5 * (hi - lo)
    runs = {}
    for tag, extra in (("abort", ["--abort-outside-x", "0.1"]), ("on", [])):
        with Sim(autopilot="px4", seed=1, startup="instant",
                 extra=["--wind", "4,0,0", "--drag", "0.3", "--lockstep-timeout", "10"]) as sim:
            code = main(["fly", "--connect", sim.url, "--json", "--quiet", "--tlog", str(tmp_path / f"{tag}.tlog"),
                         "--steps", str(tmp_path / f"{tag}.csv"), *extra])
        cap = capsys.readouterr()
        with open(tmp_path / f"{tag}.csv") as f:
            rows = [r for r in csv.DictReader(f) if r["phase"] == "tube"]
        runs[tag] = (code, json.loads(cap.out), cap.err, rows)
    code, s, err, rows = runs["abort"]
    assert code == 3 and s["outcome"] == "left_x", (s["outcome_line"], err[-800:])
    m = re.search(r"left X at t_boot = ([\d.]+) s: p_x = ([\d.-]+) m, beyond X's \[-5, 5\] by ([\d.]+) of its "
                  r"half-width \(> --abort-outside-x 0.1\)", s["message"])
    assert m, s["message"]
    t_abort, p, share = float(m.group(1)), float(m.group(2)), float(m.group(3))
    assert p > 5.5 and share == pytest.approx((p - 5) / 5, abs=0.006)
    last = rows[-1]  # the boundary before: within X's 10 % margin, one period earlier (the MPC answered it)
    x = np.array([float(last[f"x{i}"]) for i in range(6)])
    assert np.max(np.maximum(lo - x, x - hi) / half) <= 0.1 and int(last["time_boot_ms"]) == round(1000 * t_abort) - 100
    assert "vehicle commanded to HOLD" in err and "vehicle in HOLD" in err and "Traceback" not in err
    code_on, s_on, _, rows_on = runs["on"]
    assert s_on["outcome"] == "completed" and s_on["violations"]["state"] > s["violations"]["state"]
    assert len(rows_on) > len(rows) + 10  # flew on, outside X
