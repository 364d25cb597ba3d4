"""MqttBridge against a real broker process (mosquitto, or amqtt where mosquitto is absent) on 127.0.0.1."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mqtt_broker import Broker, available_kinds, default_kind, make_test_tls, mosquitto_path

from offboard.errors import ConfigError
from offboard.mqtt.bridge import (
    Command,
    CommandError,
    MqttBridge,
    MqttConfig,
    add_mqtt_arguments,
    config_from_args,
    encode,
    parse_command,
    state_message,
)

aiomqtt = pytest.importorskip("aiomqtt")

needs_broker = pytest.mark.skipif(default_kind() is None, reason="no broker: neither mosquitto nor amqtt")
ALL_KINDS = available_kinds()
REPO = Path(__file__).resolve().parents[1]


def run(coro, timeout_s: float = 30.0):
    async def bounded():
        async with asyncio.timeout(timeout_s):
            return await coro
    return asyncio.run(bounded())


class Listener:
    """A plain aiomqtt subscriber that records (topic, payload bytes, retain) in the background."""

    def __init__(self, port: int, topic: str = "tubeflight/#"):
        self.port, self.topic = port, topic
        self.messages: list[Any] = []
        self._task = None
        self._ready = asyncio.Event()

    async def __aenter__(self):
        self._task = asyncio.create_task(self._run())
        async with asyncio.timeout(10):
            await self._ready.wait()
        return self

    async def __aexit__(self, *exc):
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
            await self._task

    async def _run(self):
        async with aiomqtt.Client("127.0.0.1", self.port, identifier=f"listener-{id(self)}") as c:
            await c.subscribe(self.topic, qos=1)
            self._ready.set()
            async for m in c.messages:
                self.messages.append((str(m.topic), bytes(m.payload), bool(m.retain)))

    def on(self, suffix: str) -> list:
        return [m for m in self.messages if m[0].endswith(suffix)]

    async def wait_for(self, predicate, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.messages:
                if predicate(m):
                    return m
            await asyncio.sleep(0.02)
        raise AssertionError(f"no matching message in {timeout_s} s; got {self.messages[-10:]}")


def sample_state(k: int) -> dict:
    return state_message(time_s=0.01 * k, x=np.arange(6.0), x_bar=np.zeros(6), u=np.array([0.1, 0.0, -0.2]),
                         u_bar=[0.0, 0.0, 0.0], tube_distance=-0.05, mode="offboard", armed=True,
                         solve_time_s=0.0012)


# ------------------------------------------------------------------------------- configuration only
def test_url_parsing_and_errors(tmp_path):
    c = MqttConfig.from_url("mqtt://10.1.2.3:1884/fleet/a")
    assert (c.host, c.port, c.prefix, c.tls, c.username) == ("10.1.2.3", 1884, "fleet/a", False, None)
    c = MqttConfig.from_url("mqtt://broker")
    assert (c.port, c.prefix) == (1883, "tubeflight")
    c = MqttConfig.from_url("mqtts://al%40ice:p%3Ass@broker.example")
    assert (c.port, c.tls, c.username, c.password) == (8883, True, "al@ice", "p:ss")
    assert "p:ss" not in repr(c) and "p:ss" not in c.url and "***" in c.url
    pw = tmp_path / "pw"
    pw.write_text("s3cret\n")
    assert MqttConfig.from_url("mqtt://bob@h:1", password_file=str(pw)).password == "s3cret"
    bad = ["http://h:1", "mqtt://:1883", "mqtt://h:99999", "mqtt://h:1/a/+/b", "mqtt://h:1?x=1",
           "mqtt://:pw@h:1"]
    for url in bad:
        with pytest.raises(ConfigError):
            MqttConfig.from_url(url)
    with pytest.raises(ConfigError, match="mqtts"):
        MqttConfig.from_url("mqtt://h:1", ca_file=str(pw))
    with pytest.raises(ConfigError, match="--mqtt-ca"):
        MqttConfig.from_url("mqtts://h:1", ca_file=str(tmp_path / "missing.pem"))
    with pytest.raises(ConfigError, match="cannot load"):
        MqttConfig.from_url("mqtts://h:1", ca_file=str(pw)).ssl_context()  # not a PEM
    with pytest.raises(ConfigError, match="vehicle"):
        MqttBridge(MqttConfig.from_url("mqtt://h:1"), vehicle="a/b")


def test_cli_options_round_trip():
    p = argparse.ArgumentParser()
    add_mqtt_arguments(p)
    assert config_from_args(p.parse_args([])) is None
    args = p.parse_args(["--mqtt", "mqtt://u:p@127.0.0.1:2000/x", "--mqtt-vehicle", "v7", "--mqtt-rate", "5"])
    c = config_from_args(args)
    assert (c.host, c.port, c.prefix, c.username, c.password) == ("127.0.0.1", 2000, "x", "u", "p")
    with pytest.raises(ConfigError, match="--mqtt-rate"):
        config_from_args(p.parse_args(["--mqtt", "mqtt://h:1", "--mqtt-rate", "0"]))


def test_command_parsing():
    c = parse_command("reference", b'{"id": 7, "reference": [0.1, -0.2, 1]}')
    assert (c.kind, c.id, c.reference) == ("reference", "7", (0.1, -0.2, 1.0))
    assert parse_command("reference", b"[1, 2, 3]").reference == (1.0, 2.0, 3.0)
    assert parse_command("land", b"").id is None
    for kind, raw in [("reference", b"{"), ("reference", b'{"reference": [1, 2]}'),
                      ("reference", b'{"reference": [1, 2, NaN]}'), ("reference", b'{"reference": [1, true, 2]}'),
                      ("hold", b"[1]"), ("hold", b'{"id": [1]}'), ("takeoff", b""),
                      ("land", b" " * 5000), ("hold", b"\xff\xfe")]:
        with pytest.raises((CommandError, UnicodeDecodeError)):
            parse_command(kind, raw)


def test_state_message_is_strict_json():
    msg = state_message(time_s=np.float64(1.5), x=np.array([np.nan, 1, 2, 3, 4, np.inf]), x_bar=None,
                        u=np.zeros(3), u_bar=None, tube_distance=np.float32(-0.25), mode="hold",
                        armed=np.bool_(False), solve_time_s=None, status="optimal")
    data = json.loads(encode(msg))  # strict: allow_nan=False inside encode
    assert data["x"] == [None, 1.0, 2.0, 3.0, 4.0, None] and data["tube_distance"] == -0.25
    assert data["armed"] is False and data["status"] == "optimal" and data["time"] == 1.5
    assert set(data) >= {"time", "x", "x_bar", "u", "u_bar", "tube_distance", "mode", "armed", "solve_time_s"}


# ----------------------------------------------------------------------------------- with a broker
@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ALL_KINDS)
def test_telemetry_status_and_events(kind):
    async def main():
        with Broker.start(kind) as broker:
            async with Listener(broker.port) as ear:
                bridge = MqttBridge(MqttConfig.from_url(broker.url), "uav1", rate_hz=20.0)
                bridge.publish_event("before_start", n=1)  # queued, sent once connected
                await bridge.start()
                assert await bridge.wait_connected(10)
                t0 = time.monotonic()
                k = 0
                while time.monotonic() - t0 < 1.0:  # control loop at ~100 Hz, telemetry at 20 Hz
                    bridge.publish_state(sample_state(k))
                    k += 1
                    await asyncio.sleep(0.01)
                bridge.publish_event("mode_change", mode="hold")
                await ear.wait_for(lambda m: m[0].endswith("/events") and b"mode_change" in m[1])
                await bridge.stop()
                await ear.wait_for(lambda m: m[0].endswith("/status") and m[1] == b"offline")
            states = [json.loads(p) for t, p, r in ear.messages if t == "tubeflight/uav1/state"]
            assert 8 <= len(states) <= 40, len(states)  # ~20 in 1 s: rate-limited, latest wins
            assert len(states) < k / 2
            times = [s["time"] for s in states]
            assert times == sorted(times) and len(set(times)) == len(times)
            s = states[-1]
            assert s["x"] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0] and s["u"] == [0.1, 0.0, -0.2]
            assert s["mode"] == "offboard" and s["armed"] is True and s["tube_distance"] == -0.05
            kinds = [json.loads(p)["kind"] for t, p, r in ear.on("/events")]
            assert kinds == ["before_start", "mode_change"]
            statuses = [p for t, p, r in ear.on("/status")]
            assert statuses[0] == b"online" and statuses[-1] == b"offline"
            assert bridge.stats.states_published == len(states) and bridge.stats.connects == 1
            # a late subscriber sees the retained status
            async with Listener(broker.port, "tubeflight/uav1/status") as late:
                m = await late.wait_for(lambda m: True)
                assert m == ("tubeflight/uav1/status", b"offline", True)
    run(main())


_KILLED_BRIDGE = """
import asyncio, sys
from offboard.mqtt.bridge import MqttBridge, MqttConfig
async def main():
    b = MqttBridge(MqttConfig.from_url(sys.argv[1], keepalive_s=60), "doomed")
    await b.start()
    ok = await b.wait_connected(10)
    print("connected" if ok else "failed", flush=True)
    await asyncio.sleep(60)
