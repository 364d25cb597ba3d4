"""`offboard fly`: fly the tube MPC on a MAVLink vehicle (PX4 or ArduPilot, real or simulated).

Connects and refuses before arming when x0 is outside X_N or the start point is farther than --max-transit;
waits (up to --ready-timeout, with a live line saying what is awaited) for the heartbeat, a valid local
position estimate and arming accepted, retrying while the autopilot refuses and showing its own reason;
then the autopilot's own sequence: PX4 streams position setpoints, arms, takes off, OFFBOARD; ArduPilot
GUIDED, arms, takes off with no setpoint until the height is reached. The MPC takes over as soon as the
state is in its feasible set (until then the autopilot's position control carries the vehicle toward the
start point at <= --transit-speed); it regulates to the reference(s) and lands. The summary (and --json)
gives the time to ready, arming tries, refusal reasons, in-tube fraction, final error and the constraint
violations in the vehicle's own telemetry, and what the tube guarantee rests on: the worst Z gauge, the
one-step residuals outside W, the MAVLink loss, the latency (TIMESYNC round trips) and the stale control
periods. A flight with any MPC step outside the tube (or a residual outside W) ends "completed, tube NOT held
on N steps (...)", and "; X violated on n of m state samples" when the vehicle's telemetry left X; with
--strict either exits 1. Ctrl-C: zero acceleration, then Hold/Brake.
"""

from __future__ import annotations

import asyncio
import signal
import sys
from typing import Any

from offboard.errors import ConfigError


