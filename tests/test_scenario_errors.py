"""Bad scenario files: each invalid field gives ONE clear line on stderr naming the field
and the fix, exit code 2, no traceback. The bad files are the paper's scenario with one field broken.

Run through `offboard design --scenario BAD.toml` (when the design command exists) and through
`offboard demo --scenario BAD.toml`, which must refuse before it starts the simulator.
"""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = (ROOT / "offboard" / "scenarios" / "paper.toml").read_text()


def _sub(pattern: str, replacement: str, text: str = PAPER) -> str:
    out, n = re.subn(pattern, replacement, text, flags=re.M)
    assert n == 1, pattern
    return out


# name -> (TOML text, words the line must contain (any of each tuple): the field, then the fix)
CASES = {
    "non_schur_k_poles": (_sub(r"^k_poles = .*$", "k_poles = [1.2, 0.6]"),
                          [("k_poles",), ("(-1, 1)", "schur")]),
    "non_schur_kf_poles": (_sub(r"^kf_poles = .*$", "kf_poles = [0.95, -1.0]"),
                           [("kf_poles",), ("(-1, 1)", "schur")]),
    "W_without_origin": (_sub(r"^tracking_accel_max_mps2 = .*$", "tracking_accel_max_mps2 = 0.0",
                              _sub(r"^random_accel_max_mps2 = .*$", "random_accel_max_mps2 = 0.0")),
                         [("random_accel_max_mps2", "tracking_accel_max_mps2", "[disturbance]"),
                          ("origin", "> 0")]),
    "U_bar_empty": (_sub(r"^u_upper = .*$", "u_upper = [0.2, 0.2, 0.2]",
                         _sub(r"^u_lower = .*$", "u_lower = [-0.2, -0.2, -0.2]")),
                    [("u_lower", "u_upper", "U", "k_poles"), ("larger", "slower", "smaller")]),
    "x0_outside_X_N": (_sub(r"^x0 = .*$", "x0 = [0.5, 0.0, -0.45, -0.9, 0.5, 0.0]"),
                       [("x0",), ("X_N",)]),
    "reference_excluded": (_sub(r"^reference = .*$", "reference = [0.0, -0.49, 0.0]"),
                           [("reference",), ("inside", "choose")]),
    "malformed_toml": (PAPER.replace("[weights]", "[weights"), [("toml",), ("line", "syntax")]),
    "unknown_field": (PAPER.replace("horizon = 15", "horizon = 15\nhorizn = 3"),
                      [("horizn",), ("unknown", "expected")]),
    "unknown_disturbance_field": (PAPER.replace("arc_facets = 4", "arc_facets = 4\nwal_accel = 3", 1),
                                  [("wal_accel",), ("unknown", "expected")]),
    "wrong_type_dt": (_sub(r"^dt = .*$", 'dt = "fast"'), [("dt",), ("number",)]),
    "wrong_type_horizon": (_sub(r"^horizon = .*$", "horizon = 15.5"), [("horizon",), ("integer",)]),
    "wrong_length_x0": (_sub(r"^x0 = .*$", "x0 = [0.5, 0.0]"), [("x0",), ("6",)]),
    "missing_section": (PAPER.replace("[initial]", "[initia]"), [("initia",), ("unknown", "missing")]),
    "box_without_origin": (_sub(r"^x_lower = .*$", "x_lower = [-5.0, -1.0, 0.1, -1.0, -0.2, -1.0]"),
                           [("x_lower",), ("origin", "interior")]),
}

