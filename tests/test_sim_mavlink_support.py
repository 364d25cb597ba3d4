"""The simulator's tests' older import path: `from test_sim_mavlink_support import SimProcess, Client, ...`.
New tests take the `sim_process` fixture (conftest.py) or `helpers.sim_from_flags`; everything here is the
one `offboard.processes.simulator.SimProcess` and the peers of tests/helpers.py. No tests here."""

from __future__ import annotations

import signal

from helpers import HOLD, LAND, NAN, OFFBOARD, POSCTL, REPO, TAKEOFF, Client, px4_mode, sim_flag_options  # noqa: F401

from offboard.processes.simulator import SimProcess as _SimProcess


class SimProcess(_SimProcess):
    """`SimProcess("--speedup", "4", gcs=True)`: offboard.processes.simulator.SimProcess with helpers.sim_flag_options
    (the call style of the simulator's tests), started at construction, whose ``stop`` waits (SIGTERM)."""

    def __init__(self, *flags: str, gcs: bool = False):
        super().__init__(**sim_flag_options(*flags, gcs=gcs))
        self.start_sync()

    # synchronous on purpose: the simulator's tests are not async
    def stop(self, sig=signal.SIGTERM, timeout: float = 10.0) -> int | None:  # type: ignore[override]
        return self.stop_sync(sig, timeout)
