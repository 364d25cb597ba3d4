"""The demo flight: the bundled simulator started as its own process (UDP on 127.0.0.1, or TCP), the agent flown
against it from x0 to the reference with the tube MPC, the landing, and the logs (DIR/flight.tlog, DIR/steps.csv,
DIR/*.png, DIR/summary.json). `offboard demo` and the Monte Carlo's udp loop fly it.

Default: lockstep (fast and reproducible), seed 0, the paper's scenario, PX4 flavour, out ./demo-out.
What the summary says and how it is printed is offboard/flights/summary.py.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from offboard.errors import ConfigError
from offboard.flights.summary import signing_summary, summarize
from offboard.netem.model import Impairment
from offboard.processes.simulator import SimProcess, _vec, free_udp_port

DEFAULT_OUT = "demo-out"
ESTIMATE_NOISE = ("off", "px4-sih", "mocap")  # the simulator's --estimate-noise presets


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


def bundled_profile(autopilot: str) -> Path:
    """The bundled vehicle's own profile for a flavour (offboard/scenarios/bundled-px4.toml, bundled-ardupilot.toml):
    made by `offboard calibrate --bundled-vehicle FLAVOUR --forces`, with the demo's wall pull and random force in W."""
    from offboard.profiles.store import bundled_path

    return bundled_path(f"bundled-{'ardupilot' if autopilot == 'ardupilot' else 'px4'}.toml")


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
    scenario_path: str | Path | None = None  # None: the bundled vehicle's own profile for the flavour (certified)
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
    from offboard.link.connection import Link
    from offboard.logs import LogFailures, StepLog, TlogWriter, open_log

    c = demo_config(config, **fields)
    t_wall = time.monotonic()
    out_dir = Path(c.out)
    out_dir.mkdir(parents=True, exist_ok=True)  # noqa: ASYNC240 -- once, before any process starts
    scenario_path = c.scenario_path if c.scenario_path is not None else bundled_profile(c.autopilot)
    scenario = load_scenario(scenario_path)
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
        design = TubeDesign.from_scenario(scenario_path)
    sim_extra = list(c.sim_extra)
    signing_key = None
    if c.signing_key_path is not None:
        from offboard.link.signing import load_key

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
        from offboard.netem.proxy import UdpProxy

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
    summary["scenario"] = str(Path(scenario_path).resolve())  # noqa: ASYNC240 -- landed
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
