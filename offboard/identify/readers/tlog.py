"""The tlog reader: `read_tlog`, a MAVLink telemetry log -> Flight (offboard/identify/readers/flight.py).

Our own MAVLink telemetry log (pymavlink). Setpoints: SET_POSITION_TARGET_LOCAL_NED in
MAV_FRAME_LOCAL_NED whose type_mask ignores position and velocity and uses acceleration (0x0C3F).
Estimate: LOCAL_POSITION_NED. No truth. Times: the vehicle's clock (time_boot_ms), where its
dynamics run; the setpoints' tlog times are mapped onto it by a line fitted to the
least-latency arrivals, so the link latency shows up in the identified delay.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from offboard.errors import ConfigError
from offboard.identify.readers.flight import Flight, States, flight_in_air, ned_to_paper, piecewise_setpoints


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
    estimate = States(t_est[keep], ned_to_paper(Ep[:, 2:5]), ned_to_paper(Ep[:, 5:8]))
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
    sp_t, sp_u, segs = piecewise_setpoints(ev_t, [e[1] for e in ev],
                                  [ned_to_paper(np.asarray(e[2]))[0] for e in ev], midpoint=False)
    return flight_in_air(name, "tlog", sp_t, sp_u, segs, estimate, None, 0.0, notes)

