"""The vehicle process: a Quadrotor flown by an Autopilot, spoken to over MAVLink links, paced by a Clock.

Loop (sim time in integer microseconds, physics on the 1 ms grid):
  at each event time t (a stream due, the 100 Hz autopilot tick, a lockstep boundary):
    read every socket without blocking and handle the messages (engaged lockstep: only at boundaries, see
      `poll`, so that every message takes effect at a boundary fixed by its send order: reproducible runs),
    send the telemetry due at t (state at t, time_boot_ms = t // 1000),
    at a lockstep boundary send LOCAL_POSITION_NED (once the estimator offers one) and a TIMESYNC request
      (tc1 = 0, ts1 = boundary ns) on every control link and, if engaged, hold the clock until the answer
      arrives (a setpoint stamped >= the boundary or a TIMESYNC reply with ts1 >= it; select() on the sockets)
      or the wall timeout passes, sending both again every 0.1 s of wall time meanwhile (a lossy link; while
      a setpoint stream is live a TIMESYNC reply waits up to 0.5 s for the setpoint it may have overtaken:
      sim.clock.Lockstep),
    run the autopilot tick (mode logic -> acceleration and yaw setpoint),
    wait (select() on the sockets) until the wall clock allows the next event, unless lockstep is engaged
      (a quiet event, the bare autopilot tick, does not wake the process: it runs when the event after it is due
      or a packet arrives after its time; `VehicleWaits._wait`),
    step the physics in one chunk to the next event.
Before the loop the start-up heap is frozen out of the garbage collector's reach (`freeze_heap`). `python -m sim
--fleet N` (sim/fleet.py) runs N of these vehicles in one process and one loop.
Nothing a peer sends can stop the loop: every handler is wrapped, errors are counted (`stats`).

Start-up (sim/startup.py, --startup realistic by default, all in vehicle time): the estimator warms up as the real
autopilot's does (messages withheld until their estimate exists, readiness words in HEARTBEAT / SYS_STATUS /
ESTIMATOR_STATUS / EKF_STATUS_REPORT, arming refused with the autopilot's own result and text), long STATUSTEXTs go
out in chunks (id, chunk_seq), and the ArduPilot flavour holds its clock at t = 0 until its first TCP client.
--startup instant: ready at t = 0, texts cut to 50 characters. --estimate-noise (sim/estimate_noise.py): noise on
the published estimate only.

MAVLink 2, system 1 + instance, component 1. Parts: sim/config.py (SimConfig, timing), sim/streams.py (per-link
stream rates and schedules), sim/telemetry.py (what is sent: one encoder per message, STATUSTEXT chunks),
sim/dispatch.py (what is handled: one handler per message id and per command id), sim/autopilot.py (modes,
arming, setpoints), sim/quadrotor.py (physics), sim/clock.py (pacing, lockstep), sim/vehicle_waits.py (the loop's
waits: lockstep holds, the paced clock, ArduPilot's boot), sim/vehicle_report.py (the counters and exit lines).
Signing (--signing-key, sim/signing.py): every link signs all it sends; only frames signed with the key and a
  fresh timestamp reach the handlers above (unsigned HEARTBEAT and RADIO_STATUS excepted); rejections are
  counted and said in one STATUSTEXT per wall second at most ("Signing: N rejected (unsig U bad B old O)").
At exit (stderr): "sim: stopped at t=... s; loop wall ... s cpu ... s; messages in N out N; lockstep holds N misses
  N; overruns N; handler errors N", with signing "sim: signing rejected ...", then one machine-readable line
  "sim: stats {JSON}": t_s (vehicle time), wall_s, cpu_s, overruns, signing (null when off, else rejected,
  unsigned, bad, old, accepted counts), links (per link name: packets "in" handled, "out" sent) and the counters.
"""

from __future__ import annotations

