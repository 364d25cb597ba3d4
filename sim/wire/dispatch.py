"""What the vehicle does with each message it receives: one handler per message id and one per command id.

`handle(vehicle, m, ls)` looks the message up in MESSAGE_HANDLERS (keyed by mavlink.MAVLINK_MSG_ID_*); a message
with no handler (HEARTBEAT and everything else) is ignored. COMMAND_LONG / COMMAND_INT addressed to us go to
`command`, which looks the command up in COMMANDS (keyed by mavlink.MAV_CMD_*) and hands the flight stack's own
commands (arm, take-off, land, modes, speed) to the autopilot; every one of them gets exactly one COMMAND_ACK
(MAV_RESULT_*), also when its handler fails. Commands for other components are left alone.

A message handler is `(vehicle, m, ls)`; a command handler `(vehicle, p, ls, is_int, frame) -> (result, follow)`
with p = param1..param7 (COMMAND_INT: x, y as degrees, NaN when unset) and follow None or `mav -> message` to send
after the ack. Handlers raise freely: the vehicle counts the error and goes on.

Handled: COMMAND_LONG / COMMAND_INT (every one addressed to us is acked: ACCEPTED, DENIED, FAILED or
  UNSUPPORTED; commands for other components are left alone): COMPONENT_ARM_DISARM (pre-arm checks; 21196
  forces), NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_LOITER_UNLIM, DO_SET_MODE, DO_CHANGE_SPEED,
  DO_REPOSITION (COMMAND_INT), SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
  REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION; SET_MODE; SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED and
  BODY_NED; position, velocity, acceleration per axis; NaN in a used field, the FORCE bit, another target or
  frame: rejected); PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET; REQUEST_DATA_STREAM (ArduPilot);
  TIMESYNC; MISSION_REQUEST_LIST. Everything else is ignored.
"""

from __future__ import annotations

import math

import numpy as np

from sim.autopilot.modes import Flavour, Mode
from sim.autopilot.numbers import MAV_SEVERITY_INFO, MAV_SEVERITY_WARNING
from sim.clock.pacing import wall_now
from sim.wire import telemetry
from sim.wire.mavlink_io import mavlink as M
from sim.wire.streams import DATA_STREAM_GROUPS, FLAVOUR_ONLY, MSG_NAMES

INT32_MAX = 2**31 - 1  # COMMAND_INT x, y: not set
EARTH_RADIUS_M = 6378137.0


def handle(v, m, ls) -> None:
    """Handle one received message, then send the STATUSTEXTs it caused."""
    v.autopilot.now_us = v.clock.t_us  # messages are stamped with the sim time they are handled at
    h = MESSAGE_HANDLERS.get(m.get_msgId())
    if h is not None:
        h(v, m, ls)
    v.flush_events()


def for_me(v, target_system: int, target_component: int) -> bool:
    return target_system in (0, v.system_id) and target_component in (0, 1)


# ---------------------------------------------------------------- messages
def _set_position_target_local_ned(v, m, ls) -> None:
    if ls.control and v.cfg.lockstep and for_me(v, m.target_system, m.target_component):
        if m.time_boot_ms <= v.clock.t_us // 1000:  # a stamp from the future is another clock's
            v.lockstep.answer(int(m.time_boot_ms), wall_now())
        else:
            v.stats.foreign_stamps += 1
    accepted = v.autopilot.setpoint_local_ned(m.time_boot_ms, m.target_system, m.target_component,
                                              m.coordinate_frame, m.type_mask, (m.x, m.y, m.z), (m.vx, m.vy, m.vz),
                                              (m.afx, m.afy, m.afz), m.yaw, m.yaw_rate)
    if ls.control and accepted:
        v.setpoint_arrived((m.time_boot_ms, m.coordinate_frame, m.type_mask, m.x, m.y, m.z, m.vx, m.vy, m.vz,
                            m.afx, m.afy, m.afz, m.yaw, m.yaw_rate))


def _command_long(v, m, ls) -> None:
    if for_me(v, m.target_system, m.target_component):
        p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
        command(v, m.command, p, m, ls)


def _command_int(v, m, ls) -> None:
    if for_me(v, m.target_system, m.target_component):
        x = math.nan if m.x == INT32_MAX else m.x * 1e-7
        y = math.nan if m.y == INT32_MAX else m.y * 1e-7
        p = [m.param1, m.param2, m.param3, m.param4, x, y, m.z]
        command(v, m.command, p, m, ls, is_int=True, frame=m.frame)


def _set_mode(v, m, ls) -> None:
    if m.target_system in (0, v.system_id):
        res, text = v.autopilot.set_mode_word(m.base_mode, m.custom_mode)
        # the ack's command field: PX4 names the command it treats SET_MODE as; ArduPilot puts the message id there
        acked = M.MAV_CMD_DO_SET_MODE if v.flavour == Flavour.PX4 else M.MAVLINK_MSG_ID_SET_MODE
        _ack(v, ls, acked, res, m)
        say_result(v, res, text)


