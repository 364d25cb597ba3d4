"""sim: the bundled MAVLink 2 quadrotor simulator (`python -m sim`, sim/__main__.py); it never imports `offboard`,
and `offboard` never imports it: they meet only on the wire.

Packages by concern, each importing only those below it:
  sim.vehicle    the vehicle process: the event loop, its links, waits and report; the fleet of N vehicles
  sim.truth      the true state out: MQTT publisher, CSV log
  sim.wire       MAVLink: links and framing, signing, stream schedules, telemetry encoders, message handlers
  sim.autopilot  PX4 / ArduCopter behaviour: modes, arming, setpoints, control, commands, parameters, start-up
  sim.clock      sim time: the 1 ms grid, the paced clock, the lockstep gate
  sim.physics    the quadrotor: rigid body, rotors, attitude layer, disturbances, vehicle parameters
(sim.autopilot, sim.clock and sim.physics import nothing of each other; sim.truth reads the vehicle it is given.)
sim/checks.py holds the command line's argument checks.
"""
