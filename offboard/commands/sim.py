"""`offboard sim [options]`: run the simulated vehicle (`python -m sim`) as a subprocess with the same options.

offboard never imports sim (they meet only over MAVLink), so every option is passed through unchanged;
`offboard sim --help` shows the simulator's own help. The exit code is the simulator's (0 after SIGINT/SIGTERM).
SIGINT, SIGTERM and SIGHUP are passed on to the simulator; if this wrapper dies any other way (SIGKILL), the
simulator gets SIGTERM from the kernel (Linux PR_SET_PDEATHSIG), so it never runs on as an orphan.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys

from offboard.processes.children import exit_with_parent

FORWARDED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sim", add_help=False, prefix_chars="+",  # every option is the simulator's
        help="run the MAVLink quadrotor simulator (python -m sim); options pass through, see `offboard sim --help`",
        description="Runs `python -m sim` with the same options.",
    )
    p.add_argument("sim_args", nargs="*", help="options for python -m sim")
    p.set_defaults(func=run)
    return p


def command_line(sim_args: list[str]) -> list[str]:
    """The subprocess command for these options."""
    return [sys.executable, "-m", "sim", *sim_args]


def run(args) -> int:
    forwarded = []
    pending = []

    def early(signum, _frame):  # a signal before the child exists: pass it on as soon as it does
        pending.append(signum)

    old = {s: signal.signal(s, early) for s in FORWARDED}
    proc = subprocess.Popen(command_line(list(args.sim_args or [])), preexec_fn=exit_with_parent(os.getpid()))

    def forward(signum, _frame):
        forwarded.append(signum)
        try:
            proc.send_signal(signum)
        except ProcessLookupError:
            pass

    for s in FORWARDED:
        signal.signal(s, forward)
    for s in pending:
        forward(s, None)
    try:
        while True:
            try:
                return proc.wait()
            except KeyboardInterrupt:  # pragma: no cover - handler above normally catches SIGINT
                proc.send_signal(signal.SIGINT)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
