"""A killed run keeps its logs ("Logs and CSVs are flushed as they are written, so a killed run keeps
everything up to the kill").

`offboard fly` (against a simulator behind a recording UDP relay) and `offboard demo` are SIGKILLed mid-flight,
at once after a new steps.csv row appears (the agent has just answered the state of that row). Then:
- steps.csv: every row complete (all columns, parseable, newline-terminated), time_boot_ms increasing;
- flight.tlog (read with pymavlink's mavutil.mavlink_connection): parses, and holds every state the CSV
  answered and every setpoint the agent sent for it; for `fly`, every frame the relay saw the agent send or
  receive up to shortly before the kill is in the tlog.
"""

import asyncio
import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from conftest import free_port  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from offboard.logs import STEP_FIELDS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def read_tlog_frames(path):
    """[(timestamp_s, type, src_system, time_boot_ms or None, raw bytes)] with pymavlink's own tlog reader."""
    m = mavutil.mavlink_connection(str(path))
    out = []
    try:
        while True:
            msg = m.recv_match()
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            out.append((msg._timestamp, msg.get_type(), msg.get_srcSystem(), getattr(msg, "time_boot_ms", None),
                        bytes(msg.get_msgbuf())))
    finally:
        m.close()
    return out


def check_csv_complete(path) -> list[int]:
    text = Path(path).read_text()
    assert text.endswith("\n"), "the last CSV row is cut"
    rows = list(csv.reader(text.splitlines()))
    assert rows[0] == STEP_FIELDS
    for r in rows[1:]:
        assert len(r) == len(STEP_FIELDS), r
        int(r[0])
        [float(v) for v in r[3:]]
    t = [int(r[0]) for r in rows[1:]]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    return t


def wait_new_row_then_kill(proc, csv_path: Path, min_rows: int, timeout_s: float = 40.0) -> float:
    """Poll steps.csv; as soon as it has min_rows data rows and a new one appears, SIGKILL proc. Returns the
    wall time (time.time()) of the kill."""
    deadline = time.monotonic() + timeout_s
    seen = -1
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended before it could be killed"
        try:
            n = csv_path.read_bytes().count(b"\n") - 1
        except FileNotFoundError:
            n = -1
        if n >= min_rows and seen >= 0 and n > seen:
            t = time.time()
            proc.send_signal(signal.SIGKILL)
            proc.wait(5)
            return t
        if n >= min_rows:
            seen = n
        time.sleep(0.001)
    raise AssertionError("no steps.csv rows in time")


class Relay:
    """A recording UDP relay: sim <-> relay <-> agent (udpin). Records (time.time(), direction, datagram)."""

    def __init__(self, agent_port: int):
        self.agent = ("127.0.0.1", agent_port)
        self.sock_sim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the sim sends here
        self.sock_sim.bind(("127.0.0.1", 0))
        self.port = self.sock_sim.getsockname()[1]
        self.sock_agent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # we talk to the agent from here
        self.sock_agent.bind(("127.0.0.1", 0))
        self.sim_addr = None
        self.log: list[Any] = []
        self._stop = False

    def run(self):
        import selectors

        sel = selectors.DefaultSelector()
        sel.register(self.sock_sim, selectors.EVENT_READ)
        sel.register(self.sock_agent, selectors.EVENT_READ)
        while not self._stop:
            for key, _ in sel.select(0.05):
                try:
                    data, addr = key.fileobj.recvfrom(65535)
                except OSError:
                    continue
                if key.fileobj is self.sock_sim:
                    self.sim_addr = addr
                    self.log.append((time.time(), "to_agent", data))
                    self.sock_agent.sendto(data, self.agent)
                elif self.sim_addr is not None:
                    self.log.append((time.time(), "from_agent", data))
                    try:
                        self.sock_sim.sendto(data, self.sim_addr)
                    except OSError:
                        pass

    def close(self):
        self._stop = True
        self.sock_sim.close()
        self.sock_agent.close()


def frames_of(datagrams):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    out = []
    for t, d, data in datagrams:
        for m in p.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                out.append((t, d, bytes(m.get_msgbuf())))
    return out


def _fly_killed(tmp_path):
    """`offboard fly` in real time against `python -m sim` through the relay, SIGKILLed in the tube phase."""
    import threading

    from offboard.processes.simulator import SimProcess

    agent_port = free_port()
    relay = Relay(agent_port)
    th = threading.Thread(target=relay.run, daemon=True)
    th.start()

    async def start_sim():
        sim = SimProcess(agent_port=relay.port, speedup=1.0, startup="instant")  # not about start-up
        await sim.start()
        return sim

    loop = asyncio.new_event_loop()
    sim = loop.run_until_complete(start_sim())
    tlog, steps = tmp_path / "fly.tlog", tmp_path / "fly.csv"
    agent = subprocess.Popen([sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{agent_port}",
                              "--quiet", "--hold", "20", "--tlog", str(tlog), "--steps", str(steps)],
                             cwd=ROOT, stderr=subprocess.DEVNULL, env={**os.environ, "MAVLINK20": "1"})
    try:
        t_kill = wait_new_row_then_kill(agent, steps, min_rows=20)
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        relay.close()
        th.join(2)
        loop.run_until_complete(sim.stop())
        loop.close()
    return tlog, steps, relay.log, t_kill


