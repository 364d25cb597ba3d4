"""Honest reporting of the tube MPC flights: what the guarantee rests on, measured, and said.

Real parts only: the simulator process over UDP on 127.0.0.1, the real agent and link, the netem proxy
(offboard/netem/proxy.py) for a lossy, delayed link, the `offboard fly` / `demo` / `montecarlo` CLIs.
- a demo's summary (and summary.json) carries the tube figures (in-tube fraction, worst Z gauge, residuals
  outside W, stale periods) and the link's (loss by sequence number, latency, probes), each checked against
  the flight's own logs (steps.csv, the tlog re-read with pymavlink);
- through netem at 10% loss and 40 ms each way (real time) the reported loss matches the proxy's, duplicates
  are not counted as losses, the latency p50 is the configured delay, and the controller is given the state's
  age (measurement age + uplink latency);
- a scenario with a far too small W (still designed) breaks the tube: `offboard fly` says "completed, tube NOT
  held on N steps (...)" and exits 0, or 1 with --strict; `demo --strict` and `montecarlo --strict` too.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from conftest import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "offboard" / "scenarios" / "paper.toml"
ENV = {**os.environ, "MAVLINK20": "1"}
TUBE_LINE = re.compile(r"completed, tube NOT held on (\d+) steps? \(x - x̄ outside Z on (\d+)"
                       r"(?:, residual outside W on (\d+))?\)")


def tiny_w_scenario(tmp_path) -> Path:
    """The paper's scenario with W = ±(0.0005 m, 0.002 m/s) on every axis: it still designs (a tiny Z), but
    the simulated vehicle's one-step residuals are far larger, so the tube cannot hold."""
    text = PAPER.read_text().split("\n[disturbance]")[0]
    text += ("\n[disturbance]\nw_lower = [-0.0005, -0.002, -0.0005, -0.002, -0.0005, -0.002]\n"
             "w_upper = [0.0005, 0.002, 0.0005, 0.002, 0.0005, 0.002]\n")
    p = tmp_path / "tiny_w.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def design():
    from offboard import TubeDesign

    return TubeDesign.from_scenario(None)


def tlog_seq_loss(tlog, system=1):
    """Frames lost by the vehicle's sequence numbers, recomputed from the tlog (every frame received)."""
    from offboard.logs import read_tlog

    last, lost, n = {}, 0, 0
    for m in read_tlog(tlog):
        if m.get_srcSystem() != system:
            continue
        key, seq = (m.get_srcSystem(), m.get_srcComponent()), m.get_seq()
        if key in last:
            gap = (seq - last[key] - 1) % 256
            if 0 < gap < 128:
                lost += gap
            if gap < 128 and seq != last[key]:
                last[key] = seq
        else:
            last[key] = seq
        n += 1
    return n, lost


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_demo_summary_carries_tube_and_link_figures_that_match_its_logs(tmp_path, design):
    from offboard.flights.demo import fly_demo
    from offboard.flights.summary import format_summary
    from offboard.logs import read_steps
    from offboard.montecarlo.stats import z_gauge

    s = asyncio.run(fly_demo(out=tmp_path, design=design, plots=False, duration_s=2.0,
                             sim_extra=("--startup", "instant")))
    assert s["outcome"] == "completed", s["message"]
    t, ln = s["tube"], s["link"]
    assert json.loads((tmp_path / "summary.json").read_text())["tube"] == json.loads(json.dumps(t))
    st = read_steps(tmp_path / "steps.csv")
    w = (st["time_boot_ms"] >= s["tube_phase"]["start_boot_ms"]) & (st["time_boot_ms"] < s["tube_phase"]["end_boot_ms"])
    assert t["steps"] == s["steps"] == int(w.sum()) >= 20
    assert t["outside_tube"] == int((~st["in_tube"][w]).sum())
    assert t["in_tube_fraction"] == pytest.approx(1 - t["outside_tube"] / t["steps"]) == s["in_tube_fraction"]
    g = z_gauge(design, st["x"][w] - st["x_bar"][w])  # from the CSV's 6 significant digits
    assert 0.0 < t["max_z_gauge"] < 50 and t["max_z_gauge"] == pytest.approx(g.max(), rel=1e-3, abs=1e-4)
    assert 0 <= t["residual_outside_W"] <= t["residual_steps"] <= t["steps"]
    assert t["tube_held"] == (t["tube_not_held_steps"] == 0)
    assert t["tube_not_held_steps"] >= max(t["outside_tube"], t["residual_outside_W"])
    assert t["stale_periods"] == 0 and ln["stale_periods"] == 0  # lockstep: every boundary answered
    # the link: loopback loses nothing; the count agrees with the tlog's own sequence numbers
    n, lost = tlog_seq_loss(s["tlog"])
    assert ln["mavlink_lost"] == lost == 0 and ln["loss_fraction"] == 0.0
    # the tlog keeps recording for a moment after the summary's counters are read (landing, shutdown)
    assert n - max(10, 0.02 * n) <= ln["mavlink_received"] <= n and ln["per_component"]["1/1"]["received"] > 500
    # lockstep: no probes (the vehicle's clock waits for each answer), so no latency and no age
    assert ln["latency_ms"]["samples"] == 0 and ln["latency_ms"]["p50"] is None
    assert t["age_s"]["max"] == 0.0
    text = format_summary(s)
    assert "worst Z gauge" in text and "MAVLink loss 0.0%" in text and "latency n/a" in text
    assert text.splitlines()[0].endswith(s["outcome_line"])


