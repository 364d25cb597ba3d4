"""The demo end to end: the real simulator process over UDP loopback, the real tube MPC, both controllers.

Every flight's summary is checked against its tlog, re-read with pymavlink (the vehicle's own telemetry).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.logs import read_tlog

ROOT = Path(__file__).resolve().parents[1]
REQUIRED = ["controller", "autopilot", "seed", "duration_s", "reference_ned", "X_ned", "U_ned", "tube_phase",
            "violations", "final_error_m", "in_tube_fraction", "solve_time_ms", "tlog"]


def tlog_facts(path, start_ms, end_ms, X_ned, U_ned, reference_ned, dt_ms=100):
    """Recompute, from the tlog alone, what the summary claims about the tube window."""
    lpn, sent, heartbeats, commands, echo = [], [], [], [], []
    for m in read_tlog(path):
        t, src = m.get_type(), m.get_srcSystem()
        if t == "LOCAL_POSITION_NED" and src == 1:
            lpn.append((m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif t == "SET_POSITION_TARGET_LOCAL_NED" and src == 255:
            sent.append((m.time_boot_ms, m.afx, m.afy, m.afz, m.type_mask, m.coordinate_frame, m.target_system))
        elif t == "POSITION_TARGET_LOCAL_NED" and src == 1 and m.type_mask & 0x7 == 0x7:
            echo.append((m.time_boot_ms, m.afx, m.afy, m.afz))  # the vehicle's echo of an acceleration setpoint
        elif t == "HEARTBEAT" and src == 1:
            heartbeats.append((m.custom_mode, m.base_mode))
        elif t == "COMMAND_LONG" and src == 255:
            commands.append((m.command, m.param1, m.param2, m.param3))
    win = np.array([r[1:] for r in lpn if start_ms <= r[0] <= end_ms])
    lo, hi = np.array(X_ned["lower"]), np.array(X_ned["upper"])
    state_viol = int(np.sum(np.any((win < lo - 1e-4) | (win > hi + 1e-4), axis=1)))
    ulo, uhi = np.array(U_ned["lower"]), np.array(U_ned["upper"])
    ew = np.array([r[1:4] for r in echo if start_ms < r[0] <= end_ms]).reshape(-1, 3)  # applied in the window
    sw = np.array([r[1:4] for r in sent if start_ms <= r[0] < end_ms]).reshape(-1, 3)  # answers in the window
    uw = ew if len(ew) else sw  # the vehicle's own telemetry when it streams it
    input_viol = int(np.sum(np.any((uw < ulo - 1e-5) | (uw > uhi + 1e-5), axis=1)))
    last = [r for r in lpn if start_ms <= r[0] <= end_ms][-1]
    final_err = float(np.linalg.norm(np.array(last[1:4]) - np.array(reference_ned)))
    answered = {r[0] for r in sent}
    boundaries = sorted({r[0] for r in lpn if start_ms <= r[0] <= end_ms and r[0] % dt_ms == 0})
    return {"state": state_viol, "input": input_viol, "final_error_m": final_err, "lpn": lpn, "sent": sent,
            "window_states": len(win), "unanswered": [b for b in boundaries if b not in answered],
            "boundaries": boundaries, "heartbeats": heartbeats, "commands": commands, "echo": echo,
            "input_samples": len(uw), "input_source": "vehicle" if len(ew) else "sent"}


def tube_size_m(design) -> float:
    """The tube's size: the norm of Z's largest extents on the three position axes."""
    ext = []
    for a in design.axes:
        for k, i in enumerate(a.state_index):
            if i % 2 == 0:
                e = np.zeros(len(a.state_index))
                e[k] = 1.0
                ext.append(max(a.Z_support(e[None, :])[0], a.Z_support(-e[None, :])[0]))
    return float(np.linalg.norm(ext))


def check_summary_against_tlog(s, design):
    assert s["outcome"] == "completed", s["message"]
    w = s["tube_phase"]
    assert w["end_boot_ms"] - w["start_boot_ms"] == pytest.approx(s["duration_s"] * 1000)
    f = tlog_facts(s["tlog"], w["start_boot_ms"], w["end_boot_ms"], s["X_ned"], s["U_ned"], s["reference_ned"])
    assert s["violations"] == {"state": f["state"], "input": f["input"]} == {"state": 0, "input": 0}
    assert (s["telemetry_samples"]["input"], s["telemetry_samples"]["input_source"]) == \
        (f["input_samples"], f["input_source"])
    if f["echo"]:  # the vehicle applied what the agent sent: every echoed acceleration was sent
        sent_a = {tuple(np.float32(r[1:4])) for r in f["sent"]}
        assert all(tuple(np.float32(e[1:4])) in sent_a for e in f["echo"]  # (from the first answer's arrival on)
                   if w["start_boot_ms"] + 100 < e[0] <= w["end_boot_ms"])
    assert s["final_error_m"] == pytest.approx(f["final_error_m"], abs=1e-6)
    assert s["final_error_m"] <= tube_size_m(design)
    assert f["window_states"] >= 10 * s["duration_s"]  # the vehicle's telemetry covered the window
    if s["mode"] == "lockstep":
        assert f["unanswered"] == [] and len(f["boundaries"]) >= 10 * s["duration_s"]  # every boundary answered
    else:  # free-running: a burst may carry two states; the newer one is answered, within the same period
        stamps = sorted({r[0] for r in f["sent"]})
        late = [b for b in f["unanswered"] if not any(b < t < b + 100 for t in stamps)]
        assert late == []
    # in the tube window accel-only, LOCAL_NED, to system 1 (before it, position setpoints for the autopilot)
    assert {(r[4], r[5], r[6]) for r in f["sent"] if w["start_boot_ms"] <= r[0] < w["end_boot_ms"]} == {(0x0C3F, 1, 1)}
    assert {(r[4], r[5], r[6]) for r in f["sent"]} <= {(0x0C3F, 1, 1), (0x0DF8, 1, 1)}
    assert all(np.isfinite(r[1:4]).all() for r in f["sent"])
    return f


@pytest.fixture(scope="module")
def design():
    from offboard import TubeDesign

    return TubeDesign.from_scenario(None)


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_demo_cli_json_tube_seed0(tmp_path, design):
    """The README's main job: `offboard demo --json` flies, lands and prints the summary object."""
    out = tmp_path / "demo"
    p = subprocess.run([sys.executable, "-m", "offboard", "demo", "--json", "--out", str(out), "--seed", "0"],
                       capture_output=True, text=True, timeout=80, cwd=ROOT, env={**os.environ, "MAVLINK20": "1"})
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    s = json.loads(lines[0])
    for k in REQUIRED:
        assert k in s, k
    assert (s["controller"], s["autopilot"], s["seed"]) == ("tube", "px4", 0)
    assert set(s["X_ned"]) == {"lower", "upper"} and len(s["X_ned"]["lower"]) == 6 and len(s["U_ned"]["upper"]) == 3
    assert set(s["solve_time_ms"]) >= {"median", "p99"} and s["solve_time_ms"]["p99"] >= s["solve_time_ms"]["median"]
    assert 0.0 <= s["in_tube_fraction"] <= 1.0
    # the paper's wall: y = -0.5 m is the box edge about the reference, east = reference east - 0.5
    assert s["X_ned"]["lower"][1] == pytest.approx(s["reference_ned"][1] - 0.5)
    assert s["X_ned"]["upper"][2] == pytest.approx(s["reference_ned"][2] + 0.2)  # p_z >= -0.2 (z up)
    f = check_summary_against_tlog(s, design)
    # take-off and landing lie outside the window: the flight began on the ground and ended there
    assert f["lpn"][0][0] < s["tube_phase"]["start_boot_ms"] and f["lpn"][-1][0] > s["tube_phase"]["end_boot_ms"]
    assert f["lpn"][-1][3] > s["X_ned"]["upper"][2]  # landed: below the box (down is larger)
    assert f["heartbeats"][-1][1] & 128 == 0  # disarmed at the end
    for name in ("flight.tlog", "steps.csv", "summary.json", "positions.png", "inputs.png", "phase_y.png"):
        assert (out / name).stat().st_size > 0, name
    import shutil

    dump = shutil.which("mavlogdump.py")
    if dump:  # the standard reader of the standard format
        d = subprocess.run([dump, "--types", "SET_POSITION_TARGET_LOCAL_NED", str(out / "flight.tlog")],
                           capture_output=True, text=True, timeout=60, env={**os.environ, "MAVLINK20": "1"})
        assert d.returncode == 0 and d.stdout.count("SET_POSITION_TARGET_LOCAL_NED") == len(f["sent"])
    steps = (out / "steps.csv").read_text().splitlines()
    assert steps[0].startswith("time_boot_ms,phase,status") and len(steps) - 1 >= s["steps"]
    assert s["steps"] == 100  # 10 s at dt = 0.1 s
    for name in ("positions.png", "inputs.png", "phase_y.png"):
        (out / name).unlink()
    q = subprocess.run([sys.executable, "-m", "offboard", "plot", str(out)], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert q.returncode == 0 and (out / "phase_y.png").stat().st_size > 0, q.stderr


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("controller,seed,references,state", [
    ("tube", 1, None, "local_position_ned"),
    ("modified", 3, [(0.0, 0.0, 0.0), (0.0, 0.3, 0.2)], "local_position_ned"),
    ("tube", 4, None, "odometry"),  # the state from ODOMETRY (body-frame velocity rotated to NED)
])
def test_lockstep_flights(tmp_path, design, controller, seed, references, state):
    import asyncio

    from offboard.commands.demo import fly_demo

    hold = 10.0 if references is None else 4.0
    s = asyncio.run(fly_demo(controller=controller, seed=seed, out=tmp_path, design=design, plots=False,
                             duration_s=hold, agent_overrides={"references": references, "state_source": state}))
    assert s["controller"] == controller and s["seed"] == seed and s["mode"] == "lockstep"
    f = check_summary_against_tlog(s, design)
    if references:
        # regulated to the last reference: 0.3 m east of, 0.2 m above the scenario origin
        assert s["reference_ned"] == pytest.approx([s["origin_ned"][0], s["origin_ned"][1] + 0.3,
                                                    s["origin_ned"][2] - 0.2])
        assert s["duration_s"] == pytest.approx(8.0)
    assert len(f["boundaries"]) == s["steps"] + 1  # states t0 .. t1; the MPC steps answer t0 .. t1 - dt


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_lockstep_is_reproducible(tmp_path, design):
    """Same seed, same flight: the vehicle holds at t = 0 until the first setpoint, and commands go out at
    control boundaries, so two runs give the same steps bit for bit (solver timings aside)."""
    import asyncio
    import csv

    from offboard.commands.demo import fly_demo

    runs = []
    for k in range(2):
        s = asyncio.run(fly_demo(controller="modified", seed=0, out=tmp_path / str(k), design=design, plots=False))
        check_summary_against_tlog(s, design)
        with open(tmp_path / str(k) / "steps.csv", newline="") as f:
            rows = [{c: v for c, v in r.items() if c != "solve_time_ms"} for r in csv.DictReader(f)]
        runs.append((s, rows))
    (s0, r0), (s1, r1) = runs
    assert r0 == r1 and len(r0) > 100
    for key in ("tube_phase", "final_error_m", "in_tube_fraction", "violations", "flight_s"):
        assert s0[key] == s1[key], key
