"""The lockstep gate: which boundaries hold the vehicle's clock, what answers them, when a hold times out.

Lockstep: between boundaries sim time runs as fast as the CPU allows; at each boundary the vehicle holds its clock
until the offboard link answers the boundary state (or a wall-clock timeout passes). While engaged, the vehicle
reads its sockets only at boundaries (sim/vehicle/vehicle.py `poll`), so a run is reproducible from the seed and the
client's message order, whatever the wall-clock timing; with --lockstep-wait-start it also holds at t = 0 until the
first setpoint (reproducible from t = 0). This module keeps the books only (stamps in, hold or not, misses); the
vehicle's hold loop is sim/vehicle/lockstep_hold.py. Nothing here reads sockets.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Lockstep:
    """Lockstep gate.

    Every `period_us` of sim time is a boundary. At a boundary the vehicle sends LOCAL_POSITION_NED stamped
    with the boundary's time_boot_ms (once its estimator offers one) and a TIMESYNC request (ts1 = boundary ns)
    and, while `engaged`, holds its clock until an answer arrives on a control link (`answer`: a setpoint with
    time_boot_ms >= that stamp, or a TIMESYNC reply with ts1 >= the boundary) or `timeout_s` of wall time passes
    (`timed_out`: a miss; the gate disengages and the clock free-runs paced until a setpoint answering the
    latest boundary arrives, which re-engages it). Before any answer ever arrives the gate is disengaged.

    On a lossy or reordering link (offboard netem): while holding, the vehicle sends the boundary's state and
    TIMESYNC request again every `resend_s` of wall time (a lost state would otherwise hold it until the
    timeout; a quarter of that while a reply waits, below), and while a setpoint stream is live (the vehicle is
    in offboard or guided mode and a setpoint answered the previous boundary) a TIMESYNC reply answers only
    after `grace_s` of wall time without the setpoint (`sync_grace_s`, 0.5 s, at most half the timeout): the
    client sends the setpoint first, so a reply that overtook it on the link, or that came while the state or the
    setpoint was lost, does not let the vehicle fly the old setpoint through the period. When the stream ends
    with a mode change the reply answers at once; when the client goes silent in offboard mode, after that
    grace once.
    """

    period_us: int = 100_000
    timeout_s: float = 0.5
    resend_s: float = 0.1
    sync_grace_s: float = 0.5
    engaged: bool = False
    waiting_ms: int | None = None  # boundary stamp the clock is held at, or None
    last_boundary_ms: int = -1
    answered_ms: int = -1  # newest answer's stamp (a setpoint's time_boot_ms, or a TIMESYNC reply's ts1 in ms)
    setpoint_ms: int = -1  # newest setpoint's time_boot_ms seen on the offboard link
    sync_wall: float | None = None  # wall time a TIMESYNC reply answering the held boundary waits from (grace)
    resend_due: bool = False  # a deferred reply asks for the boundary state to be sent again at once
    misses: int = 0
    holds: int = 0
    released: dict = field(default_factory=lambda: {"setpoint": 0, "timesync": 0, "timesync_after_grace": 0})
    wait_started: float = 0.0
    wait_wall_total_s: float = field(default=0.0)

    def next_boundary_us(self, t_us: int) -> int:
        """The first boundary strictly after t_us."""
        return (t_us // self.period_us + 1) * self.period_us

    def is_boundary(self, t_us: int) -> bool:
        return t_us % self.period_us == 0

    def at_boundary(self, time_boot_ms: int, wall: float) -> bool:
        """Called once the boundary state was sent; returns True if the clock must now hold."""
        self.last_boundary_ms = time_boot_ms
        if self.engaged and self.answered_ms < time_boot_ms:
            self.waiting_ms = time_boot_ms
            self.wait_started = wall
            self.holds += 1
            return True
        self.waiting_ms = None
        return False

    def answer(self, setpoint_time_boot_ms: int, wall: float, setpoint: bool = True,
               offboard: bool = True) -> None:
        """An answer arrived on a control link stamped with the state time it answers: a setpoint, or (setpoint
        False) a TIMESYNC reply, which waits for grace_s while the setpoint stream is live: the vehicle is
        under offboard control (`offboard`: its mode takes setpoints) and a setpoint answered the previous
        boundary (class doc)."""
        stamp = int(setpoint_time_boot_ms)
        if setpoint:
            self.setpoint_ms = max(self.setpoint_ms, stamp)
        elif (offboard and self.waiting_ms is not None and stamp >= self.waiting_ms
              and 0 <= self.waiting_ms - self.period_us // 1000 <= self.setpoint_ms):
            if self.sync_wall is None:
                self.sync_wall = wall
                self.resend_due = True  # the reply may mean that the state was lost: send it again now
            if wall - self.sync_wall < self.grace_s:
                return  # the stream is live: its setpoint, not this reply, answers (unless the grace passes)
        if stamp > self.answered_ms:
            self.answered_ms = stamp
        if not self.engaged and self.answered_ms >= max(self.last_boundary_ms, 0):
            self.engaged = True
        if self.waiting_ms is not None and self.answered_ms >= self.waiting_ms:
            self.wait_wall_total_s += wall - self.wait_started
            self.waiting_ms = None
            how = "setpoint" if setpoint else "timesync" if self.sync_wall is None else "timesync_after_grace"
            self.released[how] += 1
            self.sync_wall = None

    def sync_grace_passed(self, wall: float) -> None:
        """While holding: a TIMESYNC reply that waited its grace without the setpoint now answers."""
        if self.sync_wall is not None and self.waiting_ms is not None and wall - self.sync_wall >= self.grace_s:
            self.answer(self.waiting_ms, wall, setpoint=False)

    def resend_interval(self) -> float:
        """Wall seconds between re-sends of the held boundary's state: resend_s, a quarter of it while a TIMESYNC
        reply waits for its setpoint (the state or the setpoint may be lost: more tries within the grace)."""
        return self.resend_s if self.sync_wall is None else self.resend_s / 4

    def grace_deadline(self) -> float | None:
        """Wall time the held boundary's waiting TIMESYNC reply answers at, or None."""
        return None if self.sync_wall is None else self.sync_wall + self.grace_s

    @property
    def grace_s(self) -> float:
        """The grace in use: sync_grace_s, at most half the timeout (the reply answers before a miss would)."""
        return min(self.sync_grace_s, 0.5 * self.timeout_s)

    @property
    def holding(self) -> bool:
        return self.waiting_ms is not None

    def wall_deadline(self) -> float:
        return self.wait_started + self.timeout_s

    def timed_out(self, wall: float) -> None:
        """The wall-clock timeout passed without an answer: count a miss and free-run."""
        self.misses += 1
        self.wait_wall_total_s += wall - self.wait_started
        self.waiting_ms = None
        self.sync_wall = None
        self.engaged = False