def _triple(text: str, what: str) -> tuple[float, float, float]:
    if isinstance(text, tuple):  # already parsed and checked by the flag's type
        return text
    try:
        v = tuple(float(s) for s in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise ConfigError(f"{what}: must be three numbers x,y,z (got {text!r}); e.g. {what} 0,0,0")
    return v


def add_parser(subparsers) -> None:
    from offboard.checks import finite_float, hertz, integer, metres, seconds, triple

    p = subparsers.add_parser("fly", help="fly the tube MPC on a MAVLink vehicle", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", default="udpin:0.0.0.0:14540", metavar="URL",
                   help="udpin:HOST:PORT (default udpin:0.0.0.0:14540), udpout:HOST:PORT, tcp:HOST:PORT, DEV,BAUD")
    p.add_argument("--target-system", type=integer(1, 255, what="a MAVLink system id"), default=None, metavar="N",
                   help="fly only MAVLink system N (default: the first autopilot heard)")
    p.add_argument("--scenario", default=None, metavar="FILE", help="scenario TOML (default: the paper's)")
    p.add_argument("--controller", choices=("tube", "modified"), default="tube")
    p.add_argument("--reference", action="append", default=None, metavar="x,y,z",
                   type=triple("x,y,z", "m", bound=1e3, frame="paper axes, z up"),
                   help="reference position, paper axes (z up) about the scenario origin; repeat for a sequence")
    p.add_argument("--hold", type=seconds(0.1, 86400), default=10.0, metavar="S",
                   help="vehicle seconds per reference (default 10)")
    p.add_argument("--origin-ned", default=None, metavar="n,e,d",
                   type=triple("n,e,d", "m", bound=1e4, frame="local NED"),
                   help="absolute local NED of the scenario origin (default: x0 straight above the NED origin, "
                        "the origin --altitude up)")
    p.add_argument("--altitude", type=metres(0.5, 100, what="a height"), default=2.0, metavar="M",
                   help="see --origin-ned (default 2 m)")
    p.add_argument("--rate", type=hertz(10, 1000), default=20.0, metavar="HZ",
                   help="setpoint re-send rate, 10..1000 Hz (default 20)")
    p.add_argument("--setpoint-copies", type=integer(1, 5, what="a number of copies"), default=1, metavar="N",
                   help="send each new acceleration setpoint N times back to back, 1..5 (default 1): on a link "
                        "that drops a share p of datagrams, a setpoint is then lost only with p^N, not acted on "
                        "late at its re-send")
    p.add_argument("--abort-outside-x", type=finite_float(0.0, 10.0, what="a share of X's half-width"), default=None,
                   metavar="F", help="in the tube phase, stop the MPC and hold (zero acceleration, then Hold/Brake; "
                   "outcome left_x, exit 3) as soon as the estimate is beyond X by more than F of X's half-width on "
                   "any component, e.g. 0.1 (default: fly on, and report X's violations at the end)")
    p.add_argument("--stale-timeout", type=seconds(0.1, 10), default=1.0, metavar="S",
                   help="no fresh state for this long (wall s, 0.1..10): zero acceleration, then Hold (default 1)")
    p.add_argument("--state", choices=("local_position_ned", "odometry"), default="local_position_ned",
                   help="state estimate: LOCAL_POSITION_NED (default) or ODOMETRY (pose in LOCAL_NED)")
    p.add_argument("--no-land", action="store_true", help="stay in offboard at the last reference (then Ctrl-C)")
    p.add_argument("--ready-timeout", type=seconds(1, 3600), default=120.0, metavar="S",
                   help="wait this long (wall s, or vehicle s if they pass faster) for the heartbeat, a valid "
                        "position estimate and arming accepted (default 120)")
    p.add_argument("--transit-speed", type=finite_float(0.05, 5, "m/s", what="a speed"), default=1.0, metavar="MPS",
                   help="speed of the position setpoint that carries the vehicle to the start point (default 1 m/s)")
    p.add_argument("--max-transit", type=metres(0, 10000, lo_open=True), default=20.0, metavar="M",
                   help="refuse before arming when the start point is farther than this from the vehicle "
                        "(default 20 m)")
    p.add_argument("--json", action="store_true", help="print the flight summary as one JSON object on stdout")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when the tube was not held (an MPC step with x - x̄ outside Z, or a one-step "
                        "residual outside W; the closing line says on how many steps) or the vehicle's telemetry "
                        "left X or U; default: exit 0")
    p.add_argument("--timesync-rate", type=hertz(0, 50), default=2.0, metavar="HZ",
                   help="our own TIMESYNC requests per second, for the latency, the vehicle's clock and the state "
                        "age given to the controller (default 2; 0: none, latency unknown, age 0)")
    p.add_argument("--tlog", default="flight.tlog", metavar="FILE", help="telemetry log (default flight.tlog)")
    p.add_argument("--steps", default="steps.csv", metavar="FILE", help="per-step CSV (default steps.csv)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing: FILE holds 32 raw bytes or a passphrase (key = SHA-256), mode 600; "
                        "everything sent is signed, badly signed or replayed frames are dropped")
    p.add_argument("--require-signing", action="store_true",
                   help="with --signing-key: drop unsigned frames and refuse an unsigned vehicle before arming")
    from offboard.mqtt_config import add_mqtt_arguments

    add_mqtt_arguments(p)
    from offboard.logs import add_log_arguments

    add_log_arguments(p)
    p.set_defaults(func=run)


async def fly(args) -> int:
    from offboard import TubeDesign
    from offboard.agent import Agent, AgentConfig
    from offboard.demo_summary import strict_broken
    from offboard.link import Link
    from offboard.link_transport import LinkError
    from offboard.logs import LogFailures, StepLog, TlogWriter, open_log
    from offboard.vocab import Outcome

    if args.rate < 10:
        raise ConfigError("--rate: must be >= 10 Hz (PX4 needs a steady setpoint stream)")
    if args.hold <= 0:
        raise ConfigError("--hold: must be > 0 seconds")
    refs = [_triple(r, "--reference") for r in args.reference] if args.reference else None
    origin = _triple(args.origin_ned, "--origin-ned") if args.origin_ned else None
    tty = sys.stderr.isatty()

    def status(line):
        if tty:
            if bridge is not None:  # the broker connection's state first: never silently down
                line = f"[{bridge.status_text()}] {line}"
            print("\r" + line[:150].ljust(150), end="", file=sys.stderr, flush=True)

    def log(text):
        print(("\n" if tty else "") + text, file=sys.stderr, flush=True)

    from offboard.mqtt_config import config_from_args

    mqtt_cfg = config_from_args(args)
    bridge = None
    if mqtt_cfg is not None:
        from offboard.mqtt import MqttBridge

        agent_ref: dict[str, Any] = {}  # "agent": the Agent, once it flies

        def validate(cmd):  # runs in the event loop: cheap checks only
            return agent_ref["agent"].refuse_reason(cmd.kind, cmd.reference)

        bridge = MqttBridge(mqtt_cfg, vehicle=args.mqtt_vehicle, validator=validate, rate_hz=args.mqtt_rate,
                            on_warning=log)

    def log_all(text):
        log(text)
        if bridge is not None:
            bridge.publish_event("agent", text=text)

    def telemetry(state):
        from offboard.mqtt_telemetry import state_message

        bridge.publish_state(state_message(**state))

    cfg = AgentConfig(controller=args.controller, references=refs, hold_s=args.hold, reference_ned=origin,
                      altitude_m=args.altitude, setpoint_rate_hz=args.rate, setpoint_copies=args.setpoint_copies,
                      stale_timeout_s=args.stale_timeout, abort_outside_x=args.abort_outside_x,
                      land=not args.no_land, state_source=args.state, status=None if args.quiet else status,
                      log=log_all,
                      telemetry=telemetry if bridge is not None else None, ready_timeout_s=args.ready_timeout,
                      transit_speed_mps=args.transit_speed, max_transit_m=args.max_transit,
                      timesync_probe_hz=getattr(args, "timesync_rate", 2.0))
    design = TubeDesign.from_scenario(args.scenario)
    design.require_invariant_terminal_set()  # X̄_f proved invariant, else refused before connecting/arming
    _check_start_distance(design, cfg)
    from offboard.signing import load_key

    if args.require_signing and not args.signing_key:
        raise ConfigError("--require-signing: needs the key; give --signing-key FILE")
    key = load_key(args.signing_key, "--signing-key") if args.signing_key else None
    log_failures = LogFailures(log_all, require=args.require_log)  # a failing log never raises into control
    tlog = open_log(TlogWriter, args.tlog, "--tlog", overwrite=args.overwrite, on_failure=log_failures)
    steplog = open_log(StepLog, args.steps, "--steps", overwrite=args.overwrite, on_failure=log_failures)
    link = Link(args.connect, tlog=tlog, target_system=args.target_system, signing_key=key,
                require_signing=args.require_signing)
    agent = Agent(link, design, cfg, steplog=steplog)
    log_failures.attach(agent)
    agent.preflight_check()  # x0 in X_N, references admissible: before connecting/arming
    link.connect_wait_s = min(args.ready_timeout, 30.0)  # an autopilot started right before may not listen yet
    try:
        await link.open()
    except (LinkError, OSError) as exc:
        raise ConfigError(f"--connect: {exc}") from None
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, agent.interrupt)
    loop.add_signal_handler(signal.SIGTERM, agent.interrupt)
    commands = None
    if bridge is not None:
        agent_ref["agent"] = agent
        await bridge.start()
        commands = asyncio.create_task(_apply_commands(bridge, agent), name="mqtt-commands")
    report = None
    try:
        report = await agent.run()
    finally:
        loop.remove_signal_handler(signal.SIGINT)
        loop.remove_signal_handler(signal.SIGTERM)
        if commands is not None:
            commands.cancel()
            await asyncio.gather(commands, return_exceptions=True)
        if bridge is not None:
            bridge.publish_event("flight_end", outcome=report.outcome if report else "error")
            await bridge.stop()
        await link.close()
        link.tlog.close()
    if tty:
        print(file=sys.stderr)
    if report.outcome == Outcome.REFUSED:  # before arming (e.g. a start point too far away): one line, exit 2
        raise ConfigError(report.message)
    summary = flight_summary(report, design, agent.frame)
    print(f"offboard fly: {summary['outcome_line']}: {report.message}", file=sys.stderr)
    for line in format_flight_summary(summary):
        print(f"offboard fly: {line}", file=sys.stderr)
    if getattr(args, "json", False):
        import json

        print(json.dumps(summary))
    code = {Outcome.COMPLETED: 0, Outcome.INTERRUPTED: 130, Outcome.HOLD: 0}.get(report.outcome, 3)
    if code == 0 and getattr(args, "strict", False) and strict_broken(summary):
        print(f"offboard fly: --strict: {summary['outcome_line']}", file=sys.stderr)
        return 1
    return code


