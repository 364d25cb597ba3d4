"""MQTT bridge for the agent: JSON telemetry out, validated commands in, never blocking the control loop.

Built on aiomqtt 2.x (`pip install tubeflight[mqtt]`). The library the design names, asyncio-mqtt, was
renamed aiomqtt; asyncio-mqtt 0.16 does not work with paho-mqtt 2, so it is not used.

Broker URL: ``mqtt://[user:pass@]HOST[:PORT][/prefix]`` (plain TCP, default port 1883) or
``mqtts://...`` (TLS, default port 8883; the server certificate is checked against the system CAs or
``ca_file``/``--mqtt-ca``; a client certificate with ``cert_file``/``key_file``, ``--mqtt-cert``/``--mqtt-key``).
The prefix defaults to ``tubeflight``. Percent-escape ``@ : /`` inside user or password. A password can
come from ``--mqtt-password-file`` instead of the URL (so it does not show in the process list).

Topics, with base ``<prefix>/<vehicle>`` (e.g. ``tubeflight/uav1``):

  ============================ ===== ======== ==========================================================
  topic                        QoS   retained payload
  ============================ ===== ======== ==========================================================
  <base>/state                 0     no       JSON telemetry at ``rate_hz`` (latest wins), see
                                              `state_message`: time, x, x_bar, u, u_bar, tube_distance,
                                              mode, armed, solve_time_s
  <base>/status                1     yes      ``online`` on connect; ``offline`` on clean stop, and as
                                              the MQTT last will when the connection dies uncleanly
                                              (read back as ``offline`` while connected, e.g. an old
                                              connection's late will: ``online`` is published again)
  <base>/events                1     no       JSON ``{"time": unix_s, "kind": str, ...}``
  <base>/cmd/reference         in           ``{"id": "r1", "reference": [x, y, z]}`` or ``[x, y, z]``:
                                              paper axes (x, y, z up), metres, like the scenario's
                                              ``reference``
  <base>/cmd/hold              in           ``{"id": "h1"}`` or empty
  <base>/cmd/land              in           ``{"id": "l1"}`` or empty
  <base>/cmd/ack               1     no       ``{"id", "command", "accepted", "reason", "time"}``
  ============================ ===== ======== ==========================================================

Every command is answered on ``cmd/ack``, with the command's ``id`` whenever the payload is a JSON object
whose ``id`` is a string or an integer, also when the rest of it is malformed. It is refused
(``accepted: false`` with a reason) when its payload is malformed, when it was published *retained* (a
retained "land" would fire again on every reconnect), when the caller's validator refuses it, or when the
command queue is full. Accepted commands go to `MqttBridge.commands`, an `asyncio.Queue` of `Command`.
A repeated ``id`` (QoS 1 redelivery) is acknowledged again but queued only once.

Never blocking: `MqttBridge.publish_state` is a plain, synchronous assignment into a one-slot mailbox
(latest wins; safe from any thread); a background task publishes the newest state at ``rate_hz``.
`publish_event` appends to a bounded deque (oldest dropped when full). All network I/O, connects and
reconnects (exponential backoff with jitter) happen in the bridge's own tasks, so a slow or dead
broker costs telemetry, never a control period.

Never silent: ``on_warning(line)`` (the CLI prints it) says once per outage that the broker cannot be reached
or was lost, so remote hold/land/reference are unavailable, and says again when it is back; `status_text` is the
connection's state for a status line (``mqtt up``, ``mqtt DOWN (try 3, next in 2.0 s: Connection refused)``).

Use from the agent (complete and runnable against a broker on 127.0.0.1:1883; tests/test_mqtt.py
runs this very text)::

    import asyncio
    from offboard.mqtt import MqttBridge, MqttConfig, Command, state_message

    URL = "mqtt://127.0.0.1:1883"
    STEPS = 100

    def validate(cmd: Command) -> str | None:
        # None accepts; a string refuses with that reason; raising ValueError refuses with its text.
        # In the agent: `design.check_reference(cmd.reference)` (it raises when X_N excludes it).
        # Runs in the event loop: keep it quick, or make it `async def` and offload heavy work
        # with `await asyncio.to_thread(...)`.
        if cmd.kind == "reference" and max(abs(v) for v in cmd.reference) > 2.0:
            return f"reference {cmd.reference} is outside the feasible set"
        return None

    async def main():
        config = MqttConfig.from_url(URL)     # in a command: config_from_args(args)
        bridge = MqttBridge(config, vehicle="uav1", validator=validate, rate_hz=10.0)
        await bridge.start()        # returns at once; connects (and reconnects) in the background
        try:
            for k in range(STEPS):  # the control loop (here 10 Hz)
                # ... res = controller.step(x) ...
                bridge.publish_state(state_message(
                    time_s=k * 0.1, x=[0.0] * 6, x_bar=[0.0] * 6, u=[0.0] * 3, u_bar=[0.0] * 3,
                    tube_distance=-0.1, mode="offboard", armed=True, solve_time_s=0.002))
                while not bridge.commands.empty():      # never await the queue in the loop
                    cmd = bridge.commands.get_nowait()
                    bridge.publish_event("command_applied", id=cmd.id, command=cmd.kind)
                await asyncio.sleep(0.1)
        finally:
            await bridge.stop()     # flushes events, publishes "offline" (retained), disconnects

    asyncio.run(main())

(Or ``async with MqttBridge(...) as bridge:``. A separate task may instead ``cmd = await
bridge.commands.get()``.) CLI options for ``fly``/``demo``/``sim``: `add_mqtt_arguments(parser)` adds
them and `config_from_args(args)` reads them (None when ``--mqtt`` is absent).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import dataclasses
import functools
import json
import logging
import math
import os
import random
import socket
import ssl
import time
import urllib.parse
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from offboard.errors import ConfigError, TubeflightError

if TYPE_CHECKING:
    import numpy as np

log = logging.getLogger("offboard.mqtt")

DEFAULT_PREFIX = "tubeflight"
DEFAULT_VEHICLE = "uav1"
COMMAND_KINDS = ("reference", "hold", "land")
MAX_COMMAND_BYTES = 4096
MAX_INFLIGHT = 32  # QoS 1 publishes (acks, events) awaiting their PUBACK at once
STATUS_ONLINE = "online"
STATUS_OFFLINE = "offline"


# --------------------------------------------------------------------------------------------- config
def _check_topic_level(name: str, value: str, *, allow_slash: bool) -> None:
    bad = [c for c in "+#\0" if c in value]
    if not value or bad or (not allow_slash and "/" in value) or value.startswith("/") or value.endswith("/"):
        raise ConfigError(
            f"{name}: {value!r} is not a valid MQTT topic {'prefix' if allow_slash else 'level'}; "
            f"use letters, digits, '-', '_'{' and inner /' if allow_slash else ''} (no + # or empty)"
        )


@dataclass(frozen=True)
class MqttConfig:
    """Where and how to reach the broker. Build it with `from_url` (or `config_from_args`)."""

    host: str
    port: int = 1883
    prefix: str = DEFAULT_PREFIX
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    tls_insecure: bool = False  # skip the server hostname check (self-signed test brokers); still encrypted
    keepalive_s: int = 5  # the broker fires the last will after ~1.5x this much silence
    client_id: str | None = None

    @classmethod
    def from_url(cls, url: str, *, ca_file: str | None = None, cert_file: str | None = None,
                 key_file: str | None = None, tls_insecure: bool = False, password_file: str | None = None,
                 keepalive_s: int = 5, client_id: str | None = None) -> MqttConfig:
        """Parse ``mqtt://[user:pass@]HOST[:PORT][/prefix]`` or ``mqtts://...``; ConfigError when wrong."""
        parts = urllib.parse.urlsplit(url.strip())
        scheme = parts.scheme.lower()
        if scheme not in ("mqtt", "mqtts"):
            raise ConfigError(f"--mqtt: {url!r} must start with mqtt:// or mqtts:// "
                              "(e.g. mqtt://127.0.0.1:1883/tubeflight)")
        tls = scheme == "mqtts"
        try:
            host, port = parts.hostname, parts.port
        except ValueError:
            raise ConfigError(f"--mqtt: port in {_redact(url)!r} is not a number in 1..65535") from None
        if not host:
            raise ConfigError(f"--mqtt: {_redact(url)!r} has no host; write mqtt://HOST:PORT")
        if port is None:
            port = 8883 if tls else 1883
        if parts.query or parts.fragment:
            raise ConfigError("--mqtt: query strings are not supported; use the --mqtt-* options")
        prefix = parts.path.strip("/") or DEFAULT_PREFIX
        _check_topic_level("--mqtt prefix", prefix, allow_slash=True)
        username = urllib.parse.unquote(parts.username) if parts.username else None
        password = urllib.parse.unquote(parts.password) if parts.password is not None else None
        if password_file:
            if password is not None:
                raise ConfigError("--mqtt-password-file: the URL already has a password; give only one")
            try:
                password = open(password_file, encoding="utf-8").read().rstrip("\r\n")
            except OSError as exc:
                raise ConfigError(f"--mqtt-password-file: cannot read {password_file}: {exc.strerror}") from None
        if password is not None and username is None:
            raise ConfigError("--mqtt: a password needs a user name: mqtt://USER:PASS@HOST:PORT")
        if not tls and (ca_file or cert_file or key_file or tls_insecure):
            raise ConfigError("--mqtt-ca/--mqtt-cert/--mqtt-key/--mqtt-insecure need TLS: "
                              "write the URL as mqtts://HOST:PORT")
        if key_file and not cert_file:
            raise ConfigError("--mqtt-key: a client key needs its certificate; add --mqtt-cert FILE")
        for name, path in (("--mqtt-ca", ca_file), ("--mqtt-cert", cert_file), ("--mqtt-key", key_file)):
            if path and not os.path.isfile(path):
                raise ConfigError(f"{name}: {path} is not a readable file; give the PEM file's path")
        if not 1 <= int(keepalive_s) <= 65535:
            raise ConfigError("keepalive_s: must be 1..65535 seconds")
        return cls(host=host, port=port, prefix=prefix, username=username, password=password, tls=tls,
                   ca_file=ca_file, cert_file=cert_file, key_file=key_file, tls_insecure=tls_insecure,
                   keepalive_s=int(keepalive_s), client_id=client_id)

    @property
    def url(self) -> str:
        """The broker URL with any password hidden (fit for logs)."""
        user = f"{urllib.parse.quote(self.username, safe='')}{':***' if self.password else ''}@" \
            if self.username else ""
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{self.host}:{self.port}/{self.prefix}"

    def ssl_context(self) -> ssl.SSLContext | None:
        """The TLS context for mqtts:// (None for mqtt://); ConfigError when a certificate is unusable."""
        if not self.tls:
            return None
        try:
            ctx = ssl.create_default_context(cafile=self.ca_file)
            if self.cert_file:
                ctx.load_cert_chain(self.cert_file, self.key_file)
        except (ssl.SSLError, OSError) as exc:
            raise ConfigError(f"--mqtt-ca/--mqtt-cert/--mqtt-key: cannot load: {exc}; "
                              "give PEM files (certificate, matching key)") from None
        if self.tls_insecure:
            ctx.check_hostname = False
        return ctx


