"""VehicleIdentity: who a vehicle is, as its own messages say, and the parameters that shape its response.

A tube is certified on the vehicle it was identified on: the same autopilot, system id and board (the
AUTOPILOT_VERSION uid), the same firmware, the same airframe, and the same values of the parameters that shape
how the vehicle follows an acceleration setpoint (its attitude and velocity loops, its acceleration and tilt
limits, the estimator's sources). ``read_identity`` asks the vehicle for them over the link, before a flight:
MAV_CMD_REQUEST_MESSAGE for AUTOPILOT_VERSION, then PARAM_REQUEST_READ for each parameter of its flavour
(``RESPONSE_PARAMETERS``). A parameter the vehicle does not have is left out; one it does not answer is too,
and said (``missing``).

``read_identity`` runs before the agent's reader, and does not answer TIMESYNC: a lockstep vehicle's clock then
waits, as it does for a ground station that has not started yet, and the flight starts at the same vehicle time
whatever the identity cost. ``identity_in_flight`` asks the same from a running mission.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from offboard.vocab import Autopilot

if TYPE_CHECKING:
    from offboard.link.connection import Link

# the parameters that shape how the vehicle follows an acceleration setpoint, per autopilot; the airframe's
# parameters are here too (the airframe text comes from them)
RESPONSE_PARAMETERS: dict[str, tuple[str, ...]] = {
    Autopilot.PX4: ("SYS_AUTOSTART", "MPC_ACC_HOR", "MPC_ACC_HOR_MAX", "MPC_ACC_UP_MAX", "MPC_ACC_DOWN_MAX",
                    "MPC_JERK_MAX", "MPC_TILTMAX_AIR", "MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_Z_P",
                    "MPC_Z_VEL_P_ACC", "MC_ROLL_P", "MC_PITCH_P", "MC_ROLLRATE_P", "MC_PITCHRATE_P",
                    "EKF2_GPS_CTRL", "EKF2_EV_CTRL", "EKF2_HGT_REF", "EKF2_EV_DELAY"),
    Autopilot.ARDUPILOT: ("FRAME_CLASS", "FRAME_TYPE", "ANGLE_MAX", "ATC_ANG_RLL_P", "ATC_ANG_PIT_P",
                          "ATC_RAT_RLL_P", "ATC_RAT_PIT_P", "ATC_ACCEL_R_MAX", "ATC_ACCEL_P_MAX", "PSC_POSXY_P",
                          "PSC_VELXY_P", "PSC_ACCZ_P", "PSC_POSZ_P", "PSC_VELZ_P", "EK3_SRC1_POSXY",
                          "EK3_SRC1_VELXY", "EK3_SRC1_POSZ", "VISO_TYPE"),
}
AIRFRAME_PARAMETERS = {Autopilot.PX4: ("SYS_AUTOSTART",), Autopilot.ARDUPILOT: ("FRAME_CLASS", "FRAME_TYPE")}
_FIRMWARE_TYPES = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}


def firmware_text(flight_sw_version: int) -> str:
    """AUTOPILOT_VERSION.flight_sw_version (major, minor, patch, type bytes) -> "1.15.2" (or "1.15.2-dev")."""
    v = int(flight_sw_version)
    major, minor, patch, kind = (v >> 24) & 0xFF, (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF
    tail = "" if kind == 255 else f"-{_FIRMWARE_TYPES.get(kind, kind)}"
    return f"{major}.{minor}.{patch}{tail}"


@dataclass
class VehicleIdentity:
    """Who the vehicle is (its HEARTBEAT, AUTOPILOT_VERSION and parameters)."""

    autopilot: str
    system_id: int
    uid: int = 0                      # AUTOPILOT_VERSION.uid (0: the vehicle gives none)
    firmware: str = ""                # "1.15.2"; "" when AUTOPILOT_VERSION did not come
    airframe: str = ""                # "SYS_AUTOSTART 10040", "FRAME_CLASS 1 FRAME_TYPE 1"
    parameters: dict[str, float] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)  # asked, not answered

    def as_vehicle_section(self, calibrated: str, made_by: str) -> dict[str, Any]:
        """The [vehicle] section of a profile made on this vehicle."""
        out: dict[str, Any] = {"autopilot": self.autopilot, "system_id": self.system_id}
        if self.uid:
            out["uid"] = f"{self.uid:016x}"  # hex text: a uid may not fit TOML's signed 64-bit integers
        out.update(firmware=self.firmware, airframe=self.airframe, calibrated=calibrated, made_by=made_by,
                   parameters=dict(self.parameters))
        return out

    def describe(self) -> str:
        bits = [f"{self.autopilot} system {self.system_id}"]
        if self.firmware:
            bits.append(f"firmware {self.firmware}")
        if self.airframe:
            bits.append(self.airframe)
        if self.uid:
            bits.append(f"uid {self.uid:016x}")
        return ", ".join(bits)


def identity_from_status(vehicle, names: tuple[str, ...] = ()) -> VehicleIdentity:
    """The identity as the link's VehicleStatus holds it now (after read_identity asked, or from a tlog's)."""
    ver = vehicle.version or {}
    params = {n: float(vehicle.params[n]) for n in names if n in vehicle.params}
    frame = AIRFRAME_PARAMETERS.get(vehicle.autopilot, ())
    airframe = " ".join(f"{n} {params[n]:g}" for n in frame if n in params)
    return VehicleIdentity(autopilot=vehicle.autopilot, system_id=int(vehicle.system), uid=int(ver.get("uid", 0)),
                           firmware=firmware_text(ver["flight_sw_version"]) if "flight_sw_version" in ver else "",
                           airframe=airframe, parameters=params,
                           missing=[n for n in names if n not in vehicle.params])


class IdentityRequest:
    """The requests for a vehicle's identity: ``send_all_unanswered()`` asks for AUTOPILOT_VERSION and each
    parameter not answered yet (a round; the callers make at most three, against a lossy link). The answers land
    in the link's VehicleStatus."""

    def __init__(self, link: Link):
        self.link = link
        v = link.vehicle
        self.names = RESPONSE_PARAMETERS.get(v.autopilot, ())
        v.version = None
        for n in self.names:
            v.params.pop(n, None)

    def _ask(self, key: str) -> None:
        v, mav = self.link.vehicle, self.link.mav
        if key == "":
            self.link.send(mav.command_long_encode(v.system, v.component, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                   mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
        else:
            self.link.send(mav.param_request_read_encode(v.system, v.component, key.encode(), -1))

    def answered(self, key: str) -> bool:
        v = self.link.vehicle
        return v.version is not None if key == "" else key in v.params

    def done(self) -> bool:
        """Every request answered."""
        return all(self.answered(k) for k in ("", *self.names))

    def send_all_unanswered(self) -> None:
        for k in ("", *self.names):
            if not self.answered(k):
                self._ask(k)

    def identity(self) -> VehicleIdentity:
        return identity_from_status(self.link.vehicle, self.names)


async def read_identity(link: Link, rounds: int = 3, round_s: float = 0.5) -> VehicleIdentity:
    """Ask the vehicle (heartbeat already in) who it is: ``rounds`` rounds of the unanswered requests, ``round_s``
    of wall time each. Reads (and drops) the link's messages meanwhile, so call it before an agent's reader runs
    on the link."""
    req = IdentityRequest(link)
    for _ in range(rounds):
        req.send_all_unanswered()
        end = time.monotonic() + round_s
        while not req.done() and time.monotonic() < end:
            try:
                async with asyncio.timeout(0.05):
                    m = await link.recv()
            except TimeoutError:
                continue
            while m is not None:  # the link filled VehicleStatus; nothing else is wanted before the flight
                m = link.recv_nowait()
        if req.done():
            break
    return req.identity()


async def identity_in_flight(agent, rounds: int = 3, round_s: float = 0.7) -> VehicleIdentity:
    """The same, from a mission while the agent's reader runs: every request sent, then ``round_s`` of VEHICLE
    time, what is unanswered sent again, ``rounds`` times. Paced by the vehicle's clock, so that a lockstep
    flight goes on at the same vehicle time whatever the replies cost (it stays reproducible)."""
    req = IdentityRequest(agent.link)
    for _ in range(rounds):
        req.send_all_unanswered()
        await agent.vehicle_sleep(round_s)
        if req.done():
            break
    return req.identity()
