"""Vehicle truth over MQTT: the simulator publishes what really happens (NED, SI units) for dashboards.

`python -m sim --mqtt mqtt://[user:pass@]HOST[:PORT][/prefix]` (or ``mqtts://`` for TLS; same URL syntax as
the agent's ``offboard fly --mqtt``; the prefix defaults to ``tubeflight``). Needs paho-mqtt 2.x
(`pip install tubeflight[mqtt]`). The sim never imports offboard, so this module has its own small client.

Topics, with base ``<prefix>/<vehicle>`` (``--mqtt-vehicle``, default ``uav1``: the agent's name, so that a
dashboard finds ``.../state`` (the agent's estimate) and ``.../truth`` side by side):

  ========================= ===== ======== ==============================================================
  topic                     QoS   retained payload
  ========================= ===== ======== ==============================================================
  <base>/truth              0     no       JSON, see `truth_message`, at most ``--mqtt-rate`` messages per
                                           second of WALL time (default 10; latest wins), each stamped with
                                           the SIM time it describes (``time``, ``time_boot_ms``, as the
                                           MAVLink stream). Wall time keeps the broker load the same at any
                                           --speedup; during a lockstep hold nothing new is published.
  <base>/sim_status         1     yes      ``online`` on connect; ``offline`` on a clean exit, and as the
                                           MQTT last will when the sim dies (SIGKILL, crash, lost network)
  ========================= ===== ======== ==============================================================

Never stalls the physics clock: `TruthPublisher.offer` (called by the sim loop at every event) costs one
clock read until a message is due; a due message is handed to paho's own network thread (``loop_start``)
only when connected and when the previous truth message has left (so at most one is queued: latest wins,
the rest are dropped and counted). Connecting and reconnecting (0.5 .. 5 s backoff) happen in that thread.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
import urllib.parse
import uuid
from dataclasses import dataclass, field

DEFAULT_PREFIX = "tubeflight"
DEFAULT_VEHICLE = "uav1"
DEFAULT_RATE_HZ = 10.0
STATUS_ONLINE = "online"
STATUS_OFFLINE = "offline"
INSTALL_HINT = "pip install tubeflight[mqtt]"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The sim's --mqtt options (paho is imported only when --mqtt is given)."""
    g = p.add_argument_group("MQTT vehicle truth (needs tubeflight[mqtt])")
    g.add_argument("--mqtt", metavar="URL", default=None,
                   help="publish truth to mqtt://[user:pass@]HOST:PORT[/prefix] (mqtts:// for TLS; "
                        f"prefix default {DEFAULT_PREFIX}) on <prefix>/NAME/truth and .../sim_status")
    g.add_argument("--mqtt-vehicle", metavar="NAME", default=DEFAULT_VEHICLE,
                   help=f"vehicle name in the topics; must match the agent's (default {DEFAULT_VEHICLE})")
    g.add_argument("--mqtt-rate", metavar="HZ", type=float, default=DEFAULT_RATE_HZ,
                   help=f"truth messages per WALL second (default {DEFAULT_RATE_HZ:g}), each stamped with sim time")
    g.add_argument("--mqtt-ca", metavar="FILE", default=None, help="mqtts: CA certificate (PEM; default system CAs)")
    g.add_argument("--mqtt-cert", metavar="FILE", default=None, help="mqtts: client certificate (PEM)")
    g.add_argument("--mqtt-key", metavar="FILE", default=None, help="mqtts: client private key (PEM)")
    g.add_argument("--mqtt-insecure", action="store_true", help="mqtts: do not check the broker's host name")
    g.add_argument("--mqtt-password-file", metavar="FILE", default=None,
                   help="read the broker password from FILE instead of the URL")


@dataclass(frozen=True)
class TruthConfig:
    host: str
    port: int = 1883
    prefix: str = DEFAULT_PREFIX
    vehicle: str = DEFAULT_VEHICLE
    rate_hz: float = DEFAULT_RATE_HZ
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    tls_insecure: bool = False
    keepalive_s: int = 5

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.vehicle}"

    @property
    def url(self) -> str:
        """The broker URL without the password (fit for logs)."""
        user = f"{urllib.parse.quote(self.username, safe='')}@" if self.username else ""
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{self.host}:{self.port}/{self.prefix}"


