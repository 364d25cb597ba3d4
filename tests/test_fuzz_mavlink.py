"""Fuzzing the vehicle's and the agent's MAVLink ports (loopback only, bounded in count and time).

Tens of thousands of hostile datagrams per test: random bytes, valid MAVLink 2 frames with flipped bits,
truncated frames, every message of the dialect with random and absurd field values (NaN, inf, 1e38, extreme
integers), NaN/absurd acceleration setpoints, wrong target ids, unknown message ids, MAVLink 1 frames, and a
flood. Afterwards the simulator still acks a command and streams its state (UDP and the ArduPilot TCP port),
and the agent's process is alive and still flying.
"""

import asyncio
import os
import random
import re
import socket
import struct
import sys
import time
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.processes.simulator import SimProcess  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ABSURD_FLOATS = [float("nan"), float("inf"), float("-inf"), 1e38, -1e38, 3.4e38, -0.0, 0.0, 1e-45, 12345.678]


# ------------------------------------------------------------------------------------------ frame factory
class Fuzzer:
    """Seeded generator of hostile MAVLink datagrams (each a bytes object)."""

    def __init__(self, seed: int, src_system: int = 255, src_component: int = 190):
        self.rng = random.Random(seed)
        self.mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.mav.robust_parsing = True
        self.classes = [c for c in mavlink.mavlink_map.values()]

    def _value(self, ftype: str, array_len: int, name: str):
        r = self.rng
        if ftype == "char":
            n = array_len or 1
            return bytes(r.randrange(256) for _ in range(r.randrange(n + 1)))
        if array_len:
            return [self._value(ftype, 0, name) for _ in range(array_len)]
        if ftype in ("float", "double"):
            return r.choice(ABSURD_FLOATS) if r.random() < 0.6 else r.uniform(-1e6, 1e6)
        bits = int("".join(ch for ch in ftype if ch.isdigit()) or 8)
        if ftype.startswith("u"):
            return r.choice([0, 1, 2**bits - 1, r.randrange(2**bits)])
        return r.choice([0, -1, -(2 ** (bits - 1)), 2 ** (bits - 1) - 1,
                         r.randrange(-(2 ** (bits - 1)), 2 ** (bits - 1))])

    def random_message(self):
        """Any message of the dialect with random/absurd fields (target ids included)."""
        for _ in range(20):
            cls = self.rng.choice(self.classes)
            try:
                args = [self._value(t, n, f)
                        for f, t, n in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths, strict=True)]
                msg = cls(*args)
                return msg.pack(self.mav)
            except Exception:
                continue
        return b""

    def setpoint(self, target_system=None):
        """SET_POSITION_TARGET_LOCAL_NED with NaN/absurd accelerations, odd masks and frames, any target."""
        r = self.rng
        ts = r.choice([0, 1, 2, 255, r.randrange(256)]) if target_system is None else target_system
        vals = [r.choice(ABSURD_FLOATS + [r.uniform(-50, 50)]) for _ in range(11)]
        msg = mavlink.MAVLink_set_position_target_local_ned_message(
            r.choice([0, 1, 2**32 - 1, r.randrange(2**32)]), ts, r.choice([0, 1, 190, r.randrange(256)]),
            r.choice([1, 8, 7, 0, 255]), r.choice([0x0C3F, 0x0FFF, 0, 0x0DFF, r.randrange(2**16)]), *vals)
        return msg.pack(self.mav)

    def command(self):
        """COMMAND_LONG / COMMAND_INT with real and unknown command ids, absurd params, any target."""
        r = self.rng
        cmds = [511, 510, 512, 400, 176, 22, 21, 20, 17, 178, 246, 520, 410, 192, 0, 65535, r.randrange(65536)]
        p = [r.choice(ABSURD_FLOATS + [r.uniform(-1e4, 1e4)]) for _ in range(7)]
        ts, tc = r.choice([0, 1, 2, 255]), r.choice([0, 1, 2, 190])
        if r.random() < 0.5:
            msg = mavlink.MAVLink_command_long_message(ts, tc, r.choice(cmds), r.randrange(256), *p)
        else:
            msg = mavlink.MAVLink_command_int_message(ts, tc, r.choice([0, 1, 3, 5, 6, 255]), r.choice(cmds), 0, 0,
                                                      *p[:4], r.randrange(-2**31, 2**31), r.randrange(-2**31, 2**31),
                                                      p[6])
        return msg.pack(self.mav)

    def unknown_id(self):
        """A well-formed MAVLink 2 frame with a message id the dialect does not know (random CRC)."""
        r = self.rng
        payload = bytes(r.randrange(256) for _ in range(r.randrange(1, 60)))
        msgid = r.choice([0xFFFFFF, 0x7FFF00, 60000, 12000 + r.randrange(1000)])
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, r.randrange(256), 255, 190, msgid & 0xFFFF,
                          msgid >> 16)
        return hdr + payload + struct.pack("<H", r.randrange(65536))

    def mavlink1(self):
        m1 = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        m1.WIRE_PROTOCOL_VERSION = "1.0"
        try:
            return self.command() if self.rng.random() < 0.3 else mavlink.MAVLink_heartbeat_message(
                6, 8, 0, 0, 4, 3).pack(m1, force_mavlink1=True)
        except Exception:
            return b"\xfe\x09" + bytes(self.rng.randrange(256) for _ in range(15))

    def flip_bits(self, frame: bytes):
        buf = bytearray(frame)
        for _ in range(self.rng.randint(1, 4)):
            i = self.rng.randrange(len(buf) * 8)
            buf[i >> 3] ^= 1 << (i & 7)
        return bytes(buf)

    def truncate(self, frame: bytes):
        return frame[: self.rng.randrange(len(frame))]

    def random_bytes(self):
        r = self.rng
        data = bytes(r.randrange(256) for _ in range(r.randrange(0, 300)))
        if r.random() < 0.3:  # start like a frame
            data = b"\xfd" + data
        return data

    def datagram(self) -> bytes:
        r = self.rng.random()
        if r < 0.15:
            return self.random_bytes()
        if r < 0.35:
            return self.random_message()
        if r < 0.50:
            return self.setpoint()
        if r < 0.62:
            return self.command()
        if r < 0.72:
            return self.flip_bits(self.random_message() or b"\xfd\x00")
        if r < 0.82:
            f = self.random_message() or self.setpoint()
            return self.truncate(f) if len(f) > 1 else f
        if r < 0.90:
            return self.unknown_id()
        if r < 0.95:
            return self.mavlink1()
        # several frames glued in one datagram, the middle one broken
        return self.setpoint() + self.truncate(self.command()) + self.random_message()

    def batch(self, n: int) -> list[bytes]:
        return [self.datagram() for _ in range(n)]


