"""Every command takes a scenario that `offboard calibrate` (or identify) writes: a lag model (3 states on an
axis), poles per axis, an identified W box with the forces on top, and a [vehicle] section. The bundled profile
is such a scenario; each command runs on it through the real command line."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

from offboard.cli import main

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "offboard" / "scenarios" / "bundled-px4.toml"


def run_cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_the_bundled_profile_is_a_lag_model_with_per_axis_poles():
    from offboard import load_scenario

    sc = load_scenario(PROFILE)
    assert sc.n_axis == 3 and sc.per_axis_poles and sc.vehicle is not None and sc.disturbance.box_plus_forces


def test_design_takes_it(tmp_path):
    code, out, err = run_cli(["design", "--scenario", PROFILE, "--json", "--plot", tmp_path])
    assert code == 0, err
    d = json.loads(out)
    assert d["model"]["kind"] == "first_order_lag" and d["model"]["states"] == ["p", "v", "a"]
    assert any(tmp_path.glob("*.png"))


@pytest.mark.slow
def test_demo_and_plot_take_it_and_draw_the_phase_plane(tmp_path):
    """The lag model's Z has three coordinates: the phase plot projects it on (p_y, v_y)."""
    out = tmp_path / "run"
    code, _, err = run_cli(["demo", "--scenario", PROFILE, "--out", out, "--controller", "modified"])
    assert code == 0, err
    for name in ("positions.png", "inputs.png", "phase_y.png"):
        assert (out / name).stat().st_size > 1000
        (out / name).unlink()
    code, _, err = run_cli(["plot", out])
    assert code == 0, err
    assert (out / "phase_y.png").is_file()


def test_the_phase_plot_projects_a_three_state_z():
    from offboard import TubeDesign
    from offboard.plots import _z_projection

    V = _z_projection(TubeDesign.from_scenario(PROFILE), (2, 3))
    assert V is not None and V.shape[1] == 2 and len(V) >= 3


@pytest.mark.slow
@pytest.mark.parametrize("loop, runs", [("linear", 3), ("udp", 1)])
def test_montecarlo_takes_it(tmp_path, loop, runs):
    code, out, err = run_cli(["montecarlo", "--scenario", PROFILE, "--loop", loop, "--runs", runs, "--controller",
                              "both", "--strict", "--out", tmp_path / "mc"])
    assert code == 0, err[-2000:] + out[-2000:]


@pytest.mark.slow
def test_tune_takes_it(tmp_path):
    code, out, err = run_cli(["tune", "--scenario", PROFILE, "--k-poles", "0.8,0.7 0.9,0.8", "--kf-poles",
                              "0.95,0.9", "--runs", "1", "--steps", "20", "--out", tmp_path])
    assert code == 0, err[-2000:]
    assert (tmp_path / "tuning.csv").is_file()


@pytest.mark.slow
def test_reproduce_takes_its_w_beside_the_papers(tmp_path):
    """reproduce draws the paper's figures: the profile's W can stand beside the fit (--vehicle-scenario)."""
    code, out, err = run_cli(["reproduce", "--vehicle-scenario", PROFILE, "--out", tmp_path, "--steps", "20"])
    assert code == 0, err[-2000:]
    assert (tmp_path / "report.md").is_file()


def test_reproduce_refuses_a_lag_model_for_the_papers_figures_in_one_line(tmp_path):
    code, out, err = run_cli(["reproduce", "--scenario", PROFILE, "--out", tmp_path])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "offboard design" in err, err
