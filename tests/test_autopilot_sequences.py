"""The autopilot sequences (offboard/autopilots) step by step against the real simulator process, with its
start-up realism on (estimator warm-up, arming refused with the autopilot's own results and texts, ArduPilot
waiting for its TCP client, GUIDED take-off ended by any setpoint): the agent's reader/control/streamer
tasks run, the test calls the steps one at a time and checks what the vehicle did."""

from __future__ import annotations

import asyncio
import contextlib
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.agent import Agent, AgentConfig  # noqa: E402
from offboard.autopilots import NotReady  # noqa: E402
from offboard.autopilots.base import Deadline  # noqa: E402
from offboard.link.connection import Link  # noqa: E402
from offboard.logs import TlogWriter, read_tlog  # noqa: E402
from offboard.processes.simulator import SimProcess  # noqa: E402

TAKEOFF_D = -2.5  # NED down of the take-off height (2.5 m above the ground at d = 0)


@pytest.fixture(scope="module")
def design():
    from offboard import TubeDesign

    return TubeDesign.from_scenario(None)


@contextlib.asynccontextmanager
async def session(design, tmp_path, autopilot, extra=(), start_ned=(0.0, 0.0, 0.0), **cfg):
    sim = SimProcess(autopilot=autopilot, transport="tcp" if autopilot == "ardupilot" else "udp", extra=extra,
                     start_ned=start_ned, period_s=design.dt)
    await sim.start()
    tlog = TlogWriter(tmp_path / f"{autopilot}.tlog")
    link = Link(sim.url, tlog=tlog)
    awaited = []
    try:
        await link.open()
        agent = Agent(link, design, AgentConfig(**cfg))

        async def watch():  # what the live status line says is awaited, as it changes
            while True:
                if agent.awaiting and (not awaited or awaited[-1] != agent.awaiting):
                    awaited.append(agent.awaiting)
                await asyncio.sleep(0.005)

        w = asyncio.create_task(watch())
        try:
            async with agent.tasks_running():
                agent.awaited = awaited
                yield agent
        finally:
            w.cancel()
            await asyncio.gather(w, return_exceptions=True)
    finally:
        await link.close()
        tlog.close()
        await sim.stop()


