"""The MAVLink 2 link to one vehicle: connection strings, transports, the codec, commands, signing, statistics.

Its job: frames in and out of one vehicle, and what they say of it (``Link``, ``link.vehicle``, ``link.stats``).
It knows nothing of the tube or the flight.

May import: offboard.errors, offboard.processes.children (who holds a busy port), pymavlink.
Imported by: offboard.agent, offboard.autopilots, offboard.identify (the excitation flight), offboard.commands.
"""

from offboard.link.connection import CommandRejected, Link, LinkError, LinkStats, VehicleStatus, parse_url

__all__ = ["CommandRejected", "Link", "LinkError", "LinkStats", "VehicleStatus", "parse_url"]
