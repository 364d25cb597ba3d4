"""The vehicle process: a Quadrotor flown by an Autopilot, spoken to over MAVLink links, paced by a Clock.

Loop (sim time in integer microseconds, physics on the 1 ms grid):
  at each event time t (a stream due, the 100 Hz autopilot tick, a lockstep boundary):
    read every socket without blocking and handle the messages (engaged lockstep: only at boundaries, see
      `poll`, so that every message takes effect at a boundary fixed by its send order: reproducible runs),
    send the telemetry due at t (state at t, time_boot_ms = t // 1000),
    at a lockstep boundary send LOCAL_POSITION_NED (once the estimator offers one) and a TIMESYNC request
      (tc1 = 0, ts1 = boundary ns) on every control link and, if engaged, hold the clock until the answer
      arrives or the wall timeout passes (sim/vehicle/lockstep_hold.py; the gate's books: sim/clock/lockstep.py),
    run the autopilot tick (mode logic -> acceleration and yaw setpoint),
    wait (select() on the sockets) until the wall clock allows the next event, unless lockstep is engaged
      (a quiet event, the bare autopilot tick, does not wake the process: sim/vehicle/paced_wait.py),
    step the physics in one chunk to the next event.
Before the loop the start-up heap is frozen out of the garbage collector's reach (sim/vehicle/process.py).
`python -m sim --fleet N` (sim/vehicle/fleet.py) runs N of these vehicles in one process and one loop.
Nothing a peer sends can stop the loop: every handler is wrapped, errors are counted (`stats`).

Start-up (sim/autopilot/startup.py, --startup realistic by default, all in vehicle time): the estimator warms up as
the real autopilot's does (messages withheld until their estimate exists, readiness words in HEARTBEAT / SYS_STATUS /
ESTIMATOR_STATUS / EKF_STATUS_REPORT, arming refused with the autopilot's own result and text), long STATUSTEXTs go
out in chunks (id, chunk_seq), and the ArduPilot flavour holds its clock at t = 0 until its first TCP client.
--startup instant: ready at t = 0, texts cut to 50 characters. --estimate-noise (sim/autopilot/estimate_noise.py):
noise on the published estimate only.

MAVLink 2, system 1 + instance, component 1. The vehicle owns its parts and delegates to them: `radio`
(sim/vehicle/radio.py: the links, sockets and signing), `hold` (the lockstep hold), `paced` (the paced clock's
waits), `run_report` (sim/vehicle/report.py: the exit lines); what is sent and what is handled are
sim/wire/telemetry.py and sim/wire/dispatch.py.
Signing (--signing-key, sim/wire/signing.py): every link signs all it sends; only frames signed with the key and a
  fresh timestamp reach the handlers (unsigned HEARTBEAT and RADIO_STATUS excepted); rejections are counted and
  said in one STATUSTEXT per wall second at most ("Signing: N rejected (unsig U bad B old O)").
At exit (stderr): "sim: stopped at t=... s; loop wall ... s cpu ... s; messages in N out N; lockstep holds N misses
  N; overruns N; handler errors N", with signing "sim: signing rejected ...", then one machine-readable line
  "sim: stats {JSON}": t_s (vehicle time), wall_s, cpu_s, overruns, signing (null when off, else rejected,
  unsigned, bad, old, accepted counts), links (per link name: packets "in" handled, "out" sent) and the counters.
"""

from __future__ import annotations

import inspect
import math
import sys
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.autopilot.autopilot import Autopilot
from sim.autopilot.estimate_noise import EstimateNoise
from sim.autopilot.modes import Flavour
from sim.autopilot.numbers import MAV_SEVERITY_WARNING
from sim.autopilot.param_table import ParamTable
from sim.autopilot.startup import Startup
from sim.clock.grid import STEP_US, TICK_US
from sim.clock.lockstep import Lockstep
from sim.clock.pacing import Clock, wall_now
from sim.physics.quadrotor import Quadrotor
from sim.vehicle.config import SimConfig, address
from sim.vehicle.lockstep_hold import LockstepHold
from sim.vehicle.paced_wait import PacedWait
from sim.vehicle.process import freeze_heap
from sim.vehicle.radio import Radio
from sim.vehicle.report import RunReport, SimStats
from sim.wire import dispatch, telemetry
from sim.wire.streams import LinkState

