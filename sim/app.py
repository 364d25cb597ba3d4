"""The vehicle process: a Quadrotor flown by an Autopilot, spoken to over MAVLink links, paced by a Clock.

Loop (sim time in integer microseconds, physics on the 1 ms grid):
  at each event time t (a stream due, the 100 Hz autopilot tick, a lockstep boundary):
    read every socket without blocking and handle the messages (engaged lockstep: only at boundaries, see
      `poll`, so that every message takes effect at a boundary fixed by its send order: reproducible runs),
    send the telemetry due at t (state at t, time_boot_ms = t // 1000),
    at a lockstep boundary send LOCAL_POSITION_NED (once the estimator offers one) and a TIMESYNC request
      (tc1 = 0, ts1 = boundary ns) on every control link and, if engaged, hold the clock until the answer
      arrives (a setpoint stamped >= the boundary or a TIMESYNC reply with ts1 >= it; select() on the sockets)
      or the wall timeout passes,
    run the autopilot tick (mode logic -> acceleration and yaw setpoint),
    wait (select() on the sockets) until the wall clock allows the next event, unless lockstep is engaged,
    step the physics in one chunk to the next event.
Nothing a peer sends can stop the loop: every handler is wrapped, errors are counted (`stats`).

Start-up (sim/startup.py, --startup realistic by default, all in vehicle time): the estimator warms up as the real
autopilot's does (messages withheld until their estimate exists, readiness words in HEARTBEAT / SYS_STATUS /
ESTIMATOR_STATUS / EKF_STATUS_REPORT, arming refused with the autopilot's own result and text), long STATUSTEXTs go
out in chunks (id, chunk_seq), and the ArduPilot flavour holds its clock at t = 0 until its first TCP client.
--startup instant: ready at t = 0, texts cut to 50 characters. --estimate-noise (sim/estimate_noise.py): noise on
the published estimate only.

MAVLink 2, system 1 + instance, component 1. Sent (PX4 default rates in Hz, offboard link / GCS link;
ArduPilot: HEARTBEAT only until REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL):
  HEARTBEAT 1/1, SYS_STATUS 5/1, EXTENDED_SYS_STATE 5/1, LOCAL_POSITION_NED 50/10, ATTITUDE_QUATERNION 50/10,
  ATTITUDE 25/20, ODOMETRY 30/- (LOCAL_NED pose, BODY_FRD velocity), GLOBAL_POSITION_INT 50/5,
  POSITION_TARGET_LOCAL_NED 10/-, HOME_POSITION 0.5/0.5, BATTERY_STATUS 1/0.5, VFR_HUD 4/4, SYSTEM_TIME 1/1;
  realistic start-up adds PX4 ESTIMATOR_STATUS 1/- and TIMESYNC requests 10/- (paced clock), ArduPilot TIMESYNC
  requests every 10 s, EKF_STATUS_REPORT in its EXTRA3 group, GPS_GLOBAL_ORIGIN and HOME_POSITION at its origin;
  on request: AUTOPILOT_VERSION, HOME_POSITION, MESSAGE_INTERVAL, PARAM_VALUE, TIMESYNC (answers tc1 = 0
  with tc1 = sim time ns), MISSION_COUNT 0; STATUSTEXT for events and rejections (rate-limited); COMMAND_ACK.
Handled: COMMAND_LONG / COMMAND_INT (every one addressed to us is acked: ACCEPTED, DENIED, FAILED or
  UNSUPPORTED; commands for other components are left alone): COMPONENT_ARM_DISARM (pre-arm checks; 21196
  forces), NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_LOITER_UNLIM, DO_SET_MODE, DO_CHANGE_SPEED,
  DO_REPOSITION (COMMAND_INT), SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
  REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION; SET_MODE; SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED and
  BODY_NED; position, velocity, acceleration per axis; NaN in a used field, the FORCE bit, another target or
  frame: rejected); PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET; REQUEST_DATA_STREAM (ArduPilot);
  TIMESYNC; MISSION_REQUEST_LIST. Everything else is ignored.
Signing (--signing-key, sim/signing.py): every link signs all it sends; only frames signed with the key and a
  fresh timestamp reach the handlers above (unsigned HEARTBEAT and RADIO_STATUS excepted); rejections are
  counted and said in one STATUSTEXT per wall second at most ("Signing: N rejected (unsig U bad B old O)").
"""

from __future__ import annotations

import inspect
import math
from collections import deque
import select
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np

from sim.autopilot import (
    MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4, MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED, MAV_SEVERITY_INFO, MAV_SEVERITY_WARNING, Autopilot,
)
from sim.clock import Clock, Lockstep, wall_now
from sim.estimate_noise import EstimateNoise
from sim.mavlink_io import TcpServer, UdpLink, mavlink, ned_to_geodetic, statustext_chunks
from sim.params_mavlink import ParamTable
from sim.quadrotor import Quadrotor
from sim.startup import Startup

TICK_US = 10_000  # autopilot (position controller / mode logic) at 100 Hz
STEP_US = 1_000  # event grid: the physics step
MAX_LAG_S = 0.05  # paced clock: behind the wall clock by more than this, the sim drops the lag (counted)
UINT16_MAX = 65535

M = mavlink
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
FLAVOUR_ONLY = {"ESTIMATOR_STATUS": "px4", "EKF_STATUS_REPORT": "ardupilot"}
MSG_NAMES = {v: k for k, v in MSG_IDS.items()}

