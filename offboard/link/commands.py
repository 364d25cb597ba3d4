"""Commands to the vehicle: COMMAND_LONG with its COMMAND_ACK (re-sent while unanswered), held for the next
control boundary when asked, and the commands a flight uses (mode, arm, takeoff, land, hold, message rates).
"""

from __future__ import annotations

import asyncio
import math
import os
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # mavutil's connections frame MAVLink 2; before mavutil is imported

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.link import modes as link_modes  # noqa: E402
from offboard.link.send import LinkSender  # noqa: E402
from offboard.link.transport import LinkError  # noqa: E402

UNSIGNED_REFUSED = ("the vehicle signs its frames (MAVLink 2 signing) and rejects unsigned ones: give "
                    "--signing-key FILE with its key")


class CommandRejected(LinkError):
    def __init__(self, command: int, result: int):
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] else str(command)
        rname = mavlink.enums["MAV_RESULT"][result].name if result in mavlink.enums["MAV_RESULT"] else str(result)
        super().__init__(f"{name} rejected by the vehicle: {rname}")
        self.command, self.result = command, result


class LinkCommands(LinkSender):
    """The command side of a Link (COMMAND_LONG / COMMAND_ACK) and the flight's commands built on it."""

    def __init__(self, url: str, **sender: Any):
        super().__init__(url, **sender)
        # defer_commands: COMMAND_LONGs wait for flush_deferred() (the agent calls it right before each
        # boundary answer, so a lockstep vehicle takes them at a boundary: reproducible runs), or at most
        # defer_max_s of wall time.
        self.defer_commands = False
        self.defer_max_s = 0.2
        self._deferred: list = []
        self._deferred_timer: asyncio.TimerHandle | None = None

    def _send_command(self, msg) -> None:
        if not self.defer_commands:
            self.mav.send(msg)
            return
        self._deferred.append(msg)
        if self._deferred_timer is None:
            self._deferred_timer = asyncio.get_running_loop().call_later(self.defer_max_s, self.flush_deferred)

    def has_deferred(self) -> bool:
        return bool(self._deferred)

    def flush_deferred(self) -> None:
        """Send the commands held for the next control boundary (see ``defer_commands``)."""
        if self._deferred_timer is not None:
            self._deferred_timer.cancel()
            self._deferred_timer = None
        msgs, self._deferred = self._deferred, []
        for m in msgs:
            self.mav.send(m)

    async def command(self, command: int, *params: float, retries: int = 4, timeout_s: float = 1.0,
                      allow_denied: bool = False, retry_rejected: bool = True) -> int:
        """COMMAND_LONG with ACK handling: re-sent (confirmation + 1) when unanswered or temporarily
        rejected; returns the MAV_RESULT. Raises CommandRejected on denial/failure, LinkError on silence."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        v = self.vehicle
        result = None
        for attempt in range(retries + 1):
            fut = asyncio.get_running_loop().create_future()
            self._acks[command] = fut
            self._send_command(self.mav.command_long_encode(v.system, v.component, command, attempt, *p))
            try:
                async with asyncio.timeout(timeout_s):
                    result = await fut
            except TimeoutError:
                continue
            finally:
                if self._acks.get(command) is fut:
                    del self._acks[command]
            if result == mavlink.MAV_RESULT_ACCEPTED:
                return result
            if result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and retry_rejected:
                await asyncio.sleep(0.2)
                continue
            if allow_denied:
                return result
            raise CommandRejected(command, result)
        if result is not None:
            raise CommandRejected(command, result)
        name = mavlink.enums["MAV_CMD"][command].name if command in mavlink.enums["MAV_CMD"] else str(command)
        if self.signing is None and v.signs:
            raise LinkError(f"{name}: no COMMAND_ACK: {UNSIGNED_REFUSED}")
        raise LinkError(f"{name}: no COMMAND_ACK from the vehicle after {retries + 1} tries")

    async def command_once(self, command: int, *params: float, retries: int = 4, timeout_s: float = 1.0) -> int:
        """COMMAND_LONG re-sent only while unanswered; returns the vehicle's MAV_RESULT, whatever it is (the
        caller decides whether and when to try again). Raises LinkError when it never answers."""
        return await self.command(command, *params, retries=retries, timeout_s=timeout_s, allow_denied=True,
                                  retry_rejected=False)

    def mode_command(self, name: str) -> tuple:
        """(MAV_CMD_DO_SET_MODE, params) for a mode name of this vehicle's autopilot (ValueError if unknown)."""
        return link_modes.mode_command(self.vehicle.autopilot, name)

    def in_mode(self, name: str) -> bool:
        """The last heartbeat shows mode ``name`` (PX4 names as in mavutil.px4_map and HOLD, ArduCopter as in
        mavutil.mode_mapping_acm)."""
        return link_modes.in_mode(self.vehicle.autopilot, self.vehicle.custom_mode, name)

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL; False (not an exception) when the vehicle refuses."""
        interval_us = -1 if rate_hz <= 0 else int(round(1e6 / rate_hz))
        try:
            await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us, retries=2, timeout_s=0.5)
            return True
        except LinkError:
            return False

    async def default_message_interval(self, msg_id: int) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL with interval 0: the stream at the vehicle's default rate again."""
        try:
            await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 0, retries=2, timeout_s=0.5)
            return True
        except LinkError:
            return False

    async def set_mode(self, name: str) -> None:
        """Switch flight mode by name: PX4 (OFFBOARD, HOLD, LAND, ...) or ArduCopter (GUIDED, BRAKE, LAND, ...)."""
        command, params = self.mode_command(name)
        await self.command(command, *params)

    async def arm(self, arm: bool = True) -> None:
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    async def takeoff(self, height_m: float, home_amsl_m: float | None = None) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``height_m`` above home. PX4 takes an AMSL altitude (param 7), so
        ``home_amsl_m`` is added when known; ArduPilot takes the height above home."""
        if self.vehicle.autopilot == "ardupilot":
            alt = height_m
        else:
            alt = (home_amsl_m + height_m) if home_amsl_m is not None else math.nan
        await self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)

    async def land(self) -> None:
        await self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

    async def hold(self) -> None:
        """PX4: HOLD (AUTO_LOITER); ArduPilot: BRAKE."""
        await self.set_mode("BRAKE" if self.vehicle.autopilot == "ardupilot" else "HOLD")