if TYPE_CHECKING:
    from sim.truth.csv_log import TruthLog
    from sim.truth.mqtt import TruthPublisher

__all__ = ["Vehicle"]


_BUILD = object()  # send_due_streams: a message due, not built yet


def _make_quadrotor(cfg: SimConfig) -> Quadrotor:
    """Build the Quadrotor with whatever of the documented keywords its constructor takes."""
    accepted = inspect.signature(Quadrotor.__init__).parameters
    kwargs: dict[str, Any] = dict(position_ned=tuple(cfg.start_ned), yaw=cfg.start_yaw_rad, seed=cfg.seed,
                                  ground_z_ned=0.0)
    if "params" in accepted:
        kwargs["params"] = cfg.vehicle
    if "disturbances" in accepted and cfg.disturbances is not None:
        kwargs["disturbances"] = cfg.disturbances
    in_air = cfg.start_ned[2] < -1e-6
    if in_air and "hover" in accepted:
        kwargs["hover"] = True
    return Quadrotor(**kwargs)


class Vehicle:
    """The whole simulated vehicle process (without the CLI): build with a SimConfig, then `run()`."""

    def __init__(self, cfg: SimConfig, out=None):
        self.cfg = cfg = cfg.resolved()
        self.out = out if out is not None else sys.stdout
        if cfg.autopilot not in tuple(Flavour):
            raise ValueError(f"autopilot must be px4 or ardupilot, not {cfg.autopilot!r}")
        self.flavour = Flavour(cfg.autopilot)
        self.system_id = cfg.system_id
        _make_quadrotor(cfg).step(0.001, (0.0, 0.0, 0.0), 0.0)  # warm up (compiles / loads the physics kernel)
        self.quad = _make_quadrotor(cfg)
        self.params = ParamTable(self.flavour, self.system_id)
        in_air = cfg.start_ned[2] < -1e-6
        self.startup = Startup(self.flavour, cfg.startup, cfg.estimator_warmup_s, in_air=in_air)
        self.autopilot = Autopilot(self.quad, self.params, self.flavour, self.system_id, 1, startup=self.startup)
        self.autopilot.home_alt_amsl_m = cfg.home[2]
        self.autopilot.home_ned = np.array([cfg.start_ned[0], cfg.start_ned[1], 0.0])
        if in_air:
            self.autopilot.start_in_air(np.array(cfg.start_ned, dtype=float))
        self.noise = EstimateNoise(cfg.estimate_noise, cfg.seed)
        self.clock = Clock(cfg.speedup if not cfg.lockstep else 1.0)
        self.lockstep = Lockstep(period_us=int(round(cfg.lockstep_period_s * 1e6)), timeout_s=cfg.lockstep_timeout_s)
        if cfg.lockstep:
            if self.lockstep.period_us < STEP_US or self.lockstep.period_us % STEP_US:
                raise ValueError("lockstep period must be a positive multiple of 0.001 s")
            if not cfg.lockstep_timeout_s > 0:
                raise ValueError("lockstep timeout must be > 0 s")
        self.stats = SimStats()
        self.radio = Radio(cfg, self.flavour, self.startup.realistic, self.clock, self.stats, self.handler_error)
        self.hold = LockstepHold(self)
        self.paced = PacedWait(self)
        self.run_report = RunReport(cfg, self.clock, self.lockstep, self.stats, self.radio)
        self.accel_sp: np.ndarray | list[float] = np.array([0.0, 0.0, 9.80665])
        self.yaw_sp = float(self.quad.euler[2])
        self._next_tick_us = 0
        self._last_tick_us: int | None = None
        self._setpoint_key: tuple | None = None  # stamp and fields of the last setpoint accepted on a control link
        self._noise_next_us = 0
        self.streams_due_us: float = 0.0  # the first stream due on any link, as of the last next_event_us
        self.stop_requested = False
        self._snap_t = -1
        self._snap = None
        self.truth: TruthPublisher | None = None  # when --mqtt is given (offer() at every event)
        self.truth_log: TruthLog | None = None  # when --truth-log is given (offer() at every event)

    @property
    def links(self) -> list[LinkState]:
        """The open links (the radio's)."""
        return self.radio.links

    # ---------------------------------------------------------------- lifecycle
    def ready_line(self) -> str:
        c, r = self.cfg, self.radio
        udp_listen, udp_remote = address(c.udp_listen), address(c.udp_remote)
        parts = [f"sim ready: {self.flavour} instance {c.instance} sysid {self.system_id} compid 1",
                 f"offboard udp listen {udp_listen[0]}:{r.offboard.link.listen[1]} "
                 f"send {udp_remote[0]}:{udp_remote[1]}"]
        if r.gcs:
            gcs_listen, gcs_remote = address(c.gcs_listen), address(c.gcs_remote)
            parts.append(f"gcs udp listen {gcs_listen[0]}:{r.gcs.link.listen[1]} "
                         f"send {gcs_remote[0]}:{gcs_remote[1]}")
        if r.tcp_server:
            parts.append(f"tcp listen {address(c.tcp)[0]}:{r.tcp_server.listen[1]}")
        if c.lockstep:
            clock = f"lockstep period {c.lockstep_period_s:g} s timeout {c.lockstep_timeout_s:g} s"
            if c.lockstep_wait_start:
                clock += " waiting at t=0 for the first setpoint"
        else:
            clock = f"speedup {c.speedup:g}"
        parts.append(f"clock {clock}")
        parts.append(f"vehicle {c.vehicle} seed {c.seed}")
        st = self.startup
        if st.realistic:
            parts.append(f"startup realistic (estimator ready at t={st.warmup_s_effective:g} s vehicle time)")
        else:
            parts.append("startup instant")
        if self.paced.waits_for_tcp():
            parts.append("clock starts when the first tcp client connects")
        if self.noise.enabled:
            parts.append(f"estimate noise {self.noise.preset}")
        if r.signing is not None:
            parts.append("signing on")
        return ", ".join(parts)

    def request_stop(self, *_args) -> None:
        self.stop_requested = True

    def close(self) -> None:
        self.radio.close()
        if self.truth is not None:
            self.truth.close()
            print(self.truth.summary(), file=sys.stderr, flush=True)
        if self.truth_log is not None:
            self.truth_log.close()

    def report(self, wall: float, cpu: float) -> None:
        """The exit lines on stderr (sim/vehicle/report.py)."""
        self.run_report.print_exit_lines(wall, cpu)

    # ---------------------------------------------------------------- messages in (sim/wire/dispatch.py)
    def poll(self, timeout_s: float = 0.0, until_answer: bool = False) -> int:
        """Wait up to timeout_s for traffic on any socket, read it all, then handle the queued messages in order.

        until_answer (lockstep hold): on the control links, stop right after the setpoint that releases the
        clock; what came after it waits in the queue for the next boundary. With no socket reads between
        boundaries while lockstep is engaged, every message then takes effect at a boundary fixed by the
        order the client sent it in: the run is reproducible, commands included."""
        radio = self.radio
        radio.read(0.0 if radio.pending else timeout_s)
        n = 0
        for ls in list(radio.links):
            q = ls.pending
            control = ls.control
            while q:
                m = q.popleft()
                n += 1
                ls.packets_in += 1
                self.stats.messages_in += 1
                try:
                    self.handle(m, ls)
                except Exception as exc:
                    self.handler_error(f"{m.get_type()}: {type(exc).__name__}: {exc}")
                if until_answer and control and not self.lockstep.holding:
                    break
        radio.drop_closed_clients()
        text = radio.signing_text_due()
        if text:
            self.autopilot.say(MAV_SEVERITY_WARNING, text)
            self.flush_events()
        return n

    def handle(self, m, ls: LinkState) -> None:
        dispatch.handle(self, m, ls)

    def handler_error(self, text: str) -> None:
        """A handler (or a socket) failed: counted, said on stderr unless --quiet; the loop goes on."""
        self.stats.handler_errors += 1
        self.stats.last_error = text
        if not self.cfg.quiet:
            print(f"sim: handler error: {text}", file=sys.stderr)

    def flush_events(self) -> None:
        """Send the autopilot's queued STATUSTEXTs on every link (sim/wire/telemetry.py `send_texts`)."""
        if self.autopilot.events:
            telemetry.send_texts(self)

    # ---------------------------------------------------------------- telemetry out (sim/wire/telemetry.py)
    def snapshot(self):
        """The vehicle state at the current sim time as Python floats (read once per event time)."""
        t = self.clock.t_us
        if self._snap_t != t:
            self._snap = self.quad.telemetry_state()
            self._snap_t = t
        return self._snap

    def encode(self, name: str, mav):
        """The message `name` now, with the link codec `mav` (sim/wire/telemetry.py)."""
        return telemetry.encode(self, name, mav)

    def send_due_streams(self) -> None:
        """Send every stream due now on every link. A message due on several links at once is built once (its
        fields depend on the vehicle and the time only; each link frames it with its own sequence number)."""
        t = self.clock.t_us
        made: dict[str, Any] = {}  # name -> the message built at t, or None when withheld
        for ls in self.radio.links:
            for s in ls.streams.values():
                if s.next_us > t:
                    continue
                name = s.name
                if name in made:
                    msg = made[name]
                else:
                    msg = made[name] = None if telemetry.withheld(self, name, t) else _BUILD
                if msg is not None:
                    if name == "LOCAL_POSITION_NED":
                        ls.state_sent_us = t
                    try:
                        if msg is _BUILD:
                            msg = made[name] = telemetry.encode(self, name, ls.link.mav)
                        self.radio.send(ls, msg)
                    except Exception as exc:
                        self.handler_error(f"stream {name}: {type(exc).__name__}: {exc}")
                while s.next_us <= t:
                    s.advance()

    # ---------------------------------------------------------------- main loop
    def next_event_us(self) -> int:
        t = self.clock.t_us
        self.streams_due_us = due = min(ls.next_due() for ls in self.radio.links)  # (for the paced wait)
        nxt = min(self._next_tick_us, due)
        if self.cfg.lockstep:
            nxt = min(nxt, self.lockstep.next_boundary_us(t))
        if self.cfg.duration_s is not None:
            nxt = min(nxt, int(round(self.cfg.duration_s * 1e6)))
        return max(int(nxt), t + STEP_US) if nxt <= t else int(nxt)

    @property
    def next_tick_us(self) -> int:
        """When the autopilot ticks next (us; the 100 Hz grid, or sooner at a setpoint's arrival)."""
        return self._next_tick_us

    def _tick(self, t: int) -> None:
        """The autopilot's 100 Hz step (and one at each setpoint's arrival when free-running, `setpoint_arrived`);
        a failure keeps the last good setpoint (counted, never fatal)."""
        elapsed_us = TICK_US if self._last_tick_us is None else t - self._last_tick_us
        self._last_tick_us = t
        self._next_tick_us = t + TICK_US
        while self._noise_next_us <= t:  # the estimate's noise on its own 100 Hz grid, whatever the ticks
            self.noise.step(TICK_US * 1e-6)
            self._noise_next_us += TICK_US
        for key, sev, text in self.startup.milestones(t):
            self.autopilot.say(sev, text)
            if key == "origin" and self.flavour == Flavour.ARDUPILOT:  # ArduPilot announces its new origin and home
                for name in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
                    self.radio.send_all(lambda mav, n=name: self.encode(n, mav))
        try:
            a, yaw = self.autopilot.update(t, elapsed_us * 1e-6)
            a = [float(x) for x in a]
            if not (all(math.isfinite(x) for x in a) and math.isfinite(yaw)):
                raise ValueError(f"non-finite autopilot output {a}, {yaw}")
            self.accel_sp, self.yaw_sp = a, float(yaw)
        except Exception as exc:
            self.handler_error(f"autopilot update: {type(exc).__name__}: {exc}")
        self.flush_events()

    def now_us(self) -> int:
        """The vehicle's clock when a message is handled (us): the sim time in engaged lockstep; free-running, the
        time the wall clock has reached (messages are handled while the loop waits for its next event, and a
        real autopilot reads its clock, not the time of its last event), never behind the sim time."""
        if self.lockstep_engaged:
            return self.clock.t_us
        return max(self.clock.t_us, self.clock.paced_target_us())

    @property
    def lockstep_engaged(self) -> bool:
        """Lockstep is on and its gate engaged: the clock holds at boundaries, messages are handled there only."""
        return bool(self.cfg.lockstep and self.lockstep.engaged)

    def setpoint_arrived(self, key: tuple) -> None:
        """A setpoint with these fields (its time_boot_ms stamp, frame, type mask, values) was just accepted on a
        control link.
        Free-running (real time, speedup, lockstep not engaged), the autopilot ticks at its arrival (the next 1 ms
        of the grid) instead of at the next 100 Hz tick, as PX4's and ArduPilot's position controllers run on new
        data: the setpoint acts a link latency after it was sent, as it does in engaged lockstep at the boundary it
        answers (there the tick at the boundary follows the hold). A re-send of the last one (the same stamp and
        values: a client's re-sends between control periods) ticks nothing: the 100 Hz grid carries on. A new
        step with the same values (a new stamp) ticks, as the autopilot's outputs depend on when it runs."""
        if key == self._setpoint_key:
            return
        self._setpoint_key = key
        if self.lockstep_engaged:
            return
        t = self.clock.t_us
        arrival = max(t + STEP_US, -(-self.clock.paced_target_us() // STEP_US) * STEP_US)
        if arrival < self._next_tick_us:
            self._next_tick_us = arrival

    def step_once(self) -> None:
        """Handle the event at the current sim time, then advance physics to the next event."""
        t_next = self.event()
        if not self.lockstep_engaged:
            t_next = self.paced.until(t_next)
        self.advance(t_next)

    def event(self, read: bool = True) -> int:
        """The event at the current sim time: handle what arrived (unless read=False), send the telemetry due, the
        lockstep boundary, the autopilot tick. Returns the sim time (us) of the next event."""
        if read and not self.lockstep_engaged:
            self.poll(0.0)  # (engaged lockstep: messages are handled at the boundaries only)
        self.send_due_streams()
        if self.truth is not None:
            self.truth.offer(self)  # never blocks: due at the wall-time rate, else returns at once
        if self.truth_log is not None:
            self.truth_log.offer(self)  # the true state on the 20 ms grid of vehicle time
        self.hold.at_event()
        t = self.clock.t_us
        if t >= self._next_tick_us:
            self._tick(t)
        return self.next_event_us()

    def advance(self, t_next: int) -> None:
        """Step the physics in one chunk to t_next and move the clock there."""
        self.quad.step((t_next - self.clock.t_us) * 1e-6, self.accel_sp, self.yaw_sp)
        self.clock.advance_to(t_next)
        self.stats.chunks += 1

    def end_us(self) -> int | None:
        """--duration as sim us, or None."""
        return None if self.cfg.duration_s is None else int(round(self.cfg.duration_s * 1e6))

    def run(self) -> int:
        """Print the ready line and fly until stopped (SIGINT/SIGTERM or --duration). Returns the exit code."""
        freeze_heap()  # before the ready line: a stop asked right after it finds the loop running
        print(self.ready_line(), file=self.out, flush=True)
        if self.paced.waits_for_tcp():
            self.paced.wait_for_tcp_client()
        self.clock.rebase()
        wall0, cpu0 = wall_now(), time.process_time()
        end_us = self.end_us()
        try:
            while not self.stop_requested:
                if end_us is not None and self.clock.t_us >= end_us:
                    break
                self.step_once()
        finally:
            self.report(wall_now() - wall0, time.process_time() - cpu0)
            self.close()
        return 0
