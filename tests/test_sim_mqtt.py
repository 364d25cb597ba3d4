"""`python -m sim --mqtt` (and `offboard demo --mqtt`): vehicle truth on a real broker process (mosquitto, or
amqtt where it is absent), the real simulator process, real MAVLink on 127.0.0.1."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from argparse import Namespace
from pathlib import Path

import pytest
from conftest import free_port
from mqtt_broker import Broker, default_kind, make_test_tls, mosquitto_path

mqtt = pytest.importorskip("paho.mqtt.client")

from sim.truth import mqtt as mqtt_truth  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
needs_broker = pytest.mark.skipif(default_kind() is None, reason="no broker: neither mosquitto nor amqtt")
TRUTH_FIELDS = {"time", "time_boot_ms", "wall_time", "frame", "position_ned", "velocity_ned", "acceleration_ned",
                "quaternion", "euler", "angular_velocity_body", "armed", "mode", "landed", "disturbance_accel_ned",
                "disturbance_force_ned", "mass_kg", "system_id", "autopilot"}
ENV = {**os.environ, "MAVLINK20": "1"}


# ----------------------------------------------------------------------------------------------- helpers
class Subscriber:
    """A paho subscriber in its own thread, recording (monotonic time, topic, payload, retain); it subscribes
    again after every reconnect (so it survives a broker restart)."""

    def __init__(self, port: int, topic: str, tls: dict | None = None, auth: tuple | None = None):
        self.messages: list[tuple[float, str, bytes, bool]] = []
        self._cond = threading.Condition()
        self._topic = topic
        self.subscribed = threading.Event()
        c = self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"test-sub-{id(self)}")
        if tls:
            c.tls_set(ca_certs=tls["cafile"])
        if auth:
            c.username_pw_set(*auth)
        c.reconnect_delay_set(0.2, 1)
        c.on_connect = lambda cl, *_: cl.subscribe(topic, qos=1)
        c.on_subscribe = lambda *_: self.subscribed.set()
        c.on_message = self._on_message
        c.connect_async("127.0.0.1", port, keepalive=5)
        c.loop_start()
        assert self.subscribed.wait(10), "test subscriber did not connect"

    def _on_message(self, _c, _u, m):
        with self._cond:
            self.messages.append((time.monotonic(), m.topic, bytes(m.payload), bool(m.retain)))
            self._cond.notify_all()

    def wait_for(self, pred, timeout_s: float = 15.0, start: int = 0):
        """The first recorded message from index `start` on that satisfies pred(topic, payload), or fail."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for i, (_, topic, payload, _retain) in enumerate(self.messages[start:], start):
                    if pred(topic, payload):
                        return i
                left = deadline - time.monotonic()
                assert left > 0, f"no matching message in {timeout_s} s; got {[m[1:3] for m in self.messages[-5:]]}"
                self._cond.wait(left)

    def payloads(self, suffix: str) -> list:
        with self._cond:
            return [m for m in self.messages if m[1].endswith(suffix)]

    def close(self):
        self.client.loop_stop()
        self.client.disconnect()


class MavlinkListener:
    """The vehicle's offboard link as a client hears it: records (monotonic, time_boot_ms, n, e, d) of every
    LOCAL_POSITION_NED arriving on a UDP port of 127.0.0.1."""

    def __init__(self):
        from pymavlink import mavutil

        self.port = free_port()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=255)
        self.lpn: list[tuple[float, int, float, float, float]] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop:
            m = self.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2)
            if m is not None:
                self.lpn.append((time.monotonic(), m.time_boot_ms, m.x, m.y, m.z))

    def latest_ms(self) -> int:
        return self.lpn[-1][1] if self.lpn else -1

    def wait_sim_ms(self, at_least_ms: int, timeout_s: float = 20.0) -> None:
        """Liveness: wait until the vehicle's clock has reached at_least_ms (fails only if it stalls)."""
        deadline = time.monotonic() + timeout_s
        while self.latest_ms() < at_least_ms:
            assert time.monotonic() < deadline, f"sim clock stalled at {self.latest_ms()} ms (< {at_least_ms})"
            time.sleep(0.02)

    def close(self):
        self._stop = True
        self._thread.join(2)
        self.conn.close()


