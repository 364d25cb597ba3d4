"""`offboard design`: the table, --json (its documented schema), --plot, pole overrides; design-level checks."""

import json
import subprocess
import sys

import numpy as np
import pytest

from offboard import TubeDesign
from sets import is_invariant, is_rpi


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "offboard", "design", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.slow
def test_design_table_lists_each_axis():
    out = run_cli()
    assert out.returncode == 0, out.stderr
    for ax in ("axis x:", "axis y:", "axis z:"):
        assert ax in out.stdout
    for word in ("K =", "Z: area", "vertices", "|ū| <=", "X̄_f:", "facets", "X̄_N: area", "ms"):
        assert word in out.stdout


@pytest.mark.slow
def test_design_json_schema_and_plot(tmp_path):
    out = run_cli("--json", "--k-poles", "0.8,0.7", "--kf-poles", "0.9,0.8", "--plot", str(tmp_path))
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["scenario"] == "paper" and d["dt"] == 0.1 and d["N"] == 15
    assert set(d["axes"]) == {"x", "y", "z"}
    y = d["axes"]["y"]
    for k in ("A", "B", "K", "K_f", "Q", "P", "Q_f", "u_bar_bound"):
        assert k in y
    for k in ("W", "X", "U", "Z", "X_bar", "U_bar", "X_f", "X_N"):
        assert set(y[k]) == {"A", "b", "vertices"}
        A, b, V = np.array(y[k]["A"]), np.array(y[k]["b"]), np.array(y[k]["vertices"])
        assert np.all(V @ A.T <= b + 1e-7)  # the vertices satisfy A x <= b
    K = np.array(y["K"])
    Ad, Bd = np.array(y["A"]), np.array(y["B"])
    assert np.allclose(sorted(np.linalg.eigvals(Ad + Bd @ K).real), [0.7, 0.8])
    for ax in "xyz":
        assert (tmp_path / f"design_{ax}.png").stat().st_size > 1000


@pytest.fixture(scope="module")
def design():
    return TubeDesign.from_scenario()


def test_design_sets_satisfy_the_paper(design):
    for a in design.axes:
        AK = a.A + a.B @ a.K
        assert is_rpi(a.Z, AK, a.W)  # Definition 1
        assert a.X.contains(a.Z) and a.X.contains(a.X_bar + a.Z)  # remark of section 3, eq. (10)
        kz = a.K @ a.Z.vertices.T
        assert np.all(kz.min() + a.u_bar_lower >= -1 - 1e-9) and np.all(kz.max() + a.u_bar_upper <= 1 + 1e-9)
        Af = a.A + a.B @ a.K_f
        assert is_invariant(a.X_f, Af) and a.X_bar.contains(a.X_f)  # (13)
        kf = a.K_f @ a.X_f.vertices.T
        assert kf.min() >= a.u_bar_lower[0] - 1e-9 and kf.max() <= a.u_bar_upper[0] + 1e-9
        lhs = Af.T @ a.Q_f @ Af + a.K_f.T @ a.P @ a.K_f - a.Q_f  # condition (14): negative semidefinite
        assert np.max(np.linalg.eigvalsh(lhs)) <= 1e-9
        assert a.X_N.contains(a.X_f)


def test_contains_initial_state_matches_the_qp_feasibility(design):
    rng = np.random.default_rng(3)
    for _ in range(40):
        x = rng.uniform(design.scenario.x_lower, design.scenario.x_upper)
        per_axis = design.contains_initial_state(x)
        lp = all(design._feasible_lp(a, x[list(a.state_index)]) for a in design.axes)
        assert per_axis == lp


def test_tube_distance_sign(design):
    z = np.zeros(6)
    assert design.tube_distance(z, z) < 0
    far = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert design.tube_distance(far, z) > 0.5


def test_infeasible_design_is_a_config_error():
    from offboard.errors import ConfigError

    with pytest.raises(ConfigError, match="KZ"):
        TubeDesign.from_scenario(k_poles=(0.05, 0.01))  # very fast poles: KZ no longer fits in U


def test_tube_too_large_for_X_is_a_config_error():
    from offboard.errors import ConfigError

    with pytest.raises(ConfigError, match="Z ⊄ X on z: the tube Z spans p_z") as e:  # slow poles: Z_6 is taller
        TubeDesign.from_scenario(k_poles=(0.9, 0.8))                                 # than X allows (p_z >= -0.2)
    assert "[constraints] x_lower/x_upper" in str(e.value) and "enlarge X" in str(e.value)


@pytest.mark.slow
def test_design_cli_refuses_x0_outside_X_N(tmp_path):
    from importlib import resources

    text = resources.files("offboard").joinpath("scenarios", "paper.toml").read_text()
    p = tmp_path / "x0.toml"
    p.write_text(text.replace("x0 = [0.5, 0.0, 0.5, 0.0, 0.5, 0.0]", "x0 = [0.5, 0.0, -0.45, -0.9, 0.5, 0.0]"))
    out = run_cli("--scenario", str(p))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    line = out.stderr.strip()
    assert "\n" not in line and "[initial] x0" in line and "X_N" in line


@pytest.mark.parametrize("change", [dict(k_poles=None), dict(kf_poles=None), dict(tube_method="mrpi_outer")])
def test_lqr_gains_and_mrpi_tube_options(change):
    from dataclasses import replace

    from offboard.control.closed_loop import simulate
    from offboard.control.scenario import load_scenario

    d = TubeDesign(replace(load_scenario(), **change))
    for a in d.axes:
        assert is_rpi(a.Z, a.A + a.B @ a.K, a.W) and a.X_f_invariant
    out = simulate(d, "modified", steps=30, seed=1, disturbance="extreme")
    assert list(out["status"]) == ["optimal"] * 30 and np.all(out["in_tube"])
