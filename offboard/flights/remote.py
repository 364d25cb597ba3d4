"""MQTT commands applied to a flying agent (`offboard fly --mqtt`, `offboard demo --mqtt`): each command the
bridge validated (with ``agent.refuse_reason``) becomes the agent's run-time request, and the bridge says
whether it was applied."""

from __future__ import annotations


async def apply_mqtt_commands(bridge, agent) -> None:
    """MQTT commands (already validated by agent.refuse_reason) -> the agent's run-time requests."""
    while True:
        cmd = await bridge.commands.get()
        try:  # one command that cannot be applied must not make the later ones (hold, land) unavailable
            if cmd.kind == "reference":
                agent.request_reference(cmd.reference)
            elif cmd.kind == "land":
                agent.request_land()
            elif cmd.kind == "hold":
                agent.request_hold()
        except Exception as exc:  # noqa: BLE001
            bridge.publish_event("command_failed", id=cmd.id, command=cmd.kind, reason=f"{type(exc).__name__}: {exc}")
            continue
        bridge.publish_event("command_applied", id=cmd.id, command=cmd.kind)
