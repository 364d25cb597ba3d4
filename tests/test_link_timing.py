"""W's term for the link's timing (offboard/identify/link_timing.py): a setpoint that takes effect up to ±j off
the time assumed. The bound holds for every switching pattern, is reached by the worst one, and goes through
identify (--link-jitter, --jitter-budget), the scenario (link_jitter_s) and fly's closing lines."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

from offboard.cli import main
from offboard.control.scenario import load_scenario
from offboard.flights.summary import format_tube_lines
from offboard.identify.link_timing import accepts, jitter_budget, link_timing_box, widened

DT = 0.1


def period_residual(u_prev, u, u_next, eps_k, eps_next, tau=0.0, spill=0.0, n=2000):
    """(w_p, w_v) of one period [0, DT] on one axis, flown exactly: the vehicle flies u_prev until eps_k, u until
    DT + eps_next, then u_next, against the model (u over the whole period). With a lag (time constant tau) in
    front, both start from the settled state u, the vehicle's off by `spill` (m/s^2: what earlier switches off
    time left in it). Fine Euler steps."""
    h = (DT + 0.05) / n
    t = np.arange(n) * h
    cmd = np.where(t < eps_k, u_prev, np.where(t < DT + eps_next, u, u_next))
    model_cmd = np.full(n, u)
    out = []
    for c, a_start in ((cmd, u + spill), (model_cmd, u)):
        a = a_start
        p = v = 0.0
        for k in range(n):
            if t[k] >= DT - 1e-12:
                break
            if tau > 0:
                a += (c[k] - a) * (1 - math.exp(-h / tau))
            else:
                a = c[k]
            p += v * h + 0.5 * a * h * h
            v += a * h
        out.append((p, v))
    return out[0][0] - out[1][0], out[0][1] - out[1][1]


def test_the_bound_holds_for_every_pattern_and_the_worst_reaches_it():
    j, lo, hi = 0.004, -1.0, 1.0
    half = link_timing_box(DT, 0.0, [lo] * 3, [hi] * 3, j)
    assert half[1] == pytest.approx(2 * j * (hi - lo)) and half[0] == pytest.approx(half[1] * DT)
    rng = np.random.default_rng(7)
    worst = np.zeros(2)
    for _ in range(150):
        u_prev, u, u_next = rng.uniform(lo, hi, 3)
        e1, e2 = rng.uniform(-j, j, 2)
        wp, wv = period_residual(u_prev, u, u_next, max(e1, 0.0), min(e2, 0.0))
        worst = np.maximum(worst, np.abs([wp, wv]))
    assert np.all(worst <= half[:2] * 1.001), (worst, half[:2])
    # late start and early end, the commands at U's two corners: w_v reaches the bound (within Euler's error)
    wp, wv = period_residual(lo, hi, lo, j, -j)
    assert abs(wv) == pytest.approx(half[1], rel=0.02) and abs(wp) <= half[0]
    # and a jitter half again as large breaks it: the term is not a blanket
    wp, wv = period_residual(lo, hi, lo, 1.5 * j, -1.5 * j)
    assert abs(wv) > half[1] * 1.4


def test_a_lag_axis_spreads_the_same_area_and_the_bound_still_holds():
    j, tau = 0.005, 0.02
    half = link_timing_box(DT, [0.0, 0.0, tau], [-1.0] * 3, [1.0] * 3, j)
    c = 1.0 / (1.0 - math.exp(-DT / tau))
    assert half[5] == pytest.approx(2 * j * 2.0 * c) and half[1] == pytest.approx(2 * j * 2.0)
    rng = np.random.default_rng(3)
    for _ in range(60):
        u_prev, u, u_next = rng.uniform(-1, 1, 3)
        e1, e2 = rng.uniform(-j, j, 2)
        # the lag's state at the period's start carries what the previous period's switches left in it
        spill = rng.uniform(-1, 1) * 2 * j * 2.0 / tau * math.exp(-DT / tau)
        wp, wv = period_residual(u_prev, u, u_next, max(e1, 0.0), min(e2, 0.0), tau=tau, spill=spill)
        assert abs(wv) <= half[5] * 1.001 and abs(wp) <= half[4] * 1.001


def test_bad_jitter_is_refused():
    with pytest.raises(ValueError):
        link_timing_box(DT, 0.0, [-1] * 3, [1] * 3, -0.001)
    with pytest.raises(ValueError):
        link_timing_box(DT, 0.0, [-1] * 3, [1] * 3, float("nan"))


def _boxed_paper(w_v: float):
    sc = load_scenario(None)
    w = np.tile([w_v * DT / 2, w_v], 3)
    return replace(sc, disturbance=replace(sc.disturbance, w_lower=-w, w_upper=w))


@pytest.mark.slow
def test_the_budget_is_the_largest_jitter_the_design_accepts():
    sc = _boxed_paper(0.01)
    b = jitter_budget(sc, hi_s=0.02, resolution_s=2e-4)
    assert b is not None and 0.0 < b < 0.02
    assert accepts(widened(sc, b)) and not accepts(widened(sc, b + 4e-4))
    assert widened(sc, b).disturbance.link_jitter_s == pytest.approx(b)
    assert jitter_budget(_boxed_paper(0.5)) is None  # W itself is too large: no budget at all


@pytest.mark.slow
def test_identify_link_jitter_widens_w_by_the_term_and_fly_says_when_the_link_is_wider(tmp_path, capsys):
    from tests.test_identify import write_synthetic_tlog

    log = write_synthetic_tlog(tmp_path / "quiet.tlog", tau=0.005, noise=0.05, seed=3)
    code = main(["identify", str(log), "--out", str(tmp_path / "a.toml"), "--json"])
    a = json.loads(capsys.readouterr().out)
    code_b = main(["identify", str(log), "--out", str(tmp_path / "b.toml"), "--json", "--link-jitter", "0.002",
                   "--jitter-budget"])
    b = json.loads(capsys.readouterr().out)
    assert code == 0 and code_b == 0
    sa, sb = load_scenario(tmp_path / "a.toml"), load_scenario(tmp_path / "b.toml")
    half = link_timing_box(sa.dt, sa.tau_s, sa.u_lower, sa.u_upper, 0.002)
    assert np.allclose(sb.disturbance.w_upper, sa.disturbance.w_upper + half, atol=2e-6)
    assert np.allclose(sb.disturbance.w_lower, sa.disturbance.w_lower - half, atol=2e-6)
    assert sa.disturbance.link_jitter_s == 0.0 and sb.disturbance.link_jitter_s == pytest.approx(0.002)
    assert b["link_jitter_s"] == 0.002 and np.allclose(b["W_link_half_widths"], half)
    assert a["jitter_budget_s"] is None and b["budget_asked"] and not a["budget_asked"]
    if b["jitter_budget_s"] is not None:  # the design accepts W (+ up to the budget's link term)
        assert accepts(widened(sa, b["jitter_budget_s"]))
    assert ("link_jitter_s = 0.002" in (tmp_path / "b.toml").read_text())

    # fly's closing lines: a residual outside W on a link wider than the term W holds says so, in one place
    tube = {"steps": 100, "max_z_gauge": 0.5, "residual_outside_W": 1, "residual_steps": 99, "in_tube_fraction": 1.0,
            "age_s": {"p50": 0.04, "max": 0.05}, "link_jitter_covered_s": 0.002}
    link = {"latency_ms": {"samples": 40, "p50": 20.0, "p99": 29.0, "max": 30.0}, "loss_fraction": 0.1,
            "mavlink_lost": 1, "mavlink_received": 9, "duplicates": 0, "reordered": 0, "stale_periods": 0}
    lines = format_tube_lines(tube, link)
    assert any("±2 ms" in ln and "9.0 ms" in ln and "--link-jitter" in ln for ln in lines), lines
    assert len(format_tube_lines({**tube, "residual_outside_W": 0}, link)) == len(lines) - 1
    assert len(format_tube_lines({**tube, "link_jitter_covered_s": 0.01}, link)) == len(lines) - 1
    assert len(format_tube_lines({**tube, "link_jitter_covered_s": None}, link)) == len(lines) - 1  # W not a box


@pytest.mark.slow
def test_bad_link_jitter_input_is_one_line_exit_2(tmp_path, capsys):
    head = ["identify", "x.tlog", "--out", str(tmp_path / "s.toml")]
    for extra, words in ((["--link-jitter", "-1"], "--link-jitter"), (["--rate", "50"], "only with --connect"),
                         (["--setpoint-copies", "2"], "only with --connect")):
        argv = head + extra
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1 and words in err, (argv, err)
    bad = tmp_path / "bad.toml"
    text = load_scenario_text()
    bad.write_text(re.sub(r"(?m)^\[disturbance\]$", "[disturbance]\nlink_jitter_s = 0.002", text, count=1))
    code = main(["design", "--scenario", str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "link_jitter_s" in err and "w_lower" in err, err


def load_scenario_text() -> str:
    from importlib import resources

    return resources.files("offboard").joinpath("scenarios", "paper.toml").read_text()
