"""The offboard agent: flies a tube MPC over a MAVLink `Link`, one asyncio task per concern.

Tasks (all explicit, all cancelled cleanly on exit):
  reader      takes the link's messages; keeps only the newest LOCAL_POSITION_NED by the vehicle's
              time_boot_ms (duplicates and older ones are dropped) and wakes the control task when vehicle
              time crosses the next dt boundary; answers every TIMESYNC request (see below)
  control     answers every boundary state: nothing at all while the sequence wants silence (ArduPilot until
              its take-off has reached the height), a position setpoint for the autopilot's own position
              control (hold, and the speed-limited transit toward the start point), a TubeMPC /
              ModifiedTubeMPC acceleration in the tube phase; every acceleration sent is finite and inside U
  streamer    sends each new setpoint at once, stamped with the answered state's time_boot_ms, and re-sends
              the last one at `setpoint_rate_hz` (>= 10 Hz) in between
  supervisor  stale state (no fresh estimate within `stale_timeout_s` wall seconds), tlog flushing, status
  mission     the flight: the autopilot's own sequence (offboard.autopilots: readiness, arming retried while
              refused, take-off, OFFBOARD / GUIDED, landing), the transit, the tube phase over the references

Start of the tube phase: the MPC takes over as soon as the measured state lies in the controller's feasible
set around the first reference (X̄_N for TubeMPC, X_N for ModifiedTubeMPC). Until then the autopilot's own
position control holds the vehicle, or carries it along a carrot that moves toward the start point x0 (and
on to the reference) at no more than `transit_speed_mps`; a noisy estimate never blocks the start.

TIMESYNC: every request (tc1 = 0) is answered with tc1 = our monotonic clock (ns), ts1 echoed. When a
boundary state is waiting for the control task, the reply goes out right after that state's setpoint was
published (or deliberately not published): a lockstep vehicle, which takes either as the boundary's answer,
then runs reproducibly; otherwise (no state stream yet) at once.

Safety: a stale state stops the MPC, commands zero acceleration, then Hold; an infeasible QP uses the
controller's safe fallback and says so; a vehicle that leaves OFFBOARD (GUIDED on ArduPilot) is not fought:
the agent stops commanding and reports. Ctrl-C (``interrupt()``) commands zero acceleration and Hold (PX4) /
Brake (ArduPilot).

Timing: each MPC step gets the state's vehicle time (t_s = time_boot_ms / 1000) and its age (age_s: the
vehicle's clock now minus t_s, plus the uplink latency RTT / 2, both from the link's TIMESYNC round trips;
0 while unknown, e.g. without `timesync_probe_hz`) for the controller's delay compensation.

Honest reporting (FlightReport.tube_figures, outcome_line): per MPC step of the tube window the in-tube flag,
the Z gauge of x - x̄_0 and whether the controller's one-step residual lay in W; a control period whose
boundary state never came is a stale period; a flight with any step outside Z or residual outside W ends
"completed, tube NOT held on N steps (...)".

Frames: the controller's state is the paper's (p_x, v_x, p_y, v_y, p_z, v_z), z up, relative to the
current reference; the wire is local NED (offboard.frames).
"""

from __future__ import annotations

import array
import asyncio
import collections
import contextlib
import math
import time
from dataclasses import dataclass, field

import numpy as np

from offboard.errors import ConfigError
from offboard.frames import ReferenceFrame, body_frd_to_ned, paper_accel_to_ned, paper_state_relative
from offboard.autopilots.base import Deadline, NotReady, sequence_for
from offboard.link import Link, LinkError
from pymavlink.dialects.v20 import ardupilotmega as mavlink

COMMANDING_PHASES = ("offboard", "transit", "tube", "tube_done")


class FlightRefused(ConfigError):
    """The flight cannot start safely (e.g. x0 outside X_N); raised before arming."""


@dataclass
class AgentConfig:
    """How the agent flies (the scenario says what to regulate; this says how to get there)."""

    controller: str = "tube"                 # "tube" (TubeMPC) | "modified" (ModifiedTubeMPC)
    references: list | None = None           # paper positions (x, y, z) about the scenario origin; None: scenario's
    hold_s: float = 10.0                     # vehicle seconds of tube MPC per reference
    reference_ned: tuple | None = None       # absolute NED of the scenario origin; None: see default_reference_ned
    altitude_m: float = 2.0                  # default origin: this high above the local NED origin
    setpoint_rate_hz: float = 20.0           # re-send rate of the last setpoint (>= 10 Hz)
    stale_timeout_s: float = 1.0             # wall seconds without a fresh state -> zero accel, then Hold
    state_rate_hz: float = 50.0              # state stream rate requested
    state_source: str = "local_position_ned"  # or "odometry" (ODOMETRY, pose in LOCAL_NED, time_usec clock)
    pre_offboard_stream_s: float = 1.0       # vehicle seconds of the hold stream before switching to OFFBOARD
    ready_timeout_s: float = 120.0           # heartbeat, valid estimate, arming accepted: within this (s)
    transit_speed_mps: float = 1.0           # the transit carrot's speed (the autopilot's position control)
    max_transit_m: float = 20.0              # refuse before arming when the start point is farther away
    transit_timeout_s: float = 30.0          # vehicle seconds beyond the carrot's travel time
    takeoff_timeout_s: float = 40.0
    land_timeout_s: float = 60.0
    land: bool = True
    heartbeat_timeout_s: float | None = None  # None: ready_timeout_s
    quiet_streams: bool = True               # ask the vehicle to stop high-rate streams the agent does not read
    status: object = None                    # callable(str) for the live one-line status, or None
    log: object = None                       # callable(str) for events, or None (print to stderr)
    commands_at_boundaries: bool = True     # send COMMAND_LONGs just before a boundary answer (<= 0.2 s late)
    telemetry: object = None                 # callable(dict) after each MPC step (e.g. MQTT), never blocking
    timesync_probe_hz: float = 0.0           # our own TIMESYNC requests (latency, clock map, state age); 0: none
    max_age_s: float = 0.5                   # a state age estimated beyond this is not trusted (0 is given)

    def __post_init__(self):
        if self.controller not in ("tube", "modified"):
            raise ValueError(f"controller must be 'tube' or 'modified' (got {self.controller!r})")
        if not self.setpoint_rate_hz >= 10.0:
            raise ValueError("setpoint_rate_hz must be >= 10 (PX4 needs a steady setpoint stream)")
        if self.state_source not in ("local_position_ned", "odometry"):
            raise ValueError("state_source must be 'local_position_ned' or 'odometry'")
        if not self.hold_s > 0:
            raise ValueError("hold_s must be > 0 vehicle seconds")
        if not (math.isfinite(self.ready_timeout_s) and self.ready_timeout_s > 0):
            raise ValueError("ready_timeout_s must be > 0 seconds")
        if not (math.isfinite(self.transit_speed_mps) and 0 < self.transit_speed_mps <= 5.0):
            raise ValueError("transit_speed_mps must be in (0, 5] m/s")
        if not (math.isfinite(self.max_transit_m) and self.max_transit_m > 0):
            raise ValueError("max_transit_m must be > 0 m")


def default_reference_ned(x0, altitude_m: float) -> tuple[float, float, float]:
    """The scenario origin in absolute NED when none is given: chosen so that x0's position lies straight
    above the local NED origin (the usual take-off point), with the origin ``altitude_m`` above it."""
    x0 = np.asarray(x0, dtype=float)
    return (float(-x0[0]), float(-x0[2]), float(-altitude_m))