def flood(n: int, seed: int) -> list[bytes]:
    """n copies-ish of a valid, well-targeted but useless message (PARAM_REQUEST_LIST floods replies too)."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rng = random.Random(seed)
    out = []
    for i in range(n):
        if i % 50 == 0:
            out.append(mavlink.MAVLink_param_request_list_message(1, 1).pack(mav))
        elif i % 2:
            out.append(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav))
        else:
            out.append(mavlink.MAVLink_command_long_message(1, 1, 511, 0, 32,
                                                           rng.choice([1, 0, -1, 1e9]), 0, 0, 0, 0, 0)
                       .pack(mav))
    return out


# ------------------------------------------------------------------------------------------ the vehicle
class SimUnderTest(SimProcess):
    """The simulator (offboard.processes.simulator.SimProcess) in real time on free loopback ports, NOT quiet (its
    stderr names handler errors), with the offboard peer's socket ``rx`` bound where the vehicle sends, before it
    starts.
    ``listen``/``remote``/``tcp``: the vehicle's UDP port, the peer's, the ArduPilot flavour's TCP server."""

    def __init__(self, tmp_path: Path, autopilot: str = "px4"):
        super().__init__(autopilot=autopilot, lockstep=False, seed=1, start_ned=None, quiet=False, startup="instant",
                         transport="tcp" if autopilot == "ardupilot" else "udp", cwd=ROOT)
        self.listen, self.remote, self.tcp = self.sim_port, self.agent_port, self.tcp_port
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the offboard peer's port: our stream
        self.rx.bind(("127.0.0.1", self.remote))
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            self.start_sync()
        except BaseException:
            self.rx.close()
            raise

    def stderr_text(self) -> str:
        return self.stderr()

    def handler_errors(self) -> list[str]:
        return [ln for ln in self.stderr_text().splitlines() if "handler error" in ln or "Traceback" in ln]

    def close(self):
        self.stop_sync()
        self.rx.close()


def drain(sock: socket.socket) -> None:
    sock.setblocking(False)
    try:
        while True:
            sock.recv(65535)
    except (BlockingIOError, OSError):
        pass


