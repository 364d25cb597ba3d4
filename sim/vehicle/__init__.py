"""sim.vehicle: the vehicle process: `Vehicle` (vehicle.py) flies a Quadrotor with an Autopilot, spoken to over its
links and paced by its clock, in one event loop; `Fleet` (fleet.py) serves N of them from one process.

The Vehicle owns its parts and delegates to them: radio.py (the links, sockets and signing guard), lockstep_hold.py
(the holds at lockstep boundaries), paced_wait.py (the paced clock's waits, ArduPilot's boot), report.py (the
counters and exit lines); config.py is what it is asked to run (`SimConfig`), process.py what the process does
around its loop (heap freeze, stop signals).

Imports: sim.physics, sim.autopilot, sim.clock, sim.wire (and sim.truth for types only). Imported by: sim.__main__.
"""
