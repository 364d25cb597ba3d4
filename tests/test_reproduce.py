"""`offboard reproduce`: seven PNG figures and a report with the |ū| table beside the paper's numbers."""

import subprocess
import sys

import pytest


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_reproduce_writes_figures_and_report(tmp_path):
    out = subprocess.run([sys.executable, "-m", "offboard", "reproduce", "--out", str(tmp_path), "--steps", "40"],
                         capture_output=True, text=True, timeout=170)
    assert out.returncode == 0, out.stderr
    names = ["fig1_W.png", "fig2_Z_sequence.png", "fig3_Z6_poles.png", "fig4_terminal_sets.png",
             "fig5_position.png", "fig6_inputs.png", "fig7_tube_error.png"]
    for n in names:
        data = (tmp_path / n).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, n
    report = (tmp_path / "report.md").read_text()
    for paper in ("| {0.3, 0.2} | 0.34 |", "| {0.7, 0.6} | 0.54 |", "| {0.9, 0.8} | 0.59 |"):
        assert paper in report
    assert "What differs and why" in report
    assert "40/40" in report  # both controllers stayed in the tube at every step


def test_reproduce_bad_out_is_exit_2(tmp_path, capsys):
    """(in-process, through the `offboard` entry point: the command line's own exit codes are tested elsewhere)"""
    from offboard.cli import main

    f = tmp_path / "file"
    f.write_text("x")
    code = main(["reproduce", "--out", str(f / "sub")])
    err = capsys.readouterr().err
    assert code == 2 and "--out" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
