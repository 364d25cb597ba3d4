"""Where the MQTT bridge connects and on which topics: the broker URL and TLS settings (MqttConfig), the
``--mqtt`` command-line options, and the topic names under ``<prefix>/<vehicle>`` (Topics). The URL forms and
the topics are described in offboard/mqtt/bridge.py.
"""

from __future__ import annotations

import argparse
import math
import os
import ssl
import urllib.parse
from dataclasses import dataclass, field

from offboard.errors import ConfigError

DEFAULT_PREFIX = "tubeflight"
DEFAULT_VEHICLE = "uav1"


def _check_topic_level(name: str, value: str, *, allow_slash: bool) -> None:
    bad = [c for c in "+#\0" if c in value]
    if not value or bad or (not allow_slash and "/" in value) or value.startswith("/") or value.endswith("/"):
        raise ConfigError(
            f"{name}: {value!r} is not a valid MQTT topic {'prefix' if allow_slash else 'level'}; "
            f"use letters, digits, '-', '_'{' and inner /' if allow_slash else ''} (no + # or empty)"
        )


@dataclass(frozen=True)
class MqttConfig:
    """Where and how to reach the broker. Build it with `from_url` (or `config_from_args`)."""

    host: str
    port: int = 1883
    prefix: str = DEFAULT_PREFIX
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    tls_insecure: bool = False  # skip the server hostname check (self-signed test brokers); still encrypted
    keepalive_s: int = 5  # the broker fires the last will after ~1.5x this much silence
    client_id: str | None = None

    @classmethod
    def from_url(cls, url: str, *, ca_file: str | None = None, cert_file: str | None = None,
                 key_file: str | None = None, tls_insecure: bool = False, password_file: str | None = None,
                 keepalive_s: int = 5, client_id: str | None = None) -> MqttConfig:
        """Parse ``mqtt://[user:pass@]HOST[:PORT][/prefix]`` or ``mqtts://...``; ConfigError when wrong."""
        parts = urllib.parse.urlsplit(url.strip())
        scheme = parts.scheme.lower()
        if scheme not in ("mqtt", "mqtts"):
            raise ConfigError(f"--mqtt: {url!r} must start with mqtt:// or mqtts:// "
                              "(e.g. mqtt://127.0.0.1:1883/tubeflight)")
        tls = scheme == "mqtts"
        try:
            host, port = parts.hostname, parts.port
        except ValueError:
            raise ConfigError(f"--mqtt: port in {_redact(url)!r} is not a number in 1..65535") from None
        if not host:
            raise ConfigError(f"--mqtt: {_redact(url)!r} has no host; write mqtt://HOST:PORT")
        if port is None:
            port = 8883 if tls else 1883
        if parts.query or parts.fragment:
            raise ConfigError("--mqtt: query strings are not supported; use the --mqtt-* options")
        prefix = parts.path.strip("/") or DEFAULT_PREFIX
        _check_topic_level("--mqtt prefix", prefix, allow_slash=True)
        username = urllib.parse.unquote(parts.username) if parts.username else None
        password = urllib.parse.unquote(parts.password) if parts.password is not None else None
        if password_file:
            if password is not None:
                raise ConfigError("--mqtt-password-file: the URL already has a password; give only one")
            try:
                password = open(password_file, encoding="utf-8").read().rstrip("\r\n")
            except OSError as exc:
                raise ConfigError(f"--mqtt-password-file: cannot read {password_file}: {exc.strerror}") from None
        if password is not None and username is None:
            raise ConfigError("--mqtt: a password needs a user name: mqtt://USER:PASS@HOST:PORT")
        if not tls and (ca_file or cert_file or key_file or tls_insecure):
            raise ConfigError("--mqtt-ca/--mqtt-cert/--mqtt-key/--mqtt-insecure need TLS: "
                              "write the URL as mqtts://HOST:PORT")
        if key_file and not cert_file:
            raise ConfigError("--mqtt-key: a client key needs its certificate; add --mqtt-cert FILE")
        for name, path in (("--mqtt-ca", ca_file), ("--mqtt-cert", cert_file), ("--mqtt-key", key_file)):
            if path and not os.path.isfile(path):
                raise ConfigError(f"{name}: {path} is not a readable file; give the PEM file's path")
        if not 1 <= int(keepalive_s) <= 65535:
            raise ConfigError("keepalive_s: must be 1..65535 seconds")
        return cls(host=host, port=port, prefix=prefix, username=username, password=password, tls=tls,
                   ca_file=ca_file, cert_file=cert_file, key_file=key_file, tls_insecure=tls_insecure,
                   keepalive_s=int(keepalive_s), client_id=client_id)

    @property
    def url(self) -> str:
        """The broker URL with any password hidden (fit for logs)."""
        user = f"{urllib.parse.quote(self.username, safe='')}{':***' if self.password else ''}@" \
            if self.username else ""
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{self.host}:{self.port}/{self.prefix}"

    def ssl_context(self) -> ssl.SSLContext | None:
        """The TLS context for mqtts:// (None for mqtt://); ConfigError when a certificate is unusable."""
        if not self.tls:
            return None
        try:
            ctx = ssl.create_default_context(cafile=self.ca_file)
            if self.cert_file:
                ctx.load_cert_chain(self.cert_file, self.key_file)
        except (ssl.SSLError, OSError) as exc:
            raise ConfigError(f"--mqtt-ca/--mqtt-cert/--mqtt-key: cannot load: {exc}; "
                              "give PEM files (certificate, matching key)") from None
        if self.tls_insecure:
            ctx.check_hostname = False
        return ctx


