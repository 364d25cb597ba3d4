"""The MAVLink 2 link to one vehicle: asyncio transports with pymavlink's codec.

``Link(url)`` is built in layers, one module each:

  transport  connection strings (udpin:, udpout:, tcp:, DEV,BAUD) and the UDP/TCP/serial transport;
             every frame sent and received is written to the tlog (if one is given)
  receive    incoming frames -> ``link.vehicle`` (a VehicleStatus), COMMAND_ACKs, ``await link.recv()``;
             corrupt, foreign or badly signed traffic dropped and counted (``link.counters``)
  send       our HEARTBEAT, TIMESYNC requests and replies, the NED setpoints
  commands   COMMAND_LONG with ACK handling, and mode, arm, takeoff, land, hold
  modes      PX4 and ArduCopter flight modes by name
  stats      loss, latency and the vehicle's clock (``link.stats``)

Signing (``signing_key``, offboard/link/signing.py): every frame sent is MAVLink 2 signed; received frames with a
bad signature or a replayed/stale timestamp are dropped, and with ``require_signing`` an autopilot whose
HEARTBEAT is unsigned or signed with another key is refused by ``wait_heartbeat`` (LinkError, before anything
is armed).
"""

from __future__ import annotations

import asyncio

from offboard.link.commands import CommandRejected, LinkCommands, mavlink
from offboard.link.receive import VehicleStatus
from offboard.link.stats import LinkStats
from offboard.link.transport import LinkError, parse_url

__all__ = ["CommandRejected", "Link", "LinkError", "LinkStats", "VehicleStatus", "parse_url"]


class Link(LinkCommands):
    """One MAVLink 2 connection to one vehicle (system found from its autopilot heartbeat, component 1)."""

    def __init__(self, url: str = "udpin:0.0.0.0:14540", *, tlog=None, source_system: int = 255,
                 source_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER, heartbeat_hz: float = 1.0,
                 target_system: int | None = None, signing_key: bytes | None = None, require_signing: bool = False):
        super().__init__(url, tlog=tlog, source_system=source_system, source_component=source_component,
                         heartbeat_hz=heartbeat_hz, target_system=target_system, signing_key=signing_key,
                         require_signing=require_signing)

    async def open(self) -> None:
        self._heartbeat_seen = asyncio.Event()
        await self._open_transport()
        self._hb_task = asyncio.create_task(self._heartbeat_loop(), name="link-heartbeat")
        self._probe_task = asyncio.create_task(self._probe_loop(), name="link-timesync-probe")
        if self.kind in ("udpout", "tcp", "serial"):
            self.send_heartbeat()

    async def close(self) -> None:
        self.defer_commands = False
        self.flush_deferred()
        if self._hb_task is not None:
            self._hb_task.cancel()
            try:
                await self._hb_task
            except asyncio.CancelledError:
                pass
            self._hb_task = None
        if self._probe_task is not None:
            self._probe_task.cancel()
            await asyncio.gather(self._probe_task, return_exceptions=True)
            self._probe_task = None
        self._close_transport()
        if self.tlog is not None:
            self.tlog.flush()

    async def __aenter__(self):
        await self.open()
        return self

    async def __aexit__(self, *exc):
        await self.close()

