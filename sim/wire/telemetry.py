"""The vehicle's telemetry: one encoder per message the sim sends, from the vehicle's state at the current sim time.

`encode(vehicle, name, mav)` builds the message `name` (a MAVLink message name, as the streams are named) with the
link's codec `mav`; `withheld(vehicle, name, t_us)` says whether the autopilot sends it yet (estimator warm-up,
sim/autopilot/startup.py) or ever (another flavour's message). Frames: NED positions and velocities (LOCAL_NED about the
start point's ground), body FRD rates, geodetic positions from the configured home; time_boot_ms = t_us // 1000.
With --estimate-noise the published estimate (LOCAL_POSITION_NED, ODOMETRY, GLOBAL_POSITION_INT) carries the
noise's error; everything else is the truth.

Sent (PX4 default rates in Hz, offboard link / GCS link;
ArduPilot: HEARTBEAT only until REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL):
  HEARTBEAT 1/1, SYS_STATUS 5/1, EXTENDED_SYS_STATE 5/1, LOCAL_POSITION_NED 50/10, ATTITUDE_QUATERNION 50/10,
  ATTITUDE 25/20, ODOMETRY 30/- (LOCAL_NED pose, BODY_FRD velocity), GLOBAL_POSITION_INT 50/5,
  POSITION_TARGET_LOCAL_NED 10/-, HOME_POSITION 0.5/0.5, BATTERY_STATUS 1/0.5, VFR_HUD 4/4, SYSTEM_TIME 1/1;
  realistic start-up adds PX4 ESTIMATOR_STATUS 1/- and TIMESYNC requests 10/- (paced clock), ArduPilot TIMESYNC
  requests every 10 s, EKF_STATUS_REPORT in its EXTRA3 group, GPS_GLOBAL_ORIGIN and HOME_POSITION at its origin;
  on request: AUTOPILOT_VERSION, HOME_POSITION, MESSAGE_INTERVAL, PARAM_VALUE, TIMESYNC (answers tc1 = 0
  with tc1 = sim time ns), MISSION_COUNT 0; STATUSTEXT for events and rejections (rate-limited); COMMAND_ACK.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from sim.autopilot.modes import Flavour
from sim.wire.mavlink_io import mavlink as M
from sim.wire.mavlink_io import ned_to_geodetic, statustext_chunks
from sim.wire.streams import FLAVOUR_ONLY

UINT16_MAX = 65535
POS_BITS = (M.POSITION_TARGET_TYPEMASK_X_IGNORE, M.POSITION_TARGET_TYPEMASK_Y_IGNORE,
            M.POSITION_TARGET_TYPEMASK_Z_IGNORE)
VEL_BITS = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE, M.POSITION_TARGET_TYPEMASK_VY_IGNORE,
            M.POSITION_TARGET_TYPEMASK_VZ_IGNORE)

# SYS_STATUS sensors present, enabled and healthy (MAV_SYS_STATUS_SENSOR_*), and the pre-arm check bit
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
_NAN21 = [math.nan] + [0.0] * 20  # ODOMETRY covariances: unknown


def encode(v, name: str, mav):
    """The message `name` for the vehicle `v` at its current sim time (KeyError: not a message the sim sends)."""
    return ENCODERS[name](v, mav)


def withheld(v, name: str, t_us: int) -> bool:
    """A message the autopilot does not send yet (estimator warm-up, sim/autopilot/startup.py) or never (another
    flavour's message)."""
    st = v.startup
    if name in ("LOCAL_POSITION_NED", "ODOMETRY"):
        return not st.local_position_valid(t_us)
    if name in ("ATTITUDE", "ATTITUDE_QUATERNION"):
        return not st.attitude_valid(t_us)
    if name == "GLOBAL_POSITION_INT":
        return v.flavour == Flavour.PX4 and not st.global_position_valid(t_us)
    if name in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
        return not st.origin_set(t_us)
    only = FLAVOUR_ONLY.get(name)
    return only is not None and only != v.flavour


def send_texts(v) -> None:
    """Send the autopilot's queued STATUSTEXTs on every link. Realistic start-up: a text over 50 characters goes out
    in chunks (id, chunk_seq) the way the flavour's autopilot sends it (sim.wire.mavlink_io.statustext_chunks; PX4: a
    per-link id that every text increments, ArduPilot: one id for all long texts); instant: cut to 50 characters,
    id 0. Each text is also logged on stderr unless --quiet."""
    ev = v.autopilot.events
    while ev:
        e = ev.pop(0)
        raw = e.text.encode("ascii", "replace")
        if not v.startup.realistic:
            text = raw[:50]
            v.radio.send_all(lambda mav, sev=e.severity, text=text: mav.statustext_encode(sev, text))
        elif v.flavour == Flavour.PX4:
            for ls in v.radio.links:
                for chunk, seq in statustext_chunks(raw, Flavour.PX4):
                    v.radio.send(ls, ls.link.mav.statustext_encode(e.severity, chunk, ls.text_id, seq))
                ls.text_id = ls.text_id % 0xFFFF + 1
        else:
            text_id = 0
            if len(raw) > 50:
                v.radio.ardupilot_text_id = v.radio.ardupilot_text_id % 0xFFFF + 1
                text_id = v.radio.ardupilot_text_id
            chunks = statustext_chunks(raw, Flavour.ARDUPILOT)
            for ls in v.radio.links:
                for chunk, seq in chunks:
                    v.radio.send(ls, ls.link.mav.statustext_encode(e.severity, chunk, text_id, seq))
        if not v.cfg.quiet:
            print(f"sim: [{v.clock.t_s:9.3f}] {e.text.rstrip()}", file=sys.stderr)


def _estimate(v):
    """Position and velocity (NED) as the autopilot publishes them: the truth plus the estimate's noise."""
    p, vel = v.snapshot()[:2]
    if v.noise.enabled:
        dp, dv = v.noise.position, v.noise.velocity  # the published estimate's error (NED)
        p = [p[0] + dp[0], p[1] + dp[1], p[2] + dp[2]]
        vel = [vel[0] + dv[0], vel[1] + dv[1], vel[2] + dv[2]]
    return p, vel


def _heartbeat(v, mav):
    ap = v.autopilot
    status = v.startup.system_status(v.clock.t_us)
    autopilot = M.MAV_AUTOPILOT_PX4 if v.flavour == Flavour.PX4 else M.MAV_AUTOPILOT_ARDUPILOTMEGA
    return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, autopilot, ap.base_mode, ap.custom_mode,
                                ap.system_status if status is None else status, 3)


