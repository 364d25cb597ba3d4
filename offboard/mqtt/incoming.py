"""What the MQTT bridge does with what it receives: each command checked (structure, retain flag, repeated
``id``, the caller's validator, room in the queue), queued when accepted and always answered on
``<base>/cmd/ack``; our own status read back as ``offline`` while connected is put right.
"""

from __future__ import annotations

import asyncio
import time

from offboard.mqtt.commands import Command, CommandError, parse_command
from offboard.mqtt.session import STATUS_OFFLINE, STATUS_ONLINE, MqttSession, log
from offboard.mqtt.telemetry import encode


class MqttIncoming(MqttSession):
    """The receiving side of an MqttBridge: commands and the status read-back."""

    async def _handle(self, client, message) -> None:
        topic = str(message.topic)
        if topic == self.topics.status:
            await self._reassert_online(client, message.payload)
            return
        kind = topic.rsplit("/", 1)[-1]
        accepted, reason, cid, command = False, None, None, None
        try:
            raw = message.payload if isinstance(message.payload, (bytes, bytearray)) else \
                str(message.payload if message.payload is not None else "").encode()
            command = parse_command(kind, bytes(raw))
            cid = command.id
            if message.retain:
                raise CommandError("retained commands are refused (they would replay on every "
                                   "reconnect); publish without the retain flag")
        except (CommandError, UnicodeDecodeError) as exc:
            reason = str(exc)
            cid = cid if cid is not None else getattr(exc, "id", None)  # the sender's id, when it could be read
            command = None
        if command is not None:
            key = (kind, cid) if cid is not None else None
            if key is not None and key in self._seen_ids:
                accepted, reason = self._seen_ids[key]
                await self._ack(client, kind, cid, accepted, reason, duplicate=True)
                return
            reason = await self._validate(command)
            if reason is None:
                try:
                    self.commands.put_nowait(command)
                    accepted = True
                except asyncio.QueueFull:
                    reason = f"busy: {self.commands.qsize()} commands waiting; try again"
            if key is not None and accepted:  # only accepted ids: a refused one may be sent again
                self._seen_ids[key] = (accepted, reason)
                while len(self._seen_ids) > 128:
                    self._seen_ids.popitem(last=False)
        if accepted:
            self.stats.commands_accepted += 1
        else:
            self.stats.commands_refused += 1
        await self._ack(client, kind, cid, accepted, reason)

    async def _reassert_online(self, client, payload) -> None:
        """Our own status read back as "offline" while connected (an old connection's will that the
        broker fired late, after our "online"): publish "online" again, at most once a second."""
        if payload not in (STATUS_OFFLINE, STATUS_OFFLINE.encode()) or self._stopping:
            return
        now = time.monotonic()
        if now - self._last_reassert < 1.0:
            return
        self._last_reassert = now
        log.info("mqtt: status read back as offline while connected; publishing online again")
        await self._send_later(client, self.topics.status, STATUS_ONLINE, qos=1, retain=True)

    async def _validate(self, command: Command) -> str | None:
        if self.validator is None:
            return None
        try:
            verdict = self.validator(command)
            if asyncio.iscoroutine(verdict) or isinstance(verdict, asyncio.Future):
                verdict = await verdict
        except ValueError as exc:  # includes ConfigError
            return str(exc) or exc.__class__.__name__
        except Exception as exc:  # noqa: BLE001 - a validator bug refuses the command, never kills us
            log.exception("mqtt: validator failed on %s", command.kind)
            return f"validator error: {exc.__class__.__name__}: {exc}"
        if verdict is None or verdict is True:
            return None
        return "refused by the validator" if verdict is False else str(verdict)

    async def _ack(self, client, kind: str, cid: str | None, accepted: bool, reason: str | None,
                   duplicate: bool = False) -> None:
        msg = {"id": cid, "command": kind, "accepted": accepted, "reason": reason, "time": time.time()}
        if duplicate:
            msg["duplicate"] = True
        await self._send_later(client, self.topics.ack, encode(msg), qos=1)
