"""`offboard identify --connect URL`: fly the excitation on a vehicle and log it to a tlog for identification.

The flight, on any vehicle `offboard fly --connect` flies (the bundled simulator, PX4, ArduPilot):
  1. the autopilot's own sequence (offboard.autopilots, as the agent runs it): readiness, arming retried while
     refused, take-off to --altitude, OFFBOARD / GUIDED, a position hold; the hold point H is where it settles;
  2. per doublet, on one paper axis at a time (x, y, z, x, y, z, ...): position setpoints move the vehicle to
     the doublet's start, H - s a T^2 / 2 along the axis, and hold it there for --hold s (the autopilot's own
     position control re-centres it); then acceleration-only SET_POSITION_TARGET_LOCAL_NED (type_mask 0x0C3F,
     MAV_FRAME_LOCAL_NED, NED, so up is negative z) at every control period: s a for T, -s a for 2T, s a for
     T, zero on the other axes; the ideal double integrator then sweeps H ± a T^2 / 2 and stops where it
     started. Doublet k has sign s = (+, -, -, +)[k % 4] and amplitude (1, 1/2)[k % 2] times --amplitude;
  3. position hold at H, then LAND (the autopilot's sequence), and the wait for the disarm.
The box: at every control period of a doublet the estimate (x̂, relative to H) predicts the rest of the doublet
(double integrator, the planned commands) and the braking the autopilot would need if the doublet stopped now
(0.3 s of reaction at the current speed, then 1 m/s^2); when either leaves ±--box on any axis, the doublet
is cut at once and the position hold at H takes over. Cut doublets are counted and named in the report.
Everything goes over the agent's own tasks (offboard.agent.Agent: reader, control, streamer, supervisor), with
the excitation as the agent's mission (ExcitationMission, an offboard.agent.protocols.Mission), so lockstep
vehicles, TIMESYNC, stale-state and Ctrl-C safety behave as in `offboard fly`.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import signal
import sys
from dataclasses import dataclass

import numpy as np

from offboard.agent import Agent, AgentConfig
from offboard.errors import ConfigError, TubeflightError
from offboard.frames import ned_vector_to_paper, paper_vector_to_ned
from offboard.profiles.identity import VehicleIdentity, identity_in_flight
from offboard.vocab import Outcome, Phase

SIGNS = (1.0, -1.0, -1.0, 1.0)
LEVELS = (1.0, 0.5)
REACTION_S = 0.3  # s at the current speed before the autopilot's position hold brakes
BRAKE_MPS2 = 1.0  # the deceleration assumed for that braking
SETTLE_M = 0.1  # a pre-position counts as reached within this (fraction of the box) ...
SETTLE_MPS = 0.15  # ... and below this speed


class ExcitationFailed(TubeflightError):
    """The excitation flight did not complete (the message says why; the tlog is kept)."""


@dataclass
class Plan:
    amplitude: np.ndarray  # (3,) m/s^2 per paper axis
    box_m: float
    doublets: int  # per axis
    pulse_s: float  # T
    hold_s: float
    altitude_m: float
    ready_timeout_s: float
    dt: float
    rate_hz: float = 20.0  # the setpoint re-send rate between periods (as offboard fly --rate)
    setpoint_copies: int = 1  # each new setpoint sent this many times back to back (as fly --setpoint-copies)

    def doublet(self, k: int, axis: int) -> tuple[float, float]:
        """(signed amplitude, sweep half-width a T^2 / 2) of doublet k on axis."""
        a = SIGNS[k % 4] * LEVELS[k % 2] * float(self.amplitude[axis])
        return a, abs(a) * self.pulse_s ** 2 / 2

    def command(self, a: float, t: float) -> float | None:
        """The doublet's command t s after its start (None: it is over)."""
        T = self.pulse_s
        if t < -1e-9 or t >= 4 * T - 1e-9:
            return None
        return a if (t < T - 1e-9 or t >= 3 * T - 1e-9) else -a


