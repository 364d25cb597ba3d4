"""The bundled vehicle's start-up realism (`--startup realistic`, the default), seen by a real pymavlink client over
UDP or TCP on 127.0.0.1 against the real `python -m sim` process, in lockstep where it can be (so that a warm-up of
tens of vehicle seconds passes in about a second of wall time):

- arming refused during the estimator warm-up with the autopilot's own result and text, then accepted;
- the PX4 refusal text (52 chars) sent in chunks (id, chunk_seq) that reassemble to the full text;
- the ArduPilot flavour's clock waits for its first TCP client;
- a setpoint during an ArduPilot GUIDED take-off ends the take-off (the vehicle stays on the ground);
- arming denied in LAND, accepted after a mode that can arm;
- lockstep answered by TIMESYNC replies alone, through a whole warm-up, well under 2 s of wall time.
"""

from __future__ import annotations

import math
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from conftest import free_port  # noqa: E402
from pymavlink import mavutil  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ARM, TAKEOFF, LAND_CMD, SET_MESSAGE_INTERVAL = 400, 22, 21, 511
ACCEPTED, TEMPORARILY_REJECTED, FAILED = 0, 1, 4
PX4_DENIED = "Arming denied: Resolve system health failures first\t"
AP_GUIDED, AP_LAND = 4, 9


