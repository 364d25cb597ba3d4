"""A pytest plugin: tests marked `realtime` run alone under pytest-xdist.

A real-time flight asserts figures (the in-tube fraction, the answer lag) that depend on the CPU it gets, so with
one worker per core such a test must not share the machine with another worker's test. Every test takes a shared
lock on one file for the run (all workers of one run share PYTEST_XDIST_TESTRUNUID), a realtime test an exclusive
one; a turnstile lock, taken first and held by a realtime test while it waits, keeps the other workers from
starving it. Without xdist nothing is locked. tests/conftest.py imports its hooks.

`with alone():` inside a test runs only that part alone (e.g. the real-time flight after a lockstep
identification that may share the machine): the test's shared lock is given up, then taken exclusive the way a
realtime test takes it, and shared again after.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from collections.abc import Iterator

import pytest


def pytest_configure(config) -> None:
    config.addinivalue_line(
        "markers", "realtime: a real-time flight whose figures depend on the CPU it gets; under pytest-xdist it "
                   "runs alone (the other workers wait between their tests)")


def _lock_path(name: str) -> str:
    folder = os.path.join(tempfile.gettempdir(), f"tubeflight-tests-{os.getuid()}")
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, f"{os.environ.get('PYTEST_XDIST_TESTRUNUID', 'solo')}.{name}.lock")


_held: list = []  # the running test's (turnstile, cpu) lock files, while it holds the shared lock


@contextlib.contextmanager
def alone() -> Iterator[None]:
    """Run the body alone under pytest-xdist (see the module docstring); nothing to do without xdist or inside
    a test marked realtime (it runs alone already)."""
    if not _held:
        yield
        return
    turnstile, cpu = _held[-1]
    fcntl.flock(cpu, fcntl.LOCK_UN)  # first: two workers asking at once then cannot wait on each other's share
    fcntl.flock(turnstile, fcntl.LOCK_EX)
    fcntl.flock(cpu, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(cpu, fcntl.LOCK_SH)
        fcntl.flock(turnstile, fcntl.LOCK_UN)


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
            _held.append((turnstile, cpu))
        try:
            yield
        finally:
            if not alone:
                _held.pop()
            fcntl.flock(cpu, fcntl.LOCK_UN)
            if alone:
                fcntl.flock(turnstile, fcntl.LOCK_UN)
