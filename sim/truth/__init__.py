"""sim.truth: the vehicle's true state for whoever checks a flight against it: published on MQTT (mqtt.py,
--mqtt) and logged as CSV at 50 Hz of vehicle time (csv_log.py, --truth-log; `offboard identify` pairs it).

Both read the vehicle they are given at each event (sim.vehicle.vehicle.Vehicle) without importing it.
Imports: the standard library and paho-mqtt (imported when used). Imported by: sim.__main__ (and sim.vehicle, for
types only).
"""