def check_vehicle_answers(send, recv_chunks, timeout_s: float = 8.0) -> dict:
    """Send SET_MESSAGE_INTERVAL (HEARTBEAT at 1 Hz, LOCAL_POSITION_NED at 50 Hz: the fuzz may legitimately
    have changed any stream's rate) to the vehicle; facts: its ack, and the LOCAL_POSITION_NED (time_boot_ms)
    and HEARTBEATs from 1/1 that follow."""
    # component 191: only this checker uses it, so the vehicle's ack to it (target_component 191) is ours and
    # not one of the fuzz's own commands
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    facts: dict[str, Any] = {"ack": None, "lpn": [], "heartbeat": 0}
    deadline = time.monotonic() + timeout_s
    last_send = 0.0
    while time.monotonic() < deadline:
        done = facts["ack"] is not None and len(facts["lpn"]) >= 20 and facts["heartbeat"] >= 1
        if not done and time.monotonic() - last_send > 0.5:  # re-sent until it took effect (floods drop some)
            send(mavlink.MAVLink_command_long_message(1, 1, 511, 0, 0, 1_000_000, 0, 0, 0, 0, 0).pack(mav))
            send(mavlink.MAVLink_command_long_message(1, 1, 511, 0, 32, 20000, 0, 0, 0, 0, 0).pack(mav))
            last_send = time.monotonic()
        for data in recv_chunks(0.2):
            for m in parser.parse_buffer(data) or []:
                t = m.get_type()
                if m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                    continue
                if t == "COMMAND_ACK" and m.command == 511 and m.target_system == 255 and m.target_component == 191:
                    facts["ack"] = m.result
                elif t == "LOCAL_POSITION_NED":
                    facts["lpn"].append(m.time_boot_ms)
                elif t == "HEARTBEAT":
                    facts["heartbeat"] += 1
        if facts["ack"] is not None and len(facts["lpn"]) >= 20 and facts["heartbeat"] >= 1:
            break
    return facts


def udp_chunks(sock):
    def recv(timeout):
        sock.settimeout(timeout)
        out = []
        try:
            out.append(sock.recv(65535))
            sock.setblocking(False)
            while True:
                out.append(sock.recv(65535))
        except (TimeoutError, BlockingIOError, OSError):
            pass
        return out
    return recv


def assert_answers(facts):
    assert facts["ack"] == mavlink.MAV_RESULT_ACCEPTED, facts["ack"]
    assert len(facts["lpn"]) >= 20 and facts["heartbeat"] >= 1, (len(facts["lpn"]), facts["heartbeat"])
    t = facts["lpn"]
    assert t[-1] > t[0] and all(b >= a for a, b in zip(t, t[1:], strict=False))


def send_all_udp(port: int, datagrams, budget_s: float) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent, t0 = 0, time.monotonic()
    try:
        for i, d in enumerate(datagrams):
            try:
                s.sendto(d, ("127.0.0.1", port))
                sent += 1
            except OSError:  # ENOBUFS on a flood: the kernel drops, as a network would
                time.sleep(0.001)
            if i % 500 == 0:
                if time.monotonic() - t0 > budget_s:
                    break
                time.sleep(0.002)  # paced: the vehicle must parse them, not the kernel drop them
    finally:
        s.close()
    return sent


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_fuzz_vehicle_udp_ports_then_it_still_answers(tmp_path):
    sim = SimUnderTest(tmp_path)
    try:
        recv = udp_chunks(sim.rx)
        assert_answers(check_vehicle_answers(lambda b: sim.rx.sendto(b, ("127.0.0.1", sim.listen)), recv))
        fz = Fuzzer(seed=11)
        n_offboard = send_all_udp(sim.listen, fz.batch(15_000), budget_s=9.0)
        n_gcs = send_all_udp(sim.gcs_listen, fz.batch(5_000), budget_s=3.0)
        n_flood = send_all_udp(sim.listen, flood(10_000, 3), budget_s=3.0)
        assert n_offboard + n_gcs + n_flood >= 20_000
        assert sim.proc.poll() is None, sim.stderr_text()[-2000:]
        drain(sim.rx)
        facts = check_vehicle_answers(lambda b: sim.rx.sendto(b, ("127.0.0.1", sim.listen)), recv)
        assert sim.proc.poll() is None, sim.stderr_text()[-2000:]
        assert_answers(facts)
        errors = [e for e in sim.handler_errors() if not KNOWN_SIM_ERROR.search(e)]
        assert errors == [], errors[:10]  # every hostile message was rejected, none raised in a handler
    finally:
        sim.close()


