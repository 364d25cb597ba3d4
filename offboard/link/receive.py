"""What the vehicle tells the link: incoming frames parsed, checked and turned into ``link.vehicle``.

Incoming bytes are parsed as they arrive; messages from the vehicle update ``link.vehicle`` (a VehicleStatus:
heartbeat mode, armed, landed state, STATUSTEXTs, estimator and sensor health), resolve pending COMMAND_ACKs,
feed the statistics (sequence numbers, TIMESYNC replies), and are queued for the agent's reader task
(``await link.recv()``). Traffic that is corrupt or from another system is dropped and counted
(``link.counters``).

Signing (``signing_key``, offboard/link/signing.py): received frames with a bad signature or a replayed/stale
timestamp are dropped (``signing_dropped_*`` counters). With ``require_signing`` unsigned frames are dropped
too, and an autopilot whose HEARTBEAT is unsigned or signed with another key is refused by ``wait_heartbeat``
(LinkError, before anything is armed).
"""

from __future__ import annotations

import asyncio
import collections
import os
import struct
import time
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # mavutil's connections frame MAVLink 2; before mavutil is imported

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.link.decode import FrameDecoder  # noqa: E402
from offboard.link.modes import ARDUCOPTER_MODES, px4_mode_name  # noqa: E402
from offboard.link.stats import LinkStats  # noqa: E402
from offboard.link.statustext import StatusTextAssembler  # noqa: E402
from offboard.link.transport import LinkError, LinkTransport  # noqa: E402


@dataclass
class VehicleStatus:
    """What the link knows of the vehicle from its own messages."""

    system: int = 0
    component: int = 1
    autopilot: str = ""            # "px4" | "ardupilot" | "other"
    custom_mode: int = -1
    base_mode: int = 0
    armed: bool = False
    mode: str = ""
    landed_state: int = 0          # MAV_LANDED_STATE (0 undefined, 1 on ground, 2 in air, 3 taking off, 4 landing)
    heartbeat_wall_s: float = 0.0
    system_status: int = -1        # HEARTBEAT MAV_STATE (PX4: UNINIT until its pre-flight checks pass)
    statustext: collections.deque = field(default_factory=lambda: collections.deque(maxlen=50))  # complete texts
    texts: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))  # (wall s, Text)
    text_count: int = 0            # complete texts so far (texts keeps the newest 200)
    vehicle_ms: int = -1           # newest vehicle time seen (time_boot_ms of any message, TIMESYNC ts1)
    estimator_flags: int | None = None   # ESTIMATOR_STATUS.flags (PX4)
    ekf_flags: int | None = None         # EKF_STATUS_REPORT.flags (ArduPilot)
    sensors_health: int | None = None    # SYS_STATUS onboard_control_sensors_health / _present / _enabled
    sensors_present: int | None = None
    sensors_enabled: int | None = None
    home_seen: bool = False              # HOME_POSITION received
    origin_seen: bool = False            # GPS_GLOBAL_ORIGIN received (ArduPilot: the EKF origin is set)
    signs: bool = False                  # its HEARTBEAT comes MAVLink 2 signed (it then drops unsigned frames)
    version: dict | None = None          # AUTOPILOT_VERSION: flight_sw_version, uid, capabilities, board_version
    params: dict = field(default_factory=dict)  # PARAM_VALUE: name -> value (integers decoded as the flavour sends)

    def is_offboard(self) -> bool:
        """PX4: OFFBOARD main mode; ArduPilot: GUIDED."""
        if self.autopilot == "ardupilot":
            return self.custom_mode == ARDUCOPTER_MODES["GUIDED"]
        return ((self.custom_mode >> 16) & 0xFF) == mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD


