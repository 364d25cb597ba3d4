"""`offboard fly --mqtt`: telemetry and events out, validated commands in (reference, land), against a real
broker process, the real simulator and the real agent process (all on 127.0.0.1)."""

import asyncio
import json
import sys
from pathlib import Path

import pytest

aiomqtt = pytest.importorskip("aiomqtt")

from mqtt_broker import Broker, default_kind  # noqa: E402
from test_demo import tlog_facts  # noqa: E402

from offboard.processes.simulator import SimProcess  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(default_kind() is None, reason="no MQTT broker available")
@pytest.mark.timeout(90)
def test_fly_over_mqtt_reference_change_refusal_and_land(tmp_path):
    broker = Broker.start()

    async def main():
        sim = SimProcess()
        await sim.start()
        agent = None
        try:
            async with aiomqtt.Client("127.0.0.1", broker.port, identifier="test-gcs") as c:
                await c.subscribe("tubeflight/uav1/#")
                agent = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "offboard", "fly", "--connect", sim.url, "--quiet", "--hold", "60",
                    "--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv"), "--mqtt", broker.url,
                    stderr=asyncio.subprocess.PIPE, cwd=ROOT)
                acks, states, sent = {}, [], set()
                async with asyncio.timeout(60):
                    async for msg in c.messages:
                        topic = str(msg.topic)
                        if topic.endswith("/state"):
                            states.append(json.loads(msg.payload))
                            s = states[-1]
                            if s["phase"] == "tube" and "r1" not in sent:
                                sent.add("r1")
                                await c.publish("tubeflight/uav1/cmd/reference",
                                                json.dumps({"id": "bad", "reference": [0.0, -0.6, 0.0]}), qos=1)
                                await c.publish("tubeflight/uav1/cmd/reference",
                                                json.dumps({"id": "r1", "reference": [0.0, 0.3, 0.2]}), qos=1)
                            if s["reference"] == [0.0, 0.3, 0.2] and abs(s["x"][2]) < 0.05 and "l1" not in sent:
                                sent.add("l1")
                                await c.publish("tubeflight/uav1/cmd/land", json.dumps({"id": "l1"}), qos=1)
                        elif topic.endswith("/cmd/ack"):
                            a = json.loads(msg.payload)
                            acks[a["id"]] = a
                        elif topic.endswith("/status") and msg.payload == b"offline":
                            break
            _, err = await asyncio.wait_for(agent.communicate(), 30)
            return agent.returncode, err.decode(), acks, states
        finally:
            if agent is not None and agent.returncode is None:
                agent.kill()
                await agent.wait()
            await sim.stop()

    try:
        rc, err, acks, states = asyncio.run(main())
    finally:
        broker.stop()
    assert rc == 0 and "flight completed" in err, err
    assert acks["bad"]["accepted"] is False and "outside" in acks["bad"]["reason"]
    assert acks["r1"]["accepted"] is True and acks["l1"]["accepted"] is True
    assert {"time", "x", "x_bar", "u", "u_bar", "tube_distance", "mode", "armed", "solve_time_s"} <= set(states[-1])
    f = tlog_facts(tmp_path / "f.tlog", 0, 10**9, {"lower": [-1e9] * 6, "upper": [1e9] * 6},
                   {"lower": [-1] * 3, "upper": [1] * 3}, [0, 0, 0])
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    assert any(c[0] == mavlink.MAV_CMD_NAV_LAND for c in f["commands"])  # landed on command, long before 60 s
