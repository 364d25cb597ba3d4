"""Flight logs -> time series for identification, in the paper's axes (x = N, y = E, z = up), SI units.

Three formats, told apart by their first bytes (an .xz-compressed file is decompressed first):
  tlog       our own MAVLink telemetry log (pymavlink). Setpoints: SET_POSITION_TARGET_LOCAL_NED in
             MAV_FRAME_LOCAL_NED whose type_mask ignores position and velocity and uses acceleration (0x0C3F).
             Estimate: LOCAL_POSITION_NED. No truth. Times: the vehicle's clock (time_boot_ms), where its
             dynamics run; the setpoints' tlog times are mapped onto it by a line fitted to the
             least-latency arrivals, so the link latency shows up in the identified delay.
  PX4 ULog   (pyulog) Setpoints: trajectory_setpoint rows with position and velocity NaN and acceleration set,
             together with vehicle_local_position_setpoint rows in the same acceleration-only mode (the
             logger decimates both, 5 and 10 Hz: a switch is placed midway between the samples around it).
             Estimate: vehicle_local_position (EKF2). Truth: vehicle_local_position_groundtruth (SIH), whose
             origin (ref_lat, ref_lon, ref_alt) differs from the estimator's: it is moved onto the
             estimator's origin before the two are compared.
  DataFlash  ArduPilot .bin (pymavlink DFReader). Setpoints: GUIP, the guided-mode target written when a
             setpoint arrives, Type 5 (SubMode::Accel) carrying the acceleration target aX, aY, aZ. GUIP is
             north-east-UP in ArduCopter 4.x (pZ > 0 in the air); the reader checks this against the
             position targets and the estimate. Estimate: XKF1 of the primary EKF core (XKF4 PI; 10 Hz). Truth: SIM2
             (position and velocity from the simulator, 400 Hz), moved onto the EKF origin (ORGN) with the
             absolute SIM position.
  truth CSV  the bundled simulator's `python -m sim --truth-log FILE` (sim/truth_log.py): its true NED state at
             50 Hz on the vehicle's clock (time_us). Not a flight by itself: it gives truth to the tlog of the same
             flight (attach_truth), whose estimate is on the same clock (time_boot_ms).
Every reader returns a Flight; a file that is not a log, or a log without acceleration setpoints, is a
ConfigError (one line).
"""

from __future__ import annotations

import lzma
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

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


def _ned_to_paper(a: np.ndarray) -> np.ndarray:
    return ned_vector_to_paper(np.asarray(a, float).reshape(-1, 3))


def _piecewise(ev_t, ev_accel, ev_u, midpoint: bool):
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


