"""The flight record: FlightReport (the outcome, the tube window's figures, the vehicle's own telemetry) kept
in compact Records, and the honest outcome line."""

from __future__ import annotations

import array
import collections
import math
from dataclasses import dataclass, field

from offboard.vocab import Outcome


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

    outcome: Outcome = Outcome.ERROR  # how it ended (offboard.vocab.Outcome: completed, stale_state, ...)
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
    lpn: Record = field(default_factory=lambda: Record(7))      # accepted states (time_boot_ms, n, e, d, vn, ve, vd)
    targets: Record = field(default_factory=lambda: Record(5))  # vehicle echo (time_boot_ms, afx, afy, afz, type_mask)
    sent: Record = field(default_factory=lambda: Record(4))         # (time_boot_ms, a_n, a_e, a_d) each new setpoint
    events: list = field(default_factory=list)       # (wall_s, text)
    counters: dict = field(default_factory=dict)
    reference_ned: tuple | None = None
    references_ned: list = field(default_factory=list)
    # (phase, ns) from a boundary state's arrival to its setpoint sent
    latency_ns: Record = field(default_factory=lambda: Record(2, text_first=True))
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
    w_excess: dict = field(default_factory=dict)  # paper axis -> the largest W gauge of a residual outside W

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
            "w_excess": dict(self.w_excess),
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


def with_violations(line: str, violations: dict) -> str:
    """The outcome line plus the constraint violations in the vehicle's own telemetry, when there are any: e.g.
    "completed, tube NOT held on 99 steps (...); X violated on 36 of 505 state samples" (``violations``: what
    demo_summary.count_violations returns: "state"/"input" outside, "state_samples"/"input_samples" checked)."""
    said = [f"{name} violated on {violations[kind]} of {violations[kind + '_samples']} {kind} samples"
            for kind, name in (("state", "X"), ("input", "U")) if violations.get(kind)]
    return "; ".join([line, *said])
