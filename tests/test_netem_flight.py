"""Flights through the netem fault-injection proxy (offboard/netem/proxy.py) over 127.0.0.1.

    sim (python -m sim) --udp-remote--> [UdpProxy listen] ==impaired==> agent (udpin) ; replies go back the
    same way (the proxy is a NAT: the agent answers the proxy's upstream socket, the proxy the sim's port).

- 10% loss and 20 ± 10 ms delay in each direction, REAL TIME (so the delay acts on the loop as it would on a
  radio link): both controllers finish the paper's flight with no state or input violation in the vehicle's
  telemetry. The paper's W is kept: the loss and delay do outgrow it (TubeMPC leaves its tube for a few per
  cent of the steps), but it cannot be enlarged enough with the paper's U and K (see the test).
- duplicated and reordered datagrams (both directions): the agent never acts on an older state than one it
  already used: the time_boot_ms it answers (tlog: its SET_POSITION_TARGET_LOCAL_NED, in send order; CSV:
  its steps) only increases.
- a partition longer than the offboard-loss time (COM_OF_LOSS_T 1 s; the agent's stale timeout 1 s): the
  vehicle goes to Hold, the agent reports and stays out (no OFFBOARD request after the partition, the
  vehicle is still in Hold when the agent has exited).
"""

import asyncio
import os
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from conftest import free_port  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

PX4_HOLD = (4 << 16) | (3 << 24)


@pytest.fixture(scope="module")
def design():
    from offboard import TubeDesign

    return TubeDesign.from_scenario(None)


class Gcs:
    """The simulator's GCS link on a plain UDP socket, decoded by pymavlink: the vehicle's mode as it says it."""

    def __init__(self):
        self.port = free_port()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.port))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.modes = []  # (wall, custom_mode, armed)
        self.texts = []
        self._task = None

    async def _run(self):
        loop = asyncio.get_running_loop()
        while True:
            data = await loop.sock_recv(self.sock, 65535)
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    self.modes.append((loop.time(), m.custom_mode, bool(m.base_mode & 128)))
                elif m.get_type() == "STATUSTEXT":
                    self.texts.append((loop.time(), m.text))

    def start(self):
        self._task = asyncio.create_task(self._run())

    async def stop(self):
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)
        self.sock.close()


async def fly_through_proxy(tmp_path, design, controller, *, forward, reverse, seed=0, lockstep=False,
                            hold_s=10.0, during_tube=None, agent_overrides=None, startup="instant", settle_s=1.5):
    """One flight of the agent against the simulator with every datagram through a UdpProxy.
    forward: sim -> agent impairment; reverse: agent -> sim. Returns (report, proxy, gcs, tlog, csv).
    The vehicle is ready at t = 0 (startup "instant"): these flights are about the link, not the estimator's
    warm-up (35 s of real time with the realistic start-up)."""
    from offboard.agent import Agent, AgentConfig
    from offboard.flights.demo import sim_disturbance_args
    from offboard.frames import ReferenceFrame
    from offboard.link.connection import Link
    from offboard.logs import StepLog, TlogWriter
    from offboard.netem.proxy import UdpProxy
    from offboard.processes.simulator import SimProcess

    agent_port, proxy_port = free_port(), free_port()
    proxy = UdpProxy(("127.0.0.1", proxy_port), ("127.0.0.1", agent_port), forward=forward, reverse=reverse,
                     seed=seed)
    await proxy.start()
    gcs = Gcs()
    gcs.start()
    cfg = AgentConfig(controller=controller, hold_s=hold_s, **(agent_overrides or {}))
    from offboard.agent import default_reference_ned  # the origin the agent will use (cfg has none)

    frame = ReferenceFrame(default_reference_ned(design.scenario.x0, cfg.altitude_m))
    sim = SimProcess(agent_port=proxy_port, lockstep=lockstep, speedup=None if lockstep else 1.0, seed=seed,
                     period_s=design.dt, extra=sim_disturbance_args(design.scenario, frame),
                     gcs_remote_port=gcs.port, startup=startup)
    tlog_path, csv_path = tmp_path / f"{controller}.tlog", tmp_path / f"{controller}.csv"
    tlog = TlogWriter(tlog_path)
    await sim.start()
    link = Link(f"udpin:127.0.0.1:{agent_port}", tlog=tlog)
    try:
        await link.open()
        agent = Agent(link, design, cfg, steplog=StepLog(csv_path))
        if during_tube is not None:
            orig = agent.tube.start

            def start_tube(x_rel, tb):
                orig(x_rel, tb)
                during_tube(proxy, agent)
            agent.tube.start = start_tube
        report = await agent.run()
        await asyncio.sleep(settle_s)  # the vehicle's mode after the agent is done
    finally:
        await link.close()
        tlog.close()
        await sim.stop()
        await proxy.stop()
        await gcs.stop()
    return report, proxy, gcs, tlog_path, csv_path


