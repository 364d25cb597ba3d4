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


UNCERTIFIED_ABORT = 0.1  # --abort-outside-x when the tube is not certified on the vehicle flown


def _abort_share(number):
    """--abort-outside-x: a share of X's half-width, or "off" (returned as -1.0: never abort)."""
    def parse(text: str) -> float:
        return -1.0 if text.strip().lower() == "off" else number(text)
    return parse


def add_parser(subparsers) -> None:
    from offboard.commands.checks import finite_float, hertz, integer, metres, seconds, triple

    p = subparsers.add_parser("fly", help="fly the tube MPC on a MAVLink vehicle", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", default="udpin:0.0.0.0:14540", metavar="URL",
                   help="udpin:HOST:PORT (default udpin:0.0.0.0:14540), udpout:HOST:PORT, tcp:HOST:PORT, DEV,BAUD")
    p.add_argument("--target-system", type=integer(1, 255, what="a MAVLink system id"), default=None, metavar="N",
                   help="fly only MAVLink system N (default: the first autopilot heard)")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="scenario TOML (default: the vehicle's profile, made by `offboard calibrate`, else the "
                        "paper's scenario, uncertified)")
    p.add_argument("--profile", default=None, metavar="FILE",
                   help="fly this vehicle profile (default: the one in the profile folder for the vehicle "
                        "connected: $TUBEFLIGHT_PROFILES or ~/.config/tubeflight/profiles)")
    p.add_argument("--require-certified", action="store_true",
                   help="refuse (exit 2, before arming) unless the tube is certified on this vehicle: a profile "
                        "made on it, with its firmware and parameters unchanged")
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
    p.add_argument("--abort-outside-x", type=_abort_share(finite_float(0.0, 10.0, what="a share of X's half-width")),
                   default=None, metavar="F|off",
                   help="in the tube phase, stop the MPC and hold (zero acceleration, then Hold/Brake; outcome "
                        f"left_x, exit 3) as soon as the estimate is beyond X by more than F of X's half-width on any "
                        f"component; 'off': never (default: {UNCERTIFIED_ABORT:g} when the tube is not certified on "
                        "this vehicle, off when it is)")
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
    from offboard.mqtt.config import add_mqtt_arguments

    add_mqtt_arguments(p)
    from offboard.logs import add_log_arguments

    add_log_arguments(p)
    p.set_defaults(func=run)


async def fly(args) -> int:
    from offboard import TubeDesign
    from offboard.agent import Agent, AgentConfig
    from offboard.flights.remote import apply_mqtt_commands
    from offboard.flights.summary import flight_summary, format_flight_summary, strict_broken
    from offboard.link.connection import Link
    from offboard.link.transport import LinkError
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

    from offboard.mqtt.config import config_from_args

    mqtt_cfg = config_from_args(args)
    bridge = None
    if mqtt_cfg is not None:
        from offboard.mqtt.bridge import MqttBridge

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
        from offboard.mqtt.telemetry import state_message

        bridge.publish_state(state_message(**state))

    if args.scenario and args.profile:
        raise ConfigError("--profile: give either --scenario FILE or --profile FILE, not both")
    chosen = args.scenario or args.profile
    chosen_design = None
    if chosen is not None:  # a bad file is refused before anything connects
        chosen_design = TubeDesign.from_scenario(chosen)
        chosen_design.require_invariant_terminal_set()
    cfg = AgentConfig(controller=args.controller, references=refs, hold_s=args.hold, reference_ned=origin,
                      altitude_m=args.altitude, setpoint_rate_hz=args.rate, setpoint_copies=args.setpoint_copies,
                      stale_timeout_s=args.stale_timeout, abort_outside_x=None,
                      land=not args.no_land, state_source=args.state, status=None if args.quiet else status,
                      log=log_all,
                      telemetry=telemetry if bridge is not None else None, ready_timeout_s=args.ready_timeout,
                      transit_speed_mps=args.transit_speed, max_transit_m=args.max_transit,
                      timesync_probe_hz=getattr(args, "timesync_rate", 2.0))
    from offboard.link.signing import load_key

    if args.require_signing and not args.signing_key:
        raise ConfigError("--require-signing: needs the key; give --signing-key FILE")
    key = load_key(args.signing_key, "--signing-key") if args.signing_key else None
    log_failures = LogFailures(log_all, require=args.require_log)  # a failing log never raises into control
    tlog = open_log(TlogWriter, args.tlog, "--tlog", overwrite=args.overwrite, on_failure=log_failures)
    steplog = open_log(StepLog, args.steps, "--steps", overwrite=args.overwrite, on_failure=log_failures)
    link = Link(args.connect, tlog=tlog, target_system=args.target_system, signing_key=key,
                require_signing=args.require_signing)

    def make_agent(design):
        _check_start_distance(design.scenario, cfg)
        agent = Agent(link, design, cfg, steplog=steplog)
        log_failures.attach(agent)
        agent.preflight_check()  # x0 in X_N, references admissible: before arming
        return agent

    agent = make_agent(chosen_design) if chosen_design is not None else None  # a given scenario: before connecting
    if chosen_design is None:  # the profile is known only once the vehicle is: its x0 is the paper's, checked now
        from offboard.control.scenario import load_scenario

        _check_start_distance(load_scenario(None), cfg)
    link.connect_wait_s = min(args.ready_timeout, 30.0)  # an autopilot started right before may not listen yet
    try:
        await link.open()
    except (LinkError, OSError) as exc:
        raise ConfigError(f"--connect: {exc}") from None
    try:
        try:
            design, verdict, source = await _certified_design(link, args, chosen, chosen_design)
        except LinkError as exc:  # no heartbeat: nothing was armed
            print(f"offboard fly: error: flight stopped: {exc}", file=sys.stderr)
            await link.close()
            link.tlog.close()
            return 3
        if agent is None:
            agent = make_agent(design)
        cfg.abort_outside_x = (UNCERTIFIED_ABORT if not verdict.certified else None) \
            if args.abort_outside_x is None else (None if args.abort_outside_x < 0 else args.abort_outside_x)
        log_all(f"vehicle: {verdict.identity.describe()}; flying {source}: {verdict.line(design.scenario.name)}")
        if cfg.abort_outside_x is not None:
            log_all(f"abort armed: the MPC stops and holds if the estimate leaves X by more than "
                    f"{cfg.abort_outside_x:g} of its half-width (--abort-outside-x)")
    except BaseException:
        await link.close()
        link.tlog.close()
        raise
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, agent.interrupt)
    loop.add_signal_handler(signal.SIGTERM, agent.interrupt)
    commands = None
    if bridge is not None:
        agent_ref["agent"] = agent
        await bridge.start()
        commands = asyncio.create_task(apply_mqtt_commands(bridge, agent), name="mqtt-commands")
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
    summary["certification"] = {"status": verdict.status, "reasons": verdict.reasons, "scenario": source,
                                "abort_outside_x": cfg.abort_outside_x}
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


