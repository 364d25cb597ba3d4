"""One explicit flight sequence per autopilot: start-up and readiness, take-off, entering offboard control
(PX4 OFFBOARD / ArduPilot GUIDED), landing and release. Each is a small object that drives the agent's
link and setpoint stream through a narrow context (listed in offboard.autopilots.base), so that it can be tested on
its own against a real vehicle process.
"""

from offboard.autopilots.base import AutopilotSequence, NotReady, sequence_for

__all__ = ["AutopilotSequence", "NotReady", "sequence_for"]
