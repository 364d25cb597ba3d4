"""Fidelity to the paper's one numeric table: the |ū| bounds on the wall axis y with Z = Z_6 for three K tunings.

paper_table.toml carries a W fitted to that table; paper.toml (what the demo and `offboard fly` fly) keeps a W
derived for the vehicle. These tests hold the table scenario to the paper, hold `offboard reproduce` to
printing the residuals, and check that the flight scenario never carries the fitted W.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.control.scenario import load_scenario, parse_scenario
from offboard.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "offboard" / "scenarios" / "paper_table.toml"
PAPER = {(0.3, 0.2): 0.34, (0.7, 0.6): 0.54, (0.9, 0.8): 0.59}
TOL = 0.03


def offboard(*args, timeout=170):
    return subprocess.run([sys.executable, "-m", "offboard", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("poles", list(PAPER))
def test_design_json_on_the_table_scenario_matches_the_paper(poles):
    out = offboard("design", "--scenario", str(TABLE), "--json", "--k-poles", f"{poles[0]},{poles[1]}")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["scenario"] == "paper_table"
    y = d["axes"]["y"]
    bound = min(y["u_bar_bound"])  # the y axis, minimum over its inputs
    assert abs(bound - PAPER[poles]) <= TOL, (poles, bound)
    # the bound is the paper's quantity: what Ū = U ⊖ KZ leaves of U = [-1, 1] on its smaller side
    K, Zv = np.array(y["K"]), np.array(y["Z"]["vertices"])
    kz = K @ Zv.T
    assert bound == pytest.approx(1.0 - max(kz.max(), -kz.min()), abs=1e-9)
    Ub = np.array(y["U_bar"]["vertices"]).ravel()
    assert min(-Ub.min(), Ub.max()) == pytest.approx(bound, abs=1e-9)
    assert np.allclose(sorted(np.linalg.eigvals(np.array(y["A"]) + np.array(y["B"]) @ K).real), sorted(poles))


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_reproduce_prints_the_table_with_residuals(tmp_path):
    out = offboard("reproduce", "--out", str(tmp_path), "--steps", "20")
    assert out.returncode == 0, out.stderr
    rows = re.findall(r"λ\(A\+BK\) = \((\S+), (\S+)\): paper (\S+)\s+(\S+)\s+residual (\S+);", out.stdout)
    assert len(rows) == 3, out.stdout
    for a, b, paper, bound, res in rows:
        poles, paper, bound, res = (float(a), float(b)), float(paper), float(bound), float(res)
        assert paper == PAPER[poles]
        assert res == pytest.approx(bound - paper, abs=1.5e-3)  # printed rounded to 3 decimals
        assert abs(res) <= TOL
    assert "fit (symmetric box, Z_6): a_p =" in out.stdout and "within ±0.03 for a_p in" in out.stdout
    report = (tmp_path / "report.md").read_text()
    head = next(line for line in report.splitlines() if line.startswith("| λ(A+BK) | paper |"))
    for col in ("`paper_table.toml` W, Z_6", "residual", "mRPI", "`paper.toml` W, Z_6", "Z_0 share"):
        assert col in head, col
    for section in ("## The fit", "## Z_0", "matching set (all three within ±0.03)"):
        assert section in report


def test_the_fit_reproduces_the_table_scenario_W():
    """The LP fit, redone from scratch, lands on the box shipped in paper_table.toml, and its matching ranges
    are a real interval around it; the vehicle's derived W, by contrast, does not match the table."""
    from offboard.control import model
    from offboard.control.disturbance import axis_W
    from offboard.control.paper_fit import PAPER_POLES, PAPER_U_BAR, fit_box, u_bar_bound

    A, B = model.double_integrator(0.1)
    fit = fit_box(A, B, PAPER_POLES, PAPER_U_BAR, 6)
    assert fit["worst"] <= TOL
    assert np.all(np.abs(fit["bounds"] - np.array(PAPER_U_BAR)) <= fit["worst"] + 1e-9)
    sc = load_scenario(TABLE)
    ap, av = sc.disturbance.w_upper[2:4]
    assert ap == pytest.approx(fit["a_p"], rel=2e-3) and av == pytest.approx(fit["a_v"], rel=2e-3)
    for name, v in (("a_p", ap), ("a_v", av)):
        lo, hi = fit["ranges"][name]
        slo, shi = fit["slices"][name]
        assert lo <= slo < v < shi <= hi
    # the linear model of the fit agrees with the real Z_6 computation at the shipped box
    W = axis_W(sc, 1)
    real = [u_bar_bound(A, B, model.place_poles(A, B, p), W, "rpi", 6) for p in PAPER_POLES]
    assert np.allclose(real, 1.0 - fit["coef"] @ np.array([ap, av]), atol=1e-6)
    assert all(abs(r - p) <= TOL for r, p in zip(real, PAPER_U_BAR, strict=True))
    # the flight scenario's derived W is far from the table: the check can fail
    Wv = axis_W(load_scenario(), 1)
    derived = [u_bar_bound(A, B, model.place_poles(A, B, p), Wv, "rpi", 6) for p in PAPER_POLES]
    assert max(abs(r - p) for r, p in zip(derived, PAPER_U_BAR, strict=True)) > 0.2