def _redact(url: str) -> str:
    parts = urllib.parse.urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@")
    return urllib.parse.urlunsplit(parts._replace(netloc=netloc))


def add_mqtt_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the --mqtt options (for `fly`, `demo`, `sim`); read them back with `config_from_args`."""
    g = parser.add_argument_group("MQTT (telemetry and commands; needs tubeflight[mqtt])")
    g.add_argument("--mqtt", metavar="URL", default=None,
                   help="broker: mqtt://[user:pass@]HOST:PORT[/prefix] or mqtts://... for TLS "
                        f"(prefix default {DEFAULT_PREFIX})")
    g.add_argument("--mqtt-vehicle", metavar="NAME", default=DEFAULT_VEHICLE,
                   help=f"vehicle name in the topics <prefix>/NAME/... (default {DEFAULT_VEHICLE})")
    g.add_argument("--mqtt-rate", metavar="HZ", type=float, default=10.0,
                   help="telemetry rate on <prefix>/NAME/state (default 10)")
    g.add_argument("--mqtt-ca", metavar="FILE", default=None,
                   help="mqtts: CA certificate (PEM) that signed the broker's certificate (default: system CAs)")
    g.add_argument("--mqtt-cert", metavar="FILE", default=None, help="mqtts: client certificate (PEM)")
    g.add_argument("--mqtt-key", metavar="FILE", default=None, help="mqtts: client private key (PEM)")
    g.add_argument("--mqtt-insecure", action="store_true",
                   help="mqtts: do not check the broker's host name (still encrypted; for test brokers)")
    g.add_argument("--mqtt-password-file", metavar="FILE", default=None,
                   help="read the broker password from FILE instead of the URL")


def config_from_args(args: argparse.Namespace) -> MqttConfig | None:
    """The MqttConfig from `add_mqtt_arguments` options, or None when --mqtt was not given."""
    if not getattr(args, "mqtt", None):
        return None
    rate = getattr(args, "mqtt_rate", 10.0)
    if not (math.isfinite(rate) and 0 < rate <= 1000):
        raise ConfigError("--mqtt-rate: must be a rate in Hz in (0, 1000], e.g. 10")
    _check_topic_level("--mqtt-vehicle", getattr(args, "mqtt_vehicle", DEFAULT_VEHICLE), allow_slash=False)
    return MqttConfig.from_url(args.mqtt, ca_file=args.mqtt_ca, cert_file=args.mqtt_cert,
                               key_file=args.mqtt_key, tls_insecure=args.mqtt_insecure,
                               password_file=args.mqtt_password_file)


# ------------------------------------------------------------------------------------------ messages
def to_jsonable(obj: Any) -> Any:
    """numpy arrays/scalars -> lists/floats, NaN/inf -> None, recursively (strict JSON for dashboards)."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if hasattr(obj, "tolist"):  # numpy array or scalar
        return to_jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    return str(obj)


