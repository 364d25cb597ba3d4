"""Scenario files: validation errors name the field and the fix; the CLI exits 2 with one line, no traceback."""

import subprocess
import sys
import tomllib
from importlib import resources

import pytest

from offboard.control.scenario import load_scenario, parse_scenario
from offboard.errors import ConfigError


def paper_data() -> dict:
    return tomllib.loads(resources.files("offboard").joinpath("scenarios", "paper.toml").read_text())


def test_paper_scenario_loads_with_the_papers_numbers():
    s = load_scenario()
    assert s.dt == 0.1 and s.N == 15
    assert s.Q.diagonal().tolist() == [10, 1, 10, 1, 10, 1] and s.P.diagonal().tolist() == [0.1] * 3
    assert s.k_poles == (0.7, 0.6) and s.kf_poles == (0.95, 0.9)
    assert s.tube_method == "rpi_sequence" and s.tube_iterations == 6
    assert s.x0.tolist() == [0.5, 0, 0.5, 0, 0.5, 0]
    assert s.x_lower.tolist() == [-5, -1, -0.5, -1, -0.2, -1] and s.x_upper.tolist() == [5, 1, 1, 1, 1, 1]
    assert s.disturbance.wall_axis == "y" and s.disturbance.wall_normal.tolist() == [0, 1, 0]
    assert not s.coupled


def _mutate(path, value):
    d = paper_data()
    t = d
    for k in path[:-1]:
        t = t[k]
    if value is None:
        del t[path[-1]]
    else:
        t[path[-1]] = value
    return d


@pytest.mark.parametrize("path, value, words", [
    (("dt",), -0.1, ["dt", ">= 0.001 s"]),
    (("dt",), 1e-104, ["dt", ">= 0.001 s"]),  # (not the random_hold_s it would default)
    (("horizon",), 1.5, ["horizon", "integer"]),
    (("weights", "Q"), [10, -1], ["[weights] Q", "> 0"]),
    (("weights", "P"), "x", ["[weights] P"]),
    (("constraints", "x_lower"), [1, -1, -0.5, -1, -0.2, -1], ["x_lower", "origin"]),
    (("constraints", "u_upper"), [1, 1], ["[constraints] u_upper", "3"]),
    (("feedback", "k_poles"), [1.2, 0.5], ["k_poles", "Schur"]),
    (("feedback", "kf_poles"), [0.9, 0.9], ["kf_poles", "distinct"]),
    (("feedback", "k_poles"), None, ["k_poles", "missing"]),
    (("tube", "method"), "magic", ["[tube] method", "rpi_sequence"]),
    (("disturbance", "wall_axis"), "w", ["wall_axis"]),
    (("disturbance", "wall_position_m"), -0.3, ["wall_position_m", "reaches the wall"]),
    (("disturbance", "wall_decay"), 0.3, ["wall_decay", "unknown key"]),
    (("initial", "x0"), [0, 0, 0], ["x0", "6"]),
])
def test_bad_field_is_named(path, value, words):
    with pytest.raises(ConfigError) as e:
        parse_scenario(_mutate(path, value), "bad.toml")
    msg = str(e.value)
    assert "bad.toml" in msg and "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_scenario(tmp_path / "nope.toml")
    p = tmp_path / "broken.toml"
    p.write_text("dt = = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(p)


@pytest.mark.slow
def test_cli_bad_scenario_exits_2_one_line_no_traceback(tmp_path):
    text = resources.files("offboard").joinpath("scenarios", "paper.toml").read_text()
    p = tmp_path / "bad.toml"
    p.write_text(text.replace("k_poles = [0.7, 0.6]", "k_poles = [0.7, 1.6]"))
    out = subprocess.run([sys.executable, "-m", "offboard", "design", "--scenario", str(p)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "k_poles" in lines[0], out.stderr


@pytest.mark.slow
def test_cli_bad_poles_flag_exits_2():
    out = subprocess.run([sys.executable, "-m", "offboard", "design", "--kf-poles", "0.9"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--kf-poles" in out.stderr and "Traceback" not in out.stderr