def _redact(url: str) -> str:
    parts = urllib.parse.urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@")
    return urllib.parse.urlunsplit(parts._replace(netloc=netloc))


def add_mqtt_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the --mqtt options (for `fly`, `demo`, `sim`); read them back with `config_from_args`."""
    g = parser.add_argument_group("MQTT (telemetry and commands; needs tubeflight[mqtt])")
    g.add_argument("--mqtt", metavar="URL", default=None,
                   help="broker: mqtt://[user:pass@]HOST:PORT[/prefix] or mqtts://... for TLS "
                        f"(prefix default {DEFAULT_PREFIX})")
    g.add_argument("--mqtt-vehicle", metavar="NAME", default=DEFAULT_VEHICLE,
                   help=f"vehicle name in the topics <prefix>/NAME/... (default {DEFAULT_VEHICLE})")
    g.add_argument("--mqtt-rate", metavar="HZ", type=float, default=10.0,
                   help="telemetry rate on <prefix>/NAME/state (default 10)")
    g.add_argument("--mqtt-ca", metavar="FILE", default=None,
                   help="mqtts: CA certificate (PEM) that signed the broker's certificate (default: system CAs)")
    g.add_argument("--mqtt-cert", metavar="FILE", default=None, help="mqtts: client certificate (PEM)")
    g.add_argument("--mqtt-key", metavar="FILE", default=None, help="mqtts: client private key (PEM)")
    g.add_argument("--mqtt-insecure", action="store_true",
                   help="mqtts: do not check the broker's host name (still encrypted; for test brokers)")
    g.add_argument("--mqtt-password-file", metavar="FILE", default=None,
                   help="read the broker password from FILE instead of the URL")


def config_from_args(args: argparse.Namespace) -> MqttConfig | None:
    """The MqttConfig from `add_mqtt_arguments` options, or None when --mqtt was not given."""
    if not getattr(args, "mqtt", None):
        return None
    rate = getattr(args, "mqtt_rate", 10.0)
    if not (math.isfinite(rate) and 0 < rate <= 1000):
        raise ConfigError("--mqtt-rate: must be a rate in Hz in (0, 1000], e.g. 10")
    _check_topic_level("--mqtt-vehicle", getattr(args, "mqtt_vehicle", DEFAULT_VEHICLE), allow_slash=False)
    return MqttConfig.from_url(args.mqtt, ca_file=args.mqtt_ca, cert_file=args.mqtt_cert,
                               key_file=args.mqtt_key, tls_insecure=args.mqtt_insecure,
                               password_file=args.mqtt_password_file)


@dataclass(frozen=True)
class Topics:
    """The topic names under ``base`` = ``<prefix>/<vehicle>``."""

    base: str

    @property
    def state(self) -> str:
        return f"{self.base}/state"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    @property
    def ack(self) -> str:
        return f"{self.base}/cmd/ack"

    def cmd(self, kind: str) -> str:
        return f"{self.base}/cmd/{kind}"