def encode(obj: Any) -> bytes:
    return json.dumps(to_jsonable(obj), separators=(",", ":"), allow_nan=False).encode()


def _floats(v: Any) -> list[float] | None:
    if v is None:
        return None
    return [float(a) for a in (v.tolist() if hasattr(v, "tolist") else v)]


def state_message(*, time_s: float, x: Sequence[float] | np.ndarray, x_bar: Sequence[float] | np.ndarray | None,
                  u: Sequence[float] | np.ndarray, u_bar: Sequence[float] | np.ndarray | None,
                  tube_distance: float | None,
                  mode: str, armed: bool, solve_time_s: float | None, **extra: Any) -> dict:
    """The telemetry schema on <base>/state (paper axes about the reference, SI units).

    time_s: vehicle time (s, from time_boot_ms); x, x_bar: (p_x, v_x, p_y, v_y, p_z, v_z) measured and
    nominal; u, u_bar: applied and nominal acceleration (m/s^2); tube_distance: <= 0 inside x_bar (+) Z;
    mode: flight mode name; armed; solve_time_s: QP time. Extra keyword fields are added as they are.
    Arrays are copied into lists here, so the caller may reuse its buffers afterwards.
    """
    msg = {"time": float(time_s), "x": _floats(x), "x_bar": _floats(x_bar), "u": _floats(u),
           "u_bar": _floats(u_bar),
           "tube_distance": None if tube_distance is None else float(tube_distance),
           "mode": str(mode), "armed": bool(armed),
           "solve_time_s": None if solve_time_s is None else float(solve_time_s)}
    msg.update(extra)
    return msg


