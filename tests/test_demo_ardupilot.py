"""The demo flight against the ArduPilot flavour of the simulator (GUIDED, arm, NAV_TAKEOFF, acceleration
setpoints, LAND), lockstep over UDP loopback; the summary checked against the tlog."""

import asyncio

import pytest
from helpers import check_summary_against_tlog


@pytest.mark.slow
@pytest.mark.timeout(90)
@pytest.mark.parametrize("controller", ["tube", "modified"])
def test_ardupilot_lockstep_flight(tmp_path, controller):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from offboard import TubeDesign
    from offboard.flights.demo import fly_demo

    design = TubeDesign.from_scenario(None)
    s = asyncio.run(fly_demo(controller=controller, autopilot="ardupilot", seed=2, out=tmp_path, design=design,
                             plots=False, sim_extra=("--startup", "instant")))  # not about the start-up
    assert s["autopilot"] == "ardupilot"
    f = check_summary_against_tlog(s, design)
    modes = {c[2] for c in f["commands"] if c[0] == mavlink.MAV_CMD_DO_SET_MODE}
    assert {4.0, 9.0} <= modes  # GUIDED for the flight, LAND at the end
    assert any(c[0] == mavlink.MAV_CMD_NAV_TAKEOFF for c in f["commands"])
    assert f["heartbeats"][-1][1] & mavlink.MAV_MODE_FLAG_SAFETY_ARMED == 0  # landed and disarmed


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_ardupilot_interrupt_brakes(tmp_path):
    """Ctrl-C (agent.interrupt) on ArduPilot: zero acceleration, then BRAKE (custom mode 17), acknowledged."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from offboard import TubeDesign
    from offboard.flights.demo import fly_demo
    from offboard.logs import read_tlog

    held = {}

    def on_sim(sim, agent):
        held["agent"] = agent

    def log(text):
        if text.startswith("tube phase:"):
            asyncio.get_running_loop().call_later(0.05, held["agent"].interrupt)

    s = asyncio.run(fly_demo(autopilot="ardupilot", out=tmp_path, design=TubeDesign.from_scenario(None),
                             plots=False, on_sim=on_sim, log=log, sim_extra=("--startup", "instant")))
    assert s["outcome"] == "interrupted" and "BRAKE" in s["message"]
    msgs = list(read_tlog(s["tlog"]))
    brake = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_DO_SET_MODE
             and m.param2 == 17]
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_DO_SET_MODE]
    assert brake and acks[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.custom_mode == 17 for m in msgs)
