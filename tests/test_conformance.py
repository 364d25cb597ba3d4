"""Conformance: the same end-to-end flight, `offboard fly` with its defaults from boot through take-off, the tube
phase and landing, exit 0, 0 constraint violations in the vehicle's own telemetry, with both controllers,
against any endpoint:

  bundled-*  the bundled vehicle (`python -m sim`, start-up realism on, lockstep), always (CI);
  sitl-*     a real SITL, when TUBEFLIGHT_PX4_SITL / TUBEFLIGHT_ARDUCOPTER_SITL name a shell command that starts a
             FRESH one (the test runs it, then `offboard fly` right after it, as a user would), connecting to
             udpin:0.0.0.0:14540 / tcp:127.0.0.1:5760 unless TUBEFLIGHT_PX4_URL / TUBEFLIGHT_ARDUCOPTER_URL say
             otherwise. Both autopilots bind 0.0.0.0, so these run only inside a loopback-only network
             namespace (`unshare -n`, then `ip link set lo up`, then pytest): skipped anywhere else.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SITL = {
    "px4": ("TUBEFLIGHT_PX4_SITL", "TUBEFLIGHT_PX4_URL", "udpin:0.0.0.0:14540"),
    "ardupilot": ("TUBEFLIGHT_ARDUCOPTER_SITL", "TUBEFLIGHT_ARDUCOPTER_URL", "tcp:127.0.0.1:5760"),
}


def loopback_only() -> tuple[bool, list[str]]:
    """Only `lo` in this process's network namespace, from /proc/self/net/dev (per namespace; /sys/class/net
    still lists the host's interfaces after a bare `unshare -n`, as sysfs keeps the namespace it was mounted in)."""
    try:
        with open("/proc/self/net/dev") as f:
            names = sorted(line.split(":", 1)[0].strip() for line in f.readlines()[2:] if ":" in line)
    except OSError:
        return False, []
    return names == ["lo"], names


def fly_cmd(url: str, controller: str, tmp_path: Path, extra=()) -> list[str]:
    return [sys.executable, "-m", "offboard", "fly", "--connect", url, "--controller", controller, "--json", "--quiet",
            "--tlog", str(tmp_path / "flight.tlog"), "--steps", str(tmp_path / "steps.csv"), *extra]


def recount_state_violations(s: dict, tlog: Path) -> tuple[int, int, float]:
    """From the flight's tlog, independently of the agent: the vehicle's LOCAL_POSITION_NED samples stamped in the
    tube phase, how many lie outside the summary's X (NED), and the worst excursion beyond it."""
    from offboard.logs import read_tlog

    lo, hi = np.array(s["X_ned"]["lower"]), np.array(s["X_ned"]["upper"])
    t0, t1 = s["tube_phase"]["start_boot_ms"], s["tube_phase"]["end_boot_ms"]
    S = np.array([[m.x, m.y, m.z, m.vx, m.vy, m.vz] for m in read_tlog(tlog, ["LOCAL_POSITION_NED"])
                  if m.get_srcSystem() != 255 and t0 <= m.time_boot_ms <= t1]).reshape(-1, 6)
    beyond = np.maximum(lo - S, S - hi).max(axis=1, initial=-np.inf)
    return len(S), int(np.sum(beyond > 1e-4)), float(beyond.max(initial=0.0))


