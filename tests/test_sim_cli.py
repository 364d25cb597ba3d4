"""`python -m sim` / `offboard sim`: options, the ready line, clean exits, bad input, the import walls."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from conftest import free_port
from test_sim_mavlink_support import REPO, Client, SimProcess


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _ports() -> list[str]:
    return ["--udp-listen", f"127.0.0.1:{free_port()}", "--udp-remote", f"127.0.0.1:{free_port()}",
            "--gcs-listen", "off"]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_duration_exits_zero_after_the_ready_line():
    out = _run("-m", "sim", *_ports(), "--duration", "0.5", "--speedup", "20", "--quiet")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith("sim ready: px4 instance 0 sysid 1")
    assert "offboard udp listen 127.0.0.1:" in lines[0] and "speedup 20" in lines[0]


@pytest.mark.slow
@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_the_vehicle_cleanly(sig):
    sim = SimProcess("--speedup", "4")
    c = Client(sim.remote_port)
    assert c.heartbeat() is not None
    assert sim.stop(sig) == 0
    assert "stopped at t=" in sim.stderr()
    c.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("bad, fragment", [
    (["--speedup", "0"], "--speedup"),
    (["--udp-listen", "localhost:notaport"], "--udp-listen"),
    (["--start-ned", "1,2"], "--start-ned"),
    (["--wall-accel", "0.25"], "--wall-point"),
    (["--lockstep", "--lockstep-period", "0.0005"], "--lockstep-period"),
    (["--vehicle", "no-such-vehicle"], "vehicle"),
])
def test_bad_options_say_what_is_wrong_in_one_line(bad, fragment):
    out = _run("-m", "sim", *_ports(), *bad, "--duration", "0.1")
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert fragment in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_port_in_use_is_a_clear_error():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 0)
        port = s.getsockname()[1]
        out = _run("-m", "sim", "--udp-listen", f"127.0.0.1:{port}", "--gcs-listen", "off", "--duration", "0.1")
    assert out.returncode == 2 and "Traceback" not in out.stderr and "free ports" in out.stderr


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_offboard_sim_runs_the_simulator_with_the_same_options():
    out = _run("-m", "offboard", "sim", *_ports(), "--duration", "0.3", "--speedup", "20", "--quiet")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("sim ready: px4")
    helped = _run("-m", "offboard", "sim", "--help")
    assert helped.returncode == 0 and "--lockstep" in helped.stdout and "--wall-point" in helped.stdout
    bad = _run("-m", "offboard", "sim", "--speedup", "-1")
    assert bad.returncode == 2 and "--speedup" in bad.stderr


def test_sim_and_offboard_never_import_each_other():
    code = ("import sys, sim.__main__, sim.vehicle.vehicle, sim.vehicle.fleet, sim.truth.mqtt, sim.truth.csv_log; "
            "bad = [m for m in sys.modules if m == 'offboard' or m.startswith('offboard.')]; "
            "assert not bad, bad")
    assert _run("-c", code).returncode == 0
    code = ("import sys, offboard.commands.sim; "
            "bad = [m for m in sys.modules if m == 'sim' or m.startswith('sim.')]; assert not bad, bad")
    assert _run("-c", code).returncode == 0


def test_instance_offsets_the_default_ports_and_system_id():
    from sim.vehicle.config import SimConfig

    c = SimConfig(instance=2).resolved()
    assert c.udp_listen == ("127.0.0.1", 14582) and c.udp_remote == ("127.0.0.1", 14542)
    assert c.gcs_listen == ("127.0.0.1", 18572) and c.gcs_remote == ("127.0.0.1", 14550)
    assert c.system_id == 3 and c.tcp_enabled is False
    a = SimConfig(instance=2, autopilot="ardupilot").resolved()
    assert a.tcp == ("127.0.0.1", 5780) and a.tcp_enabled is True


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_disturbance_flags_reach_the_physics():
    """A wall 0.8 m to the west pulls a vehicle that is commanded zero acceleration toward it (lockstep)."""
    args = ("--lockstep", "--start-ned", "0,0,-2", "--wall-point", "0,-0.8,0", "--wall-normal", "0,1,0",
            "--wall-accel", "2.0", "--wall-decay", "0.5", "--quiet")
    with SimProcess(*args) as sim:
        c = Client(sim.remote_port)
        east = []
        for i in range(25):
            m = c.recv("LOCAL_POSITION_NED", 10, cond=lambda p: p.time_boot_ms % 100 == 0)
            east.append(m.y)
            c.accel(0.0, 0.0, 0.0, time_boot_ms=m.time_boot_ms)
            if i == 1:
                c.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)  # offboard: nothing holds it
        assert east[-1] < -0.1 and east[-1] < east[5]
        c.close()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_offboard_sim_forwards_sigterm_and_exits_zero():
    proc = subprocess.Popen([sys.executable, "-m", "offboard", "sim", *_ports(), "--quiet"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("sim ready")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        assert "stopped at t=" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
