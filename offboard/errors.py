"""The project's error kinds, all under one root, ``TubeflightError``:

  ConfigError       bad configuration or arguments (also a ValueError); the CLI prints one line and exits 2
  FlightRefused     a ConfigError raised before arming: the flight cannot start safely (offboard.agent)
  LinkError         (offboard.link.connection) the MAVLink link or the vehicle did not do what was asked
  CommandError      (offboard.mqtt.commands) a bad MQTT command (also a ValueError); answered, never raised into
                    the flight
  ExcitationFailed  (offboard.identify.excite) the excitation flight of `offboard identify --connect` did not complete

``except TubeflightError`` catches every failure the project itself reports; anything else is a bug.
"""


class TubeflightError(Exception):
    """The root of every error kind the project raises on purpose (its message is one line for the operator)."""


class ConfigError(TubeflightError, ValueError):
    """Bad configuration or arguments: one clear line naming the field and the fix; the CLI exits 2."""


class FlightRefused(ConfigError):
    """The flight cannot start safely (e.g. x0 outside X_N, a start point too far away); raised before arming."""