def test_flight_scenario_keeps_the_derived_W_and_disturbs_the_simulator():
    from offboard.flights.demo import sim_disturbance_args
    from offboard.frames import ReferenceFrame

    sc = load_scenario()  # the default: what demo and fly use
    assert sc.name == "paper" and sc.disturbance.w_lower is None
    assert sc.disturbance.wall_axis == "y" and sc.disturbance.wall_accel_max_mps2 > 0
    args = sim_disturbance_args(sc, ReferenceFrame((0.0, 0.0, -2.0)))
    assert any(a.startswith("--wall-point=") for a in args) and "--random-accel" in args
    table = load_scenario(TABLE)
    for attr in ("x_lower", "x_upper", "u_lower", "u_upper", "x0", "Q", "P"):
        assert np.array_equal(getattr(table, attr), getattr(sc, attr)), attr
    assert (table.N, table.dt, table.k_poles, table.kf_poles, table.tube_method, table.tube_iterations) == \
        (sc.N, sc.dt, sc.k_poles, sc.kf_poles, sc.tube_method, sc.tube_iterations)


def test_table_scenario_closed_loop_stays_in_the_tube():
    from offboard.control.closed_loop import simulate
    from offboard.control.design import TubeDesign
    from sets import is_rpi

    d = TubeDesign(load_scenario(TABLE))
    for a in d.axes:
        assert is_rpi(a.Z, a.A + a.B @ a.K, a.W)
    for kind in ("model", "extreme"):
        out = simulate(d, "modified", steps=30, seed=2, disturbance=kind)
        assert list(out["status"]) == ["optimal"] * 30 and np.all(out["in_tube"])


def _table_data():
    import tomllib

    return tomllib.loads(TABLE.read_text())


@pytest.mark.parametrize("change, match", [
    (dict(random_accel_max_mps2=0.1), r"\[disturbance\] random_accel_max_mps2: cannot be combined with w_lower"),
    (dict(w_upper=None), r"\[disturbance\] w_upper: missing; give both"),
    (dict(w_lower=[0.001, -0.01]), r"w_lower/w_upper: the box must contain the origin"),
    (dict(w_lower=[-0.001, -0.01, 0.0]), r"\[disturbance\] w_lower: must be a list of 2 or 6 numbers"),
])
def test_w_box_errors_are_one_line(change, match):
    data = _table_data()
    for k, v in change.items():
        if v is None:
            data["disturbance"].pop(k)
        else:
            data["disturbance"][k] = v
    with pytest.raises(ConfigError, match=match) as e:
        parse_scenario(data, "t.toml")
    assert "\n" not in str(e.value)


def test_w_box_per_axis():
    data = _table_data()
    data["disturbance"]["w_lower"] = [-0.001, -0.01, -0.002, -0.02, -0.003, -0.03]
    data["disturbance"]["w_upper"] = [0.001, 0.01, 0.002, 0.02, 0.003, 0.03]
    from offboard.control.disturbance import axis_W

    sc = parse_scenario(data, "t.toml")
    for i in range(3):
        V = axis_W(sc, i).vertices
        assert np.allclose(V.max(axis=0), [0.001 * (i + 1), 0.01 * (i + 1)])