def _ours(tlog_path, types):
    return [m for m in read_tlog(tlog_path) if m.get_srcSystem() == 255 and m.get_type() in types]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_px4_waits_for_the_estimator_retries_arming_and_flies_the_steps(design, tmp_path):
    async def main():
        async with session(design, tmp_path, "px4") as agent:
            seq, deadline = await agent.start_up()
            v = agent.link.vehicle
            assert seq.name == "PX4" and v.estimator_flags is not None
            assert v.estimator_flags & mavlink.ESTIMATOR_POS_HORIZ_ABS  # it waited for EKF2's horizontal solution
            assert any("ESTIMATOR_STATUS flags" in a for a in agent.awaited), agent.awaited
            ready_ms = v.vehicle_ms
            await seq.prepare_arming(deadline)
            tries = await seq.arm(deadline)
            assert v.armed and tries > 1  # refused while PX4's health checks still fail, then accepted
            assert "arming: Arming denied: Resolve system health failures first" in agent.report.refusals
            assert any("refused" in a and "Arming denied: Resolve system health failures first" in a
                       for a in agent.awaited)
            assert v.vehicle_ms - ready_ms < 5000  # retried about once a vehicle second, not given up
            await seq.take_off(2.5, TAKEOFF_D)
            assert abs(agent.state.pos[2] - TAKEOFF_D) < 0.2
            await seq.enter_offboard()
            assert agent.link.in_mode("OFFBOARD") and agent.sp_mode == "hold"
            await agent.vehicle_sleep(2.0)
            assert abs(agent.state.pos[2] - TAKEOFF_D) < 0.2  # PX4's position control holds the point
            await seq.land()
            assert await agent.wait_until(lambda: not v.armed, 30.0, 30.0)
            await seq.release()
            return agent.link.vehicle.mode

    assert asyncio.run(main()) == "LAND"


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_vehicle_sleep_ends_at_the_state_that_reaches_its_vehicle_time(design, tmp_path):
    """Lockstep: a vehicle sleep ends at the first state estimate stamped at or after its vehicle time, and the
    caller then reads that very state. Neither a stream message mid-period (the caller would read the state
    before it) nor the wall clock (a loaded machine runs lockstep slower than real time) ends it: so a seeded
    run's steps (identify's doublets start after such a sleep) fall on the same boundaries whatever the load."""
    async def main():
        async with session(design, tmp_path, "px4") as agent:
            await agent.start_up()
            states = []  # every state's stamp, as the reader takes it
            orig = agent.reader.on_state

            def spy(tb, *a):
                states.append(tb)
                return orig(tb, *a)
            agent.reader.on_state = spy
            ends = []
            for s in (0.3, 0.25, 1.0, 0.05, 0.42) * 4:
                t0 = agent.state.time_boot_ms
                await agent.vehicle_sleep(s)
                ends.append((t0, s, agent.state.time_boot_ms))
            return ends, states

    ends, states = asyncio.run(main())
    for t0, s, t1 in ends:
        target = t0 + round(s * 1000)
        first = min(tb for tb in states if tb >= target)
        assert t1 == first, (t0, s, t1, first)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ardupilot_takes_off_without_a_single_setpoint_then_holds_in_guided(design, tmp_path):
    async def main():
        async with session(design, tmp_path, "ardupilot") as agent:
            seq, deadline = await agent.start_up()
            v = agent.link.vehicle
            assert seq.name == "ArduPilot" and agent.sp_mode == "silent"
            assert any("LOCAL_POSITION_NED" in a for a in agent.awaited), agent.awaited  # none before the EKF origin
            await seq.prepare_arming(deadline)
            assert agent.link.in_mode("GUIDED")
            await seq.arm(deadline)
            before = agent.streamer.positions_sent, len(agent.report.sent)
            await seq.take_off(2.5, TAKEOFF_D)
            assert (agent.streamer.positions_sent, len(agent.report.sent)) == before == (0, 0)
            assert abs(agent.state.pos[2] - TAKEOFF_D) < 0.2
            await seq.enter_offboard()
            await agent.vehicle_sleep(2.0)
            assert agent.streamer.positions_sent > 0 and abs(agent.state.pos[2] - TAKEOFF_D) < 0.2
            await seq.land()
            assert await agent.wait_until(lambda: not v.armed, 30.0, 30.0)
            await seq.release()

    asyncio.run(main())
    sent = _ours(tmp_path / "ardupilot.tlog", ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"))
    takeoff = next(i for i, m in enumerate(sent) if m.get_type() == "COMMAND_LONG"
                   and m.command == mavlink.MAV_CMD_NAV_TAKEOFF)
    first_sp = next(i for i, m in enumerate(sent) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    assert first_sp > takeoff  # not one setpoint before or during the climb
    assert sent[first_sp].type_mask == 0x0DF8  # then a position setpoint for ArduPilot's own position control


@pytest.mark.slow
@pytest.mark.timeout(150)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_second_flight_after_landing_switches_to_a_mode_that_can_arm(design, tmp_path, autopilot):
    async def main():
        async with session(design, tmp_path, autopilot) as agent:
            seq, deadline = await agent.start_up()
            v = agent.link.vehicle
            await seq.prepare_arming(deadline)
            await seq.arm(deadline)
            await seq.take_off(1.5, -1.5)
            await seq.enter_offboard()
            await seq.land()
            assert await agent.wait_until(lambda: not v.armed, 30.0, 30.0)
            assert agent.link.in_mode("LAND")  # where the first flight left it: no arming in LAND
            # the second flight
            assert not agent.is_airborne()
            deadline = Deadline(agent, 20.0)
            await seq.prepare_arming(deadline)
            assert not agent.link.in_mode("LAND")
            tries = await seq.arm(deadline)
            await seq.take_off(1.5, -1.5)
            return tries, float(agent.state.pos[2])

    tries, d = asyncio.run(main())
    assert tries == 1 and abs(d + 1.5) < 0.2


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_airborne_vehicle_is_picked_up_without_arming_or_take_off(design, tmp_path, autopilot):
    async def main():
        async with session(design, tmp_path, autopilot, start_ned=(0.0, 0.0, -3.0)) as agent:
            seq, deadline = await agent.start_up()
            await agent.wait_until(lambda: agent.link.vehicle.landed_state != 0, 2.0, 5.0)
            assert agent.is_airborne()
            await seq.pick_up()
            await agent.vehicle_sleep(2.0)
            return agent.link.vehicle.is_offboard(), float(agent.state.pos[2])

    offboard, d = asyncio.run(main())
    assert offboard and abs(d + 3.0) < 0.3
    cmds = [m.command for m in _ours(tmp_path / f"{autopilot}.tlog", ("COMMAND_LONG",))]
    assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM not in cmds and mavlink.MAV_CMD_NAV_TAKEOFF not in cmds


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_estimate_never_valid_ends_with_the_autopilots_own_state(design, tmp_path):
    async def main():
        async with session(design, tmp_path, "px4", extra=("--estimator-warmup", "3000"), ready_timeout_s=4.0) as agent:
            with pytest.raises(NotReady) as exc:
                await agent.start_up()
            return str(exc.value)

    text = asyncio.run(main())
    assert "no valid local position estimate from PX4 within 4 s" in text and "ESTIMATOR_STATUS flags" in text
    assert "\n" not in text


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_arming_refused_until_the_deadline_names_ardupilots_reason(design, tmp_path):
    async def main():
        async with session(design, tmp_path, "ardupilot") as agent:
            await agent.link.wait_heartbeat(10)
            from offboard.autopilots import sequence_for

            seq = sequence_for("ardupilot", agent)
            agent.stream_silent()
            with pytest.raises(NotReady) as exc:
                await seq.arm(Deadline(agent, 3.0))  # in STABILIZE before its pre-arm checks pass (~6 s)
            return str(exc.value), seq.arming_tries, agent.link.vehicle.vehicle_ms

    text, tries, vms = asyncio.run(main())
    assert text.startswith("arming: ArduPilot still refuses after") and "its reason: \"Arm: " in text, text
    assert 2 <= tries <= 5 and vms < 6_000  # paced in vehicle time, about once a second


class _GiveUpAfterArming:
    """A mission that arms and then gives up on the ground, as a flight whose take-off ACKs were all lost does."""

    def step(self, agent, state, time_boot_ms):
        return agent.safe_accel((0.0, 0.0, 0.0)), None

    async def fly(self, agent):
        from offboard.link.transport import LinkError

        seq, deadline = await agent.start_up()
        agent.ground_d = float(agent.state.pos[2])
        await seq.prepare_arming(deadline)
        await seq.arm(deadline)
        assert agent.link.vehicle.armed
        raise LinkError("MAV_CMD_NAV_TAKEOFF: no COMMAND_ACK from the vehicle after 5 tries")


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_flight_that_gives_up_after_arming_disarms_and_confirms_it(design, tmp_path, autopilot):
    """Nothing left armed on the ground because of us: the safe stop disarms, confirmed by the heartbeat."""
    async def main():
        sim = SimProcess(autopilot=autopilot, transport="tcp" if autopilot == "ardupilot" else "udp",
                         period_s=design.dt, startup="instant")
        await sim.start()
        link = Link(sim.url)
        try:
            await link.open()
            agent = Agent(link, design, AgentConfig(), mission=_GiveUpAfterArming())
            report = await agent.run()
            return report, link.vehicle.armed
        finally:
            await link.close()
            await sim.stop()

    report, armed = asyncio.run(main())
    events = [t for _, t in report.events]
    assert report.outcome == "error" and "no COMMAND_ACK" in report.message
    assert not armed and any("disarmed on the ground (confirmed by the vehicle's heartbeat)" in e for e in events), \
        events


@pytest.mark.slow
def test_the_streams_quieted_for_the_flight_come_back_at_their_default_rates(tmp_path):
    """quiet_streams stops ATTITUDE & co. on the agent's link; at the end of the flight they are asked back at
    the vehicle's default rate (a GCS behind the same MAVLink instance, e.g. mavlink-router, relies on them),
    and the vehicle sends them again: its own telemetry in the tlog says so."""
    from offboard.flights.demo import fly_demo
    from offboard.logs import read_tlog

    said = []
    s = asyncio.run(fly_demo(out=tmp_path / "demo", plots=False, log=said.append))
    assert any("back at their default rates: ATTITUDE_QUATERNION, ATTITUDE" in line for line in said), said
    assert s["outcome"] == "completed"
    off, back, attitude = [], [], []
    for m in read_tlog(tmp_path / "demo" / "flight.tlog", ["COMMAND_LONG", "ATTITUDE"]):
        if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL \
                and int(m.param1) == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            (off if m.param2 < 0 else back if m.param2 == 0 else []).append(m._timestamp)
        elif m.get_type() == "ATTITUDE" and m.get_srcSystem() == 1:
            attitude.append(m._timestamp)
    assert off and back and back[0] > off[-1]  # stopped for the flight, asked back after it
    assert any(t > back[0] for t in attitude), "the vehicle did not send ATTITUDE again after the restore"