# PX4-like default rates (Hz) per link kind. PX4 "onboard" mode on the offboard link, "normal" on the GCS link.
PX4_RATES = {
    "offboard": {"HEARTBEAT": 1, "SYS_STATUS": 5, "EXTENDED_SYS_STATE": 5, "LOCAL_POSITION_NED": 50,
                 "ATTITUDE_QUATERNION": 50, "ATTITUDE": 25, "ODOMETRY": 30, "GLOBAL_POSITION_INT": 50,
                 "HOME_POSITION": 0.5, "BATTERY_STATUS": 1, "VFR_HUD": 4, "SYSTEM_TIME": 1,
                 "POSITION_TARGET_LOCAL_NED": 10},
    "gcs": {"HEARTBEAT": 1, "SYS_STATUS": 1, "EXTENDED_SYS_STATE": 1, "LOCAL_POSITION_NED": 10,
            "ATTITUDE_QUATERNION": 10, "ATTITUDE": 20, "GLOBAL_POSITION_INT": 5, "HOME_POSITION": 0.5,
            "BATTERY_STATUS": 0.5, "VFR_HUD": 4, "SYSTEM_TIME": 1},
}
# ArduPilot sends only HEARTBEAT until asked (REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL)
ARDUPILOT_RATES = {"HEARTBEAT": 1}
# --startup realistic adds what the real autopilots stream unasked: PX4 ESTIMATOR_STATUS 1 Hz and TIMESYNC requests
# 10 Hz on the offboard link; ArduPilot a TIMESYNC request every 10 s on every link (in lockstep the boundary
# TIMESYNC requests take the place of these)
PX4_REALISTIC_EXTRA = {"offboard": {"ESTIMATOR_STATUS": 1, "TIMESYNC": 10}, "gcs": {}}
ARDUPILOT_REALISTIC_EXTRA = {"TIMESYNC": 0.1}
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM_*) -> messages, as ArduPilot groups them
DATA_STREAM_GROUPS = {
    2: ("SYS_STATUS", "POSITION_TARGET_LOCAL_NED"),  # EXTENDED_STATUS
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),  # POSITION
    10: ("ATTITUDE",),  # EXTRA1
    11: ("VFR_HUD",),  # EXTRA2
    12: ("BATTERY_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME", "EKF_STATUS_REPORT"),  # EXTRA3
}
POS_BITS, VEL_BITS = (1, 2, 4), (8, 16, 32)
DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (lat deg, lon deg, alt m AMSL)

# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR)
_SENSORS = (1 | 2 | 4 | 8 | 32 | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x4000 | 0x8000 | 0x200000 | 0x2000000)
_PREARM = 0x10000000


@dataclass
class SimConfig:
    """Everything `python -m sim` takes (see sim/__main__.py for the flags). Addresses are (host, port)."""

    autopilot: str = "px4"
    instance: int = 0
    udp_listen: tuple[str, int] | None = None
    udp_remote: tuple[str, int] | None = None
    gcs_listen: tuple[str, int] | None = None  # None: default; ("", 0) off
    gcs_remote: tuple[str, int] | None = None
    tcp: tuple[str, int] | None = None
    gcs_enabled: bool = True
    tcp_enabled: bool | None = None  # None: on for ardupilot only
    speedup: float = 1.0
    lockstep: bool = False
    lockstep_period_s: float = 0.1
    lockstep_timeout_s: float = 0.5
    lockstep_wait_start: bool = False  # hold at t = 0 until the first setpoint (runs reproducible from t = 0)
    seed: int = 0
    vehicle: str = "x500"
    start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    home: tuple[float, float, float] = DEFAULT_HOME
    disturbances: object = None  # sim.disturbances.DisturbanceConfig or None
    duration_s: float | None = None
    quiet: bool = False
    signing_key: bytes | None = None  # 32-byte MAVLink 2 signing key (sim/signing.py); None: unsigned links
    startup: str = "realistic"  # realistic: estimator warm-up, arming refusals, chunked texts (sim/startup.py)
    estimator_warmup_s: float | None = None  # warm-up length in vehicle seconds (None: per flavour)
    estimate_noise: str = "off"  # off | px4-sih | mocap (sim/estimate_noise.py)

    def resolved(self) -> "SimConfig":
        """Fill the instance-dependent defaults (PX4 SITL / ArduPilot SITL port conventions)."""
        i = int(self.instance)
        if not 0 <= i <= 200:
            raise ValueError("instance must be in 0..200")
        c = SimConfig(**self.__dict__)
        c.udp_listen = c.udp_listen or ("127.0.0.1", 14580 + i)
        c.udp_remote = c.udp_remote or ("127.0.0.1", 14540 + i)
        c.gcs_listen = c.gcs_listen or ("127.0.0.1", 18570 + i)
        c.gcs_remote = c.gcs_remote or ("127.0.0.1", 14550)
        if c.tcp_enabled is None:
            c.tcp_enabled = c.autopilot == "ardupilot" or self.tcp is not None
        c.tcp = c.tcp or ("127.0.0.1", 5760 + 10 * i)
        return c

    @property
    def system_id(self) -> int:
        return 1 + int(self.instance)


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


