import subprocess
import sys


def test_offboard_help_lists_commands(capsys):
    """In-process, through the entry point (the next test starts the real `python -m offboard`)."""
    from offboard.cli import main
    from offboard.commands import COMMANDS

    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "COMMAND" in out and all(name in out for name in COMMANDS)


def test_offboard_unknown_command_exits_2():
    out = subprocess.run([sys.executable, "-m", "offboard", "no-such-command"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
