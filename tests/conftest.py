"""Shared test fixtures. Loopback only: no test sends traffic to any address but 127.0.0.1."""

import os
import socket

os.environ.setdefault("MAVLINK20", "1")  # before any pymavlink import: MAVLink 2 message classes
os.environ.setdefault("MPLBACKEND", "Agg")

import pytest
from realtime_lock import pytest_configure, pytest_runtest_protocol  # noqa: F401 -- hooks: realtime tests run alone


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 that is free right now (UDP by default; pass socket.SOCK_STREAM for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def udp_port() -> int:
    return free_port()


@pytest.fixture
def sim_process():
    """A factory of simulator processes (offboard.processes.simulator.SimProcess: `python -m sim` on free
    loopback ports):
    `sim = sim_process(autopilot="ardupilot", speedup=4.0, ...)` builds one, not started (`await sim.start()`
    or `sim.start_sync()`); `sim_process(..., start=True)` also starts it. Every one is stopped at teardown,
    whatever the test did."""
    from offboard.processes.simulator import SimProcess

    made = []

    def make(*, start: bool = False, **options) -> SimProcess:
        sim = SimProcess(**options)
        made.append(sim)
        return sim.start_sync() if start else sim

    yield make
    for sim in made:
        sim.stop_sync(timeout_s=2.0)


# The longest modules (a 30-minute lockstep soak, ~100-140 s; the identified-W Monte Carlo over UDP, ~80-95 s)
# start first, so that with one worker per core (pyproject's `-n auto`) neither worker is left alone with them at
# the end. Whole modules move, in their own order, so that a module-scoped fixture is still built once.
LONGEST_FIRST = ("test_soak.py", "test_honest_loop.py")


def pytest_collection_modifyitems(session, config, items):
    def rank(item) -> int:
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: every other test keeps its order



def run_vehicle_while(v, sender, until_us: int) -> None:
    """Run an in-process sim Vehicle's own loop (paced in real time) to sim time until_us while `sender` runs in
    another thread; then join it and close the vehicle's links."""
    import threading

    th = threading.Thread(target=sender)
    try:
        v.clock.rebase()
        th.start()
        while v.clock.t_us < until_us:
            v.step_once()
    finally:
        th.join()
        for ls in v.links:
            ls.link.close()
