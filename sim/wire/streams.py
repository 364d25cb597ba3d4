"""Which telemetry each link streams, at what rate, and when the next one is due (sim time, integer us).

Stream rates are per link, as in PX4 and ArduPilot: PX4 starts each link with its mode's defaults ("onboard" on
the offboard link, "normal" on the GCS link and on TCP clients); ArduPilot sends only HEARTBEAT until asked
(REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL). Every stream is due at multiples of its interval, rounded up to
the 1 ms event grid, so schedules never drift.
"""

from __future__ import annotations

import math
from collections import deque
from enum import StrEnum

from sim.autopilot.modes import Flavour
from sim.autopilot.modes import mavlink as M
from sim.clock.grid import STEP_US


class LinkKind(StrEnum):
    """What a link is for: the offboard UDP link, the GCS UDP link, or a TCP client (ArduPilot SITL style)."""

    OFFBOARD = "offboard"
    GCS = "gcs"
    TCP = "tcp"


CONTROL_KINDS = frozenset((LinkKind.OFFBOARD, LinkKind.TCP))  # the links a controller flies through

# the messages the sim can stream or send on request, by name (stream names are MAVLink message names)
MSG_IDS = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE_QUATERNION": M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE,
    "ODOMETRY": M.MAVLINK_MSG_ID_ODOMETRY,
    "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "BATTERY_STATUS": M.MAVLINK_MSG_ID_BATTERY_STATUS,
    "TIMESYNC": M.MAVLINK_MSG_ID_TIMESYNC,
    "AUTOPILOT_VERSION": M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    "VFR_HUD": M.MAVLINK_MSG_ID_VFR_HUD,
    "SYSTEM_TIME": M.MAVLINK_MSG_ID_SYSTEM_TIME,
    "POSITION_TARGET_LOCAL_NED": M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    "ESTIMATOR_STATUS": M.MAVLINK_MSG_ID_ESTIMATOR_STATUS,  # PX4 only
    "EKF_STATUS_REPORT": M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,  # ArduPilot only
    "GPS_GLOBAL_ORIGIN": M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
}
FLAVOUR_ONLY = {"ESTIMATOR_STATUS": Flavour.PX4, "EKF_STATUS_REPORT": Flavour.ARDUPILOT}
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}

# PX4-like default rates (Hz) per link kind. PX4 "onboard" mode on the offboard link, "normal" on the GCS link.
PX4_RATES = {
    LinkKind.OFFBOARD: {"HEARTBEAT": 1, "SYS_STATUS": 5, "EXTENDED_SYS_STATE": 5, "LOCAL_POSITION_NED": 50,
                        "ATTITUDE_QUATERNION": 50, "ATTITUDE": 25, "ODOMETRY": 30, "GLOBAL_POSITION_INT": 50,
                        "HOME_POSITION": 0.5, "BATTERY_STATUS": 1, "VFR_HUD": 4, "SYSTEM_TIME": 1,
                        "POSITION_TARGET_LOCAL_NED": 10},
    LinkKind.GCS: {"HEARTBEAT": 1, "SYS_STATUS": 1, "EXTENDED_SYS_STATE": 1, "LOCAL_POSITION_NED": 10,
                   "ATTITUDE_QUATERNION": 10, "ATTITUDE": 20, "GLOBAL_POSITION_INT": 5, "HOME_POSITION": 0.5,
                   "BATTERY_STATUS": 0.5, "VFR_HUD": 4, "SYSTEM_TIME": 1},
}
# ArduPilot sends only HEARTBEAT until asked (REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL)
ARDUPILOT_RATES = {"HEARTBEAT": 1}
# --startup realistic adds what the real autopilots stream unasked: PX4 ESTIMATOR_STATUS 1 Hz and TIMESYNC requests
# 10 Hz on the offboard link; ArduPilot a TIMESYNC request every 10 s on every link (in lockstep the boundary
# TIMESYNC requests take the place of these)
PX4_REALISTIC_EXTRA = {LinkKind.OFFBOARD: {"ESTIMATOR_STATUS": 1, "TIMESYNC": 10}, LinkKind.GCS: {}}
ARDUPILOT_REALISTIC_EXTRA = {"TIMESYNC": 0.1}
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM_*) -> messages, as ArduPilot groups them
DATA_STREAM_GROUPS = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "POSITION_TARGET_LOCAL_NED"),
    M.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    M.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    M.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    M.MAV_DATA_STREAM_EXTRA3: ("BATTERY_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME", "EKF_STATUS_REPORT"),
}


