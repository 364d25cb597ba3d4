"""A pytest plugin: tests marked `realtime` run alone under pytest-xdist.

A real-time flight asserts figures (the in-tube fraction, the answer lag) that depend on the CPU it gets, so with
one worker per core such a test must not share the machine with another worker's test. Every test takes a shared
lock on one file for the run (all workers of one run share PYTEST_XDIST_TESTRUNUID), a realtime test an exclusive
one; a turnstile lock, taken first and held by a realtime test while it waits, keeps the other workers from
starving it. Without xdist nothing is locked. tests/conftest.py imports its hooks.
"""

from __future__ import annotations

import fcntl
import os
import tempfile

import pytest


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "realtime: a real-time flight whose figures depend on the CPU it gets; under pytest-xdist it "
                   "runs alone (the other workers wait between their tests)")


def _lock_path(name: str) -> str:
    folder = os.path.join(tempfile.gettempdir(), f"tubeflight-tests-{os.getuid()}")
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, f"{os.environ.get('PYTEST_XDIST_TESTRUNUID', 'solo')}.{name}.lock")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield
        return
    alone = item.get_closest_marker("realtime") is not None
    with open(_lock_path("turnstile"), "a") as turnstile, open(_lock_path("cpu"), "a") as cpu:
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        if alone:
            fcntl.flock(cpu, fcntl.LOCK_EX)  # once the other workers' running tests have ended
        else:
            fcntl.flock(cpu, fcntl.LOCK_SH)
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(cpu, fcntl.LOCK_UN)
            if alone:
                fcntl.flock(turnstile, fcntl.LOCK_UN)