def _on_grid(t_us: int) -> int:
    return -(-int(t_us) // STEP_US) * STEP_US


class LinkState:
    """A link plus its stream table (stream rates are per link, as in PX4 and ArduPilot)."""

    def __init__(self, link, kind: str, rates: dict[str, float], now_us: int):
        self.link = link
        self.kind = kind
        self.pending: deque = deque()  # received, not yet handled (lockstep: handled at boundaries)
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


@dataclass
class SimStats:
    handler_errors: int = 0
    last_error: str = ""
    messages_in: int = 0
    messages_out: int = 0
    chunks: int = 0
    lockstep_holds: int = 0
    lockstep_misses: int = 0
    overruns: int = 0
    foreign_stamps: int = 0  # setpoints stamped later than the vehicle's clock (not lockstep answers)


def _make_quadrotor(cfg: SimConfig) -> Quadrotor:
    """Build the Quadrotor with whatever of the documented keywords its constructor takes."""
    accepted = inspect.signature(Quadrotor.__init__).parameters
    kwargs = dict(position_ned=tuple(cfg.start_ned), yaw=cfg.start_yaw_rad, seed=cfg.seed, ground_z_ned=0.0)
    if "params" in accepted:
        kwargs["params"] = cfg.vehicle
    if "disturbances" in accepted and cfg.disturbances is not None:
        kwargs["disturbances"] = cfg.disturbances
    in_air = cfg.start_ned[2] < -1e-6
    if in_air and "hover" in accepted:
        kwargs["hover"] = True
    return Quadrotor(**kwargs)


class Vehicle:
    """The whole simulated vehicle process (without the CLI): build with a SimConfig, then `run()`."""

    def __init__(self, cfg: SimConfig, out=None):
        self.cfg = cfg = cfg.resolved()
        self.out = out if out is not None else sys.stdout
        self.flavour = cfg.autopilot
        if self.flavour not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot must be px4 or ardupilot, not {self.flavour!r}")
        self.system_id = cfg.system_id
        _make_quadrotor(cfg).step(0.001, (0.0, 0.0, 0.0), 0.0)  # warm up (compiles / loads the physics kernel)
        self.quad = _make_quadrotor(cfg)
        self.params = ParamTable(self.flavour, self.system_id)
        self.autopilot = Autopilot(self.quad, self.params, self.flavour, self.system_id, 1)
        self.autopilot.home_alt_amsl_m = cfg.home[2]
        self.autopilot.home_ned = np.array([cfg.start_ned[0], cfg.start_ned[1], 0.0])
        self.startup = Startup(self.flavour, cfg.startup, cfg.estimator_warmup_s, in_air=cfg.start_ned[2] < -1e-6)
        self.autopilot.startup = self.startup
        self.noise = EstimateNoise(cfg.estimate_noise, cfg.seed)
        self._ap_text_id = 0  # ArduPilot: one id counter for all long (chunked) texts
        if cfg.start_ned[2] < -1e-6:  # starting in the air: armed, holding there
            self.quad.armed = True
            self.autopilot.armed_since_us = 0
            self.autopilot.has_flown = True
            self.autopilot.mode = "HOLD" if self.flavour == "px4" else "LOITER"
            self.autopilot.hold_point = np.array(cfg.start_ned, dtype=float)
        self.clock = Clock(cfg.speedup if not cfg.lockstep else 1.0)
        self.lockstep = Lockstep(period_us=int(round(cfg.lockstep_period_s * 1e6)), timeout_s=cfg.lockstep_timeout_s)
        if cfg.lockstep:
            if self.lockstep.period_us < STEP_US or self.lockstep.period_us % STEP_US:
                raise ValueError("lockstep period must be a positive multiple of 0.001 s")
            if not cfg.lockstep_timeout_s > 0:
                raise ValueError("lockstep timeout must be > 0 s")
        self.stats = SimStats()
        self.links: list[LinkState] = []
        rates_for = self._rates
        self.offboard = LinkState(UdpLink("offboard", cfg.udp_listen, cfg.udp_remote, self.system_id), "offboard",
                                  rates_for("offboard"), 0)
        self.links.append(self.offboard)
        self.gcs = None
        if cfg.gcs_enabled:
            self.gcs = LinkState(UdpLink("gcs", cfg.gcs_listen, cfg.gcs_remote, self.system_id), "gcs",
                                 rates_for("gcs"), 0)
            self.links.append(self.gcs)
        self.tcp_server = TcpServer(cfg.tcp, self.system_id) if cfg.tcp_enabled else None
        self.signing = None  # sim.signing.SigningGuard: signs all sent; drops unsigned/forged/replayed (counted)
        if cfg.signing_key is not None:
            from sim.signing import SigningGuard

            self.signing = SigningGuard(cfg.signing_key)
            for i, ls in enumerate(self.links):
                self.signing.attach(ls.link.mav, link_id=i)
        self.accel_sp = np.array([0.0, 0.0, 9.80665])
        self.yaw_sp = float(self.quad.euler[2])
        self._next_tick_us = 0
        self._lpn_sent_at: dict[int, int] = {}
        self._stop = False
        self._boundary_done_us = -1
        self._snap_t = -1
        self._peers_noted: set = set()
        self._snap = None
        self.truth = None  # sim.mqtt_truth.TruthPublisher when --mqtt is given (offer() at every event)
        self.truth_log = None  # sim.truth_log.TruthLog when --truth-log is given (offer() at every event)

    def _rates(self, kind: str) -> dict[str, float]:
        """Default stream rates (Hz) of a link of this kind ("offboard", "gcs", "tcp") for this flavour."""
        if self.flavour == "px4":
            rates = dict(PX4_RATES["gcs" if kind == "tcp" else kind])
            if self.startup.realistic:
                rates.update(PX4_REALISTIC_EXTRA["gcs" if kind == "tcp" else kind])
                if self.cfg.lockstep:
                    rates.pop("TIMESYNC", None)
            return rates
        rates = dict(ARDUPILOT_RATES)
        if self.startup.realistic:
            rates.update(ARDUPILOT_REALISTIC_EXTRA)
            if self.cfg.lockstep:
                rates.pop("TIMESYNC", None)
        return rates

    # ---------------------------------------------------------------- lifecycle
    def ready_line(self) -> str:
        c = self.cfg
        parts = [f"sim ready: {self.flavour} instance {c.instance} sysid {self.system_id} compid 1",
                 f"offboard udp listen {c.udp_listen[0]}:{self.offboard.link.listen[1]} send {c.udp_remote[0]}:{c.udp_remote[1]}"]
        if self.gcs:
            parts.append(f"gcs udp listen {c.gcs_listen[0]}:{self.gcs.link.listen[1]} send {c.gcs_remote[0]}:{c.gcs_remote[1]}")
        if self.tcp_server:
            parts.append(f"tcp listen {c.tcp[0]}:{self.tcp_server.listen[1]}")
        if c.lockstep:
            clock = f"lockstep period {c.lockstep_period_s:g} s timeout {c.lockstep_timeout_s:g} s"
            if c.lockstep_wait_start:
                clock += " waiting at t=0 for the first setpoint"
        else:
            clock = f"speedup {c.speedup:g}"
        parts.append(f"clock {clock}")
        parts.append(f"vehicle {c.vehicle} seed {c.seed}")
        st = self.startup
        if st.realistic:
            parts.append(f"startup realistic (estimator ready at t={st.warmup_s_effective:g} s vehicle time)")
        else:
            parts.append("startup instant")
        if self._waits_for_tcp():
            parts.append("clock starts when the first tcp client connects")
        if self.noise.enabled:
            parts.append(f"estimate noise {self.noise.preset}")
        if self.signing is not None:
            parts.append("signing on")
        return ", ".join(parts)

    def request_stop(self, *_args) -> None:
        self._stop = True

    def close(self) -> None:
        for ls in self.links:
            try:
                ls.link.close()
            except Exception:
                pass
        if self.tcp_server:
            self.tcp_server.close()
        if self.truth is not None:
            self.truth.close()
            print(self.truth.summary(), file=sys.stderr, flush=True)
        if self.truth_log is not None:
            self.truth_log.close()

    # ---------------------------------------------------------------- I/O helpers
    def _fds(self) -> list:
        fds = [ls.link for ls in self.links if not ls.link.closed]
        if self.tcp_server:
            fds.append(self.tcp_server)
        return fds

    def poll(self, timeout_s: float = 0.0, until_answer: bool = False) -> int:
        """Wait up to timeout_s for traffic on any socket, read it all, then handle the queued messages in order.

        until_answer (lockstep hold): on the control links, stop right after the setpoint that releases the
        clock; what came after it waits in the queue for the next boundary. With no socket reads between
        boundaries while lockstep is engaged, every message then takes effect at a boundary fixed by the
        order the client sent it in: the run is reproducible, commands included."""
        self._read(0.0 if any(ls.pending for ls in self.links) else timeout_s)
        n = 0
        for ls in list(self.links):
            q = ls.pending
            control = ls.kind in ("offboard", "tcp")
            while q:
                m = q.popleft()
                n += 1
                self.stats.messages_in += 1
                try:
                    self.handle(m, ls)
                except Exception as exc:
                    self._error(f"{m.get_type()}: {type(exc).__name__}: {exc}")
                if until_answer and control and not self.lockstep.holding:
                    break
        self.links = [ls for ls in self.links if not (ls.kind == "tcp" and ls.link.closed and not ls.pending)]
        if self.signing is not None and self.signing.rejected:
            self._report_signing()
        return n

    def _report_signing(self) -> None:
        """Rejected (unsigned, forged, replayed) frames: one STATUSTEXT with the running count, <= 1 per wall s."""
        text = self.signing.report_due(wall_now())
        if text:
            self.autopilot.say(MAV_SEVERITY_WARNING, text)
            self.flush_events()

    def _read(self, timeout_s: float) -> None:
        """select() up to timeout_s, then read every readable socket into its link's queue."""
        fds = self._fds()
        if timeout_s > 0:
            try:
                readable, _, _ = select.select(fds, [], [], timeout_s)
            except InterruptedError:
                return
            except ValueError:
                readable = fds
            if not readable:
                return
        else:
            readable = fds
        if self.tcp_server and self.tcp_server in readable:
            for tl in self.tcp_server.accept():
                if self.signing is not None:
                    self.signing.attach(tl.mav, link_id=len(self.links))
                self.links.append(LinkState(tl, "tcp", self._rates("tcp"), self.clock.t_us))
        for ls in self.links:
            if (timeout_s > 0 and ls.link not in readable) or ls.link.closed:
                continue
            try:
                n_peers = len(getattr(ls.link, "peers", ()))
                ls.pending.extend(ls.link.receive())
            except Exception as exc:  # socket trouble must not end the vehicle
                self._error(f"receive on {ls.link.name}: {exc}")
                continue
            if len(getattr(ls.link, "peers", ())) > n_peers:
                self._note_new_peers(ls.link)

    def _note_new_peers(self, link) -> None:
        """PX4 SITL behaviour: replies go to the configured remote, not to the sender; say so once per peer."""
        for peer in sorted(link.peers - self._peers_noted):
            self._peers_noted.add(peer)
            if tuple(peer) != tuple(link.remote) and not self.cfg.quiet:
                print(f"sim: {link.name} link: traffic from {peer[0]}:{peer[1]}; replies go to the configured remote "
                      f"{link.remote[0]}:{link.remote[1]} (as PX4 SITL), not to the sender", file=sys.stderr)

    def _error(self, text: str) -> None:
        self.stats.handler_errors += 1
        self.stats.last_error = text
        if not self.cfg.quiet:
            print(f"sim: handler error: {text}", file=sys.stderr)

    def send(self, ls: LinkState, msg) -> None:
        ls.link.send(msg)
        self.stats.messages_out += 1

    def send_all(self, make) -> None:
        for ls in self.links:
            self.send(ls, make(ls.link.mav))

    def flush_events(self) -> None:
        """Send the queued STATUSTEXTs on every link. Realistic start-up: a text over 50 characters goes out in
        chunks (id, chunk_seq) the way the flavour's autopilot sends it (sim.mavlink_io.statustext_chunks);
        instant: cut to 50 characters, id 0, as before."""
        ev = self.autopilot.events
        while ev:
            e = ev.pop(0)
            raw = e.text.encode("ascii", "replace")
            if not self.startup.realistic:
                text = raw[:50]
                self.send_all(lambda mav: mav.statustext_encode(e.severity, text))
            elif self.flavour == "px4":
                for ls in self.links:
                    for chunk, seq in statustext_chunks(raw, "px4"):
                        self.send(ls, ls.link.mav.statustext_encode(e.severity, chunk, ls.text_id, seq))
                    ls.text_id = ls.text_id % 0xFFFF + 1
            else:
                text_id = 0
                if len(raw) > 50:
                    self._ap_text_id = self._ap_text_id % 0xFFFF + 1
                    text_id = self._ap_text_id
                chunks = statustext_chunks(raw, "ardupilot")
                for ls in self.links:
                    for chunk, seq in chunks:
                        self.send(ls, ls.link.mav.statustext_encode(e.severity, chunk, text_id, seq))
            if not self.cfg.quiet:
                print(f"sim: [{self.clock.t_s:9.3f}] {e.text.rstrip()}", file=sys.stderr)

    # ---------------------------------------------------------------- message handling
    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.system_id) and target_component in (0, 1)

    def handle(self, m, ls: LinkState) -> None:
        t = m.get_type()
        ap = self.autopilot
        ap.now_us = self.clock.t_us  # messages are stamped with the sim time they are handled at
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            if ls.kind in ("offboard", "tcp") and self.cfg.lockstep and self._for_me(m.target_system, m.target_component):
                if m.time_boot_ms <= self.clock.t_us // 1000:  # a stamp from the future is another clock's
                    self.lockstep.answer(int(m.time_boot_ms), wall_now())
                else:
                    self.stats.foreign_stamps += 1
            ap.setpoint_local_ned(m.time_boot_ms, m.target_system, m.target_component, m.coordinate_frame, m.type_mask,
                                  (m.x, m.y, m.z), (m.vx, m.vy, m.vz), (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate)
        elif t == "COMMAND_LONG":
            if self._for_me(m.target_system, m.target_component):
                p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
                self._command(m.command, p, m, ls)
        elif t == "COMMAND_INT":
            if self._for_me(m.target_system, m.target_component):
                x = math.nan if m.x == 2**31 - 1 else m.x * 1e-7  # INT32_MAX: not set
                y = math.nan if m.y == 2**31 - 1 else m.y * 1e-7
                p = [m.param1, m.param2, m.param3, m.param4, x, y, m.z]
                self._command(m.command, p, m, ls, is_int=True, frame=m.frame)
        elif t == "SET_MODE":
            if m.target_system in (0, self.system_id):
                res, text = ap.set_mode_word(m.base_mode, m.custom_mode)
                self._ack(ls, 176 if self.flavour == "px4" else 11, res, m)
                self._say_result(res, text)
        elif t == "PARAM_REQUEST_LIST":
            if self._for_me(m.target_system, m.target_component):
                for i, p in enumerate(self.params):
                    self._param_value(ls, p, i)
        elif t == "PARAM_REQUEST_READ":
            if self._for_me(m.target_system, m.target_component):
                if m.param_index >= 0:
                    p = self.params.at(m.param_index)
                else:
                    p = self.params.get(_param_name(m.param_id))
                if p is not None:
                    self._param_value(ls, p, self.params.index(p.name))
        elif t == "PARAM_SET":
            if self._for_me(m.target_system, m.target_component):
                name = _param_name(m.param_id)
                p = self.params.get(name)
                try:
                    p = self.params.set(name, m.param_value, m.param_type)
                except (KeyError, ValueError) as exc:
                    ap._say_limited("param:" + name, MAV_SEVERITY_WARNING, f"Param set rejected: {exc}"[:50])
                if p is not None:
                    self._param_value(ls, p, self.params.index(p.name))
        elif t == "REQUEST_DATA_STREAM":
            if self.flavour == "ardupilot" and m.target_system in (0, self.system_id):
                groups = list(DATA_STREAM_GROUPS) if m.req_stream_id == 0 else [m.req_stream_id]
                for g in groups:
                    for name in DATA_STREAM_GROUPS.get(g, ()):
                        iv = int(1e6 / m.req_message_rate) if (m.start_stop and m.req_message_rate > 0) else -1
                        ls.set_rate(name, iv, self.clock.t_us)
        elif t == "TIMESYNC":
            if m.tc1 == 0:
                self.send(ls, ls.link.mav.timesync_encode(self.clock.t_us * 1000, m.ts1))
            elif ls.kind in ("offboard", "tcp") and self.cfg.lockstep:
                # a reply to our request stamped ts1 = boundary ns answers that boundary like a setpoint does
                if 0 <= m.ts1 <= self.clock.t_us * 1000:
                    self.lockstep.answer(int(m.ts1 // 1_000_000), wall_now())
                else:
                    self.stats.foreign_stamps += 1
        elif t == "MISSION_REQUEST_LIST":
            if self._for_me(m.target_system, m.target_component):
                self.send(ls, ls.link.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(), 0,
                                                               getattr(m, "mission_type", 0)))
        elif t in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ACTUATOR_CONTROL_TARGET"):
            if getattr(m, "target_system", 0) in (0, self.system_id):
                ap.counters.setpoints_rejected += 1
                ap._say_limited("unsupported:" + t, MAV_SEVERITY_WARNING, f"{t} unsupported: use LOCAL_NED")
        # HEARTBEAT and everything else: nothing to do
        self.flush_events()

    def _say_result(self, res: int, text: str) -> None:
        if text:
            sev = MAV_SEVERITY_INFO if res == MAV_RESULT_ACCEPTED else MAV_SEVERITY_WARNING
            self.autopilot.say(sev, text)

    def _ack(self, ls: LinkState, command: int, result: int, m) -> None:
        self.send(ls, ls.link.mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _command(self, command: int, p: list[float], m, ls: LinkState, is_int: bool = False, frame: int = 0) -> None:
        """Every command for us gets exactly one COMMAND_ACK, also when its handler fails (MAV_RESULT_FAILED)."""
        try:
            res, follow = self._command_result(command, p, ls, is_int, frame)
        except Exception as exc:
            self._error(f"command {command}: {type(exc).__name__}: {exc}")
            res, follow = MAV_RESULT_FAILED, None
        self._ack(ls, command, res, m)
        if follow is not None:
            self.send(ls, follow(ls.link.mav))

    def _command_result(self, command: int, p: list[float], ls: LinkState, is_int: bool, frame: int):
        now = self.clock.t_us
        follow = None
        if command in (510, 511) and not all(math.isfinite(v) for v in p[:2]):
            res = MAV_RESULT_DENIED  # a NaN/inf message id or interval is bad input, not a handler failure
        elif command == 511:  # MAV_CMD_SET_MESSAGE_INTERVAL
            name = MSG_NAMES.get(int(p[0]))
            if name is None or name in ("AUTOPILOT_VERSION",) or FLAVOUR_ONLY.get(name, self.flavour) != self.flavour:
                res = MAV_RESULT_UNSUPPORTED
            else:
                ls.set_rate(name, int(p[1]), now)
                res = MAV_RESULT_ACCEPTED
        elif command == 510:  # MAV_CMD_GET_MESSAGE_INTERVAL
            name = MSG_NAMES.get(int(p[0]))
            if name is None:
                res = MAV_RESULT_UNSUPPORTED
            else:
                s = ls.streams.get(name)
                iv = s.interval_us if (s and s.interval_us > 0) else -1
                res = MAV_RESULT_ACCEPTED
                follow = lambda mav: mav.message_interval_encode(int(p[0]), iv)  # noqa: E731
        elif command in (512, 520, 410):  # REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION
            msg_id = int(p[0]) if command == 512 and math.isfinite(p[0]) else (148 if command == 520 else 242)
            name = MSG_NAMES.get(msg_id)
            if name is None or FLAVOUR_ONLY.get(name, self.flavour) != self.flavour:
                res = MAV_RESULT_UNSUPPORTED
            elif self._withheld(name, now):
                res = MAV_RESULT_FAILED  # not available yet (estimator warm-up)
            else:
                res = MAV_RESULT_ACCEPTED
                follow = lambda mav: self.encode(name, mav)  # noqa: E731
        elif command == 192 and is_int:  # MAV_CMD_DO_REPOSITION (COMMAND_INT, global frame)
            res, text = self._reposition(p, frame)
            self._say_result(res, text)
        else:
            res, text = self.autopilot.command(command, p)
            self._say_result(res, text)
        return res, follow

    def _reposition(self, p: list[float], frame: int) -> tuple[int, str]:
        ap = self.autopilot
        if not ap.armed or self.quad.landed:
            return MAV_RESULT_DENIED, "Reposition denied: not flying"
        lat, lon, alt = p[4], p[5], p[6]
        h_lat, h_lon, h_alt = self.cfg.home
        cur = np.array(self.quad.position_ned, dtype=float)
        n = (lat - h_lat) * math.pi / 180 * 6378137.0 if math.isfinite(lat) and lat != 0 else cur[0]
        e = ((lon - h_lon) * math.pi / 180 * 6378137.0 * math.cos(math.radians(h_lat))
             if math.isfinite(lon) and lon != 0 else cur[1])
        if math.isfinite(alt):
            d = -(alt - h_alt) if frame in (0, 5) else -alt  # GLOBAL(_INT): AMSL; RELATIVE_ALT(_INT): above home
        else:
            d = cur[2]
        if self.flavour == "px4":
            res, text = ap.set_mode(1, 4, 3)
        else:
            res, text = ap.request_mode_ardupilot(4)
        if res == MAV_RESULT_ACCEPTED:
            ap.hold_point = np.array([n, e, d])
        return res, text

    def _param_value(self, ls: LinkState, p, index: int) -> None:
        self.send(ls, ls.link.mav.param_value_encode(p.name.encode(), self.params.encode(p), p.type,
                                                     len(self.params), index))

    # ---------------------------------------------------------------- telemetry
    def _state(self):
        """The vehicle state at the current sim time as Python floats (read once per event time)."""
        t = self.clock.t_us
        if self._snap_t != t:
            q = self.quad
            self._snap = (np.asarray(q.position_ned).tolist(), np.asarray(q.velocity_ned).tolist(),
                          np.asarray(q.quaternion).tolist(), np.asarray(q.euler).tolist(),
                          np.asarray(q.angular_velocity_body).tolist())
            self._snap_t = t
        return self._snap

    def encode(self, name: str, mav):
        q = self.quad
        ap = self.autopilot
        t_ms = self.clock.t_us // 1000
        p, v, w, e, r = self._state()
        if name == "HEARTBEAT":
            status = self.startup.system_status(self.clock.t_us)
            return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR,
                                        MAV_AUTOPILOT_PX4 if self.flavour == "px4" else MAV_AUTOPILOT_ARDUPILOTMEGA,
                                        ap.base_mode, ap.custom_mode, ap.system_status if status is None else status, 3)
        if self.noise.enabled and name in ("LOCAL_POSITION_NED", "ODOMETRY", "GLOBAL_POSITION_INT"):
            dp, dv = self.noise.position, self.noise.velocity  # the published estimate's error (NED)
            p = [p[0] + dp[0], p[1] + dp[1], p[2] + dp[2]]
            v = [v[0] + dv[0], v[1] + dv[1], v[2] + dv[2]]
        if name == "LOCAL_POSITION_NED":
            return mav.local_position_ned_encode(t_ms, p[0], p[1], p[2], v[0], v[1], v[2])
        if name == "ATTITUDE_QUATERNION":
            return mav.attitude_quaternion_encode(t_ms, w[0], w[1], w[2], w[3], r[0], r[1], r[2], (0.0, 0.0, 0.0, 0.0))
        if name == "ATTITUDE":
            return mav.attitude_encode(t_ms, e[0], e[1], e[2], r[0], r[1], r[2])
        if name == "EXTENDED_SYS_STATE":
            return mav.extended_sys_state_encode(0, ap.landed_state)
        if name == "ODOMETRY":
            vb = (np.asarray(q.R).T @ np.asarray(v)).tolist()  # child frame BODY_FRD: velocity in the body
            nan21 = [math.nan] + [0.0] * 20
            return mav.odometry_encode(self.clock.t_us, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
                                       [w[0], w[1], w[2], w[3]], vb[0], vb[1], vb[2], r[0], r[1], r[2], nan21, nan21,
                                       0, M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)
        if name == "GLOBAL_POSITION_INT":
            if not self.startup.global_position_valid(self.clock.t_us):  # ArduPilot before its GPS fix: zeros
                return mav.global_position_int_encode(t_ms, 0, 0, 0, 0, 0, 0, 0, UINT16_MAX)
            lat, lon, alt = ned_to_geodetic(*self.cfg.home, p)
            hdg = int(round(math.degrees(e[2]) * 100)) % 36000
            rel = (ap.home_ned[2] - p[2]) * 1000.0
            return mav.global_position_int_encode(t_ms, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), _i32(rel),
                                                  _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), hdg)
        if name == "HOME_POSITION":
            h = ap.home_ned
            lat, lon, alt = ned_to_geodetic(*self.cfg.home, h)
            return mav.home_position_encode(_i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), h[0], h[1], h[2],
                                            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.clock.t_us)
        if name == "SYS_STATUS":
            volt, cur, rem = self._battery()
            present = enabled = _SENSORS | _PREARM
            health = _SENSORS | (0 if ap.prearm_failure() else _PREARM)
            if self.startup.realistic and self.flavour == "px4":  # PX4's own words, warm-up and ready
                present, enabled, health = self.startup.px4_sys_status(self.clock.t_us)
                if ap.prearm_failure():
                    health &= ~_PREARM
            return mav.sys_status_encode(present, enabled, health, 200, int(volt * 1000),
                                         int(cur * 100), rem, 0, 0, 0, 0, 0, 0)
        if name == "ESTIMATOR_STATUS":
            flags = self.startup.estimator_status_flags(self.clock.t_us)
            valid = flags & 0x08
            return mav.estimator_status_encode(self.clock.t_us, flags, 0.05 if valid else math.nan,
                                               0.05 if valid else math.nan, 0.03, 0.1 if valid else 0.0, 0.003, 0.0,
                                               0.3 if valid else 5.0, 0.3 if valid else 0.6)
        if name == "EKF_STATUS_REPORT":
            flags = self.startup.ekf_status_flags(self.clock.t_us)
            return mav.ekf_status_report_encode(flags, 0.01 if flags & 0x02 else 0.0,
                                                0.01 if flags & 0x08 else 0.0, 0.005, 0.03 if flags & 0x01 else 0.0,
                                                0.0, 0.0)
        if name == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = self.cfg.home
            return mav.gps_global_origin_encode(_i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), self.clock.t_us)
        if name == "BATTERY_STATUS":
            volt, cur, rem = self._battery()
            cell = int(volt * 1000 / 4)
            cells = [cell] * 4 + [UINT16_MAX] * 6
            used_mah = int((1.0 - ap.battery_remaining) * 5000)
            return mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, cells,
                                             int(cur * 100), used_mah, -1, rem)
        if name == "VFR_HUD":
            alt = self.cfg.home[2] - p[2]
            return mav.vfr_hud_encode(math.hypot(v[0], v[1]), math.hypot(v[0], v[1]),
                                      int(round(math.degrees(e[2]))) % 360, 50 if ap.armed else 0, alt, -v[2])
        if name == "POSITION_TARGET_LOCAL_NED":
            return self._position_target(mav, t_ms)
        if name == "SYSTEM_TIME":
            return mav.system_time_encode(0, t_ms)
        if name == "TIMESYNC":
            return mav.timesync_encode(0, self.clock.t_us * 1000)
        if name == "AUTOPILOT_VERSION":
            return self._autopilot_version(mav)
        raise KeyError(name)

    def _position_target(self, mav, t_ms: int):
        """What the autopilot is flying to: the offboard/guided setpoint as received (NED), or the Hold/Takeoff/
        Land target; afx..afz is the acceleration actually handed to the attitude layer (gravity excluded).
        Fields the target does not set are 0 with their type_mask bit set (as PX4 does for NaN)."""
        ap = self.autopilot
        pos = [math.nan] * 3
        vel = [math.nan] * 3
        sp = ap.setpoint
        if ap.mode in ("OFFBOARD", "GUIDED") and sp is not None and not ap.guided_stopped:
            pos, vel = sp.position.tolist(), sp.velocity.tolist()
        elif ap.mode in ("TAKEOFF",) and ap.takeoff_target_ned is not None:
            pos = list(ap.takeoff_target_ned)
        elif ap.mode in ("LAND",):
            pos = [ap.hold_point[0], ap.hold_point[1], math.nan]
            vel = [math.nan, math.nan, self.params.si("land_speed_mps")]
        elif ap.armed:
            pos = list(ap.hold_point)
        acc = [float(x) for x in self.accel_sp]
        mask = 0x0800  # yaw rate not given
        for bits, vals in ((POS_BITS, pos), (VEL_BITS, vel)):
            for b, x in zip(bits, vals):
                if not math.isfinite(x):
                    mask |= b
        pos = [float(x) if math.isfinite(x) else 0.0 for x in pos]
        vel = [float(x) if math.isfinite(x) else 0.0 for x in vel]
        return mav.position_target_local_ned_encode(t_ms, M.MAV_FRAME_LOCAL_NED, mask, pos[0], pos[1], pos[2],
                                                    vel[0], vel[1], vel[2], acc[0], acc[1], acc[2], ap.yaw_sp, 0.0)

    def _battery(self) -> tuple[float, float, int]:
        rem = self.autopilot.battery_remaining
        volt = 4 * (3.5 + 0.7 * rem)
        cur = 18.0 if (self.autopilot.armed and not self.quad.landed) else (2.0 if self.autopilot.armed else 0.3)
        return volt, cur, int(round(rem * 100))

    def _autopilot_version(self, mav):
        caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        if self.flavour == "px4":
            caps |= M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            version = (1 << 24) | (15 << 16) | (0 << 8) | 255
        else:
            caps |= M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            version = (4 << 24) | (5 << 16) | (0 << 8) | 255
        uid = 0x7475626566000000 + self.system_id
        return mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)

    def _withheld(self, name: str, t_us: int) -> bool:
        """A message the autopilot does not send yet (estimator warm-up, sim/startup.py) or never (another
        flavour's message)."""
        st = self.startup
        if name in ("LOCAL_POSITION_NED", "ODOMETRY"):
            return not st.local_position_valid(t_us)
        if name in ("ATTITUDE", "ATTITUDE_QUATERNION"):
            return not st.attitude_valid(t_us)
        if name == "GLOBAL_POSITION_INT":
            return self.flavour == "px4" and not st.global_position_valid(t_us)
        if name in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
            return not st.origin_set(t_us)
        only = FLAVOUR_ONLY.get(name)
        return only is not None and only != self.flavour

    def send_due_streams(self) -> None:
        t = self.clock.t_us
        for ls in self.links:
            for s in ls.streams.values():
                if s.next_us <= t:
                    if not self._withheld(s.name, t):
                        if s.name == "LOCAL_POSITION_NED":
                            self._lpn_sent_at[id(ls)] = t
                        try:
                            self.send(ls, self.encode(s.name, ls.link.mav))
                        except Exception as exc:
                            self._error(f"stream {s.name}: {type(exc).__name__}: {exc}")
                    while s.next_us <= t:
                        s.advance()

    def _control_links(self) -> list[LinkState]:
        """The links a controller flies through: the offboard UDP link and every TCP client (not the GCS link)."""
        return [ls for ls in self.links if ls.kind in ("offboard", "tcp")]

    # ---------------------------------------------------------------- main loop
    def next_event_us(self) -> int:
        t = self.clock.t_us
        nxt = min(self._next_tick_us, min(ls.next_due() for ls in self.links))
        if self.cfg.lockstep:
            nxt = min(nxt, self.lockstep.next_boundary_us(t))
        if self.cfg.duration_s is not None:
            nxt = min(nxt, int(round(self.cfg.duration_s * 1e6)))
        return max(int(nxt), t + STEP_US) if nxt <= t else int(nxt)

    def _lockstep_boundary(self) -> None:
        t = self.clock.t_us
        if not (self.cfg.lockstep and self.lockstep.is_boundary(t)) or self._boundary_done_us == t:
            return
        self._boundary_done_us = t
        self._send_boundary_state()
        if t == 0 and self.cfg.lockstep_wait_start:
            self._wait_for_first_setpoint()
        if not self.lockstep.at_boundary(t // 1000, wall_now()):
            return
        self.stats.lockstep_holds += 1
        while self.lockstep.holding and not self._stop:
            remaining = self.lockstep.wall_deadline() - wall_now()
            if remaining <= 0:
                self.lockstep.timed_out(wall_now())
                self.stats.lockstep_misses += 1
                self.clock.rebase()
                self.autopilot._say_limited("lockstep", MAV_SEVERITY_WARNING,
                                            f"Lockstep: no setpoint for t={t // 1000} ms, real time", every_s=5.0)
                self.flush_events()
                break
            self.poll(min(remaining, 0.05), until_answer=True)

    def _send_boundary_state(self) -> None:
        """On every control link: the boundary LOCAL_POSITION_NED (once the estimator offers one), then a TIMESYNC
        request (tc1 = 0, ts1 = the boundary's sim time in ns) that the client may answer instead of a setpoint."""
        t = self.clock.t_us
        for ls in self._control_links():
            if self._lpn_sent_at.get(id(ls)) != t and not self._withheld("LOCAL_POSITION_NED", t):
                self.send(ls, self.encode("LOCAL_POSITION_NED", ls.link.mav))
                self._lpn_sent_at[id(ls)] = t
            self.send(ls, ls.link.mav.timesync_encode(0, (t // 1000) * 1_000_000))

    def _wait_for_first_setpoint(self) -> None:
        """--lockstep-wait-start: hold at t = 0 (no wall timeout) until the first answer (a setpoint or a TIMESYNC
        reply) arrives, re-sending a HEARTBEAT, the t = 0 state and the TIMESYNC request every 0.1 s of wall time for
        a client that is still starting up."""
        next_send = wall_now() + 0.1
        ls_ = self.lockstep
        ls_.engaged, ls_.waiting_ms, ls_.wait_started = True, 0, wall_now()  # a hold at t = 0 with no timeout
        while ls_.holding and not self._stop:
            now = wall_now()
            if now >= next_send:
                for ls in self._control_links():
                    self.send(ls, self.encode("HEARTBEAT", ls.link.mav))
                self._lpn_sent_at.clear()
                self._send_boundary_state()
                next_send = now + 0.1
            self.poll(max(0.0, min(next_send - now, 0.05)), until_answer=True)
        self.clock.rebase()

    def _waits_for_tcp(self) -> bool:
        """ArduPilot SITL does not boot until a client connects on its TCP port (realistic start-up, TCP on)."""
        return self.flavour == "ardupilot" and self.startup.realistic and self.tcp_server is not None

    def _wait_for_tcp_client(self) -> None:
        """Hold the clock at t = 0, sending nothing, until the first TCP client connects (or a stop is asked).
        Whatever arrives on the UDP links meanwhile is dropped: the autopilot is not up yet."""
        while not self._stop and not any(ls.kind == "tcp" for ls in self.links):
            self._read(0.05)
            for ls in self.links:
                if ls.kind != "tcp":
                    ls.pending.clear()
        if not self.cfg.quiet and not self._stop:
            print("sim: first tcp client connected: the clock starts", file=sys.stderr)

    def _tick(self, t: int) -> None:
        """The autopilot's 100 Hz step; a failure keeps the last good setpoint (counted, never fatal)."""
        self._next_tick_us = t + TICK_US
        self.noise.step(TICK_US * 1e-6)
        for key, sev, text in self.startup.milestones(t):
            self.autopilot.say(sev, text)
            if key == "origin" and self.flavour == "ardupilot":  # ArduPilot announces its new origin and home
                for name in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
                    self.send_all(lambda mav, n=name: self.encode(n, mav))
        try:
            a, yaw = self.autopilot.update(t, TICK_US * 1e-6)
            a = [float(x) for x in a]
            if not (all(math.isfinite(x) for x in a) and math.isfinite(yaw)):
                raise ValueError(f"non-finite autopilot output {a}, {yaw}")
            self.accel_sp, self.yaw_sp = a, float(yaw)
        except Exception as exc:
            self._error(f"autopilot update: {type(exc).__name__}: {exc}")
        self.flush_events()

    def step_once(self) -> None:
        """Handle the event at the current sim time, then advance physics to the next event."""
        if not (self.cfg.lockstep and self.lockstep.engaged):
            self.poll(0.0)  # (engaged lockstep: messages are handled at the boundaries only)
        self.send_due_streams()
        if self.truth is not None:
            self.truth.offer(self)  # never blocks: due at the wall-time rate, else returns at once
        if self.truth_log is not None:
            self.truth_log.offer(self)  # the true state on the 20 ms grid of vehicle time
        self._lockstep_boundary()
        t = self.clock.t_us
        if t >= self._next_tick_us:
            self._tick(t)
        t_next = self.next_event_us()
        if not (self.cfg.lockstep and self.lockstep.engaged):
            while not self._stop:
                delay = self.clock.wall_delay_until(t_next)
                if delay < -MAX_LAG_S:  # starved of CPU: slow down rather than race to catch up
                    self.clock.rebase()
                    self.stats.overruns += 1
                    break
                if delay <= 0:
                    break
                if self.poll(min(delay, 0.05)):
                    t_next = min(t_next, self.next_event_us())  # a handler may have scheduled something sooner
        self.quad.step((t_next - t) * 1e-6, self.accel_sp, self.yaw_sp)
        self.clock.advance_to(t_next)
        self.stats.chunks += 1

    def run(self) -> int:
        """Print the ready line and fly until stopped (SIGINT/SIGTERM or --duration). Returns the exit code."""
        print(self.ready_line(), file=self.out, flush=True)
        if self._waits_for_tcp():
            self._wait_for_tcp_client()
        self.clock.rebase()
        wall0, cpu0 = wall_now(), time.process_time()
        end_us = None if self.cfg.duration_s is None else int(round(self.cfg.duration_s * 1e6))
        try:
            while not self._stop:
                if end_us is not None and self.clock.t_us >= end_us:
                    break
                self.step_once()
        finally:
            self.stats.lockstep_misses = self.lockstep.misses
            s = self.stats
            print(f"sim: stopped at t={self.clock.t_s:.3f} s; loop wall {wall_now() - wall0:.3f} s "
                  f"cpu {time.process_time() - cpu0:.3f} s; messages in {s.messages_in} out {s.messages_out}; "
                  f"lockstep holds {s.lockstep_holds} misses {s.lockstep_misses}; overruns {s.overruns}; "
                  f"handler errors {s.handler_errors}", file=sys.stderr, flush=True)
            if self.signing is not None:
                print(f"sim: {self.signing.summary()}", file=sys.stderr, flush=True)
            self.close()
        return 0


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00")[0]


def _i32(x: float) -> int:
    if not math.isfinite(x):
        return 0
    return int(max(-(2**31), min(2**31 - 1, round(x))))


def _i16(x: float) -> int:
    if not math.isfinite(x):
        return 0
    return int(max(-32768, min(32767, round(x))))


def install_signal_handlers(vehicle: Vehicle) -> None:
    signal.signal(signal.SIGINT, vehicle.request_stop)
    signal.signal(signal.SIGTERM, vehicle.request_stop)