def _param_request_list(v, m, ls) -> None:
    if for_me(v, m.target_system, m.target_component):
        for i, p in enumerate(v.params):
            _param_value(v, ls, p, i)


def _param_request_read(v, m, ls) -> None:
    if for_me(v, m.target_system, m.target_component):
        p = v.params.at(m.param_index) if m.param_index >= 0 else v.params.get(_param_name(m.param_id))
        if p is not None:
            _param_value(v, ls, p, v.params.index(p.name))


def _param_set(v, m, ls) -> None:
    if for_me(v, m.target_system, m.target_component):
        name = _param_name(m.param_id)
        p = v.params.get(name)
        try:
            p = v.params.set(name, m.param_value, m.param_type)
        except (KeyError, ValueError) as exc:
            v.autopilot.say_limited("param:" + name, MAV_SEVERITY_WARNING, f"Param set rejected: {exc}"[:50])
        if p is not None:
            _param_value(v, ls, p, v.params.index(p.name))


def _request_data_stream(v, m, ls) -> None:
    if v.flavour == Flavour.ARDUPILOT and m.target_system in (0, v.system_id):
        groups = list(DATA_STREAM_GROUPS) if m.req_stream_id == M.MAV_DATA_STREAM_ALL else [m.req_stream_id]
        iv = int(1e6 / m.req_message_rate) if (m.start_stop and m.req_message_rate > 0) else -1
        for g in groups:
            for name in DATA_STREAM_GROUPS.get(g, ()):
                ls.set_rate(name, iv, v.clock.t_us)


def _timesync(v, m, ls) -> None:
    if m.tc1 == 0:  # a request: answer tc1 = our clock now (ns), as the autopilots do (not the last event's time)
        v.radio.send(ls, ls.link.mav.timesync_encode(v.now_us() * 1000, m.ts1))
    elif ls.control and v.cfg.lockstep:
        # a reply to our request stamped ts1 = boundary ns answers that boundary like a setpoint does
        if 0 <= m.ts1 <= v.clock.t_us * 1000:
            v.lockstep.answer(int(m.ts1 // 1_000_000), wall_now(), setpoint=False,
                              offboard=v.autopilot.flies_setpoints)
        else:
            v.stats.foreign_stamps += 1


def _mission_request_list(v, m, ls) -> None:
    if for_me(v, m.target_system, m.target_component):
        v.radio.send(ls, ls.link.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(), 0,
                                                    getattr(m, "mission_type", 0)))


def _unsupported_setpoint(v, m, ls) -> None:
    if getattr(m, "target_system", 0) in (0, v.system_id):
        t = m.get_type()
        v.autopilot.counters.setpoints_rejected += 1
        v.autopilot.say_limited("unsupported:" + t, MAV_SEVERITY_WARNING, f"{t} unsupported: use LOCAL_NED")


MESSAGE_HANDLERS = {
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: _set_position_target_local_ned,
    M.MAVLINK_MSG_ID_COMMAND_LONG: _command_long,
    M.MAVLINK_MSG_ID_COMMAND_INT: _command_int,
    M.MAVLINK_MSG_ID_SET_MODE: _set_mode,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: _param_request_list,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: _param_request_read,
    M.MAVLINK_MSG_ID_PARAM_SET: _param_set,
    M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: _request_data_stream,
    M.MAVLINK_MSG_ID_TIMESYNC: _timesync,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: _mission_request_list,
    M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: _unsupported_setpoint,
    M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: _unsupported_setpoint,
    M.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET: _unsupported_setpoint,
}


# ---------------------------------------------------------------- commands
def command(v, cmd: int, p: list[float], m, ls, is_int: bool = False, frame: int = 0) -> None:
    """Every command for us gets exactly one COMMAND_ACK, also when its handler fails (MAV_RESULT_FAILED)."""
    try:
        h = COMMANDS.get(cmd)
        res, follow = _flight_stack(v, cmd, p) if h is None else h(v, p, ls, is_int, frame)
    except Exception as exc:
        v.handler_error(f"command {cmd}: {type(exc).__name__}: {exc}")
        res, follow = M.MAV_RESULT_FAILED, None
    _ack(v, ls, cmd, res, m)
    if follow is not None:
        v.radio.send(ls, follow(ls.link.mav))


def _flight_stack(v, cmd: int, p: list[float]):
    """The autopilot's own commands (MAV_CMD_COMPONENT_ARM_DISARM, NAV_TAKEOFF, ...; UNSUPPORTED for the rest)."""
    res, text = v.autopilot.command(cmd, p)
    say_result(v, res, text)
    return res, None


def _finite_id_and_interval(p: list[float]) -> bool:
    return math.isfinite(p[0]) and math.isfinite(p[1])


