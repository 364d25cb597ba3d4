"""`offboard demo`: the whole loop. Starts the simulator (its own process, UDP on 127.0.0.1) with the
scenario's near-wall disturbances, flies the agent from x0 to the reference with the tube MPC, lands,
and writes DIR/flight.tlog, DIR/steps.csv, DIR/*.png and DIR/summary.json.

Default: lockstep (fast and reproducible), seed 0, the paper's scenario, PX4 flavour, --out ./demo-out.

The summary says what the tube guarantee rests on (as `offboard fly`'s): in-tube fraction, worst Z gauge, the
one-step residuals outside W, MAVLink loss, latency (our TIMESYNC round trips; free-running only: in lockstep
the vehicle's clock waits for each answer, so there is no latency to measure or compensate) and stale control
periods. A flight that broke the tube ends "completed, tube NOT held on N steps (...)"; --strict exits 1 then.

The flight itself is offboard/flights/demo.py (`DemoConfig`, `fly_demo`); this module is the command line and
`fly_demo_mqtt` (the flight with the MQTT bridge); what the summary says is offboard/flights/summary.py.
"""

from __future__ import annotations

import asyncio
import json
import sys
from typing import Any

from offboard.errors import ConfigError
from offboard.flights.demo import _DEMO_FIELDS, DEFAULT_OUT, ESTIMATE_NOISE, DemoConfig, demo_config, fly_demo
from offboard.flights.summary import format_summary, strict_broken


def add_parser(subparsers) -> None:
    from offboard.commands.checks import finite_float, integer, metres, seconds
    from offboard.commands.netem import add_netem_flags

    p = subparsers.add_parser("demo", help="fly the tube MPC against the bundled simulator and write the logs",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--controller", choices=("tube", "modified"), default="tube",
                   help="TubeMPC (Mayne et al.) or ModifiedTubeMPC (the paper's section 4.2); default tube")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", help="lockstep simulation (the default)")
    g.add_argument("--speedup", type=finite_float(0.01, 1000, "x real time", what="a speed-up"),
                   default=None, metavar="S",
                   help="free-running simulation at S x real time (1 = real time) instead of lockstep")
    p.add_argument("--seed", type=integer(0, 2**31 - 1, what="a seed"), default=0,
                   help="simulator random seed (default 0)")
    p.add_argument("--out", default=None, metavar="DIR", help=f"output directory (default ./{DEFAULT_OUT})")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="scenario TOML (default: the bundled vehicle's own profile, offboard/scenarios/"
                        "bundled-px4.toml or bundled-ardupilot.toml: certified on it, with the demo's wall pull and "
                        "random force in W)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4", help="simulator flavour")
    p.add_argument("--duration", type=seconds(0.1, 86400), default=10.0, metavar="S",
                   help="vehicle seconds of tube MPC regulation (default 10, the paper's)")
    p.add_argument("--altitude", type=metres(0.5, 100, what="a height"), default=2.0, metavar="M",
                   help="height of the reference point above the take-off point (default 2 m)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when the tube was not held (an MPC step with x - x̄ outside Z, or a one-step "
                        "residual outside W; the summary says on how many steps) or the vehicle's telemetry left "
                        "X or U; default: exit 0")
    p.add_argument("--estimate-noise", choices=ESTIMATE_NOISE, default="off",
                   help="noise on the simulator's published estimate (python -m sim --estimate-noise): off "
                        "(default), px4-sih or mocap")
    add_netem_flags(p, "the simulator's link")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing on both sides: the simulator and the agent get this key (32 raw bytes "
                        "or a passphrase, mode 600); the agent then requires signing")
    from offboard.mqtt.config import add_mqtt_arguments

    add_mqtt_arguments(p)  # the agent's state/status/events/commands AND the simulator's truth, one broker
    from offboard.logs import add_log_arguments

    add_log_arguments(p, demo=True)
    p.set_defaults(func=run)


def sim_mqtt_args(args) -> list[str]:
    """The demo's --mqtt options as the simulator's flags: its truth goes to the same broker and vehicle name
    (<prefix>/<vehicle>/truth and .../sim_status beside the agent's .../state)."""
    if not getattr(args, "mqtt", None):
        return []
    out = ["--mqtt", args.mqtt, "--mqtt-vehicle", args.mqtt_vehicle, "--mqtt-rate", f"{args.mqtt_rate:g}"]
    for flag, value in (("--mqtt-ca", args.mqtt_ca), ("--mqtt-cert", args.mqtt_cert), ("--mqtt-key", args.mqtt_key),
                        ("--mqtt-password-file", args.mqtt_password_file)):
        if value:
            out += [flag, value]
    return out + (["--mqtt-insecure"] if args.mqtt_insecure else [])


