"""Child processes: the simulator as a child process, a child that dies with its parent, who holds a busy port,
and the task runner (this process, local worker processes or a dask.distributed cluster).

Its job: starting, watching and stopping work in other processes, leaving nothing running behind.
May import: offboard.errors (never sim: the simulator is started as `python -m sim`, met only on the wire).
Imported by: offboard.link (a busy port's owner), offboard.montecarlo, offboard.tuning, offboard.commands.
"""