asyncio.run(main())
"""


@needs_broker
@pytest.mark.timeout(60)
def test_last_will_marks_offline_when_the_process_dies():
    async def main():
        with Broker.start() as broker:
            async with Listener(broker.port, "tubeflight/doomed/status") as ear:
                proc = subprocess.Popen([sys.executable, "-c", _KILLED_BRIDGE, broker.url], cwd=REPO,  # noqa: ASYNC220 -- killed by pid
                                        stdout=subprocess.PIPE, text=True)
                try:
                    line = await asyncio.to_thread(proc.stdout.readline)
                    assert line.strip() == "connected"
                    await ear.wait_for(lambda m: m[1] == b"online")
                    assert ear.messages[-1][1] == b"online"
                    proc.send_signal(signal.SIGKILL)  # no DISCONNECT: the broker must fire the will
                    proc.wait(timeout=10)
                    # keepalive is 60 s, so "offline" within 10 s means the will fired on socket loss
                    await ear.wait_for(lambda m: m[1] == b"offline", timeout_s=10)
                finally:
                    if proc.poll() is None:
                        proc.kill()
                    proc.stdout.close()
            async with Listener(broker.port, "tubeflight/doomed/status") as late:
                assert (await late.wait_for(lambda m: True))[1:] == (b"offline", True)
    run(main())


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ALL_KINDS)
def test_commands_are_validated_acknowledged_and_queued(kind):
    seen = []

    async def slow_check(cmd: Command):  # an async validator, like one that offloads a feasibility LP
        await asyncio.sleep(0.01)
        seen.append(cmd.kind)
        if cmd.kind == "reference":
            assert cmd.reference is not None  # kind "reference" carries one
            if max(abs(v) for v in cmd.reference) > 2.0:
                raise ValueError("reference: (5.0, 0.0, 1.0) is outside the feasible set X_N; keep |p| <= 2 m")
            if cmd.reference[2] < 0:
                return "reference: below ground"
        if cmd.kind == "land" and cmd.payload.get("force") == "boom":
            raise RuntimeError("validator bug")
        return None

    async def main():
        with Broker.start(kind) as broker:
            async with Listener(broker.port, "tubeflight/uav1/cmd/ack") as ear:
                async with aiomqtt.Client("127.0.0.1", broker.port) as gcs:
                    # retained before the bridge subscribes: it arrives flagged retained and is refused
                    await gcs.publish("tubeflight/uav1/cmd/land", '{"id": "ret"}', qos=1, retain=True)
                bridge = MqttBridge(MqttConfig.from_url(broker.url), "uav1", validator=slow_check,
                                    command_queue_size=4)
                async with bridge:
                    assert await bridge.wait_connected(10)
                    async with aiomqtt.Client("127.0.0.1", broker.port) as gcs:
                        sends = [
                            ("reference", {"id": "ok1", "reference": [0.5, -0.5, 1.0]}, False),
                            ("reference", {"id": "far", "reference": [5.0, 0.0, 1.0]}, False),
                            ("reference", {"id": "low", "reference": [0.0, 0.0, -1.0]}, False),
                            ("reference", '{"id": "bad", "reference": [1, 2', False),
                            ("hold", {"id": "h1"}, False),
                            ("hold", {"id": "h1"}, False),  # duplicate id: acked again, queued once
                            ("land", {"id": "bug", "force": "boom"}, False),
                            ("land", "", False),
                            ("hold", {"id": "full"}, False),  # queue of 4 already holds ok1, h1, land
                            ("hold", {"id": "full2"}, False),
                            ("reference", {"id": "far", "reference": [1.0, 0.0, 1.0]}, False),  # reused id
                        ]
                        for kind_, payload, retain in sends:
                            body = payload if isinstance(payload, str) else json.dumps(payload)
                            await gcs.publish(f"tubeflight/uav1/cmd/{kind_}", body, qos=1, retain=retain)
                        await ear.wait_for(lambda m: b'"busy' in m[1] and b'"far"' in m[1])
                    queued = []
                    while not bridge.commands.empty():
                        queued.append(bridge.commands.get_nowait())
            acks = [json.loads(p) for t, p, r in ear.messages]
            by_id = {}
            for a in acks:
                by_id.setdefault(a["id"], []).append(a)
            assert by_id["ok1"][0]["accepted"] is True and by_id["ok1"][0]["reason"] is None
            assert by_id["far"][0]["accepted"] is False and "feasible set" in by_id["far"][0]["reason"]
            # a refused id may be sent again (corrected) and is judged afresh, not deduplicated:
            assert by_id["far"][1]["accepted"] is False and "busy" in by_id["far"][1]["reason"]
            assert by_id["low"][0]["reason"] == "reference: below ground"
            assert not any(a["accepted"] for a in acks if a["id"] is None and a["command"] == "reference")
            assert "JSON" in next(a for a in acks if a["command"] == "reference" and a["id"] is None)["reason"]
            assert [a["accepted"] for a in by_id["h1"]] == [True, True] and by_id["h1"][1]["duplicate"]
            assert "retained" in by_id["ret"][0]["reason"]
            assert "validator error" in by_id["bug"][0]["reason"]
            assert by_id["full"][0]["accepted"] is True
            assert by_id["full2"][0]["accepted"] is False and "busy" in by_id["full2"][0]["reason"]
            assert [(c.kind, c.id) for c in queued] == [("reference", "ok1"), ("hold", "h1"), ("land", None),
                                                        ("hold", "full")]
            assert queued[0].reference == (0.5, -0.5, 1.0)
            assert bridge.stats.commands_accepted == 4 and bridge.stats.commands_refused == 7
            assert "reference" in seen and seen.count("hold") == 3  # the duplicate skipped the validator
            assert seen.count("reference") == 4  # ok1, far, low, far again (the malformed one never got there)
    run(main())


PHASES = (  # (name, start_s): what the broker does from that time on, in the loop below
    ("connected", 0.0), ("killed", 1.0), ("restarted", 2.5), ("hung", 3.5), ("resumed", 5.0))


async def control_loop_through_broker_trouble(bridge: MqttBridge, broker: Broker) -> dict[str, float]:
    """Call publish_state (and now and then publish_event) at 100 Hz while the broker is killed,
    restarted, hung (SIGSTOP) and resumed; return loop iterations per second in each phase."""
    actions = {"killed": broker.kill, "restarted": broker.restart, "hung": broker.suspend,
               "resumed": broker.resume}
    loop = asyncio.get_running_loop()
    counts = {name: 0 for name, _ in PHASES}
    t0 = loop.time()
    phase, k = 0, 0
    pending: list[asyncio.Future] = []
    end = PHASES[-1][1] + 1.0
    while (now := loop.time() - t0) < end:
        if phase + 1 < len(PHASES) and now >= PHASES[phase + 1][1]:
            phase += 1
            # in a thread, not awaited: the loop under test must not wait for the broker's restart
            done = pending[-1] if pending else None
            if done is not None:
                await done  # the previous action finished long ago (phases are >= 1 s apart)
            pending.append(asyncio.ensure_future(asyncio.to_thread(actions[PHASES[phase][0]])))
        bridge.publish_state(sample_state(k))
        if k % 50 == 0:
            bridge.publish_event("tick", k=k)
        counts[PHASES[phase][0]] += 1
        k += 1
        await asyncio.sleep(0.01)  # relative sleep: any blocking lowers the count
    await asyncio.gather(*pending)
    bounds = [start for _, start in PHASES] + [end]
    return {name: counts[name] / (bounds[i + 1] - bounds[i]) for i, (name, _) in enumerate(PHASES)}


@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(60)
def test_dead_or_hung_broker_never_slows_the_control_loop_and_bridge_reconnects():
    async def main():
        broker = Broker.start()
        try:
            bridge = MqttBridge(MqttConfig.from_url(broker.url, keepalive_s=1), "uav1", rate_hz=50.0,
                                reconnect_min_s=0.1, reconnect_max_s=0.4, publish_timeout_s=1.0)
            await bridge.start()
            assert await bridge.wait_connected(10)
            rates = await control_loop_through_broker_trouble(bridge, broker)
            base = rates["connected"]
            assert base > 30, rates  # ~90/s on an idle machine; the ratios below are what matter
            for name, rate in rates.items():
                assert rate >= 0.6 * base, f"loop slowed to {rate:.0f}/s while the broker was {name}: {rates}"
            assert bridge.stats.disconnects >= 1 and bridge.stats.connect_failures >= 1
            assert await bridge.wait_connected(10)
            async with Listener(broker.port, "tubeflight/uav1/#") as ear:
                def fresh():
                    return [m for m in ear.on("/state") if json.loads(m[1])["time"] == -0.01]
                deadline = time.monotonic() + 10
                while not fresh() and time.monotonic() < deadline:
                    bridge.publish_state(sample_state(-1))
                    await asyncio.sleep(0.02)
                assert fresh(), f"no fresh telemetry after the broker came back: {ear.messages[-5:]}"
                status = await ear.wait_for(lambda m: m[0].endswith("/status"))
                assert status[1:] == (b"online", True)  # republished on reconnect
            assert bridge.stats.connects >= 2
            await bridge.stop()
        finally:
            broker.stop()
    run(main())


@needs_broker
@pytest.mark.timeout(30)
def test_stop_is_bounded_when_the_broker_never_answers():
    async def main():
        import socket

        from conftest import free_port
        port = free_port(socket.SOCK_STREAM)  # nothing listens here
        bridge = MqttBridge(MqttConfig.from_url(f"mqtt://127.0.0.1:{port}"), "uav1",
                            reconnect_min_s=0.05, reconnect_max_s=0.2)
        await bridge.start()
        for k in range(50):
            bridge.publish_state(sample_state(k))
            await asyncio.sleep(0.01)
        assert not bridge.connected and bridge.stats.connect_failures >= 2
        assert "refused" in (bridge.stats.last_error or "").lower() or bridge.stats.last_error
        t0 = time.monotonic()
        await bridge.stop()
        assert time.monotonic() - t0 < 5.0
    run(main())


@pytest.mark.slow
@pytest.mark.skipif(mosquitto_path() is None, reason="TLS and password tests need mosquitto")
@pytest.mark.timeout(60)
def test_tls_with_password(tmp_path):
    pytest.importorskip("cryptography", reason="the test CA is made with the cryptography package")
    if not __import__("shutil").which("mosquitto_passwd"):
        pytest.skip("mosquitto_passwd not found (Debian's mosquitto package has it)")
    tls = make_test_tls(tmp_path / "pki")

    async def main():
        with Broker.start("mosquitto", tls=tls, passwords={"pilot": "hunter2"}) as broker:
            pwfile = tmp_path / "pw"
            pwfile.write_text("hunter2\n")
            good = MqttConfig.from_url(f"mqtts://pilot@127.0.0.1:{broker.port}/secure",
                                       ca_file=tls["cafile"], password_file=str(pwfile))
            async with MqttBridge(good, "uav9") as bridge:
                assert await bridge.wait_connected(10), bridge.stats.last_error
            wrong = MqttConfig.from_url(f"mqtts://pilot:nope@127.0.0.1:{broker.port}", ca_file=tls["cafile"])
            untrusted = MqttConfig.from_url(f"mqtts://pilot:hunter2@127.0.0.1:{broker.port}")  # system CAs
            plain = MqttConfig.from_url(f"mqtt://pilot:hunter2@127.0.0.1:{broker.port}")
            for cfg, why in [(wrong, "auth"), (untrusted, "certificate"), (plain, "")]:
                b = MqttBridge(cfg, "uav9", reconnect_min_s=0.1, reconnect_max_s=0.2)
                async with b:
                    assert not await b.wait_connected(1.0), why
                    for _ in range(100):  # a plain client on a TLS port waits out the CONNACK timeout
                        if b.stats.connect_failures:
                            break
                        await asyncio.sleep(0.05)
                    assert not b.connected and b.stats.connect_failures >= 1 and b.stats.last_error, why
                    if why == "certificate":
                        assert "certificate" in b.stats.last_error.lower()
    run(main())


@needs_broker
@pytest.mark.timeout(30)
def test_a_late_offline_on_our_status_is_corrected_while_connected():
    async def main():
        with Broker.start() as broker:
            async with MqttBridge(MqttConfig.from_url(broker.url), "uav1") as bridge:
                assert await bridge.wait_connected(10)
                async with Listener(broker.port, "tubeflight/uav1/status") as ear:
                    await ear.wait_for(lambda m: m[1] == b"online")
                    async with aiomqtt.Client("127.0.0.1", broker.port) as other:  # e.g. a stale will
                        await other.publish("tubeflight/uav1/status", "offline", qos=1, retain=True)
                    await ear.wait_for(lambda m: m[1] == b"offline")
                    n = next(i for i, m in enumerate(ear.messages) if m[1] == b"offline") + 1
                    for _ in range(200):
                        if any(m[1] == b"online" for m in ear.messages[n:]):
                            break
                        await asyncio.sleep(0.02)
                    assert any(m[1] == b"online" for m in ear.messages[n:]), ear.messages
            async with Listener(broker.port, "tubeflight/uav1/status") as late:
                assert (await late.wait_for(lambda m: True))[1:] == (b"offline", True)  # clean stop
    run(main())


def docstring_example() -> str:
    import textwrap

    import offboard.mqtt.bridge as module

    doc = module.__doc__
    start = doc.index("    import asyncio\n")
    end = doc.index("    asyncio.run(main())\n") + len("    asyncio.run(main())\n")
    return textwrap.dedent(doc[start:end])


@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(60)
def test_the_docstring_example_runs_and_takes_commands():
    code = docstring_example()
    assert 'URL = "mqtt://127.0.0.1:1883"' in code and "STEPS = 100" in code

    async def main():
        with Broker.start() as broker:
            script = code.replace('URL = "mqtt://127.0.0.1:1883"', f'URL = "{broker.url}"') \
                         .replace("STEPS = 100", "STEPS = 30")
            async with Listener(broker.port) as ear:
                proc = await asyncio.create_subprocess_exec(sys.executable, "-c", script, cwd=REPO)
                await ear.wait_for(lambda m: m[0].endswith("/status") and m[1] == b"online")
                async with aiomqtt.Client("127.0.0.1", broker.port) as gcs:
                    await gcs.publish("tubeflight/uav1/cmd/hold", '{"id": "h"}', qos=1)
                    await gcs.publish("tubeflight/uav1/cmd/reference", '{"id": "far", "reference": [9, 0, 1]}', qos=1)
                assert await asyncio.wait_for(proc.wait(), 30) == 0
                await ear.wait_for(lambda m: m[0].endswith("/status") and m[1] == b"offline")
            acks = {json.loads(p)["id"]: json.loads(p) for t, p, r in ear.on("/cmd/ack")}
            assert acks["h"]["accepted"] and not acks["far"]["accepted"]
            assert "outside the feasible set" in acks["far"]["reason"]
            applied = [json.loads(p) for t, p, r in ear.on("/events")]
            assert [(e["kind"], e["id"]) for e in applied] == [("command_applied", "h")]
            assert len(ear.on("/state")) >= 10
    run(main())


@needs_broker
@pytest.mark.timeout(60)
def test_a_flood_of_bad_commands_is_refused_and_a_good_one_still_gets_through():
    async def main():
        with Broker.start() as broker:
            async with MqttBridge(MqttConfig.from_url(broker.url), "uav1") as bridge:
                assert await bridge.wait_connected(10)
                async with Listener(broker.port, "tubeflight/uav1/cmd/ack") as ear:
                    async with aiomqtt.Client("127.0.0.1", broker.port) as attacker:
                        junk = [b"\xff" * 10, b"{", b"[1,2]", b'{"reference": "x"}', b"A" * 9000, b"null"]
                        for k in range(600):
                            await attacker.publish("tubeflight/uav1/cmd/reference", junk[k % len(junk)])
                        await attacker.publish("tubeflight/uav1/cmd/hold", '{"id": "after-flood"}', qos=1)
                    m = await ear.wait_for(lambda m: b"after-flood" in m[1], timeout_s=30)
                    assert json.loads(m[1])["accepted"] is True
                assert bridge.connected and bridge.stats.commands_refused >= 100
                assert bridge.commands.qsize() == 1 and bridge.commands.get_nowait().id == "after-flood"
    run(main())


@needs_broker
@pytest.mark.timeout(30)
def test_stop_returns_when_the_broker_hangs():
    async def main():
        with Broker.start() as broker:
            bridge = MqttBridge(MqttConfig.from_url(broker.url), "uav1", publish_timeout_s=5.0)
            await bridge.start()
            assert await bridge.wait_connected(10)
            broker.suspend()
            try:
                bridge.publish_event("last_words")
                t0 = time.monotonic()
                await bridge.stop(timeout_s=1.0)
                assert time.monotonic() - t0 < 4.0  # 1 s + 1 s for the cancel, generously
                assert not bridge.connected
            finally:
                broker.resume()
    run(main())