def plan_from_args(args, scenario) -> Plan:
    """The excitation plan from the CLI options and the base scenario (its U gives the default amplitude)."""
    if args.amplitude is not None:
        amp = np.full(3, float(args.amplitude))
    else:
        amp = np.minimum(-np.asarray(scenario.u_lower, float), np.asarray(scenario.u_upper, float))
        if not np.all(amp > 0):
            raise ConfigError("--amplitude: the scenario's U does not contain 0 on every axis; give --amplitude A")
    half = float(amp.max()) * args.duration ** 2 / 2
    if half > 0.8 * args.box:
        raise ConfigError(f"--duration {args.duration:g} s at {amp.max():g} m/s² sweeps ±{half:.3g} m, more than 0.8 "
                          f"of the ±{args.box:g} m --box; use a shorter --duration, a smaller --amplitude or a "
                          "larger --box")
    return Plan(amplitude=amp, box_m=float(args.box), doublets=int(args.doublets), pulse_s=float(args.duration),
                hold_s=float(args.hold), altitude_m=float(args.altitude), ready_timeout_s=float(args.ready_timeout),
                dt=float(scenario.dt),
                rate_hz=float(args.rate) if getattr(args, "rate", None) is not None else max(20.0, 1.0 / scenario.dt),
                setpoint_copies=int(getattr(args, "setpoint_copies", 1) or 1))


class _NoDesign:
    """What the agent needs of a design (offboard.agent.protocols.Design) when no tube is flown: the scenario, and
    no limits on the references or the start point."""

    def __init__(self, scenario):
        self.scenario = scenario
        self.dt = scenario.dt
        self.N = scenario.N
        self.reference = np.asarray(scenario.reference, dtype=float).reshape(3)

    def check_reference(self, r) -> None:
        return None

    def contains_initial_state(self, x) -> bool:
        return True

    def with_reference(self, r) -> _NoDesign:
        return self

    def z_gauge(self, x, x_bar) -> float:
        return math.nan