def start_sim(*args, mavlink_port: int | None = None) -> subprocess.Popen:
    argv = [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{free_port()}",
            "--udp-remote", f"127.0.0.1:{mavlink_port or free_port()}",
            "--gcs-listen", "off", "--startup", "instant", *args]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV)
    assert proc.stdout is not None and proc.stderr is not None  # PIPE
    line = proc.stdout.readline()
    assert line.startswith("sim ready"), (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


def finish(proc: subprocess.Popen, timeout_s: float = 20.0) -> tuple[int, str]:
    _, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, err


def kill_quietly(proc):
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


def wall_pull_ned(p, point, normal, a_max, decay):
    """The simulator's wall pull (--wall-*), written out here independently: -n a_max exp(-d / decay)."""
    d = max(0.0, sum((pi - wi) * ni for pi, wi, ni in zip(p, point, normal, strict=True)))
    a = a_max * math.exp(-d / decay)
    return [-a * ni for ni in normal]


@pytest.fixture(scope="module")
def broker():
    if default_kind() is None:
        pytest.skip("no broker: neither mosquitto nor amqtt")
    b = Broker.start()
    yield b
    b.stop()


# ----------------------------------------------------------------------------------------------- options
def _ns(**kw):
    base = dict(mqtt=None, mqtt_vehicle="uav1", mqtt_rate=10.0, mqtt_ca=None, mqtt_cert=None, mqtt_key=None,
                mqtt_insecure=False, mqtt_password_file=None)
    return Namespace(**{**base, **kw})


def test_url_and_options_parse_like_the_agents(tmp_path):
    assert mqtt_truth.config_from_args(_ns()) is None
    c = mqtt_truth.config_from_args(_ns(mqtt="mqtt://pilot:p%40ss@broker.local:1884/fleet/a", mqtt_vehicle="v7",
                                        mqtt_rate=25))
    assert (c.host, c.port, c.prefix, c.username, c.password, c.tls) == (
        "broker.local", 1884, "fleet/a", "pilot", "p@ss", False)
    assert c.base == "fleet/a/v7" and c.rate_hz == 25 and "p@ss" not in c.url and "p@ss" not in repr(c)
    d = mqtt_truth.config_from_args(_ns(mqtt="mqtts://h"))
    assert (d.port, d.prefix, d.tls) == (8883, "tubeflight", True)
    pw = tmp_path / "pw"
    pw.write_text("secret\n")
    assert mqtt_truth.config_from_args(_ns(mqtt="mqtt://u@h", mqtt_password_file=str(pw))).password == "secret"
    # the agent's parser (offboard/mqtt/bridge.py) reads the same URLs the same way
    from offboard.mqtt.bridge import MqttConfig

    for url in ("mqtt://127.0.0.1:1883", "mqtt://u:p@h:9/a/b", "mqtts://h/x"):
        a, s = MqttConfig.from_url(url), mqtt_truth.parse_url(url)
        assert (a.host, a.port, a.prefix, a.username, a.password, a.tls) == (
            s["host"], s["port"], s["prefix"], s["username"], s["password"], s["tls"])


@pytest.mark.parametrize("kw, what", [
    (dict(mqtt="http://h:1"), "--mqtt: "), (dict(mqtt="mqtt://:1883"), "no host"),
    (dict(mqtt="mqtt://h:99999"), "port"), (dict(mqtt="mqtt://h/a/+"), "prefix"),
    (dict(mqtt="mqtt://h:1?x=1"), "query"), (dict(mqtt="mqtt://:p@h"), "needs a user name"),
    (dict(mqtt="mqtt://h", mqtt_rate=0.0), "--mqtt-rate"), (dict(mqtt="mqtt://h", mqtt_rate=math.nan), "--mqtt-rate"),
    (dict(mqtt="mqtt://h", mqtt_vehicle="a/b"), "--mqtt-vehicle"),
    (dict(mqtt="mqtt://h", mqtt_vehicle="#"), "--mqtt-vehicle"),
    (dict(mqtt="mqtt://h", mqtt_ca="/ca.pem"), "need TLS"),
    (dict(mqtt="mqtts://h", mqtt_ca="/nonexistent.pem"), "--mqtt-ca"),
    (dict(mqtt="mqtts://h", mqtt_key="/k.pem"), "--mqtt-key"),
    (dict(mqtt="mqtt://u:p@h", mqtt_password_file="/etc/hostname"), "only one"),
])
def test_bad_options_say_which_and_what(kw, what):
    with pytest.raises(ValueError, match=re.escape(what)):
        mqtt_truth.config_from_args(_ns(**kw))


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_cli_errors_are_one_line_exit_2_also_through_offboard_sim():
    for argv in ([sys.executable, "-m", "sim", "--mqtt", "tcp://127.0.0.1:1883"],
                 [sys.executable, "-m", "offboard", "sim", "--mqtt", "mqtt://127.0.0.1:1883", "--mqtt-rate", "-1"]):
        p = subprocess.run(argv, capture_output=True, text=True, timeout=20, cwd=ROOT, env=ENV)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("sim: error: --mqtt"), p.stderr
        assert "sim ready" not in p.stdout


@pytest.mark.slow
@pytest.mark.timeout(30)
def test_without_paho_mqtt_says_pip_install_and_exits_2(tmp_path):
    blocked = tmp_path / "nopaho" / "paho"
    blocked.mkdir(parents=True)
    (blocked / "__init__.py").write_text("raise ImportError('paho blocked by the test')\n")
    env = {**ENV, "PYTHONPATH": os.pathsep.join([str(tmp_path / "nopaho"), str(ROOT)])}
    p = subprocess.run([sys.executable, "-m", "sim", "--mqtt", "mqtt://127.0.0.1:1883"], capture_output=True,
                       text=True, timeout=20, cwd=ROOT, env=env)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert "pip install tubeflight[mqtt]" in lines[0] and lines[0].startswith("sim: error: --mqtt")
    # without --mqtt the simulator needs no MQTT client at all
    p = subprocess.run([sys.executable, "-m", "sim", "--duration", "0.2", "--speedup", "10", "--gcs-listen", "off",
                        "--udp-listen", f"127.0.0.1:{free_port()}", "--udp-remote", f"127.0.0.1:{free_port()}"],
                       capture_output=True, text=True, timeout=20, cwd=ROOT, env=env)
    assert p.returncode == 0 and "stopped at t=0.200" in p.stderr, p.stderr


# ----------------------------------------------------------------------------------------------- truth
@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(40)
def test_truth_content_rate_status_and_mavlink_agreement(broker):
    sub = Subscriber(broker.port, "tf/test/#")
    mav = MavlinkListener()
    wall = dict(point=(0.0, -0.8, 0.0), normal=(0.0, 1.0, 0.0), a_max=0.25, decay=0.3)
    r_max, rate, speedup = 0.1, 20.0, 4.0
    proc = start_sim("--mqtt", broker.url + "/tf/test", "--mqtt-vehicle", "simA", "--mqtt-rate", f"{rate:g}",
                     "--speedup", f"{speedup:g}", "--duration", "6", "--start-ned", "0,-0.5,-1.5",
                     "--wall-point=0,-0.8,0", "--wall-normal=0,1,0", "--wall-accel", "0.25", "--wall-decay", "0.3",
                     "--random-accel", f"{r_max:g}", "--random-hold", "0.02", "--seed", "3",
                     mavlink_port=mav.port)
    try:
        rc, err = finish(proc)
    finally:
        kill_quietly(proc)
        mav.close()
    assert rc == 0, err
    time.sleep(0.3)  # the last QoS-0 messages are in flight on loopback
    status = [(m[2], m[3]) for m in sub.payloads("/sim_status")]
    assert status[0] == (b"online", False) and status[-1] == (b"offline", False), status
    truth = [json.loads(m[2]) for m in sub.payloads("/truth")]
    assert all(m[1] == "tf/test/simA/truth" for m in sub.payloads("/truth"))
    published = int(re.search(r"mqtt truth: (\d+) published", err).group(1))
    loop_wall = float(re.search(r"loop wall ([0-9.]+) s", err).group(1))
    assert len(truth) == published >= 5, (len(truth), err)
    assert published <= rate * loop_wall + 2  # the rate is a ceiling per wall second
    times = [m["time"] for m in truth]
    assert all(b > a for a, b in zip(times, times[1:], strict=False)) and times[-1] <= 6.0
    for m in truth:
        assert set(m) == TRUTH_FIELDS
        assert m["time_boot_ms"] == int(round(m["time"] * 1e6)) // 1000 and m["frame"] == "NED"
        assert m["armed"] is True and m["mode"] == "HOLD" and m["landed"] is False and m["autopilot"] == "px4"
        assert m["system_id"] == 1 and m["mass_kg"] > 0
        assert abs(math.sqrt(sum(q * q for q in m["quaternion"])) - 1.0) < 1e-9
        p = m["position_ned"]
        assert abs(p[0]) < 0.3 and abs(p[1] + 0.5) < 0.3 and abs(p[2] + 1.5) < 0.3  # holding near the start
        # a_ext = wall pull (the model) + a random part bounded by r on each axis (+ no drag here)
        pull = wall_pull_ned(p, wall["point"], wall["normal"], wall["a_max"], wall["decay"])
        a = m["disturbance_accel_ned"]
        assert all(abs(ai - wi) <= r_max + 1e-3 for ai, wi in zip(a, pull, strict=True)), (a, pull)
        assert all(abs(f - m["mass_kg"] * ai) < 1e-9 for f, ai in zip(m["disturbance_force_ned"], a, strict=True))
    assert any(abs(m["disturbance_accel_ned"][0]) > 1e-4 for m in truth)  # the random part is there (north)
    assert sum(m["disturbance_accel_ned"][1] for m in truth) / len(truth) < -0.01  # pulled toward the wall
    # the truth is the state the MAVLink stream reports at (nearly) the same sim time
    for m in truth:
        near = min(mav.lpn, key=lambda r: abs(r[1] - m["time_boot_ms"]))
        assert abs(near[1] - m["time_boot_ms"]) <= 20
        assert all(abs(a - b) < 0.02 for a, b in zip(near[2:], m["position_ned"], strict=True)), (near, m)
    sub.close()
    # the status is retained: a dashboard that connects later reads "offline" at once
    late = Subscriber(broker.port, "tf/test/simA/sim_status")
    late.wait_for(lambda t, p: p == b"offline", 5)
    assert late.messages[0][3] is True
    late.close()


@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(40)
def test_last_will_says_offline_when_the_sim_is_killed(broker):
    sub = Subscriber(broker.port, "tubeflight/lw/#")
    proc = start_sim("--mqtt", broker.url, "--mqtt-vehicle", "lw", "--speedup", "2")
    try:
        i = sub.wait_for(lambda t, p: t == "tubeflight/lw/sim_status" and p == b"online")
        sub.wait_for(lambda t, p: t == "tubeflight/lw/truth", start=i)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=10)
        sub.wait_for(lambda t, p: t == "tubeflight/lw/sim_status" and p == b"offline", 15, start=i)
    finally:
        kill_quietly(proc)
        sub.close()
    late = Subscriber(broker.port, "tubeflight/lw/sim_status")
    late.wait_for(lambda t, p: p == b"offline", 5)
    assert late.messages[0][3] is True  # the will was retained
    late.close()


