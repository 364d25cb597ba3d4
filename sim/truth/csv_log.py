"""`--truth-log FILE`: the vehicle's TRUE state as CSV, for comparing a flight's estimate against it.

One row per 20 ms of vehicle time (50 Hz, the estimate's default rate), on the vehicle's clock:
    time_us, time_boot_ms        vehicle time (time_boot_ms as LOCAL_POSITION_NED carries it: time_us // 1000)
    n, e, d, vn, ve, vd          true position (m) and velocity (m/s), local NED, about the NED origin
    en, ee, ed, evn, eve, evd    the published estimate's error at that instant (--estimate-noise), NED:
                                 LOCAL_POSITION_NED = true state + this error (zeros with --estimate-noise off)
The first line is a comment naming the file's kind ("# tubeflight truth log v1 ..."), the second the header.
Rows are written at the events of the simulator's loop on the 20 ms grid (the loop always stops there: the
100 Hz autopilot tick), and flushed once per vehicle second, so a reader sees the flight up to about a second ago.
A write failure is said once on stderr and ends the log, never the vehicle.
"""

from __future__ import annotations

import sys

HEADER = "time_us,time_boot_ms,n,e,d,vn,ve,vd,en,ee,ed,evn,eve,evd"
MAGIC = "# tubeflight truth log v1"
PERIOD_US = 20_000
FLUSH_US = 1_000_000


class TruthLog:
    def __init__(self, path: str):
        self.path = str(path)
        self._f = open(self.path, "w", encoding="ascii", newline="\n")  # OSError: the caller says it (exit 2)
        self._f.write(f"{MAGIC} (sim/truth/csv_log.py): vehicle time, true NED state, estimate error NED\n{HEADER}\n")
        self._next_us = 0
        self._flushed_us = 0
        self.rows = 0
        self.failed = False

    def offer(self, vehicle) -> None:
        """Called at every event of the simulator's loop: writes a row when the 20 ms grid point is reached."""
        t = vehicle.clock.t_us
        if t < self._next_us or self.failed:
            return
        self._next_us = (t // PERIOD_US + 1) * PERIOD_US
        p, v = vehicle.snapshot()[:2]
        dp, dv = vehicle.noise.position, vehicle.noise.velocity
        vals = (*p, *v, *dp, *dv)
        try:
            self._f.write(f"{t},{t // 1000}," + ",".join(f"{x:.9g}" for x in vals) + "\n")
            self.rows += 1
            if t - self._flushed_us >= FLUSH_US:
                self._f.flush()
                self._flushed_us = t
        except (OSError, ValueError) as exc:
            self.failed = True
            print(f"sim: --truth-log {self.path}: write failed ({getattr(exc, 'strerror', None) or exc}); "
                  "no more rows", file=sys.stderr, flush=True)

    def close(self) -> None:
        try:
            self._f.close()
        except OSError:
            pass
