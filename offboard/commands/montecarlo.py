"""`offboard montecarlo`: many seeded closed loops of the tube MPC and their worst cases, as a table.

--loop linear: the sampled model in-process (fast: 1000 runs in about a minute); --loop udp: the real
simulator process over UDP in lockstep (the demo's flight, a few seconds each). See offboard/montecarlo/campaign.py
for what each column measures: besides violations and margins, the in-tube fraction, the worst Z gauge, the
one-step residuals outside W and (udp) the link's loss, latency and stale control periods; each run whose tube
broke is listed ("tube NOT held on N steps (...)"). Exit 0 when no run violated X or U and every run
completed, else 1; with --strict also 1 when any run broke the tube.

--workers N runs the loops on N local processes, --scheduler tcp://HOST:PORT on a running dask.distributed
cluster (its workers need this package installed; the design and the scenario travel with each task); the
udp loop then flies each run with its own simulator process on its own free 127.0.0.1 ports inside the
worker. The table, --json and --csv are the same, seed for seed, as in one process. Several --scenario files
make a grid (scenarios x controllers x seeds): one table per scenario, and --csv FILE writes them all.
"""

from __future__ import annotations

import json
import sys

from offboard.errors import ConfigError


def add_parser(subparsers) -> None:
    from offboard.commands.checks import integer, seconds
    from offboard.commands.netem import add_netem_flags

    p = subparsers.add_parser("montecarlo", help="many seeded closed loops: violations, tube and margins table",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", nargs="+", default=None, metavar="FILE",
                   help="scenario TOML (default: --loop linear the paper's; --loop udp the bundled vehicle's own "
                        "profile, certified on it); several files: a grid of scenarios x controllers x seeds, one "
                        "table per scenario (see --csv)")
    p.add_argument("--controller", choices=("tube", "modified", "both"), default="both",
                   help="TubeMPC, ModifiedTubeMPC or both (default both)")
    p.add_argument("--runs", type=integer(1, 1_000_000, what="a number of runs"), default=100, metavar="N",
                   help="runs per controller (default 100)")
    p.add_argument("--loop", choices=("linear", "udp"), default="linear",
                   help="linear: the sampled model in-process (default); udp: the simulator over UDP, lockstep")
    p.add_argument("--seed", type=integer(0, 2**31 - 1, what="a seed"), default=0, metavar="S",
                   help="first seed; run k uses S + k (default 0)")
    p.add_argument("--disturbance", choices=("model", "extreme"), default="model",
                   help="linear loop: the scenario's disturbance model (default) or vertices of W each step")
    p.add_argument("--duration", type=seconds(0.1, 86400), default=10.0, metavar="S",
                   help="vehicle seconds of tube MPC per run (default 10, the paper's)")
    p.add_argument("--x0", choices=("scenario", "random"), default="scenario",
                   help="linear loop: the scenario's x0 (default) or a random start in the controller's "
                        "feasible set (X̄_N for tube, X_N for modified)")
    p.add_argument("--out", default=None, metavar="DIR", help="udp loop: keep each flight's logs in DIR/<ctrl>-<seed>")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (with per-run details); several scenarios: {\"scenarios\": [...]}, "
                        "one such object each")
    p.add_argument("--csv", default=None, metavar="FILE",
                   help="also write FILE: one row per (scenario, controller) with the table's columns (kind = "
                        "summary), then one row per run (kind = run: that run's seed and figures)")
    w = p.add_mutually_exclusive_group()
    w.add_argument("--workers", type=integer(1, 1024, what="a number of worker processes"), default=None,
                   metavar="N", help="run the loops on N local worker processes (default: in this process)")
    w.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run the loops on this running dask.distributed scheduler's workers")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 also when any run broke the tube (a step with x - x̄ outside Z, or a one-step "
                        "residual outside W); default: only violations of X or U and failed runs do")
    p.add_argument("--estimate-noise", choices=("off", "px4-sih", "mocap"), default="off",
                   help="udp loop: noise on the simulator's published estimate (python -m sim --estimate-noise): "
                        "off (default), px4-sih or mocap")
    p.add_argument("--startup", choices=("realistic", "instant"), default="realistic",
                   help="udp loop: the simulator's start-up (python -m sim --startup): realistic (the estimator's "
                        "warm-up before arming, default) or instant (ready at t = 0: the runs fly only what the "
                        "table measures, the tube phase, with its take-off and landing)")
    add_netem_flags(p, "udp loop")
    p.set_defaults(func=run)