def _cmd_set_message_interval(v, p, ls, is_int, frame):
    if not _finite_id_and_interval(p):
        return M.MAV_RESULT_DENIED, None  # a NaN/inf message id or interval is bad input, not a handler failure
    name = MSG_NAMES.get(int(p[0]))
    if name is None or name == "AUTOPILOT_VERSION" or FLAVOUR_ONLY.get(name, v.flavour) != v.flavour:
        return M.MAV_RESULT_UNSUPPORTED, None
    ls.set_rate(name, int(p[1]), v.clock.t_us)
    return M.MAV_RESULT_ACCEPTED, None


def _cmd_get_message_interval(v, p, ls, is_int, frame):
    if not _finite_id_and_interval(p):
        return M.MAV_RESULT_DENIED, None
    msg_id = int(p[0])
    name = MSG_NAMES.get(msg_id)
    if name is None:
        return M.MAV_RESULT_UNSUPPORTED, None
    s = ls.streams.get(name)
    iv = s.interval_us if (s and s.interval_us > 0) else -1
    return M.MAV_RESULT_ACCEPTED, lambda mav: mav.message_interval_encode(msg_id, iv)


def _send_message(v, msg_id: int):
    """REQUEST_MESSAGE and its older single-message commands: the message once, after the ack."""
    name = MSG_NAMES.get(msg_id)
    if name is None or FLAVOUR_ONLY.get(name, v.flavour) != v.flavour:
        return M.MAV_RESULT_UNSUPPORTED, None
    if telemetry.withheld(v, name, v.clock.t_us):
        return M.MAV_RESULT_FAILED, None  # not available yet (estimator warm-up)
    return M.MAV_RESULT_ACCEPTED, lambda mav: v.encode(name, mav)


def _cmd_request_message(v, p, ls, is_int, frame):
    if not math.isfinite(p[0]):
        return M.MAV_RESULT_DENIED, None  # a NaN/inf message id is bad input
    return _send_message(v, int(p[0]))


def _cmd_request_autopilot_capabilities(v, p, ls, is_int, frame):
    return _send_message(v, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)


def _cmd_get_home_position(v, p, ls, is_int, frame):
    return _send_message(v, M.MAVLINK_MSG_ID_HOME_POSITION)


def _cmd_do_reposition(v, p, ls, is_int, frame):
    """MAV_CMD_DO_REPOSITION (COMMAND_INT, global frame): fly to lat/lon/alt in Hold (PX4) or GUIDED (ArduPilot).
    As COMMAND_LONG the flight stack does not take it (UNSUPPORTED)."""
    if not is_int:
        return _flight_stack(v, M.MAV_CMD_DO_REPOSITION, p)
    res, text = _reposition(v, p, frame)
    say_result(v, res, text)
    return res, None


def _reposition(v, p: list[float], frame: int) -> tuple[int, str]:
    ap = v.autopilot
    if not ap.armed or v.quad.landed:
        return M.MAV_RESULT_DENIED, "Reposition denied: not flying"
    lat, lon, alt = p[4], p[5], p[6]
    h_lat, h_lon, h_alt = v.cfg.home
    cur = np.array(v.quad.position_ned, dtype=float)
    n = (lat - h_lat) * math.pi / 180 * EARTH_RADIUS_M if math.isfinite(lat) and lat != 0 else cur[0]
    e = ((lon - h_lon) * math.pi / 180 * EARTH_RADIUS_M * math.cos(math.radians(h_lat))
         if math.isfinite(lon) and lon != 0 else cur[1])
    if math.isfinite(alt):
        amsl = frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)  # else RELATIVE_ALT(_INT): above home
        d = -(alt - h_alt) if amsl else -alt
    else:
        d = cur[2]
    res, text = ap.request_mode(Mode.HOLD if v.flavour == Flavour.PX4 else Mode.GUIDED)
    if res == M.MAV_RESULT_ACCEPTED:
        ap.hold_point = np.array([n, e, d])
    return res, text


COMMANDS = {
    M.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
    M.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
    M.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_autopilot_capabilities,
    M.MAV_CMD_GET_HOME_POSITION: _cmd_get_home_position,
    M.MAV_CMD_DO_REPOSITION: _cmd_do_reposition,
}


# ---------------------------------------------------------------- replies
def say_result(v, res: int, text: str) -> None:
    if text:
        v.autopilot.say(MAV_SEVERITY_INFO if res == M.MAV_RESULT_ACCEPTED else MAV_SEVERITY_WARNING, text)


def _ack(v, ls, cmd: int, result: int, m) -> None:
    v.radio.send(ls, ls.link.mav.command_ack_encode(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))


def _param_value(v, ls, p, index: int) -> None:
    v.radio.send(ls, ls.link.mav.param_value_encode(p.name.encode(), v.params.encode(p), p.type, len(v.params), index))


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00")[0]
