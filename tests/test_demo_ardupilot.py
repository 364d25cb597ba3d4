"""The demo flight against the ArduPilot flavour of the simulator (GUIDED, arm, NAV_TAKEOFF, acceleration
setpoints, LAND), lockstep over UDP loopback; the summary checked against the tlog."""

import asyncio

import pytest

from test_demo import check_summary_against_tlog


@pytest.mark.timeout(90)
@pytest.mark.parametrize("controller", ["tube", "modified"])
def test_ardupilot_lockstep_flight(tmp_path, controller):
    from offboard import TubeDesign
    from offboard.commands.demo import fly_demo
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    design = TubeDesign.from_scenario(None)
    s = asyncio.run(fly_demo(controller=controller, autopilot="ardupilot", seed=2, out=tmp_path, design=design,
                             plots=False))
    assert s["autopilot"] == "ardupilot"
    f = check_summary_against_tlog(s, design)
    modes = {c[2] for c in f["commands"] if c[0] == mavlink.MAV_CMD_DO_SET_MODE}
    assert {4.0, 9.0} <= modes  # GUIDED for the flight, LAND at the end
    assert any(c[0] == mavlink.MAV_CMD_NAV_TAKEOFF for c in f["commands"])
    assert f["heartbeats"][-1][1] & mavlink.MAV_MODE_FLAG_SAFETY_ARMED == 0  # landed and disarmed