@dataclass
class State:
    """The newest vehicle state: LOCAL_POSITION_NED (NED, m, m/s) and its time_boot_ms."""

    time_boot_ms: int = -1
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wall_s: float = 0.0
    rx_ns: int = 0


class Record:
    """Rows of ``width`` numbers kept in one flat array('d'): 8 bytes a number, where a list of tuples of
    floats costs about 40 (the flight record of a 1 h flight at 50 Hz is ~10 MiB instead of ~110 MiB).
    ``text_first``: the first column holds short strings (e.g. a phase name), stored as codes.
    Reads like a list of tuples: len, bool, [i] (negative too), iteration."""

    __slots__ = ("width", "_a", "_codes", "_names")

    def __init__(self, width: int, text_first: bool = False):
        self.width = int(width)
        self._a = array.array("d")
        self._codes: dict | None = {} if text_first else None
        self._names: list = []

    def append(self, row) -> None:
        if len(row) != self.width:
            raise ValueError(f"a row of this record has {self.width} values, not {len(row)}")
        if self._codes is not None:
            code = self._codes.get(row[0])
            if code is None:
                code = self._codes[row[0]] = len(self._names)
                self._names.append(row[0])
            self._a.append(code)
            self._a.extend(row[1:])
        else:
            self._a.extend(row)

    def __len__(self) -> int:
        return len(self._a) // self.width

    def __bool__(self) -> bool:
        return len(self._a) > 0

    def _row(self, i: int) -> tuple:
        w = self.width
        vals = self._a[i * w:(i + 1) * w]
        first = self._names[int(vals[0])] if self._codes is not None else _num(vals[0])
        return (first, *(_num(v) for v in vals[1:]))

    def __getitem__(self, i: int) -> tuple:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError("record index out of range")
        return self._row(i)

    def __iter__(self):
        for i in range(len(self)):
            yield self._row(i)


def _num(v: float):
    """An integer-valued float back as int (time_boot_ms, type_mask, ns), else the float."""
    return int(v) if v.is_integer() and abs(v) < 2 ** 53 else v