def _check_level(what: str, value: str, allow_slash: bool) -> None:
    if (not value or any(c in value for c in "+#\0") or (not allow_slash and "/" in value)
            or value.startswith("/") or value.endswith("/")):
        raise ValueError(f"{what}: {value!r} is not a valid MQTT topic {'prefix' if allow_slash else 'level'}; "
                         "use letters, digits, '-', '_' (no + # or empty)")


def parse_url(url: str) -> dict:
    """``mqtt://[user:pass@]HOST[:PORT][/prefix]`` | ``mqtts://...`` -> fields; ValueError saying what is wrong."""
    parts = urllib.parse.urlsplit(url.strip())
    scheme = parts.scheme.lower()
    if scheme not in ("mqtt", "mqtts"):
        raise ValueError(f"--mqtt: {url!r} must start with mqtt:// or mqtts:// (e.g. mqtt://127.0.0.1:1883)")
    tls = scheme == "mqtts"
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        raise ValueError("--mqtt: the port is not a number in 1..65535") from None
    if not host:
        raise ValueError("--mqtt: no host; write mqtt://HOST:PORT")
    if parts.query or parts.fragment:
        raise ValueError("--mqtt: query strings are not supported; use the --mqtt-* options")
    prefix = parts.path.strip("/") or DEFAULT_PREFIX
    _check_level("--mqtt prefix", prefix, allow_slash=True)
    return {"host": host, "port": port or (8883 if tls else 1883), "prefix": prefix, "tls": tls,
            "username": urllib.parse.unquote(parts.username) if parts.username else None,
            "password": urllib.parse.unquote(parts.password) if parts.password is not None else None}


def config_from_args(args: argparse.Namespace) -> TruthConfig | None:
    """The TruthConfig of the --mqtt options (None without --mqtt); ValueError with the option's name when wrong,
    also when paho-mqtt is not installed (so the sim exits 2 with one line before it opens any socket)."""
    if not getattr(args, "mqtt", None):
        return None
    f = parse_url(args.mqtt)
    rate = args.mqtt_rate
    if not (math.isfinite(rate) and 0 < rate <= 1000):
        raise ValueError("--mqtt-rate: must be a rate in Hz in (0, 1000], e.g. 10")
    _check_level("--mqtt-vehicle", args.mqtt_vehicle, allow_slash=False)
    if args.mqtt_password_file:
        if f["password"] is not None:
            raise ValueError("--mqtt-password-file: the URL already has a password; give only one")
        try:
            with open(args.mqtt_password_file, encoding="utf-8") as fh:
                f["password"] = fh.read().rstrip("\r\n")
        except OSError as exc:
            raise ValueError(f"--mqtt-password-file: cannot read {args.mqtt_password_file}: {exc.strerror}") from None
    if f["password"] is not None and f["username"] is None:
        raise ValueError("--mqtt: a password needs a user name: mqtt://USER:PASS@HOST:PORT")
    if not f["tls"] and (args.mqtt_ca or args.mqtt_cert or args.mqtt_key or args.mqtt_insecure):
        raise ValueError("--mqtt-ca/--mqtt-cert/--mqtt-key/--mqtt-insecure need TLS: write the URL as mqtts://")
    if args.mqtt_key and not args.mqtt_cert:
        raise ValueError("--mqtt-key: a client key needs its certificate; add --mqtt-cert FILE")
    for name, path in (("--mqtt-ca", args.mqtt_ca), ("--mqtt-cert", args.mqtt_cert), ("--mqtt-key", args.mqtt_key)):
        if path and not os.path.isfile(path):
            raise ValueError(f"{name}: {path} is not a readable file; give the PEM file's path")
    _require_paho()
    return TruthConfig(vehicle=args.mqtt_vehicle, rate_hz=float(rate), ca_file=args.mqtt_ca,
                       cert_file=args.mqtt_cert, key_file=args.mqtt_key, tls_insecure=args.mqtt_insecure, **f)


def _require_paho():
    try:
        import paho.mqtt.client as mqtt
    except ImportError:
        raise ValueError(f"--mqtt: the MQTT client (paho-mqtt 2.x) is not installed; run: {INSTALL_HINT}") from None
    if not hasattr(mqtt, "CallbackAPIVersion"):
        raise ValueError(f"--mqtt: paho-mqtt 2.x is needed (found an older one); run: {INSTALL_HINT}")
    return mqtt