class ExcitationMission:
    """The excitation as the agent's mission: the agent's control task answers each boundary with the doublet's
    acceleration (``step``) while one is flown (phase "tube", the agent's acceleration path), else with the
    position hold."""

    def __init__(self, plan: Plan):
        self.plan = plan
        self.hold_ned: np.ndarray | None = None
        self._doublet: tuple[int, float, int] | None = None  # (axis, signed amplitude, start ms) while flown
        self._doublet_done: asyncio.Future | None = None
        self.excursion_m = 0.0
        self.cut: list[str] = []
        self.flown = 0
        self.doublet_windows: list = []  # (axis, amplitude, t0 ms, t1 ms, cut)
        self.identity: VehicleIdentity | None = None  # who the vehicle is (offboard.profiles), read before arming

    # ---------------------------------------------------------------- the boundary answer in phase "tube"
    def step(self, agent: Agent, st, tb: int):
        assert self._doublet is not None  # phase TUBE is set only while a doublet is flown
        axis, a, t0 = self._doublet
        p_rel = ned_vector_to_paper(np.asarray(st.pos, float) - self.hold_ned)
        v = ned_vector_to_paper(np.asarray(st.vel, float))
        self.excursion_m = max(self.excursion_m, float(np.max(np.abs(p_rel))))
        plan = self.plan
        t = (tb - t0) / 1000.0
        u_now = plan.command(a, t)
        why = None if u_now is None else self._leaves_box(p_rel, v, axis, a, t)
        if u_now is None or why is not None:
            if why is not None:
                self.cut.append(f"doublet {self.flown + 1} on {'xyz'[axis]} ({a:+g} m/s²) cut at {t:.2f} s: {why}")
            self.doublet_windows.append((axis, a, t0, tb, why is not None))
            self._doublet = None
            agent.phase = Phase.OFFBOARD
            agent.stream_hold(self.hold_ned)
            if self._doublet_done is not None and not self._doublet_done.done():
                self._doublet_done.set_result(why is None)
            return agent.safe_accel(np.zeros(3)), None  # this boundary: zero; the hold from the next one
        u = np.zeros(3)
        u[axis] = u_now
        return agent.safe_accel(u), None

    def _leaves_box(self, p, v, axis, a, t) -> str | None:
        """Why continuing the doublet would leave the box (None: it stays inside)."""
        plan, box, dt = self.plan, self.plan.box_m, self.plan.dt
        brake = p + np.sign(v) * (np.abs(v) * REACTION_S + v * v / (2 * BRAKE_MPS2))
        if np.any(np.abs(brake) > box):
            i = int(np.argmax(np.abs(brake)))
            return f"stopping from v = {v[i]:+.2f} m/s at p = {p[i]:+.2f} m would reach {brake[i]:+.2f} m on {'xyz'[i]}"
        pp, vv = p.copy(), v.copy()
        s = t
        while True:
            c = plan.command(a, s)
            if c is None:
                break
            u = np.zeros(3)
            u[axis] = c
            pp = pp + vv * dt + u * dt * dt / 2
            vv = vv + u * dt
            if np.any(np.abs(pp) > box):
                i = int(np.argmax(np.abs(pp)))
                return f"the rest of it predicts p = {pp[i]:+.2f} m on {'xyz'[i]} at {s + dt:.2f} s"
            s += dt
        return None

    # ---------------------------------------------------------------- the mission
    async def fly(self, agent: Agent) -> None:
        link, plan = agent.link, self.plan
        agent.u_lo = np.minimum(agent.u_lo, -plan.amplitude)  # the commands are the plan's, clipped to it
        agent.u_hi = np.maximum(agent.u_hi, plan.amplitude)
        seq, deadline = await agent.start_up()
        v = link.vehicle
        self.identity = await identity_in_flight(agent)  # who was calibrated, before anything is armed
        if v.landed_state == 0:
            await agent.wait_until(lambda: v.landed_state != 0, 1.0, 2.0)
        if agent.is_airborne():
            agent.event(f"vehicle already armed and in the air ({v.mode}): picking it up")
            agent.mark_ready()
            await seq.pick_up()
        else:
            ground = float(agent.state.pos[2])
            await seq.prepare_arming(deadline)
            tries = await seq.arm(deadline)
            agent.report.arming_tries = tries
            agent.mark_ready()
            agent.event(f"armed ({tries} {'try' if tries == 1 else 'tries'})")
            await seq.take_off(plan.altitude_m, ground - plan.altitude_m)
            await seq.enter_offboard()
        if not await agent.wait_state(lambda s: link.vehicle.is_offboard(), 3.0, "mode switch"):
            raise ExcitationFailed(f"the vehicle did not enter {seq.offboard_mode} (mode {v.mode})")
        agent.phase = Phase.OFFBOARD
        self.hold_ned = np.array(agent.state.pos, float)
        agent.stream_hold(self.hold_ned)
        agent.event(f"{v.mode}: holding at NED {tuple(round(float(c), 2) for c in self.hold_ned)}; doublets within "
                    f"±{plan.box_m:g} m of it")
        await agent.vehicle_sleep(plan.hold_s)
        for k in range(plan.doublets):
            for axis in range(3):
                await self._one_doublet(agent, k, axis)
        agent.stream_hold(self.hold_ned)
        await agent.vehicle_sleep(plan.hold_s)
        await agent.land_and_wait(ExcitationFailed)
        agent.report.outcome = Outcome.COMPLETED
        agent.report.message = f"excitation flown: {self.flown} doublets, {len(self.cut)} cut short"

    async def _one_doublet(self, agent: Agent, k: int, axis: int) -> None:
        plan = self.plan
        a, half = plan.doublet(k, axis)
        e = np.zeros(3)
        e[axis] = -math.copysign(half, a)  # the start: the sweep then covers H ± half
        start = self.hold_ned + paper_vector_to_ned(e)
        agent.stream_hold(start)
        box = plan.box_m

        def settled(s):
            d = ned_vector_to_paper(np.asarray(s.pos, float) - start)
            return float(np.max(np.abs(d))) < SETTLE_M * box and float(np.max(np.abs(s.vel))) < SETTLE_MPS

        await agent.wait_state(settled, 3 * plan.hold_s + 10.0, "pre-position before a doublet")
        await agent.vehicle_sleep(plan.hold_s)
        self._doublet_done = asyncio.get_running_loop().create_future()
        t0 = (agent.state.time_boot_ms // agent.dt_ms + 1) * agent.dt_ms  # the next boundary
        self._doublet = (axis, a, t0)
        agent.phase = Phase.TUBE  # the agent's acceleration path: step above answers each boundary
        await agent.wait_state(lambda s: self._doublet_done.done(), 4 * plan.pulse_s + 5.0, "doublet")
        self.flown += 1
        agent.stream_hold(self.hold_ned)


def fly_excitation(url: str, plan: Plan, tlog_path: str, args) -> dict:
    """Fly the plan on the vehicle at url, logging every frame to tlog_path. Returns what was flown (dict)."""
    return asyncio.run(_fly(url, plan, tlog_path, args))


async def _fly(url: str, plan: Plan, tlog_path: str, args) -> dict:
    import tomllib

    from offboard.control.scenario import parse_scenario
    from offboard.identify.report import base_text
    from offboard.link.connection import Link, LinkError
    from offboard.logs import LogFailures, TlogWriter, open_log

    text, name = base_text(args.base)
    scenario = parse_scenario(tomllib.loads(text), name)
    tty = sys.stderr.isatty()

    def log(line):
        print(("\n" if tty else "") + f"offboard identify: {line}", file=sys.stderr, flush=True)

    def status(line):
        if tty:
            print("\r" + line[:150].ljust(150), end="", file=sys.stderr, flush=True)

    cfg = AgentConfig(ready_timeout_s=plan.ready_timeout_s, log=log, status=status,
                      setpoint_rate_hz=plan.rate_hz, setpoint_copies=plan.setpoint_copies)
    failures = LogFailures(log)
    tlog = open_log(TlogWriter, tlog_path, "--tlog", overwrite=False, on_failure=failures)
    link = Link(url, tlog=tlog)
    mission = ExcitationMission(plan)
    agent = Agent(link, _NoDesign(scenario), cfg, mission=mission)
    link.connect_wait_s = min(plan.ready_timeout_s, 30.0)
    try:
        await link.open()
    except (LinkError, OSError) as exc:
        tlog.close()
        raise ConfigError(f"--connect: {exc}") from None
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, agent.interrupt)
    loop.add_signal_handler(signal.SIGTERM, agent.interrupt)
    try:
        report = await agent.run()
    finally:
        loop.remove_signal_handler(signal.SIGINT)
        loop.remove_signal_handler(signal.SIGTERM)
        await link.close()
        tlog.close()
    if tty:
        print(file=sys.stderr)
    if report.outcome != Outcome.COMPLETED:
        if report.outcome == Outcome.REFUSED:
            raise ConfigError(report.message)
        raise ExcitationFailed(f"{report.outcome}: {report.message} (the tlog {tlog_path} keeps what was flown)")
    assert mission.hold_ned is not None  # set when a completed mission started
    return {"url": url, "autopilot": report.autopilot, "tlog": str(tlog_path), "doublets_flown": mission.flown,
            "doublets_cut": len(mission.cut), "cut": list(mission.cut), "box_m": plan.box_m,
            "max_excursion_m": mission.excursion_m, "amplitude_mps2": plan.amplitude.tolist(),
            "pulse_s": plan.pulse_s, "hold_ned": mission.hold_ned.tolist(), "setpoint_rate_hz": plan.rate_hz,
            "setpoint_copies": plan.setpoint_copies,
            "identity": None if mission.identity is None else dataclasses.asdict(mission.identity),
            "windows": [(int(ax), float(a), int(t0), int(t1), bool(c)) for ax, a, t0, t1, c in mission.doublet_windows]}