async def _certified_design(link, args, chosen, design):
    """After the heartbeat: who the vehicle is, the scenario to fly (``design``, the one given, else the vehicle's
    profile, else the paper's) and whether it is certified on this vehicle (the verdict; its ``identity`` is the
    vehicle's). --require-certified refuses an uncertified one (ConfigError, exit 2). Returns (design, verdict,
    the scenario's source)."""
    from offboard import TubeDesign
    from offboard.profiles import certify, find_profile, read_identity
    from offboard.profiles.store import bundled_path

    v = await link.wait_heartbeat(args.ready_timeout)
    if v.signs and link.signing is None:  # every command would go unanswered: say why, before arming
        from offboard.link.commands import UNSIGNED_REFUSED

        raise ConfigError(f"--signing-key: {UNSIGNED_REFUSED}")
    identity = await read_identity(link)
    if design is None:
        found = find_profile(identity)
        chosen = (str(bundled_path(found)) if isinstance(found, str) else str(found)) if found is not None else None
        design = TubeDesign.from_scenario(chosen)
        design.require_invariant_terminal_set()  # X̄_f proved invariant, else refused before arming
    verdict = certify(design.scenario, identity)
    source = chosen or "the paper's scenario (offboard/scenarios/paper.toml)"
    if args.require_certified and not verdict.certified:
        raise ConfigError("--require-certified: the tube is not certified on this vehicle "
                          f"({'; '.join(verdict.reasons)}); make its profile with `offboard calibrate --connect URL`, "
                          "or drop --require-certified")
    return design, verdict, source


def _check_start_distance(scenario, cfg) -> None:
    """Before connecting: a start point farther than --max-transit from home (the local NED origin, where the
    vehicle usually stands) is refused (the check against the vehicle itself follows once it is known)."""
    import numpy as np

    from offboard.agent import default_reference_ned
    from offboard.frames import ReferenceFrame

    x0 = np.asarray(scenario.x0, dtype=float)
    frame = ReferenceFrame(cfg.reference_ned or default_reference_ned(x0, cfg.altitude_m))
    start = frame.paper_position_to_ned(x0[0::2])
    dist = float(np.linalg.norm(start))
    if not dist <= cfg.max_transit_m:
        raise ConfigError("--origin-ned: the start point x0 would be at NED "
                          f"{tuple(round(float(c), 2) for c in start)} m, "
                          f"{dist:.4g} m from home, more than --max-transit {cfg.max_transit_m:g} m; choose an origin "
                          "nearer home, or allow more with --max-transit")


def run(args) -> int:
    return asyncio.run(fly(args))