def check_flight(rc: int, out: str, err: str, tlog: Path, *, guaranteed: bool = True) -> dict:
    """The flight completed, every setpoint stayed in U, and the state constraint: with ``guaranteed`` (a scenario
    whose tube holds on this vehicle) no LOCAL_POSITION_NED sample outside X; without it (the paper's W, which has
    no term for a real autopilot's attitude loop and estimator, so its tube is not held there) samples outside X are
    possible, and then the summary must say how many, as the tlog recounts them, in its closing line."""
    assert rc == 0, err[-3000:]
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, out
    s = json.loads(lines[0])
    assert s["outcome"] == "completed", s["message"]
    assert s["tube_phase"]["start_boot_ms"] is not None and s["tube_phase"]["steps"] > 0
    assert s["time_to_ready_s"] is not None and s["arming_tries"] >= 1 and not s["picked_up_airborne"]
    assert s["telemetry_samples"]["state"] > 0 and s["telemetry_samples"]["input"] > 0
    assert s["violations"]["input"] == 0, s  # u is clipped into U whatever the tube does
    n, outside, worst = recount_state_violations(s, tlog)
    assert (n, outside) == (s["telemetry_samples"]["state"], s["violations"]["state"]), (n, outside, s["violations"])
    s["worst_beyond_X"] = worst
    if guaranteed or s["tube"]["tube_held"]:
        assert outside == 0, s
    elif outside:
        assert s["outcome_line"].endswith(f"X violated on {outside} of {n} state samples"), s["outcome_line"]
    return s


@pytest.mark.slow
@pytest.mark.timeout(240)
# each flavour's boot-to-landing sequence once, each controller once (the controllers' flights against both
# flavours are tests/test_demo.py's and tests/test_demo_ardupilot.py's)
@pytest.mark.parametrize("autopilot,controller", [("px4", "tube"), ("ardupilot", "modified")])
def test_bundled_vehicle_boot_to_landing(tmp_path, autopilot, controller, sim_process):
    async def main():
        sim = sim_process(autopilot=autopilot, transport="tcp" if autopilot == "ardupilot" else "udp")
        await sim.start()
        try:
            p = await asyncio.create_subprocess_exec(*fly_cmd(sim.url, controller, tmp_path, ("--hold", "5")),
                                                     stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
                                                     cwd=ROOT, env={**os.environ, "MAVLINK20": "1"})
            out, err = await asyncio.wait_for(p.communicate(), 200)
            return p.returncode, out.decode(), err.decode()
        finally:
            await sim.stop()

    s = check_flight(*asyncio.run(main()), tmp_path / "flight.tlog")
    assert s["autopilot"] == autopilot
    assert s["ready_boot_s"] > 30  # the bundled vehicle's estimator warm-up, as the real autopilots'


def fly_real_sitl(tmp_path: Path, autopilot: str, controller: str, extra=(), *, guaranteed: bool = True) -> dict:
    """Start a fresh real SITL (the command TUBEFLIGHT_<AUTOPILOT>_SITL names), fly `offboard fly` against it right
    after, stop it, and return the checked summary; skip when no SITL is named or the namespace is not
    loopback-only."""
    var, url_var, default_url = SITL[autopilot]
    cmd = os.environ.get(var)
    if not cmd:
        pytest.skip(f"{var} is not set: name a shell command that starts a fresh {autopilot} SITL to fly against it")
    ok, names = loopback_only()
    if not ok:
        pytest.skip(f"not in a loopback-only network namespace (interfaces: {', '.join(names) or 'none'}): the SITL "
                    "binds 0.0.0.0; run the tests inside `unshare -n` with `ip link set lo up`")
    url = os.environ.get(url_var, default_url)
    with real_sitl_turn():
        return _fly_real_sitl(tmp_path, cmd, url, autopilot, controller, extra, guaranteed)