async def fly_demo_mqtt(mqtt_cfg, args, config: DemoConfig | None = None, /, *, log=None, on_sim=None,
                        **kw) -> dict:
    """fly_demo with the agent's MqttBridge (as `offboard fly --mqtt`) and the simulator's truth on one broker."""
    from offboard.flights.remote import apply_mqtt_commands
    from offboard.mqtt.bridge import MqttBridge
    from offboard.mqtt.telemetry import state_message

    c = demo_config(config, **{k: kw.pop(k) for k in list(kw) if k in _DEMO_FIELDS or k == "lockstep"})
    agent_ref: dict[str, Any] = {}  # "agent": the Agent, once it flies
    tasks = []

    def validate(cmd):
        agent = agent_ref.get("agent")
        return "the agent is not flying yet" if agent is None else agent.refuse_reason(cmd.kind, cmd.reference)

    bridge = MqttBridge(mqtt_cfg, vehicle=args.mqtt_vehicle, validator=validate, rate_hz=args.mqtt_rate)
    bridge.on_warning = log  # broker unreachable / lost / back: one line each

    def log_all(text):
        if log is not None:
            log(text)
        bridge.publish_event("agent", text=text)

    c = c.replace(sim_extra=(*c.sim_extra, *sim_mqtt_args(args)),
                  agent_overrides={**(c.agent_overrides or {}),
                                   "telemetry": lambda st: bridge.publish_state(state_message(**st))})

    def on_sim_mqtt(sim, agent):
        agent_ref["agent"] = agent
        tasks.append(asyncio.create_task(apply_mqtt_commands(bridge, agent), name="mqtt-commands"))
        if on_sim is not None:
            on_sim(sim, agent)

    await bridge.start()
    summary = None
    try:
        summary = await fly_demo(c, **kw, log=log_all, on_sim=on_sim_mqtt)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        bridge.publish_event("flight_end", outcome=summary["outcome"] if summary else "error")
        await bridge.stop()
    return summary


def run(args) -> int:
    if args.duration <= 0:
        raise ConfigError("--duration: must be > 0 seconds; e.g. --duration 10")
    if args.speedup is not None and not (0 < args.speedup <= 1000):
        raise ConfigError("--speedup: must be in (0, 1000]; e.g. --speedup 1 for real time")
    if not 0.5 <= args.altitude <= 100:
        raise ConfigError("--altitude: must be in [0.5, 100] m")
    quiet = args.json
    tty = sys.stderr.isatty() and not quiet

    def log(text):
        print(("\r" + " " * 150 + "\r" if tty else "") + f"  {text}", file=sys.stderr, flush=True)

    def status(line):
        print("\r  " + line[:148].ljust(148), end="", file=sys.stderr, flush=True)

    from offboard.commands.netem import netem_from_args
    from offboard.logs import demo_out_dir
    from offboard.mqtt.config import config_from_args as mqtt_config

    mqtt_cfg = mqtt_config(args)  # None without --mqtt
    config = DemoConfig(
        controller=args.controller, autopilot=args.autopilot, speedup=args.speedup, seed=args.seed,
        out=demo_out_dir(args.out, DEFAULT_OUT, overwrite=args.overwrite), require_log=args.require_log,
        scenario_path=args.scenario, duration_s=args.duration, altitude_m=args.altitude, plots=not args.no_plots,
        signing_key_path=args.signing_key, estimate_noise=getattr(args, "estimate_noise", "off"),
        netem=netem_from_args(args))
    callbacks = {"log": None if quiet else log, "status": status if tty else None}
    if mqtt_cfg is None:
        summary = asyncio.run(fly_demo(config, **callbacks))
    else:
        summary = asyncio.run(fly_demo_mqtt(mqtt_cfg, args, config, **callbacks))
    if tty:
        print("\r" + " " * 150 + "\r", end="", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
    code = {"completed": 0, "interrupted": 130}.get(summary["outcome"], 1)
    if code == 0 and getattr(args, "strict", False) and strict_broken(summary):
        print(f"demo: --strict: {summary['outcome_line']}", file=sys.stderr)
        return 1
    return code
