"""MAVLink 2 I/O for the vehicle: UDP and TCP endpoints with pymavlink's codec, STATUSTEXT chunking, geodesy.

Links (each with its own codec, so its own sequence numbers, and its own stream rates in sim/wire/streams.py):
  UdpLink   binds `listen` and sends every packet to the configured `remote` (as PX4 SITL does: it does
            NOT reply to whatever address a packet came from; the peers seen are recorded in `peers`).
  TcpServer listens (ArduPilot SITL's 5760 style) and makes a TcpLink per accepted client.
All sockets are non-blocking; `fileno()` lets the app select() on them. Loopback by default.

Ids: system id (1 + instance), component id 1 (MAV_COMP_ID_AUTOPILOT1).
"""

from __future__ import annotations

import errno
import math
import os
import socket
import struct
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing; before pymavlink is imported

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402  (superset of common.xml)

from sim.wire.ports import bind_or_say  # noqa: E402

MAVLink = mavlink2.MAVLink
_mcrf4xx: Callable[[bytes, int], int] | None
try:
    import fastcrc

    _mcrf4xx = fastcrc.crc16.mcrf4xx
except ImportError:  # pragma: no cover - fastcrc is a dependency
    _mcrf4xx = None
mavlink = mavlink2  # enums and message classes

_SOFT_ERRNOS = {errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED, errno.ENETUNREACH, errno.EHOSTUNREACH,
                errno.EINTR, errno.ENOBUFS, errno.EPERM}


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """'HOST:PORT' (or ':PORT' / 'PORT', host 127.0.0.1) -> (host, port); ValueError names the option."""
    text = str(text).strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"{what}: {text!r} is not HOST:PORT; give e.g. 127.0.0.1:14580") from None
    if not 0 < p < 65536:
        raise ValueError(f"{what}: port {p} out of range 1..65535")
    return host, p


def _capture_payload(mav, crc_extra, payload, force_mavlink1=False):
    return crc_extra, payload


_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def pack_v2(msg, mav) -> bytes:
    """The MAVLink 2 frame of msg (unsigned), as pymavlink's msg.pack(mav) makes it, without its per-call
    header object: the message's own pack() serialises the payload (field order, arrays, extensions) and
    this frames it (trailing-zero truncation, header with mav.seq and the source ids, CRC-16/MCRF4XX with
    the message's crc_extra). Falls back to pymavlink when signing is on."""
    if _mcrf4xx is None or mav.signing.sign_outgoing:
        return msg.pack(mav)
    msg._pack = _capture_payload  # instance attribute: msg.pack() hands us (crc_extra, payload)
    try:
        crc_extra, payload = msg.pack(mav)
    finally:
        del msg._pack
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    msg_id = msg._header.msgId  # (not msg.id: STATUSTEXT has a field named id)
    frame = _HEADER.pack(253, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF,
                         msg_id >> 16) + payload[:plen]
    crc = _mcrf4xx(bytes((crc_extra,)), _mcrf4xx(frame[1:], 0xFFFF))
    return frame + _CRC.pack(crc)


