"""The MQTT bridge of the agent: JSON telemetry out, validated commands in, never blocking the control loop.

Its job: one broker session per flight (offboard.mqtt.bridge says the topics and the broker URL), with commands
checked before they reach the agent. aiomqtt is loaded only when a bridge connects (the `mqtt` extra).

May import: offboard.errors, and the agent's run-time command API only through the callables it is given.
Imported by: offboard.commands (fly, demo).
"""

from offboard.mqtt.bridge import (
    BridgeStats,
    Command,
    CommandError,
    MqttBridge,
    MqttConfig,
    Validator,
    add_mqtt_arguments,
    config_from_args,
    encode,
    parse_command,
    state_message,
    to_jsonable,
)

__all__ = ["BridgeStats", "Command", "CommandError", "MqttBridge", "MqttConfig", "Validator", "add_mqtt_arguments",
           "config_from_args", "encode", "parse_command", "state_message", "to_jsonable"]