def _scenario_object(args, path, summaries, netem) -> dict:
    return {"scenario": path, "loop": args.loop, "seed": args.seed, "runs": args.runs,
            "duration_s": args.duration, "x0": args.x0, "disturbance": args.disturbance,
            "estimate_noise": getattr(args, "estimate_noise", "off"),
            "startup": getattr(args, "startup", "realistic"),
            "netem": None if netem is None else {"loss": netem.loss, "delay_s": netem.delay_s,
                                                 "jitter_s": netem.jitter_s},
            "tube_held": all(s.tube_held for s in summaries),
            "controllers": {s.controller: s.as_dict() for s in summaries}}


def run(args) -> int:
    from offboard import TubeDesign
    from offboard.montecarlo.campaign import run_grid
    from offboard.montecarlo.report import csv_text, format_table

    if args.runs < 1 or args.runs > 1_000_000:
        raise ConfigError(f"--runs: must be in 1..1000000, got {args.runs}; e.g. --runs 1000")
    if not 0 <= args.seed < 2**31:
        raise ConfigError(f"--seed: must be in 0..2147483647, got {args.seed}")
    if args.loop != "udp" and getattr(args, "startup", "realistic") != "realistic":
        raise ConfigError("--startup: applies to --loop udp only (the simulator's start-up); drop it or add --loop udp")
    from offboard.commands.netem import netem_from_args

    netem = netem_from_args(args)  # ConfigError on a bad value, before any design is built
    controllers = ("tube", "modified") if args.controller == "both" else (args.controller,)
    paths = args.scenario if isinstance(args.scenario, list) else [args.scenario]
    if paths == [None] and args.loop == "udp":  # the vehicle flown is the bundled one: its own profile
        from offboard.flights.demo import bundled_profile

        paths = [str(bundled_profile("px4"))]
    csv_path = getattr(args, "csv", None)
    if csv_path is not None:
        from pathlib import Path

        if Path(csv_path).is_dir() or not Path(csv_path).resolve().parent.is_dir():
            raise ConfigError(f"--csv: cannot write {csv_path} (a directory, or its directory does not exist); "
                              "give a file path in an existing directory")
    grid = [(p, TubeDesign.from_scenario(p)) for p in paths]
    results = run_grid(grid, controllers, runs=args.runs, loop=args.loop, seed=args.seed,
                       disturbance=args.disturbance, duration_s=args.duration, x0=args.x0, out_dir=args.out,
                       estimate_noise=getattr(args, "estimate_noise", "off"),
                       sim_extra=("--startup", getattr(args, "startup", "realistic")),
                       workers=getattr(args, "workers", None), scheduler=getattr(args, "scheduler", None),
                       netem=netem)
    if csv_path is not None:
        try:
            with open(csv_path, "w", encoding="utf-8", newline="") as f:
                f.write(csv_text(list(zip(paths, results, strict=True))))
        except OSError as exc:
            raise ConfigError(f"--csv: cannot write {csv_path} ({exc.strerror or exc}); give a writable file") from None
    if args.json:
        objs = [_scenario_object(args, p, sums, netem) for p, sums in zip(paths, results, strict=True)]
        print(json.dumps(objs[0] if len(objs) == 1 else {"scenarios": objs}))
    else:
        cmd = "offboard montecarlo " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "offboard montecarlo"
        print(f"# {cmd}")
        for i, (p, sums) in enumerate(zip(paths, results, strict=True)):
            if len(paths) > 1:
                print(("\n" if i else "") + f"## scenario {p if p is not None else 'the paper'}")
            print(format_table(sums))
    summaries = [s for sums in results for s in sums]
    if not all(s.clean for s in summaries):
        return 1
    if getattr(args, "strict", False) and not all(s.tube_held for s in summaries):
        n = sum(s.tube_broken_runs for s in summaries)
        print(f"offboard montecarlo: --strict: tube NOT held in {n} run{'s' if n != 1 else ''}", file=sys.stderr)
        return 1
    return 0