def autopilot_flavour(mav_autopilot: int) -> str:
    """A HEARTBEAT's MAV_AUTOPILOT as the flavour name: "px4", "ardupilot" or "other"."""
    return {mavlink.MAV_AUTOPILOT_PX4: "px4", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(mav_autopilot,
                                                                                                 "other")


_INT_FORMATS = {mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
                mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
                mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}


def _param_name(raw) -> str:
    return (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")


def _param_number(value: float, param_type: int, v: VehicleStatus) -> float:
    """A PARAM_VALUE's value as a number: PX4 copies an integer's bits into the float (bytewise encoding, its
    AUTOPILOT_VERSION says so), ArduPilot casts it."""
    fmt = _INT_FORMATS.get(param_type)
    caps = (v.version or {}).get("capabilities", 0)
    bytewise = bool(caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE) or (
        not caps and v.autopilot == "px4")
    if fmt is None or not bytewise:
        return float(value)
    raw = struct.pack("<f", value)
    return float(struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0])


class LinkReceiver(LinkTransport):
    """The receiving side of a Link: parses and dispatches what arrives, waits for the vehicle's heartbeat."""

    def __init__(self, url: str, *, target_system: int | None = None, **transport: Any):
        super().__init__(url, **transport)
        self.vehicle = VehicleStatus()
        self.target_system = target_system  # None: the first autopilot heard (component 1)
        self.signing_refusal = ""  # why the vehicle was refused (unsigned / other key), for wait_heartbeat
        self.stats = LinkStats()
        self._acks: dict[int, asyncio.Future] = {}  # command -> the future its COMMAND_ACK resolves
        self._heartbeat_seen: asyncio.Event | None = None
        self._texts = StatusTextAssembler()
        self._decoder = FrameDecoder(self.mav)

    def _on_bytes(self, data: bytes) -> bool:
        """Parse, log and dispatch incoming bytes; True if they carried a frame from the vehicle."""
        rx_ns = time.perf_counter_ns()
        # whole unsigned MAVLink 2 frames: the fast decoder (the same messages); anything else: pymavlink's parser
        msgs = self._decoder.decode(data) if self.signing is None else None
        if msgs is None:
            try:
                msgs = self.mav.parse_buffer(data)
            except Exception:  # the codec's own errors on garbage: drop, count
                self.counters["bad_data"] += 1
                return False
        if not msgs:
            return False
        from_vehicle = False
        now = time.time()
        tlog = self.tlog
        for m in msgs:
            if m._type == "BAD_DATA":
                if self.signing is not None and m.reason == "Invalid signature":
                    self._signing_drop(m.data)
                else:
                    self.counters["bad_data"] += 1
                continue
            if tlog is not None:
                tlog.write(m.get_msgbuf(), now)
            m._rx_ns = rx_ns  # arrival (perf_counter_ns) of the datagram/bytes that carried it
            src = m._header.srcSystem
            v = self.vehicle
            if v.system and src != v.system:
                self.counters["other_system"] += 1
                continue
            if v.system:
                self.stats.frame(src, m._header.srcComponent, m._header.seq)
            t = m._type
            if t == "HEARTBEAT":
                if m._header.srcComponent != 1 or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                    continue
                if not v.system:
                    if self.target_system is not None and src != self.target_system:
                        self.counters["other_system"] += 1
                        continue
                    v.system = src
                    v.component = m._header.srcComponent
                    v.autopilot = autopilot_flavour(m.autopilot)
                v.custom_mode = m.custom_mode
                v.base_mode = m.base_mode
                v.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                v.mode = (mavutil.mode_mapping_acm.get(m.custom_mode, f"MODE{m.custom_mode}")
                          if v.autopilot == "ardupilot" else px4_mode_name(m.custom_mode, m.base_mode))
                v.system_status = m.system_status
                v.signs = bool(getattr(m._header, "incompat_flags", 0) & mavlink.MAVLINK_IFLAG_SIGNED)
                v.heartbeat_wall_s = time.monotonic()
                assert self._heartbeat_seen is not None  # made by open(), before any frame arrives
                self._heartbeat_seen.set()
            elif not v.system:
                self.counters["before_heartbeat"] += 1
                continue
            elif t == "COMMAND_ACK":
                if m.target_system not in (0, self.mav.srcSystem):
                    self.counters["ack_for_other"] += 1
                    continue
                fut = self._acks.get(m.command)
                if fut is not None and not fut.done() and m.result != mavlink.MAV_RESULT_IN_PROGRESS:
                    fut.set_result(m.result)
            elif t == "EXTENDED_SYS_STATE":
                v.landed_state = m.landed_state
            elif t == "STATUSTEXT":
                for txt in self._texts.feed(m.severity, m.text, getattr(m, "id", 0), getattr(m, "chunk_seq", 0)):
                    v.statustext.append(txt.text)
                    v.texts.append((time.monotonic(), txt))
                    v.text_count += 1
            elif t == "TIMESYNC":
                if m.tc1 == 0 and m.ts1 > 0:
                    self._vehicle_time(int(m.ts1 // 1_000_000))
                elif m.tc1 != 0 and self.stats.probe_reply(int(m.ts1), int(m.tc1), rx_ns):
                    self.counters["timesync_probe_replies"] += 1
            elif t == "ESTIMATOR_STATUS":
                v.estimator_flags = int(m.flags)
            elif t == "EKF_STATUS_REPORT":
                v.ekf_flags = int(m.flags)
            elif t == "SYS_STATUS":
                v.sensors_health, v.sensors_present, v.sensors_enabled = (
                    int(m.onboard_control_sensors_health), int(m.onboard_control_sensors_present),
                    int(m.onboard_control_sensors_enabled))
            elif t == "HOME_POSITION":
                v.home_seen = True
            elif t == "GPS_GLOBAL_ORIGIN":
                v.origin_seen = True
            elif t == "AUTOPILOT_VERSION":
                v.version = {"flight_sw_version": int(m.flight_sw_version), "uid": int(m.uid),
                             "capabilities": int(m.capabilities), "board_version": int(m.board_version)}
            elif t == "PARAM_VALUE":
                v.params[_param_name(m.param_id)] = _param_number(m.param_value, m.param_type, v)
            tb = getattr(m, "time_boot_ms", None)
            if tb is not None:
                self._vehicle_time(int(tb))
            self.counters["received"] += 1
            from_vehicle = True
            self._queue.put_nowait(m)
        return from_vehicle

    def _vehicle_time(self, ms: int) -> None:
        v = self.vehicle
        if ms > v.vehicle_ms or v.vehicle_ms - ms > 10_000:  # newer, or the vehicle rebooted
            v.vehicle_ms = ms

    def expire_texts(self) -> None:
        """Complete the STATUSTEXTs whose last chunk never came (call now and then)."""
        v = self.vehicle
        for txt in self._texts.expire():
            v.statustext.append(txt.text)
            v.texts.append((time.monotonic(), txt))
            v.text_count += 1

    def _signing_drop(self, frame) -> None:
        """A frame the signing guard dropped: count it; an autopilot heartbeat refused -> refuse the vehicle."""
        guard = self.signing
        assert guard is not None  # only the guard calls this
        for k, n in guard.counters().items():
            if k.startswith("signing_dropped"):
                self.counters[k] = n
        if len(frame) < 10 or frame[0] != mavlink.PROTOCOL_MARKER_V2:
            return
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
        src, comp = frame[5], frame[6]
        if msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT or comp != 1 or self.vehicle.system:
            return
        if self.target_system is not None and src != self.target_system:
            return
        why = {"unsigned": "sends unsigned frames", "bad_signature": "signs with another key",
               "replay": "sends replayed or stale signed frames"}.get(guard.last_drop, "fails the signature check")
        self.signing_refusal = (f"the autopilot (system {src}) {why}; refusing it with --require-signing: give the "
                                "vehicle the same --signing-key, or drop --require-signing"
                                if why.startswith("sends unsigned")
                                else f"the autopilot (system {src}) {why}; give both sides the same --signing-key")
        if self._heartbeat_seen is not None:
            self._heartbeat_seen.set()

    async def recv(self):
        """The next message from the vehicle (None when a stream connection closed)."""
        return await self._queue.get()

    def recv_nowait(self):
        """The next queued message or None when the queue is empty (for draining bursts)."""
        try:
            return self._queue.get_nowait()
        except asyncio.QueueEmpty:
            return None

    async def wait_heartbeat(self, timeout_s: float = 10.0) -> VehicleStatus:
        """Wait for a heartbeat from an autopilot (component 1); detects PX4 or ArduPilot from it."""
        try:
            assert self._heartbeat_seen is not None, "open() the link first"
            async with asyncio.timeout(timeout_s):  # not wait_for: it can lose a cancellation (3.11)
                await self._heartbeat_seen.wait()
        except TimeoutError:
            if self.signing_refusal:
                raise LinkError(self.signing_refusal) from None
            raise LinkError(f"no autopilot heartbeat on {self.url} within {timeout_s:g} s; "
                            "check the connection string and that the vehicle is running") from None
        if not self.vehicle.system and self.signing_refusal:
            raise LinkError(self.signing_refusal)
        return self.vehicle