def violations(report, design):
    from offboard.agent import default_reference_ned
    from offboard.flights.summary import count_violations, state_input_boxes_ned
    from offboard.frames import ReferenceFrame

    frame = ReferenceFrame(report.reference_ned or default_reference_ned(design.scenario.x0, 2.0))
    X_ned, U_ned = state_input_boxes_ned(design.scenario, frame)
    return count_violations(report, X_ned, U_ned)


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.timeout(120)
def test_lossy_delayed_link_both_controllers_no_violation(tmp_path, design):
    from offboard.netem.proxy import Impairment

    imp = Impairment(loss=0.10, delay_s=0.020, jitter_s=0.010)

    async def main():
        return await asyncio.gather(*(
            fly_through_proxy(tmp_path, design, c, forward=imp, reverse=imp, seed=k + 1)
            for k, c in enumerate(("tube", "modified"))))

    from offboard.logs import read_steps
    from offboard.montecarlo.stats import z_gauge

    for (report, proxy, _, _, csv), controller in zip(asyncio.run(main()), ("tube", "modified"), strict=True):
        assert report.outcome == "completed", (controller, report.message)
        st = read_steps(csv)
        win = (st["time_boot_ms"] >= report.tube_start_ms) & (st["time_boot_ms"] < report.tube_end_ms)
        g = z_gauge(design, st["x"][win] - st["x_bar"][win])
        print(f"\nnetem 10% loss, 20±10 ms, real time, {controller}: {report.steps} MPC steps, in tube "
              f"{100 * np.mean(report.in_tube):.1f}%, max Z gauge {g.max():.3f}, statuses {dict(report.statuses)}")
        # the lost and late datagrams act as a disturbance beyond W (a lost state skips a period: u is held
        # 0.2 s): TubeMPC's error may leave Z for a few steps (the constraints still hold, checked below).
        # W cannot be enlarged to cover it with the paper's U and K (tracking_accel_max_mps2 = 0.4 already
        # gives KZ ⊄ U), so the paper's W is kept. ModifiedTubeMPC re-centres x̄_0 on x every step.
        assert np.mean(report.in_tube) >= 0.85, controller
        if controller == "modified":
            assert g.max() <= 1 + 1e-3  # (the CSV keeps 6 significant digits)
        c = proxy.counters
        # the proxy really impaired the flight: about 10% lost each way, all delayed
        for d in ("forward", "reverse"):
            assert c[d].received > 300
            assert 0.06 < c[d].dropped_loss / c[d].received < 0.14, (d, c[d])
        v = violations(report, design)
        assert v["state_samples"] >= 350 and v["input_samples"] >= 50
        assert (v["state"], v["input"]) == (0, 0), (controller, v)
        assert 10_000 <= report.tube_end_ms - report.tube_start_ms <= 10_300  # a lost boundary state shifts it
        assert report.steps >= 60  # some boundary states were lost on the way: those periods are skipped


