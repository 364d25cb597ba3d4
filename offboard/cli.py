"""The `offboard` command line: dispatches to the subcommand modules in `offboard.commands`.

Bad configuration (a `ConfigError`, or argparse's own usage errors) prints one line and exits 2,
with no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from offboard.commands import COMMANDS
from offboard.commands.checks import OneLineParser
from offboard.errors import ConfigError


def _version() -> str:
    import offboard

    return str(offboard.__version__)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="offboard",
        description="Robust tube MPC for multirotor UAVs, flown over MAVLink.",
    )
    parser.add_argument("--version", action="version", version=f"offboard (tubeflight) {_version()}",
                        help="print the installed version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for _name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name == modname:
                continue  # subcommand not built yet
            raise
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, one line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    try:
        code = args.func(args)
    except ConfigError as exc:
        print(f"offboard {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"offboard {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