@dataclass(frozen=True)
class Command:
    """A command received on <base>/cmd/<kind>, after structural checks (not yet the validator's)."""

    kind: str  # "reference" | "hold" | "land"
    id: str | None  # the sender's id, echoed in the ack (None when not given)
    reference: tuple[float, float, float] | None  # kind "reference": (x, y, z) paper axes, z up, metres
    payload: Mapping[str, Any]  # the JSON object as received ({} when empty)
    received_s: float  # time.monotonic() at arrival


Validator = Callable[[Command], "str | None | Awaitable[str | None]"]


class CommandError(TubeflightError, ValueError):
    """A malformed command payload (the reason goes to cmd/ack, with ``id`` when the payload had one)."""

    def __init__(self, reason: str, id: str | None = None):
        super().__init__(reason)
        self.id = id


def _command_id(data: Any) -> str | None:
    """The id of a decoded payload when it is a string or an integer (else None)."""
    cid = data.get("id") if isinstance(data, dict) else None
    if isinstance(cid, bool) or not isinstance(cid, (str, int)):
        return None
    return str(cid)[:256]


def parse_command(kind: str, raw: bytes, received_s: float | None = None) -> Command:
    """Decode a command payload; CommandError with the reason when it is malformed."""
    if kind not in COMMAND_KINDS:
        raise CommandError(f"unknown command {kind!r}; use one of {', '.join(COMMAND_KINDS)}")
    if len(raw) > MAX_COMMAND_BYTES:
        cid = None
        if len(raw) <= 16 * MAX_COMMAND_BYTES:  # still small enough to read the id back to the sender
            with contextlib.suppress(ValueError, RecursionError):
                cid = _command_id(json.loads(raw))
        raise CommandError(f"payload of {len(raw)} bytes is larger than {MAX_COMMAND_BYTES}", cid)
    try:
        text = raw.decode("utf-8", errors="strict").strip() if raw else ""
    except UnicodeDecodeError:
        raise CommandError("payload is not UTF-8 text: send JSON, e.g. {\"id\": \"h1\"}") from None
    try:
        data = json.loads(text) if text else {}
    except (ValueError, UnicodeDecodeError) as exc:
        raise CommandError(f"payload is not JSON ({exc.__class__.__name__}): send e.g. "
                           '{"id": "r1", "reference": [0, 0, 1]}') from None
    if kind == "reference" and isinstance(data, list):
        data = {"reference": data}
    if not isinstance(data, dict):
        raise CommandError("payload must be a JSON object, e.g. {\"id\": \"c1\"}")
    cid = _command_id(data)
    if data.get("id") is not None and cid is None:
        raise CommandError("id must be a string or an integer")
    ref: tuple[float, float, float] | None = None
    if kind == "reference":
        r = data.get("reference")
        if not isinstance(r, list) or len(r) != 3 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in r):
            raise CommandError("reference must be [x, y, z]: three numbers in metres (paper axes, z up)", cid)
        try:
            ref = (float(r[0]), float(r[1]), float(r[2]))
        except OverflowError:  # a JSON integer too large for a float
            ref = (math.inf, math.inf, math.inf)
        if not all(math.isfinite(v) for v in ref):
            raise CommandError("reference must be finite (no NaN or infinity)", cid)
    return Command(kind=kind, id=cid, reference=ref, payload=data,
                   received_s=time.monotonic() if received_s is None else received_s)


