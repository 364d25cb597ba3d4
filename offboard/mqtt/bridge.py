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
    from offboard.mqtt.bridge import MqttBridge, MqttConfig, Command, state_message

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

The bridge is built in parts, one module each: mqtt_config (URL, TLS, CLI options, topic names),
mqtt_telemetry (strict JSON, `state_message`), mqtt_commands (`parse_command`, `Command`), mqtt_session
(connect/reconnect loop and publishing), mqtt_incoming (commands checked, queued and acknowledged); `MqttBridge`
here adds what the control loop calls.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping
from typing import Any

from offboard.errors import ConfigError
from offboard.mqtt.commands import Command, CommandError, Validator, parse_command
from offboard.mqtt.config import MqttConfig, add_mqtt_arguments, config_from_args
from offboard.mqtt.incoming import MqttIncoming
from offboard.mqtt.session import BridgeStats
from offboard.mqtt.telemetry import encode, state_message, to_jsonable

__all__ = ["BridgeStats", "Command", "CommandError", "MqttBridge", "MqttConfig", "Validator", "add_mqtt_arguments",
           "config_from_args", "encode", "parse_command", "state_message", "to_jsonable"]


class MqttBridge(MqttIncoming):
    """Telemetry publisher and command receiver on one MQTT connection, with background reconnects.

    MqttBridge(config, vehicle="uav1", *, validator=None, rate_hz=10.0, command_queue_size=16,
               event_queue_size=256, reconnect_min_s=0.5, reconnect_max_s=10.0, publish_timeout_s=2.0)

    Call `start` and `stop` (or use ``async with``) inside the asyncio loop that runs the control task;
    `publish_state` and `publish_event` are synchronous and never block.
    """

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

