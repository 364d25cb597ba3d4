"""The bundled simulator's truth log -> States, and truth given to the tlog of the same flight.

The bundled simulator's `python -m sim --truth-log FILE` (sim/truth/csv_log.py): its true NED state at
50 Hz on the vehicle's clock (time_us). Not a flight by itself: it gives truth to the tlog of the same
flight (attach_truth), whose estimate is on the same clock (time_boot_ms).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from offboard.errors import ConfigError
from offboard.identify.readers.flight import Flight, States, ned_to_paper

TRUTH_MAGIC = b"# tubeflight truth log"
TRUTH_COLUMNS = ("time_us", "n", "e", "d", "vn", "ve", "vd")


def is_truth_log(path) -> bool:
    """True for a file written by `python -m sim --truth-log` (its first line names it)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(TRUTH_MAGIC)) == TRUTH_MAGIC
    except OSError:
        return False


def read_truth_log(path) -> States:
    """The simulator's truth CSV -> States (paper axes, vehicle clock in s)."""
    name = Path(path).name
    try:
        with open(path, encoding="ascii") as f:
            f.readline()
            header = f.readline().strip().split(",")
            idx = [header.index(c) for c in TRUTH_COLUMNS]
            rows = []
            for ln in f:
                parts = ln.rstrip("\n").split(",")
                if len(parts) != len(header):
                    break  # a last line cut by a running simulator's buffered write
                rows.append([float(parts[i]) for i in idx])
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{name}: cannot read as a truth log ({exc}); give the CSV written by "
                          "python -m sim --truth-log") from None
    if len(rows) < 2:
        raise ConfigError(f"{name}: truth log with fewer than 2 rows; give the CSV of a whole flight")
    R = np.array(rows)
    R = R[np.concatenate([[True], np.diff(R[:, 0]) > 0])]
    return States(R[:, 0] / 1e6, ned_to_paper(R[:, 1:4]), ned_to_paper(R[:, 4:7]))


def attach_truth(flight: Flight, truth: States, truth_name: str) -> Flight:
    """The flight with truth from the simulator's truth log of the same flight (same vehicle clock)."""
    if flight.kind != "tlog":
        raise ConfigError(f"{truth_name}: a truth log pairs with the tlog of the same flight, not with "
                          f"{flight.name} ({flight.kind}); give it right after that tlog")
    t0, t1 = flight.estimate.t[0], flight.estimate.t[-1]
    overlap = min(t1, truth.t[-1]) - max(t0, truth.t[0])
    if overlap < 0.5 * (t1 - t0):
        raise ConfigError(f"{truth_name}: covers vehicle time {truth.t[0]:.1f}..{truth.t[-1]:.1f} s but "
                          f"{flight.name}'s estimate {t0:.1f}..{t1:.1f} s; give the truth log of the same flight")
    flight.truth = truth
    flight.notes.append(f"truth from {truth_name} (the simulator's true state, {len(truth.t)} rows)")
    return flight

