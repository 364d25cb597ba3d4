"""The MAVLink link against the real simulator process (loopback): heartbeat and flavour detection,
SET_MESSAGE_INTERVAL, COMMAND_ACK handling, every frame in the tlog, UDP and TCP; and the agent's
newest-state-only rule through a real duplicating/reordering UDP proxy (offboard.netem.proxy)."""

import asyncio

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.errors import ConfigError
from offboard.link.connection import CommandRejected, Link, parse_url
from offboard.logs import TlogWriter, read_tlog
from offboard.processes.simulator import SimProcess
from offboard.processes.simulator import free_udp_port as _free_udp_port


def test_parse_url_forms_and_errors():
    assert parse_url("udpin:0.0.0.0:14540") == ("udpin", "0.0.0.0", 14540)
    assert parse_url("udp:127.0.0.1:14550") == ("udpin", "127.0.0.1", 14550)
    assert parse_url("udpout:127.0.0.1:14580") == ("udpout", "127.0.0.1", 14580)
    assert parse_url("tcp:127.0.0.1:5760") == ("tcp", "127.0.0.1", 5760)
    assert parse_url("/dev/ttyACM0,921600") == ("serial", "/dev/ttyACM0", 921600)
    assert parse_url("serial:/dev/ttyUSB0:57600") == ("serial", "/dev/ttyUSB0", 57600)
    for bad in ("14540", "http://x:1", "udpin:127.0.0.1:notaport", "udpin::14540", "/dev/tty,fast"):
        with pytest.raises(ConfigError):
            parse_url(bad)


async def _lpn_times(link, n, drain=False):
    while drain and link.recv_nowait() is not None:  # what was queued before the change
        pass
    out = []
    while len(out) < n:
        m = await asyncio.wait_for(link.recv(), 5)
        if m.get_type() == "LOCAL_POSITION_NED":
            out.append(m.time_boot_ms)
    return out


@pytest.mark.slow
@pytest.mark.timeout(40)
def test_link_px4_udp_heartbeat_intervals_acks_and_tlog(tmp_path):
    async def main():
        sim = SimProcess(speedup=4.0)
        await sim.start()
        tlog = TlogWriter(tmp_path / "l.tlog")
        link = Link(sim.url, tlog=tlog)
        try:
            await link.open()
            v = await link.wait_heartbeat(5)
            assert (v.autopilot, v.system, v.component, v.armed) == ("px4", 1, 1, False)
            assert await link.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
            t = (await _lpn_times(link, 8, drain=True))[2:]
            assert set(np.diff(t)) == {100}  # 10 Hz of vehicle time
            assert await link.set_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
            t = (await _lpn_times(link, 8, drain=True))[2:]
            assert set(np.diff(t)) == {20}
            with pytest.raises(CommandRejected, match="NAV_TAKEOFF.*DENIED"):
                await link.takeoff(2.0, 488.0)  # disarmed: the vehicle denies it, no retries hide that
            await link.set_mode("HOLD")
            sent = link.counters["sent"]
        finally:
            await link.close()
            tlog.close()
            await sim.stop()
        return sent, dict(link.counters)

    sent, counters = asyncio.run(main())
    frames = list(read_tlog(tmp_path / "l.tlog"))
    ours = [m for m in frames if m.get_srcSystem() == 255]
    theirs = [m for m in frames if m.get_srcSystem() == 1]
    assert len(ours) == sent  # every frame sent is in the tlog
    assert len(theirs) == counters["received"] + counters.get("before_heartbeat", 0) + counters.get("other_system", 0)
    types = {m.get_type() for m in ours}
    assert {"HEARTBEAT", "COMMAND_LONG"} <= types
    acks = [m for m in theirs if m.get_type() == "COMMAND_ACK"]
    assert any(a.command == mavlink.MAV_CMD_NAV_TAKEOFF and a.result == mavlink.MAV_RESULT_DENIED for a in acks)


@pytest.mark.slow
@pytest.mark.timeout(40)
def test_link_ardupilot_tcp_detects_flavour_and_switches_guided(tmp_path):
    async def main():
        sim = SimProcess(autopilot="ardupilot", speedup=4.0, transport="tcp", startup="instant")
        await sim.start()
        link = Link(sim.url)
        try:
            await link.open()
            v = await link.wait_heartbeat(5)
            assert v.autopilot == "ardupilot" and v.system == 1
            await link.set_mode("GUIDED")
            for _ in range(200):
                m = await asyncio.wait_for(link.recv(), 5)
                if m.get_type() == "HEARTBEAT" and link.vehicle.mode == "GUIDED":
                    break
            assert link.vehicle.mode == "GUIDED" and link.vehicle.is_offboard()
            await link.arm(True)
            for _ in range(200):
                m = await asyncio.wait_for(link.recv(), 5)
                if m.get_type() == "HEARTBEAT" and link.vehicle.armed:
                    break
            assert link.vehicle.armed
        finally:
            await link.close()
            await sim.stop()

    asyncio.run(main())


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_agent_keeps_only_newest_state_through_duplicating_reordering_proxy(tmp_path):
    """The simulator's datagrams pass a real UDP proxy that duplicates, reorders and corrupts them, and a
    stranger sends junk and another system's frames to the agent's port: the agent drops every duplicate or
    older LOCAL_POSITION_NED and every bad frame (counted), keeps answering the vehicle, and flies."""
    from offboard import TubeDesign
    from offboard.agent import Agent, AgentConfig
    from offboard.netem.proxy import Impairment, UdpProxy

    async def main():
        agent_port, proxy_port = _free_udp_port(), _free_udp_port()
        proxy = UdpProxy(("127.0.0.1", proxy_port), ("127.0.0.1", agent_port),
                         forward=Impairment(duplicate=0.3, reorder=0.3, reorder_delay_s=0.015, corrupt=0.05),
                         seed=7)
        await proxy.start()
        sim = SimProcess(agent_port=proxy_port, speedup=2.0, startup="instant")
        await sim.start()
        link = Link(f"udpin:127.0.0.1:{agent_port}", target_system=1)  # the stranger's heartbeat may come first

        async def stranger():
            import socket

            mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
            hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav)
            lpn = mavlink.MAVLink_local_position_ned_message(10**8, 50.0, 50.0, 50.0, 9.0, 9.0, 9.0).pack(mav)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                while True:
                    for junk in (b"\xfd\x09garbage" * 3, hb, lpn):
                        s.sendto(junk, ("127.0.0.1", agent_port))
                    await asyncio.sleep(0.05)

        junk = asyncio.create_task(stranger())
        try:
            await link.open()
            agent = Agent(link, TubeDesign.from_scenario(None), AgentConfig(hold_s=2.0))
            rep = await agent.run()
        finally:
            junk.cancel()
            await link.close()
            await sim.stop()
            await proxy.stop()
        return rep

    rep = asyncio.run(main())
    assert rep.outcome == "completed", rep.message
    assert rep.counters["stale_drops"] > 20  # duplicates and overtaken states were dropped ...
    # ... and so were junk and strangers (dropped by address once the vehicle is known, else by system id)
    assert rep.counters["bad_data"] > 0 and rep.counters["other_system"] + rep.counters["other_address"] > 20
    assert max(r[0] for r in rep.lpn) < 10**8  # the stranger's state was never used
    t = np.array([r[0] for r in rep.lpn])
    assert np.all(np.diff(t) > 0)  # ... and the state the agent used only ever moved forward in time
    assert rep.steps >= 20 and 2000 <= rep.tube_end_ms - rep.tube_start_ms < 2100  # a boundary state may be lost
