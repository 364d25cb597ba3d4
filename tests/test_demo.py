"""The demo end to end: the real simulator process over UDP loopback, the real tube MPC, both controllers.

Every flight's summary is checked against its tlog, re-read with pymavlink (the vehicle's own telemetry).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import check_summary_against_tlog, tlog_facts, tube_size_m  # noqa: F401 - others import them from here

ROOT = Path(__file__).resolve().parents[1]
REQUIRED = ["controller", "autopilot", "seed", "duration_s", "reference_ned", "X_ned", "U_ned", "tube_phase",
            "violations", "final_error_m", "in_tube_fraction", "solve_time_ms", "tlog"]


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
    # the default is the bundled vehicle's own profile: certified on it, so the tube holds on every step
    assert s["scenario"].endswith("bundled-px4.toml")
    assert s["outcome_line"] == "completed" and s["tube"]["tube_held"] and s["in_tube_fraction"] == 1.0
    assert s["tube"]["residual_outside_W"] == 0 and s["violations"] == {"state": 0, "input": 0}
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

    from offboard.flights.demo import fly_demo

    hold = 5.0 if references is None else 4.0
    # ready at t = 0 (startup "instant"): these flights are about the tube phase; the start-up is flown by the
    # CLI test above and by tests/test_conformance.py
    s = asyncio.run(fly_demo(controller=controller, seed=seed, out=tmp_path, design=design, plots=False,
                             duration_s=hold, agent_overrides={"references": references, "state_source": state},
                             sim_extra=("--startup", "instant")))
    assert s["controller"] == controller and s["seed"] == seed and s["mode"] == "lockstep"
    f = check_summary_against_tlog(s, design)
    if references:
        # regulated to the last reference: 0.3 m east of, 0.2 m above the scenario origin
        assert s["reference_ned"] == pytest.approx([s["origin_ned"][0], s["origin_ned"][1] + 0.3,
                                                    s["origin_ned"][2] - 0.2])
        assert s["duration_s"] == pytest.approx(8.0)
    assert len(f["boundaries"]) == s["steps"] + 1  # states t0 .. t1; the MPC steps answer t0 .. t1 - dt
    # the agent asks for the state at 50 Hz and the input check's echo at two per control period (20 Hz)
    rate = echo_rates(tmp_path / "flight.tlog")
    assert 45 <= rate["LOCAL_POSITION_NED"] <= 55 and 18 <= rate["POSITION_TARGET_LOCAL_NED"] <= 22, rate


def echo_rates(tlog) -> dict:
    """Per message type (the vehicle's LOCAL_POSITION_NED and POSITION_TARGET_LOCAL_NED): how many per second of
    vehicle time, over the last 3 s of the tlog's vehicle time (the rates asked for have taken effect)."""
    from offboard.logs import read_tlog

    times: dict = {"LOCAL_POSITION_NED": [], "POSITION_TARGET_LOCAL_NED": []}
    for m in read_tlog(tlog, list(times)):
        if m.get_srcSystem() != 255:
            times[m.get_type()].append(m.time_boot_ms)
    end = max(max(t) for t in times.values())
    return {k: sum(1 for x in t if x > end - 3000) / 3.0 for k, t in times.items()}


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_lockstep_is_reproducible(tmp_path, design):
    """Same seed, same flight: the vehicle holds at t = 0 until the first setpoint, and commands go out at
    control boundaries, so two runs give the same steps bit for bit (solver timings aside)."""
    import asyncio
    import csv

    from offboard.flights.demo import fly_demo

    runs = []
    for k in range(2):
        s = asyncio.run(fly_demo(controller="modified", seed=0, out=tmp_path / str(k), design=design, plots=False,
                                 sim_extra=("--startup", "instant")))  # not about the start-up
        check_summary_against_tlog(s, design)
        with open(tmp_path / str(k) / "steps.csv", newline="") as f:
            rows = [{c: v for c, v in r.items() if c != "solve_time_ms"} for r in csv.DictReader(f)]
        runs.append((s, rows))
    (s0, r0), (s1, r1) = runs
    assert r0 == r1 and len(r0) > 100
    for key in ("tube_phase", "final_error_m", "in_tube_fraction", "violations", "flight_s"):
        assert s0[key] == s1[key], key