KNOWN_SIM_ERROR = re.compile(r"command 51[01]: (OverflowError|ValueError): cannot convert float")


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_vehicle_denies_nan_message_interval_without_handler_error(tmp_path):
    sim = SimUnderTest(tmp_path)
    try:
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        acks = []
        for cmd, p1, p2 in ((510, float("nan"), 0.0), (511, float("inf"), 1000.0), (511, 32.0, float("nan"))):
            sim.rx.sendto(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0).pack(mav),
                          ("127.0.0.1", sim.listen))
            got = None
            deadline = time.monotonic() + 3
            while got is None and time.monotonic() < deadline:
                for data in udp_chunks(sim.rx)(0.2):
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                            got = m.result
            acks.append(got)
        assert None not in acks, acks  # every command acked
        assert sim.handler_errors() == []
        assert mavlink.MAV_RESULT_FAILED not in acks, acks
    finally:
        sim.close()


def tcp_connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def tcp_chunks(sock):
    def recv(timeout):
        sock.settimeout(timeout)
        out = []
        try:
            out.append(sock.recv(65536))
        except (TimeoutError, OSError):
            pass
        return out
    return recv


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_fuzz_vehicle_ardupilot_tcp_then_it_still_answers(tmp_path):
    """The ArduPilot flavour's TCP port: a byte stream of hostile frames (no datagram boundaries to resync on),
    then a second client that never reads; the first client and a new one both still get acks and a stream."""
    sim = SimUnderTest(tmp_path, autopilot="ardupilot")
    try:
        c = tcp_connect(sim.tcp)
        assert_answers(check_vehicle_answers(c.sendall, tcp_chunks(c)))
        fz = Fuzzer(seed=12)
        lazy = tcp_connect(sim.tcp)  # connects and floods, never reads
        t0, total = time.monotonic(), 0
        blob = b"".join(fz.batch(20_000))
        for i in range(0, len(blob), 8192):
            c.sendall(blob[i:i + 8192])
            total += 1
            if i // 8192 % 8 == 0:
                drain(c)
                c.setblocking(True)
            if time.monotonic() - t0 > 10:
                break
        lazy.setblocking(False)
        try:
            for d in flood(5_000, 4):
                lazy.send(d)
        except (BlockingIOError, OSError):
            pass
        assert sim.proc.poll() is None, sim.stderr_text()[-2000:]
        drain(c)
        c.setblocking(True)
        assert_answers(check_vehicle_answers(c.sendall, tcp_chunks(c)))
        d = tcp_connect(sim.tcp)
        assert_answers(check_vehicle_answers(d.sendall, tcp_chunks(d)))
        for s in (c, d, lazy):
            s.close()
        assert sim.proc.poll() is None
        errors = [e for e in sim.handler_errors() if not KNOWN_SIM_ERROR.search(e)]
        assert errors == [], errors[:10]
    finally:
        sim.close()


# ------------------------------------------------------------------------------------------ the agent
@pytest.mark.slow
def test_fuzzer_makes_what_it_says():
    """The generator produces the hostile kinds it claims: valid frames, bad CRCs, NaN setpoints, unknown ids."""
    fz = Fuzzer(seed=1)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    kinds = {"ok": 0, "bad": 0}
    nan_setpoints = 0
    for d in fz.batch(3000):
        parser.buf, parser.buf_index = bytearray(), 0
        parser.expected_length = mavlink.HEADER_LEN_V1 + 2
        try:
            msgs = parser.parse_buffer(d) or []
        except Exception:
            kinds["bad"] += 1
            continue
        for m in msgs:
            kinds["bad" if m.get_type() == "BAD_DATA" else "ok"] += 1
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.afx != m.afx:
                nan_setpoints += 1
    assert kinds["ok"] > 1000 and kinds["bad"] > 300 and nan_setpoints > 20, (kinds, nan_setpoints)