def _check_start_distance(design, cfg) -> None:
    """Before connecting: a start point farther than --max-transit from home (the local NED origin, where the
    vehicle usually stands) is refused (the check against the vehicle itself follows once it is known)."""
    import numpy as np

    from offboard.agent import default_reference_ned
    from offboard.frames import ReferenceFrame

    x0 = np.asarray(design.scenario.x0, dtype=float)
    frame = ReferenceFrame(cfg.reference_ned or default_reference_ned(x0, cfg.altitude_m))
    start = frame.paper_position_to_ned(x0[0::2])
    dist = float(np.linalg.norm(start))
    if not dist <= cfg.max_transit_m:
        raise ConfigError("--origin-ned: the start point x0 would be at NED "
                          f"{tuple(round(float(c), 2) for c in start)} m, "
                          f"{dist:.4g} m from home, more than --max-transit {cfg.max_transit_m:g} m; choose an origin "
                          "nearer home, or allow more with --max-transit")


def flight_summary(report, design, frame) -> dict:
    """What `offboard fly` reports (and prints with --json): start-up (time to ready, arming tries, the
    autopilot's refusal reasons), the tube phase (in-tube fraction, final error) and the constraint violations
    in the vehicle's own telemetry (LOCAL_POSITION_NED against X, setpoints against U) during the tube phase."""
    import numpy as np

    from offboard.agent_report import with_violations
    from offboard.demo_summary import count_violations, state_input_boxes_ned

    X_ned, U_ned = state_input_boxes_ned(design.scenario, frame)
    viol = count_violations(report, X_ned, U_ned)
    t0, t1 = report.tube_start_ms, report.tube_end_ms
    ref_ned = list(report.references_ned[-1]) if report.references_ned else list(frame.reference_ned)
    final_err = None
    if t0 is not None:
        window = [r for r in report.lpn if t0 <= r[0] <= t1]
        if window:
            final_err = float(np.linalg.norm(np.array(window[-1][1:4]) - np.array(ref_ned)))
    tube = report.tube_figures()
    dist = design.scenario.disturbance  # None: W is derived from accelerations (no link term can be in it)
    tube["link_jitter_covered_s"] = float(dist.link_jitter_s) if dist.w_lower is not None else None
    return {
        "outcome": report.outcome, "outcome_line": with_violations(report.outcome_line(tube), viol),
        "message": report.message,
        "autopilot": report.autopilot, "controller": report.controller,
        "time_to_ready_s": report.ready_wall_s,
        "ready_boot_s": report.ready_boot_ms / 1000.0 if report.ready_boot_ms is not None else None,
        "arming_tries": report.arming_tries, "picked_up_airborne": report.airborne_start,
        "refusals": dict(report.refusals),
        "tube_phase": {"start_boot_ms": t0, "end_boot_ms": t1, "steps": report.steps,
                       "warm_step_ms": report.counters.get("warm_step_ms")},
        "in_tube_fraction": float(np.mean(report.in_tube)) if report.in_tube else None,
        "final_error_m": final_err,
        "violations": {"state": viol["state"], "input": viol["input"]},
        "telemetry_samples": {"state": viol["state_samples"], "input": viol["input_samples"],
                              "input_source": viol["input_source"]},
        "X_ned": X_ned, "U_ned": U_ned,
        "not_optimal": sum(v for k, v in report.statuses.items() if k != "optimal"),
        "tube": tube,
        "link": link_figures(report),
        "wall_s": report.wall_s,
    }


