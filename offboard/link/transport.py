"""The byte pipe to the vehicle: connection strings, and the UDP, TCP or serial transport that carries the frames.

Connection strings (as PX4/ArduPilot tools spell them):
  udpin:HOST:PORT    listen on HOST:PORT, answer whoever sends (default udpin:0.0.0.0:14540, PX4 SITL offboard)
  udpout:HOST:PORT   send to HOST:PORT from an ephemeral port (a heartbeat goes out at once so we are heard)
  tcp:HOST:PORT      TCP client (ArduPilot SITL: tcp:127.0.0.1:5760)
  DEV,BAUD           serial device, e.g. /dev/ttyACM0,921600 (also serial:DEV:BAUD)

Every frame sent is written to the tlog (if one is given); the bytes received go to ``_on_bytes``
(LinkReceiver parses them). udpin answers the address the vehicle's frames come from.
"""

from __future__ import annotations

import asyncio
import collections
import errno
import os
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # mavutil's connections frame MAVLink 2; before mavutil is imported

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from offboard.errors import ConfigError, TubeflightError  # noqa: E402


class LinkError(TubeflightError, RuntimeError):
    """The link could not do what was asked (no heartbeat, command rejected or unanswered)."""


def parse_url(url: str) -> tuple[str, str, int]:
    """A connection string -> (kind, host-or-device, port-or-baud). Raises ConfigError when malformed."""
    u = url.strip()
    hint = "use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or DEV,BAUD"
    if "," in u and not u.startswith(("udp", "tcp")):
        dev, _, baud = u.rpartition(",")
        if dev.startswith("serial:"):
            dev = dev[len("serial:"):]
        try:
            return "serial", dev, int(baud)
        except ValueError:
            raise ConfigError(f"--connect: bad baud rate in {url!r}; {hint}") from None
    kind, sep, rest = u.partition(":")
    if not sep:
        raise ConfigError(f"--connect: {url!r} is not a connection string; {hint}")
    if kind == "serial":
        dev, _, baud = rest.rpartition(":")
        try:
            return "serial", dev, int(baud)
        except ValueError:
            raise ConfigError(f"--connect: bad baud rate in {url!r}; {hint}") from None
    if kind == "udp":
        kind = "udpin"
    if kind not in ("udpin", "udpout", "tcp"):
        raise ConfigError(f"--connect: unknown scheme {kind!r} in {url!r}; {hint}")
    host, _, port = rest.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(f"--connect: bad port in {url!r}; {hint}") from None
    if not host or not 0 < p < 65536:
        raise ConfigError(f"--connect: need HOST:PORT in {url!r}; {hint}")
    return kind, host, p


class _Wire:
    """The file-like object pymavlink's codec writes packed frames to: sends, and logs to the tlog."""

    __slots__ = ("link",)

    def __init__(self, link: LinkTransport):
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link._write(buf)


# udpin: seconds of silence from the vehicle's address after which another address may take over as the
# vehicle (a restarted vehicle or a re-routed radio link); until then other addresses are dropped.
PEER_TAKEOVER_SILENCE_S = 2.0

class _Udp(asyncio.DatagramProtocol):
    def __init__(self, link):
        self.link = link

    def datagram_received(self, data, addr):
        link = self.link
        now = time.monotonic()
        if not link._fixed_peer and link._peer is not None and addr != link._peer \
                and now - link._peer_rx_s < PEER_TAKEOVER_SILENCE_S:
            # udpin: once the vehicle's address is known, frames from any other address are not the vehicle's,
            # whatever ids they claim (a spoofed HEARTBEAT must not end a flight); counted, dropped
            link.counters["other_address"] += 1
            return
        if link._on_bytes(data) and not link._fixed_peer and link._peer != addr:
            # udpin: answer the address the vehicle's frames come from (never an address that only sent junk
            # or another system's traffic); a new address takes over only after the old one fell silent
            first = link._peer is None
            link._peer = addr
            if first:
                link.send_heartbeat()  # be known to the vehicle at once
        if addr == link._peer:
            link._peer_rx_s = now

    def error_received(self, exc):
        self.link.counters["io_errors"] += 1


class _Tcp(asyncio.Protocol):
    def __init__(self, link):
        self.link = link

    def data_received(self, data):
        self.link._on_bytes(data)

    def connection_lost(self, exc):
        self.link.closed_by_peer = True
        self.link._queue.put_nowait(None)


