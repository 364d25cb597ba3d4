"""The impairment model of the UDP fault-injection proxy (offboard.netem.proxy): what happens to the datagrams of one
direction (`Impairment`: loss, delay and jitter, duplication, reordering, corruption, timed partitions, each
checked on construction), the per-direction `Counters`, and the address helpers (`resolve_ipv4`,
`parse_hostport`). The proxy loop that applies them is `offboard.netem.UdpProxy`.
"""

from __future__ import annotations

import dataclasses
import math
import socket
from collections.abc import Iterable
from dataclasses import dataclass

from offboard.errors import ConfigError

DIRECTIONS = ("forward", "reverse")


@dataclass(frozen=True)
class Impairment:
    """What happens to the datagrams of one direction. Probabilities in [0, 1], times in seconds."""

    loss: float = 0.0  # probability that a datagram is dropped
    delay_s: float = 0.0  # mean added one-way delay
    jitter_s: float = 0.0  # the delay is uniform in [delay_s - jitter_s, delay_s + jitter_s], >= 0
    duplicate: float = 0.0  # probability that a datagram is sent twice (each copy delayed on its own)
    reorder: float = 0.0  # probability that a datagram is held back by reorder_delay_s more
    reorder_delay_s: float = 0.02
    corrupt: float = 0.0  # probability that corrupt_bits random bits of a datagram are flipped
    corrupt_bits: int = 1
    partitions: tuple[tuple[float, float], ...] = ()  # (start_s, end_s) from proxy start: drop all
    partition_every_s: float | None = None  # repeat the partition windows with this period

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ConfigError(f"{name}: {v!r} must be a probability in [0, 1] (e.g. 0.1 or 10%)")
        for name in ("delay_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 3600.0):
                raise ConfigError(f"{name}: {v!r} must be a time in seconds in [0, 3600] (e.g. 0.02 or 20ms)")
        if not (isinstance(self.corrupt_bits, int) and 1 <= self.corrupt_bits <= 64):
            raise ConfigError(f"corrupt_bits: {self.corrupt_bits!r} must be an integer in 1..64")
        windows = tuple((float(a), float(b)) for a, b in self.partitions)
        for a, b in windows:
            if not (math.isfinite(a) and math.isfinite(b) and 0.0 <= a < b):
                raise ConfigError(f"partition: ({a}, {b}) must satisfy 0 <= start < end (seconds from start)")
        object.__setattr__(self, "partitions", windows)
        if self.partition_every_s is not None:
            p = self.partition_every_s
            if not (isinstance(p, (int, float)) and math.isfinite(p) and p > 0):
                raise ConfigError("partition_every_s: must be a positive period in seconds")
            if not windows:
                raise ConfigError("partition_every_s: give the window(s) to repeat with --partition START:LENGTH")
            if max(b for _, b in windows) > p:
                raise ConfigError("partition_every_s: the partition windows must end within one period")

    @property
    def is_clean(self) -> bool:
        return self == Impairment()

    def in_partition(self, t_s: float) -> bool:
        """True when time t_s (seconds since the proxy started) falls in a partition window."""
        if self.partition_every_s:
            t_s = math.fmod(t_s, self.partition_every_s)
        return any(a <= t_s < b for a, b in self.partitions)

    def describe(self) -> str:
        parts = []
        if self.loss:
            parts.append(f"loss {self.loss:.3g}")
        if self.delay_s or self.jitter_s:
            parts.append(f"delay {self.delay_s * 1e3:.4g}±{self.jitter_s * 1e3:.4g} ms")
        if self.duplicate:
            parts.append(f"duplicate {self.duplicate:.3g}")
        if self.reorder:
            parts.append(f"reorder {self.reorder:.3g} (+{self.reorder_delay_s * 1e3:.4g} ms)")
        if self.corrupt:
            parts.append(f"corrupt {self.corrupt:.3g} ({self.corrupt_bits} bit)")
        if self.partitions:
            w = ", ".join(f"{a:g}-{b:g} s" for a, b in self.partitions)
            parts.append(f"partition {w}" + (f" every {self.partition_every_s:g} s" if self.partition_every_s else ""))
        return ", ".join(parts) or "clean"


@dataclass
class Counters:
    """Per-direction counters. received + duplicated == dropped_* + sent + send_errors + cancelled."""

    received: int = 0
    sent: int = 0  # datagrams handed to the kernel, duplicates included
    dropped_loss: int = 0
    dropped_partition: int = 0
    dropped_overflow: int = 0  # too many datagrams in flight (max_in_flight)
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    send_errors: int = 0
    cancelled: int = 0  # still delayed when the proxy stopped
    bytes_received: int = 0
    bytes_sent: int = 0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def resolve_ipv4(host: str, port: int, what: str) -> tuple[str, int]:
    """(ip, port) for an IPv4 host name or address; ConfigError when it does not resolve."""
    if not (isinstance(port, int) and 0 <= port <= 65535):
        raise ConfigError(f"{what}: port {port!r} must be in 0..65535")
    try:
        infos = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ConfigError(f"{what}: cannot resolve {host!r} ({exc}); give an IPv4 address like 127.0.0.1") from None
    return str(infos[0][4][0]), port


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """'HOST:PORT' -> (host, port); ConfigError when malformed."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{what}: {text!r} must be HOST:PORT, e.g. 127.0.0.1:14540")
    return host, int(port)


def partitions_from(specs: Iterable[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    """[(start_s, length_s), ...] -> ((start_s, end_s), ...)."""
    return tuple((float(a), float(a) + float(n)) for a, n in specs)
