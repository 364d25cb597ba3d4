"""The fault-injection proxy carrying real MAVLink between the simulator and a pymavlink peer (127.0.0.1)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from conftest import free_port  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from offboard.netem.proxy import Impairment, ProxyThread, UdpProxy  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_sim_mavlink_through_a_lossy_delayed_proxy_both_ways():
    peer_port, sim_port = free_port(), free_port()
    lossy = Impairment(loss=0.1, delay_s=0.02, jitter_s=0.01)
    proxy = UdpProxy(("127.0.0.1", 0), ("127.0.0.1", peer_port), forward=lossy, reverse=lossy, seed=2)
    with ProxyThread(proxy):
        listen = proxy.listen_address
        peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{peer_port}", source_system=255,
                                          source_component=190)
        sim = subprocess.Popen(
            [sys.executable, "-m", "sim", "--udp-listen", f"127.0.0.1:{sim_port}",
             "--udp-remote", f"127.0.0.1:{listen[1]}", "--gcs-listen", "off", "--duration", "6",
             "--startup", "instant", "--quiet"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            assert sim.stdout.readline().startswith("sim ready")
            hb = peer.wait_heartbeat(timeout=10)
            assert hb is not None and peer.target_system == 1  # the vehicle, seen through the proxy
            acks = 0
            for _ in range(5):  # requests and answers cross the proxy both ways; some may be lost
                peer.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                           mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
                if peer.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0) is not None:
                    acks += 1
            assert acks >= 2, acks
            t0, n = time.monotonic(), 0
            while time.monotonic() - t0 < 1.0:
                if peer.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2) is not None:
                    n += 1
            assert 20 <= n <= 60, n  # 50 Hz stream less ~10 % loss
        finally:
            sim.terminate()
            sim.wait(10)
            sim.stdout.close()
            peer.close()
    fwd, rev = proxy.counters["forward"], proxy.counters["reverse"]
    assert fwd.received > 100 and 0.04 <= fwd.dropped_loss / fwd.received <= 0.2
    assert rev.received >= 5 and rev.sent + rev.dropped_loss + rev.cancelled == rev.received