def _floats(v) -> list:
    return [float(x) if math.isfinite(x) else None for x in v]


def truth_message(vehicle) -> dict:
    """The truth of a running sim.vehicle.vehicle.Vehicle at its current sim time (NED world, body FRD, SI units).

    time (sim s), time_boot_ms (as in the MAVLink stream), wall_time (unix s when published),
    position_ned (m), velocity_ned (m/s), acceleration_ned (kinematic, m/s^2), quaternion (w, x, y, z; body
    FRD -> NED, as ATTITUDE_QUATERNION), euler (roll, pitch, yaw rad), angular_velocity_body (rad/s FRD),
    armed, mode (the autopilot's mode name, e.g. OFFBOARD, HOLD, GUIDED), landed, disturbance_accel_ned
    (a_ext per unit mass, m/s^2: wall pull + random + drag of the last physics step; while landed, wall and
    drag only), disturbance_force_ned (N, mass * a_ext), mass_kg, system_id, autopilot.
    """
    q = vehicle.quad
    t_us = vehicle.clock.t_us
    p, v = q.position_ned, q.velocity_ned
    if q.landed:
        d = q.disturbances
        a_ext = d.wall_accel(p) + d.drag_accel(v)
    else:  # v' = g e3 + R F / m + a_ext: exactly a_ext of the last physics substep
        a_ext = q.acceleration_ned - q.thrust_accel_ned
    m = float(q.mass_kg)
    ap = vehicle.autopilot
    return {
        "time": t_us * 1e-6, "time_boot_ms": t_us // 1000, "wall_time": time.time(), "frame": "NED",
        "position_ned": _floats(p), "velocity_ned": _floats(v), "acceleration_ned": _floats(q.acceleration_ned),
        "quaternion": _floats(q.quaternion), "euler": _floats(q.euler),
        "angular_velocity_body": _floats(q.angular_velocity_body),
        "armed": bool(ap.armed), "mode": str(ap.mode), "landed": bool(q.landed),
        "disturbance_accel_ned": _floats(a_ext), "disturbance_force_ned": _floats(m * a_ext),
        "mass_kg": m, "system_id": int(vehicle.system_id), "autopilot": vehicle.flavour,
    }


@dataclass
class TruthStats:
    offered: int = 0  # truth messages due (at the rate)
    published: int = 0  # handed to the network thread
    dropped: int = 0  # due but not connected, or the previous one still queued
    connects: int = 0
    connect_failures: int = 0
    disconnects: int = 0
    last_error: str | None = None


