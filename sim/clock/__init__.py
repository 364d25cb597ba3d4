"""sim.clock: the simulator's time: sim time in integer microseconds on the 1 ms grid (grid.py), paced against the
wall clock (pacing.py: real time, --speedup S), and the lockstep gate's bookkeeping (lockstep.py). Nothing here
reads sockets.

Imports: the standard library only. Imported by: sim.wire (the grid, the wall clock) and sim.vehicle.
"""
