"""tests/realtime_lock.py: under pytest-xdist a `realtime` test (and a test's `with alone():` part) runs alone,
while the other tests still run in parallel. A real inner pytest run with two xdist workers, on tests that
record when they ran."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from itertools import pairwise
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

INNER = '''
import json, os, time
import pytest
from realtime_lock import alone

def _record(name, seconds):
    t0 = time.monotonic()
    time.sleep(seconds)
    with open(os.environ["SPANS"], "a") as f:
        f.write(json.dumps([name, t0, time.monotonic()]) + "\\n")

@pytest.mark.parametrize("k", range(6))
def test_plain(k):
    _record(f"plain{k}", 0.4)

@pytest.mark.realtime
def test_alone():
    _record("alone", 1.0)

@pytest.mark.parametrize("k", range(6, 12))
def test_plain_after(k):
    _record(f"plain{k}", 0.4)

def test_part_alone():
    _record("before_part", 0.3)  # may share the machine
    with alone():
        _record("part", 1.0)

@pytest.mark.parametrize("k", range(12, 16))
def test_plain_last(k):
    _record(f"plain{k}", 0.4)
'''


@pytest.mark.slow
def test_a_realtime_test_overlaps_no_other_and_the_others_still_run_in_parallel(tmp_path):
    pytest.importorskip("xdist")
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # not the project's addopts
    (tmp_path / "test_inner.py").write_text(INNER)
    spans = tmp_path / "spans.jsonl"
    env = {**os.environ, "SPANS": str(spans), "PYTHONPATH": str(TESTS)}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "realtime_lock", "-n", "2", "--dist", "load",
                        "-p", "no:cacheprovider", str(tmp_path)], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    got = {name: (t0, t1) for name, t0, t1 in map(json.loads, spans.read_text().splitlines())}
    assert len(got) == 19, sorted(got)
    for part in ("alone", "part"):  # a realtime test, and the `with alone():` part of a test
        a0, a1 = got[part]
        overlapping = [n for n, (t0, t1) in got.items() if n != part and t0 < a1 and a0 < t1]
        assert overlapping == [], (part, overlapping)
    got.pop("alone"), got.pop("part"), got.pop("before_part")
    plain = sorted(got.values())
    parallel = sum(1 for (s0, s1), (t0, _) in pairwise(plain) if t0 < s1)
    assert parallel >= 3, plain  # the two workers did run plain tests side by side
