"""Flights as the commands and the Monte Carlo fly them: the demo flight against the bundled simulator process,
the flight's summary (what it says of the tube, the link and the constraints, and how it is printed), and the
MQTT commands applied to a flying agent.

May import: offboard.agent, offboard.link, offboard.logs, offboard.plots, offboard.processes, offboard.netem,
offboard.control, offboard.frames (never sim: the simulator is a child process met on the wire).
Imported by: offboard.commands (demo, fly), offboard.montecarlo (the udp loop), tests and benchmarks.
"""
