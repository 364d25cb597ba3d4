"""`offboard plot DIR`: (re)draw the PNG plots of a flight from DIR/steps.csv (written by demo or fly)."""

from __future__ import annotations

import json
from pathlib import Path

from offboard.errors import ConfigError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("plot", help="draw the PNG plots of a flight from its steps.csv",
                              description=__doc__)
    p.add_argument("dir", metavar="DIR", help="flight directory holding steps.csv (e.g. demo-out)")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="scenario TOML for the constraints and the tube (default: from summary.json, else the paper's)")
    p.add_argument("--no-tube", action="store_true", help="skip the tube (no design computation)")
    p.set_defaults(func=run)


def run(args) -> int:
    from offboard.plots import plot_flight

    d = Path(args.dir)
    if not (d / "steps.csv").is_file():
        raise ConfigError(f"DIR: no steps.csv in {d}; give a directory written by `offboard demo` or `offboard fly`")
    scenario_path = args.scenario
    if scenario_path is None and (d / "summary.json").is_file():
        scenario_path = json.loads((d / "summary.json").read_text()).get("scenario")
    from offboard import load_scenario

    scenario = load_scenario(scenario_path)
    design = None
    if not args.no_tube:
        from offboard import TubeDesign

        design = TubeDesign.from_scenario(scenario_path)
    for p in plot_flight(d, design=design, scenario=scenario):
        print(p)
    return 0
