"""`offboard demo`: the whole loop. Starts the simulator (its own process, UDP on 127.0.0.1) with the
scenario's near-wall disturbances, flies the agent from x0 to the reference with the tube MPC, lands,
and writes DIR/flight.tlog, DIR/steps.csv, DIR/*.png and DIR/summary.json.

Default: lockstep (fast and reproducible), seed 0, the paper's scenario, PX4 flavour, --out ./demo-out.

The summary says what the tube guarantee rests on (as `offboard fly`'s): in-tube fraction, worst Z gauge, the
one-step residuals outside W, MAVLink loss, latency (our TIMESYNC round trips; free-running only: in lockstep
the vehicle's clock waits for each answer, so there is no latency to measure or compensate) and stale control
periods. A flight that broke the tube ends "completed, tube NOT held on N steps (...)"; --strict exits 1 then.

This module is the flight (`DemoConfig`, `fly_demo`, `fly_demo_mqtt`) and the command line; what the summary
says and how it is printed is offboard/demo_summary.py.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from offboard.demo_summary import format_summary, signing_summary, strict_broken, summarize
from offboard.errors import ConfigError
from offboard.netem_model import Impairment
from offboard.simproc import SimProcess, _vec, free_udp_port
from offboard.simproc import free_udp_port as _free_udp_port  # noqa: F401 - older callers import it from here

DEFAULT_OUT = "demo-out"
ESTIMATE_NOISE = ("off", "px4-sih", "mocap")  # the simulator's --estimate-noise presets


def add_parser(subparsers) -> None:
    from offboard.checks import finite_float, integer, metres, seconds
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
    p.add_argument("--scenario", default=None, metavar="FILE", help="scenario TOML (default: the paper's)")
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
    from offboard.mqtt_config import add_mqtt_arguments

    add_mqtt_arguments(p)  # the agent's state/status/events/commands AND the simulator's truth, one broker
    from offboard.logs import add_log_arguments

    add_log_arguments(p, demo=True)
    p.set_defaults(func=run)


def sim_disturbance_args(scenario, frame) -> list[str]:
    """The scenario's [disturbance] (paper axes about the reference) -> the simulator's NED flags."""
    from offboard.frames import paper_plane_to_ned

    d = scenario.disturbance
    args = []
    if d.wall_normal is not None and d.wall_accel_max_mps2 > 0:
        point, normal = paper_plane_to_ned(frame, d.wall_point_m, d.wall_normal)
        args += [f"--wall-point={_vec(point)}", f"--wall-normal={_vec(normal)}",
                 "--wall-accel", f"{d.wall_accel_max_mps2:g}", "--wall-decay", f"{d.wall_decay_m:g}"]
    if d.random_accel_max_mps2 > 0:
        args += ["--random-accel", f"{d.random_accel_max_mps2:g}", "--random-hold", f"{d.random_hold_s:g}"]
    return args


@dataclass(frozen=True)
class DemoConfig:
    """What one demo flight is: the controller, the simulator's flavour and timing, the scenario, the outputs.

    ``speedup`` None flies in lockstep (reproducible, as fast as the machine), S free-running at S x real time.
    ``agent_overrides`` are AgentConfig fields; ``sim_extra`` extra simulator flags (a later flag wins)."""

    controller: str = "tube"
    autopilot: str = "px4"
    speedup: float | None = None
    seed: int = 0
    out: str | Path = DEFAULT_OUT
    scenario_path: str | Path | None = None
    duration_s: float = 10.0
    altitude_m: float = 2.0
    plots: bool = True
    agent_overrides: dict | None = None
    sim_extra: tuple = ()
    start_ned: tuple = (0.0, 0.0, 0.0)
    transport: str = "udp"
    signing_key_path: str | Path | None = None
    require_log: bool = False
    estimate_noise: str = "off"
    # an impaired link between the simulator and the agent (offboard.netem.UdpProxy in this process, the same
    # impairment each way, seeded from `seed`); None: the direct loopback link
    netem: Impairment | None = None

    @property
    def lockstep(self) -> bool:
        return self.speedup is None

    @property
    def mode(self) -> str:
        return "lockstep" if self.speedup is None else f"speedup {self.speedup:g}"

    def replace(self, **changes) -> DemoConfig:
        return dataclasses.replace(self, **changes)


_DEMO_FIELDS = frozenset(f.name for f in dataclasses.fields(DemoConfig))


def demo_config(config: DemoConfig | None = None, **fields) -> DemoConfig:
    """``config`` (default DemoConfig()) with ``fields`` replaced; ``lockstep`` is accepted and must agree with
    ``speedup`` (lockstep is the absence of a speed-up)."""
    lockstep = fields.pop("lockstep", None)
    unknown = sorted(set(fields) - _DEMO_FIELDS)
    if unknown:
        raise TypeError(f"fly_demo: unknown argument(s) {', '.join(unknown)}")
    cfg = dataclasses.replace(config or DemoConfig(), **fields)
    if lockstep is not None and bool(lockstep) != cfg.lockstep:
        raise TypeError(f"fly_demo: lockstep={lockstep} contradicts speedup={cfg.speedup}")
    return cfg


async def fly_demo(config: DemoConfig | None = None, /, *, design=None, log=None, status=None, on_sim=None,
                   **fields) -> dict:
    """Start the simulator, fly, land, write the logs; returns the summary dict. ``config`` says what to fly
    (DemoConfig fields may also be given as keywords, replacing its values); ``design`` a prebuilt TubeDesign
    (else built from the scenario), ``log``/``status`` the agent's line and live-status callbacks, ``on_sim``
    called with (sim, agent) once both exist. Free-running (speedup), the agent measures the latency with its
    own TIMESYNC requests (2 Hz) unless agent_overrides say otherwise."""
    from offboard import TubeDesign, load_scenario
    from offboard.agent import Agent, AgentConfig, default_reference_ned
    from offboard.frames import ReferenceFrame
    from offboard.link import Link
    from offboard.logs import LogFailures, StepLog, TlogWriter, open_log

    c = demo_config(config, **fields)
    t_wall = time.monotonic()
    out_dir = Path(c.out)
    out_dir.mkdir(parents=True, exist_ok=True)  # noqa: ASYNC240 -- once, before any process starts
    scenario = load_scenario(c.scenario_path)
    if c.estimate_noise not in ESTIMATE_NOISE:
        raise ConfigError(f"--estimate-noise: must be one of {', '.join(ESTIMATE_NOISE)}, "
                          f"got {c.estimate_noise!r}")
    # in lockstep the vehicle's clock waits for the agent, so a state older than 1 wall second only means a
    # starved simulator process (a loaded machine), not a stale estimate: allow 5 s there
    overrides = {"timesync_probe_hz": 0.0 if c.lockstep else 2.0, **({"stale_timeout_s": 5.0} if c.lockstep else {}),
                 **(c.agent_overrides or {})}
    cfg = AgentConfig(controller=c.controller, hold_s=c.duration_s, altitude_m=c.altitude_m, log=log, status=status,
                      **overrides)
    frame = ReferenceFrame(cfg.reference_ned or default_reference_ned(scenario.x0, c.altitude_m))
    if design is None:
        design = TubeDesign.from_scenario(c.scenario_path)
    sim_extra = list(c.sim_extra)
    signing_key = None
    if c.signing_key_path is not None:
        from offboard.signing import load_key

        signing_key = load_key(c.signing_key_path, "--signing-key")  # ConfigError before any process starts
        sim_extra += ["--signing-key", str(Path(c.signing_key_path).resolve())]  # noqa: ASYNC240 -- before start
    if c.estimate_noise != "off":
        sim_extra += ["--estimate-noise", c.estimate_noise]
    if c.netem is not None and c.transport != "udp":
        raise ConfigError("netem: only on the UDP link (transport udp)")
    proxy_port = free_udp_port() if c.netem is not None else None  # the simulator sends here, the proxy on
    sim = SimProcess(autopilot=c.autopilot, lockstep=c.lockstep, speedup=c.speedup, seed=c.seed,
                     period_s=scenario.dt, extra=[*sim_disturbance_args(scenario, frame), *sim_extra],
                     start_ned=c.start_ned, transport=c.transport, agent_port=proxy_port)
    url = sim.url
    proxy = None
    if c.netem is not None:
        from offboard.netem import UdpProxy

        agent_port = free_udp_port()
        url = f"udpin:127.0.0.1:{agent_port}"
        proxy = UdpProxy(("127.0.0.1", sim.agent_port), ("127.0.0.1", agent_port), forward=c.netem,
                         reverse=c.netem, seed=c.seed)
    tlog_path = out_dir / "flight.tlog"
    log_failures = LogFailures(log, require=c.require_log)  # a failing log never raises into control
    # x0 in X_N, references admissible (FlightRefused, a ConfigError): the agent's own check, on an agent that
    # never flies, before any process is started or any log opened
    Agent(Link(url), design, cfg).preflight_check()
    design.require_invariant_terminal_set()  # X̄_f proved invariant, else refused before the simulator starts
    tlog = open_log(TlogWriter, tlog_path, "--out", overwrite=True, on_failure=log_failures)
    steplog = open_log(StepLog, out_dir / "steps.csv", "--out", overwrite=True, on_failure=log_failures)
    if proxy is not None:
        await proxy.start()
    try:
        await sim.start()
    except BaseException:
        if proxy is not None:
            await proxy.stop()
        raise
    try:
        link = Link(url, tlog=tlog, signing_key=signing_key, require_signing=signing_key is not None)
        await link.open()
        try:
            agent = Agent(link, design, cfg, steplog=steplog)
            log_failures.attach(agent)
            if on_sim is not None:
                on_sim(sim, agent)
            loop = asyncio.get_running_loop()
            loop.add_signal_handler(signal.SIGINT, agent.interrupt)
            try:
                report = await agent.run()
            finally:
                loop.remove_signal_handler(signal.SIGINT)
        finally:
            await link.close()
    finally:
        tlog.close()
        steplog.close()
        await sim.stop()
        if proxy is not None:
            await proxy.stop()
    sim_stats = sim.stats()  # None from a simulator that does not print its exit statistics
    summary = summarize(report, scenario, frame, seed=c.seed, tlog_path=tlog_path, out_dir=out_dir, mode=c.mode,
                        wall_s=time.monotonic() - t_wall)
    summary["tube_wall_s"] = report.tube_wall_s
    summary["estimate_noise"] = c.estimate_noise
    summary["netem"] = None
    if proxy is not None and c.netem is not None:
        summary["netem"] = {"impairment": dataclasses.asdict(c.netem),
                            "counters": {d: proxy.counters[d].as_dict() for d in ("forward", "reverse")}}
    summary["sim_stats"] = sim_stats
    summary["signing"] = signing_summary(report, signing_key is not None, sim_stats)
    summary["log_failures"] = log_failures.failures  # the live list: failures after the flight land in it too
    summary["scenario"] = str(Path(c.scenario_path).resolve()) if c.scenario_path else None  # noqa: ASYNC240 -- landed
    if c.plots:
        from offboard.plots import plot_flight

        try:
            summary["plots"] = [str(p) for p in plot_flight(out_dir, design=design, report=report, frame=frame)]
        except OSError as exc:  # a full disk after the flight: said, not a traceback
            _said_after_flight(log_failures, log, f"{out_dir}: plots not written ({exc.strerror or exc})")
    try:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    except OSError as exc:
        _said_after_flight(log_failures, log, f"{out_dir / 'summary.json'}: write failed ({exc.strerror or exc})")
    return summary


def _said_after_flight(log_failures, log, text: str) -> None:
    log_failures.failures.append(text)
    if log is not None:
        log(text)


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
    from offboard.commands.fly import _apply_commands
    from offboard.mqtt import MqttBridge
    from offboard.mqtt_telemetry import state_message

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
        tasks.append(asyncio.create_task(_apply_commands(bridge, agent), name="mqtt-commands"))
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
    from offboard.mqtt_config import config_from_args as mqtt_config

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