import inspect
import math
import select
import sys
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from sim import dispatch, telemetry
from sim.autopilot import MAV_SEVERITY_WARNING, Autopilot
from sim.clock import Clock, Lockstep, wall_now
from sim.config import DEFAULT_HOME, STEP_US, TICK_US, SimConfig
from sim.estimate_noise import EstimateNoise
from sim.mavlink_io import TcpServer, UdpLink
from sim.modes import Flavour, Mode
from sim.params_mavlink import ParamTable
from sim.quadrotor import Quadrotor
from sim.startup import Startup
from sim.streams import LinkKind, LinkState, Stream, default_rates
from sim.vehicle_report import SimStats, VehicleReport, freeze_heap, install_signal_handlers
from sim.vehicle_waits import VehicleWaits

if TYPE_CHECKING:
    from sim.mqtt_truth import TruthPublisher
    from sim.signing import SigningGuard
    from sim.truth_log import TruthLog

__all__ = ["DEFAULT_HOME", "LinkState", "SimConfig", "SimStats", "Stream", "Vehicle", "freeze_heap",
           "install_signal_handlers"]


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


def _addr(address: tuple[str, int] | None) -> tuple[str, int]:
    """An address of a resolved SimConfig (SimConfig.resolved() fills every one)."""
    assert address is not None, "SimConfig.resolved() fills every address"
    return address


