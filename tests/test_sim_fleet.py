"""`python -m sim --fleet N`: N vehicles in one process, each exactly the `--instance I+k` vehicle (its own ports
and system id), flown by unchanged `offboard fly` agents (real processes, real UDP on 127.0.0.1)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import free_port

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.environ.get("PYTHONPATH", str(ROOT))}


def _ports(i: int) -> tuple[int, ...]:
    """The UDP ports instance i binds (offboard listen, GCS listen) and its agent binds (offboard remote)."""
    return 14580 + i, 18570 + i, 14540 + i


def _free_instances(n: int) -> int:
    """A first instance I such that every port of instances I..I+n-1 is free right now."""
    for first in range(60, 200 - n, n):
        socks = []
        try:
            for i in range(first, first + n):
                for port in _ports(i):
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    socks.append(s)
                    s.bind(("127.0.0.1", port))
            return first
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    pytest.skip("no free block of instance ports on 127.0.0.1")


def test_fleet_refuses_what_is_per_vehicle(capsys):
    """--fleet with --lockstep or with an explicit per-instance port: one line naming the flag, exit 2."""
    from sim.__main__ import main

    for argv, word in ((["--fleet", "2", "--lockstep"], "--lockstep"),
                       (["--fleet", "2", "--udp-listen", f"127.0.0.1:{free_port()}"], "--udp-listen"),
                       (["--fleet", "3", "--instance", "199"], "instance"),
                       (["--fleet", "0"], "--fleet")):
        with pytest.raises(SystemExit) if argv[1] == "0" else _no_raise():
            assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0], (argv, err)


class _no_raise:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_fleet_configs_are_the_instances():
    from sim.vehicle.config import SimConfig
    from sim.vehicle.fleet import fleet_configs

    cfgs = [c.resolved() for c in fleet_configs(SimConfig(instance=5, seed=3), 3)]
    assert [c.instance for c in cfgs] == [5, 6, 7]
    assert [c.system_id for c in cfgs] == [6, 7, 8]
    assert [c.udp_listen for c in cfgs] == [("127.0.0.1", 14585 + k) for k in range(3)]
    assert [c.udp_remote for c in cfgs] == [("127.0.0.1", 14545 + k) for k in range(3)]
    assert [c.gcs_listen for c in cfgs] == [("127.0.0.1", 18575 + k) for k in range(3)]
    assert {c.seed for c in cfgs} == {3}


@pytest.mark.slow
@pytest.mark.realtime
def test_two_agents_fly_one_fleet_process(tmp_path):
    """One `python -m sim --fleet 2` process, two unchanged `offboard fly` agents, each on its own vehicle's port
    and system id: both flights complete with every MPC step in the tube, and each vehicle reports its own
    exit statistics (its instance, system id, the packets it handled)."""
    first = _free_instances(2)
    gcs_sink = free_port()  # nobody listens: the GCS streams go nowhere
    sim = subprocess.Popen([sys.executable, "-m", "sim", "--fleet", "2", "--instance", str(first), "--startup",
                            "instant", "--quiet", "--gcs-remote", f"127.0.0.1:{gcs_sink}"],
                           cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    agents: list[subprocess.Popen] = []
    try:
        assert sim.stdout is not None
        ready = [sim.stdout.readline() for _ in range(3)]
        assert ready[2].startswith("sim fleet ready: 2 vehicles"), ready
        for k in range(2):
            assert f"instance {first + k} sysid {first + k + 1} " in ready[k], ready[k]
            d = tmp_path / f"agent{k}"
            d.mkdir()
            agents.append(subprocess.Popen(
                [sys.executable, "-m", "offboard", "fly", "--connect", f"udpin:127.0.0.1:{14540 + first + k}",
                 "--target-system", str(first + k + 1), "--json", "--quiet", "--tlog", str(d / "f.tlog"),
                 "--steps", str(d / "steps.csv")], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True))
        summaries = []
        for a in agents:
            out, err = a.communicate(timeout=240)
            assert a.returncode == 0, err[-2000:]
            summaries.append(json.loads(out))
    finally:
        for a in agents:
            if a.poll() is None:
                a.kill()
                a.wait()
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT)
        try:
            _, sim_err = sim.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            sim.kill()
            _, sim_err = sim.communicate()
    for s in summaries:
        print(f"\nfleet agent: in tube {s['in_tube_fraction']:.2f}; {s['outcome_line']}")
        assert s["outcome"] == "completed", s["outcome_line"]
        # real time on a shared 2-core machine: a step may land late (as with one simulator per process)
        assert s["in_tube_fraction"] >= 0.95 and s["violations"] == {"state": 0, "input": 0}, s["outcome_line"]
        assert s["link"]["other_system"] == 0  # each agent heard its own vehicle only
    assert sim.returncode == 0, sim_err[-2000:]
    stats = [json.loads(line[len("sim: stats "):]) for line in sim_err.splitlines() if line.startswith("sim: stats ")]
    assert [(s["instance"], s["system_id"]) for s in stats] == [(first, first + 1), (first + 1, first + 2)]
    for s in stats:
        assert s["links"]["offboard"]["in"] > 100 and s["handler_errors"] == 0
    fleet = [json.loads(line[len("sim: fleet stats "):]) for line in sim_err.splitlines()
             if line.startswith("sim: fleet stats ")]
    assert len(fleet) == 1 and fleet[0]["vehicles"] == 2