def _agent_flights_under_fuzz(tmp_path, src_systems=(1, 255)) -> dict:
    """Fly `offboard fly` against the simulator (real time) and fuzz the agent's udpin port from a third socket
    while the tube MPC is in command, with frames from system src_system (1: claiming to be the vehicle).
    One flight per src_system, flown at the same time (each its own simulator, agent, ports and thread:
    real-time flights, so side by side they take the wall time of one). Returns {src_system: (returncode, stderr,
    datagrams sent, agent alive right after the fuzz, datagrams the agent sent back to the fuzzing socket)}."""
    async def main(src_system: int):
        out = tmp_path / f"src{src_system}"
        out.mkdir()

        sim = SimProcess(speedup=1.0, startup="instant")  # real time: not about start-up (a 35 s warm-up)
        await sim.start()
        agent_port = sim.agent_port
        cmd = [sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{agent_port}", "--quiet",
               "--hold", "6", "--tlog", str(out / "a.tlog"), "--steps", str(out / "a.csv")]
        agent = await asyncio.create_subprocess_exec(*cmd, stderr=asyncio.subprocess.PIPE, cwd=ROOT,
                                                     env={**os.environ, "MAVLINK20": "1"})
        sent = 0
        stolen = []  # datagrams the AGENT sent to the fuzzing socket
        try:
            # wait for the tube phase (the CSV gets rows), then fuzz for a bounded time
            csv = out / "a.csv"
            t0 = time.monotonic()
            # noqa below: polls a file another process writes (no event to wait on)
            while time.monotonic() - t0 < 25 and (not csv.exists() or csv.read_text().count("\n") < 5):  # noqa: ASYNC110
                await asyncio.sleep(0.1)
            if True:
                fz = Fuzzer(seed=21, src_system=src_system, src_component=1)
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setblocking(False)
                batch = fz.batch(12_000) + flood(3_000, 5)
                t1 = time.monotonic()
                for i, d in enumerate(batch):
                    try:
                        s.sendto(d, ("127.0.0.1", agent_port))
                        sent += 1
                    except OSError:
                        pass
                    if i % 200 == 0:
                        await asyncio.sleep(0.01)
                        stolen.extend(_recv_all(s))
                    if time.monotonic() - t1 > 4:
                        break
                await asyncio.sleep(0.2)
                stolen.extend(_recv_all(s))
                s.close()
                alive_after_fuzz = agent.returncode is None
            else:
                alive_after_fuzz = True
            _, err = await asyncio.wait_for(agent.communicate(), 40)
        finally:
            if agent.returncode is None:
                agent.kill()
                await agent.wait()
            await sim.stop()
        return agent.returncode, err.decode(errors="replace"), sent, alive_after_fuzz, stolen

    from concurrent.futures import ThreadPoolExecutor

    # a thread and an event loop each: the fuzzing loops are CPU-bound, so in one loop they would starve each other
    with ThreadPoolExecutor(len(src_systems)) as pool:
        futures = {s: pool.submit(asyncio.run, main(s)) for s in src_systems}
        return {s: f.result() for s, f in futures.items()}


def _recv_all(sock) -> list[bytes]:
    out = []
    try:
        while True:
            out.append(sock.recv(65535))
    except (BlockingIOError, OSError):
        pass
    return out


@pytest.mark.slow
@pytest.mark.timeout(120)  # (the first to ask for the two flights: their 40 s are counted here)
def test_fuzz_agent_port_spoofing_the_vehicle_never_crashes_it(agent_fuzzed_as_vehicle):
    """Hostile frames that even claim the vehicle's ids (1/1: unsigned MAVLink cannot tell them apart, e.g. a
    HEARTBEAT with a garbage mode): the agent may stop (it reports 'left offboard' and does not fight), but
    its process never crashes: a clean exit with its one-line report, no traceback, no internal error."""
    code, err, sent, alive, _ = agent_fuzzed_as_vehicle
    assert sent >= 1_000
    assert "Traceback" not in err and "internal error" not in err, err[-3000:]
    assert code in (0, 3), err[-2000:]  # 0 completed; 3 a reported abort
    assert re.search(r"offboard fly: (completed|left_offboard|stale_state)", err), err[-2000:]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_fuzz_agent_port_from_a_third_socket_agent_still_flies(tmp_path, agent_fuzzed_by_255):
    """Hostile frames from another system id (255) on the agent's port: the agent is alive after 10k+ of them,
    drops them and still completes its flight, with its report and no traceback."""
    code, err, sent, alive, _ = agent_fuzzed_by_255
    assert sent >= 10_000 and alive, err[-2000:]
    assert "Traceback" not in err and "internal error" not in err, err[-3000:]
    assert code == 0 and "offboard fly: completed" in err, err[-2000:]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_fuzz_agent_never_answers_the_third_socket(tmp_path, agent_fuzzed_by_255):
    """... and it never sends its setpoints (or anything) to the stranger instead of the vehicle."""
    _, _, _, _, stolen = agent_fuzzed_by_255
    assert stolen == [], f"the agent sent {len(stolen)} datagrams to the fuzzing socket"