async def _proxy_flight(tmp_path, design, forward, reverse, hold_s, probe_hz, state_rate_hz=50.0):
    """A real-time flight (speedup 1, instant start-up) with every datagram through a netem UdpProxy."""
    from offboard.agent import Agent, AgentConfig, default_reference_ned
    from offboard.flights.demo import sim_disturbance_args
    from offboard.frames import ReferenceFrame
    from offboard.link.connection import Link
    from offboard.logs import StepLog, TlogWriter
    from offboard.netem.proxy import UdpProxy
    from offboard.processes.simulator import SimProcess

    agent_port, proxy_port = free_port(), free_port()
    proxy = UdpProxy(("127.0.0.1", proxy_port), ("127.0.0.1", agent_port), forward=forward, reverse=reverse,
                     seed=7)
    await proxy.start()
    cfg = AgentConfig(hold_s=hold_s, timesync_probe_hz=probe_hz, state_rate_hz=state_rate_hz)
    frame = ReferenceFrame(default_reference_ned(design.scenario.x0, cfg.altitude_m))
    sim = SimProcess(agent_port=proxy_port, lockstep=False, speedup=1.0, seed=7, period_s=design.dt,
                     extra=sim_disturbance_args(design.scenario, frame), startup="instant")
    tlog = TlogWriter(tmp_path / "flight.tlog")
    await sim.start()
    link = Link(f"udpin:127.0.0.1:{agent_port}", tlog=tlog)
    seen_ages = []
    try:
        await link.open()
        agent = Agent(link, design, cfg, steplog=StepLog(tmp_path / "steps.csv"))
        orig = agent.tube.ctrl_step

        def spy(x_rel, tb, age_s):  # what the controller is given
            seen_ages.append(age_s)
            return orig(x_rel, tb, age_s)
        agent.tube.ctrl_step = spy
        report = await agent.run()
    finally:
        await link.close()
        tlog.close()
        await sim.stop()
        await proxy.stop()
    return report, proxy, seen_ages


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_netem_loss_and_latency_are_measured_and_the_age_is_given_to_the_controller(tmp_path, design):
    from offboard.flights.summary import flight_summary, format_flight_summary
    from offboard.netem.proxy import Impairment

    delay = 0.040
    fwd = Impairment(loss=0.10, delay_s=delay, duplicate=0.05)  # vehicle -> agent
    rev = Impairment(loss=0.10, delay_s=delay)                  # agent -> vehicle
    # the state at 10 Hz, one a control period: a lost one leaves its period without a fresh state
    # 6 s of tube: ~60 periods, so that some lose their state (a 10 % loss leaves all 40 of a 4 s tube with a
    # state 1.5 % of the time: it happened once in CI)
    report, proxy, ages = asyncio.run(_proxy_flight(tmp_path, design, fwd, rev, hold_s=6.0, probe_hz=5.0,
                                                    state_rate_hz=10.0))
    assert report.outcome == "completed", report.message
    ln, c = report.link, proxy.counters["forward"]
    proxy_loss = c.dropped_loss / c.received
    print(f"\nnetem 10% loss, {delay * 1e3:.0f} ms each way: reported loss {100 * ln['loss_fraction']:.1f}% "
          f"(proxy {100 * proxy_loss:.1f}%), duplicates {ln['duplicates']} (proxy {c.duplicated}), latency "
          f"p50 {ln['latency_ms']['p50']:.1f} ms p99 {ln['latency_ms']['p99']:.1f} ms over "
          f"{ln['latency_ms']['samples']} round trips, age given p50 {1e3 * np.median(ages):.1f} ms, "
          f"stale periods {report.stale_periods}")
    assert 0.06 < ln["loss_fraction"] < 0.14 and abs(ln["loss_fraction"] - proxy_loss) < 0.02
    assert abs(ln["duplicates"] - c.duplicated) <= 5 and ln["duplicates"] > 20  # a duplicate is not a loss
    lat = ln["latency_ms"]
    assert lat["samples"] >= 20 and ln["timesync_probes"]["unanswered"] >= 2  # ~19% of the probes lost
    assert delay * 1e3 - 2 <= lat["p50"] <= delay * 1e3 + 12 and lat["p99"] >= lat["p50"]
    assert ln["clock"]["trusted"] and ln["clock"]["rate"] == pytest.approx(1.0, abs=0.02)
    # the controller was told how old each state is: ~ the downlink delay + the uplink delay
    a = np.array(ages)
    assert np.median(a[a > 0]) == pytest.approx(2 * delay, abs=0.03) and np.mean(a > 0) > 0.7
    # stale periods: the tube window's control periods in which no state arrived (from the tlog)
    from offboard.logs import read_tlog

    t0, t1 = report.tube_start_ms, report.tube_end_ms
    got = {m.time_boot_ms // 100 for m in read_tlog(tmp_path / "flight.tlog", ["LOCAL_POSITION_NED"])
           if m.get_srcSystem() == 1 and t0 <= m.time_boot_ms < t1}
    missing = len(set(range(t0 // 100, t1 // 100)) - got)
    assert abs(report.stale_periods - missing) <= 2, (report.stale_periods, missing)
    assert report.stale_periods >= 1 or missing == 0, (report.stale_periods, missing)
    s = flight_summary(report, design, _frame(report, design))
    assert s["link"]["stale_periods"] == report.stale_periods
    lines = format_flight_summary(s)
    assert any(line.startswith("link: MAVLink loss") and "latency p50" in line for line in lines), lines


def _frame(report, design):
    from offboard.agent import default_reference_ned
    from offboard.frames import ReferenceFrame

    return ReferenceFrame(report.reference_ned or default_reference_ned(design.scenario.x0, 2.0))


async def _fly_cli(tmp_path, scenario, *extra, name="fly"):
    """`offboard fly` (its own process) against the simulator (lockstep, instant start-up)."""
    from offboard.processes.simulator import SimProcess

    sim = SimProcess(lockstep=True, seed=0, startup="instant")
    await sim.start()
    try:
        p = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "offboard", "fly", "--connect", sim.url, "--scenario", str(scenario),
            "--hold", "2", "--quiet", "--json", "--tlog", str(tmp_path / f"{name}.tlog"),
            "--steps", str(tmp_path / f"{name}.csv"), *extra,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, cwd=ROOT, env=ENV)
        out, err = await asyncio.wait_for(p.communicate(), 80)
    finally:
        await sim.stop()
    return p.returncode, out.decode(), err.decode()


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_fly_with_a_too_small_w_says_tube_not_held_and_strict_exits_1(tmp_path):
    from offboard.logs import read_steps

    scen = tiny_w_scenario(tmp_path)

    async def both():
        return await asyncio.gather(_fly_cli(tmp_path, scen, name="plain"),
                                    _fly_cli(tmp_path, scen, "--strict", name="strict"))

    (rc0, out0, err0), (rc1, out1, err1) = asyncio.run(both())
    for rc, out, err, name, want in ((rc0, out0, err0, "plain", 0), (rc1, out1, err1, "strict", 1)):
        assert rc == want, (name, err[-2000:])
        s = json.loads(out.strip().splitlines()[-1])
        assert s["outcome"] == "completed" and not s["tube"]["tube_held"]
        m = TUBE_LINE.search(err)
        assert m, err[-2000:]
        assert f"offboard fly: {s['outcome_line']}: " in err and m.group(0) == s["outcome_line"]
        n, outside_z = int(m.group(1)), int(m.group(2))
        st = read_steps(tmp_path / f"{name}.csv")
        w = ((st["time_boot_ms"] >= s["tube_phase"]["start_boot_ms"])
             & (st["time_boot_ms"] < s["tube_phase"]["end_boot_ms"]))
        assert outside_z == s["tube"]["outside_tube"] == int((~st["in_tube"][w]).sum()) > 0
        assert n == s["tube"]["tube_not_held_steps"] >= outside_z
        if m.group(3) is not None:
            assert int(m.group(3)) == s["tube"]["residual_outside_W"]
            assert n <= outside_z + int(m.group(3))
        assert s["tube"]["max_z_gauge"] > 1.0
        assert ("--strict" in err) == (name == "strict")


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_demo_and_montecarlo_strict_exit_1_when_the_tube_broke_with_estimate_noise(tmp_path):
    scen = tiny_w_scenario(tmp_path)
    p = subprocess.run([sys.executable, "-m", "offboard", "demo", "--scenario", str(scen), "--duration", "1",
                        "--no-plots", "--out", str(tmp_path / "demo"), "--estimate-noise", "mocap", "--strict"],
                       capture_output=True, text=True, timeout=150, cwd=ROOT, env=ENV)
    assert p.returncode == 1, p.stderr[-2000:]
    assert TUBE_LINE.search(p.stdout.splitlines()[0]), p.stdout
    assert "demo: --strict: completed, tube NOT held" in p.stderr
    s = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert s["estimate_noise"] == "mocap" and s["outcome"] == "completed" and not s["tube"]["tube_held"]
    p = subprocess.run([sys.executable, "-m", "offboard", "montecarlo", "--loop", "udp", "--runs", "1",
                        "--controller", "tube", "--scenario", str(scen), "--duration", "1", "--strict", "--json",
                        "--estimate-noise", "px4-sih"], capture_output=True, text=True, timeout=150, cwd=ROOT, env=ENV)
    assert p.returncode == 1, p.stderr[-2000:]
    j = json.loads(p.stdout)
    r = j["controllers"]["tube"]["runs_detail"][0]
    assert j["estimate_noise"] == "px4-sih" and not j["tube_held"] and r["tube_broken"]
    assert r["outside_tube"] > 0 and r["loss_fraction"] == 0.0 and r["latency_p50_ms"] is None
    assert TUBE_LINE.search(r["outcome_line"]) and "tube NOT held in 1 run" in p.stderr


@pytest.mark.slow
def test_montecarlo_strict_on_the_paper_linear_loop_and_estimate_noise_needs_udp():
    p = subprocess.run([sys.executable, "-m", "offboard", "montecarlo", "--runs", "5", "--duration", "2",
                        "--controller", "modified", "--strict", "--json"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=ENV)
    assert p.returncode == 0, p.stderr[-2000:]
    c = json.loads(p.stdout)["controllers"]["modified"]
    assert c["tube_held"] and c["in_tube_fraction"] == 1.0 and c["residual_steps"] == c["steps"] == 100
    assert c["residual_outside_W"] == 0 and c["tube_broken_runs"] == 0
    p = subprocess.run([sys.executable, "-m", "offboard", "montecarlo", "--runs", "1", "--estimate-noise", "mocap"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT, env=ENV)
    assert p.returncode == 2 and "--estimate-noise" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_outcome_line_names_the_steps_and_why():
    from offboard.agent import FlightReport, outcome_line

    r = FlightReport(outcome="completed")
    assert r.outcome_line() == "completed"  # no MPC step: nothing broken
    for v, w in ((1, -1), (0, -1), (1, 0), (0, 0), (1, 1)):
        r.in_tube.append(v)
        r.residual_in_W.append(w)
        r.z_gauge.append(0.5 if v else 1.5)
    f = r.tube_figures()
    assert (f["steps"], f["outside_tube"], f["residual_steps"], f["residual_outside_W"], f["tube_not_held_steps"]) == \
        (5, 2, 3, 2, 3)
    assert f["max_z_gauge"] == 1.5 and f["in_tube_fraction"] == 0.6 and not f["tube_held"]
    assert r.outcome_line(f) == "completed, tube NOT held on 3 steps (x - x̄ outside Z on 2, residual outside W on 2)"
    assert outcome_line("completed", {"tube_not_held_steps": 1, "outside_tube": 1}) == \
        "completed, tube NOT held on 1 step (x - x̄ outside Z on 1)"


def test_outcome_line_names_the_constraint_violations_in_the_telemetry():
    from offboard.agent.report import with_violations

    line = "completed, tube NOT held on 99 steps (x - x̄ outside Z on 93)"
    counted = {"state": 0, "input": 0, "state_samples": 505, "input_samples": 100}
    assert with_violations(line, counted) == line
    assert with_violations(line, {**counted, "state": 36}) == line + "; X violated on 36 of 505 state samples"
    assert with_violations("completed", {"state": 2, "input": 3, "state_samples": 50, "input_samples": 10}) == \
        "completed; X violated on 2 of 50 state samples; U violated on 3 of 10 input samples"