def link_figures(report) -> dict:
    """The link under the flight: MAVLink loss (the vehicle's sequence numbers), one-way latency (RTT / 2 of
    our TIMESYNC requests, ms), stale control periods of the tube window, and the link's counters."""
    ls = report.link or {}
    lat = ls.get("latency_ms") or {"samples": 0, "p50": None, "p99": None, "max": None}
    return {"mavlink_received": ls.get("mavlink_received", 0), "mavlink_lost": ls.get("mavlink_lost", 0),
            "loss_fraction": ls.get("loss_fraction"), "duplicates": ls.get("duplicates", 0),
            "reordered": ls.get("reordered", 0), "per_component": ls.get("per_component", {}),
            "latency_ms": lat, "timesync_probes": ls.get("timesync_probes", {}), "clock": ls.get("clock"),
            "stale_periods": report.stale_periods,
            **{k: report.counters.get(k, 0) for k in
               ("sent", "received", "resent", "stale_drops", "bad_data", "other_system")}}


def format_tube_lines(tube: dict, link: dict) -> list[str]:
    """The guarantee's lines of the closing summary (fly and demo)."""
    lines = []
    if tube["steps"]:
        g = tube["max_z_gauge"]
        res = (f"{tube['residual_outside_W']} of {tube['residual_steps']} one-step residuals outside W"
               if tube["residual_steps"] else "no one-step residuals from the controller")
        lines.append(f"tube: in tube {100 * (tube['in_tube_fraction'] or 0):.1f}% of {tube['steps']} MPC steps, "
                     f"worst Z gauge {'n/a' if g is None else f'{g:.3f}'} (<= 1 inside), {res}"
                     + (f"; state age given p50 {1e3 * tube['age_s']['p50']:.1f} ms, max "
                        f"{1e3 * tube['age_s']['max']:.1f} ms" if tube["age_s"]["max"] else ""))
    lat = link["latency_ms"]
    loss = link["loss_fraction"]
    lines.append(f"link: MAVLink loss {'n/a' if loss is None else f'{100 * loss:.1f}%'} "
                 f"({link['mavlink_lost']} lost of {link['mavlink_received'] + link['mavlink_lost']} by sequence "
                 f"number; {link['duplicates']} duplicated, {link['reordered']} reordered), latency "
                 + (f"p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms ({lat['samples']} TIMESYNC round trips / 2)"
                    if lat["samples"] else "n/a (no TIMESYNC round trips)")
                 + f", {link['stale_periods']} stale control periods")
    if tube["steps"] and tube["residual_outside_W"] and lat["samples"] and tube.get("link_jitter_covered_s") \
            is not None:  # an identified W (a box): its link term, or none, against this link
        j = 1e3 * float(tube["link_jitter_covered_s"])
        spread = lat["p99"] - lat["p50"]
        if spread > j:
            lines.append(f"  W holds a term for setpoints up to ±{j:g} ms off the time assumed; this link's latency "
                         f"spread (p99 - p50) was {spread:.1f} ms: offboard identify --link-jitter S puts the link "
                         "in W (--jitter-budget: how much the design takes)")
    return lines


