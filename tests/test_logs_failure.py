"""A log that cannot be written never touches control.

Write failures are real: /dev/full (ENOSPC on every write) and RLIMIT_FSIZE in the agent's process (EFBIG once a
file reaches the limit; Python ignores SIGXFSZ, so the write fails instead of killing the process). The flights
are real `offboard fly` processes against the real simulator process on loopback.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import PX4_HOLD, GcsListener
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.errors import ConfigError
from offboard.logs import LogFailures, StepLog, TlogWriter, demo_out_dir, open_log, read_steps
from offboard.processes.simulator import SimProcess

ROOT = Path(__file__).resolve().parents[1]
FULL = "/dev/full"
needs_dev_full = pytest.mark.skipif(not os.path.exists(FULL), reason="no /dev/full on this system")
ROW = (1000, "tube", "optimal", True, 0.1, 0.002, [0.0] * 6, [0.0] * 6, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3)


# ------------------------------------------------------------------ the log objects themselves
@needs_dev_full
def test_tlog_on_a_full_disk_reports_once_and_never_raises():
    said = []
    w = TlogWriter(FULL, on_failure=said.append)
    for _ in range(5):
        w.write(b"\xfd" + bytes(20))  # would raise OSError(ENOSPC) into the link's receive/send path
    w.flush()
    w.close()
    assert len(said) == 1 and "No space left on device" in said[0] and FULL in said[0], said
    assert w.failure == said[0] and w.frames == 0 and w.dropped == 4


def _fsize_limited(limit: int):
    def preexec():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_step_log_failing_midway_keeps_its_rows_and_drops_the_rest(tmp_path):
    """In a child process with RLIMIT_FSIZE: the CSV fills up after a few rows (EFBIG), the writer says so once."""
    path = tmp_path / "s.csv"
    code = (
        "import sys; from offboard.logs import StepLog\n"
        "said = []\n"
        f"log = StepLog({str(path)!r}, on_failure=said.append)\n"
        f"row = {ROW!r}\n"
        "for _ in range(200): log.write(*row)\n"
        "log.close()\n"
        "print(len(said), log.rows, log.dropped); print(said[0] if said else '')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=ROOT,
                       preexec_fn=_fsize_limited(4096))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    n, rows, dropped = (int(v) for v in r.stdout.splitlines()[0].split())
    assert n == 1 and 0 < rows < 200 and dropped == 200 - rows - 1, r.stdout
    assert "write failed (File too large)" in r.stdout
    assert len(read_steps(path)["time_boot_ms"]) == rows  # whole rows only: the one cut by the limit is removed


def test_log_failures_goes_on_or_stops_through_the_agents_abort():
    lines = []
    LogFailures(lines.append)("f.tlog: write failed (No space left on device); nothing more is written to it")
    assert lines == ["f.tlog: write failed (No space left on device); nothing more is written to it; "
                     "the flight goes on without it"]

    class Agent:  # only what LogFailures uses of the agent: its abort and the autopilot flavour
        class link:
            class vehicle:
                autopilot = "px4"

        def __init__(self):
            self.aborts = []

        def abort(self, reason, message):
            self.aborts.append((reason, message))

    lf = LogFailures(lines.append, require=True)
    lf("f.tlog: write failed (x)")  # before the agent exists: stops the flight as soon as it is attached
    a = Agent()
    lf.attach(a)
    assert a.aborts == [("log_failed", "f.tlog: write failed (x); --require-log: stopping the MPC, zero acceleration, "
                                       "then HOLD")]


# ------------------------------------------------------------------ opening: one line, exit 2, before arming
def _fly(tmp_path, *extra, timeout=30):
    return subprocess.run([sys.executable, "-m", "offboard", "fly", "--connect", "udpin:127.0.0.1:9", "--quiet",
                           *extra], capture_output=True, text=True, timeout=timeout, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT))})


def _fly_in_process(tmp_path, capsys, monkeypatch, *extra):
    """`_fly` through the same `offboard` entry point in this process (no interpreter start and imports: the
    first case of each test below runs the real command line, the others run here)."""
    from offboard.cli import main

    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    code = main(["fly", "--connect", "udpin:127.0.0.1:9", "--quiet", *extra])
    out = capsys.readouterr()
    return subprocess.CompletedProcess([], code, out.out, out.err)


def _demo_in_process(tmp_path, capsys, monkeypatch, *argv):
    """`offboard demo ARGV` through the entry point in this process (the refusals below come before any
    process starts, so an interpreter start would only add its imports; the CLI's exit code and one line are
    what is checked, as for a real process)."""
    from offboard.cli import main

    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    code = main(["demo", *argv])
    out = capsys.readouterr()
    return subprocess.CompletedProcess([], code, out.out, out.err)


def _one_line(r, *words):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_fly_output_paths_that_cannot_be_opened_are_one_line_exit_2(tmp_path, capsys, monkeypatch):
    (tmp_path / "adir").mkdir()
    cases = [
        (["--tlog", str(tmp_path / "adir")], ["--tlog", "is a directory"]),
        (["--steps", str(tmp_path / "adir")], ["--steps", "is a directory"]),
        (["--tlog", str(tmp_path / "no" / "such" / "f.tlog")], ["--tlog", "does not exist"]),
        (["--steps", str(tmp_path / "no" / "s.csv")], ["--steps", "does not exist"]),
        (["--tlog", "/sys/tubeflight-test.tlog"], ["--tlog", "cannot write", "Permission denied"]),
    ]
    for i, (argv, words) in enumerate(cases):
        if "/sys/" in argv[1] and not os.path.isdir("/sys"):
            continue
        defaults = ["--tlog", str(tmp_path / "f.tlog"), "--steps", str(tmp_path / "s.csv")]
        r = _fly(tmp_path, *defaults, *argv) if i == 0 else _fly_in_process(tmp_path, capsys, monkeypatch,
                                                                             *defaults, *argv)
        _one_line(r, *words)  # the later --tlog/--steps wins


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_fly_refuses_to_overwrite_a_previous_runs_logs(tmp_path, capsys, monkeypatch):
    (tmp_path / "flight.tlog").write_bytes(b"\x00" * 8 + b"\xfd" + bytes(20))  # a previous run's frames
    line = _one_line(_fly(tmp_path), "--tlog", "flight.tlog", "previous run", "--overwrite")
    assert (tmp_path / "flight.tlog").stat().st_size == 29, "the old log is untouched"
    (tmp_path / "flight.tlog").unlink()
    (tmp_path / "steps.csv").write_text("time_boot_ms,phase\n1000,tube\n")
    line = _one_line(_fly_in_process(tmp_path, capsys, monkeypatch), "--steps", "steps.csv", "--overwrite")
    assert "previous run" in line and (tmp_path / "steps.csv").read_text().endswith("1000,tube\n")


def test_open_log_overwrite_and_empty_leftovers(tmp_path):
    p = tmp_path / "f.tlog"
    p.write_bytes(b"x" * 30)
    with pytest.raises(ConfigError, match="--overwrite"):
        open_log(TlogWriter, p, "--tlog")
    w = open_log(TlogWriter, p, "--tlog", overwrite=True)
    w.close()
    assert p.stat().st_size == 0  # --overwrite: replaced
    s = tmp_path / "s.csv"
    StepLog(s).close()  # header only: a run refused before its first step (nothing to lose)
    open_log(StepLog, s, "--steps").close()
    assert open_log(TlogWriter, FULL, "--tlog") is not None if os.path.exists(FULL) else True  # a device: no refusal


# ------------------------------------------------------------------ demo's output directory
def test_demo_out_dir_convention(tmp_path):
    default = str(tmp_path / "demo-out")
    assert demo_out_dir(None, default) == Path(default)
    (Path(default) / "summary.json").write_text("{}")
    assert demo_out_dir(None, default) == Path(default + "-2")  # the default moves on, never overwrites
    (Path(default + "-2") / "flight.tlog").write_bytes(b"x")
    assert demo_out_dir(None, default) == Path(default + "-3")
    assert demo_out_dir(None, default, overwrite=True) == Path(default)
    with pytest.raises(ConfigError, match=r"--out: .*demo-out holds a previous run \(summary.json\).*--overwrite"):
        demo_out_dir(default, "unused")
    assert demo_out_dir(default, "unused", overwrite=True) == Path(default)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match="is a file, not a directory"):
        demo_out_dir(str(tmp_path / "afile"), "unused")


@pytest.mark.timeout(60)
def test_demo_refuses_an_explicit_out_holding_a_previous_run(tmp_path, capsys, monkeypatch):
    out = tmp_path / "d"
    out.mkdir()
    (out / "flight.tlog").write_bytes(b"old")
    r = _demo_in_process(tmp_path, capsys, monkeypatch, "--out", str(out), "--no-plots")
    _one_line(r, "--out", "previous run", "flight.tlog", "--overwrite")
    assert (out / "flight.tlog").read_bytes() == b"old"


# ------------------------------------------------------------------ failing while flying
async def _fly_against_sim(tmp_path, argv, preexec=None, timeout=90):  # noqa: ASYNC109 -- a process deadline
    sim = SimProcess()
    gcs = GcsListener(sim.gcs_remote)
    await sim.start(timeout_s=90)
    try:
        p = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "offboard", "fly", "--connect", sim.url, "--quiet", "--hold", "2", *argv,
            stderr=asyncio.subprocess.PIPE, cwd=ROOT, preexec_fn=preexec)
        err = []

        async def read_err():
            while line := await p.stderr.readline():
                err.append(line.decode())

        reader = asyncio.create_task(read_err())
        hold = None
        if "--require-log" in argv:
            armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            hold = await gcs.wait_heartbeat(lambda m: m.custom_mode == PX4_HOLD and m.base_mode & armed
                                            and any("require-log" in e for e in err), timeout)
        await asyncio.wait_for(p.wait(), timeout)
        await reader
        return p.returncode, "".join(err), hold
    finally:
        gcs.close()
        await sim.stop()


@pytest.mark.slow
@needs_dev_full
@pytest.mark.timeout(150)
def test_fly_with_tlog_on_a_full_disk_flies_and_says_it_once(tmp_path):
    rc, err, _ = asyncio.run(_fly_against_sim(tmp_path, ["--tlog", FULL, "--steps", str(tmp_path / "s.csv")]))
    assert rc == 0 and "Traceback" not in err, err
    failed = [ln for ln in err.splitlines() if "write failed" in ln]
    assert len(failed) == 1 and "No space left on device" in failed[0] and "flight goes on" in failed[0], err
    assert "flight completed" in err and "no autopilot heartbeat" not in err
    assert len(read_steps(tmp_path / "s.csv")["time_boot_ms"]) > 20  # the other log is intact


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_require_log_stops_the_flight_safely_when_the_step_log_fills_up_midflight(tmp_path):
    """steps.csv is written from the first control step on: with a 4 KiB file-size limit it fails after ~12 rows,
    mid-transit. --require-log: the agent's abort (MPC stopped, zero acceleration), then Hold, armed in the air."""
    rc, err, hold = asyncio.run(_fly_against_sim(
        tmp_path, ["--tlog", os.devnull, "--steps", str(tmp_path / "s.csv"), "--require-log"],
        preexec=_fsize_limited(4096)))
    assert "Traceback" not in err, err
    assert rc == 3, err  # outcome log_failed
    assert "s.csv: write failed (File too large)" in err and "--require-log: stopping the MPC" in err, err
    assert "vehicle commanded to HOLD" in err and "flight completed" not in err, err
    assert hold is not None, "the vehicle was not seen in Hold, armed, after the log failure"


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("require", [False, True], ids=["goes-on", "require-log"])
def test_demo_on_a_full_disk_flies_or_stops_and_says_so(tmp_path, require):
    """RLIMIT_FSIZE 4 KiB for the demo: flight.tlog fills within the first second of the link. Without
    --require-log the flight completes and the summary lists the failure (summary.json itself may not fit);
    with it the demo stops before arming, outcome log_failed."""
    out = tmp_path / "d"
    argv = [sys.executable, "-m", "offboard", "demo", "--out", str(out), "--no-plots", "--json"]
    r = subprocess.run(argv + (["--require-log"] if require else []), capture_output=True, text=True, timeout=280,
                       cwd=ROOT, preexec_fn=_fsize_limited(4096))
    assert "Traceback" not in r.stderr and r.stdout.strip(), r.stderr[-3000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert any("flight.tlog: write failed (" in f for f in s["log_failures"]), s["log_failures"]
    if require:
        assert r.returncode == 1 and s["outcome"] == "log_failed" and "--require-log" in s["message"], s["message"]
        assert "armed" not in s["events"], s["events"]  # stopped before arming
    else:
        assert r.returncode == 0 and s["outcome"] == "completed", (s["outcome"], s["message"])
        assert s["steps"] > 50


@pytest.mark.timeout(60)
def test_demo_out_that_cannot_be_written_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    if not os.path.isdir("/sys"):
        pytest.skip("no /sys")
    r = _demo_in_process(tmp_path, capsys, monkeypatch, "--out", "/sys/tubeflight-demo-out", "--no-plots")
    _one_line(r, "--out", "cannot write", "/sys/tubeflight-demo-out")


def test_a_steps_file_whose_first_write_fails_is_refused_before_connecting(tmp_path):
    """`--overwrite --steps /proc/version`: it opens, but its header cannot be written: one line, exit 2, before
    anything connects or arms (not a flight flown without its log)."""
    if not Path("/proc/version").exists():
        pytest.skip("no /proc/version on this system")
    r = subprocess.run([sys.executable, "-m", "offboard", "fly", "--connect", "udpin:127.0.0.1:9", "--overwrite",
                        "--steps", "/proc/version", "--tlog", str(tmp_path / "f.tlog")],
                       capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "--steps: cannot write /proc/version (its first write failed" in lines[0]
