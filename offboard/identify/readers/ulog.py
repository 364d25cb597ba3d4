"""The PX4 ULog reader: `read_ulog`, a .ulg file -> Flight (offboard/identify/readers/flight.py).

(pyulog) Setpoints: trajectory_setpoint rows with position and velocity NaN and acceleration set,
together with vehicle_local_position_setpoint rows in the same acceleration-only mode (the
logger decimates both, 5 and 10 Hz: a switch is placed midway between the samples around it).
Estimate: vehicle_local_position (EKF2). Truth: vehicle_local_position_groundtruth (SIH), whose
origin (ref_lat, ref_lon, ref_alt) differs from the estimator's: it is moved onto the
estimator's origin before the two are compared.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from offboard.errors import ConfigError
from offboard.identify.readers.flight import (
    Flight,
    States,
    flat_offset_ned,
    flight_in_air,
    ned_to_paper,
    piecewise_setpoints,
)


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
    sp_t, sp_u, segs = piecewise_setpoints([e[0] for e in ev], [e[1] for e in ev],
                                  [ned_to_paper(e[2])[0] for e in ev], midpoint=True)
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
    estimate = States(te, ned_to_paper(pe), ned_to_paper(ve))
    truth, notes = None, [f"setpoint switch times known to ±{res * 1e3:.0f} ms (the logger decimates the "
                          "setpoint topics)"]
    if "vehicle_local_position_groundtruth" in D:
        g = D["vehicle_local_position_groundtruth"]
        tg, pg, vg = states(g)
        re, rg = ref(D["vehicle_local_position"]), ref(g)
        if re is not None and rg is not None:
            off = flat_offset_ned(*re, *rg)  # truth origin in the estimator's frame
            pg = pg + off
            notes.append("truth moved onto the estimator's origin by (N, E, D) = "
                         f"({off[0]:.3f}, {off[1]:.3f}, {off[2]:.3f}) m from ref_lat/ref_lon/ref_alt")
        else:
            notes.append("truth and estimate origins unknown (no ref_lat/ref_lon): E is not computed")
        truth = States(tg, ned_to_paper(pg), ned_to_paper(vg), origin_known=re is not None and rg is not None)
    return flight_in_air(name, "ulog", sp_t, sp_u, segs, estimate, truth, res, notes)