@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(60)
def test_hung_then_dead_broker_never_stalls_the_sim_and_it_reconnects():
    b = Broker.start()
    sub = mav = proc = None
    try:
        sub = Subscriber(b.port, "tubeflight/nb/#")
        mav = MavlinkListener()
        proc = start_sim("--mqtt", b.url, "--mqtt-vehicle", "nb", "--mqtt-rate", "200", "--speedup", "2",
                         "--start-ned", "0,0,-1", mavlink_port=mav.port)
        sub.wait_for(lambda t, p: t.endswith("/truth"))
        b.suspend()  # hung: the TCP connection stays open, nothing is read or answered
        mav.wait_sim_ms(mav.latest_ms() + 3000)  # 3 s of sim time pass while the broker is hung
        b.kill()  # dead
        mav.wait_sim_ms(mav.latest_ms() + 3000)
        sub.close()
        b.restart()  # same port, empty broker: the sim reconnects by itself and says online again
        sub = Subscriber(b.port, "tubeflight/nb/#")
        i = sub.wait_for(lambda t, p: t.endswith("/sim_status") and p == b"online", 20)
        sub.wait_for(lambda t, p: t.endswith("/truth") and json.loads(p)["time"] > 6.0, 10, start=i)
        proc.send_signal(signal.SIGINT)
        rc, err = finish(proc)
    finally:
        if proc is not None:
            kill_quietly(proc)
        for x in (sub, mav):
            if x is not None:
                x.close()
        b.stop()
    assert rc == 0, err
    s = re.search(r"mqtt truth: (\d+) published, (\d+) dropped, (\d+) connects, (\d+) disconnects", err)
    assert s, err
    published, dropped, connects, disconnects = map(int, s.groups())
    assert connects >= 2 and disconnects >= 1 and dropped >= 1 and published >= 2, err
    assert float(re.search(r"stopped at t=([0-9.]+) s", err).group(1)) > 6.0  # its clock ran on throughout


