"""One explicit flight sequence per autopilot: start-up and readiness, take-off, entering offboard control
(PX4 OFFBOARD / ArduPilot GUIDED), landing and release. Each is a small object that drives the agent's
link and setpoint stream through a narrow context (listed in offboard.autopilots.base), so that it can be tested on
its own against a real vehicle process.

    base.py       AutopilotSequence (what every autopilot shares), Deadline, NotReady, the estimate's flags
    px4.py        Px4Sequence: a live position stream, OFFBOARD, arming retried while EKF2 settles
    ardupilot.py  ArduPilotSequence: GUIDED, arm, NAV_TAKEOFF with no setpoints during the climb

May import: offboard.link, offboard.vocab. Imported by: offboard.agent (``sequence_for``), offboard.identify.
"""

from offboard.autopilots.ardupilot import ArduPilotSequence
from offboard.autopilots.base import AutopilotSequence, Deadline, NotReady
from offboard.autopilots.px4 import Px4Sequence
from offboard.vocab import Autopilot

__all__ = ["ArduPilotSequence", "AutopilotSequence", "Deadline", "NotReady", "Px4Sequence", "sequence_for"]


def sequence_for(autopilot: str, ctx) -> AutopilotSequence:
    """The sequence for the vehicle's flavour (from its HEARTBEAT): ArduPilot's, else PX4's."""
    return ArduPilotSequence(ctx) if autopilot == Autopilot.ARDUPILOT else Px4Sequence(ctx)
