"""Decoding the vehicle's datagrams on the receive path, faster than pymavlink's byte-by-byte parser and exactly alike.

pymavlink's `parse_buffer` walks a byte buffer frame by frame and decodes each frame through general code (header
unpacking, the signing checks, array and string handling), about half of an agent's CPU on a PX4 link's ~100
frames a second. A UDP datagram from an autopilot is nearly always a run of whole, unsigned MAVLink 2 frames, and
most of them (LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED, HEARTBEAT, TIMESYNC, ...) have fixed fields only.
`FrameDecoder.decode` splits such a datagram on the frames' own lengths, checks each CRC (with the message's CRC
extra, as pymavlink does), unpacks the fixed-field ones with the message's own struct and builds pymavlink's own
message object with the same attributes (`_header`, `_msgbuf`, `_payload`, `_crc`, `_signed`); a frame with
arrays or strings goes to pymavlink's `decode`.

Anything else returns None, and the caller hands the whole datagram to pymavlink's parser as before, so that what is
malformed is reported exactly as pymavlink reports it: bytes that are not a run of whole frames, a MAVLink 1 or
signed frame, unknown incompatibility flags, an unknown message id, a bad CRC, or bytes left in the parser from
an earlier datagram. Signing links never come here (the caller checks).
"""

from __future__ import annotations

import os
import struct
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import fastcrc  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

_mcrf4xx = fastcrc.crc16.mcrf4xx
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, msgid low 16, msgid high 8
_CRC = struct.Struct("<H")
_V2 = mavlink.PROTOCOL_MARKER_V2


class _Kind:
    """What decoding one message id takes: its class, payload struct and field order (None: pymavlink's decode)."""

    __slots__ = ("cls", "unpacker", "size", "orders", "crc_extra")

    def __init__(self, cls: Any):
        self.cls = cls
        self.crc_extra = bytes((cls.crc_extra,))
        fixed = sum(cls.lengths) == len(cls.lengths) and not any(c in cls.unpacker.format for c in "sc")
        self.unpacker = cls.unpacker if fixed else None
        self.size = cls.unpacker.size
        self.orders = tuple(cls.orders)


_KINDS: dict[int, _Kind] = {}


def _kind(msg_id: int) -> _Kind | None:
    k = _KINDS.get(msg_id)
    if k is None:
        cls = mavlink.mavlink_map.get(msg_id)
        if cls is None:
            return None
        k = _KINDS[msg_id] = _Kind(cls)
    return k


class FrameDecoder:
    """Decodes whole unsigned MAVLink 2 frames with pymavlink's message classes; see the module docstring."""

    def __init__(self, mav: Any):
        self.mav = mav  # the link's codec: its decode() for the frames with arrays or strings
        self.fast = 0   # frames decoded here (statistics)

    def decode(self, data: bytes) -> list | None:
        """The messages of a datagram that is a run of whole, valid, unsigned MAVLink 2 frames; else None."""
        n = len(data)
        if n < 12 or data[0] != _V2 or self.mav.buf_len() != 0:
            return None
        out = []
        i = 0
        while i < n:
            if n - i < 12 or data[i] != _V2:
                return None
            _, plen, incompat, compat, seq, src, comp, lo, hi = _HEADER.unpack_from(data, i)
            if incompat:
                return None  # signed, or flags this decoder does not know: pymavlink says why
            end = i + 12 + plen
            if end > n:
                return None
            msg_id = lo | (hi << 16)
            kind = _kind(msg_id)
            if kind is None:
                return None
            frame = data[i:end]
            crc = _CRC.unpack_from(frame, 10 + plen)[0]
            if crc != _mcrf4xx(kind.crc_extra, _mcrf4xx(frame[1:10 + plen], 0xFFFF)):
                return None
            if kind.unpacker is None:
                try:
                    m = self.mav.decode(bytearray(frame))
                except mavlink.MAVError:
                    return None
            else:
                payload = frame[10:10 + plen]
                if plen < kind.size:
                    payload += bytes(kind.size - plen)  # MAVLink 2 trims trailing zeros
                t = kind.unpacker.unpack(payload[:kind.size])
                m = kind.cls(*[t[o] for o in kind.orders])
                m._signed = False
                m._msgbuf = bytearray(frame)
                m._payload = bytearray(frame[6:10 + plen])  # (pymavlink's own offset, kept alike)
                m._crc = crc
                m._header = mavlink.MAVLink_header(msg_id, incompat, compat, plen, seq, src, comp)
                self.fast += 1
            out.append(m)
            i = end
        return out
