"""offboard.processes.simulator.SimProcess, the one way the demo, the Monte Carlo runs and the tests start the
simulator: its exit statistics line ("sim: stats {JSON}") and what is said when it is absent, a refused start, and a
real simulator started and stopped both ways (blocking and from asyncio)."""

from __future__ import annotations

import asyncio
import signal
import time

import pytest

from offboard.flights.summary import format_summary
from offboard.flights.summary import signing_summary as _signing_summary
from offboard.processes.simulator import SimProcess, parse_stats


def test_parse_stats_reads_the_last_json_line_and_says_none_otherwise():
    lines = ["sim: stopped at t=1.000 s", 'sim: stats {"t_s": 1.0, "signing": null}',
             'sim: stats {"t_s": 2.5, "overruns": 3, "signing": {"rejected": 4}}']
    assert parse_stats(lines) == {"t_s": 2.5, "overruns": 3, "signing": {"rejected": 4}}
    assert parse_stats(["sim: stopped at t=1.000 s", "sim: signing rejected 2 (unsigned 2)"]) is None  # older
    assert parse_stats(['sim: stats {"t_s": 1.0, "sig']) is None  # cut short by a kill
    assert parse_stats(["sim: stats [1, 2]"]) is None  # not an object
    assert parse_stats([]) is None


class _Report:
    counters = {"signing_dropped_unsigned": 2}


def test_signing_figures_from_the_stats_and_unknown_without_them():
    stats = {"signing": {"rejected": 3, "unsigned": 1, "bad": 2, "old": 0, "accepted": 900}}
    sg = _signing_summary(_Report(), True, stats)
    assert sg["vehicle_rejected"] == 3 and sg["vehicle"]["accepted"] == 900
    assert sg["agent_dropped"] == {"unsigned": 2, "bad_signature": 0, "replay": 0}
    for missing in (None, {"t_s": 1.0}, {"signing": None}, {"signing": {"rejected": "x"}}):
        sg = _signing_summary(_Report(), True, missing)
        assert sg["vehicle_rejected"] is None, missing  # unknown, never a crash nor a made-up 0
    assert _signing_summary(_Report(), False, stats) == {"enabled": False}


def test_the_summary_line_says_unknown_when_the_vehicle_gave_no_figures():
    s = {"controller": "tube", "autopilot": "px4", "mode": "lockstep", "seed": 0, "outcome": "completed",
         "duration_s": 1.0, "tube_phase": {"start_boot_ms": 0, "end_boot_ms": 1000}, "steps": 10,
         "violations": {"state": 0, "input": 0},
         "telemetry_samples": {"state": 1, "input": 1, "input_source": "vehicle"}, "final_error_m": None,
         "wall_s": 1.0, "out_dir": "d", "message": "",
         "signing": {"enabled": True, "vehicle_rejected": None, "agent_dropped": {"unsigned": 0}}}
    assert "signing: vehicle rejected unknown (no simulator statistics)" in format_summary(s)
    s["signing"]["vehicle_rejected"] = 0
    assert "signing: vehicle rejected 0, agent dropped unsigned 0" in format_summary(s)


def test_options_become_the_simulators_flags():
    a = SimProcess(autopilot="ardupilot", speedup=2.0, seed=None, start_ned=None, quiet=False, gcs=False,
                   startup="instant", extra=["--wind", "1,0,0"])
    assert "--speedup" in a.argv and "--lockstep" not in a.argv and "--seed" not in a.argv
    assert a.argv[a.argv.index("--gcs-listen") + 1] == "off" and a.gcs_listen is None
    assert a.argv[a.argv.index("--tcp") + 1] == "off" and a.argv[-2:] == ["--wind", "1,0,0"]
    b = SimProcess(transport="tcp", period_s=0.05)
    assert b.url == f"tcp:127.0.0.1:{b.tcp_port}" and "--quiet" in b.argv
    assert b.argv[b.argv.index("--lockstep-period") + 1] == "0.05" and "--lockstep-wait-start" in b.argv
    assert (b.remote_port, b.listen_port) == (b.agent_port, b.sim_port)  # the simulator tests' names
    assert b.stats() is None and b.stop_sync() is None  # never started: nothing to stop


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_refused_start_raises_with_the_simulators_words(sim_process):
    sim = sim_process(extra=["--lockstep-period", "nan"])
    with pytest.raises(RuntimeError, match="exited before it was ready.*--lockstep-period"):
        sim.start_sync()
    assert sim.proc.poll() is not None


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_started_and_stopped_both_ways_with_its_exit_statistics(sim_process):
    sim = sim_process(speedup=4.0, startup="instant", start=True)
    assert sim.ready_line.startswith("sim ready") and sim.proc.poll() is None
    assert sim.stats() is None  # still running
    time.sleep(0.5)  # let the vehicle clock run (stopped right after its ready line, on a busy machine it read 0)
    assert sim.stop_sync(signal.SIGTERM) == 0 and sim.stop_sync() == 0  # idempotent
    assert "sim: stopped at t=" in sim.stderr()
    stats = sim.stats()
    assert stats is not None  # the bundled simulator always ends with its stats line
    assert stats["t_s"] > 0 and stats["signing"] is None and "links" in stats

    async def from_asyncio():
        other = sim_process(startup="instant")
        async with other:
            assert other.proc.poll() is None
        return other

    other = asyncio.run(from_asyncio())
    assert other.proc.returncode == 0 and other.ready_line.startswith("sim ready")
