"""MQTT never silently down: an unreachable or lost broker is said (once per outage), its state is in the status
line, remote commands received are acted on, acks keep the sender's id, events carry plain numbers.

Against a real broker process (mosquitto where installed, else amqtt), the real simulator and the real
`offboard fly` process, all on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import json
import os
import pty
import re
import socket
import sys
import threading
import time
from pathlib import Path

import pytest

aiomqtt = pytest.importorskip("aiomqtt")

from conftest import free_port  # noqa: E402
from mqtt_broker import Broker, default_kind  # noqa: E402

from offboard.mqtt.bridge import MqttBridge, MqttConfig  # noqa: E402
from offboard.processes.simulator import SimProcess  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
needs_broker = pytest.mark.skipif(default_kind() is None, reason="no MQTT broker available")


async def _until(pred, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        await asyncio.sleep(0.05)


# ------------------------------------------------------------------ the bridge itself
@needs_broker
@pytest.mark.timeout(90)
def test_unreachable_then_lost_broker_is_said_once_per_outage_with_its_state():
    port = free_port(socket.SOCK_STREAM)  # nothing listens there yet
    said = []
    broker = None

    async def main():
        nonlocal broker
        b = MqttBridge(MqttConfig.from_url(f"mqtt://127.0.0.1:{port}"), on_warning=said.append,
                       reconnect_min_s=0.1, reconnect_max_s=0.3)
        await b.start()
        try:
            await _until(lambda: "try 4" in b.status_text(), 20, f"retries in the status: {b.status_text()}")
            assert re.match(r"mqtt DOWN \(try 4, next in \d\.\d s: ", b.status_text()), b.status_text()
            assert len(said) == 1, said  # four failed attempts, one line
            assert "cannot reach the broker" in said[0] and f"127.0.0.1:{port}" in said[0], said
            assert "remote hold/land" in said[0] and "unavailable" in said[0], said
            broker = Broker.start(port=port)
            assert await b.wait_connected(20)
            assert b.status_text() == "mqtt up"
            await _until(lambda: len(said) == 2, 5, said)
            assert "available again" in said[1], said
            broker.kill()  # crashed broker mid-session
            await _until(lambda: len(said) == 3, 20, said)
            assert "lost the broker" in said[2] and "unavailable" in said[2], said
            await _until(lambda: "try 3" in b.status_text(), 20, b.status_text())
            assert len(said) == 3, said
            broker.restart()
            assert await b.wait_connected(20)
            await _until(lambda: len(said) == 4, 5, said)
            assert "available again" in said[3]
        finally:
            await b.stop()

    try:
        asyncio.run(main())
    finally:
        if broker is not None:
            broker.stop()


@needs_broker
@pytest.mark.timeout(60)
def test_acks_keep_the_id_of_malformed_commands():
    broker = Broker.start()
    cases = [  # (kind, payload, expected id, accepted, words of the reason)
        ("reference", {"id": "m1", "reference": [1.0, 2.0]}, "m1", False, "[x, y, z]"),
        ("reference", {"id": 42, "reference": [0, "x", 0]}, "42", False, "three numbers"),
        ("reference", b'{"id": "inf1", "reference": [0, 0, 1e999]}', "inf1", False, "finite"),
        ("reference", b'{"id": "big1", "reference": [0, 0, 1' + b"0" * 400 + b']}', "big1", False, "finite"),
        ("land", {"id": "pad1", "pad": "x" * 5000}, "pad1", False, "larger than"),
        ("hold", b"hold now please", None, False, "not JSON"),
        ("hold", b"\xff\xfe\x00", None, False, "UTF-8"),
        ("hold", {"id": ["x"]}, None, False, "id must be"),
        ("hold", {"id": "h1"}, "h1", True, None),
    ]

    async def main():
        b = MqttBridge(MqttConfig.from_url(broker.url), vehicle="uav7")
        await b.start()
        try:
            assert await b.wait_connected(10)
            async with aiomqtt.Client("127.0.0.1", broker.port, identifier="test-acks") as c:
                await c.subscribe("tubeflight/uav7/cmd/ack", qos=1)
                for kind, payload, *_ in cases:
                    raw = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                    await c.publish(f"tubeflight/uav7/cmd/{kind}", raw, qos=1)
                acks = []
                async with asyncio.timeout(15):
                    async for msg in c.messages:
                        acks.append(json.loads(msg.payload))
                        if len(acks) == len(cases):
                            break
            return acks
        finally:
            await b.stop()

    try:
        acks = asyncio.run(main())
    finally:
        broker.stop()
    for (kind, payload, cid, accepted, words), ack in zip(cases, acks, strict=True):  # QoS 1, one client: in order
        assert ack["command"] == kind and ack["id"] == cid and ack["accepted"] is accepted, (payload, ack)
        if words:
            assert words in ack["reason"], (payload, ack)


# ------------------------------------------------------------------ `offboard fly --mqtt`, end to end
class PtyStderr:
    """The agent's stderr on a pseudo-terminal (so it draws its live status line), read by a thread."""

    def __init__(self):
        self.master, self.slave = pty.openpty()
        self.text = ""
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            if not data:
                return
            with self._lock:
                self.text += data.decode(errors="replace")

    def lines(self) -> list[str]:
        with self._lock:
            return [ln.strip() for ln in re.split(r"[\r\n]", self.text) if ln.strip()]

    def close(self):
        for fd in (self.slave, self.master):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(180)
