"""sim.wire: what the vehicle says and hears over MAVLink 2: the UDP/TCP links and their framing (mavlink_io.py),
port trouble said clearly (ports.py), signing (signing.py), the per-link stream schedules (streams.py), one encoder
per message sent (telemetry.py) and one handler per message and command received (dispatch.py).

telemetry.py and dispatch.py work on the vehicle they are given (sim.vehicle.vehicle.Vehicle), without importing it.

Imports: sim.autopilot (modes, numbers), sim.clock (the grid, the wall clock), pymavlink, fastcrc, psutil.
Imported by: sim.vehicle, sim.__main__ (parse_hostport, load_key).
"""