class Vehicle(VehicleWaits, VehicleReport):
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
        self.autopilot = Autopilot(self.quad, self.params, self.flavour, self.system_id, 1)
        self.autopilot.home_alt_amsl_m = cfg.home[2]
        self.autopilot.home_ned = np.array([cfg.start_ned[0], cfg.start_ned[1], 0.0])
        self.startup = Startup(self.flavour, cfg.startup, cfg.estimator_warmup_s, in_air=cfg.start_ned[2] < -1e-6)
        self.autopilot.startup = self.startup
        self.noise = EstimateNoise(cfg.estimate_noise, cfg.seed)
        self._ap_text_id = 0  # ArduPilot: one id counter for all long (chunked) texts
        if cfg.start_ned[2] < -1e-6:  # starting in the air: armed, holding there
            self.quad.armed = True
            self.autopilot.armed_since_us = 0
            self.autopilot.has_flown = True
            self.autopilot.mode = Mode.HOLD if self.flavour == Flavour.PX4 else Mode.LOITER
            self.autopilot.hold_point = np.array(cfg.start_ned, dtype=float)
        self.clock = Clock(cfg.speedup if not cfg.lockstep else 1.0)
        self.lockstep = Lockstep(period_us=int(round(cfg.lockstep_period_s * 1e6)), timeout_s=cfg.lockstep_timeout_s)
        if cfg.lockstep:
            if self.lockstep.period_us < STEP_US or self.lockstep.period_us % STEP_US:
                raise ValueError("lockstep period must be a positive multiple of 0.001 s")
            if not cfg.lockstep_timeout_s > 0:
                raise ValueError("lockstep timeout must be > 0 s")
        self.stats = SimStats()
        self.links: list[LinkState] = []
        self._all_links: list[LinkState] = []  # every link ever opened (TCP clients leave `links`), for the stats
        self.offboard = self._add_link(
            UdpLink("offboard", _addr(cfg.udp_listen), _addr(cfg.udp_remote), self.system_id), LinkKind.OFFBOARD)
        self.gcs = None
        if cfg.gcs_enabled:
            self.gcs = self._add_link(UdpLink("gcs", _addr(cfg.gcs_listen), _addr(cfg.gcs_remote), self.system_id),
                                      LinkKind.GCS)
        self.tcp_server = TcpServer(_addr(cfg.tcp), self.system_id) if cfg.tcp_enabled else None
        self.signing: SigningGuard | None = None  # signs all sent; drops unsigned/forged/replayed (counted)
        if cfg.signing_key is not None:
            from sim.signing import SigningGuard

            self.signing = SigningGuard(cfg.signing_key)
            for i, ls in enumerate(self.links):
                self.signing.attach(ls.link.mav, link_id=i)
        self.accel_sp: np.ndarray | list[float] = np.array([0.0, 0.0, 9.80665])
        self.yaw_sp = float(self.quad.euler[2])
        self._next_tick_us = 0
        self._last_tick_us: int | None = None
        self._setpoint_key: tuple | None = None  # stamp and fields of the last setpoint accepted on a control link
        self._noise_next_us = 0
        self._streams_due_us: float = 0.0  # the first stream due on any link, as of the last next_event_us
        self._lpn_sent_at: dict[int, int] = {}
        self._stop = False
        self._boundary_done_us = -1
        self._snap_t = -1
        self._peers_noted: set = set()
        self._snap = None
        self.truth: TruthPublisher | None = None  # when --mqtt is given (offer() at every event)
        self.truth_log: TruthLog | None = None  # when --truth-log is given (offer() at every event)

    def _rates(self, kind: str) -> dict[str, float]:
        """Default stream rates (Hz) of a link of this kind ("offboard", "gcs", "tcp") for this flavour."""
        return default_rates(self.flavour, kind, self.startup.realistic, self.cfg.lockstep)

    def _add_link(self, link, kind: LinkKind) -> LinkState:
        ls = LinkState(link, kind, self._rates(kind), self.clock.t_us)
        self.links.append(ls)
        self._all_links.append(ls)
        return ls

    # ---------------------------------------------------------------- lifecycle
    def ready_line(self) -> str:
        c = self.cfg
        parts = [f"sim ready: {self.flavour} instance {c.instance} sysid {self.system_id} compid 1",
                 f"offboard udp listen {_addr(c.udp_listen)[0]}:{self.offboard.link.listen[1]} "
                 f"send {_addr(c.udp_remote)[0]}:{_addr(c.udp_remote)[1]}"]
        if self.gcs:
            parts.append(f"gcs udp listen {_addr(c.gcs_listen)[0]}:{self.gcs.link.listen[1]} "
                         f"send {_addr(c.gcs_remote)[0]}:{_addr(c.gcs_remote)[1]}")
        if self.tcp_server:
            parts.append(f"tcp listen {_addr(c.tcp)[0]}:{self.tcp_server.listen[1]}")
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
        if self._waits_for_tcp():
            parts.append("clock starts when the first tcp client connects")
        if self.noise.enabled:
            parts.append(f"estimate noise {self.noise.preset}")
        if self.signing is not None:
            parts.append("signing on")
        return ", ".join(parts)

    def request_stop(self, *_args) -> None:
        self._stop = True

    def close(self) -> None:
        for ls in self.links:
            try:
                ls.link.close()
            except Exception:
                pass
        if self.tcp_server:
            self.tcp_server.close()
        if self.truth is not None:
            self.truth.close()
            print(self.truth.summary(), file=sys.stderr, flush=True)
        if self.truth_log is not None:
            self.truth_log.close()

    # ---------------------------------------------------------------- I/O helpers
    def _fds(self) -> list:
        fds = [ls.link for ls in self.links if not ls.link.closed]
        if self.tcp_server:
            fds.append(self.tcp_server)
        return fds

    def poll(self, timeout_s: float = 0.0, until_answer: bool = False) -> int:
        """Wait up to timeout_s for traffic on any socket, read it all, then handle the queued messages in order.

        until_answer (lockstep hold): on the control links, stop right after the setpoint that releases the
        clock; what came after it waits in the queue for the next boundary. With no socket reads between
        boundaries while lockstep is engaged, every message then takes effect at a boundary fixed by the
        order the client sent it in: the run is reproducible, commands included."""
        self._read(0.0 if any(ls.pending for ls in self.links) else timeout_s)
        n = 0
        for ls in list(self.links):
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
                    self._error(f"{m.get_type()}: {type(exc).__name__}: {exc}")
                if until_answer and control and not self.lockstep.holding:
                    break
        self.links = [ls for ls in self.links if not (ls.kind == LinkKind.TCP and ls.link.closed and not ls.pending)]
        if self.signing is not None and self.signing.rejected:
            self._report_signing()
        return n

    def _report_signing(self) -> None:
        """Rejected (unsigned, forged, replayed) frames: one STATUSTEXT with the running count, <= 1 per wall s."""
        if self.signing is None:
            return
        text = self.signing.report_due(wall_now())
        if text:
            self.autopilot.say(MAV_SEVERITY_WARNING, text)
            self.flush_events()

    def _read(self, timeout_s: float) -> None:
        """select() up to timeout_s, then read every readable socket into its link's queue."""
        fds = self._fds()
        try:  # (timeout 0: one select() for all sockets, rather than a read that fails on each idle one)
            readable, _, _ = select.select(fds, [], [], max(timeout_s, 0.0))
        except InterruptedError:
            return
        except ValueError:
            readable = fds
        if not readable:
            return
        if self.tcp_server and self.tcp_server in readable:
            for tl in self.tcp_server.accept():
                if self.signing is not None:
                    self.signing.attach(tl.mav, link_id=len(self.links))
                self._add_link(tl, LinkKind.TCP)
        for ls in self.links:
            if ls.link not in readable or ls.link.closed:
                continue
            try:
                n_peers = len(getattr(ls.link, "peers", ()))
                ls.pending.extend(ls.link.receive())
            except Exception as exc:  # socket trouble must not end the vehicle
                self._error(f"receive on {ls.link.name}: {exc}")
                continue
            if len(getattr(ls.link, "peers", ())) > n_peers:
                self._note_new_peers(ls.link)

    def _note_new_peers(self, link) -> None:
        """PX4 SITL behaviour: replies go to the configured remote, not to the sender; say so once per peer."""
        for peer in sorted(link.peers - self._peers_noted):
            self._peers_noted.add(peer)
            if tuple(peer) != tuple(link.remote) and not self.cfg.quiet:
                print(f"sim: {link.name} link: traffic from {peer[0]}:{peer[1]}; replies go to the configured remote "
                      f"{link.remote[0]}:{link.remote[1]} (as PX4 SITL), not to the sender", file=sys.stderr)

    def _error(self, text: str) -> None:
        self.stats.handler_errors += 1
        self.stats.last_error = text
        if not self.cfg.quiet:
            print(f"sim: handler error: {text}", file=sys.stderr)

    def send(self, ls: LinkState, msg) -> None:
        ls.link.send(msg)
        ls.packets_out += 1
        self.stats.messages_out += 1

    def send_all(self, make) -> None:
        for ls in self.links:
            self.send(ls, make(ls.link.mav))

    def flush_events(self) -> None:
        """Send the autopilot's queued STATUSTEXTs on every link (sim/telemetry.py `send_texts`)."""
        if self.autopilot.events:
            telemetry.send_texts(self)

    # ---------------------------------------------------------------- messages (sim/dispatch.py)
    def handle(self, m, ls: LinkState) -> None:
        dispatch.handle(self, m, ls)

    # ---------------------------------------------------------------- telemetry (sim/telemetry.py)
    def _state(self):
        """The vehicle state at the current sim time as Python floats (read once per event time)."""
        t = self.clock.t_us
        if self._snap_t != t:
            self._snap = self.quad.telemetry_state()
            self._snap_t = t
        return self._snap

    def encode(self, name: str, mav):
        """The message `name` now, with the link codec `mav` (sim/telemetry.py)."""
        return telemetry.encode(self, name, mav)

    def send_due_streams(self) -> None:
        """Send every stream due now on every link. A message due on several links at once is built once (its
        fields depend on the vehicle and the time only; each link frames it with its own sequence number)."""
        t = self.clock.t_us
        made: dict[str, Any] = {}  # name -> the message built at t, or None when withheld
        for ls in self.links:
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
                        self._lpn_sent_at[id(ls)] = t
                    try:
                        if msg is _BUILD:
                            msg = made[name] = telemetry.encode(self, name, ls.link.mav)
                        self.send(ls, msg)
                    except Exception as exc:
                        self._error(f"stream {name}: {type(exc).__name__}: {exc}")
                while s.next_us <= t:
                    s.advance()

    def _control_links(self) -> list[LinkState]:
        """The links a controller flies through: the offboard UDP link and every TCP client (not the GCS link)."""
        return [ls for ls in self.links if ls.control]

    # ---------------------------------------------------------------- main loop
    def next_event_us(self) -> int:
        t = self.clock.t_us
        self._streams_due_us = due = min(ls.next_due() for ls in self.links)  # (for quiet_until)
        nxt = min(self._next_tick_us, due)
        if self.cfg.lockstep:
            nxt = min(nxt, self.lockstep.next_boundary_us(t))
        if self.cfg.duration_s is not None:
            nxt = min(nxt, int(round(self.cfg.duration_s * 1e6)))
        return max(int(nxt), t + STEP_US) if nxt <= t else int(nxt)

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
                    self.send_all(lambda mav, n=name: self.encode(n, mav))
        try:
            a, yaw = self.autopilot.update(t, elapsed_us * 1e-6)
            a = [float(x) for x in a]
            if not (all(math.isfinite(x) for x in a) and math.isfinite(yaw)):
                raise ValueError(f"non-finite autopilot output {a}, {yaw}")
            self.accel_sp, self.yaw_sp = a, float(yaw)
        except Exception as exc:
            self._error(f"autopilot update: {type(exc).__name__}: {exc}")
        self.flush_events()

    def now_us(self) -> int:
        """The vehicle's clock when a message is handled (us): the sim time in engaged lockstep; free-running, the
        time the wall clock has reached (messages are handled while the loop waits for its next event, and a
        real autopilot reads its clock, not the time of its last event), never behind the sim time."""
        if self.cfg.lockstep and self.lockstep.engaged:
            return self.clock.t_us
        return max(self.clock.t_us, self.clock.paced_target_us())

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
        if self.cfg.lockstep and self.lockstep.engaged:
            return
        t = self.clock.t_us
        arrival = max(t + STEP_US, -(-self.clock.paced_target_us() // STEP_US) * STEP_US)
        if arrival < self._next_tick_us:
            self._next_tick_us = arrival

    def step_once(self) -> None:
        """Handle the event at the current sim time, then advance physics to the next event."""
        t_next = self.event()
        if not (self.cfg.lockstep and self.lockstep.engaged):
            t_next = self._wait(t_next)
        self.advance(t_next)

    def event(self, read: bool = True) -> int:
        """The event at the current sim time: handle what arrived (unless read=False), send the telemetry due, the
        lockstep boundary, the autopilot tick. Returns the sim time (us) of the next event."""
        if read and not (self.cfg.lockstep and self.lockstep.engaged):
            self.poll(0.0)  # (engaged lockstep: messages are handled at the boundaries only)
        self.send_due_streams()
        if self.truth is not None:
            self.truth.offer(self)  # never blocks: due at the wall-time rate, else returns at once
        if self.truth_log is not None:
            self.truth_log.offer(self)  # the true state on the 20 ms grid of vehicle time
        self._lockstep_boundary()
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
        if self._waits_for_tcp():
            self._wait_for_tcp_client()
        self.clock.rebase()
        wall0, cpu0 = wall_now(), time.process_time()
        end_us = self.end_us()
        try:
            while not self._stop:
                if end_us is not None and self.clock.t_us >= end_us:
                    break
                self.step_once()
        finally:
            self.report(wall_now() - wall0, time.process_time() - cpu0)
            self.close()
        return 0