class Sim:
    """`python -m sim` on free loopback ports. `udp_remote` is where a UDP client listens; `tcp_port` if asked."""

    def __init__(self, *args: str, tcp: bool = False):
        self.udp_listen, self.udp_remote = free_port(), free_port()
        cmd = [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{self.udp_listen}",
               "--udp-remote", f"127.0.0.1:{self.udp_remote}", "--gcs-listen", "off"]
        self.tcp_port = None
        self._stderr: str | None = None
        if tcp:
            self.tcp_port = free_port(socket.SOCK_STREAM)
            cmd += ["--tcp", f"127.0.0.1:{self.tcp_port}"]
        elif "ardupilot" in args:
            cmd += ["--tcp", "off"]
        self.proc = subprocess.Popen(cmd + list(args), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env={**os.environ, "MAVLINK20": "1"})
        assert self.proc.stdout is not None and self.proc.stderr is not None  # PIPE
        self.ready = self.proc.stdout.readline().strip()
        if not self.ready.startswith("sim ready"):
            self.stop()
            raise RuntimeError(f"sim did not start: {self.ready!r} {self.proc.stderr.read()}")

    def stop(self) -> str:
        """SIGTERM; returns what the vehicle wrote on stderr (its exit summary)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._stderr is None:
            assert self.proc.stderr is not None  # PIPE
            self._stderr = self.proc.stderr.read()
        return self._stderr

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


class Peer:
    """A pymavlink client on the vehicle's control link (UDP: it listens where the vehicle sends; TCP: it connects),
    that drives a lockstep vehicle: every boundary's TIMESYNC request (tc1 = 0) is answered with the standard reply
    (tc1 = our clock in ns, ts1 echoed), or with a setpoint when `setpoints` is on. `log` keeps (vehicle s, msg)."""

    def __init__(self, sim: Sim, transport: str = "udp"):
        url = f"udpin:127.0.0.1:{sim.udp_remote}" if transport == "udp" else f"tcp:127.0.0.1:{sim.tcp_port}"
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        if transport == "udp":
            self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.t_s = 0.0  # the newest vehicle time seen
        self.log: list[tuple[float, Any]] = []  # (vehicle s, a pymavlink message)
        self.setpoints = False
        self.requests = 0
        if transport == "udp":  # learn the vehicle's address (udpin replies to the last sender) before sending
            self.run(until=lambda m: True, wall_timeout=10)

    @property
    def mav(self):
        return self.conn.mav

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, command, 0, *p)

    def run(self, until=None, on_boundary=None, wall_timeout: float = 30.0):
        """Read and answer until until(msg) is true (returns that msg) or the vehicle time passes `until` (float s).
        on_boundary(t_s) runs at every boundary before the answer (commands sent there take effect at once)."""
        deadline = time.monotonic() + wall_timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.5)
            if m is None:
                continue
            typ = m.get_type()
            if typ == "BAD_DATA":
                continue
            if typ == "TIMESYNC" and m.tc1 == 0:
                self.t_s = m.ts1 * 1e-9
                self.requests += 1
                self.log.append((self.t_s, m))
                if on_boundary is not None:
                    on_boundary(self.t_s)
                if self.setpoints:  # a zero-acceleration setpoint stamped with the boundary time
                    self.mav.set_position_target_local_ned_send(int(m.ts1 // 1_000_000), 1, 1, 1, 0x0C3F,
                                                                0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
                else:
                    self.mav.timesync_send(time.monotonic_ns() or 1, m.ts1)
                if isinstance(until, (int, float)) and self.t_s >= until:
                    return None
                continue
            tb = getattr(m, "time_boot_ms", None)
            if tb is not None and typ != "SET_POSITION_TARGET_LOCAL_NED":
                self.t_s = max(self.t_s, tb * 1e-3)
            self.log.append((self.t_s, m))
            if callable(until) and until(m):
                return m
        raise AssertionError(f"no end condition within {wall_timeout} s of wall time (vehicle t={self.t_s:.1f} s)")

    def of(self, typ: str) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.log if m.get_type() == typ]

    def close(self):
        self.conn.close()


def reassemble(texts) -> list[tuple[int, str, int]]:
    """STATUSTEXT messages -> [(severity, full text, number of chunks)], joined by id and chunk_seq (id 0 or a chunk
    shorter than 50 bytes ends a text), as a MAVLink 2 client does."""
    out: list[tuple[int, str, int]] = []
    open_: dict[int, dict[int, str]] = {}
    for m in texts:
        text = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
        last = len(text) < 50  # NUL-padded (pymavlink strips the NULs): the last chunk
        if m.id == 0:
            out.append((m.severity, text, 1))
            continue
        parts = open_.setdefault(m.id, {})
        parts[m.chunk_seq] = text
        if last:
            del open_[m.id]
            out.append((m.severity, "".join(parts[k] for k in sorted(parts)), len(parts)))
    return out


def acks(peer: Peer, command: int) -> list[tuple[float, int]]:
    return [(t, m.result) for t, m in peer.of("COMMAND_ACK") if m.command == command]


def retry_arming(peer: Peer, every_s: float = 2.0, first_s: float = 1.0):
    """on_boundary: send an arm request every `every_s` vehicle seconds from `first_s` until one is accepted."""
    state = {"next": first_s}

    def hook(t_s):
        if any(r == ACCEPTED for _, r in acks(peer, ARM)):
            return
        if t_s >= state["next"] - 1e-6:
            peer.command(ARM, 1)
            state["next"] = t_s + every_s
    return hook


def exit_counts(summary: str) -> tuple[int, int]:
    m = re.search(r"lockstep holds (\d+) misses (\d+)", summary)
    assert m, summary
    return int(m.group(1)), int(m.group(2))


# ------------------------------------------------------------------------------------------------ tests
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_px4_arming_refused_during_warmup_with_chunked_text_then_accepted():
    with Sim("--autopilot", "px4", "--lockstep", "--quiet") as sim:
        assert "startup realistic" in sim.ready
        peer = Peer(sim)
        t0 = time.monotonic()
        peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM and m.result == ACCEPTED,
                 on_boundary=retry_arming(peer), wall_timeout=60)
        peer.run(until=peer.t_s + 1.5)
        wall = time.monotonic() - t0
        results = acks(peer, ARM)
        refused = [t for t, r in results if r != ACCEPTED]
        assert len(refused) >= 15 and all(r == TEMPORARILY_REJECTED for t, r in results[:-1])
        assert max(refused) < 35.0 <= results[-1][0] < 37.1, results  # ready at 35 s of vehicle time
        texts = [m for _, m in peer.of("STATUSTEXT")]
        full = [x for x in reassemble(texts) if x[1].startswith("Arming denied")]
        assert len(full) == len(refused)
        assert all(x == (2, PX4_DENIED, 2) for x in full), full[:2]  # CRITICAL, 52 chars, two chunks
        chunked = [m for m in texts if m.text.startswith("Arming denied") or m.text == "t\t"]
        ids = [m.id for m in chunked]
        assert ids == sorted(ids) and len(set(ids)) == len(refused)  # one id per text, a rising counter
        assert [m.chunk_seq for m in chunked[:2]] == [0, 1] and len(chunked[0].text) == 50
        status = [(t, m.system_status) for t, m in peer.of("HEARTBEAT")]
        assert {s for t, s in status if t < 34.9} == {0}  # UNINIT during the warm-up
        assert {s for t, s in status if t >= 35.0} <= {3, 4}  # then STANDBY / ACTIVE
        assert any(m.base_mode & 128 for _, m in peer.of("HEARTBEAT"))  # armed
        assert wall < 20.0
    holds, misses = exit_counts(sim.stop())
    assert holds >= 360 and misses == 0


def _warmup_wall_s() -> float:
    with Sim("--autopilot", "ardupilot", "--lockstep", "--quiet", tcp=True) as sim:
        peer = Peer(sim, "tcp")
        t0 = time.monotonic()
        peer.command(SET_MESSAGE_INTERVAL, 32, 100_000)  # LOCAL_POSITION_NED at 10 Hz
        lpn = peer.run(until=lambda m: m.get_type() == "LOCAL_POSITION_NED", wall_timeout=30)
        wall = time.monotonic() - t0
        assert lpn.time_boot_ms == pytest.approx(41600, abs=100)  # no estimate during the warm-up
        assert peer.requests >= 416
        assert not [m for _, m in peer.of("SET_POSITION_TARGET_LOCAL_NED")]  # TIMESYNC replies only
    holds, misses = exit_counts(sim.stop())
    assert holds >= 400 and misses == 0  # every boundary held and answered
    print(f"ArduPilot warm-up of 41.6 vehicle s answered by TIMESYNC in {wall:.2f} s of wall time")
    return wall


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_lockstep_answered_by_timesync_through_the_ardupilot_warmup_in_well_under_2_s():
    walls = [_warmup_wall_s()]
    if walls[0] >= 2.0:  # a second try when the machine was busy (each run is ~420 round trips)
        walls.append(_warmup_wall_s())
    assert min(walls) < 2.0, walls


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_ardupilot_clock_waits_for_the_first_tcp_client():
    with Sim("--autopilot", "ardupilot", "--lockstep", "--quiet", tcp=True) as sim:
        assert "clock starts when the first tcp client connects" in sim.ready
        udp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.udp_remote}", source_system=255, source_component=191)
        try:
            # nothing on the UDP link while no TCP client is there (ArduPilot SITL has not booted)
            udp.mav.heartbeat_send(6, 8, 0, 0, 0)
            assert udp.recv_match(blocking=True, timeout=1.5) is None
            peer = Peer(sim, "tcp")
            peer.run(until=0.0, wall_timeout=10)  # the first boundary's TIMESYNC request
            sync = peer.of("TIMESYNC")
            assert sync and sync[0][1].ts1 == 0  # the clock started at 0 when we connected, not before
            assert udp.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None  # UDP alive now
        finally:
            udp.close()
    # with its TCP link off, the vehicle does not wait
    with Sim("--autopilot", "ardupilot", "--speedup", "5", "--quiet") as sim:
        udp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.udp_remote}", source_system=255, source_component=191)
        try:
            assert udp.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        finally:
            udp.close()


def _guided_takeoff(peer: Peer, then_setpoints: bool):
    """GUIDED, arm, then answer the boundaries with setpoints (or TIMESYNC replies) and send NAV_TAKEOFF 3 m; 14 s."""
    peer.mav.set_mode_send(1, 1, AP_GUIDED)
    peer.run(until=lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == AP_GUIDED, wall_timeout=10)
    peer.command(ARM, 1)
    peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM, wall_timeout=10)
    armed_at = peer.t_s
    peer.setpoints = then_setpoints  # streaming (as the agent of the recorded flight did) or not
    peer.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
    ack = peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == TAKEOFF, wall_timeout=10)
    assert ack.result == ACCEPTED
    peer.run(until=armed_at + 14.0, wall_timeout=30)
    z = [m.z for t, m in peer.of("LOCAL_POSITION_NED") if t > armed_at + 1.0]
    disarmed = [t for t, m in peer.of("HEARTBEAT") if t > armed_at and not m.base_mode & 128]
    return armed_at, min(z), disarmed


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_ardupilot_guided_takeoff_is_ended_by_a_setpoint():
    args = ("--autopilot", "ardupilot", "--lockstep", "--estimator-warmup", "0", "--quiet")
    with Sim(*args) as sim:
        peer = Peer(sim)
        peer.command(SET_MESSAGE_INTERVAL, 32, 100_000)
        armed_at, zmin, disarmed = _guided_takeoff(peer, then_setpoints=True)
        assert zmin > -0.1  # the zero-acceleration setpoints cancelled the climb: still on the ground
        assert disarmed and 9.0 <= disarmed[0] - armed_at <= 12.0  # auto-disarm ~10 s after arming, as recorded
    with Sim(*args) as sim:  # the same with TIMESYNC answers (no setpoint): the take-off completes
        peer = Peer(sim)
        peer.command(SET_MESSAGE_INTERVAL, 32, 100_000)
        armed_at, zmin, disarmed = _guided_takeoff(peer, then_setpoints=False)
        assert zmin < -2.8 and not disarmed


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_arming_denied_in_land_and_accepted_in_a_mode_that_can_arm():
    with Sim("--autopilot", "ardupilot", "--lockstep", "--estimator-warmup", "0", "--quiet") as sim:
        peer = Peer(sim)
        peer.mav.set_mode_send(1, 1, AP_LAND)
        peer.run(until=lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == AP_LAND, wall_timeout=10)
        peer.command(ARM, 1)
        ack = peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM, wall_timeout=10)
        peer.run(until=peer.t_s + 0.3)
        assert ack.result == FAILED
        assert ("Arm: LAND mode not armable" in [m.text for _, m in peer.of("STATUSTEXT")])
        peer.mav.set_mode_send(1, 1, AP_GUIDED)
        peer.run(until=lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == AP_GUIDED, wall_timeout=10)
        peer.command(ARM, 1)
        assert peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM).result == ACCEPTED
    # PX4: land, then try to arm again while still in AUTO.LAND; HOLD can arm
    with Sim("--autopilot", "px4", "--lockstep", "--estimator-warmup", "0", "--quiet") as sim:
        peer = Peer(sim)
        peer.command(ARM, 1)
        assert peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM).result == ACCEPTED
        peer.command(TAKEOFF, 0, 0, 0, 0, 0, 0, math.nan)
        peer.run(until=lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.z < -2.0, wall_timeout=20)
        peer.command(LAND_CMD)
        land = (4 << 16) | (6 << 24)  # AUTO.LAND
        peer.run(until=lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == land and not m.base_mode & 128,
                 wall_timeout=30)
        peer.log.clear()
        peer.command(ARM, 1)
        ack = peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM, wall_timeout=10)
        peer.run(until=peer.t_s + 0.3)
        assert ack.result == TEMPORARILY_REJECTED
        assert [x[1] for x in reassemble([m for _, m in peer.of("STATUSTEXT")])] == [PX4_DENIED]
        peer.command(176, 1, 4, 3)  # DO_SET_MODE AUTO.LOITER (Hold)
        peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == 176, wall_timeout=10)
        peer.command(ARM, 1)
        assert peer.run(until=lambda m: m.get_type() == "COMMAND_ACK" and m.command == ARM).result == ACCEPTED


def test_statustext_chunking_as_each_autopilot_does():
    from sim.wire.mavlink_io import statustext_chunks

    text = PX4_DENIED.encode()
    assert statustext_chunks(text, "px4") == [(text[:50], 0), (b"t\t", 1)]
    assert statustext_chunks(b"x" * 50, "px4") == [(b"x" * 50, 0)]  # exactly 50: no empty chunk (PX4)
    assert statustext_chunks(b"x" * 100, "px4") == [(b"x" * 50, 0), (b"x" * 50, 1)]
    assert statustext_chunks(b"x" * 50, "ardupilot") == [(b"x" * 50, 0)]
    assert statustext_chunks(b"x" * 100, "ardupilot") == [(b"x" * 50, 0), (b"x" * 50, 1), (b"", 2)]
    assert statustext_chunks(b"x" * 51, "ardupilot") == [(b"x" * 50, 0), (b"x", 1)]


@pytest.mark.parametrize("bad", [("--startup", "slow"), ("--estimator-warmup", "-3"), ("--estimator-warmup", "x"),
                                 ("--estimate-noise", "loud")])
def test_bad_realism_flags_are_one_line_exit_2(bad):
    p = subprocess.run([sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{free_port()}", "--gcs-listen", "off",
                        "--duration", "0.1", *bad], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and bad[0] in lines[0], p.stderr