class Link:
    """One MAVLink channel: a codec plus counters. Subclasses do the socket work."""

    def __init__(self, name: str, system_id: int, component_id: int = 1):
        self.name = name
        self.mav = MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.sent = 0
        self.received = 0
        self.bad = 0
        self.send_errors = 0
        self.closed = False

    def _parse(self, data: bytes) -> list:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # a malformed packet must never take the vehicle down
            self.bad += 1
            self._reset_parser()
            return []
        out = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad += 1
            else:
                out.append(m)
        self.received += len(out)
        return out

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def send(self, msg) -> None:
        mav = self.mav
        try:
            buf = pack_v2(msg, mav)
        except Exception:
            self.send_errors += 1
            return
        mav.seq = (mav.seq + 1) % 256  # per-link sequence number (lets peers count lost packets)
        mav.total_packets_sent += 1
        self.send_bytes(buf)

    def send_bytes(self, buf: bytes) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def receive(self) -> list:  # pragma: no cover - abstract
        raise NotImplementedError

    def fileno(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError


class UdpLink(Link):
    """A UDP MAVLink link bound to `listen`, sending to `remote` (PX4 SITL style)."""

    def __init__(self, name: str, listen: tuple[str, int], remote: tuple[str, int], system_id: int,
                 component_id: int = 1):
        super().__init__(name, system_id, component_id)
        self.listen = listen
        self.remote = remote
        self.peers: set[tuple[str, int]] = set()
        # no SO_REUSEADDR: two vehicles on one port is an error
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError:
            pass
        bind_or_say(self.sock, "udp", listen)
        self.sock.setblocking(False)
        self.listen = self.sock.getsockname()[:2]

    def fileno(self) -> int:
        return self.sock.fileno()

    def send_bytes(self, buf: bytes) -> None:
        try:
            self.sock.sendto(buf, self.remote)
            self.sent += 1
        except OSError as exc:
            self.send_errors += 1
            if exc.errno not in _SOFT_ERRNOS:
                raise

    def receive(self) -> list:
        out = []
        for _ in range(256):
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            except OSError as exc:  # e.g. ICMP port unreachable reported on a later recv
                if exc.errno in _SOFT_ERRNOS:
                    continue
                raise
            self.peers.add(addr[:2])
            # a MAVLink frame never spans datagrams: start each datagram with an empty parser buffer, so a
            # truncated frame cannot swallow the next good one
            self._reset_parser()
            out.extend(self._parse(data))
        return out

    def close(self) -> None:
        self.closed = True
        self.sock.close()


class TcpLink(Link):
    """One accepted TCP client."""

    def __init__(self, name: str, sock: socket.socket, system_id: int, component_id: int = 1):
        super().__init__(name, system_id, component_id)
        self.sock = sock
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._out = bytearray()

    def fileno(self) -> int:
        return self.sock.fileno()

    def send_bytes(self, buf: bytes) -> None:
        if self.closed:
            return
        self._out += buf
        if len(self._out) > (1 << 20):  # a client that does not read: drop its backlog
            self._out = bytearray(buf)
            self.send_errors += 1
        self.flush()

    def flush(self) -> None:
        while self._out and not self.closed:
            try:
                n = self.sock.send(self._out)
            except BlockingIOError:
                return
            except OSError:
                self.close()
                return
            del self._out[:n]
            self.sent += 1

    def receive(self) -> list:
        out = []
        while not self.closed:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                break
            except OSError:
                self.close()
                break
            if not data:
                self.close()
                break
            out.extend(self._parse(data))
        return out

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.sock.close()
            except OSError:
                pass


class TcpServer:
    """A listening TCP socket; `accept()` returns new TcpLinks."""

    def __init__(self, listen: tuple[str, int], system_id: int, component_id: int = 1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        bind_or_say(self.sock, "tcp", listen)
        self.sock.listen(4)
        self.sock.setblocking(False)
        self.listen = self.sock.getsockname()[:2]
        self.system_id = system_id
        self.component_id = component_id
        self._n = 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def accept(self) -> list[TcpLink]:
        links = []
        while True:
            try:
                s, addr = self.sock.accept()
            except (BlockingIOError, OSError):
                break
            self._n += 1
            links.append(TcpLink(f"tcp{self._n}", s, self.system_id, self.component_id))
        return links

    def close(self) -> None:
        self.sock.close()


STATUSTEXT_LEN = 50  # bytes of text in one STATUSTEXT


def statustext_chunks(text: bytes, flavour: str) -> list[tuple[bytes, int]]:
    """(text, chunk_seq) pieces of a STATUSTEXT as the autopilot sends them (the caller sets the id).

    PX4: 50-byte pieces until the text ends; a text of exactly 50 (or 100, ...) bytes ends without an empty
    piece. ArduPilot: one piece for <= 50 bytes (id 0); longer texts go on while the remainder before a piece was
    >= 50 bytes, so a multiple of 50 ends with an empty piece. A piece shorter than 50 bytes (NUL-padded on the
    wire) is the last one either way."""
    n = STATUSTEXT_LEN
    if flavour == "px4":
        out, seq = [], 0
        while text:
            out.append((text[:n], seq))
            if len(text) <= n:
                break
            text, seq = text[n:], seq + 1
        return out
    if len(text) <= n:
        return [(text, 0)]
    out = []
    for seq in range(256):
        out.append((text[:n], seq))
        if len(text) < n:
            break
        text = text[n:]
    return out


# ------------------------------------------------------------------ geodesy (the telemetry's global positions)
EARTH_RADIUS_M = 6378137.0


def ned_to_geodetic(home_lat_deg: float, home_lon_deg: float, home_alt_m: float, ned) -> tuple[float, float, float]:
    """Flat-earth NED (about home) -> (lat deg, lon deg, alt m AMSL); fine within a few km."""
    n, e, d = float(ned[0]), float(ned[1]), float(ned[2])
    lat = home_lat_deg + math.degrees(n / EARTH_RADIUS_M)
    lon = home_lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))))
    return lat, lon, home_alt_m - d
