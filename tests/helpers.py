"""Helpers shared by the test modules (no tests here): the simulator process in the call style of its own
tests, a pymavlink peer on its links, the demo's summary checked against its tlog, MAVSDK polling, and
hypothesis strategies. Imported as `from helpers import ...` (tests/ is on sys.path, beside conftest.py).

The simulator itself is `offboard.processes.simulator.SimProcess`, one class for the demo, the Monte Carlo runs
and every test; the `sim_process` fixture (conftest.py) starts one and always stops it."""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.logs import read_tlog  # noqa: E402
from offboard.processes.simulator import SimProcess  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NAN = math.nan


# ------------------------------------------------------------------------------------------ the simulator
def sim_flag_options(*flags: str, gcs: bool = False) -> dict:
    """SimProcess options for the simulator with only ``flags`` (its own defaults otherwise: real time, no
    seed, not quiet), the GCS link off unless ``gcs``, ready at t = 0 unless a --startup is given (these tests
    are not about start-up). A --tcp in ``flags`` wins over the ArduPilot flavour's "--tcp off"."""
    autopilot = flags[flags.index("--autopilot") + 1] if "--autopilot" in flags else "px4"
    extra = [*flags, *(() if "--startup" in flags else ("--startup", "instant"))]
    return dict(autopilot=autopilot, lockstep=False, seed=None, start_ned=None, quiet=False, gcs=gcs, extra=extra,
                cwd=REPO)


def sim_from_flags(*flags: str, gcs: bool = False, start: bool = True) -> SimProcess:
    """offboard.processes.simulator.SimProcess with sim_flag_options(flags, gcs), started (waited for) unless
    ``start`` is False. The client listens on ``.remote_port`` (the simulator's --udp-remote), sends to
    ``.listen_port``."""
    sim = SimProcess(**sim_flag_options(*flags, gcs=gcs))
    return sim.start_sync() if start else sim


# ------------------------------------------------------------------------------------------ MAVLink peers
class Client:
    """A pymavlink GCS/offboard peer listening where the sim sends (udpin), replying to the sim's socket."""

    def __init__(self, port: int, system_id: int = 1):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sysid = system_id
        self.texts: list[str] = []

    @property
    def mav(self):
        return self.conn.mav

    def close(self):
        self.conn.close()

    def drain(self) -> None:
        """Drop the datagrams already queued (old state) without decoding them, keeping the STATUSTEXTs.

        Decoding in Python is slower than a sim running several times real time sends, so old messages are
        discarded at the socket; only STATUSTEXT (msgid 253) frames are decoded."""
        sock = self.conn.port
        sock.setblocking(False)
        try:
            for _ in range(100_000):
                try:
                    data = sock.recv(65535)
                except BlockingIOError:
                    break
                if len(data) > 10 and data[0] == 0xFD and (data[7] | data[8] << 8 | data[9] << 16) == 253:
                    for m in self.conn.mav.parse_buffer(data) or []:
                        if m.get_type() == "STATUSTEXT":
                            self.texts.append(m.text)
        finally:
            sock.setblocking(True)
            self.conn.mav.buf = bytearray()
            self.conn.mav.buf_index = 0

    def recv(self, types=None, timeout: float = 5.0, cond=None):
        """The next message of `types` satisfying cond, or None after timeout wall seconds."""
        deadline = time.monotonic() + timeout
        if isinstance(types, str):
            types = [types]
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.5))
            if m is None:
                continue
            t = m.get_type()
            if t == "STATUSTEXT":
                self.texts.append(m.text)
            if types is not None and t not in types:
                continue
            if cond is None or cond(m):
                return m

    def heartbeat(self, timeout: float = 10.0):
        return self.recv("HEARTBEAT", timeout)

    def command(self, command: int, *params: float, timeout: float = 5.0, target=(None, 1)):
        p = list(params) + [0.0] * (7 - len(params))
        ts = self.sysid if target[0] is None else target[0]
        self.mav.command_long_send(ts, target[1], command, 0, *p)
        return self.recv("COMMAND_ACK", timeout, cond=lambda a: a.command == command)

    def set_mode_px4(self, main: int, sub: int = 0):
        return self.command(176, 1, main, sub)

    def accel(self, n: float, e: float, d: float, time_boot_ms: int = 0, type_mask: int = 0x0C3F, frame: int = 1,
              target=(None, 1)):
        ts = self.sysid if target[0] is None else target[0]
        self.mav.set_position_target_local_ned_send(time_boot_ms, ts, target[1], frame, type_mask,
                                                    0, 0, 0, 0, 0, 0, n, e, d, 0, 0)

    def wait_mode(self, custom_mode: int, timeout: float = 10.0):
        return self.recv("HEARTBEAT", timeout, cond=lambda h: h.custom_mode == custom_mode)

    def wait_text(self, fragment: str, timeout: float = 10.0):
        for t in self.texts:
            if fragment in t:
                return t
        m = self.recv("STATUSTEXT", timeout, cond=lambda s: fragment in s.text)
        return None if m is None else m.text

    def position(self, timeout: float = 5.0):
        """The newest LOCAL_POSITION_NED (older queued messages are dropped first)."""
        self.drain()
        return self.recv("LOCAL_POSITION_NED", timeout)