# Z not inside X: the tube Z is taller than X on p_y (X's p_y range 0.02 m above the reference) or on v_y.
Z_NOT_IN_X = {
    "Z_not_in_X_position": (_sub(r"^x_upper = .*$", "x_upper = [5.0, 1.0, 0.02, 1.0, 1.0, 1.0]"),
                            [("x_lower", "x_upper", "[constraints]"), ("larger", "enlarge", "smaller", "shrink")]),
    "Z_not_in_X_velocity": (_sub(r"^x_lower = .*$", "x_lower = [-5.0, -1.0, -0.5, -0.05, -0.2, -1.0]"),
                            [("x_lower", "x_upper", "[constraints]"), ("larger", "enlarge", "smaller", "shrink")]),
}
HAS_DESIGN = importlib.util.find_spec("offboard.commands.design") is not None
COMMANDS = [
    pytest.param("design", marks=pytest.mark.skipif(not HAS_DESIGN, reason="`offboard design` not built yet")),
    "demo",
]


def _argv(command: str, scenario: Path, tmp_path: Path) -> list[str]:
    argv = [command, "--scenario", str(scenario)]
    if command == "demo":
        argv += ["--no-plots", "--out", str(tmp_path / "out")]
    return argv


def run_cli(command: str, scenario: Path, tmp_path: Path, capsys=None) -> subprocess.CompletedProcess:
    """The CLI on a scenario: in-process through offboard.cli.main (fast; an exception other than the CLI's
    own handling would propagate and fail the test) when capsys is given, else as a subprocess."""
    if capsys is not None:
        from offboard.cli import main

        capsys.readouterr()
        code = main(_argv(command, scenario, tmp_path))
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(["offboard", command], code, out, err)
    return subprocess.run([sys.executable, "-m", "offboard", *_argv(command, scenario, tmp_path)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT, env={**os.environ, "MAVLINK20": "1"})


def check_one_clear_line(p: subprocess.CompletedProcess, command: str, words) -> str:
    err = p.stderr.strip()
    assert p.returncode == 2, (p.returncode, err[-1500:])
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout
    lines = err.splitlines()
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith(f"offboard {command}: error: "), line
    low = line.lower()
    for alternatives in words:
        assert any(w.lower() in low for w in alternatives), (alternatives, line)
    return line


@pytest.mark.timeout(60)
@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_scenario_one_line_exit_2(tmp_path, capsys, command, case):
    text, words = CASES[case]
    bad = tmp_path / f"{case}.toml"
    bad.write_text(text)
    p = run_cli(command, bad, tmp_path, capsys)
    check_one_clear_line(p, command, words)
    if command == "demo":
        assert not (tmp_path / "out" / "flight.tlog").exists()  # refused before the simulator started


@pytest.mark.timeout(60)
@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", sorted(Z_NOT_IN_X))
def test_Z_not_inside_X_names_the_constraints(tmp_path, capsys, command, case):
    text, words = Z_NOT_IN_X[case]
    bad = tmp_path / f"{case}.toml"
    bad.write_text(text)
    check_one_clear_line(run_cli(command, bad, tmp_path, capsys), command, words)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", sorted(Z_NOT_IN_X))
def test_Z_not_inside_X_is_still_refused_cleanly(tmp_path, capsys, case):
    """Whatever the line says, a scenario whose tube does not fit in X is refused: one line, exit 2."""
    text, _ = Z_NOT_IN_X[case]
    bad = tmp_path / f"{case}.toml"
    bad.write_text(text)
    check_one_clear_line(run_cli("demo", bad, tmp_path, capsys), "demo", [("error",)])


@pytest.mark.slow
@pytest.mark.timeout(60)
@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", ["malformed_toml", "U_bar_empty"])
def test_bad_scenario_as_a_real_process(tmp_path, command, case):
    """The same through `python -m offboard` as a user runs it: stderr one line, exit 2, no traceback."""
    text, words = CASES[case]
    bad = tmp_path / f"{case}.toml"
    bad.write_text(text)
    check_one_clear_line(run_cli(command, bad, tmp_path), command, words)


def test_the_unbroken_paper_scenario_loads(tmp_path):
    """The cases above break exactly one field: the text they start from is valid."""
    from offboard import TubeDesign

    good = tmp_path / "paper.toml"
    good.write_text(PAPER)
    d = TubeDesign.from_scenario(good)
    assert d.contains_initial_state(d.scenario.x0)