@pytest.mark.slow
@pytest.mark.skipif(mosquitto_path() is None, reason="TLS and passwords need mosquitto")
@pytest.mark.timeout(40)
def test_truth_over_tls_with_a_password_file(tmp_path):
    tls = make_test_tls(tmp_path / "pki")
    pw = tmp_path / "pw"
    pw.write_text("hunter2\n")
    with Broker.start("mosquitto", tls=tls, passwords={"pilot": "hunter2"}) as b:
        sub = Subscriber(b.port, "tubeflight/tls/#", tls=tls, auth=("pilot", "hunter2"))
        proc = start_sim("--mqtt", f"mqtts://pilot@127.0.0.1:{b.port}", "--mqtt-password-file", str(pw),
                         "--mqtt-ca", tls["cafile"], "--mqtt-vehicle", "tls", "--speedup", "4", "--duration", "2")
        try:
            rc, err = finish(proc)
        finally:
            kill_quietly(proc)
        time.sleep(0.2)
        sub.close()
    assert rc == 0 and "hunter2" not in err, err
    assert len(sub.payloads("/truth")) >= 2 and sub.payloads("/sim_status")[-1][2] == b"offline", err


# ----------------------------------------------------------------------------------------------- demo
@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(90)
def test_demo_mqtt_publishes_agent_state_and_sim_truth_side_by_side(broker, tmp_path):
    sub = Subscriber(broker.port, "demo/#")
    p = subprocess.run([sys.executable, "-m", "offboard", "demo", "--mqtt", broker.url + "/demo", "--mqtt-vehicle",
                        "d1", "--mqtt-rate", "50", "--speedup", "2", "--json", "--no-plots", "--duration", "2", "--out",
                        str(tmp_path / "out")], capture_output=True, text=True, timeout=80, cwd=ROOT, env=ENV)
    time.sleep(0.3)
    sub.close()
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["outcome"] == "completed"
    topics = {m[1] for m in sub.messages}
    assert {"demo/d1/state", "demo/d1/status", "demo/d1/events", "demo/d1/truth", "demo/d1/sim_status"} <= topics
    for suffix in ("/status", "/sim_status"):
        seq = [m[2] for m in sub.payloads(suffix) if m[1] == "demo/d1" + suffix]
        assert seq[0] == b"online" and seq[-1] == b"offline", (suffix, seq)
    states = [json.loads(m[2]) for m in sub.payloads("/state")]
    truth = [json.loads(m[2]) for m in sub.payloads("/truth")]
    assert len(states) >= 3 and len(truth) >= 3
    assert any(t["mode"] == "OFFBOARD" for t in truth) and any(t["armed"] for t in truth)
    # the estimate the agent flies on and the simulator's truth agree at the same vehicle time (truth
    # interpolated linearly between the two messages around the state's time)
    compared = 0
    for s in states:
        before = [t for t in truth if t["time"] <= s["time"]]
        after = [t for t in truth if t["time"] >= s["time"]]
        if not (before and after) or after[0]["time"] - before[-1]["time"] > 0.2:
            continue
        t0, t1 = before[-1], after[0]
        w = 0.0 if t1["time"] == t0["time"] else (s["time"] - t0["time"]) / (t1["time"] - t0["time"])
        p_true = [a + w * (b - a) for a, b in zip(t0["position_ned"], t1["position_ned"], strict=True)]
        assert all(abs(a - b) < 0.05 for a, b in zip(s["position_ned"], p_true, strict=True)), (s, t0, t1)
        compared += 1
    assert compared >= 3, ([s["time"] for s in states], [t["time"] for t in truth])