def px4_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


HOLD = px4_mode(4, 3)
TAKEOFF = px4_mode(4, 2)
LAND = px4_mode(4, 6)
OFFBOARD = px4_mode(6)
POSCTL = px4_mode(3)


PX4_HOLD = HOLD


class GcsListener:
    """The simulator's GCS link, received on a plain UDP socket and decoded by pymavlink (a real peer)."""

    def __init__(self, port):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.heartbeats = []

    async def wait_heartbeat(self, pred, timeout_s):
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while loop.time() < deadline:
            try:
                data = await asyncio.wait_for(loop.sock_recv(self.sock, 4096), deadline - loop.time())
            except TimeoutError:
                break
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    self.heartbeats.append((m.custom_mode, m.base_mode))
                    if pred(m):
                        return m
        return None

    def close(self):
        self.sock.close()


# ------------------------------------------------------------------------------------------ demo summaries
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


# ------------------------------------------------------------------------------------------ MAVSDK
async def until(read, pred, timeout: float = 15.0, every: float = 0.05):  # noqa: ASYNC109 -- a poll, not a wait
    """Poll an async getter until pred(value) holds; returns the value (fails the test on timeout)."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = await read()
        if pred(last):
            return last
        await asyncio.sleep(every)
    raise AssertionError(f"condition not met within {timeout} s; last value {last!r}")


async def check_on_ground(tel) -> None:
    """The vehicle at rest on the ground: position, attitude (Euler and quaternion) level and finite.

    MAVSDK's getters return its "nothing received yet" value, NaN, until the first message of each kind:
    position_velocity_ned comes from LOCAL_POSITION_NED, attitude_euler from ATTITUDE, attitude_quaternion
    from ATTITUDE_QUATERNION, three streams at their own rates. So each is waited for on its own: a finite
    position says nothing about whether an ATTITUDE has arrived yet."""
    pv = await until(tel.position_velocity_ned, lambda p: math.isfinite(p.position.down_m))
    assert abs(pv.position.down_m) < 0.05
    att = await until(tel.attitude_euler, lambda a: math.isfinite(a.roll_deg) and math.isfinite(a.pitch_deg))
    assert abs(att.roll_deg) < 1 and abs(att.pitch_deg) < 1
    q = await until(tel.attitude_quaternion, lambda q: math.isfinite(q.w))
    assert math.isclose(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2, 1.0, abs_tol=1e-4)


# ------------------------------------------------------------------------------------------ hypothesis
def points(n: int, k_min: int | None = None, k_max: int | None = None, scale: float = 3.0):
    """A strategy: a (k, n) float array of k in [k_min, k_max] (default n + 2 .. n + 8) points whose
    coordinates hypothesis draws itself (finite, in [-scale, scale]), so a failing example shrinks toward
    fewer, simpler points instead of standing for an opaque seed."""
    from hypothesis import strategies as st
    from hypothesis.extra.numpy import arrays

    k_min = k_min or n + 2
    k_max = k_max or n + 8
    coord = st.floats(-scale, scale, allow_nan=False, allow_infinity=False, width=64)
    return st.integers(k_min, k_max).flatmap(lambda k: arrays(np.float64, (k, n), elements=coord))