class LinkTransport:
    """The transport under a Link: opens, writes and closes the connection string's socket or device."""

    def __init__(self, url: str, *, tlog=None, source_system: int = 255,
                 source_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER, signing_key: bytes | None = None,
                 require_signing: bool = False):
        self.url = url
        self.kind, self.host, self.port = parse_url(url)
        self.tlog = tlog
        self.mav = mavlink.MAVLink(_Wire(self), srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        if require_signing and signing_key is None:
            raise ConfigError("--require-signing: needs the key; give --signing-key FILE")
        self.signing = None  # offboard.link.signing.SigningGuard when a key is given
        if signing_key is not None:
            from offboard.link.signing import SigningGuard

            self.signing = SigningGuard(signing_key, require_signing=require_signing)
            self.signing.attach(self.mav, link_id=0)
        self.counters: collections.Counter[str] = collections.Counter()
        self.connect_wait_s = 0.0  # tcp: keep trying a refused connection this long (wall s)
        self.closed_by_peer = False
        self.last_tx_ns = 0  # perf_counter_ns when the last frame was handed to the transport
        self._queue: asyncio.Queue = asyncio.Queue()  # the messages received (None: a stream closed)
        self._transport: Any = None  # an asyncio.DatagramTransport (udp) or an asyncio.Transport (tcp)
        self._peer: tuple[str, int] | None = None
        self._peer_rx_s = 0.0  # monotonic time of the last datagram from the udpin peer
        self._fixed_peer = False
        self._serial_fd: int | None = None

    def _on_bytes(self, data: bytes) -> bool:
        """Parse incoming bytes (LinkReceiver does); True if they carried a frame from the vehicle."""
        raise NotImplementedError

    async def _open_transport(self) -> None:
        loop = asyncio.get_running_loop()
        if self.kind == "udpin":
            try:
                self._transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Udp(self), local_addr=(self.host, self.port))
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise
                from offboard.processes.children import port_in_use_message

                raise LinkError(f"cannot listen: {port_in_use_message('udp', self.host, self.port)}; stop it or "
                                "choose another port (udpin:HOST:PORT)") from None
        elif self.kind == "udpout":
            self._peer = (self.host, self.port)
            self._fixed_peer = True
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), remote_addr=(self.host, self.port))
        elif self.kind == "tcp":
            deadline = time.monotonic() + self.connect_wait_s  # a SITL started just before may not listen yet
            while True:
                try:
                    self._transport, _ = await loop.create_connection(lambda: _Tcp(self), self.host, self.port)
                    break
                except OSError as exc:
                    if exc.errno != errno.ECONNREFUSED or time.monotonic() >= deadline:
                        raise LinkError(f"cannot connect to {self.url}: {exc}; is the vehicle/SITL running?") from None
                    await asyncio.sleep(0.25)
        else:
            self._open_serial(loop)

    def _open_serial(self, loop) -> None:
        import termios
        import tty

        try:
            fd = os.open(self.host, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkError(f"cannot open serial device {self.host}: {exc}") from None
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        speed = getattr(termios, f"B{self.port}", None)
        if speed is None:
            os.close(fd)
            raise ConfigError(f"--connect: unsupported baud rate {self.port}")
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        self._serial_fd = fd

        def readable():
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                return
            except OSError:
                self.counters["io_errors"] += 1
                return
            self._on_bytes(data)

        loop.add_reader(fd, readable)

    def _close_transport(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._serial_fd is not None:
            asyncio.get_running_loop().remove_reader(self._serial_fd)
            os.close(self._serial_fd)
            self._serial_fd = None

    def _write(self, buf: bytes) -> None:
        """Send one packed frame; the tlog gets exactly the frames that went out."""
        if self.kind in ("udpin", "udpout"):
            if self._peer is None or self._transport is None:
                self.counters["unsent_no_peer"] += 1
                return
            self.last_tx_ns = time.perf_counter_ns()  # the frame is handed to the kernel now
            self._transport.sendto(buf, self._peer)
        elif self.kind == "tcp":
            if self._transport is None or self._transport.is_closing():
                self.counters["unsent_closed"] += 1
                return
            self.last_tx_ns = time.perf_counter_ns()
            self._transport.write(buf)
        else:
            try:
                self.last_tx_ns = time.perf_counter_ns()
                if self._serial_fd is None:  # closed: counted like a failed write
                    raise OSError("the serial port is closed")
                os.write(self._serial_fd, buf)
            except (OSError, TypeError):
                self.counters["io_errors"] += 1
                return
        if self.tlog is not None:
            self.tlog.write(buf)
        self.counters["sent"] += 1