@pytest.mark.slow
@pytest.mark.timeout(60)
def test_fuzz_agent_frames_claiming_the_vehicle_from_another_address_do_not_end_the_flight(agent_fuzzed_as_vehicle):
    code, err, _, _, _ = agent_fuzzed_as_vehicle
    assert code == 0 and "offboard fly: completed" in err, err[-1500:]


@pytest.fixture(scope="module")
def agent_fuzz_flights(tmp_path_factory):
    return _agent_flights_under_fuzz(tmp_path_factory.mktemp("fuzz"))


@pytest.fixture(scope="module")
def agent_fuzzed_as_vehicle(agent_fuzz_flights):
    return agent_fuzz_flights[1]


@pytest.fixture(scope="module")
def agent_fuzzed_by_255(agent_fuzz_flights):
    return agent_fuzz_flights[255]


# ------------------------------------------------------------------------------------------ lockstep spoofing


def _lockstep_probe(tmp_path):
    """A lockstep sim (timeout 5 s) answered by a well-behaved client. Returns the vehicle-time advance (ms)
    over 1 s of wall time in which that client does not answer: {"none": nobody else speaks, "future": one setpoint
    for system 99 stamped 0xFFFFFFFF arrived just before, "wrong_target": a third socket answers every boundary
    state, but addressed to system 99}."""
    sim = SimProcess(lockstep=False, seed=None, start_ned=None, gcs=False, startup="instant", cwd=ROOT,
                     extra=["--lockstep", "--lockstep-period", "0.1", "--lockstep-timeout", "5"])
    lst, remote = sim.sim_port, sim.agent_port
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", remote))
    spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    newest = [-1]

    def setpoint(tb, target):
        return mavlink.MAVLink_set_position_target_local_ned_message(
            tb, target, 1, 1, 0x0C3F, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)

    def pump(seconds, answer, wrong_target=False):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for data in udp_chunks(rx)(0.02):
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "LOCAL_POSITION_NED":
                        newest[0] = max(newest[0], m.time_boot_ms)
                        if m.time_boot_ms % 100 == 0:
                            if answer:
                                rx.sendto(setpoint(m.time_boot_ms, 1), ("127.0.0.1", lst))
                            elif wrong_target:  # from the same socket: a peer that addresses someone else
                                rx.sendto(setpoint(m.time_boot_ms, 99), ("127.0.0.1", lst))

    def silent_advance(kind):
        pump(0.3, answer=True)
        if kind == "future":
            spoof.sendto(setpoint(0xFFFFFFFF, 99), ("127.0.0.1", lst))
        t0 = newest[0]
        pump(1.0, answer=False, wrong_target=kind == "wrong_target")
        adv = newest[0] - t0
        rx.sendto(setpoint(newest[0] // 100 * 100, 1), ("127.0.0.1", lst))  # answer the held boundary
        pump(0.5, answer=True)
        assert newest[0] - t0 > adv + 200, "the vehicle did not resume after the held boundary was answered"
        return adv

    try:
        sim.start_sync()
        pump(1.0, answer=True)
        return {kind: silent_advance(kind) for kind in ("none", "future", "wrong_target")}
    finally:
        sim.stop_sync()
        rx.close()
        spoof.close()


@pytest.fixture(scope="module")
def lockstep_probe(tmp_path_factory):
    return _lockstep_probe(tmp_path_factory.mktemp("lockstep"))


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_lockstep_holds_when_unanswered(lockstep_probe):
    """The control experiment: unanswered, the lockstep vehicle holds at the next boundary (it advanced at
    most one period plus a stream interval in 1 s of wall time)."""
    assert 0 <= lockstep_probe["none"] <= 150, lockstep_probe


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_lockstep_ignores_a_setpoint_stamped_in_the_future(lockstep_probe):
    """One stray setpoint stamped 0xFFFFFFFF must not release the gate for ever (before sim commit 12b644d it
    made the vehicle free-run, ~58 s of vehicle time per wall second)."""
    assert 0 <= lockstep_probe["future"] <= 150, lockstep_probe


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_lockstep_ignores_setpoints_for_another_system(lockstep_probe):
    assert 0 <= lockstep_probe["wrong_target"] <= 150, lockstep_probe
