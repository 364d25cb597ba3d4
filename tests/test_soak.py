"""Soak: a long lockstep flight (>= 30 simulated minutes, the reference changing every 30 s) of the agent
against the real simulator process. Sampled every ~0.5 s of wall time while it flies:
- memory: the RSS of this process (the agent runs in it, through the demo's Python API; the simulator is its
  own process) from /proc/self/status;
- queues: the link's receive queue, the agent's state waiters, the sim's lockstep misses;
- clock: the vehicle's newest time_boot_ms against the newest one the agent answered.

`offboard fly` can fly a sequence of references (`--reference` repeated, `--hold S` each), but it offers no
hook to sample the agent's queues, so this test uses the API (offboard.commands.demo.fly_demo with
agent_overrides={"references": ...}), which is what `offboard fly` runs.
"""

import asyncio
import re
import time

import numpy as np
import pytest

SIM_MINUTES = 30
HOLD_S = 30.0
# a cycle of references (paper axes about the scenario origin), each inside X ⊖ Z, steps small enough that
# the state after a change lies in the new reference's X_N
CYCLE = [(0.0, 0.0, 0.0), (0.3, 0.3, 0.2), (0.0, 0.5, 0.4), (-0.3, 0.2, 0.2)]
LOCKSTEP_TIMEOUT_S = 10.0


def rss_kib() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


def report_history_bytes(rep) -> int:
    """A lower bound of what the FlightReport's per-sample lists hold (tuples of floats/ints, floats)."""
    n = 0
    for name in ("lpn", "targets", "sent", "latency_ns"):
        lst = getattr(rep, name)
        if lst:
            n += len(lst) * (56 + 8 + len(lst[0]) * 32)  # tuple header + list slot + boxed numbers
    n += (len(rep.solve_times_s) + len(rep.in_tube)) * 32
    return n


@pytest.fixture(scope="module")
def soak(tmp_path_factory):
    """Fly the soak once for the tests below: (summary, samples array, sim output lines, wall seconds)."""
    from offboard import TubeDesign
    from offboard.flights.demo import fly_demo

    n_refs = int(SIM_MINUTES * 60 / HOLD_S)
    refs = [CYCLE[k % len(CYCLE)] for k in range(n_refs)]
    design = TubeDesign.from_scenario(None)
    for r in CYCLE:
        design.check_reference(np.array(r))
    samples = []  # (wall, rss KiB, link queue, waiters, vehicle ms, answered ms, report history bytes)
    holder = {}

    def on_sim(sim, agent):
        holder["sim"], holder["agent"] = sim, agent
        holder["task"] = asyncio.get_running_loop().create_task(sample(agent))

    async def sample(agent):
        while True:
            await asyncio.sleep(0.5)
            if agent.phase in ("tube", "tube_done"):
                st = agent.streamer
                samples.append((time.monotonic(), rss_kib(), agent.link._queue.qsize(), agent.reader.waiting,
                                agent.state.time_boot_ms, st.time_boot_ms if st.time_boot_ms is not None else -1,
                                report_history_bytes(agent.report)))

    tmp_path = tmp_path_factory.mktemp("soak")
    t0 = time.monotonic()
    # lockstep waits up to LOCKSTEP_TIMEOUT_S wall seconds for each answer, as a Monte Carlo flight does: with one
    # pytest-xdist worker per core this process can be starved for over the simulator's default 0.5 s, and a miss
    # then would measure the machine, not the agent (the answer lag in vehicle time is checked below)
    s = asyncio.run(fly_demo(controller="modified", seed=4, out=tmp_path, design=design, plots=False,
                             duration_s=HOLD_S, on_sim=on_sim, agent_overrides={"references": refs},
                             sim_extra=("--lockstep-timeout", str(LOCKSTEP_TIMEOUT_S))))
    wall = time.monotonic() - t0
    holder["task"].cancel()
    return s, np.array(samples, dtype=float), holder["sim"].output, wall


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_soak_30_minutes_lockstep_memory_clock_queues(soak):
    s, S, sim_output, wall = soak
    assert s["outcome"] == "completed", s["message"]
    assert s["duration_s"] >= SIM_MINUTES * 60 - 1
    assert s["violations"] == {"state": 0, "input": 0}, s["violations"]
    assert len(S) >= 20, (len(S), wall)

    # queues: the link's receive queue is drained at once, no waiter piles up
    assert S[:, 2].max() <= 50, S[:, 2].max()
    assert S[:, 3].max() <= 3
    # clock: the agent answers the vehicle's newest state: never more than one control period behind
    lag_ms = S[:, 4] - S[:, 5]
    assert lag_ms.max() <= 100 + 20, lag_ms.max()
    # lockstep never timed out over the half hour (every boundary answered, within LOCKSTEP_TIMEOUT_S of wall time)
    stop = [ln for ln in sim_output if "lockstep holds" in ln]
    assert stop, sim_output[-5:]
    holds, misses = map(int, re.search(r"lockstep holds (\d+) misses (\d+)", stop[-1]).groups())
    assert misses == 0 and holds >= SIM_MINUTES * 600 * 0.95, stop[-1]
    # memory: flat once the controllers are built: from the first third of the tube phase to its end, the
    # RSS grows by less than 16 MiB beyond what the report's own per-sample history explains
    k = len(S) // 3
    growth_kib = S[-1, 1] - S[k, 1]
    history_kib = (S[-1, 6] - S[k, 6]) / 1024
    assert growth_kib - history_kib < 16 * 1024, (growth_kib, history_kib)
    print(f"\nsoak: {s['duration_s']:.0f} s of vehicle time in {wall:.1f} s wall; RSS {S[0, 1] / 1024:.1f} -> "
          f"{S[-1, 1] / 1024:.1f} MiB (report history {S[-1, 6] / 2**20:.1f} MiB); max link queue "
          f"{S[:, 2].max():.0f}; max answer lag {lag_ms.max():.0f} ms; lockstep holds {holds}, misses {misses}; "
          f"statuses {s['statuses']}")




@pytest.mark.slow
@pytest.mark.timeout(300)
def test_soak_agent_memory_is_flat_including_its_report(soak):
    _, S, _, _ = soak
    k = len(S) // 3
    growth_mib = (S[-1, 1] - S[k, 1]) / 1024
    assert growth_mib < 16, f"RSS grew {growth_mib:.1f} MiB over the last 2/3 of a 30 min flight"
