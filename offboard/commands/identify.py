"""Identify per-axis models and the disturbance set W from recorded flights, write a scenario, run the design.

`offboard identify LOG... --out SCENARIO.toml [--base SCENARIO]`, or
`offboard identify --connect URL --out SCENARIO.toml [--base SCENARIO]` (fly the excitation first).

Reads flights flown on acceleration-only setpoints (our tlogs, PX4 ULog, ArduPilot DataFlash .bin; .xz too),
fits per paper axis the double integrator, a first-order lag and a pure delay (picked on held-out data),
computes the one-step residual set W with its held-out coverage and, where the log has truth, the estimation
error set E, writes a scenario (the base's X, U, x0, Q, P, N, K with the identified W) and runs the design on it.
Exit 0 when the scenario is written (whether or not the design accepts it: the report says), 2 on bad input.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from offboard.errors import ConfigError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("identify", help="identify per-axis models and W from flight logs; write a scenario",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("logs", nargs="*", metavar="LOG",
                   help="flight logs: .tlog, PX4 .ulg, ArduPilot .bin (or .xz); a truth CSV of the bundled simulator "
                        "(python -m sim --truth-log) right after a tlog gives that flight its truth")
    p.add_argument("--out", required=True, metavar="SCENARIO.toml", help="scenario file to write")
    p.add_argument("--base", metavar="SCENARIO", help="scenario to start from (default: the paper's)")
    add_fit_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    g = p.add_argument_group("flying the excitation (--connect)")
    g.add_argument("--connect", default=None, metavar="URL",
                   help="fly the excitation on this vehicle first (as offboard fly --connect: udpin:HOST:PORT, "
                        "udpout:HOST:PORT, tcp:HOST:PORT, DEV,BAUD), then identify from its tlog")
    g.add_argument("--tlog", default=None, metavar="FILE",
                   help="the excitation flight's tlog (default: --out with .tlog)")
    add_excitation_options(g)
    p.set_defaults(func=run)


def add_fit_options(p) -> None:
    """The identification's options (shared with `offboard calibrate`)."""
    from offboard.commands.checks import finite_float, seconds

    p.add_argument("--coverage", type=finite_float(0.5, 1.0, what="a share", lo_open=True, hi_open=True),
                   default=0.995, metavar="Q", help="share of residuals W must hold (default 0.995)")
    p.add_argument("--margin", type=finite_float(0.0, 10.0, what="a fraction"), default=0.1, metavar="F",
                   help="widen each facet by F times the set's half-width (default 0.1)")
    p.add_argument("--sigmas", type=finite_float(0.0, 20.0, what="a number of standard deviations"), default=5.0,
                   metavar="K", help="with truth for every flight: W = the model's residual set on truth ⊕ the "
                   "estimator's one-step change at ±K standard deviations (default 5); 0: the empirical set of the "
                   "estimate's residuals (always so without truth)")
    p.add_argument("--holdout", choices=("halves", "last-flight"), default="halves",
                   help="held-out data: each segment's second half (default), or the last LOG")
    p.add_argument("--window", type=seconds(0.0, 10.0, lo_open=True), default=None, metavar="S",
                   help="prediction window of the fit score (default: one step on truth, 0.5 s on an estimate)")
    p.add_argument("--same-flight", action="store_true",
                   help="the LOGs record one flight (e.g. a tlog and the autopilot's log): setpoints from the one "
                        "that logs every setpoint, estimate and truth from the one with truth")
    p.add_argument("--one-model", action="store_true",
                   help="one model for every axis (the candidate with the smallest W on x and y) instead of each "
                        "axis's own fit (default: per axis: [model] tau_s and delay_s per axis)")
    p.add_argument("--link-jitter", type=seconds(0.0, 0.5), default=0.0, metavar="S",
                   help="the link the tube will fly over delivers a setpoint up to ±S off the time the controller "
                        "assumes (its latency's spread, plus a re-send interval where a setpoint can be lost): W "
                        "gets the worst-case term for it, ⊕ (2 S Δu, as m/s and × dt as m, Δu the width of U; "
                        "default 0: a W for the link the flights were flown over)")
    p.add_argument("--jitter-budget", action="store_true",
                   help="also find the largest --link-jitter the design still accepts (about a dozen designs)")
    p.add_argument("--allow-weak-excitation", action="store_true",
                   help="write the scenario even when the logs do not excite an axis enough to bound W there (too "
                        "little of U used, too few switches, too short); its W then holds only what those flights "
                        "met, and the report says so")