@pytest.mark.slow
@needs_broker
@pytest.mark.timeout(40)
def test_broker_that_appears_later_is_found_and_a_stale_offline_is_corrected():
    import socket

    port = free_port(socket.SOCK_STREAM)
    mav = MavlinkListener()
    proc = start_sim("--mqtt", f"mqtt://127.0.0.1:{port}", "--mqtt-vehicle", "late", "--speedup", "2",
                     mavlink_port=mav.port)
    b = sub = None
    try:
        mav.wait_sim_ms(2000)  # flying with no broker at all
        b = Broker.start(port=port)
        sub = Subscriber(b.port, "tubeflight/late/#")
        i = sub.wait_for(lambda t, p: t.endswith("/sim_status") and p == b"online", 20)
        sub.wait_for(lambda t, p: t.endswith("/truth"), 10, start=i)
        # an old connection's last will arriving late must not leave the dashboard reading "offline"
        sub.client.publish("tubeflight/late/sim_status", "offline", qos=1, retain=True).wait_for_publish(5)
        j = sub.wait_for(lambda t, p: t.endswith("/sim_status") and p == b"offline", 10, start=i + 1)
        sub.wait_for(lambda t, p: t.endswith("/sim_status") and p == b"online", 10, start=j + 1)
        proc.send_signal(signal.SIGINT)
        rc, err = finish(proc)
    finally:
        kill_quietly(proc)
        mav.close()
        if sub is not None:
            sub.close()
        if b is not None:
            b.stop()
    assert rc == 0 and "cannot reach" in err and "1 connects" in err, err