def test_fly_with_the_broker_down_then_up_then_lost_flies_says_so_and_acts_on_commands(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    err = PtyStderr()
    broker = None

    async def main():
        nonlocal broker
        sim = SimProcess()
        await sim.start(timeout_s=90)
        agent = None
        try:
            agent = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "offboard", "fly", "--connect", sim.url, "--hold", "600",
                "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv"),
                "--mqtt", f"mqtt://127.0.0.1:{port}", stderr=err.slave, stdin=asyncio.subprocess.DEVNULL, cwd=ROOT)

            def has(pattern):
                return any(re.search(pattern, ln) for ln in err.lines())

            await _until(lambda: has("cannot reach the broker") and has(r"\[mqtt DOWN \(try \d+"), 40,
                         "a warning line and the broker's state in the status line")
            await _until(lambda: has(r"\[mqtt DOWN \(try \d+.*\[ +tube\]"), 60, "the tube phase, broker down")
            assert agent.returncode is None, "the flight goes on without its broker"
            broker = Broker.start(port=port)
            await _until(lambda: has("available again") and has(r"\[mqtt up\]"), 60, "reconnected, said so")
            events, acks = [], {}
            async with aiomqtt.Client("127.0.0.1", port, identifier="test-gcs") as c:
                await c.subscribe("tubeflight/uav1/#", qos=1)
                await c.publish("tubeflight/uav1/cmd/reference",
                                json.dumps({"id": "r1", "reference": [0.0, 0.3, 0.2]}), qos=1)
                async with asyncio.timeout(30):
                    async for msg in c.messages:
                        topic = str(msg.topic)
                        if topic.endswith("/cmd/ack"):
                            a = json.loads(msg.payload)
                            acks[a["id"]] = a
                        elif topic.endswith("/events"):
                            events.append(msg.payload.decode())
                            if "reference 2/2" in events[-1]:
                                break
            broker.kill()  # the broker dies mid-flight: the flight goes on, and says the bridge is down
            await _until(lambda: has("lost the broker"), 60, "the lost broker said")
            await asyncio.sleep(1.0)
            assert agent.returncode is None, "a failing bridge must not stop the flight"
            broker.restart()
            await _until(lambda: sum("available again" in ln for ln in err.lines()) >= 2, 60, "back again")
            async with aiomqtt.Client("127.0.0.1", port, identifier="test-gcs-2") as c:
                await c.subscribe("tubeflight/uav1/cmd/ack", qos=1)
                await c.publish("tubeflight/uav1/cmd/hold", json.dumps({"id": "h1"}), qos=1)
                async with asyncio.timeout(15):
                    async for msg in c.messages:
                        a = json.loads(msg.payload)
                        acks[a["id"]] = a
                        if a["id"] == "h1":
                            break
            rc = await asyncio.wait_for(agent.wait(), 30)
            return rc, events, acks
        finally:
            if agent is not None and agent.returncode is None:
                agent.kill()
                await agent.wait()
            await sim.stop()

    try:
        rc, events, acks = asyncio.run(main())
        time.sleep(0.3)
        lines = err.lines()
    finally:
        err.close()
        if broker is not None:
            broker.stop()
    text = "\n".join(lines)
    assert "Traceback" not in text, text[-3000:]
    assert sum("cannot reach the broker" in ln for ln in lines) == 1, "one line per outage, not one per retry"
    assert sum("lost the broker" in ln for ln in lines) == 1
    assert acks["r1"]["accepted"] is True and acks["h1"]["accepted"] is True, acks
    assert "Hold requested" in text and rc == 0, text[-3000:]  # the remote hold was acted on
    ref_events = [e for e in events if "reference 2/2" in e]
    assert ref_events and "(0.0, 0.3, 0.2)" in ref_events[0], events
    assert not [e for e in events if "np." in e or "array(" in e], events  # plain numbers, no numpy reprs


