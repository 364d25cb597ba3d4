"""MAVLink 2 message signing end to end, against the real simulator process over 127.0.0.1.

The peer in these tests is stock pymavlink (mavutil's `setup_signing`, the way MAVProxy signs), so the
vehicle's signing is checked against an independent implementation of the same spec, not against itself.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
import re
import subprocess
import sys
import time

import pytest
from conftest import free_port
from test_sim_mavlink_support import REPO, Client, SimProcess, px4_mode

ARM = 400
HOLD = px4_mode(4, 3)
SIGNED = 0x01  # MAVLINK_IFLAG_SIGNED


def _key_file(path, content: bytes, mode: int = 0o600):
    path.write_bytes(content)
    os.chmod(path, mode)
    return path


@pytest.fixture
def key_file(tmp_path):
    return _key_file(tmp_path / "key", b"tubeflight test passphrase\n")


def _key(passphrase: bytes = b"tubeflight test passphrase") -> bytes:
    return hashlib.sha256(passphrase).digest()  # MAVProxy `signing setup PASSPHRASE`


def _signed_client(port: int, key: bytes, link_id: int = 5) -> Client:
    c = Client(port)
    c.conn.setup_signing(key, sign_outgoing=True, link_id=link_id)
    return c


def _rejections(texts) -> list[tuple[int, int, int, int]]:
    """'Signing: N rejected (unsig U bad B old O)' STATUSTEXTs -> [(N, U, B, O)] in arrival order."""
    out = []
    for t in texts:
        m = re.match(r"Signing: (\d+) rejected \(unsig (\d+) bad (\d+) old (\d+)", t)
        if m:
            n, u, b, o = (int(g) for g in m.groups())
            out.append((n, u, b, o))
    return out


def _wait_rejections(c: Client, pred, timeout: float = 4.0):
    """Read STATUSTEXTs until the latest signing report satisfies pred; returns all reports seen."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = _rejections(c.texts)
        if r and pred(r[-1]):
            return r
        c.recv("STATUSTEXT", timeout=0.3)
    return _rejections(c.texts)


def _armed(c: Client) -> bool:
    hb = c.recv("HEARTBEAT", 3.0, cond=lambda h: h.get_srcComponent() == 1)
    assert hb is not None, "no heartbeat"
    return bool(hb.base_mode & 128)


# ------------------------------------------------------------------------------------------- key files
def test_key_file_raw_bytes_passphrase_and_both_sides_agree(tmp_path):
    from offboard.link.signing import load_key as agent_key
    from sim.wire.signing import load_key as vehicle_key

    raw = bytes(range(32))
    f = _key_file(tmp_path / "raw", raw)
    assert agent_key(str(f)) == vehicle_key(str(f)) == raw
    f = _key_file(tmp_path / "phrase", b"  correct horse battery staple\r\n")
    assert agent_key(str(f)) == vehicle_key(str(f)) == hashlib.sha256(b"correct horse battery staple").digest()
    f = _key_file(tmp_path / "phrase32", b"a passphrase of 32 bytes here..\n")  # a 32-byte text line
    assert agent_key(str(f)) == vehicle_key(str(f)) == hashlib.sha256(b"a passphrase of 32 bytes here..").digest()
    raw = bytes(range(31)) + b"\n"  # binary, even though it ends in a newline
    assert agent_key(str(_key_file(tmp_path / "raw2", raw))) == raw


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o644])
def test_loose_key_file_is_refused_on_both_sides(tmp_path, mode):
    from offboard.errors import ConfigError
    from offboard.link.signing import load_key as agent_key
    from sim.wire.signing import load_key as vehicle_key

    f = _key_file(tmp_path / "key", b"secret\n", mode)
    with pytest.raises(ConfigError, match="chmod 600"):
        agent_key(str(f))
    with pytest.raises(ValueError, match="group/others"):
        vehicle_key(str(f))


