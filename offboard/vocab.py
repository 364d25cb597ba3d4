"""The closed vocabularies of a flight, as ``StrEnum``: each member *is* its string (``Phase.TUBE == "tube"``,
``json.dumps`` and f-strings give the bare value), so JSON summaries, CSV rows and log lines read as before.

  Phase      what the agent is doing (the live status line, steps.csv's phase column, latency per phase)
  SetpointMode  what the agent answers outside the transit and the tube (silence or a position hold)
  Outcome    how a flight ended (FlightReport.outcome, summary.json "outcome")
  Autopilot  the vehicle's flavour from its HEARTBEAT (Vehicle.autopilot)
"""

from __future__ import annotations

from enum import StrEnum


class Phase(StrEnum):
    CONNECT = "connect"        # awaiting the autopilot's heartbeat
    STARTUP = "startup"        # streams, a valid local position estimate
    ARM = "arm"                # arming, retried while the autopilot refuses
    TAKEOFF = "takeoff"        # the autopilot's own take-off
    OFFBOARD = "offboard"      # in OFFBOARD (PX4) / GUIDED (ArduPilot), position hold
    TRANSIT = "transit"        # the speed-limited carrot toward the start point
    TUBE = "tube"              # the tube MPC in command (the tube window)
    TUBE_DONE = "tube_done"    # past the last reference's hold: the MPC still holds it until the landing
    LAND = "land"              # the autopilot's own landing
    LANDED = "landed"
    STOPPED = "stopped"        # after an abort's safe stop


# the phases in which the agent commands the vehicle (leaving offboard control then is an abort)
COMMANDING_PHASES = frozenset((Phase.OFFBOARD, Phase.TRANSIT, Phase.TUBE, Phase.TUBE_DONE))
# the phases in which the MPC answers each boundary
MPC_PHASES = frozenset((Phase.TUBE, Phase.TUBE_DONE))


class SetpointMode(StrEnum):
    """What the control task answers outside the transit and the tube phases (Agent.sp_mode)."""

    SILENT = "silent"          # nothing at all (lockstep boundaries answered by TIMESYNC replies alone)
    HOLD = "hold"              # a position setpoint for the autopilot's own position control


class Outcome(StrEnum):
    COMPLETED = "completed"            # flown and landed (or held, without --no-land)
    STALE_STATE = "stale_state"        # no fresh state estimate within stale_timeout_s, or the vehicle hung up
    LEFT_OFFBOARD = "left_offboard"    # the pilot or a failsafe took the vehicle out of offboard control
    INTERRUPTED = "interrupted"        # Ctrl-C / SIGTERM
    HOLD = "hold"                      # a Hold asked at run time (MQTT)
    LEFT_X = "left_x"                  # the estimate left X by more than abort_outside_x (fly --abort-outside-x)
    REFUSED = "refused"                # refused before arming (FlightRefused)
    NOT_READY = "not_ready"            # the autopilot did not become ready or kept refusing (NotReady)
    LOG_FAILED = "log_failed"          # a log failed with --require-log
    ERROR = "error"                    # anything else (the message says what)


class Autopilot(StrEnum):
    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    OTHER = "other"                    # a HEARTBEAT with any other MAV_AUTOPILOT


def hold_mode(autopilot: str) -> str:
    """The mode the safe stop commands: BRAKE on ArduPilot, else HOLD (also for a vehicle not yet identified)."""
    return "BRAKE" if autopilot == Autopilot.ARDUPILOT else "HOLD"
