"""`offboard montecarlo`: seeded closed loops of both controllers, linear in-process and the real simulator over
UDP in lockstep; the measures (margins, Z gauge) are cross-checked against the sets' own membership tests."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def design():
    from offboard import TubeDesign

    return TubeDesign.from_scenario(None)


def test_z_gauge_agrees_with_Z_membership(design):
    """gauge <= 1 exactly on Z: Z's vertices have gauge 1, scaled ones scale it, random points agree with
    Polytope.contains."""
    from offboard.montecarlo.stats import z_gauge

    rng = np.random.default_rng(0)
    for a in design.axes:
        V = a.Z.vertices
        D = np.zeros((len(V), 6))
        D[:, list(a.state_index)] = V
        assert z_gauge(design, D) == pytest.approx(np.ones(len(V)), abs=1e-9)
        assert z_gauge(design, 0.5 * D) == pytest.approx(0.5 * np.ones(len(V)), abs=1e-9)
        assert z_gauge(design, 2.0 * D) == pytest.approx(2.0 * np.ones(len(V)), abs=1e-9)
        lo, hi = V.min(0), V.max(0)
        P = rng.uniform(1.3 * lo, 1.3 * hi, (500, 2))
        D = np.zeros((500, 6))
        D[:, list(a.state_index)] = P
        inside = a.Z.contains(P, tol=0.0)
        g = z_gauge(design, D)
        assert inside.any() and (~inside).any()
        assert np.array_equal(g <= 1.0 + 1e-12, inside)


def test_margins_sign_matches_X_and_U(design):
    from offboard.montecarlo.stats import input_margins, state_margins

    sc = design.scenario
    lo, hi = sc.x_lower, sc.x_upper
    X = np.array([np.zeros(6), 0.999 * hi, 0.999 * lo, hi + 0.01, lo - 0.02])
    m = state_margins(design, X)
    assert m[0] > 0 and m[1] > 0 and m[2] > 0
    assert m[3] == pytest.approx(-0.01) and m[4] == pytest.approx(-0.02)
    assert m[1] == pytest.approx(np.min(0.001 * hi))
    U = np.array([np.zeros(3), sc.u_upper + 0.5, sc.u_lower])
    assert input_margins(design, U) == pytest.approx([1.0, -0.5, 0.0])


def test_random_x0_lies_in_each_controllers_start_set(design):
    from offboard.montecarlo.loops import sample_initial_state

    rng = np.random.default_rng(3)
    for _ in range(20):
        xt = sample_initial_state(design, "tube", rng)
        xm = sample_initial_state(design, "modified", rng)
        for a in design.axes:
            assert a.X_N.contains(xt[list(a.state_index)])
        assert design.contains_initial_state(xm)


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_linear_20_runs_both_controllers_hold_the_tube(design):
    from offboard.montecarlo.campaign import run_montecarlo

    for dist, x0 in (("model", "scenario"), ("extreme", "random")):
        sums = run_montecarlo(design, runs=20, loop="linear", seed=5, disturbance=dist, x0=x0, progress=False)
        assert [s.controller for s in sums] == ["tube", "modified"]
        for s in sums:
            assert s.runs == 20 and s.steps == 20 * 100 and s.failed_runs == 0
            assert (s.state_violations, s.input_violations, s.outside_tube, s.infeasible) == (0, 0, 0, 0), s
            assert s.worst_state_margin >= 0 and s.worst_input_margin >= -1e-9
            assert 0 < s.max_z_gauge <= 1 + 1e-6
            assert s.clean
        # the modified controller rides the boundary of its tube (x is on x̄_0 ⊕ ∂Z); TubeMPC's nominal
        # starts at x0 and its error stays well inside Z under the model's disturbance
        if dist == "model":
            assert sums[1].max_z_gauge == pytest.approx(1.0, abs=1e-4) and sums[0].max_z_gauge < 0.9


def test_linear_runs_are_seeded(design):
    from offboard.montecarlo.loops import linear_run

    a, b, c = (linear_run(design, "tube", s, 30) for s in (7, 7, 8))
    assert a == b and a.max_z_gauge != c.max_z_gauge


def test_bad_options_are_config_errors(design):
    from offboard.montecarlo.campaign import run_montecarlo

    for kw, word in (({"loop": "udp", "disturbance": "extreme"}, "--disturbance"), ({"runs": 0}, "--runs"),
                     ({"loop": "serial"}, "--loop"), ({"duration_s": -1.0}, "--duration"),
                     ({"controllers": ("mpc",)}, "--controller"), ({"loop": "udp", "x0": "random"}, "--x0")):
        with pytest.raises(ConfigError, match=word):
            run_montecarlo(design, **kw, progress=False)


def _cli(*args, timeout=150):
    return subprocess.run([sys.executable, "-m", "offboard", "montecarlo", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env={**os.environ, "MAVLINK20": "1"})


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_cli_table_and_bad_flag(capsys):
    # the table's format and counts (3 runs: test_linear_20_runs_both_controllers_hold_the_tube flies the
    # same 20 model-disturbance runs in-process and checks what they hold)
    p = _cli("--runs", "3", "--controller", "both")
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    assert lines[0].startswith("# offboard montecarlo")
    head = lines[1].split()
    assert head[:6] == ["controller", "loop", "disturb", "runs", "failed", "steps"]
    rows = {ln.split()[0]: ln.split() for ln in lines[3:5]}
    assert set(rows) == {"tube", "modified"}
    for r in rows.values():
        assert r[1:3] == ["linear", "model"] and r[5] == "300"
        assert r[3] == "3" and r[4] == "0" and r[6] == "0" and r[7] == "0"  # runs, failed, state/input viol
    from offboard.cli import main  # the refusal in-process, through the same entry point

    code = main(["montecarlo", "--loop", "udp", "--disturbance", "extreme"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "--disturbance" in err
    for bad, word in ((["--netem-loss", "10%"], "--loop udp only"),
                      (["--loop", "udp", "--netem-loss", "1.5"], "[0, 1]"),
                      (["--loop", "udp", "--netem-delay", "20 parsecs"], "not a time")):
        code = main(["montecarlo", *bad])
        err = capsys.readouterr().err
        assert code == 2 and "Traceback" not in err, err
        assert len(err.strip().splitlines()) == 1 and word in err, err


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_cli_udp_two_runs_json(tmp_path):
    """One flight per controller through the real simulator process: the JSON agrees with each flight's own
    summary.json, and both held X, U and the tube."""
    p = _cli("--loop", "udp", "--runs", "1", "--seed", "2", "--json", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr[-3000:]
    obj = json.loads(p.stdout)
    assert set(obj["controllers"]) == {"tube", "modified"}
    for name, s in obj["controllers"].items():
        assert s["loop"] == "udp" and s["runs"] == 1 and s["failed_runs"] == 0
        assert s["state_violations"] == 0 and s["input_violations"] == 0
        assert s["steps"] >= 100 and s["infeasible"] == 0
        assert 0 < s["max_z_gauge"] <= 1 + 1e-4 and s["worst_state_margin"] > 0
        flight = json.loads((tmp_path / f"{name}-2" / "summary.json").read_text())
        assert flight["outcome"] == "completed" and flight["seed"] == 2
        assert flight["violations"] == {"state": 0, "input": 0}
        assert s["steps"] == flight["steps"]
        assert s["outside_tube"] == round((1 - flight["in_tube_fraction"]) * flight["steps"])


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_cli_udp_ctrl_c_stops_the_loop_and_its_simulator(tmp_path):
    """SIGINT during the first UDP flight: the loop stops (exit 130, one line), no second flight starts, and
    the simulator child it started is gone."""
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-m", "offboard", "montecarlo", "--loop", "udp", "--runs", "3",
                          "--controller", "tube", "--startup", "instant", "--out", str(tmp_path)],
                         cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "MAVLINK20": "1"})
    sims = []
    try:
        deadline = time.monotonic() + 40
        csv = tmp_path / "tube-0" / "steps.csv"
        while time.monotonic() < deadline and not (csv.exists() and csv.read_text().count("\n") > 5):
            for task in Path(f"/proc/{p.pid}/task").glob("*"):
                try:
                    sims += [int(x) for x in (task / "children").read_text().split() if int(x) not in sims]
                except OSError:
                    pass
            time.sleep(0.02)
        assert csv.exists(), "the first flight did not start"
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, (p.returncode, err[-2000:])
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "offboard montecarlo: interrupted"
    assert not (tmp_path / "tube-1").exists()
    assert sims
    time.sleep(0.5)
    for pid in sims:
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
