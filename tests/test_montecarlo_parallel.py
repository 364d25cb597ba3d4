"""`offboard montecarlo --workers N / --scheduler`: the same table, seed for seed, in one process, on local
worker processes and on a real dask cluster (scheduler and worker processes on 127.0.0.1); the UDP loop with a
simulator per flight inside the workers; Ctrl-C leaves no simulator behind; a grid of scenarios in one CSV."""

import csv
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "offboard" / "scenarios"
ENV = {**os.environ, "MAVLINK20": "1", "TUBEFLIGHT_NO_PROGRESS": "1"}
# the udp loop's flights: 3 s of tube phase (the steps and figures are compared, not their number), the vehicle
# ready at t = 0 (these tests are about where the flights run, not about the estimator's warm-up)
UDP = ("--loop", "udp", "--runs", "2", "--seed", "4", "--duration", "3", "--startup", "instant")


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "offboard", "montecarlo", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=ENV)


def _table(stdout: str) -> str:
    """The output without its first line (the command echo, which names --workers/--scheduler)."""
    lines = stdout.splitlines()
    assert lines[0].startswith("# offboard montecarlo")
    return "\n".join(lines[1:])


def _descendants(pid: int) -> set[int]:
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(x) for x in (task / "children").read_text().split()]
            except OSError:
                continue
            for k in kids:
                if k not in found:
                    found.add(k)
                    todo.append(k)
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _gone(pid: int) -> bool:
    try:
        return "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    except OSError:
        return True