def add_excitation_options(g) -> None:
    """How the excitation is flown (shared with `offboard calibrate`)."""
    from offboard.commands.checks import finite_float, hertz, integer, seconds

    g.add_argument("--truth", default=None, metavar="FILE",
                   help="the vehicle's truth log of that flight (python -m sim --truth-log FILE), read after landing")
    g.add_argument("--amplitude", type=finite_float(0.05, 10.0, "m/s²", what="an acceleration"), default=None,
                   metavar="A", help="doublet acceleration (default: the scenario's U, per axis)")
    g.add_argument("--box", type=finite_float(0.2, 20.0, "m", what="a distance"), default=1.0, metavar="M",
                   help="stay within ±M of the hold point on every axis (default 1 m); a doublet whose predicted "
                        "position would leave it is cut short")
    g.add_argument("--doublets", type=integer(1, 20, what="a count"), default=2, metavar="N",
                   help="doublets per axis, alternating sign, full and half amplitude (default 2)")
    g.add_argument("--duration", type=seconds(0.2, 5.0), default=1.0, metavar="S",
                   help="doublet pulse length T: +a for T, -a for 2T, +a for T (default 1 s)")
    g.add_argument("--hold", type=seconds(0.5, 60.0), default=3.0, metavar="S",
                   help="position hold before each doublet (vehicle seconds, default 3)")
    g.add_argument("--altitude", type=finite_float(1.0, 50.0, "m", what="a height"), default=3.0, metavar="M",
                   help="take-off height above the ground (default 3 m)")
    g.add_argument("--rate", type=hertz(10, 1000), default=None, metavar="HZ",
                   help="setpoint re-send rate, 10..1000 Hz (default 20, or 1/dt if faster): fly the excitation "
                        "through the link as `offboard fly --rate` will, so that W holds what the link adds")
    g.add_argument("--setpoint-copies", type=integer(1, 5, what="a number of copies"), default=1, metavar="N",
                   help="send each new acceleration setpoint N times back to back, 1..5 (default 1), as "
                        "`offboard fly --setpoint-copies`")
    g.add_argument("--ready-timeout", type=seconds(1, 3600), default=120.0, metavar="S",
                   help="wait this long for the heartbeat, a valid estimate and arming accepted (default 120)")


def run(args) -> int:
    from offboard.identify.pipeline import identify_logs, json_default
    from offboard.identify.report import load_base, report_text

    connect = getattr(args, "connect", None)
    if connect and args.logs:
        raise ConfigError("--connect: flies its own excitation; give either LOGs or --connect, not both")
    if not connect and not args.logs:
        raise ConfigError("give flight LOGs to identify from, or --connect URL to fly the excitation first")
    if not connect and (args.truth or args.tlog):
        raise ConfigError(f"{'--truth' if args.truth else '--tlog'}: only with --connect (a truth log for LOGs "
                          "goes right after its tlog)")
    flown_only = [o for o, v in (("--rate", getattr(args, "rate", None)),
                                 ("--setpoint-copies", getattr(args, "setpoint_copies", 1) != 1)) if v]
    if not connect and flown_only:
        raise ConfigError(f"{flown_only[0]}: only with --connect (it sets how the excitation is flown); drop it "
                          "for LOGs")
    logs = list(args.logs)
    if args.same_flight and len(logs) < 2:
        raise ConfigError("--same-flight: needs two or more LOGs of one flight (e.g. its tlog and the autopilot's "
                          "log); give them, or drop --same-flight")
    if args.same_flight and args.holdout == "last-flight":
        raise ConfigError("--same-flight with --holdout last-flight: the logs are one flight; use --holdout halves")
    text, base_name, base = load_base(args.base)
    flown = None
    if connect:
        from offboard.identify.excite import ExcitationFailed, fly_excitation, plan_from_args

        plan = plan_from_args(args, base)
        tlog = args.tlog or str(Path(args.out).with_suffix(".tlog"))
        try:
            flown = fly_excitation(connect, plan, tlog, args)
        except ExcitationFailed as exc:
            print(f"offboard identify: the excitation flight failed: {exc}", file=sys.stderr)
            return 3
        logs = [tlog] + ([args.truth] if args.truth else [])
    res = identify_logs(args, logs, text, base_name, base, flown).result
    if args.json:
        print(json.dumps(res, default=json_default))
    else:
        print(report_text(res))
    return 0