@pytest.fixture(scope="module")
def fly_killed(tmp_path_factory):
    return _fly_killed(tmp_path_factory.mktemp("flykill"))


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_killed_fly_keeps_complete_csv_and_a_parseable_tlog(fly_killed):
    tlog, steps, relay_log, t_kill = fly_killed
    t = check_csv_complete(steps)
    assert len(t) >= 21
    frames = read_tlog_frames(tlog)
    assert len(frames) > 100  # the flight up to take-off and a few tube steps is there
    types = {f[1] for f in frames}
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"} <= types
    # everything in the CSV's first rows (older than the tlog's flush period) is in the tlog
    sent = {f[3] for f in frames if f[1] == "SET_POSITION_TARGET_LOCAL_NED" and f[2] == 255}
    assert set(t[:10]) <= sent


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_killed_fly_tlog_holds_everything_up_to_the_kill(fly_killed):
    tlog, steps, relay_log, t_kill = fly_killed
    t = check_csv_complete(steps)
    frames = read_tlog_frames(tlog)
    states = {f[3] for f in frames if f[1] == "LOCAL_POSITION_NED"}
    sent = {f[3] for f in frames if f[1] == "SET_POSITION_TARGET_LOCAL_NED" and f[2] == 255}
    missing = [tb for tb in t if tb not in states or tb not in sent]
    assert missing == [], f"{len(missing)} of {len(t)} CSV steps have no state/setpoint in the tlog: {missing[:5]}"
    in_tlog = {f[4] for f in frames}
    wire = frames_of(relay_log)
    # frames relayed before the agent's socket was open are lost on the wire, not by the agent: start at the
    # first relayed frame that the agent logged, with the 10 after it (one frame alone can match by chance: a
    # constant message such as SYS_STATUS repeats byte for byte when its sequence number wraps)
    first = next(i for i in range(len(wire)) if all(f[2] in in_tlog for f in wire[i:i + 10]))
    relayed = [f for f in wire[first:] if f[0] < t_kill - 0.02]
    lost = [f for f in relayed if f[2] not in in_tlog]
    assert lost == [], f"{len(lost)} of {len(relayed)} frames on the wire before the kill are not in the tlog"


@pytest.fixture(scope="module")
def demo_killed(tmp_path_factory):
    """`offboard demo` (lockstep) SIGKILLed in its tube phase; the simulator it started is checked 2 s later
    (and ended by pid if it is still there: a process this test started, through the demo)."""
    out = tmp_path_factory.mktemp("demokill") / "demo"
    demo = subprocess.Popen([sys.executable, "-m", "offboard", "demo", "--out", str(out), "--no-plots",
                             "--duration", "30"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "MAVLINK20": "1"})
    sim_pids = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not sim_pids:
            sim_pids = _children(demo.pid)
            time.sleep(0.05)
        wait_new_row_then_kill(demo, out / "steps.csv", min_rows=20)
        time.sleep(2.0)
        leaked = [p for p in sim_pids if _alive(p)]
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
        for p in sim_pids:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
    return out, sim_pids, leaked


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_killed_demo_keeps_complete_csv_and_a_parseable_tlog(demo_killed):
    out, sim_pids, _ = demo_killed
    assert sim_pids, "the demo's simulator child was not seen"
    t = check_csv_complete(out / "steps.csv")
    assert len(t) >= 21
    frames = read_tlog_frames(out / "flight.tlog")
    types = {f[1] for f in frames}
    assert len(frames) > 100 and {"HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_LONG"} <= types


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_killed_demo_tlog_holds_every_step_of_the_csv(demo_killed):
    out, _, _ = demo_killed
    t = check_csv_complete(out / "steps.csv")
    frames = read_tlog_frames(out / "flight.tlog")
    states = {f[3] for f in frames if f[1] == "LOCAL_POSITION_NED"}
    sent = {f[3] for f in frames if f[1] == "SET_POSITION_TARGET_LOCAL_NED" and f[2] == 255}
    missing = [tb for tb in t if tb not in states or tb not in sent]
    assert missing == [], f"{len(missing)} of {len(t)} CSV steps have no state/setpoint in the tlog: {missing[:5]}"




@pytest.mark.slow
@pytest.mark.timeout(90)
def test_killed_demo_simulator_exits_too(demo_killed):
    _, sim_pids, leaked = demo_killed
    assert sim_pids and leaked == [], f"simulator pid(s) {leaked} still alive 2 s after the kill"


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"
