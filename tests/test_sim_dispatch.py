"""The simulator's message and command dispatch tables, its pymavlink mode tables, and its one-line JSON exit
statistics (`sim: stats {...}`), checked in-process (tables) and against the real simulator process over UDP on
127.0.0.1 with pymavlink's own codec (everything else)."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from conftest import free_port  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- tables (in-process)
def test_handlers_are_keyed_by_pymavlink_message_and_command_ids():
    from sim.autopilot.commands import COMMANDS as _COMMANDS
    from sim.wire import dispatch

    names = {v: k for k, v in vars(mavlink).items() if k.startswith("MAVLINK_MSG_ID_")}
    for msg_id, handler in dispatch.MESSAGE_HANDLERS.items():
        name = names[msg_id].removeprefix("MAVLINK_MSG_ID_").lower()
        assert handler.__name__ in ("_" + name, "_unsupported_setpoint"), (name, handler.__name__)
    commands = {v: k for k, v in vars(mavlink).items() if k.startswith("MAV_CMD_")}
    assert set(dispatch.COMMANDS) | set(_COMMANDS) <= set(commands)
    assert not set(dispatch.COMMANDS) & set(_COMMANDS)  # one handler per command
    assert {commands[c] for c in _COMMANDS} == {
        "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_DO_SET_MODE", "MAV_CMD_NAV_TAKEOFF", "MAV_CMD_NAV_LAND",
        "MAV_CMD_NAV_RETURN_TO_LAUNCH", "MAV_CMD_NAV_LOITER_UNLIM", "MAV_CMD_DO_CHANGE_SPEED"}


def test_mode_numbers_are_pymavlinks():
    from sim.autopilot.modes import ARDUPILOT_MODES, PX4_MODES, Mode, ardupilot_mode, px4_custom_mode, px4_mode

    for mode, (main, sub) in PX4_MODES.items():
        assert px4_mode(main, sub) == mode
        name = mavutil.interpret_px4_mode(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(main, sub))
        assert name == ("LOITER" if mode == Mode.HOLD else mode.value)
    for mode, number in ARDUPILOT_MODES.items():
        assert mavutil.mode_mapping_acm[number] == mode.value and ardupilot_mode(number) == mode
    assert px4_mode(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION) is None
    assert px4_mode(mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL, 1) is None  # outside AUTO the sub mode must be 0
    assert Mode.HOLD == "HOLD" and f"{Mode.LAND.title()}" == "Land"


# ---------------------------------------------------------------- the real process
class Sim:
    """`python -m sim` on free 127.0.0.1 ports, with a pymavlink client socket bound on its remotes."""

    def __init__(self, *flags: str, duration: float = 1.5):
        self.listen, remote, gcs_listen, gcs_remote = free_port(), free_port(), free_port(), free_port()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", remote))
        self.gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs_sock.bind(("127.0.0.1", gcs_remote))
        self.sock.setblocking(False)
        self.gcs_sock.setblocking(False)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{self.listen}",
             "--udp-remote", f"127.0.0.1:{remote}", "--gcs-listen", f"127.0.0.1:{gcs_listen}",
             "--gcs-remote", f"127.0.0.1:{gcs_remote}", "--tcp", "off", "--startup", "instant",
             "--duration", str(duration), "--quiet", *flags],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None and self.proc.stderr is not None  # PIPE
        ready = self.proc.stdout.readline()
        assert ready.startswith("sim ready"), ready + self.proc.stderr.read()
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.received, self.gcs_received = 0, 0
        self.messages: list[Any] = []

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.listen))

    def drain(self) -> None:
        for sock, is_gcs in ((self.sock, False), (self.gcs_sock, True)):
            while True:
                try:
                    data = sock.recv(65535)
                except BlockingIOError:
                    break
                if is_gcs:
                    self.gcs_received += 1
                    continue
                self.received += 1
                self.messages += [m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def finish(self, timeout: float = 30.0) -> tuple[dict, str]:
        """Wait for the exit, read what is left on the sockets; (the stats object, all of stderr)."""
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < deadline:
            self.drain()
            time.sleep(0.01)
        if self.proc.poll() is None:
            self.proc.kill()
        err = self.proc.communicate(timeout=10)[1]
        self.drain()
        self.sock.close()
        self.gcs_sock.close()
        lines = [ln for ln in err.splitlines() if ln.startswith("sim: stats ")]
        assert len(lines) == 1, err
        return json.loads(lines[0].removeprefix("sim: stats ")), err


@pytest.mark.slow  # a simulator process: over 2 s
def test_stats_line_is_one_json_object_counting_each_links_packets():
    sim = Sim(duration=1.5)
    try:
        for _ in range(5):
            sim.send(sim.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                 mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
        sim.send(sim.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        stats, err = sim.finish()
    finally:
        if sim.proc.poll() is None:
            sim.proc.kill()
    assert "sim: stopped at t=1.500 s" in err and "overruns" in err  # the human line stays
    assert stats["t_s"] == pytest.approx(1.5) and stats["wall_s"] > 0.5 and isinstance(stats["overruns"], int)
    assert stats["signing"] is None
    links = stats["links"]
    assert set(links) == {"offboard", "gcs"}
    assert links["offboard"]["in"] == 6 and links["gcs"]["in"] == 0  # handled: 5 commands and a HEARTBEAT
    assert links["offboard"]["out"] == sim.received and links["gcs"]["out"] == sim.gcs_received > 0
    assert stats["messages_in"] == 6 and stats["messages_out"] == sim.received + sim.gcs_received
    acks = [m for m in sim.messages if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                                      mavlink.MAV_RESULT_ACCEPTED)] * 5
    assert sum(m.get_type() == "AUTOPILOT_VERSION" for m in sim.messages) == 5


@pytest.mark.slow  # a simulator process: over 2 s
def test_stats_line_carries_the_signing_counts(tmp_path):
    key = tmp_path / "key"
    key.write_bytes(b"tubeflight dispatch test passphrase\n")
    os.chmod(key, 0o600)
    sim = Sim("--signing-key", str(key), duration=1.0)
    try:
        for _ in range(3):  # unsigned: dropped before any handler
            sim.send(sim.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        stats, err = sim.finish()
    finally:
        if sim.proc.poll() is None:
            sim.proc.kill()
    assert "sim: signing rejected 3" in err, err
    assert stats["signing"]["rejected"] == stats["signing"]["unsigned"] == 3
    assert stats["signing"]["bad"] == stats["signing"]["old"] == stats["signing"]["accepted"] == 0
    assert stats["links"]["offboard"]["in"] == 0
    assert not [m for m in sim.messages if m.get_type() == "COMMAND_ACK"]


@pytest.mark.slow  # a simulator process per flavour: over 2 s each
@pytest.mark.parametrize("flavour, acked", [("px4", mavlink.MAV_CMD_DO_SET_MODE),
                                            ("ardupilot", mavlink.MAVLINK_MSG_ID_SET_MODE)])
def test_set_mode_ack_names_what_each_autopilot_names(flavour, acked):
    """PX4 acks SET_MODE as the command it treats it as; ArduPilot puts the message id in the command field."""
    from sim.autopilot.modes import ARDUPILOT_MODES, PX4_MODES, Mode, px4_custom_mode

    custom = px4_custom_mode(*PX4_MODES[Mode.HOLD]) if flavour == "px4" else ARDUPILOT_MODES[Mode.LOITER]
    sim = Sim("--autopilot", flavour, duration=2.5)  # (ArduPilot: HEARTBEAT only, 1 Hz)
    try:
        sim.send(sim.mav.set_mode_encode(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom))
        sim.send(sim.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, math.nan, 0, 0, 0, 0, 0, 0))
        sim.finish()
    finally:
        if sim.proc.poll() is None:
            sim.proc.kill()
    acks = [(m.command, m.result) for m in sim.messages if m.get_type() == "COMMAND_ACK"]
    assert acks == [(acked, mavlink.MAV_RESULT_ACCEPTED),
                    (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_DENIED)]  # a NaN message id: bad input
    beats = [m for m in sim.messages if m.get_type() == "HEARTBEAT"]
    assert beats and beats[-1].custom_mode == custom
