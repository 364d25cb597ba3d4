"""Processes and ports: the `offboard sim` wrapper never leaves its simulator running as an orphan, and a busy UDP
port is one line, exit 2, naming the address and the process that holds it (real processes, real sockets on
127.0.0.1)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT))}


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid:
            out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return False


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG and /proc are Linux")
@pytest.mark.timeout(180)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL, signal.SIGHUP], ids=["SIGTERM", "SIGKILL", "SIGHUP"])
def test_killing_the_offboard_sim_wrapper_stops_the_simulator(sig):
    wrapper = subprocess.Popen(
        [sys.executable, "-m", "offboard", "sim", "--udp-listen", f"127.0.0.1:{free_port()}",
         "--udp-remote", f"127.0.0.1:{free_port()}", "--gcs-listen", "off", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT, env=ENV)
    child = None
    try:
        assert wrapper.stdout.readline().startswith("sim ready")
        kids = _children(wrapper.pid)
        assert len(kids) == 1, kids
        child = kids[0]
        wrapper.send_signal(sig)
        wrapper.wait(timeout=15)
        assert _wait_gone(child, 15), f"the simulator (pid {child}) runs on after the wrapper got {sig.name}"
    finally:
        if wrapper.poll() is None:
            wrapper.kill()
            wrapper.wait()
        if child is not None and _alive(child):
            os.kill(child, signal.SIGKILL)


def _hold_udp_port() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _one_line(r):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, (r.returncode, r.stderr)
    return lines[0]


@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize("flag", ["--udp-listen", "--gcs-listen"])
def test_simulator_on_a_busy_udp_port_names_the_address_and_its_user(flag):
    busy = _hold_udp_port()
    try:
        port = busy.getsockname()[1]
        argv = [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{free_port()}",
                "--gcs-listen", f"127.0.0.1:{free_port()}", "--quiet", flag, f"127.0.0.1:{port}"]
        r = subprocess.run(argv, capture_output=True, text=True, timeout=80, cwd=ROOT, env=ENV)
    finally:
        busy.close()
    line = _one_line(r)
    assert f"udp 127.0.0.1:{port} is already in use" in line, line
    if sys.platform.startswith("linux"):
        assert f"by pid {os.getpid()} (" in line, line  # this test process holds it


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_agent_udpin_on_a_busy_port_names_the_address_and_its_user(tmp_path):
    busy = _hold_udp_port()
    try:
        port = busy.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{port}", "--quiet"],
                           capture_output=True, text=True, timeout=80, cwd=tmp_path, env=ENV)
    finally:
        busy.close()
    line = _one_line(r)
    assert line.startswith("offboard fly: ") or "--connect" in line, line
    assert f"udp 127.0.0.1:{port} is already in use" in line and "--connect" in line, line
    if sys.platform.startswith("linux"):
        assert f"by pid {os.getpid()} (" in line, line


def test_port_owner_finds_udp_and_tcp_holders_and_says_nothing_when_free():
    from offboard.processes.children import port_owner

    u = _hold_udp_port()
    t = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    t.bind(("127.0.0.1", 0))
    t.listen(1)
    try:
        me = f"pid {os.getpid()} ("
        if sys.platform.startswith("linux"):
            assert port_owner("udp", "127.0.0.1", u.getsockname()[1]).startswith(me)
            assert port_owner("udp", "0.0.0.0", u.getsockname()[1]).startswith(me)  # a wildcard bind collides too
            assert port_owner("tcp", "127.0.0.1", t.getsockname()[1]).startswith(me)
        free = free_port()
        assert port_owner("udp", "127.0.0.1", free) == ""
    finally:
        u.close()
        t.close()