def default_rates(flavour: str, kind: str, realistic: bool, lockstep: bool) -> dict[str, float]:
    """Default stream rates (Hz) of a link of this kind for this flavour."""
    if flavour == Flavour.PX4:
        table = LinkKind.GCS if kind == LinkKind.TCP else LinkKind(kind)
        rates = dict(PX4_RATES[table])
        if realistic:
            rates.update(PX4_REALISTIC_EXTRA[table])
    else:
        rates = dict(ARDUPILOT_RATES)
        if realistic:
            rates.update(ARDUPILOT_REALISTIC_EXTRA)
    if realistic and lockstep:
        rates.pop("TIMESYNC", None)
    return rates


def _on_grid(t_us: int) -> int:
    return -(-int(t_us) // STEP_US) * STEP_US


class Stream:
    """One periodic message on one link: due at multiples of interval_us (on the 1 ms grid)."""

    __slots__ = ("name", "interval_us", "next_us", "k")

    def __init__(self, name: str, interval_us: int, now_us: int):
        self.name = name
        self.set_interval(interval_us, now_us)

    def set_interval(self, interval_us: int, now_us: int) -> None:
        self.interval_us = int(interval_us)
        if self.interval_us <= 0:
            self.next_us = math.inf
            return
        self.k = now_us // self.interval_us + 1  # the first multiple strictly after now (now's sends are done)
        self.next_us = _on_grid(self.k * self.interval_us)

    def advance(self) -> None:
        self.k += 1
        self.next_us = _on_grid(self.k * self.interval_us)


class LinkState:
    """A link plus its stream table, its queue of received messages and its packet counts."""

    def __init__(self, link, kind: str, rates: dict[str, float], now_us: int):
        self.link = link
        self.kind = LinkKind(kind)
        self.control = self.kind in CONTROL_KINDS
        self.pending: deque = deque()  # received, not yet handled (lockstep: handled at boundaries)
        self.packets_in = 0  # messages handled (after signing checks)
        self.packets_out = 0
        self.state_sent_us: int | None = None  # sim time of the last LOCAL_POSITION_NED sent (once per boundary)
        # PX4: STATUSTEXT id, a per-link counter that every text increments. PX4 starts it at 0 but has used 0 for
        # its boot text ("[logger] ...") before a client hears anything; start at 1 so that no chunked text gets
        # id 0, which means "a single chunk" to a client.
        self.text_id = 1
        self.defaults = {n: int(round(1e6 / hz)) for n, hz in rates.items() if hz > 0}
        self.streams: dict[str, Stream] = {}
        for n, iv in self.defaults.items():
            self.streams[n] = Stream(n, iv, now_us - 1)

    def set_rate(self, name: str, interval_us: int, now_us: int) -> None:
        """interval_us: > 0 the interval, 0 this link's default, < 0 off."""
        if interval_us == 0:
            interval_us = self.defaults.get(name, -1)
        if interval_us > 0:
            interval_us = max(interval_us, STEP_US)
        s = self.streams.get(name)
        if s is None:
            s = self.streams[name] = Stream(name, interval_us, now_us)
        else:
            s.set_interval(interval_us, now_us)

    def next_due(self) -> float:
        return min((s.next_us for s in self.streams.values()), default=math.inf)