@dataclass
class FlightReport:
    """What happened: the outcome, the tube window in vehicle time, and the vehicle's own telemetry."""

    outcome: str = "error"        # completed | stale_state | left_offboard | interrupted | refused | error
    message: str = ""
    autopilot: str = ""
    controller: str = ""
    tube_start_ms: int | None = None
    tube_end_ms: int | None = None
    steps: int = 0
    statuses: collections.Counter = field(default_factory=collections.Counter)
    solve_times_s: array.array = field(default_factory=lambda: array.array("d"))
    in_tube: array.array = field(default_factory=lambda: array.array("b"))
    z_gauge: array.array = field(default_factory=lambda: array.array("d"))       # per MPC step; nan: unknown
    residual_in_W: array.array = field(default_factory=lambda: array.array("b"))  # 1 in W, 0 outside, -1 none
    ages_s: array.array = field(default_factory=lambda: array.array("d"))        # age_s given to the controller
    z_gauge_source: str = ""           # "controller" (StepResult.z_gauge) | "agent" (from the design's Z) | ""
    stale_periods: int = 0             # control periods of the tube window with no fresh state at their boundary
    link: dict = field(default_factory=dict)   # Link.stats.as_dict() at the end of the flight
    lpn: Record = field(default_factory=lambda: Record(7))          # (time_boot_ms, n, e, d, vn, ve, vd) accepted states
    targets: Record = field(default_factory=lambda: Record(5))      # (time_boot_ms, afx, afy, afz, type_mask) vehicle echo
    sent: Record = field(default_factory=lambda: Record(4))         # (time_boot_ms, a_n, a_e, a_d) each new setpoint
    events: list = field(default_factory=list)       # (wall_s, text)
    counters: dict = field(default_factory=dict)
    reference_ned: tuple | None = None
    references_ned: list = field(default_factory=list)
    latency_ns: Record = field(default_factory=lambda: Record(2, text_first=True))   # (phase, ns) boundary-state arrival -> its setpoint sent
    wall_s: float = 0.0
    tube_wall_s: float | None = None  # wall seconds from the first to the last MPC step of the window
    first_answer: tuple | None = None  # (time_boot_ms, monotonic s) of the first state answered
    last_state: tuple | None = None    # (time_boot_ms, monotonic s) of the last state received
    first_boot_ms: int | None = None
    last_boot_ms: int | None = None
    ready_wall_s: float | None = None  # wall seconds from the agent's start to arming accepted (or pick-up)
    ready_boot_ms: int | None = None   # the vehicle's time then
    arming_tries: int = 0
    refusals: dict = field(default_factory=dict)   # the autopilot's own reasons ("arming: text") -> count
    airborne_start: bool = False       # picked up in the air (no arming, no take-off)

    def tube_figures(self) -> dict:
        """The tube guarantee over the MPC steps of the tube window: in-tube fraction, worst Z gauge, the
        one-step residuals outside W, stale periods, the state ages compensated."""
        n = len(self.in_tube)
        outside_z = sum(1 for v in self.in_tube if not v)
        res = [v for v in self.residual_in_W if v >= 0]
        outside_w = sum(1 for v in res if v == 0)
        broken = sum(1 for k in range(n) if not self.in_tube[k]
                     or (k < len(self.residual_in_W) and self.residual_in_W[k] == 0))
        g = [v for v in self.z_gauge if math.isfinite(v)]
        ages = sorted(self.ages_s)
        return {
            "steps": n,
            "in_tube_fraction": (n - outside_z) / n if n else None,
            "outside_tube": outside_z,
            "max_z_gauge": (max(g) if g else None), "z_gauge_source": self.z_gauge_source or None,
            "z_gauge_nonfinite": sum(1 for v in self.z_gauge if math.isinf(v)),
            "residual_steps": len(res), "residual_outside_W": outside_w,
            "residual_outside_W_fraction": outside_w / len(res) if res else None,
            "tube_not_held_steps": broken, "tube_held": broken == 0,
            "stale_periods": self.stale_periods,
            "age_s": {"p50": ages[len(ages) // 2] if ages else None, "max": ages[-1] if ages else None},
        }

    def outcome_line(self, figures: dict | None = None) -> str:
        """The outcome, honestly: e.g. "completed", or "completed, tube NOT held on 3 steps (x - x̄ outside Z
        on 3, residual outside W on 5)"."""
        return outcome_line(self.outcome, figures if figures is not None else self.tube_figures())


def outcome_line(outcome: str, f: dict) -> str:
    """``outcome`` plus, when some MPC step broke the tube guarantee, on how many and why (``f``:
    FlightReport.tube_figures())."""
    n = f.get("tube_not_held_steps") or 0
    if not n:
        return outcome
    why = [f"x - x̄ outside Z on {f.get('outside_tube', 0)}"]
    if f.get("residual_steps"):
        why.append(f"residual outside W on {f.get('residual_outside_W', 0)}")
    return f"{outcome}, tube NOT held on {n} step{'s' if n != 1 else ''} ({', '.join(why)})"


class SetpointStreamer:
    """Sends each new setpoint at once; re-sends the last one at ``rate_hz`` (wall) until stopped or silenced.
    A setpoint is an acceleration (``publish``) or a position for the autopilot's own control
    (``publish_position``); ``silence`` sends nothing more until the next one."""

    def __init__(self, link: Link, rate_hz: float):
        self.link = link
        self.period = 1.0 / rate_hz
        self.time_boot_ms = None
        self.accel_ned = (0.0, 0.0, 0.0)
        self.position_ned = None  # set: the last setpoint was a position
        self.enabled = True
        self._last = 0.0
        self.resent = 0
        self.positions_sent = 0

    def publish(self, time_boot_ms: int, accel_ned) -> None:
        if not self.enabled:
            return
        self.time_boot_ms = time_boot_ms
        self.accel_ned = accel_ned
        self.position_ned = None
        self.link.send_accel_setpoint(time_boot_ms, accel_ned)
        self._last = time.monotonic()

    def publish_position(self, time_boot_ms: int, pos_ned) -> None:
        if not self.enabled:
            return
        self.time_boot_ms = time_boot_ms
        self.position_ned = tuple(float(p) for p in pos_ned)
        self.link.send_position_setpoint(time_boot_ms, self.position_ned)
        self.positions_sent += 1
        self._last = time.monotonic()

    def silence(self) -> None:
        self.time_boot_ms = None

    def stop(self) -> None:
        self.enabled = False

    async def run(self) -> None:
        while True:
            await asyncio.sleep(max(0.001, self._last + self.period - time.monotonic()))
            if self.enabled and self.time_boot_ms is not None and time.monotonic() - self._last >= self.period * 0.99:
                if self.position_ned is not None:
                    self.link.send_position_setpoint(self.time_boot_ms, self.position_ned)
                else:
                    self.link.send_accel_setpoint(self.time_boot_ms, self.accel_ned)
                self._last = time.monotonic()
                self.resent += 1


class Agent:
    """Flies one tube MPC flight over ``link`` (opened by the caller) with ``design`` (a TubeDesign)."""

    def __init__(self, link: Link, design, config: AgentConfig | None = None, steplog=None):
        self.link = link
        self.design = design
        self.design0 = design  # the design for the first reference (set by preflight_check)
        self.cfg = config or AgentConfig()
        self.steplog = steplog
        sc = design.scenario
        self.dt_ms = int(round(sc.dt * 1000))
        self.x0 = np.asarray(sc.x0, dtype=float)
        refs = self.cfg.references if self.cfg.references else [np.asarray(sc.reference, dtype=float)]
        self.references = [np.asarray(r, dtype=float).reshape(3) for r in refs]
        ref_ned = self.cfg.reference_ned or default_reference_ned(self.x0, self.cfg.altitude_m)
        self.frame = ReferenceFrame(tuple(float(v) for v in ref_ned))
        self.u_lo = np.asarray(sc.u_lower, dtype=float)
        self.u_hi = np.asarray(sc.u_upper, dtype=float)
        self.report = FlightReport(controller=self.cfg.controller, reference_ned=self.frame.reference_ned)
        self.report.references_ned = [tuple(self.frame.paper_position_to_ned(r)) for r in self.references]
        self.phase = "connect"
        self.state = State()
        self.ctrl = None
        self._prebuilt = None
        self.streamer = SetpointStreamer(link, self.cfg.setpoint_rate_hz)
        self._boundary = asyncio.Event()
        self._next_boundary_ms = 0
        self._waiters: list = []
        self._abort_reason = None
        self._abort_event = asyncio.Event()
        self._tube_done = None
        self._ref_index = 0
        self._ref_end_ms = 0
        self._hold_ms = int(round(self.cfg.hold_s * 1000))
        self._offboard_seen = False
        self._releasing = False  # True once we hand the vehicle to its own LAND mode
        self._pending_reference = None
        self._land_requested = False
        self._odometry = self.cfg.state_source == "odometry"
        self._odometry_seen = False
        self._first_answer_ms = None
        self._last_hb_vehicle_ms = 0
        self._last_status = ""
        self._last_step = None
        self._fallback_said = False
        self._home_amsl_m = None
        self._ground_d = None
        self._x0_ned = self.frame.paper_position_to_ned(self.x0[0::2])
        self._t0 = time.monotonic()
        self.stale_drops = 0
        self.sequence = None           # the autopilot's sequence (offboard.autopilots), once the heartbeat is in
        self.awaiting = ""             # what the live status says is awaited
        self.sp_mode = "silent"        # "silent" | "hold" | "carrot": what the control task answers outside the tube
        self.sp_pos = None             # NED hold point (None: the next state's position)
        self._carrot = None            # NED carrot point of the transit
        self._carrot_path: list = []   # NED points still ahead of the carrot
        self._carrot_tb = None
        self._timesync_pending: list = []
        self._msg_waiters: list = []
        self._texts_logged = 0
        self._awaiting_stage = ""
        self._first_state_ms = None
        self._last_text_logged = None
        self._hb_vehicle_ms = -10**9
        self._prev_step_ms = None      # the previous MPC step of the tube window (stale periods)
        self._step_kw = None           # (controller, True if its step takes t_s / age_s)
        self._gauge_failed = False
        if self.cfg.timesync_probe_hz and self.cfg.timesync_probe_hz > 0:
            link.timesync_probe_hz = float(self.cfg.timesync_probe_hz)

    # ------------------------------------------------------------------ checks
    def preflight_check(self) -> None:
        """Refuse (FlightRefused) before anything is armed when the flight cannot start safely: every
        reference admissible (inside X shrunk by the tube), x0 inside X_N for the first reference."""
        d = self.design
        for r in self.references:
            try:
                d.check_reference(r)
            except ValueError as exc:
                raise FlightRefused(str(exc)) from None
        r0 = self.references[0]
        if not np.allclose(r0, getattr(d, "reference", r0)) and hasattr(d, "with_reference"):
            self.design0 = d.with_reference(r0)
        else:
            self.design0 = d
        x0_rel = paper_state_relative(self.x0, r0)
        if not self.design0.contains_initial_state(x0_rel):
            raise FlightRefused(
                f"x0 = {tuple(round(float(v), 3) for v in self.x0)} (paper axes; relative to the reference "
                f"{tuple(float(v) for v in r0)}: {tuple(round(float(v), 3) for v in x0_rel)}) is outside X_N, "
                "the set the tube MPC can start from: refusing before arming; choose an x0 inside X_N "
                "(see `offboard design`)")

    # ------------------------------------------------------------------ events
    def _event(self, text: str) -> None:
        self.report.events.append((time.monotonic() - self._t0, text))
        if self.cfg.log is not None:
            self.cfg.log(text)

    def abort(self, reason: str, message: str) -> None:
        """End the flight for ``reason`` (stale_state, left_offboard, interrupted, error); idempotent."""
        if self._abort_reason is None:
            self._abort_reason = reason
            if reason == "left_offboard":
                self.streamer.stop()  # not one more setpoint: the pilot/failsafe has the vehicle
            self.report.message = message
            if reason in ("refused", "not_ready"):  # the caller says it, once (one line, nothing was flown)
                self.report.events.append((time.monotonic() - self._t0, message))
            else:
                self._event(message)
            self._abort_event.set()

    def interrupt(self) -> None:
        """Ctrl-C: stop the MPC, zero acceleration, Hold/Brake, exit with a clear message."""
        self.abort("interrupted", "interrupted by the operator: stopping the MPC and commanding "
                   + ("BRAKE" if self.link.vehicle.autopilot == "ardupilot" else "HOLD"))

    # ---------------------------------------------------- runtime commands (e.g. from MQTT)
    def refuse_reason(self, kind: str, reference=None) -> str | None:
        """Why a runtime command cannot be applied now (None: it can)."""
        if kind in ("reference", "land") and self.phase != "tube":
            return f"only in the tube phase (now {self.phase})"
        if kind == "reference":
            try:
                self.design.check_reference(np.asarray(reference, dtype=float))
            except ValueError as exc:
                return str(exc)
        if kind == "hold" and self.phase in ("connect", "startup", "landed", "stopped"):
            return f"nothing to hold (phase {self.phase})"
        return None

    def request_reference(self, r) -> None:
        """Regulate to r (paper axes about the scenario origin) from the next boundary on, for hold_s."""
        self._pending_reference = np.asarray(r, dtype=float).reshape(3)

    def request_land(self) -> None:
        """End the tube phase at the next boundary, then land."""
        self._land_requested = True

    def request_hold(self) -> None:
        """Stop the MPC, zero acceleration, Hold/Brake (like Ctrl-C, but the agent reports "hold")."""
        self.abort("hold", "Hold requested: stopping the MPC and commanding "
                   + ("BRAKE" if self.link.vehicle.autopilot == "ardupilot" else "HOLD"))

    # ------------------------------------------------- the context the autopilot sequences use
    @property
    def home_amsl_m(self):
        return self._home_amsl_m

    @property
    def ground_d(self):
        return self._ground_d

    def has_state(self) -> bool:
        return self.state.time_boot_ms >= 0

    def state_age_s(self) -> float:
        if self._first_state_ms is None or self.state.time_boot_ms < 0:
            return 0.0
        return max(0.0, (self.state.time_boot_ms - self._first_state_ms) / 1000.0)

    def event(self, text: str) -> None:
        self._event(text)

    def set_awaiting(self, text: str) -> None:
        """What the live status line says is awaited; each new kind of wait is also logged once."""
        self.awaiting = text
        stage = text.split(":", 1)[0]
        if text.startswith("awaiting") and stage != self._awaiting_stage:
            self._event(text)
        self._awaiting_stage = stage if text else ""

    def note_refusal(self, what: str, reason: str) -> None:
        key = f"{what}: {reason}"
        self.report.refusals[key] = self.report.refusals.get(key, 0) + 1
        if self.report.refusals[key] == 1:
            self._event(f"{what} refused by the autopilot: {reason} (trying again)")

    def stream_silent(self) -> None:
        """No setpoint at all from the next boundary on (the streamer stops re-sending too)."""
        self.sp_mode = "silent"
        self.streamer.silence()

    def stream_hold(self, pos_ned=None) -> None:
        """A position setpoint: ``pos_ned``, or where the vehicle is at the next boundary."""
        self.sp_pos = None if pos_ned is None else np.asarray(pos_ned, dtype=float).reshape(3)
        self.sp_mode = "hold"

    async def wait_until(self, pred, vehicle_s: float, wall_s: float | None = None) -> bool:
        """Until pred() holds, checked on every message from the vehicle; False after ``vehicle_s`` of vehicle
        time or ``wall_s`` (default: vehicle_s) of wall time, whichever comes first."""
        if pred():
            return True
        fut = asyncio.get_running_loop().create_future()
        v0 = self.link.vehicle.vehicle_ms
        entry = [pred, v0 + int(vehicle_s * 1000) if v0 >= 0 else None, fut, int(vehicle_s * 1000)]
        self._msg_waiters.append(entry)
        try:
            async with asyncio.timeout(max(0.0, wall_s if wall_s is not None else vehicle_s)):
                ok = await fut
        except TimeoutError:
            ok = bool(pred())
        finally:
            if entry in self._msg_waiters:
                self._msg_waiters.remove(entry)
        if self._abort_reason is not None:
            raise asyncio.CancelledError()
        return ok

    async def vehicle_sleep(self, seconds: float) -> None:
        """``seconds`` of vehicle time (or of wall time, if that passes first: a silent or slow vehicle)."""
        await self.wait_until(lambda: False, seconds, seconds)

    def _check_msg_waiters(self) -> None:
        vms = self.link.vehicle.vehicle_ms
        keep = []
        for entry in self._msg_waiters:
            pred, deadline_ms, fut, span_ms = entry
            if fut.done():
                continue
            if deadline_ms is None and vms >= 0:  # the vehicle's clock became known only now
                deadline_ms = entry[1] = vms + span_ms
            if pred():
                fut.set_result(True)
            elif deadline_ms is not None and vms >= deadline_ms:
                fut.set_result(False)
            else:
                keep.append(entry)
        self._msg_waiters[:] = keep

    def _log_new_texts(self) -> None:
        v = self.link.vehicle
        new = v.text_count - self._texts_logged
        if new > 0:
            for _, txt in list(v.texts)[-min(new, len(v.texts)):]:
                if txt.text != self._last_text_logged:  # a refusal repeated at every retry is said once
                    self._event(f"vehicle: {txt.text}")
                    self._last_text_logged = txt.text
            self._texts_logged = v.text_count

    def _on_timesync_request(self, ts1: int) -> None:
        """Answer now, or (a boundary state is waiting for the control task) right after its setpoint."""
        if self._boundary.is_set():
            self._timesync_pending.append(ts1)
            return
        if self.link.has_deferred():
            self.link.flush_deferred()  # this reply is the boundary's answer: commands go first
        self.link.send_timesync_reply(ts1)
        vms = self.link.vehicle.vehicle_ms
        if vms - self._hb_vehicle_ms >= 1000:  # our heartbeat also at 1 Hz of vehicle time
            self._hb_vehicle_ms = vms
            self.link.send_heartbeat()

    def _flush_timesync(self) -> None:
        pending, self._timesync_pending = self._timesync_pending, []
        for ts1 in pending:
            self.link.send_timesync_reply(ts1)

    # ------------------------------------------------------------------ reader
    async def _reader(self) -> None:
        link = self.link
        while True:
            m = await link.recv()
            while m is not None:
                try:
                    self._dispatch(m)
                    if self._msg_waiters:
                        self._check_msg_waiters()
                except Exception as exc:  # noqa: BLE001 - bad traffic is dropped and counted, never a crash
                    n = self.report.counters.get("dispatch_errors", 0)
                    self.report.counters["dispatch_errors"] = n + 1
                    if n == 0:
                        self._event(f"dropped a {m._type} the agent could not use: {exc!r}")
                m = link.recv_nowait()
            if link.closed_by_peer:
                self.abort("stale_state", "the vehicle closed the connection")
                return

    def _dispatch(self, m) -> None:
        t = m._type
        if t == "LOCAL_POSITION_NED":
            tb = m.time_boot_ms
            if self._odometry_seen:  # telemetry only (for the violation count); the state comes from ODOMETRY
                if not self.report.lpn or tb > self.report.lpn[-1][0]:
                    self.report.lpn.append((tb, m.x, m.y, m.z, m.vx, m.vy, m.vz))
                return
            if self._on_state(tb, np.array((m.x, m.y, m.z)), np.array((m.vx, m.vy, m.vz)), m._rx_ns):
                self.report.lpn.append((tb, m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif t == "ODOMETRY" and self._odometry:
            self._odometry_seen = True  # until the first ODOMETRY, LOCAL_POSITION_NED stands in
            if m.frame_id != mavlink.MAV_FRAME_LOCAL_NED:
                self.report.counters["odometry_frame_unsupported"] = \
                    self.report.counters.get("odometry_frame_unsupported", 0) + 1
                return
            vel = np.array((m.vx, m.vy, m.vz))
            if m.child_frame_id in (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_NED):
                vel = body_frd_to_ned(m.q, vel)
            elif m.child_frame_id != mavlink.MAV_FRAME_LOCAL_NED:
                return
            self._on_state(int(m.time_usec // 1000), np.array((m.x, m.y, m.z)), vel, m._rx_ns)
        elif t == "HEARTBEAT":
            v = self.link.vehicle
            if m._header.srcComponent == 1 and self.phase in COMMANDING_PHASES and not self._releasing:
                if v.is_offboard():
                    self._offboard_seen = True
                elif self._offboard_seen:
                    self.abort("left_offboard", f"the vehicle left offboard control (now {v.mode}): "
                               "not fighting it; MPC stopped, no more setpoints")
        elif t == "POSITION_TARGET_LOCAL_NED":
            self.report.targets.append((m.time_boot_ms, m.afx, m.afy, m.afz, m.type_mask))
        elif t == "GLOBAL_POSITION_INT":
            self._home_amsl_m = (m.alt - m.relative_alt) / 1000.0
        elif t == "STATUSTEXT":
            self._log_new_texts()  # complete texts only (the link reassembles the chunks)
        elif t == "TIMESYNC":
            if m.tc1 == 0:
                self._on_timesync_request(m.ts1)

    def _on_state(self, tb: int, pos, vel, rx_ns: int) -> bool:
        """A state estimate stamped with vehicle time tb (ms): keep it only if it is the newest."""
        st = self.state
        if tb <= st.time_boot_ms and st.time_boot_ms - tb < 10_000:
            self.stale_drops += 1  # duplicate or older: keep only the newest
            return False
        if tb < st.time_boot_ms:  # the vehicle rebooted: its clock restarted
            self._next_boundary_ms = 0
        if self._first_state_ms is None or tb < st.time_boot_ms:
            self._first_state_ms = tb
        st.time_boot_ms = tb
        st.pos = pos
        st.vel = vel
        st.wall_s = time.monotonic()
        st.rx_ns = rx_ns
        if tb >= self._next_boundary_ms:
            self._boundary.set()
        if self._waiters:
            self._check_waiters()
        return True

    def _check_waiters(self) -> None:
        st = self.state
        keep = []
        for pred, deadline_ms, fut in self._waiters:
            if fut.done():
                continue
            if pred(st):
                fut.set_result(True)
            elif st.time_boot_ms >= deadline_ms:
                fut.set_result(False)
            else:
                keep.append((pred, deadline_ms, fut))
        self._waiters = keep

    async def wait_state(self, pred, timeout_vehicle_s: float, what: str, wall_timeout_s: float | None = None) -> bool:
        """Wait (no polling) until ``pred(state)`` holds, checked on every new state; False after
        ``timeout_vehicle_s`` of vehicle time (or the wall timeout, a backstop when the vehicle is silent)."""
        if self.state.time_boot_ms >= 0 and pred(self.state):
            return True
        fut = asyncio.get_running_loop().create_future()
        start = max(self.state.time_boot_ms, 0)
        self._waiters.append((pred, start + int(timeout_vehicle_s * 1000), fut))
        wall = wall_timeout_s if wall_timeout_s is not None else 3.0 * timeout_vehicle_s + 10.0
        try:
            # asyncio.timeout, not wait_for: Python 3.11's wait_for loses a cancellation that arrives as the
            # future completes (the mission would fly on after Ctrl-C)
            async with asyncio.timeout(wall):
                ok = await fut
        except TimeoutError:
            raise LinkError(f"{what}: no progress in {wall:g} s of wall time") from None
        if self._abort_reason is not None:  # belt and braces: never go on after an abort
            raise asyncio.CancelledError()
        return ok

    async def wait_vehicle_time(self, seconds: float) -> None:
        target = self.state.time_boot_ms + int(seconds * 1000)
        await self.wait_state(lambda s: s.time_boot_ms >= target, seconds + 1.0, f"waiting {seconds:g} s")

    # ----------------------------------------------------------------- control
    async def _control(self) -> None:
        ev = self._boundary
        dt_ms = self.dt_ms
        while True:
            await ev.wait()
            ev.clear()
            try:
                self._answer_boundary(dt_ms)
            finally:
                self._flush_timesync()  # right after the setpoint (or the deliberate silence): see the docstring

    def _answer_boundary(self, dt_ms: int) -> None:
        st = self.state
        tb = st.time_boot_ms
        if tb < self._next_boundary_ms:
            return
        self._next_boundary_ms = (tb // dt_ms + 1) * dt_ms
        if not self.streamer.enabled:
            return
        phase = self.phase
        accel = pos = log = None
        if phase in ("tube", "tube_done") or (phase == "transit" and self._takeover(st, tb)):
            accel, log = self._mpc_step(st, tb)
        elif phase == "transit":
            pos = self._advance_carrot(st, tb)
        elif self.sp_mode == "hold":
            if self.sp_pos is None:
                self.sp_pos = np.array(st.pos, dtype=float)
            pos = self.sp_pos
        if self.link.has_deferred():
            self.link.flush_deferred()  # commands first: a lockstep vehicle takes them at this boundary
        if accel is not None:
            self.streamer.publish(tb, accel)
        elif pos is not None:
            self.streamer.publish_position(tb, pos)
        else:
            self.streamer.silence()  # deliberately nothing (e.g. ArduPilot's take-off): TIMESYNC answers
        # --- after the setpoint left: bookkeeping off the latency path
        if accel is not None or pos is not None:
            self.report.latency_ns.append((phase, self.link.last_tx_ns - st.rx_ns))
        if accel is not None:
            self.report.sent.append((tb, accel[0], accel[1], accel[2]))
        if self._first_answer_ms is None:
            self._first_answer_ms = tb
            self.report.first_answer = (tb, time.monotonic())
        if tb - self._last_hb_vehicle_ms >= 1000:  # also 1 Hz in vehicle time (lockstep runs fast)
            self._last_hb_vehicle_ms = tb
            self._hb_vehicle_ms = tb
            self.link.send_heartbeat()
        if log is not None:
            self._log_step(tb, *log, accel)
            if self.cfg.telemetry is not None:
                self._telemetry(tb, st, log, accel)

    def _telemetry(self, tb, st, log, accel) -> None:
        """Hand one step to the telemetry callback (MQTT); its failure never stops the control loop."""
        v = self.link.vehicle
        x_rel, res, ref = log
        try:
            self.cfg.telemetry({"time_s": tb / 1000.0, "x": x_rel, "x_bar": res.x_bar, "u": res.u,
                                "u_bar": res.u_bar, "tube_distance": res.tube_distance, "mode": v.mode,
                                "armed": v.armed, "solve_time_s": res.solve_time_s,
                                "status": res.status, "phase": self.phase, "reference": ref,
                                "position_ned": st.pos, "accel_ned": accel})
        except Exception as exc:  # noqa: BLE001 - telemetry is best effort
            n = self.report.counters.get("telemetry_errors", 0)
            self.report.counters["telemetry_errors"] = n + 1
            if n == 0:
                self._event(f"telemetry callback failed (ignored from now on): {exc!r}")

    def _safe_accel(self, u) -> tuple:
        """u (paper axes) -> NED acceleration, finite and inside U (a non-finite u becomes zero)."""
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)):
            self.report.counters["nonfinite_u"] = self.report.counters.get("nonfinite_u", 0) + 1
            u = np.zeros(3)
        a = paper_accel_to_ned(np.minimum(np.maximum(u, self.u_lo), self.u_hi))
        return (float(a[0]), float(a[1]), float(a[2]))

    def _start_transit(self) -> float:
        """The carrot starts where the vehicle is and runs to x0, then on to the first reference (a point inside
        every feasible set), at transit_speed_mps. Returns the path length (m)."""
        start = np.array(self.state.pos, dtype=float)
        ref_ned = self.frame.paper_position_to_ned(self.references[0])
        self._carrot = start
        self._carrot_path = [np.array(self._x0_ned, dtype=float), np.array(ref_ned, dtype=float)]
        self._carrot_tb = None
        pts = [start, *self._carrot_path]
        return float(sum(np.linalg.norm(b - a) for a, b in zip(pts, pts[1:])))

    def _advance_carrot(self, st: State, tb: int):
        """The transit's position setpoint at vehicle time tb: the carrot moved on by at most
        transit_speed_mps * (tb - last tb) along its path (a gap in the states does not make it jump)."""
        if self._carrot is None:
            self._start_transit()
        dt = self.dt_ms / 1000.0 if self._carrot_tb is None else min(max(tb - self._carrot_tb, 0) / 1000.0,
                                                                      2.0 * self.dt_ms / 1000.0)
        self._carrot_tb = tb
        step = self.cfg.transit_speed_mps * dt
        c = self._carrot
        while step > 0 and self._carrot_path:
            d = self._carrot_path[0] - c
            n = float(np.linalg.norm(d))
            if n <= step:
                c, step = self._carrot_path.pop(0), step - n
            else:
                c, step = c + d * (step / n), 0.0
        self._carrot = c
        return c

    def _feasible_start(self, x_rel) -> bool:
        """x_rel in the controller's feasible set: X̄_N (TubeMPC, x̄_0 = x) or X_N (ModifiedTubeMPC)."""
        x_rel = np.asarray(x_rel, dtype=float)
        if not np.all(np.isfinite(x_rel)):
            return False
        if self.cfg.controller == "tube":
            ctrl = self._prebuilt if self._prebuilt is not None else self._make_controller(x_rel)
            self._prebuilt = ctrl
            return bool(ctrl._nominal_feasible(x_rel))
        return bool(self.design0.contains_initial_state(x_rel))

    def _takeover(self, st: State, tb: int) -> bool:
        """In the controller's feasible set around the first reference: start the tube phase now."""
        x_rel = paper_state_relative(self.frame.ned_to_paper_state(st.pos, st.vel), self.references[0])
        if not self._feasible_start(x_rel):
            return False
        self._start_tube(x_rel, tb)
        return True

    def _make_controller(self, x_rel):
        from offboard import ModifiedTubeMPC, TubeMPC

        if self.cfg.controller == "modified":
            return ModifiedTubeMPC(self.design0)
        return TubeMPC(self.design0, x_rel)

    def _start_tube(self, x_rel, tb: int) -> None:
        ctrl = self._prebuilt
        self._prebuilt = None
        if ctrl is not None and self.cfg.controller == "tube":
            # TubeMPC: the nominal starts at the measured x (or, when x is in X_N but not in X̄_N, at the
            # modified problem's x̄₀ so that the tube holds from the first step)
            ctrl.reset(np.array(x_rel, dtype=float))
        elif ctrl is None:
            ctrl = self._make_controller(x_rel)
        self.ctrl = ctrl
        self._ref_index = 0
        self.phase = "tube"
        self.report.tube_start_ms = tb
        self._tube_wall0 = time.monotonic()
        self._ref_end_ms = tb + self._hold_ms
        self._event(f"tube phase: {self.cfg.controller} MPC in command at t_boot = {tb / 1000:.2f} s")

    def _mpc_step(self, st: State, tb: int):
        if self.phase == "tube" and self._pending_reference is not None:
            r, self._pending_reference = self._pending_reference, None
            self.references = self.references[:self._ref_index + 1] + [r]
            self.report.references_ned.append(tuple(self.frame.paper_position_to_ned(r)))
            self._ref_end_ms = tb  # switch now (below), then hold it for hold_s
        if self.phase == "tube" and (tb >= self._ref_end_ms or self._land_requested):
            if self._ref_index + 1 < len(self.references) and not self._land_requested:
                self._ref_index += 1
                r = self.references[self._ref_index]
                t_ref = time.perf_counter()
                self.ctrl.set_reference(r)  # rebuilds the QPs for the shifted constraints
                self.report.counters["set_reference_ms_max"] = max(
                    self.report.counters.get("set_reference_ms_max", 0.0), (time.perf_counter() - t_ref) * 1e3)
                self._ref_end_ms += self._hold_ms
                self._event(f"reference {self._ref_index + 1}/{len(self.references)}: {tuple(float(v) for v in r)}")
            else:
                self.phase = "tube_done"
                self.report.tube_end_ms = tb
                self.report.tube_wall_s = time.monotonic() - self._tube_wall0
                if self._tube_done is not None and not self._tube_done.done():
                    self._tube_done.set_result(tb)
        ref = self.references[self._ref_index]
        x_rel = paper_state_relative(self.frame.ned_to_paper_state(st.pos, st.vel), ref)
        self._age_s = self._state_age_s(tb)
        res = self._ctrl_step(x_rel, tb, self._age_s)
        accel = self._safe_accel(res.u)
        if res.status != "optimal" and not self._fallback_said:
            self._fallback_said = True
            self._event(f"QP {res.status} at t_boot = {tb / 1000:.2f} s: using the controller's safe fallback")
        elif res.status == "optimal":
            self._fallback_said = False
        return accel, (x_rel, res, ref)

    def _state_age_s(self, tb: int) -> float:
        """The controller's age_s: from the measurement (vehicle time tb) to when this command takes effect on
        the vehicle = (the vehicle's clock now - tb) + the uplink latency (RTT / 2), from the link's TIMESYNC
        round trips. 0 while either is unknown, or when the estimate is negative or beyond max_age_s."""
        stats = self.link.stats
        now = stats.vehicle_time_s()
        up = stats.one_way_s()
        if now is None or up is None:
            return 0.0
        age = now - tb / 1000.0 + up * (stats.clock_rate() or 1.0)
        if -stats.CLOCK_TOLERANCE_S <= age < 0.0:  # within the clock map's own error of "no age"
            return 0.0
        if not (0.0 <= age <= self.cfg.max_age_s):
            self.report.counters["age_untrusted"] = self.report.counters.get("age_untrusted", 0) + 1
            return 0.0
        return float(age)

    def _ctrl_step(self, x_rel, tb: int, age_s: float):
        """controller.step with the measurement's vehicle time and age when the controller takes them."""
        ctrl = self.ctrl
        if self._step_kw is None or self._step_kw[0] is not ctrl:
            import inspect

            try:
                params = inspect.signature(ctrl.step).parameters
                takes = ("t_s" in params and "age_s" in params) or any(
                    p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
            except (TypeError, ValueError):
                takes = False
            self._step_kw = (ctrl, takes)
        if self._step_kw[1]:
            return ctrl.step(x_rel, t_s=tb / 1000.0, age_s=age_s)
        return ctrl.step(x_rel)

    def _gauge(self, res, x_rel) -> float:
        """The Minkowski gauge of x - x̄_0 in Z: the controller's own (StepResult.z_gauge), else computed from
        the design's Z; nan when neither is available."""
        g = getattr(res, "z_gauge", None)
        if g is not None:
            self.report.z_gauge_source = "controller"
            g = float(g)
            return g if not math.isnan(g) else math.inf
        if self._gauge_failed:
            return math.nan
        try:
            d = np.asarray(x_rel, dtype=float) - np.asarray(res.x_bar, dtype=float)
            if not np.all(np.isfinite(d)):
                return math.inf
            design = getattr(self.ctrl, "design", None) or self.design0
            if hasattr(design, "z_gauge"):
                g = float(design.z_gauge(np.asarray(x_rel, dtype=float), np.asarray(res.x_bar, dtype=float)))
            else:
                from offboard.montecarlo import z_gauge

                g = float(z_gauge(design, d)[0])
            self.report.z_gauge_source = self.report.z_gauge_source or "agent"
            return g
        except Exception:  # noqa: BLE001 - a design whose Z the agent cannot gauge (e.g. 3-state axes)
            self._gauge_failed = True
            return math.nan

    def _log_step(self, tb, x_rel, res, ref, accel) -> None:
        rep = self.report
        in_window = self.phase == "tube"  # the answer to the state at tube_end_ms is not the tube phase's
        if in_window:
            rep.steps += 1
            rep.statuses[res.status] += 1
            rep.solve_times_s.append(res.solve_time_s)
            rep.in_tube.append(bool(res.in_tube))
            rep.z_gauge.append(self._gauge(res, x_rel))
            inw = getattr(res, "residual_in_W", None)
            rep.residual_in_W.append(-1 if inw is None else int(bool(inw)))
            rep.ages_s.append(getattr(self, "_age_s", 0.0))
            if self._prev_step_ms is not None and tb - self._prev_step_ms > self.dt_ms:
                rep.stale_periods += (tb - self._prev_step_ms + self.dt_ms // 2) // self.dt_ms - 1
            self._prev_step_ms = tb
        self._last_step = (tb, x_rel, res)
        if self.steplog is not None and not self.report.counters.get("steplog_failed"):
            try:
                self._write_step(tb, in_window, res, x_rel, ref, accel)
            except OSError as exc:  # a full disk must not stop the control loop
                self.report.counters["steplog_failed"] = 1
                self._event(f"steps.csv: write failed ({exc}); no more step rows")

    def _write_step(self, tb, in_window, res, x_rel, ref, accel) -> None:
        self.steplog.write(tb, self.phase, res.status, res.in_tube,
                           res.tube_distance, res.solve_time_s, x_rel, res.x_bar, res.u, res.u_bar, ref, accel)

    # -------------------------------------------------------------- supervisor
    async def _supervisor(self) -> None:
        last_flush = last_status = time.monotonic()
        while True:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            st = self.state
            if st.time_boot_ms >= 0 and now - st.wall_s > self.cfg.stale_timeout_s and \
                    self.phase not in ("connect", "startup", "landed"):
                self.abort("stale_state", f"stale state: no LOCAL_POSITION_NED for {now - st.wall_s:.2f} s "
                           f"(> {self.cfg.stale_timeout_s:g} s): MPC stopped, zero acceleration, then Hold")
            if now - last_flush >= 0.25:
                self.link.expire_texts()  # a chunked text whose last chunk never came
                self._log_new_texts()
                if self.link.tlog is not None:
                    self.link.tlog.flush()
                last_flush = now
            if self.cfg.status is not None and now - last_status >= 0.25:
                last_status = now
                self.cfg.status(self.status_line())

    def status_line(self) -> str:
        v, st = self.link.vehicle, self.state
        p = st.pos
        s = f"[{self.phase:>9}] {v.mode or '?':>8} {'ARMED' if v.armed else 'disarmed':>8} " \
            f"t={max(st.time_boot_ms, v.vehicle_ms, 0) / 1000:7.2f}s NED=({p[0]:+6.2f},{p[1]:+6.2f},{p[2]:+6.2f})"
        if self.awaiting:
            s += f" {self.awaiting}"
        elif self._last_step is not None and self.phase in ("tube", "tube_done"):
            _, x_rel, res = self._last_step
            s += f" |e|={np.linalg.norm(x_rel[0::2]):.3f}m tube={res.tube_distance:+.3f} " \
                 f"solve={res.solve_time_s * 1e3:.2f}ms {res.status}"
        return s

    # ----------------------------------------------------------------- mission
    async def start_up(self):
        """Heartbeat, the autopilot's sequence, the streams, a valid local position estimate (the live status
        says what is awaited). Returns (sequence, the readiness deadline: arming must be accepted by then)."""
        link, cfg = self.link, self.cfg
        self.phase = "connect"
        self.set_awaiting(f"awaiting the autopilot's heartbeat on {link.url}")
        v = await link.wait_heartbeat(cfg.heartbeat_timeout_s or cfg.ready_timeout_s)
        self.set_awaiting("")
        self.report.autopilot = v.autopilot
        self._event(f"connected: system {v.system}, {v.autopilot}, mode {v.mode}, "
                    f"{'armed' if v.armed else 'disarmed'}")
        seq = self.sequence = sequence_for(v.autopilot, self)
        self.phase = "startup"
        if seq.silent_until_airborne:
            self.stream_silent()
        else:
            self.stream_hold()  # PX4: a live position stream from the start (OFFBOARD needs one)
        deadline = Deadline(self, cfg.ready_timeout_s)
        await self._request_streams(seq.stream_requests())
        await seq.wait_ready(deadline)
        return seq, deadline

    def is_airborne(self) -> bool:
        v = self.link.vehicle
        return v.armed and (v.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                                               mavlink.MAV_LANDED_STATE_LANDING)
                            or (v.landed_state == 0 and self.state.pos[2] < -0.3))

    async def _mission(self) -> None:
        link, cfg = self.link, self.cfg
        seq, deadline = await self.start_up()
        v = link.vehicle
        if v.landed_state == 0:  # EXTENDED_SYS_STATE says whether it is in the air
            await self.wait_until(lambda: v.landed_state != 0, 1.0, 2.0)
        airborne = self.is_airborne()
        self._check_transit_distance()  # FlightRefused: before anything is armed
        if airborne:
            self.report.airborne_start = True
            self._event(f"vehicle already armed and in the air ({v.mode}): picking it up")
            self._mark_ready()
            await seq.pick_up()
        else:
            self._ground_d = float(self.state.pos[2])
            await seq.prepare_arming(deadline)
            tries = await seq.arm(deadline)
            self.report.arming_tries = tries
            self._mark_ready()
            self._event(f"armed ({tries} {'try' if tries == 1 else 'tries'}, "
                        f"{self.report.ready_wall_s:.1f} s after start)")
            height = -(float(self._x0_ned[2]) - self._ground_d)
            await seq.take_off(height, float(self._x0_ned[2]))
            await seq.enter_offboard()
        ok = await self.wait_state(lambda s: link.vehicle.is_offboard(), 3.0, "mode switch")
        if not ok:
            raise LinkError(f"the vehicle did not enter {seq.offboard_mode} (mode {v.mode})")
        self._offboard_seen = True
        self._tube_done = asyncio.get_running_loop().create_future()
        # build the QPs now, off the control path (x̄_0 is reset to the measured state at tube start)
        self._prebuilt = self._make_controller(paper_state_relative(self.x0, self.references[0]))
        length = self._start_transit()
        self.phase = "transit"
        self._event(f"{v.mode}: the MPC takes over once the state is in "
                    f"{'X̄_N' if cfg.controller == 'tube' else 'X_N'}; until then position setpoints toward x0 at "
                    f"NED {tuple(round(float(c), 3) for c in self._x0_ned)} at <= {cfg.transit_speed_mps:g} m/s")
        limit = length / cfg.transit_speed_mps + cfg.transit_timeout_s
        ok = await self.wait_state(lambda s: self.phase != "transit", limit, "transit to the start point")
        if not ok:
            raise LinkError(f"the state did not enter the controller's feasible set within {limit:.0f} s of transit")
        while not self._tube_done.done():  # references may be added at run time (request_reference)
            await self.wait_state(lambda s: self._tube_done.done(), cfg.hold_s * len(self.references) + 5.0,
                                  "tube phase")
        self._event(f"tube phase done at t_boot = {self.report.tube_end_ms / 1000:.2f} s")
        if not cfg.land:
            self._event("holding the last reference with the MPC (no landing asked): Ctrl-C to stop")
            await asyncio.Event().wait()
        self._releasing = True
        await seq.land()
        self.phase = "land"
        self._event("landing")
        ground = self._ground_d if self._ground_d is not None else 0.0
        ok = await self.wait_state(
            lambda s: (not link.vehicle.armed) or link.vehicle.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            or (s.pos[2] > ground - 0.05 and abs(s.vel[2]) < 0.05),
            cfg.land_timeout_s, "landing")
        if not ok:
            raise LinkError(f"not landed within {cfg.land_timeout_s:g} s")
        self.phase = "landed"
        await seq.release()
        self._event("landed")
        self.report.outcome = "completed"
        self.report.message = "flight completed"

    def _mark_ready(self) -> None:
        self.report.ready_wall_s = time.monotonic() - self._t0
        self.report.ready_boot_ms = max(self.link.vehicle.vehicle_ms, self.state.time_boot_ms)

    def _check_transit_distance(self) -> None:
        """Refuse (before arming) a start point farther from the vehicle than max_transit_m."""
        pos = np.asarray(self.state.pos, dtype=float)
        dist = float(np.linalg.norm(self._x0_ned - pos))
        if not dist <= self.cfg.max_transit_m:
            raise FlightRefused(
                f"the start point x0 at NED {tuple(round(float(c), 2) for c in self._x0_ned)} m is {dist:.1f} m from "
                f"the vehicle (NED {tuple(round(float(c), 2) for c in pos)} m), more than --max-transit "
                f"{self.cfg.max_transit_m:g} m: refusing before arming; move the start (--origin-ned) or allow "
                "more with --max-transit")

    async def _request_streams(self, extra=()) -> None:
        L = self.link
        want = [(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.cfg.state_rate_hz),
                (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, self.cfg.state_rate_hz),
                *([(mavlink.MAVLINK_MSG_ID_ODOMETRY, self.cfg.state_rate_hz)] if self._odometry else []),
                (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
                (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0), *extra]
        for msg_id, hz in want:
            if not await L.set_message_interval(msg_id, hz):
                name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else msg_id
                self._event(f"the vehicle refused SET_MESSAGE_INTERVAL for {name} at {hz:g} Hz")
        if self.cfg.quiet_streams:  # high-rate streams the agent never reads: off (half the traffic of a PX4 link)
            for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                           mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
                           *([] if self._odometry else [mavlink.MAVLINK_MSG_ID_ODOMETRY])):
                await L.set_message_interval(msg_id, 0)  # refused (not streamed anyway): fine

    # ---------------------------------------------------------------- run/stop
    async def _safe_stop(self, reason: str) -> None:
        """The documented safe action for an abort."""
        v = self.link.vehicle
        phase = self.phase
        self.link.defer_commands = False  # the safe action must not wait for a boundary
        self.link.flush_deferred()
        if reason == "left_offboard":
            self.streamer.stop()
            return
        self.phase = "stopped"
        if not v.system or self.state.time_boot_ms < 0:
            self.streamer.stop()  # never connected: nothing to command
            return
        if phase in ("tube", "tube_done"):
            self.streamer.publish(self.state.time_boot_ms, (0.0, 0.0, 0.0))
        elif v.armed:  # outside the tube phase the autopilot's own position control holds it where it is
            self.streamer.publish_position(self.state.time_boot_ms, self.state.pos)
        airborne = v.armed and v.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND
        if phase in COMMANDING_PHASES or (reason in ("interrupted", "hold") and airborne
                                          and phase not in ("landed", "land")):
            target = "BRAKE" if v.autopilot == "ardupilot" else "HOLD"
            try:
                await self.link.hold()
                self._event(f"vehicle commanded to {target}")
                deadline = time.monotonic() + 2.0  # confirm from the vehicle's heartbeat (1 Hz)
                while v.mode != target and time.monotonic() < deadline:
                    await asyncio.sleep(0.02)
                self._event(f"vehicle in {target}" if v.mode == target else
                            f"{target} accepted but not yet shown in the heartbeat (mode {v.mode})")
            except LinkError as exc:
                self._event(f"could not command {target}: {exc}")
        self.streamer.stop()

    def _start_tasks(self) -> list:
        return [asyncio.create_task(self._reader(), name="reader"),
                asyncio.create_task(self._control(), name="control"),
                asyncio.create_task(self.streamer.run(), name="streamer"),
                asyncio.create_task(self._supervisor(), name="supervisor")]

    @contextlib.asynccontextmanager
    async def tasks_running(self):
        """The reader, control, streamer and supervisor tasks without the mission: for driving an autopilot
        sequence (offboard.autopilots) step by step. Yields the agent."""
        self.link.defer_commands = self.cfg.commands_at_boundaries
        tasks = self._start_tasks()
        try:
            yield self
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def run(self) -> FlightReport:
        """Fly the whole sequence; always returns a report (outcome says how it ended)."""
        self.preflight_check()
        t_start = time.monotonic()
        self.link.defer_commands = self.cfg.commands_at_boundaries
        tasks = self._start_tasks()
        mission = asyncio.create_task(self._mission(), name="mission")
        aborted = asyncio.create_task(self._abort_event.wait(), name="abort")
        try:
            done, _ = await asyncio.wait([mission, aborted, *tasks], return_when=asyncio.FIRST_COMPLETED)
            def failed(t):
                return t.done() and not t.cancelled() and t.exception() is not None

            if mission in done and not mission.cancelled() and not failed(mission) and self._abort_reason is None:
                pass
            else:
                if failed(mission):
                    exc = mission.exception()
                    kind = "refused" if isinstance(exc, FlightRefused) else \
                        "not_ready" if isinstance(exc, NotReady) else "error"
                    self.abort(kind, str(exc) if kind == "refused" else f"flight stopped: {exc}")
                for t in tasks:
                    if failed(t):
                        self.abort("error", f"internal error in {t.get_name()}: {t.exception()!r}")
                mission.cancel()
                try:
                    await mission
                except (asyncio.CancelledError, Exception):
                    pass
                self.report.outcome = self._abort_reason or "error"
                try:
                    async with asyncio.timeout(10.0):
                        await self._safe_stop(self.report.outcome)
                except TimeoutError:
                    self._event("the safe stop did not finish within 10 s")
        finally:
            for t in (mission, aborted, *tasks):
                t.cancel()
            await asyncio.gather(mission, aborted, *tasks, return_exceptions=True)
            if self.steplog is not None:
                self.steplog.close()
        rep = self.report
        rep.wall_s = time.monotonic() - t_start
        rep.autopilot = rep.autopilot or self.link.vehicle.autopilot
        rep.counters.update(dict(self.link.counters), stale_drops=self.stale_drops, resent=self.streamer.resent)
        rep.link = self.link.stats.as_dict()
        if rep.lpn:
            rep.first_boot_ms, rep.last_boot_ms = rep.lpn[0][0], rep.lpn[-1][0]
            rep.last_state = (self.state.time_boot_ms, self.state.wall_s)
        if rep.tube_start_ms is not None and rep.tube_end_ms is None:
            rep.tube_end_ms = self._last_step[0] if self._last_step else rep.tube_start_ms
        return rep