def test_empty_or_missing_key_file_is_refused(tmp_path):
    from offboard.errors import ConfigError
    from offboard.link.signing import load_key

    with pytest.raises(ConfigError, match="empty"):
        load_key(str(_key_file(tmp_path / "empty", b"\n")))
    with pytest.raises(ConfigError, match="cannot read"):
        load_key(str(tmp_path / "missing"))


def test_signing_timestamp_is_mavlinks_10us_since_2015():
    from offboard.link.signing import signing_timestamp

    assert signing_timestamp(1420070400.0) == 0
    assert signing_timestamp(1420070401.5) == 150_000
    now = (time.time() - 1420070400) * 1e5  # mavutil.setup_signing's initial timestamp
    assert abs(signing_timestamp() - now) < 1e5


@pytest.mark.slow
@pytest.mark.timeout(60)
@pytest.mark.parametrize("argv", [
    [sys.executable, "-m", "sim"],
    [sys.executable, "-m", "offboard", "sim"],
    [sys.executable, "-m", "offboard", "fly", "--connect", "udpin:127.0.0.1:9"],
    [sys.executable, "-m", "offboard", "demo", "--json"],
], ids=["python -m sim", "offboard sim", "offboard fly", "offboard demo"])
def test_loose_key_file_exits_2_with_one_line(tmp_path, argv):
    f = _key_file(tmp_path / "key", b"secret\n", 0o644)
    r = subprocess.run([*argv, "--signing-key", str(f)], cwd=tmp_path, capture_output=True, text=True, timeout=50,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "--signing-key" in lines[0] and "chmod 600" in lines[0]


# ------------------------------------------------------------------------------ the vehicle, signed
@pytest.mark.slow
@pytest.mark.timeout(60)
def test_signed_vehicle_drops_unsigned_commands_setpoints_param_writes_and_reports_without_flooding(key_file):
    with SimProcess("--signing-key", str(key_file)) as sim:
        assert "signing on" in sim.ready
        c = Client(sim.remote_port)  # unsigned peer (it still decodes the vehicle's signed frames)
        try:
            hb = c.heartbeat()
            assert hb is not None and hb._header.incompat_flags & SIGNED, "the vehicle must sign what it sends"
            assert c.command(ARM, 1, timeout=1.5) is None, "an unsigned arm command must not even be acked"
            c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 7.0, 9)
            c.mav.command_long_send(1, 1, 511, 0, 32, 1000, 0, 0, 0, 0, 0)  # unsigned SET_MESSAGE_INTERVAL 1 kHz
            sent = 3
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0:  # an unsigned setpoint flood, 200 Hz for 3 s
                c.accel(0.0, 0.0, -1.0)
                sent += 1
                time.sleep(0.005)
                if sent % 10 == 0:
                    c.drain()  # keeps the STATUSTEXTs
            flood_s = time.monotonic() - t0
            reports = _wait_rejections(c, lambda r: r[0] >= sent)
            assert reports, "rejections must be reported in STATUSTEXT"
            n = [r[0] for r in reports]
            assert n == sorted(n) and n[-1] == sent == reports[-1][1], (n, sent)  # running count, all unsigned
            # not flooding: at most one report per wall second (+1 for the first, +1 for the final count)
            assert len(reports) <= flood_s + 4, reports
            assert not _armed(c)
            # the same peer with the key: accepted at once, and the unsigned PARAM_SET never happened
            c.conn.setup_signing(_key(), sign_outgoing=True, link_id=5)
            ack = c.command(ARM, 1, timeout=3.0)
            assert ack is not None and ack.result == 0
            c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
            pv = c.recv("PARAM_VALUE", 3.0)
            assert pv is not None and pv._signed and abs(pv.param_value - 1.0) < 1e-6
            c.command(ARM, 0, timeout=3.0)
        finally:
            c.close()
        sim.stop()
        err = sim.stderr()
    assert f"signing rejected {sent} (unsigned {sent}, bad signature 0, replayed 0)" in err, err


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_wrong_key_rejected_and_a_forged_future_timestamp_does_not_lock_out_the_right_key(key_file):
    with SimProcess("--signing-key", str(key_file)) as sim:
        c = _signed_client(sim.remote_port, hashlib.sha256(b"not the key").digest(), link_id=5)
        try:
            assert c.heartbeat(3.0) is None, "frames signed with another key must not decode"
            # forged frames on OUR stream (link 5, 255/190) stamped ten days ahead: a receiver that stores the
            # timestamp before checking the signature would refuse our real frames from now on
            c.mav.signing.timestamp += 10 * 86400 * 100_000
            for _ in range(5):
                c.mav.command_long_send(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
            time.sleep(0.5)
            c.conn.setup_signing(_key(), sign_outgoing=True, link_id=5)  # the right key, the real time
            reports = _wait_rejections(c, lambda r: r[2] >= 5)
            assert reports and reports[-1][2] == 5 and reports[-1][1] == reports[-1][3] == 0, reports
            assert not _armed(c)
            ack = c.command(ARM, 1, timeout=3.0)
            assert ack is not None and ack.result == 0, "the right key must still be accepted"
            c.command(ARM, 0, timeout=3.0)
        finally:
            c.close()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_replayed_signed_frame_rejected_on_the_same_and_on_another_link(key_file):
    with SimProcess("--signing-key", str(key_file), gcs=True) as sim:
        c = _signed_client(sim.remote_port, _key(), link_id=9)
        try:
            assert c.heartbeat() is not None
            captured = c.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(c.mav)  # a signed arm
            c.mav.seq = (c.mav.seq + 1) % 256
            vehicle = ("127.0.0.1", sim.listen_port)
            c.conn.port.sendto(captured, vehicle)
            ack = c.recv("COMMAND_ACK", 3.0, cond=lambda a: a.command == ARM)
            assert ack is not None and ack.result == 0
            ack = c.command(ARM, 0, timeout=3.0)  # a fresh signed disarm
            assert ack is not None and ack.result == 0
            assert not _armed(c)
            c.conn.port.sendto(captured, vehicle)  # the captured arm, replayed on the offboard link
            c.conn.port.sendto(captured, ("127.0.0.1", sim.gcs_listen_port))  # ... and on the GCS link
            assert c.recv("COMMAND_ACK", 1.5, cond=lambda a: a.command == ARM) is None
            reports = _wait_rejections(c, lambda r: r[3] >= 2)
            assert reports and reports[-1][3] == 2 and reports[-1][1] == reports[-1][2] == 0, reports
            assert not _armed(c) and not _armed(c)
        finally:
            c.close()
        sim.stop()
        err = sim.stderr()
    assert "signing rejected 2 (unsigned 0, bad signature 0, replayed 2)" in err, err


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_unsigned_heartbeat_is_allowed_and_counted_as_such(key_file):
    """Per the signing spec's allowance (RADIO_STATUS) and because it commands nothing: HEARTBEAT may come
    unsigned; it is neither rejected nor reported."""
    with SimProcess("--signing-key", str(key_file)) as sim:
        c = Client(sim.remote_port)
        try:
            assert c.heartbeat() is not None
            for _ in range(3):
                c.mav.heartbeat_send(6, 8, 0, 0, 4)
                c.mav.radio_status_send(200, 190, 80, 30, 20, 0, 0)
            time.sleep(1.5)
            c.drain()
            assert not _rejections(c.texts)
        finally:
            c.close()
        sim.stop()
        err = sim.stderr()
    assert "signing rejected 0 " in err and "6 unsigned heartbeat/radio" in err, err


# ------------------------------------------------------------------------------------- the agent side
async def _agent_link_against(sim: SimProcess, port: int, key: bytes, require: bool):
    from offboard.link.connection import Link, LinkError

    link = Link(f"udpin:127.0.0.1:{port}", signing_key=key, require_signing=require)
    await link.open()
    try:
        try:
            await link.wait_heartbeat(5.0)
            err = None
        except LinkError as exc:
            err = str(exc)
        await asyncio.sleep(0.3)
        return err, dict(link.counters)
    finally:
        await link.close()


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_agent_link_requiring_signing_refuses_an_unsigned_vehicle_and_counts_the_drops():
    with SimProcess() as sim:
        err, counters = asyncio.run(_agent_link_against(sim, sim.remote_port, _key(), True))
    assert err is not None and "unsigned" in err and "--signing-key" in err, err
    assert counters.get("signing_dropped_unsigned", 0) > 0 and counters.get("received", 0) == 0, counters


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_agent_link_drops_a_vehicle_signed_with_another_key(key_file):
    with SimProcess("--signing-key", str(key_file)) as sim:
        err, counters = asyncio.run(_agent_link_against(sim, sim.remote_port, hashlib.sha256(b"x").digest(), False))
    assert err is not None and "another key" in err, err
    assert counters.get("signing_dropped_bad_signature", 0) > 0 and counters.get("received", 0) == 0, counters


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_fly_with_require_signing_refuses_an_unsigned_vehicle_before_arming(tmp_path, key_file):
    agent_port = free_port()
    with SimProcess("--udp-remote", f"127.0.0.1:{agent_port}") as sim:  # later --udp-remote wins
        r = subprocess.run([sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{agent_port}",
                            "--signing-key", str(key_file), "--require-signing", "--quiet",
                            "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv")],
                           cwd=tmp_path, capture_output=True, text=True, timeout=80,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
        sim.stop()
        sim_err = sim.stderr()
    assert r.returncode not in (0, 130), r.stderr
    assert "sends unsigned frames" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "Armed" not in sim_err and "messages in 0 " in sim_err, sim_err  # nothing it sent was even accepted


# ------------------------------------------------------------------------------- a whole signed flight
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_signed_demo_flight_lockstep_zero_rejections_everything_signed(tmp_path, key_file):
    from pymavlink import mavutil

    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "offboard", "demo", "--signing-key", str(key_file), "--json",
                        "--no-plots", "--out", str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=110,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr[-2000:]
    import json

    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["outcome"] == "completed" and s["mode"] == "lockstep"
    assert s["violations"] == {"state": 0, "input": 0}
    sg = s["signing"]
    assert sg["enabled"] and sg["vehicle_rejected"] == 0, sg
    assert sg["agent_dropped"] == {"unsigned": 0, "bad_signature": 0, "replay": 0}, sg
    assert s["link"]["sent"] > 100 and s["link"]["bad_data"] == 0
    # every frame in the tlog (both directions) is signed; the agent's setpoints are finite and inside U
    log = mavutil.mavlink_connection(str(out / "flight.tlog"))
    lo, hi = s["U_ned"]["lower"], s["U_ned"]["upper"]
    n = {"agent": 0, "vehicle": 0, "setpoints": 0}
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            continue
        assert m._header.incompat_flags & SIGNED, m
        n["agent" if m.get_srcSystem() == 255 else "vehicle"] += 1
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            a = (m.afx, m.afy, m.afz)
            assert all(lo[i] - 1e-6 <= a[i] <= hi[i] + 1e-6 for i in range(3)), a
            n["setpoints"] += 1
    assert n["agent"] > 100 and n["vehicle"] > 1000 and n["setpoints"] > 100, n


# ------------------------------------------------------------------------------ TCP clients, fuzzed frames
def _tcp_client(port: int):
    from pymavlink import mavutil

    deadline = time.monotonic() + 10
    while True:
        try:
            return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190,
                                              retries=0)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def _ack(conn, command: int, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.3)
        if m is not None and m.command == command:
            return m
    return None


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_tcp_client_of_a_signed_ardupilot_vehicle_must_sign_too(key_file):
    port = free_port(__import__("socket").SOCK_STREAM)
    with SimProcess("--autopilot", "ardupilot", "--tcp", f"127.0.0.1:{port}", "--signing-key", str(key_file)) as sim:
        conn = _tcp_client(port)
        try:
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert hb is not None and hb._header.incompat_flags & SIGNED
            conn.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE, unsigned
            assert _ack(conn, 512, 1.5) is None
            conn.setup_signing(_key(), sign_outgoing=True, link_id=2)
            conn.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
            ack = _ack(conn, 512, 3.0)
            assert ack is not None and ack.result == 0 and ack._signed
        finally:
            conn.close()
        sim.stop()
        err = sim.stderr()
    assert "signing rejected 1 (unsigned 1, bad signature 0, replayed 0)" in err, err


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_mutated_signed_frames_are_all_rejected_and_the_vehicle_still_answers(key_file):
    import random

    rng = random.Random(6)
    with SimProcess("--signing-key", str(key_file), "--quiet") as sim:
        c = _signed_client(sim.remote_port, _key(), link_id=4)
        try:
            assert c.heartbeat() is not None
            good = [c.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(c.mav),
                    c.mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0x0C3F,
                                                               0, 0, 0, 0, 0, 0, 0, 0, -1, 0, 0).pack(c.mav),
                    c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 9.0, 9).pack(c.mav)]
            vehicle = ("127.0.0.1", sim.listen_port)
            sent = 0
            for i in range(6000):
                f = bytearray(rng.choice(good))
                for _ in range(rng.randint(1, 4)):  # flip bytes anywhere after the magic and the length
                    f[rng.randrange(2, len(f))] ^= rng.randrange(1, 256)
                c.conn.port.sendto(bytes(f), vehicle)
                sent += 1
                if i % 200 == 0:
                    c.drain()
                    time.sleep(0.005)
            c.drain()
            assert not _armed(c), "no mutated arm command may be accepted"
            ack = c.command(ARM, 1, timeout=3.0)  # a fresh signed command still works
            assert ack is not None and ack.result == 0
            c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
            pv = c.recv("PARAM_VALUE", 3.0)
            assert pv is not None and abs(pv.param_value - 1.0) < 1e-6, "no mutated PARAM_SET may be accepted"
            c.command(ARM, 0, timeout=3.0)
        finally:
            c.close()
        sim.stop()
        err = sim.stderr()
    assert "handler errors 0" in err, err
    m = re.search(r"accepted (\d+) signed", err)
    assert m and int(m.group(1)) <= 6, err  # only our own few clean commands (and their retries)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_fly_requiring_signing_flies_a_signed_lockstep_vehicle_with_zero_rejections(tmp_path, key_file):
    agent_port = free_port()
    with SimProcess("--udp-remote", f"127.0.0.1:{agent_port}", "--lockstep", "--lockstep-wait-start",
                    "--signing-key", str(key_file), "--quiet") as sim:
        r = subprocess.run([sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{agent_port}",
                            "--signing-key", str(key_file), "--require-signing", "--quiet", "--hold", "3",
                            "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv")],
                           cwd=tmp_path, capture_output=True, text=True, timeout=100,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
        sim.stop()
        sim_err = sim.stderr()
    assert r.returncode == 0 and "completed" in r.stderr, r.stderr
    assert "signing rejected 0 (" in sim_err, sim_err
    m = re.search(r"accepted (\d+) signed", sim_err)
    assert m and int(m.group(1)) > 50, sim_err


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_fly_without_a_key_against_a_signed_vehicle_says_to_give_the_key_before_arming(tmp_path, key_file):
    """A signed vehicle drops every unsigned command: `fly` without --signing-key sees its HEARTBEAT come signed
    and refuses before arming with the reason and the fix (not "no COMMAND_ACK after 5 tries")."""
    agent_port = free_port()
    with SimProcess("--signing-key", str(key_file), "--udp-remote", f"127.0.0.1:{agent_port}") as sim:
        r = subprocess.run([sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{agent_port}",
                            "--quiet", "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv")],
                           cwd=tmp_path, capture_output=True, text=True, timeout=80,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
        sim.stop()
        sim_err = sim.stderr()
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "signs its frames" in lines[0] and "--signing-key FILE" in lines[0], r.stderr
    assert "Armed" not in sim_err, sim_err
