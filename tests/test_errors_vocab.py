"""The project's error kinds share one root (TubeflightError), its closed vocabularies are StrEnums whose values
are the strings JSON summaries, CSV rows and logs always had, the agent's design/controller/mission protocols
fit the project's own classes, and bad input on the command line is one line and exit code 2."""

import json
import os
import subprocess
import sys

import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.errors import ConfigError, FlightRefused, TubeflightError  # noqa: E402
from offboard.vocab import COMMANDING_PHASES, MPC_PHASES, Autopilot, Outcome, Phase, SetpointMode, hold_mode  # noqa: E402


def error_kinds():
    from offboard.autopilots.base import NotReady
    from offboard.identify.excite import ExcitationFailed
    from offboard.link.connection import CommandRejected, LinkError
    from offboard.mqtt.bridge import CommandError

    return [ConfigError, FlightRefused, LinkError, CommandRejected, NotReady, CommandError, ExcitationFailed]


@pytest.mark.parametrize("kind", error_kinds(), ids=lambda k: k.__name__)
def test_every_error_kind_is_a_tubeflight_error(kind):
    assert issubclass(kind, TubeflightError), kind.__mro__


def test_the_value_errors_stay_value_errors():
    from offboard.mqtt.bridge import CommandError

    for kind in (ConfigError, FlightRefused, CommandError):
        assert issubclass(kind, ValueError)
    with pytest.raises(ValueError):  # a caller that catches ValueError still catches a bad AgentConfig
        from offboard.agent import AgentConfig

        AgentConfig(setpoint_rate_hz=5.0)


def test_the_old_names_still_import():
    import offboard
    from offboard.agent import FlightRefused as agent_refused

    assert agent_refused is FlightRefused is offboard.FlightRefused
    assert offboard.TubeflightError is TubeflightError and offboard.ConfigError is ConfigError


OLD_STRINGS = {
    Phase: ["connect", "startup", "arm", "takeoff", "offboard", "transit", "tube", "tube_done", "land", "landed",
            "stopped"],
    Outcome: ["completed", "stale_state", "left_offboard", "interrupted", "hold", "left_x", "refused", "not_ready",
              "log_failed", "error"],
    Autopilot: ["px4", "ardupilot", "other"],
    SetpointMode: ["silent", "hold"],
}


@pytest.mark.parametrize("enum", list(OLD_STRINGS), ids=lambda e: e.__name__)
def test_vocabulary_values_are_the_old_strings(enum):
    assert [m.value for m in enum] == OLD_STRINGS[enum]
    for m in enum:
        assert m == m.value and str(m) == m.value and f"{m}" == m.value and f"{m:>12}" == f"{m.value:>12}"
        assert json.dumps({"k": m}) == json.dumps({"k": m.value})
        assert enum(m.value) is m and hash(m) == hash(m.value)


def test_phase_groups_and_hold_mode():
    assert set(COMMANDING_PHASES) == {"offboard", "transit", "tube", "tube_done"}
    assert set(MPC_PHASES) == {"tube", "tube_done"} and "tube" in MPC_PHASES
    assert hold_mode("ardupilot") == "BRAKE" and hold_mode(Autopilot.PX4) == "HOLD" and hold_mode("") == "HOLD"


def test_flight_report_outcome_reads_as_before():
    from offboard.agent import FlightReport

    r = FlightReport()
    assert r.outcome == "error" and json.loads(json.dumps({"outcome": r.outcome})) == {"outcome": "error"}
    r.outcome = Outcome.COMPLETED
    assert r.outcome_line() == "completed"


def test_the_project_classes_fit_the_agent_protocols():
    from offboard import ModifiedTubeMPC, TubeDesign, TubeMPC
    from offboard.agent import TubeMission
    from offboard.agent.protocols import Controller, Design, Mission
    from offboard.identify.excite import ExcitationMission, Plan, _NoDesign

    design = TubeDesign.from_scenario(None)
    assert isinstance(design, Design) and isinstance(_NoDesign(design.scenario), Design)
    x0 = design.scenario.x0
    assert isinstance(TubeMPC(design, x0), Controller) and isinstance(ModifiedTubeMPC(design), Controller)
    assert isinstance(TubeMission(), Mission)
    plan = Plan(amplitude=[1.0, 1.0, 1.0], box_m=1.0, doublets=1, pulse_s=0.5, hold_s=1.0, altitude_m=2.0,
                ready_timeout_s=10.0, dt=0.1)
    assert isinstance(ExcitationMission(plan), Mission)
    assert not isinstance(object(), Design) and not isinstance(object(), Controller)


def run_cli(*argv):
    p = subprocess.run([sys.executable, "-m", "offboard", *argv], capture_output=True, text=True, timeout=60)
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    return p.returncode, lines, p.stderr


@pytest.mark.parametrize("argv, says", [
    (("no-such-command",), "invalid choice"),
    (("fly", "--connect", "udpin:127.0.0.1:0", "--rate", "5"), "--rate"),
    (("fly", "--connect", "udpin:127.0.0.1:0", "--hold", "0"), "--hold"),
    pytest.param(("design", "--scenario", "/nonexistent/scenario.toml"), "scenario",
                 marks=pytest.mark.slow),  # the design's imports: about 3 s
], ids=["unknown-command", "fly-rate", "fly-hold", "design-missing-scenario"])
def test_bad_input_is_one_line_and_exit_2(argv, says):
    code, lines, err = run_cli(*argv)
    assert code == 2, (code, err)
    assert "Traceback" not in err and says in err, err
    assert len(lines) == 1 or argv == ("no-such-command",), err  # argparse adds its usage line
