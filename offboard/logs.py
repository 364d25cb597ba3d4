"""Flight logs: the MAVLink telemetry log (tlog) and the per-step CSV of the controller's internals.

tlog: the standard format that pymavlink (mavlogdump.py, mavutil.mavlink_connection("x.tlog")) reads:
for every MAVLink frame, an 8-byte big-endian timestamp in microseconds since the Unix epoch followed by
the raw frame as it went over the wire.
"""

from __future__ import annotations

import csv
import os
import struct
import time
from pathlib import Path

_TS = struct.Struct(">Q")


class TlogWriter:
    """Appends MAVLink frames to a tlog file, unbuffered: each frame is handed to the OS as it is written, so a
    killed run keeps every frame up to the kill (one write syscall per frame, a few microseconds)."""

    def __init__(self, path: str | os.PathLike, append: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "ab" if append else "wb", buffering=0)
        self.frames = 0

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """One raw MAVLink frame, stamped with wall time (now unless given)."""
        t = time.time() if t_unix_s is None else t_unix_s
        self._f.write(_TS.pack(int(t * 1e6)) + frame)
        self.frames += 1

    def flush(self) -> None:
        if not self._f.closed:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self._f.close()


STEP_FIELDS = (
    ["time_boot_ms", "phase", "status", "in_tube", "tube_distance", "solve_time_ms"]
    + [f"x{i}" for i in range(6)]
    + [f"x_bar{i}" for i in range(6)]
    + [f"u{i}" for i in range(3)]
    + [f"u_bar{i}" for i in range(3)]
    + [f"K_dx{i}" for i in range(3)]
    + [f"ref{i}" for i in range(3)]
    + [f"accel_ned{i}" for i in range(3)]
)
"""steps.csv columns. x, x_bar: paper state (p_x, v_x, p_y, v_y, p_z, v_z) relative to the current
reference; u, u_bar, K_dx = K (x - x_bar) = u - u_bar: paper axes (z up); ref: the current reference
(x, y, z) about the scenario origin; accel_ned: the acceleration actually sent, NED."""


class StepLog:
    """One CSV row per controller step, flushed as written (a crash loses nothing)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", newline="")
        self._w = csv.writer(self._f)
        self._w.writerow(STEP_FIELDS)
        self._f.flush()
        self.rows = 0

    def write(self, time_boot_ms, phase, status, in_tube, tube_distance, solve_time_s,
              x, x_bar, u, u_bar, reference, accel_ned) -> None:
        row = [int(time_boot_ms), phase, status, int(bool(in_tube)), f"{float(tube_distance):.6g}",
               f"{solve_time_s * 1e3:.4f}"]
        row += [f"{float(v):.6g}" for v in x]
        row += [f"{float(v):.6g}" for v in x_bar]
        row += [f"{float(v):.6g}" for v in u]
        row += [f"{float(v):.6g}" for v in u_bar]
        row += [f"{float(a) - float(b):.6g}" for a, b in zip(u, u_bar)]
        row += [f"{float(v):.6g}" for v in reference]
        row += [f"{float(v):.6g}" for v in accel_ned]
        self._w.writerow(row)
        self._f.flush()
        self.rows += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def read_steps(path: str | os.PathLike) -> dict:
    """steps.csv -> dict of numpy arrays: time_boot_ms (n,), x, x_bar (n, 6), u, u_bar, K_dx, ref,
    accel_ned (n, 3), solve_time_ms, tube_distance (n,), in_tube (n,) bool, status and phase (lists)."""
    import numpy as np

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))

    def cols(prefix, n):
        return np.array([[float(r[f"{prefix}{i}"]) for i in range(n)] for r in rows]).reshape(len(rows), n)

    return {
        "time_boot_ms": np.array([int(r["time_boot_ms"]) for r in rows], dtype=np.int64),
        "phase": [r["phase"] for r in rows],
        "status": [r["status"] for r in rows],
        "in_tube": np.array([r["in_tube"] == "1" for r in rows], dtype=bool),
        "tube_distance": np.array([float(r["tube_distance"]) for r in rows]),
        "solve_time_ms": np.array([float(r["solve_time_ms"]) for r in rows]),
        "x": cols("x", 6), "x_bar": cols("x_bar", 6), "u": cols("u", 3), "u_bar": cols("u_bar", 3),
        "K_dx": cols("K_dx", 3), "ref": cols("ref", 3), "accel_ned": cols("accel_ned", 3),
    }


def read_tlog(path: str | os.PathLike, types: list[str] | None = None):
    """Iterate the messages of a tlog with pymavlink (the same reader mavlogdump uses)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path))
    try:
        while True:
            m = mlog.recv_match(type=types)
            if m is None:
                return
            yield m
    finally:
        mlog.close()