# ------------------------------------------------------------------------------------------- bridge
@dataclass(frozen=True)
class Topics:
    base: str

    @property
    def state(self) -> str:
        return f"{self.base}/state"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    @property
    def ack(self) -> str:
        return f"{self.base}/cmd/ack"

    def cmd(self, kind: str) -> str:
        return f"{self.base}/cmd/{kind}"


@dataclass
class BridgeStats:
    """Counters of an MqttBridge (read them any time; they only grow)."""

    connects: int = 0  # successful connections (1 + reconnects)
    connect_failures: int = 0
    disconnects: int = 0  # sessions that ended, cleanly or not
    states_offered: int = 0  # publish_state calls
    states_published: int = 0  # the rest were overwritten (rate limit, or no broker) or failed
    states_failed: int = 0
    events_published: int = 0
    events_dropped: int = 0  # queue full, or publish failed
    commands_accepted: int = 0
    commands_refused: int = 0
    last_error: str | None = None


def _retrieve_disconnect_error(client) -> None:
    """Mark aiomqtt's disconnect future as seen, so asyncio does not log "Future exception was never
    retrieved" after every broker outage (aiomqtt 2.x leaves it unretrieved; we recorded the error)."""
    fut = getattr(client, "_disconnected", None)
    if isinstance(fut, asyncio.Future) and fut.done() and not fut.cancelled():
        fut.exception()