def format_flight_summary(s: dict) -> list[str]:
    lines = []
    if s["time_to_ready_s"] is not None:
        lines.append(f"ready after {s['time_to_ready_s']:.1f} s"
                     + (f" (vehicle time {s['ready_boot_s']:.1f} s)" if s["ready_boot_s"] is not None else "")
                     + (", picked up in the air" if s["picked_up_airborne"] else
                        f", armed at try {s['arming_tries']}"))
    for reason, n in s["refusals"].items():
        lines.append(f"refused {n}x: {reason}")
    t = s["tube_phase"]
    if t["start_boot_ms"] is not None:
        lines.append(f"tube phase boot {t['start_boot_ms']} .. {t['end_boot_ms']} ms, {t['steps']} MPC steps, "
                     f"{s['not_optimal']} not optimal; in tube {100 * (s['in_tube_fraction'] or 0):.0f}% of steps"
                     + (f"; final error {s['final_error_m']:.3f} m" if s["final_error_m"] is not None else ""))
        v, n = s["violations"], s["telemetry_samples"]
        lines.append(f"violations in the vehicle's telemetry: state {v['state']} ({n['state']} LOCAL_POSITION_NED), "
                     f"input {v['input']} ({n['input']} "
                     f"{'POSITION_TARGET_LOCAL_NED' if n['input_source'] == 'vehicle' else 'setpoints sent'})")
    if "tube" in s:
        lines += format_tube_lines(s["tube"], s["link"])
    return lines


async def _apply_commands(bridge, agent) -> None:
    """MQTT commands (already validated by agent.refuse_reason) -> the agent's run-time requests."""
    while True:
        cmd = await bridge.commands.get()
        try:  # one command that cannot be applied must not make the later ones (hold, land) unavailable
            if cmd.kind == "reference":
                agent.request_reference(cmd.reference)
            elif cmd.kind == "land":
                agent.request_land()
            elif cmd.kind == "hold":
                agent.request_hold()
        except Exception as exc:  # noqa: BLE001
            bridge.publish_event("command_failed", id=cmd.id, command=cmd.kind, reason=f"{type(exc).__name__}: {exc}")
            continue
        bridge.publish_event("command_applied", id=cmd.id, command=cmd.kind)


def run(args) -> int:
    return asyncio.run(fly(args))