@contextlib.contextmanager
def real_sitl_turn():
    """One real SITL at a time on this machine, whatever the pytest-xdist workers: two would fight over the same
    ports (PX4's 14540/14580, ArduCopter's 5760) and cores. An exclusive lock on a file in the temporary folder."""
    with open(Path(tempfile.gettempdir()) / "tubeflight-real-sitl.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _fly_real_sitl(tmp_path: Path, cmd: str, url: str, autopilot: str, controller: str, extra, guaranteed: bool):
    log = open(tmp_path / "sitl.log", "wb")
    sitl = subprocess.Popen(cmd, shell=True, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            cwd=tmp_path)
    try:
        time.sleep(0.5)  # the agent right after the autopilot, as a user would start them
        assert sitl.poll() is None, (tmp_path / "sitl.log").read_text(errors="replace")[-2000:]
        p = subprocess.run(fly_cmd(url, controller, tmp_path, ("--ready-timeout", "240", *extra)),
                           capture_output=True, text=True, timeout=560, cwd=ROOT, env={**os.environ, "MAVLINK20": "1"})
    finally:
        try:
            os.killpg(sitl.pid, signal.SIGTERM)
            sitl.wait(10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(sitl.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            sitl.wait(10)
        log.close()
    s = check_flight(p.returncode, p.stdout, p.stderr, tmp_path / "flight.tlog", guaranteed=guaranteed)
    assert s["autopilot"] == autopilot
    print(json.dumps({k: s[k] for k in ("time_to_ready_s", "ready_boot_s", "arming_tries", "in_tube_fraction",
                                        "final_error_m", "violations", "worst_beyond_X", "outcome_line",
                                        "refusals")}))
    return s


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("controller", ["tube", "modified"])
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_real_sitl_boot_to_landing(tmp_path, autopilot, controller):
    """The paper's scenario on a real autopilot: boot to landing with nothing changed but the endpoint. Its W does
    not cover the autopilot's attitude loop and estimator (the tube is not held), so X is not guaranteed: a PX4 SIH
    flight of ModifiedTubeMPC once reached 1.045 m/s against v <= 1 on 36 of 505 samples, and said so."""
    fly_real_sitl(tmp_path, autopilot, controller, guaranteed=False)


RECORDED = ROOT.parent / "shared" / "flights" / "arducopter-4.7-sitl"


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("controller", ["tube", "modified"])
def test_real_arducopter_holds_the_tube_identified_from_its_recorded_flight(tmp_path, controller):
    """The whole honest loop on a real autopilot: identify the ArduCopter model, W and E from a recorded ArduCopter
    SITL flight (its tlog and DataFlash log), design on the paper's geometry with K poles (0.85, 0.75) (the slowest
    the identify report asks for), then fly a fresh ArduCopter SITL with that scenario: every step in the tube,
    no violation (with the paper's double integrator the same flight is in the tube on about 2 % of its steps)."""
    if not os.environ.get(SITL["ardupilot"][0]):
        pytest.skip(f"{SITL['ardupilot'][0]} is not set: name a shell command that starts a fresh ArduCopter SITL")
    if not (RECORDED / "doublets.tlog").exists():
        pytest.skip(f"no recorded ArduCopter flight in {RECORDED}")
    import lzma
    import shutil

    with lzma.open(RECORDED / "doublets.BIN.xz") as src, open(tmp_path / "doublets.BIN", "wb") as dst:
        shutil.copyfileobj(src, dst)
    base = (ROOT / "offboard" / "scenarios" / "paper.toml").read_text()
    assert "k_poles = [0.7, 0.6]" in base
    (tmp_path / "base.toml").write_text(base.replace("k_poles = [0.7, 0.6]", "k_poles = [0.85, 0.75]", 1))
    scenario = tmp_path / "arducopter.toml"
    r = subprocess.run([sys.executable, "-m", "offboard", "identify", str(RECORDED / "doublets.tlog"),
                        str(tmp_path / "doublets.BIN"), "--same-flight", "--base", str(tmp_path / "base.toml"),
                        "--out", str(scenario)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0 and "design: ACCEPTED" in r.stdout, (r.stdout + r.stderr)[-3000:]
    s = fly_real_sitl(tmp_path, "ardupilot", controller, ("--scenario", str(scenario)))
    assert s["tube"]["in_tube_fraction"] == 1.0 and s["tube"]["outside_tube"] == 0, s["tube"]
    # the one-step residuals against the identified W: the share inside is reported; most must be inside
    assert s["tube"]["residual_outside_W_fraction"] <= 0.05, s["tube"]