@pytest.fixture(scope="module")
def dask_cluster():
    """`dask scheduler` and two `dask worker` processes (one thread each) on 127.0.0.1, free ports."""
    pytest.importorskip("distributed")
    from distributed import Client

    port = free_port(socket.SOCK_STREAM)
    addr = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": ROOT, "env": ENV}
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], **quiet)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", addr, "--host",
                                           "127.0.0.1", "--nthreads", "1", "--no-nanny", "--no-dashboard"], **quiet))
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(addr, timeout="5s", set_as_default=False) as c:
                    c.wait_for_workers(2, timeout=max(1.0, deadline - time.monotonic()))
                    assert all(a.startswith("tcp://127.0.0.1:") for a in c.nthreads())
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise
                time.sleep(0.5)
        yield addr
    finally:
        # SIGTERM, then SIGKILL after 5 s (a loaded machine once spent 20 s waiting on a worker's SIGTERM)
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def linear_sequential():
    p = _cli("--runs", "12", "--seed", "3", "--x0", "random", "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    q = _cli("--runs", "12", "--seed", "3", "--x0", "random")
    assert q.returncode == 0, q.stderr[-2000:]
    return json.loads(p.stdout), _table(q.stdout)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_linear_table_and_json_same_with_two_workers(linear_sequential):
    obj, table = linear_sequential
    p = _cli("--runs", "12", "--seed", "3", "--x0", "random", "--json", "--workers", "2")
    q = _cli("--runs", "12", "--seed", "3", "--x0", "random", "--workers", "2")
    assert p.returncode == 0 and q.returncode == 0, p.stderr[-2000:] + q.stderr[-2000:]
    assert json.loads(p.stdout) == obj  # per-run details included, in seed order
    assert _table(q.stdout) == table
    runs = obj["controllers"]["tube"]["runs_detail"]
    assert [r["seed"] for r in runs] == list(range(3, 15))
    assert len({r["max_z_gauge"] for r in runs}) > 1  # the seeds differ: the comparison can fail


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_linear_table_same_on_a_dask_cluster(linear_sequential, dask_cluster):
    obj, table = linear_sequential
    p = _cli("--runs", "12", "--seed", "3", "--x0", "random", "--json", "--scheduler", dask_cluster)
    q = _cli("--runs", "12", "--seed", "3", "--x0", "random", "--scheduler", dask_cluster)
    assert p.returncode == 0 and q.returncode == 0, p.stderr[-2000:] + q.stderr[-2000:]
    assert json.loads(p.stdout) == obj
    assert _table(q.stdout) == table


@pytest.fixture(scope="module")
def udp_sequential(tmp_path_factory):
    out = tmp_path_factory.mktemp("udp-seq")
    p = _cli(*UDP, "--json", "--out", str(out), timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout)


def _udp_same(a: dict, b: dict) -> None:
    assert a == b
    for name in ("tube", "modified"):
        runs = a["controllers"][name]["runs_detail"]
        assert [r["seed"] for r in runs] == [4, 5] and all(r["outcome"] == "completed" for r in runs)
        assert all(r["steps"] >= 30 for r in runs)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_udp_table_same_with_two_workers(udp_sequential, tmp_path):
    """Each flight with its own simulator process on its own ports inside a worker: the same figures."""
    p = _cli(*UDP, "--json", "--workers", "2", "--out", str(tmp_path),
             timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    _udp_same(json.loads(p.stdout), udp_sequential)
    for name in ("tube", "modified"):
        for seed in (4, 5):
            flight = json.loads((tmp_path / f"{name}-{seed}" / "summary.json").read_text())
            assert flight["outcome"] == "completed" and flight["seed"] == seed


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_udp_table_same_on_a_dask_cluster(udp_sequential, dask_cluster):
    """The flights in dask worker threads (not the main thread: the flight's SIGINT handler is kept aside)."""
    p = _cli(*UDP, "--json", "--scheduler", dask_cluster, timeout=400)
    assert p.returncode == 0, p.stderr[-3000:]
    _udp_same(json.loads(p.stdout), udp_sequential)


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ctrl_c_with_two_workers_leaves_no_simulator(tmp_path):
    """SIGINT while two flights run in two workers: exit 130 with one line, no queued flight starts, and no
    simulator (nor worker) process is left."""
    # 60 vehicle s per flight: the interrupt comes while the first two fly, however fast (or slowly, on a loaded
    # machine) this test sees their first steps
    p = subprocess.Popen([sys.executable, "-m", "offboard", "montecarlo", "--loop", "udp", "--runs", "3",
                          "--controller", "tube", "--workers", "2", "--startup", "instant", "--duration", "60",
                          "--out", str(tmp_path)],
                         cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    sims, others, cmd = set(), set(), {}

    def look():
        for pid in _descendants(p.pid):
            c = _cmdline(pid)  # read again each time: a child's command line changes at its exec
            if c:
                cmd[pid] = c
            if " -m sim " in cmd.get(pid, ""):
                sims.add(pid)
                others.discard(pid)
            else:
                others.add(pid)

    try:
        deadline = time.monotonic() + 90
        logs = [tmp_path / f"tube-{s}" / "steps.csv" for s in (0, 1)]
        while time.monotonic() < deadline and not all(f.exists() and f.read_text().count("\n") > 5 for f in logs):
            look()
            time.sleep(0.05)
        assert all(f.exists() for f in logs), "the two first flights did not start"
        look()
        started = sorted(d.name for d in tmp_path.iterdir())
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, (p.returncode, err[-3000:])
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "offboard montecarlo: interrupted", err
    assert sorted(d.name for d in tmp_path.iterdir()) == started  # the queued flight never started
    assert len(sims) >= 2, sims  # a simulator in each worker (their grandchildren: caller -> worker -> sim)
    listen = {c.split("--udp-listen ", 1)[1].split()[0] for c in (cmd[s] for s in sims) if "--udp-listen " in c}
    assert len(listen) >= 2  # each on its own ports
    time.sleep(0.5)
    left = [(pid, cmd[pid]) for pid in sims | others if not _gone(pid)]
    assert not left, left


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_grid_of_scenarios_in_one_csv(tmp_path):
    """Two scenarios x two controllers x seeds: one table each and one CSV (summary rows, then run rows) whose
    figures are the tables'; a single --scenario prints exactly one table, no scenario heading."""
    a, b = SCENARIOS / "paper.toml", SCENARIOS / "slanted_wall.toml"
    out = tmp_path / "grid.csv"
    p = _cli("--runs", "3", "--scenario", str(a), str(b), "--csv", str(out), "--workers", "2")
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.count("## scenario ") == 2 and f"## scenario {b}" in p.stdout
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    summary = [r for r in rows if r["kind"] == "summary"]
    runs = [r for r in rows if r["kind"] == "run"]
    assert [(r["scenario"], r["controller"]) for r in summary] == [
        (str(a), "tube"), (str(a), "modified"), (str(b), "tube"), (str(b), "modified")]
    assert len(runs) == 12 and {r["seed"] for r in runs} == {"0", "1", "2"}
    for s in summary:
        mine = [r for r in runs if (r["scenario"], r["controller"]) == (s["scenario"], s["controller"])]
        assert int(s["runs"]) == len(mine) == 3 and s["seed"] == ""
        assert int(s["steps"]) == sum(int(r["steps"]) for r in mine)
        assert float(s["max_z_gauge"]) == max(float(r["max_z_gauge"]) for r in mine)
        assert float(s["worst_state_margin"]) == min(float(r["worst_state_margin"]) for r in mine)
    one = _cli("--runs", "3", "--scenario", str(b))
    assert one.returncode == 0 and "## scenario" not in one.stdout
    # the single-scenario table is the grid's second table, line for line
    second = p.stdout.split(f"## scenario {b}\n", 1)[1]
    assert _table(one.stdout) == second.rstrip("\n")
    tube_b = next(r for r in summary if (r["scenario"], r["controller"]) == (str(b), "tube"))
    row = next(ln.split() for ln in one.stdout.splitlines() if ln.startswith("tube "))
    assert row[3] == tube_b["runs"] and row[5] == tube_b["steps"] and row[16] == f"{float(tube_b['max_z_gauge']):.4f}"


@pytest.mark.slow
def test_bad_parallel_options_exit_2(tmp_path):
    for argv, word in ((["--workers", "0"], "--workers"), (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
                                                            "--scheduler"),
                       (["--scheduler", "localhost"], "--scheduler"), (["--csv", str(tmp_path)], "--csv")):
        p = _cli("--runs", "1", *argv, timeout=120)
        assert p.returncode == 2, (argv, p.stderr)
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1 and word in p.stderr, p.stderr


@pytest.mark.timeout(60)
def test_runner_orders_and_cancels():
    """offboard.processes.runner: every index once whatever the backend; a task's error reaches the caller."""
    from offboard.processes.runner import Runner

    for workers in (1, 2):
        with Runner(workers=workers) as r:
            got = dict(r.map(abs, [-3, 1, -2, 5]))
        assert got == {0: 3, 1: 1, 2: 2, 3: 5}
    with Runner(workers=2) as r, pytest.raises(TypeError):
        list(r.map(abs, [1, "x", 2]))
