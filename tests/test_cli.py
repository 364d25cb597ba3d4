import subprocess
import sys


def test_offboard_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "offboard", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert "COMMAND" in out.stdout


def test_offboard_unknown_command_exits_2():
    out = subprocess.run([sys.executable, "-m", "offboard", "no-such-command"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
