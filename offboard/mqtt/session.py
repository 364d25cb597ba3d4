"""The MQTT bridge's connection to the broker: its settings, the connect/reconnect loop (exponential backoff
with jitter, one warning per outage), and the session's publishing (telemetry at ``rate_hz``, events, the
retained ``online``/``offline`` status and the last will). Incoming messages go to ``_handle``
(MqttIncoming). All of it runs in the bridge's own tasks, never in the control loop.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import logging
import math
import os
import random
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from offboard.errors import ConfigError
from offboard.mqtt.commands import COMMAND_KINDS, Command, Validator
from offboard.mqtt.config import DEFAULT_VEHICLE, MqttConfig, Topics, _check_topic_level
from offboard.mqtt.telemetry import encode

log = logging.getLogger("offboard.mqtt.bridge")

MAX_INFLIGHT = 32  # QoS 1 publishes (acks, events) awaiting their PUBACK at once
STATUS_ONLINE = "online"
STATUS_OFFLINE = "offline"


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


class MqttSession:
    """The broker side of an MqttBridge: settings, background connection task, publishing."""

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
        """One incoming message (MqttIncoming answers it)."""
        raise NotImplementedError