@needs_broker
@pytest.mark.timeout(60)
def test_a_command_that_fails_to_apply_does_not_make_later_hold_and_land_unavailable():
    """fly's command applier: one command whose application raises is reported (event command_failed) and the
    next ones are still applied."""
    from offboard.flights.remote import apply_mqtt_commands

    broker = Broker.start()

    class Agent:  # the agent's run-time request methods, one of them broken
        def __init__(self):
            self.done = []

        def request_reference(self, r):
            raise RuntimeError("reference rebuild failed")

        def request_hold(self):
            self.done.append("hold")

        def request_land(self):
            self.done.append("land")

    async def main():
        agent = Agent()
        b = MqttBridge(MqttConfig.from_url(broker.url), vehicle="uav3")
        await b.start()
        applier = asyncio.create_task(apply_mqtt_commands(b, agent))
        try:
            assert await b.wait_connected(10)
            events = []
            async with aiomqtt.Client("127.0.0.1", broker.port, identifier="test-apply") as c:
                await c.subscribe("tubeflight/uav3/events", qos=1)
                for kind, payload in (("reference", {"id": "r1", "reference": [0, 0, 1]}), ("hold", {"id": "h1"}),
                                      ("land", {"id": "l1"})):
                    await c.publish(f"tubeflight/uav3/cmd/{kind}", json.dumps(payload), qos=1)
                async with asyncio.timeout(15):
                    async for msg in c.messages:
                        events.append(json.loads(msg.payload))
                        if len(events) == 3:
                            break
            return agent.done, events, applier.done()
        finally:
            applier.cancel()
            await asyncio.gather(applier, return_exceptions=True)
            await b.stop()

    try:
        done, events, applier_ended = asyncio.run(main())
    finally:
        broker.stop()
    assert not applier_ended and done == ["hold", "land"], (done, events)
    assert events[0]["kind"] == "command_failed" and events[0]["id"] == "r1" and "rebuild failed" in events[0]["reason"]
    assert [(e["kind"], e["id"]) for e in events[1:]] == [("command_applied", "h1"), ("command_applied", "l1")]


@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(90)
def test_a_hold_sent_the_moment_online_is_seen_is_heard():
    """A ground station (paho, its callback thread) that sends "hold" as soon as it reads the bridge's "online":
    the bridge subscribes to its command topics before it says online, so the command is never lost."""
    import threading

    import paho.mqtt.client as mqtt

    broker = Broker.start()

    def trial(n: int) -> bool:
        acked = threading.Event()
        c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"test-gcs-{n}")
        c.on_connect = lambda cl, *_: cl.subscribe([(f"tubeflight/v{n}/status", 1), (f"tubeflight/v{n}/cmd/ack", 1)])

        def on_message(cl, _u, m):
            if m.topic.endswith("/status") and m.payload == b"online":
                cl.publish(f"tubeflight/v{n}/cmd/hold", json.dumps({"id": f"h{n}"}), qos=1)
            elif m.topic.endswith("/cmd/ack") and json.loads(m.payload)["id"] == f"h{n}":
                acked.set()

        c.on_message = on_message
        c.connect("127.0.0.1", broker.port)
        c.loop_start()
        try:
            time.sleep(0.3)  # subscribed before the bridge comes up

            async def bridge():
                b = MqttBridge(MqttConfig.from_url(broker.url), vehicle=f"v{n}")
                await b.start()
                await asyncio.get_running_loop().run_in_executor(None, acked.wait, 3.0)
                await b.stop()

            asyncio.run(bridge())
            return acked.is_set()
        finally:
            c.loop_stop()
            c.disconnect()

    try:
        heard = [trial(n) for n in range(5)]
    finally:
        broker.stop()
    assert all(heard), heard
