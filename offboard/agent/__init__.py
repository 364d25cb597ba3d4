"""The offboard agent: flies a tube MPC (or any Mission) over one MAVLink link, from boot to landing.

Its job: the asyncio tasks of one flight (reader, control, streamer, supervisor, mission), each an object that
owns its state, and the flight's record (FlightReport). ``Agent`` wires them; ``offboard.agent.agent`` says how.

May import: offboard.errors, offboard.vocab, offboard.frames, offboard.link, offboard.autopilots, and
offboard.control (the controllers, loaded when the tube phase needs them). Nothing above it (no commands, no
MQTT, no Monte Carlo).
Imported by: offboard.commands (fly, demo), offboard.identify (the excitation flight), offboard.mqtt (the
bridge's run-time commands), offboard.montecarlo (the flight report), and users' own missions.

The public API: Agent, AgentConfig, FlightReport, Record, Mission, TubeMission, State, SetpointStreamer,
FlightRefused, default_reference_ned, outcome_line, COMMANDING_PHASES.
"""

from offboard.agent.agent import Agent
from offboard.agent.config import AgentConfig, default_reference_ned
from offboard.agent.mission import TubeMission
from offboard.agent.protocols import Controller, Design, Mission
from offboard.agent.reader import State
from offboard.agent.report import FlightReport, Record, outcome_line
from offboard.agent.streamer import SetpointStreamer
from offboard.errors import FlightRefused
from offboard.vocab import COMMANDING_PHASES

__all__ = ["COMMANDING_PHASES", "Agent", "AgentConfig", "Controller", "Design", "FlightRefused", "FlightReport",
           "Mission", "Record", "SetpointStreamer", "State", "TubeMission", "default_reference_ned", "outcome_line"]