def _local_position_ned(v, mav):
    p, vel = _estimate(v)
    return mav.local_position_ned_encode(v.clock.t_us // 1000, p[0], p[1], p[2], vel[0], vel[1], vel[2])


def _attitude_quaternion(v, mav):
    _, _, w, _, r = v.snapshot()
    return mav.attitude_quaternion_encode(v.clock.t_us // 1000, w[0], w[1], w[2], w[3], r[0], r[1], r[2],
                                          (0.0, 0.0, 0.0, 0.0))


def _attitude(v, mav):
    _, _, _, e, r = v.snapshot()
    return mav.attitude_encode(v.clock.t_us // 1000, e[0], e[1], e[2], r[0], r[1], r[2])


def _extended_sys_state(v, mav):
    return mav.extended_sys_state_encode(0, v.autopilot.landed_state)


def _odometry(v, mav):
    _, _, w, _, r = v.snapshot()
    p, vel = _estimate(v)
    vb = (np.asarray(v.quad.R).T @ np.asarray(vel)).tolist()  # child frame BODY_FRD: velocity in the body
    return mav.odometry_encode(v.clock.t_us, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
                               [w[0], w[1], w[2], w[3]], vb[0], vb[1], vb[2], r[0], r[1], r[2], _NAN21, _NAN21,
                               0, M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def _global_position_int(v, mav):
    t_ms = v.clock.t_us // 1000
    if not v.startup.global_position_valid(v.clock.t_us):  # ArduPilot before its GPS fix: zeros
        return mav.global_position_int_encode(t_ms, 0, 0, 0, 0, 0, 0, 0, UINT16_MAX)
    p, vel = _estimate(v)
    e = v.snapshot()[3]
    lat, lon, alt = ned_to_geodetic(*v.cfg.home, p)
    hdg = int(round(math.degrees(e[2]) * 100)) % 36000
    rel = (v.autopilot.home_ned[2] - p[2]) * 1000.0
    return mav.global_position_int_encode(t_ms, _i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), _i32(rel),
                                          _i16(vel[0] * 100), _i16(vel[1] * 100), _i16(vel[2] * 100), hdg)


def _home_position(v, mav):
    h = v.autopilot.home_ned
    lat, lon, alt = ned_to_geodetic(*v.cfg.home, h)
    return mav.home_position_encode(_i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), h[0], h[1], h[2],
                                    [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, v.clock.t_us)


def _sys_status(v, mav):
    ap = v.autopilot
    volt, cur, rem = _battery(v)
    present = enabled = _SENSORS | _PREARM
    health = _SENSORS | (0 if ap.prearm_failure() else _PREARM)
    if v.startup.realistic and v.flavour == Flavour.PX4:  # PX4's own words, warm-up and ready
        present, enabled, health = v.startup.px4_sys_status(v.clock.t_us)
        if ap.prearm_failure():
            health &= ~_PREARM
    return mav.sys_status_encode(present, enabled, health, 200, int(volt * 1000), int(cur * 100), rem,
                                 0, 0, 0, 0, 0, 0)


def _estimator_status(v, mav):
    t = v.clock.t_us
    flags = v.startup.estimator_status_flags(t)
    valid = flags & M.ESTIMATOR_POS_HORIZ_REL
    return mav.estimator_status_encode(t, flags, 0.05 if valid else math.nan, 0.05 if valid else math.nan, 0.03,
                                       0.1 if valid else 0.0, 0.003, 0.0, 0.3 if valid else 5.0,
                                       0.3 if valid else 0.6)


def _ekf_status_report(v, mav):
    flags = v.startup.ekf_status_flags(v.clock.t_us)
    return mav.ekf_status_report_encode(flags, 0.01 if flags & M.EKF_VELOCITY_HORIZ else 0.0,
                                        0.01 if flags & M.EKF_POS_HORIZ_REL else 0.0, 0.005,
                                        0.03 if flags & M.EKF_ATTITUDE else 0.0, 0.0, 0.0)


def _gps_global_origin(v, mav):
    lat, lon, alt = v.cfg.home
    return mav.gps_global_origin_encode(_i32(lat * 1e7), _i32(lon * 1e7), _i32(alt * 1000), v.clock.t_us)


def _battery_status(v, mav):
    volt, cur, rem = _battery(v)
    cell = int(volt * 1000 / 4)
    cells = [cell] * 4 + [UINT16_MAX] * 6
    used_mah = int((1.0 - v.autopilot.battery_remaining) * 5000)
    return mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, cells,
                                     int(cur * 100), used_mah, -1, rem)


def _vfr_hud(v, mav):
    p, vel, _, e, _ = v.snapshot()
    alt = v.cfg.home[2] - p[2]
    return mav.vfr_hud_encode(math.hypot(vel[0], vel[1]), math.hypot(vel[0], vel[1]),
                              int(round(math.degrees(e[2]))) % 360, 50 if v.autopilot.armed else 0, alt, -vel[2])


def _position_target_local_ned(v, mav):
    """What the autopilot is flying to: the offboard/guided setpoint as received (NED), or the Hold/Takeoff/
    Land target; afx..afz is the acceleration actually handed to the attitude layer (gravity excluded).
    Fields the target does not set are 0 with their type_mask bit set (as PX4 does for NaN)."""
    ap = v.autopilot
    pos = [math.nan] * 3
    vel = [math.nan] * 3
    sp = ap.setpoint
    if ap.mode in ("OFFBOARD", "GUIDED") and sp is not None and not ap.guided_stopped:
        pos, vel = sp.position.tolist(), sp.velocity.tolist()
    elif ap.mode == "TAKEOFF" and ap.takeoff_target_ned is not None:
        pos = list(ap.takeoff_target_ned)
    elif ap.mode == "LAND":
        pos = [ap.hold_point[0], ap.hold_point[1], math.nan]
        vel = [math.nan, math.nan, v.params.si("land_speed_mps")]
    elif ap.armed:
        pos = list(ap.hold_point)
    acc = [float(x) for x in v.accel_sp]
    mask = M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    for bits, vals in ((POS_BITS, pos), (VEL_BITS, vel)):
        for b, x in zip(bits, vals, strict=True):
            if not math.isfinite(x):
                mask |= b
    pos = [float(x) if math.isfinite(x) else 0.0 for x in pos]
    vel = [float(x) if math.isfinite(x) else 0.0 for x in vel]
    return mav.position_target_local_ned_encode(v.clock.t_us // 1000, M.MAV_FRAME_LOCAL_NED, mask, pos[0], pos[1],
                                                pos[2], vel[0], vel[1], vel[2], acc[0], acc[1], acc[2], ap.yaw_sp,
                                                0.0)


def _system_time(v, mav):
    return mav.system_time_encode(0, v.clock.t_us // 1000)


def _timesync(v, mav):
    """A TIMESYNC request: tc1 = 0, ts1 = the sim time in ns."""
    return mav.timesync_encode(0, v.clock.t_us * 1000)


def _autopilot_version(v, mav):
    caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
    if v.flavour == Flavour.PX4:
        caps |= M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255
    else:
        caps |= M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        version = (4 << 24) | (5 << 16) | (0 << 8) | 255
    uid = 0x7475626566000000 + v.system_id
    return mav.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)


def _battery(v) -> tuple[float, float, int]:
    """(voltage V, current A, remaining %) of the 4S pack."""
    ap = v.autopilot
    rem = ap.battery_remaining
    volt = 4 * (3.5 + 0.7 * rem)
    cur = 18.0 if (ap.armed and not v.quad.landed) else (2.0 if ap.armed else 0.3)
    return volt, cur, int(round(rem * 100))


def _i32(x: float) -> int:
    if not math.isfinite(x):
        return 0
    return int(max(-(2**31), min(2**31 - 1, round(x))))


def _i16(x: float) -> int:
    if not math.isfinite(x):
        return 0
    return int(max(-32768, min(32767, round(x))))


ENCODERS = {
    "HEARTBEAT": _heartbeat,
    "LOCAL_POSITION_NED": _local_position_ned,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "ATTITUDE": _attitude,
    "EXTENDED_SYS_STATE": _extended_sys_state,
    "ODOMETRY": _odometry,
    "GLOBAL_POSITION_INT": _global_position_int,
    "HOME_POSITION": _home_position,
    "SYS_STATUS": _sys_status,
    "ESTIMATOR_STATUS": _estimator_status,
    "EKF_STATUS_REPORT": _ekf_status_report,
    "GPS_GLOBAL_ORIGIN": _gps_global_origin,
    "BATTERY_STATUS": _battery_status,
    "VFR_HUD": _vfr_hud,
    "POSITION_TARGET_LOCAL_NED": _position_target_local_ned,
    "SYSTEM_TIME": _system_time,
    "TIMESYNC": _timesync,
    "AUTOPILOT_VERSION": _autopilot_version,
}
