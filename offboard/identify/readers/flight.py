"""What the flight-log readers return and what they share: `Flight` (acceleration setpoints, estimate, truth)
and `States`; setpoint events -> piecewise-constant setpoints and segments; only what was flown in the air;
several logs of one flight merged into one Flight.

Paper axes (x = N, y = E, z = up), SI units; the readers convert from NED with `ned_to_paper`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from offboard.errors import ConfigError
from offboard.frames import ned_vector_to_paper

EARTH_RADIUS_M = 6378137.0
MAX_GAP_S = 0.5  # a longer silence between acceleration setpoints ends a segment
MIN_HEIGHT_M = 0.5  # setpoints count only while the estimate is this far above its lowest point (airborne)


@dataclass
class States:
    """Sampled (p, v), paper axes (x = N, y = E, z = up), metres and m/s, about the estimator's origin."""

    t: np.ndarray  # (n,) s
    p: np.ndarray  # (n, 3)
    v: np.ndarray  # (n, 3)
    origin_known: bool = True  # False: truth's origin could not be moved onto the estimator's (no E for p)

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p, v) linearly interpolated at times t (m,) -> two (m, 3)."""
        p = np.column_stack([np.interp(t, self.t, self.p[:, i]) for i in range(3)])
        v = np.column_stack([np.interp(t, self.t, self.v[:, i]) for i in range(3)])
        return p, v


@dataclass
class Flight:
    """One log: the acceleration setpoints (piecewise constant), the estimate and, if the log has it, truth."""

    name: str
    kind: str  # "tlog" | "ulog" | "dataflash"
    sp_t: np.ndarray  # (m,) times from which sp_u[i] holds (until sp_t[i+1] or its segment's end)
    sp_u: np.ndarray  # (m, 3) commanded acceleration, paper axes, m/s^2
    segments: list  # [(t0, t1)]: intervals flown on acceleration setpoints only
    estimate: States
    truth: States | None = None
    setpoint_resolution_s: float = 0.0  # how well a switch time is known (0: every setpoint is in the log)
    notes: list = field(default_factory=list)

    def u_at(self, t: np.ndarray) -> np.ndarray:
        """The commanded acceleration at times t (m,) -> (m, 3); zero outside the segments (the autopilot's own
        position control flies there, not u)."""
        t = np.asarray(t, float)
        i = np.searchsorted(self.sp_t, t, side="right") - 1
        u = self.sp_u[np.clip(i, 0, len(self.sp_u) - 1)].copy()
        inside = np.zeros(len(t), bool)
        for t0, t1 in self.segments:
            inside |= (t >= t0) & (t < t1)
        u[~inside | (i < 0)] = 0.0
        return u


def ned_to_paper(a: np.ndarray) -> np.ndarray:
    return ned_vector_to_paper(np.asarray(a, float).reshape(-1, 3))


def piecewise_setpoints(ev_t, ev_accel, ev_u, midpoint: bool):
    """Events (time-sorted: t, is an acceleration-only setpoint, u) -> (sp_t, sp_u, segments).

    A change (of value, or between acceleration-only and other setpoints) takes effect at the event's time
    (every setpoint logged) or midway between it and the event before (decimated logging)."""
    ev_t = np.asarray(ev_t, float)
    n = len(ev_t)
    sp_t, sp_u, segs = [], [], []
    seg_start = None
    last_acc = None
    periods = np.diff(ev_t[np.asarray(ev_accel, bool)]) if n else np.array([])
    period = float(np.median(periods[periods < MAX_GAP_S])) if np.any(periods < MAX_GAP_S) else 0.05
    for k in range(n):
        t = ev_t[k]
        prev_t = ev_t[k - 1] if k > 0 else None
        close = prev_t is not None and t - prev_t <= MAX_GAP_S
        change_at = (0.5 * (prev_t + t) if (midpoint and close) else t)
        if ev_accel[k]:
            if seg_start is None or not close or not ev_accel[k - 1]:
                if seg_start is not None:
                    assert last_acc is not None  # set with every segment start
                    segs.append((seg_start, last_acc + (0.5 if midpoint else 1.0) * period))
                seg_start = change_at if (close and not ev_accel[k - 1]) else t
                sp_t.append(seg_start)
                sp_u.append(ev_u[k])
            elif not np.array_equal(ev_u[k], sp_u[-1]):
                sp_t.append(change_at)
                sp_u.append(ev_u[k])
            last_acc = t
        elif seg_start is not None:
            assert last_acc is not None  # set with every segment start
            segs.append((seg_start, change_at if close else last_acc + (0.5 if midpoint else 1.0) * period))
            seg_start = None
    if seg_start is not None:
        assert last_acc is not None  # set with every segment start
        segs.append((seg_start, last_acc + (0.5 if midpoint else 1.0) * period))
    return np.array(sp_t, float), np.array(sp_u, float).reshape(-1, 3), segs


def flat_offset_ned(lat0, lon0, alt0, lat1, lon1, alt1) -> np.ndarray:
    """NED position of point 1 relative to point 0 (degrees, metres), flat-earth: exact enough for metres."""
    n = math.radians(lat1 - lat0) * EARTH_RADIUS_M
    e = math.radians(lon1 - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return np.array([n, e, -(alt1 - alt0)])


def flight_in_air(name, kind, sp_t, sp_u, segs, estimate, truth, res, notes) -> Flight:
    """A reader's Flight: its acceleration segments of at least 0.5 s, cut to what was flown in the air (a
    ConfigError when nothing is left)."""
    segs = [(a, b) for a, b in segs if b - a >= 0.5]
    if not segs:
        what = {"tlog": "SET_POSITION_TARGET_LOCAL_NED with type_mask 0x0C3F (acceleration only)",
                "ulog": "trajectory_setpoint rows with only the acceleration set",
                "dataflash": "GUIP rows of Type 5 (guided acceleration targets)"}[kind]
        raise ConfigError(f"{name}: no acceleration setpoints in this log (looked for {what}); fly the "
                          "excitation with acceleration-only setpoints and give that flight's log")
    # only what was flown in the air: the estimate at least MIN_HEIGHT_M above its lowest point (the ground)
    up = estimate.p[:, 2] - np.min(estimate.p[:, 2])
    air = up >= MIN_HEIGHT_M
    edges = np.flatnonzero(np.diff(np.concatenate([[0], air.astype(int), [0]])))
    runs = [(estimate.t[i], estimate.t[j - 1]) for i, j in zip(edges[::2], edges[1::2], strict=True)]
    flown = [(max(a, r0), min(b, r1)) for a, b in segs for r0, r1 in runs if min(b, r1) - max(a, r0) >= 0.5]
    total, kept = sum(b - a for a, b in segs), sum(b - a for a, b in flown)
    if not flown:
        raise ConfigError(f"{name}: the acceleration setpoints were all sent on the ground (the estimate never "
                          f"{MIN_HEIGHT_M:g} m above its lowest point during them); give a log of a flight that "
                          "flew them in the air")
    if kept < total - 0.05:
        notes.append(f"kept {kept:.1f} s of {total:.1f} s on acceleration setpoints: the rest was on the ground")
    return Flight(name=name, kind=kind, sp_t=sp_t, sp_u=sp_u, segments=flown, estimate=estimate, truth=truth,
                  setpoint_resolution_s=res, notes=notes)


def merge_same_flight(flights: list[Flight]) -> Flight:
    """Several logs of ONE flight (e.g. our tlog and the autopilot's own log), all on the vehicle's clock: the
    setpoints from the log that records every setpoint (the finest switch times), the estimate and truth from
    the log that has truth (else from the same log). The logs must show the same acceleration segments."""
    sp = min(flights, key=lambda f: f.setpoint_resolution_s)
    st = next((f for f in flights if f.truth is not None), sp)
    for f in flights:
        if f is sp:
            continue
        for a, _b in sp.segments:
            near = [abs(a - a2) for a2, _ in f.segments]
            if not near or min(near) > 0.3 + f.setpoint_resolution_s:
                raise ConfigError(f"--same-flight: {f.name} has no acceleration segment starting near {a:.2f} s "
                                  f"(vehicle clock) where {sp.name} has one; give logs of the same flight")
    notes = [f"one flight: setpoints from {sp.name}, estimate{' and truth' if st.truth is not None else ''} from "
             f"{st.name}"] + [f"{f.name}: {n}" for f in flights for n in f.notes]
    return Flight(name=" + ".join(f.name for f in flights), kind=f"{sp.kind} setpoints, {st.kind} states",
                  sp_t=sp.sp_t, sp_u=sp.sp_u, segments=sp.segments, estimate=st.estimate, truth=st.truth,
                  setpoint_resolution_s=sp.setpoint_resolution_s, notes=notes)