class TruthPublisher:
    """paho-mqtt client in its own network thread; `offer(vehicle)` from the sim loop never blocks."""

    def __init__(self, cfg: TruthConfig, log=None):
        mqtt = _require_paho()
        self.cfg = cfg
        self.topic_truth = f"{cfg.base}/truth"
        self.topic_status = f"{cfg.base}/sim_status"
        self.stats = TruthStats()
        self._log = log or (lambda text: None)
        self._period = 1.0 / cfg.rate_hz
        self._next_wall = 0.0
        self._last_t_us = -1
        self._pending = None  # MQTTMessageInfo of the last truth message handed over
        self._connected = threading.Event()
        self._unreachable_said = False
        self._closing = False
        c = self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2,
                                      client_id=f"tubeflight-sim-{cfg.vehicle}-{uuid.uuid4().hex[:8]}",
                                      protocol=mqtt.MQTTv311, clean_session=True)
        if cfg.username is not None:
            c.username_pw_set(cfg.username, cfg.password)
        if cfg.tls:
            try:
                c.tls_set(ca_certs=cfg.ca_file, certfile=cfg.cert_file, keyfile=cfg.key_file)
            except (OSError, ValueError) as exc:
                raise ValueError(f"--mqtt-ca/--mqtt-cert/--mqtt-key: cannot load: {exc}") from None
            if cfg.tls_insecure:
                c.tls_insecure_set(True)
        c.will_set(self.topic_status, STATUS_OFFLINE, qos=1, retain=True)
        c.reconnect_delay_set(min_delay=0.5, max_delay=5)
        c.on_connect = self._on_connect
        c.on_disconnect = self._on_disconnect
        c.on_connect_fail = self._on_connect_fail
        c.on_message = self._on_message

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Begin connecting in the background (returns at once; a missing broker is retried for ever)."""
        self.client.connect_async(self.cfg.host, self.cfg.port, keepalive=self.cfg.keepalive_s)
        self.client.loop_start()

    def wait_connected(self, timeout_s: float) -> bool:
        return self._connected.wait(timeout_s)

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def close(self, timeout_s: float = 1.0) -> None:
        """Publish ``offline`` (retained) if connected, disconnect cleanly (no last will), stop the thread."""
        self._closing = True
        try:
            if self.connected:
                info = self.client.publish(self.topic_status, STATUS_OFFLINE, qos=1, retain=True)
                try:
                    info.wait_for_publish(timeout_s)
                except (RuntimeError, ValueError):
                    pass
            self.client.disconnect()
        finally:
            self.client.loop_stop()

    def summary(self) -> str:
        s = self.stats
        return (f"sim: mqtt truth: {s.published} published, {s.dropped} dropped, {s.connects} connects, "
                f"{s.disconnects} disconnects" + (f"; last error: {s.last_error}" if s.last_error else ""))

    # ------------------------------------------------------------------ the sim loop's side
    def offer(self, vehicle) -> None:
        """Called at every sim event: publishes the truth when one is due (wall-time rate), else returns at once."""
        now = time.monotonic()
        if now < self._next_wall:
            return
        t_us = vehicle.clock.t_us
        if t_us == self._last_t_us:  # sim time has not moved (e.g. held): nothing new to say
            return
        self._next_wall = max(self._next_wall + self._period, now)  # a fixed grid, without catch-up bursts
        self._last_t_us = t_us
        self.stats.offered += 1
        if not self.connected or (self._pending is not None and not self._pending.is_published()):
            self.stats.dropped += 1
            return
        try:
            payload = json.dumps(truth_message(vehicle), separators=(",", ":"), allow_nan=False)
            info = self.client.publish(self.topic_truth, payload, qos=0, retain=False)
        except Exception as exc:  # never let telemetry end the vehicle
            self.stats.dropped += 1
            self.stats.last_error = f"{type(exc).__name__}: {exc}"
            return
        if info.rc == 0:
            self._pending = info
            self.stats.published += 1
        else:
            self.stats.dropped += 1

    # ------------------------------------------------------------------ paho's network thread
    def _on_connect(self, client, _userdata, _flags, reason_code, _properties) -> None:
        if reason_code.is_failure:
            self.stats.last_error = f"connect refused: {reason_code}"
            self._log(f"sim: mqtt: {self.cfg.url} refused the connection: {reason_code}")
            return
        self.stats.connects += 1
        self._pending = None
        self._unreachable_said = False
        client.subscribe(self.topic_status, qos=1)
        client.publish(self.topic_status, STATUS_ONLINE, qos=1, retain=True)
        self._connected.set()
        self._log(f"sim: mqtt: connected to {self.cfg.url}; truth on {self.topic_truth}")

    def _on_disconnect(self, _client, _userdata, _flags, reason_code, _properties) -> None:
        was = self._connected.is_set()
        self._connected.clear()
        if was:
            self.stats.disconnects += 1
            if not self._closing:
                self.stats.last_error = f"disconnected: {reason_code}"
                self._log(f"sim: mqtt: lost {self.cfg.url} ({reason_code}); reconnecting in the background")

    def _on_connect_fail(self, _client, _userdata) -> None:
        self.stats.connect_failures += 1
        self.stats.last_error = f"cannot reach {self.cfg.url}"
        if not self._unreachable_said:  # once per outage, not at every retry
            self._unreachable_said = True
            self._log(f"sim: mqtt: cannot reach {self.cfg.url}; retrying in the background (the sim flies on)")

    def _on_message(self, client, _userdata, msg) -> None:
        """An old connection's late will read back as ``offline`` while we are up: say ``online`` again."""
        if (msg.topic == self.topic_status and msg.payload == STATUS_OFFLINE.encode() and not self._closing
                and self._connected.is_set()):
            client.publish(self.topic_status, STATUS_ONLINE, qos=1, retain=True)


def stderr_log(quiet: bool):
    """A log function for TruthPublisher: one line on stderr per connection change (nothing when quiet)."""
    if quiet:
        return None
    return lambda text: print(text, file=sys.stderr, flush=True)