def answered_times(tlog_path):
    """time_boot_ms of the agent's SET_POSITION_TARGET_LOCAL_NED in the order they were sent (tlog)."""
    from offboard.logs import read_tlog

    return [m.time_boot_ms for m in read_tlog(tlog_path, ["SET_POSITION_TARGET_LOCAL_NED"])
            if m.get_srcSystem() == 255]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_duplicated_reordered_datagrams_never_make_the_agent_go_back_in_time(tmp_path, design):
    from offboard.logs import read_steps
    from offboard.netem.proxy import Impairment

    imp = Impairment(duplicate=0.5, reorder=0.4, reorder_delay_s=0.035, delay_s=0.005, jitter_s=0.005)
    report, proxy, _, tlog, csv = asyncio.run(fly_through_proxy(
        tmp_path, design, "modified", forward=imp, reverse=imp, lockstep=True, hold_s=5.0, seed=3))
    assert report.outcome == "completed", report.message
    c = proxy.counters["forward"]
    assert c.duplicated > 200 and c.reordered > 200
    assert report.counters["stale_drops"] > 100  # the agent saw the old and the doubled states ...
    t = np.array(answered_times(tlog))  # new answers and their re-sends (the re-send count follows wall time)
    assert np.all(np.diff(t) >= 0), t[np.nonzero(np.diff(t) < 0)[0][:5]]  # re-sends repeat, never go back
    new = t[np.concatenate([[True], np.diff(t) > 0])]
    assert len(new) >= 150 and np.all(np.diff(new) > 0)
    steps = read_steps(csv)["time_boot_ms"]
    assert np.all(np.diff(steps) > 0)  # ... and used each state at most once, in order
    # a 5 s hold at 10 Hz has ~51 period boundaries; a boundary state that a reordered older one overtook
    # is dropped as stale, so a few periods are skipped (49 of 51 in one CI run), never most of them
    assert steps[-1] - steps[0] >= 4_500 and len(steps) >= 0.8 * (steps[-1] - steps[0]) / 100, steps
    assert set(steps) <= set(new.tolist())  # every step answered a state it then sent
    v = violations(report, design)
    assert (v["state"], v["input"]) == (0, 0), v


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_partition_longer_than_offboard_loss_puts_vehicle_in_hold_agent_stays_out(tmp_path, design):
    from offboard.netem.proxy import Impairment

    loop_times = {}

    def partition(proxy, agent):
        t = proxy.elapsed_s() + 0.5  # 0.5 s into the tube phase, for 3 s (> COM_OF_LOSS_T 1 s, stale 1 s)
        for d in ("forward", "reverse"):
            proxy.impairments[d] = Impairment(partitions=((t, t + 3.0),))
        loop_times["start"] = proxy.started_at + t
        loop_times["end"] = proxy.started_at + t + 3.0
        loop_times["unix_start"] = time.time() + 0.5
        loop_times["unix_end"] = time.time() + 3.5

    report, proxy, gcs, tlog, _ = asyncio.run(fly_through_proxy(
        tmp_path, design, "tube", forward=None, reverse=None, hold_s=10.0, during_tube=partition))
    assert proxy.counters["forward"].dropped_partition > 50 and proxy.counters["reverse"].dropped_partition > 5
    # the agent reported (stale state during the partition, or the vehicle having left offboard) and stopped
    assert report.outcome in ("stale_state", "left_offboard"), (report.outcome, report.message)
    assert report.message
    # the vehicle went to Hold on its own (offboard loss) during the partition and stayed there
    during = [m for (t, m, _) in gcs.modes if loop_times["start"] + 1.2 < t < loop_times["end"]]
    after = [m for (t, m, _) in gcs.modes if t > loop_times["end"] + 0.5]
    assert during and all(m == PX4_HOLD for m in during), [hex(m) for m in during]
    assert after and all(m == PX4_HOLD for m in after), [hex(m) for m in after]
    assert any("offboard" in txt.lower() or "failsafe" in txt.lower() for _, txt in gcs.texts), gcs.texts
    # the agent never asked for OFFBOARD again: every OFFBOARD request in its tlog precedes the partition;
    # after the heal it commands nothing: its setpoints are zero acceleration (it answers the states with zero,
    # as in every non-commanding phase, so that a lockstep vehicle would still advance)
    from offboard.logs import read_tlog

    msgs = [m for m in read_tlog(tlog, ["COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"]) if m.get_srcSystem() == 255]
    offboard_requests = [m for m in msgs if m.get_type() == "COMMAND_LONG"
                         and m.command == mavlink.MAV_CMD_DO_SET_MODE and int(m.param2) == 6]
    assert offboard_requests and all(m._timestamp < loop_times["unix_start"] for m in offboard_requests)
    after_heal = [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                  and m._timestamp > loop_times["unix_end"]]
    assert all((m.afx, m.afy, m.afz) == (0.0, 0.0, 0.0) for m in after_heal)
    hold_requests = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE
                     and (int(m.param2), int(m.param3)) == (4, 3)]
    assert hold_requests  # the agent's own safe action: Hold


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.timeout(280)
def test_at_half_loss_each_way_a_flight_either_flies_or_ends_disarmed_and_says_which(tmp_path, design):
    """50 % of the datagrams lost each way, ACKs included: a flight that gives up after arming (every ACK of a
    command lost) must not leave the vehicle armed and idle on the ground. The vehicle's own HEARTBEAT, heard on
    its GCS link (not through the proxy), is the judge after the agent is done."""
    from pymavlink import mavutil

    from offboard.netem.proxy import Impairment

    imp = Impairment(loss=0.5)

    async def main():
        return await asyncio.gather(*(
            fly_through_proxy(tmp_path / f"s{seed}", design, "tube", forward=imp, reverse=imp, seed=seed, hold_s=3.0,
                              settle_s=4.0)  # a landing the autopilot finishes: its auto-disarm 2 s after
            for seed in (21, 22, 23)))

    for seed in (21, 22, 23):
        (tmp_path / f"s{seed}").mkdir()
    for (report, _, gcs, _, _), seed in zip(asyncio.run(main()), (21, 22, 23), strict=True):
        _, mode, armed = gcs.modes[-1]
        own = ((mode >> 16) & 0xFF) == mavutil.PX4_CUSTOM_MAIN_MODE_AUTO  # PX4's own Hold, Land, take-off
        events = " | ".join(t for _, t in report.events)
        if report.outcome == "completed":
            assert not armed, (seed, events)  # landed and disarmed by the autopilot
            continue
        # gave up: never armed, disarmed on the ground (and said so), or in the air under the autopilot's own
        # Hold or Land: never armed on the ground because of us
        assert not armed or own, (seed, report.outcome, report.message, mode, events)
        print(f"\nseed {seed}: {report.outcome}: {report.message}; armed at the end: {armed}")