class MqttBridge:
    """Telemetry publisher and command receiver on one MQTT connection, with background reconnects.

    MqttBridge(config, vehicle="uav1", *, validator=None, rate_hz=10.0, command_queue_size=16,
               event_queue_size=256, reconnect_min_s=0.5, reconnect_max_s=10.0, publish_timeout_s=2.0)

    Call `start` and `stop` (or use ``async with``) inside the asyncio loop that runs the control task;
    `publish_state` and `publish_event` are synchronous and never block.
    """

    def __init__(self, config: MqttConfig, vehicle: str = DEFAULT_VEHICLE, *,
                 validator: Validator | None = None, rate_hz: float = 10.0, command_queue_size: int = 16,
                 event_queue_size: int = 256, reconnect_min_s: float = 0.5, reconnect_max_s: float = 10.0,
                 publish_timeout_s: float = 2.0, on_warning: Callable[[str], None] | None = None) -> None:
        _check_topic_level("vehicle", vehicle, allow_slash=False)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError("rate_hz: must be a positive rate in Hz, e.g. 10")
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ConfigError("reconnect_min_s/reconnect_max_s: need 0 < min <= max seconds")
        self.config = config
        self.vehicle = vehicle
        self.topics = Topics(f"{config.prefix}/{vehicle}")
        self.validator = validator
        self.rate_hz = float(rate_hz)
        self.stats = BridgeStats()
        self.commands: asyncio.Queue[Command] = asyncio.Queue(maxsize=command_queue_size)
        self._ssl = config.ssl_context()  # ConfigError now, not in the background task
        self._events: collections.deque[bytes] = collections.deque(maxlen=event_queue_size)
        self._latest: tuple[int, Mapping[str, Any]] | None = None
        self._sent_seq = 0
        self._reconnect = (float(reconnect_min_s), float(reconnect_max_s))
        self._timeout = float(publish_timeout_s)
        self._task: asyncio.Task | None = None
        self._wake: asyncio.Event | None = None
        self._connected: asyncio.Event | None = None
        self._stopping = False
        self._seen_ids: collections.OrderedDict[tuple[str, str], tuple[bool, str | None]] = \
            collections.OrderedDict()
        self._rng = random.Random()
        # One identifier for every connection of this bridge: a reconnect then takes over the old
        # session at once (its will, if due, fires before our "online", never after it).
        self._client_id = config.client_id or \
            f"tubeflight-{vehicle}-{os.getpid()}-{self._rng.getrandbits(24):06x}"
        self._last_reassert = -math.inf
        self._inflight: set[asyncio.Task] = set()
        self.on_warning = on_warning
        self._down_said = False      # the current outage was reported (once per outage)
        self._tries = 0              # failed connection attempts in the current outage
        self._retry_at: float | None = None  # time.monotonic() of the next attempt while down

    def _warn(self, text: str) -> None:
        if self.on_warning is None:
            log.warning("%s", text)
            return
        log.info("%s", text)
        if self.on_warning is not None:
            try:
                self.on_warning(text)
            except Exception:  # noqa: BLE001 - a report must not break the bridge
                pass

    def status_text(self) -> str:
        """The connection's state in a few words, for a status line."""
        if self._task is None:
            return "mqtt off"
        if self.connected:
            return "mqtt up"
        if self._tries == 0:
            return "mqtt connecting"
        wait = "" if self._retry_at is None else f", next in {max(0.0, self._retry_at - time.monotonic()):.1f} s"
        return f"mqtt DOWN (try {self._tries}{wait}: {(self.stats.last_error or '?')[:40]})"

    # ---- control side: synchronous, never blocks
    def publish_state(self, state: Mapping[str, Any]) -> None:
        """Offer a telemetry message (e.g. from `state_message`); the newest wins. O(1), never blocks.

        The mapping is shallow-copied; do not mutate arrays inside it afterwards (`state_message`
        copies them into lists). Safe to call from any thread.
        """
        self.stats.states_offered += 1
        self._latest = (self.stats.states_offered, dict(state))

    def publish_event(self, kind: str, **fields: Any) -> None:
        """Queue a JSON event {"time", "kind", **fields} on <base>/events (oldest dropped when full)."""
        if len(self._events) == self._events.maxlen:
            self.stats.events_dropped += 1
        self._events.append(encode({"time": time.time(), "kind": kind, **fields}))
        if self._wake is not None:
            self._wake.set()

    @property
    def connected(self) -> bool:
        return self._connected is not None and self._connected.is_set()

    # the two events exist from start() on; the tasks and stop() that use them run only after it
    @property
    def _wake_ev(self) -> asyncio.Event:
        assert self._wake is not None, "MqttBridge: call start() first"
        return self._wake

    @property
    def _connected_ev(self) -> asyncio.Event:
        assert self._connected is not None, "MqttBridge: call start() first"
        return self._connected

    # ---- lifecycle
    async def start(self) -> None:
        """Start the background connection task and return at once (it connects when it can)."""
        if self._task is not None:
            raise RuntimeError("MqttBridge.start: already started")
        try:
            import aiomqtt  # noqa: F401
        except ImportError:
            raise ConfigError("--mqtt: aiomqtt is not installed; pip install 'tubeflight[mqtt]'") from None
        self._wake = asyncio.Event()
        self._connected = asyncio.Event()
        self._stopping = False
        self._task = asyncio.create_task(self._run(), name=f"mqtt-bridge-{self.vehicle}")

    async def wait_connected(self, timeout_s: float | None = None) -> bool:
        """Wait until connected (True) or timeout_s passes (False). Not needed for normal use."""
        if self._connected is None:
            raise RuntimeError("MqttBridge.wait_connected: call start() first")
        try:
            async with asyncio.timeout(timeout_s):
                await self._connected_ev.wait()
        except TimeoutError:
            return False
        return True

    async def stop(self, timeout_s: float = 3.0) -> None:
        """Flush queued events, publish "offline" (retained), disconnect cleanly. Returns within
        about timeout_s + 1 s even when the broker hangs (the will then reports "offline")."""
        task = self._task
        if task is None:
            return
        self._stopping = True
        self._wake_ev.set()
        done, _ = await asyncio.wait({task}, timeout=timeout_s)
        if not done:  # broker hung: give up the goodbye; the will marks us offline
            task.cancel()
            done, _ = await asyncio.wait({task}, timeout=1.0)
        if done and not task.cancelled():
            task.exception()  # retrieved (the task recorded its errors in stats)
        self._task = None
        self._connected_ev.clear()

    async def __aenter__(self) -> MqttBridge:
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    # ---- background
    def _client(self):
        import aiomqtt

        return aiomqtt.Client(
            self.config.host, self.config.port, username=self.config.username,
            password=self.config.password,
            identifier=self._client_id,
            will=aiomqtt.Will(self.topics.status, STATUS_OFFLINE, qos=1, retain=True),
            clean_session=True, keepalive=self.config.keepalive_s, timeout=self._timeout,
            tls_context=self._ssl, tls_insecure=True if self.config.tls_insecure else None,
            max_queued_incoming_messages=64, max_queued_outgoing_messages=256,
            socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)],  # telemetry is latency-bound
        )

    async def _run(self) -> None:
        import aiomqtt

        delay = self._reconnect[0]
        while not self._stopping:
            session_started = False
            client = self._client()
            try:
                async with client:
                    session_started = True
                    self.stats.connects += 1
                    delay = self._reconnect[0]
                    # commands first: a ground station that sends "hold" as soon as it sees "online" is heard
                    await client.subscribe([(self.topics.cmd(k), 1) for k in COMMAND_KINDS])
                    await client.publish(self.topics.status, STATUS_ONLINE, qos=1, retain=True)
                    await client.subscribe([(self.topics.status, 1)])
                    self._connected_ev.set()
                    log.info("mqtt: connected to %s as %s", self.config.url, self.topics.base)
                    if self._down_said:
                        self._warn(f"mqtt: connected to {self.config.url} (after {self._tries} failed "
                                   "attempts): remote hold/land/reference available again")
                    self._down_said, self._tries, self._retry_at = False, 0, None
                    await self._session(client)
            except aiomqtt.MqttError as exc:
                self.stats.last_error = str(exc) or exc.__class__.__name__
            except Exception as exc:  # noqa: BLE001 - never let the bridge die; log and retry
                self.stats.last_error = f"{exc.__class__.__name__}: {exc}"
                log.exception("mqtt: unexpected error in the bridge; reconnecting")
            finally:
                self._connected_ev.clear()
                _retrieve_disconnect_error(client)
            if session_started:
                self.stats.disconnects += 1
            else:
                self.stats.connect_failures += 1
            if self._stopping:
                break
            self._tries += 1
            pause = delay * (0.5 + 0.5 * self._rng.random())  # with jitter
            self._retry_at = time.monotonic() + pause
            if not self._down_said:
                self._down_said = True
                what = "lost the broker" if session_started else "cannot reach the broker"
                self._warn(f"mqtt: {what} {self.config.url} ({self.stats.last_error}): remote hold/land/reference "
                           "unavailable until it is back; retrying in the background, the flight goes on")
            log.info("mqtt: %s unreachable (%s); retrying in %.1f s", self.config.url,
                     self.stats.last_error, delay)
            self._wake_ev.clear()
            with contextlib.suppress(TimeoutError, asyncio.TimeoutError):
                # sleep, but wake at once for stop()
                await asyncio.wait_for(self._wake_for_stop(), pause)
            delay = min(delay * 2.0, self._reconnect[1])

    async def _wake_for_stop(self) -> None:
        while not self._stopping:
            await self._wake_ev.wait()
            self._wake_ev.clear()

    async def _session(self, client) -> None:
        receiver = asyncio.create_task(self._receive(client))
        publisher = asyncio.create_task(self._publish(client))
        try:
            done, _ = await asyncio.wait({receiver, publisher}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (receiver, publisher):
                t.cancel()
            await asyncio.gather(receiver, publisher, return_exceptions=True)
            for t in list(self._inflight):
                t.cancel()
            await asyncio.gather(*self._inflight, return_exceptions=True)
        for t in done:
            exc = None if t.cancelled() else t.exception()
            if exc is not None:
                raise exc

    async def _send_later(self, client, topic: str, payload: bytes | str, qos: int = 1,
                          retain: bool = False, counter: str | None = None) -> None:
        """Start a publish without waiting for its PUBACK (at most MAX_INFLIGHT at once), so that a
        burst of acks or events costs one round trip, not one each."""
        while len(self._inflight) >= MAX_INFLIGHT:
            await asyncio.wait(set(self._inflight), return_when=asyncio.FIRST_COMPLETED)
        task = asyncio.create_task(self._send(client, topic, payload, qos, retain))
        self._inflight.add(task)
        task.add_done_callback(functools.partial(self._sent, counter))

    def _sent(self, counter: str | None, task: asyncio.Task) -> None:
        self._inflight.discard(task)
        ok = not task.cancelled() and task.exception() is None and task.result()
        if counter == "events":
            if ok:
                self.stats.events_published += 1
            else:
                self.stats.events_dropped += 1

    async def _send(self, client, topic: str, payload: bytes | str, qos: int, retain: bool = False) -> bool:
        """Publish once; False when it timed out or the outgoing queue is full (session stays up)."""
        import aiomqtt

        try:
            await client.publish(topic, payload, qos=qos, retain=retain, timeout=self._timeout)
            return True
        except aiomqtt.MqttCodeError as exc:
            if exc.rc == 15:  # paho MQTT_ERR_QUEUE_SIZE: broker too slow; drop
                self.stats.last_error = "outgoing queue full"
                return False
            raise
        except aiomqtt.MqttError as exc:  # "Operation timed out"
            self.stats.last_error = str(exc)
            return False

    async def _publish(self, client) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.rate_hz
        next_state = loop.time()
        while True:
            self._wake_ev.clear()
            while self._events:
                await self._send_later(client, self.topics.events, self._events.popleft(), counter="events")
            now = loop.time()
            if self._stopping or now >= next_state:
                await self._publish_latest_state(client)
                next_state = max(next_state + period, now)
            if self._stopping:
                await asyncio.gather(*self._inflight, return_exceptions=True)  # events and acks first
                await self._send(client, self.topics.status, STATUS_OFFLINE, qos=1, retain=True)
                return  # ends the session; `async with` then sends DISCONNECT
            with contextlib.suppress(TimeoutError, asyncio.TimeoutError):
                await asyncio.wait_for(self._wake_ev.wait(), max(0.0, next_state - loop.time()))

    async def _publish_latest_state(self, client) -> None:
        latest = self._latest
        if latest is None or latest[0] == self._sent_seq:
            return
        seq, state = latest
        self._sent_seq = seq
        try:
            payload = encode(state)
        except (TypeError, ValueError) as exc:
            self.stats.states_failed += 1
            self.stats.last_error = f"state not JSON-encodable: {exc}"
            return
        if await self._send(client, self.topics.state, payload, qos=0):
            self.stats.states_published += 1
        else:
            self.stats.states_failed += 1

    async def _receive(self, client) -> None:
        async for message in client.messages:
            await self._handle(client, message)

    async def _handle(self, client, message) -> None:
        topic = str(message.topic)
        if topic == self.topics.status:
            await self._reassert_online(client, message.payload)
            return
        kind = topic.rsplit("/", 1)[-1]
        accepted, reason, cid, command = False, None, None, None
        try:
            raw = message.payload if isinstance(message.payload, (bytes, bytearray)) else \
                str(message.payload if message.payload is not None else "").encode()
            command = parse_command(kind, bytes(raw))
            cid = command.id
            if message.retain:
                raise CommandError("retained commands are refused (they would replay on every "
                                   "reconnect); publish without the retain flag")
        except (CommandError, UnicodeDecodeError) as exc:
            reason = str(exc)
            cid = cid if cid is not None else getattr(exc, "id", None)  # the sender's id, when it could be read
            command = None
        if command is not None:
            key = (kind, cid) if cid is not None else None
            if key is not None and key in self._seen_ids:
                accepted, reason = self._seen_ids[key]
                await self._ack(client, kind, cid, accepted, reason, duplicate=True)
                return
            reason = await self._validate(command)
            if reason is None:
                try:
                    self.commands.put_nowait(command)
                    accepted = True
                except asyncio.QueueFull:
                    reason = f"busy: {self.commands.qsize()} commands waiting; try again"
            if key is not None and accepted:  # only accepted ids: a refused one may be sent again
                self._seen_ids[key] = (accepted, reason)
                while len(self._seen_ids) > 128:
                    self._seen_ids.popitem(last=False)
        if accepted:
            self.stats.commands_accepted += 1
        else:
            self.stats.commands_refused += 1
        await self._ack(client, kind, cid, accepted, reason)

    async def _reassert_online(self, client, payload) -> None:
        """Our own status read back as "offline" while connected (an old connection's will that the
        broker fired late, after our "online"): publish "online" again, at most once a second."""
        if payload not in (STATUS_OFFLINE, STATUS_OFFLINE.encode()) or self._stopping:
            return
        now = time.monotonic()
        if now - self._last_reassert < 1.0:
            return
        self._last_reassert = now
        log.info("mqtt: status read back as offline while connected; publishing online again")
        await self._send_later(client, self.topics.status, STATUS_ONLINE, qos=1, retain=True)

    async def _validate(self, command: Command) -> str | None:
        if self.validator is None:
            return None
        try:
            verdict = self.validator(command)
            if asyncio.iscoroutine(verdict) or isinstance(verdict, asyncio.Future):
                verdict = await verdict
        except ValueError as exc:  # includes ConfigError
            return str(exc) or exc.__class__.__name__
        except Exception as exc:  # noqa: BLE001 - a validator bug refuses the command, never kills us
            log.exception("mqtt: validator failed on %s", command.kind)
            return f"validator error: {exc.__class__.__name__}: {exc}"
        if verdict is None or verdict is True:
            return None
        return "refused by the validator" if verdict is False else str(verdict)

    async def _ack(self, client, kind: str, cid: str | None, accepted: bool, reason: str | None,
                   duplicate: bool = False) -> None:
        msg = {"id": cid, "command": kind, "accepted": accepted, "reason": reason, "time": time.time()}
        if duplicate:
            msg["duplicate"] = True
        await self._send_later(client, self.topics.ack, encode(msg), qos=1)
