"""sim.autopilot: PX4's (or ArduCopter's) behaviour as it shows over MAVLink, with no I/O: flight modes and their
numbers, arming, the setpoint intake, the position/velocity control, commands and mode requests, the parameter
table, the estimator's start-up and the published estimate's noise.

Modules: autopilot.py (`Autopilot`, the mode machine owning one object per job: status_texts.py, battery.py,
arming.py, setpoints.py, control.py; commands.py its answers to requests), modes.py and numbers.py (the MAVLink
vocabulary), counters.py, param_table.py (`ParamTable`), startup.py (`Startup`), estimate_noise.py.

Imports: numpy and pymavlink (its dialect and mode tables) only, nothing else of sim (the Quadrotor it flies is
given to it). Imported by: sim.wire, sim.vehicle and sim.__main__.
"""