def _flat_offset_ned(lat0, lon0, alt0, lat1, lon1, alt1) -> np.ndarray:
    """NED position of point 1 relative to point 0 (degrees, metres), flat-earth: exact enough for metres."""
    n = math.radians(lat1 - lat0) * EARTH_RADIUS_M
    e = math.radians(lon1 - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return np.array([n, e, -(alt1 - alt0)])


# ------------------------------------------------------------------------------------------------ tlog
def read_tlog(path: Path, name: str) -> Flight:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mav = mavutil.mavlink
    pos_ign = mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE | \
        mav.POSITION_TARGET_TYPEMASK_Z_IGNORE
    vel_ign = mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE | \
        mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    acc_ign = mav.POSITION_TARGET_TYPEMASK_AX_IGNORE | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | \
        mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    force = mav.POSITION_TARGET_TYPEMASK_FORCE_SET
    try:
        mlog = mavutil.mavlink_connection(str(path))
    except Exception as exc:  # pymavlink raises many kinds on a bad file
        raise ConfigError(f"{name}: cannot read as a tlog ({exc}); give a tlog, a PX4 ULog or a DataFlash "
                          ".bin") from None
    est, ev, other_frames = [], [], 0
    while True:
        try:
            m = mlog.recv_match(type=["LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED"])
        except Exception:
            break  # a truncated last frame
        if m is None:
            break
        t_wall = float(m._timestamp)
        if m.get_type() == "LOCAL_POSITION_NED":
            est.append((t_wall, m.time_boot_ms / 1e3, m.x, m.y, m.z, m.vx, m.vy, m.vz))
            continue
        mask = int(m.type_mask)
        accel_only = (mask & pos_ign) == pos_ign and (mask & vel_ign) == vel_ign and (mask & acc_ign) == 0 \
            and not (mask & force)
        if accel_only and m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            other_frames += 1
            accel_only = False
        ev.append((t_wall, accel_only, (m.afx, m.afy, m.afz), m.time_boot_ms / 1e3))
    mlog.close()
    if not est:
        raise ConfigError(f"{name}: no LOCAL_POSITION_NED in this tlog; identification needs the vehicle's local "
                          "position estimate (request it with SET_MESSAGE_INTERVAL)")
    E = np.array(est)
    # Everything on the VEHICLE's clock (time_boot_ms), where its dynamics run: a simulator may run slower
    # or faster than the wall clock the tlog stamps frames with (PX4 SITL here: 2 % slower). The map
    # wall = a * boot + b is fitted to the least-latency envelope (each chunk's earliest arrival).
    boot, wall = E[:, 1], E[:, 0]
    chunks = [c for c in np.array_split(np.argsort(boot), max(1, min(20, len(boot) // 50))) if len(c)]
    env = np.array([(boot[c][np.argmin(wall[c] - boot[c])], np.min(wall[c] - boot[c])) for c in chunks])
    if len(env) >= 2 and np.ptp(env[:, 0]) > 1.0:
        slope, icpt = np.polyfit(env[:, 0], env[:, 1], 1)
    else:
        slope, icpt = 0.0, float(env[0, 1])
    a, b = 1.0 + slope, icpt
    # A vehicle paced irregularly against the wall clock (a lockstep simulator holds at each boundary until
    # its setpoint arrives) is not on any line. If the setpoints are stamped with the time_boot_ms of an
    # estimate received before them (as the agent stamps its answer to a state), each then took effect at
    # that estimate's time: the boundary it answered. (A real-time vehicle whose estimates arrive with jitter,
    # as PX4 SITL's do, stays on the line: its setpoints act when they arrive.)
    lag_line = (wall - (a * boot + b)) / a  # vehicle seconds off the line
    seen = set(np.round(boot * 1e3).astype(np.int64).tolist())
    acc_ev = [e for e in ev if e[1]]
    stamped = sum(int(round(e[3] * 1e3)) in seen for e in acc_ev)
    irregular = len(boot) > 10 and float(np.percentile(np.abs(lag_line), 95)) > 0.05 and \
        len(acc_ev) > 0 and stamped >= 0.9 * len(acc_ev)
    order = np.argsort(boot, kind="stable")
    t_est = boot[order]
    keep = np.concatenate([[True], np.diff(t_est) > 0])
    Ep = E[order][keep]
    estimate = States(t_est[keep], _ned_to_paper(Ep[:, 2:5]), _ned_to_paper(Ep[:, 5:8]))
    if irregular:
        notes = ["times on the vehicle's clock (time_boot_ms); it ran irregularly against the tlog's clock "
                 f"(95 % of the estimates within {np.percentile(np.abs(lag_line), 95):.2f} s of a line, > 0.05 s: "
                 "e.g. lockstep), and the setpoints are stamped with the estimates they answer: each takes its stamp"]
    else:
        notes = [f"times on the vehicle's clock (time_boot_ms); its rate against the tlog's clock is {a:.4f}"]
    if other_frames:
        notes.append(f"{other_frames} acceleration setpoints in a frame other than MAV_FRAME_LOCAL_NED ignored")
    ev.sort(key=lambda e: e[0])
    if irregular:
        ev_t = [e[3] if int(round(e[3] * 1e3)) in seen else (e[0] - b) / a for e in ev]
    else:
        ev_t = [(e[0] - b) / a for e in ev]
    sp_t, sp_u, segs = _piecewise(ev_t, [e[1] for e in ev],
                                  [_ned_to_paper(np.asarray(e[2]))[0] for e in ev], midpoint=False)
    return _flight(name, "tlog", sp_t, sp_u, segs, estimate, None, 0.0, notes)


# ------------------------------------------------------------------------------------------------ ULog
def read_ulog(path: Path, name: str) -> Flight:
    try:
        from pyulog import ULog
    except ModuleNotFoundError:
        raise ConfigError(f"{name}: reading a PX4 ULog needs pyulog; install it with "
                          "pip install 'tubeflight[identify]'") from None

    topics = ["trajectory_setpoint", "vehicle_local_position_setpoint", "vehicle_local_position",
              "vehicle_local_position_groundtruth"]
    try:
        ulog = ULog(str(path), message_name_filter_list=topics)
    except Exception as exc:
        raise ConfigError(f"{name}: cannot read as a PX4 ULog ({exc}); give a complete .ulg file") from None
    D = {}
    for d in ulog.data_list:
        if d.multi_id == 0:
            D[d.name] = d.data
    if "vehicle_local_position" not in D:
        raise ConfigError(f"{name}: no vehicle_local_position in this ULog; identification needs the estimate")

    def vec(d, fmt):
        return np.column_stack([np.asarray(d[fmt.format(i)], float) for i in range(3)])

    ev = []
    if "trajectory_setpoint" in D:
        d = D["trajectory_setpoint"]
        t = np.asarray(d["timestamp"], float) / 1e6
        pos, vel, acc = vec(d, "position[{}]"), vec(d, "velocity[{}]"), vec(d, "acceleration[{}]")
        for k in range(len(t)):
            accel_only = np.all(np.isnan(pos[k])) and np.all(np.isnan(vel[k])) and np.all(np.isfinite(acc[k]))
            ev.append((t[k], bool(accel_only), acc[k], True))
    if "vehicle_local_position_setpoint" in D:
        d = D["vehicle_local_position_setpoint"]
        t = np.asarray(d["timestamp"], float) / 1e6
        pos = np.column_stack([d["x"], d["y"], d["z"]]).astype(float)
        vel = np.column_stack([d["vx"], d["vy"], d["vz"]]).astype(float)
        acc = vec(d, "acceleration[{}]")
        for k in range(len(t)):
            accel_only = np.all(np.isnan(pos[k])) and np.all(np.isnan(vel[k])) and np.all(np.isfinite(acc[k]))
            ev.append((t[k], bool(accel_only), acc[k], False))
    ev.sort(key=lambda e: e[0])
    acc_t = np.array([e[0] for e in ev if e[1]])
    res = float(np.median(np.diff(acc_t))) / 2 if len(acc_t) > 2 else 0.0
    sp_t, sp_u, segs = _piecewise([e[0] for e in ev], [e[1] for e in ev],
                                  [_ned_to_paper(e[2])[0] for e in ev], midpoint=True)
    # a segment counts only if the offboard setpoint itself was acceleration-only in it (on the ground the
    # position controller's own setpoint is acceleration-only too: idle thrust)
    ts_acc = np.array([e[0] for e in ev if e[1] and e[3]])
    segs = [(a, b) for a, b in segs if np.any((ts_acc >= a) & (ts_acc <= b))]

    def states(d):
        t = np.asarray(d["timestamp_sample"] if "timestamp_sample" in d else d["timestamp"], float) / 1e6
        p = np.column_stack([d["x"], d["y"], d["z"]]).astype(float)
        v = np.column_stack([d["vx"], d["vy"], d["vz"]]).astype(float)
        ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(v), axis=1)
        return t[ok], p[ok], v[ok]

    def ref(d):
        lat, lon, alt = (np.asarray(d[k], float) for k in ("ref_lat", "ref_lon", "ref_alt"))
        ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
        return (float(lat[ok][-1]), float(lon[ok][-1]), float(alt[ok][-1])) if np.any(ok) else None

    te, pe, ve = states(D["vehicle_local_position"])
    estimate = States(te, _ned_to_paper(pe), _ned_to_paper(ve))
    truth, notes = None, [f"setpoint switch times known to ±{res * 1e3:.0f} ms (the logger decimates the "
                          "setpoint topics)"]
    if "vehicle_local_position_groundtruth" in D:
        g = D["vehicle_local_position_groundtruth"]
        tg, pg, vg = states(g)
        re, rg = ref(D["vehicle_local_position"]), ref(g)
        if re is not None and rg is not None:
            off = _flat_offset_ned(*re, *rg)  # truth origin in the estimator's frame
            pg = pg + off
            notes.append("truth moved onto the estimator's origin by (N, E, D) = "
                         f"({off[0]:.3f}, {off[1]:.3f}, {off[2]:.3f}) m from ref_lat/ref_lon/ref_alt")
        else:
            notes.append("truth and estimate origins unknown (no ref_lat/ref_lon): E is not computed")
        truth = States(tg, _ned_to_paper(pg), _ned_to_paper(vg), origin_known=re is not None and rg is not None)
    return _flight(name, "ulog", sp_t, sp_u, segs, estimate, truth, res, notes)


# ------------------------------------------------------------------------------------------------ DataFlash
def read_dataflash(path: Path, name: str) -> Flight:
    from pymavlink import DFReader

    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    except Exception as exc:
        raise ConfigError(f"{name}: cannot read as an ArduPilot DataFlash log ({exc}); give a complete "
                          ".bin file") from None
    guip, est, sim2, sim, orgn, primary = [], [], [], [], None, []
    while True:
        try:
            m = log.recv_match(type=["GUIP", "XKF1", "XKF4", "SIM2", "SIM", "ORGN"])
        except Exception:
            break
        if m is None:
            break
        typ = m.get_type()
        t = m.TimeUS / 1e6
        if typ == "GUIP":
            guip.append((t, int(m.Type), m.pZ, m.aX, m.aY, m.aZ))
        elif typ == "XKF1":
            est.append((t, m.PN, m.PE, m.PD, m.VN, m.VE, m.VD, m.C))
        elif typ == "XKF4" and hasattr(m, "PI"):
            primary.append(int(m.PI))
        elif typ == "SIM2":
            sim2.append((t, m.PN, m.PE, m.PD, m.VN, m.VE, m.VD))
        elif typ == "SIM":
            sim.append((t, m.Lat, m.Lng, m.Alt))
        elif typ == "ORGN" and m.Type == 0:
            orgn = (m.Lat, m.Lng, m.Alt)
    if not est:
        raise ConfigError(f"{name}: no XKF1 (EKF3 estimate) in this DataFlash log; identification needs it")
    core = int(np.bincount(primary).argmax()) if primary else 0  # the EKF core the vehicle flew on (XKF4 PI)
    E = np.array([e for e in est if e[7] == core] or est)
    estimate = States(E[:, 0], _ned_to_paper(E[:, 1:4]), _ned_to_paper(E[:, 4:7]))
    notes = [f"estimate: XKF1 of EKF core {core}" + (" (the primary, XKF4 PI)" if primary else " (assumed)")]
    ACCEL = 5  # ModeGuided::SubMode::Accel
    POS = 2
    # GUIP frame: north-east-up in ArduCopter 4.x; check with the position targets against the estimate
    G = np.array(guip).reshape(-1, 6)
    up = True
    pos_rows = G[G[:, 1] == POS] if len(G) else G
    if len(pos_rows):
        pd = np.interp(pos_rows[:, 0], E[:, 0], E[:, 3])
        air = pd < -1.0
        if np.any(air):
            up = bool(np.median(pos_rows[air, 2]) > 0)
    notes.append(f"GUIP read as north-east-{'up' if up else 'down'}"
                 f"{' (checked against the position targets)' if len(pos_rows) else ' (assumed)'}")
    ev = []
    for t, typ, _pz, ax, ay, az in G:
        ned = np.array([ax, ay, -az if up else az])
        ev.append((t, int(typ) == ACCEL, _ned_to_paper(ned)[0]))
    sp_t, sp_u, segs = _piecewise([e[0] for e in ev], [e[1] for e in ev], [e[2] for e in ev], midpoint=False)
    truth = None
    if sim2:
        S = np.array(sim2)
        keep = np.concatenate([[True], np.diff(S[:, 0]) > 0])
        S = S[keep]
        p = S[:, 1:4].copy()
        known = bool(sim) and orgn is not None
        if known:
            A = np.array(sim)
            assert orgn is not None  # known implies it
            abs_ned = np.array([_flat_offset_ned(orgn[0], orgn[1], orgn[2], lat, lon, alt)
                                for _, lat, lon, alt in A])
            rel = np.column_stack([np.interp(A[:, 0], S[:, 0], S[:, 1 + i]) for i in range(3)])
            off = np.median(abs_ned - rel, axis=0)
            p += off
            notes.append("SIM2 truth moved onto the EKF origin by (N, E, D) = "
                         f"({off[0]:.3f}, {off[1]:.3f}, {off[2]:.3f}) m (SIM's absolute position vs ORGN)")
        else:
            notes.append("SIM2 truth origin unknown (no SIM/ORGN): E's position part is not meaningful")
        truth = States(S[:, 0], _ned_to_paper(p), _ned_to_paper(S[:, 4:7]), origin_known=known)
    return _flight(name, "dataflash", sp_t, sp_u, segs, estimate, truth, 0.0, notes)


def _flight(name, kind, sp_t, sp_u, segs, estimate, truth, res, notes) -> Flight:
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


# ------------------------------------------------------------------------------------------------ truth CSV
TRUTH_MAGIC = b"# tubeflight truth log"
TRUTH_COLUMNS = ("time_us", "n", "e", "d", "vn", "ve", "vd")


def is_truth_log(path) -> bool:
    """True for a file written by `python -m sim --truth-log` (its first line names it)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(TRUTH_MAGIC)) == TRUTH_MAGIC
    except OSError:
        return False


def read_truth_log(path) -> States:
    """The simulator's truth CSV -> States (paper axes, vehicle clock in s)."""
    name = Path(path).name
    try:
        with open(path, encoding="ascii") as f:
            f.readline()
            header = f.readline().strip().split(",")
            idx = [header.index(c) for c in TRUTH_COLUMNS]
            rows = []
            for ln in f:
                parts = ln.rstrip("\n").split(",")
                if len(parts) != len(header):
                    break  # a last line cut by a running simulator's buffered write
                rows.append([float(parts[i]) for i in idx])
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{name}: cannot read as a truth log ({exc}); give the CSV written by "
                          "python -m sim --truth-log") from None
    if len(rows) < 2:
        raise ConfigError(f"{name}: truth log with fewer than 2 rows; give the CSV of a whole flight")
    R = np.array(rows)
    R = R[np.concatenate([[True], np.diff(R[:, 0]) > 0])]
    return States(R[:, 0] / 1e6, _ned_to_paper(R[:, 1:4]), _ned_to_paper(R[:, 4:7]))


def attach_truth(flight: Flight, truth: States, truth_name: str) -> Flight:
    """The flight with truth from the simulator's truth log of the same flight (same vehicle clock)."""
    if flight.kind != "tlog":
        raise ConfigError(f"{truth_name}: a truth log pairs with the tlog of the same flight, not with "
                          f"{flight.name} ({flight.kind}); give it right after that tlog")
    t0, t1 = flight.estimate.t[0], flight.estimate.t[-1]
    overlap = min(t1, truth.t[-1]) - max(t0, truth.t[0])
    if overlap < 0.5 * (t1 - t0):
        raise ConfigError(f"{truth_name}: covers vehicle time {truth.t[0]:.1f}..{truth.t[-1]:.1f} s but "
                          f"{flight.name}'s estimate {t0:.1f}..{t1:.1f} s; give the truth log of the same flight")
    flight.truth = truth
    flight.notes.append(f"truth from {truth_name} (the simulator's true state, {len(truth.t)} rows)")
    return flight


# ------------------------------------------------------------------------------------------------ one flight, two logs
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


# ------------------------------------------------------------------------------------------------ dispatch
def _kind(head: bytes) -> str | None:
    if head.startswith(b"ULog\x01\x12\x35"):
        return "ulog"
    if head[:2] == b"\xa3\x95":
        return "dataflash"
    if len(head) > 8 and head[8] in (0xFD, 0xFE):
        return "tlog"
    return None


def read_flight(path) -> Flight:
    """Read one flight log (tlog, PX4 ULog, ArduPilot DataFlash .bin; optionally .xz-compressed)."""
    p = Path(path)
    name = p.name
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found; give an existing flight log") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror}); check the path") from None
    tmp = None
    try:
        if head.startswith(b"\xfd7zXZ\x00"):
            tmp = tempfile.NamedTemporaryFile(prefix="identify-", suffix=".log", delete=False)
            try:
                with lzma.open(p) as src, tmp:
                    shutil.copyfileobj(src, tmp)
            except (lzma.LZMAError, EOFError, OSError) as exc:
                raise ConfigError(f"{path}: broken .xz file ({exc}); decompress it with xz -d to check") from None
            p = Path(tmp.name)
            with open(p, "rb") as f:
                head = f.read(16)
        kind = _kind(head)
        if kind is None and head.startswith(TRUTH_MAGIC[:16]):
            raise ConfigError(f"{path}: a truth log, not a flight log; give it right after the tlog of the same "
                              "flight (offboard identify flight.tlog truth.csv)")
        if kind is None:
            raise ConfigError(f"{path}: not a flight log (expected a MAVLink tlog, a PX4 ULog or an ArduPilot "
                              "DataFlash .bin)")
        reader = {"tlog": read_tlog, "ulog": read_ulog, "dataflash": read_dataflash}[kind]
        return reader(p, name)
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp.name)
            except OSError:
                pass
