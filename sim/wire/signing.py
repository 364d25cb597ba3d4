"""MAVLink 2 message signing for the vehicle: the key file, and the policy on top of pymavlink's signing.

Key file (`--signing-key FILE`, mode 600: a file its group or others may read or write is refused): exactly 32
bytes are the raw secret key (unless they are a line of text ending in a newline); anything else is a passphrase
(surrounding whitespace stripped) and the key is SHA-256(passphrase), as MAVProxy's `signing setup` makes it.

pymavlink does the signing (mavlink.io "Message Signing"): it signs every frame sent (link id, 48-bit timestamp in
10 us units since 2015-01-01 GMT, the first 48 bits of SHA-256(key + frame)), and on receipt checks the signature
and the timestamp of the frame's stream (link id, system, component): a replay, or a frame re-ordered behind a
newer one, is refused, and so is a new stream more than a minute behind our clock. On top, this module
- undoes what pymavlink's check leaves behind for a refused frame: it stores the timestamp before it checks the
  signature, so a forged frame stamped in the future would lock out the real sender's stream;
- keeps the outgoing timestamp on the wall clock (pymavlink only adds 1 per frame sent), so a peer that starts
  listening later never sees us "more than a minute behind";
- shares one stream table among all the vehicle's links (a frame captured on one link and replayed on another is
  a replay too);
- lets only HEARTBEAT and RADIO_STATUS come unsigned (the signing spec allows RADIO_STATUS: radios cannot sign; a
  heartbeat commands nothing); everything else unsigned, and every frame with a bad signature or a stale
  timestamp, is dropped, counted, and said in a STATUSTEXT at most once a wall second.
This module imports nothing of offboard (both ends read the same key file format).
"""

from __future__ import annotations

import hashlib
import os
import stat
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as _mavlink

MAVLINK_EPOCH_10US = 1420070400 * 100_000  # 2015-01-01T00:00:00Z in 10 us units since 1970
KEY_FILE_MAX_BYTES = 4096
ALLOW_UNSIGNED_IDS = frozenset({_mavlink.MAVLINK_MSG_ID_HEARTBEAT, _mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
REPORT_EVERY_S = 1.0  # at most one STATUSTEXT about rejections per wall second


def load_key(path: str, what: str = "--signing-key") -> bytes:
    """The key in a key file (the format in the module docstring, the same the agent reads); ValueError naming
    `what`, what is wrong with the file and the fix."""
    try:
        st = os.stat(path)
        regular, loose = stat.S_ISREG(st.st_mode), st.st_mode & 0o077
        small = regular and not loose and st.st_size <= KEY_FILE_MAX_BYTES
        data = Path(path).read_bytes() if small else b""
    except OSError as exc:
        raise ValueError(f"{what}: cannot read {path!r}: {exc.strerror}; give a key file (32 bytes or a passphrase)"
                         ) from None
    problem = ("is not a regular file" if not regular else
               f"is readable or writable by group/others (mode {stat.S_IMODE(st.st_mode):04o}); run chmod 600 {path}"
               if loose else "" if small else f"is {st.st_size} bytes; a key file holds 32 bytes or a short passphrase")
    text = data.decode("utf-8", "replace")  # a line of text ending in a newline is a passphrase, whatever its length
    is_line = text.endswith("\n") and "\ufffd" not in text and all(c.isprintable() or c in " \t\r\n" for c in text)
    if len(data) == 32 and not is_line and not problem:
        return data
    if not problem and not data.strip():
        problem = "is empty; put 32 raw bytes or a passphrase in it"
    if problem:
        raise ValueError(f"{what}: {path!r} {problem}")
    return hashlib.sha256(data.strip()).digest()


class ClockedSigning(_mavlink.MAVLinkSigning):
    """pymavlink's signing state whose outgoing `timestamp` (read for every frame sent; pymavlink adds 1 per frame)
    is never behind the wall clock: max(now, the last value pymavlink set)."""

    _ts = 0
    timestamp = property(lambda self: max(time.time_ns() // 10_000 - MAVLINK_EPOCH_10US, self._ts),
                         lambda self, value: setattr(self, "_ts", value))


class SigningGuard:
    """One key for all the vehicle's links: signs what they send, checks what they receive, counts rejections."""

    def __init__(self, key: bytes, allow_unsigned_ids=ALLOW_UNSIGNED_IDS):
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self.key = bytes(key)
        self.allow_unsigned_ids = frozenset(allow_unsigned_ids)
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}  # every link's signing state shares it
        self.accepted = 0            # signed frames with our key and a fresh timestamp
        self.unsigned_allowed = 0    # unsigned HEARTBEAT / RADIO_STATUS
        self.rejected_unsigned = 0
        self.rejected_bad_signature = 0
        self.rejected_replay = 0     # good signature, timestamp not newer than the stream's last (or too old)
        self._failed = ""
        self._reported = 0
        self._report_wall = -1e18

    @property
    def rejected(self) -> int:
        return self.rejected_unsigned + self.rejected_bad_signature + self.rejected_replay

    def attach(self, mav, link_id: int) -> None:
        """Sign everything `mav` (a pymavlink MAVLink codec) sends and check everything it parses."""
        mav.signing = s = ClockedSigning()
        s.secret_key, s.link_id, s.sign_outgoing = self.key, int(link_id) & 0xFF, True
        s.allow_unsigned_callback, s.stream_timestamps = self._allow_unsigned, self.stream_timestamps
        verify, streams = type(mav).check_signature, self.stream_timestamps  # pymavlink's own check, one table

        def check(buf, src_system: int, src_component: int) -> bool:
            stream = (buf[-13], src_system, src_component)
            before = streams.get(stream)
            if verify(mav, buf, src_system, src_component):
                self.accepted += 1
                return True
            self._failed = self._refused(buf, stream, before)
            return False

        mav.check_signature = check

    def _refused(self, buf, stream: tuple, before: int | None) -> str:
        """Why pymavlink refused a signed frame ("replay" | "bad_signature"); the stream is left as it was."""
        if self.stream_timestamps.get(stream) == before:  # refused for its timestamp, before the signature
            mine = hashlib.sha256(self.key + bytes(buf[:-6])).digest()[:6] == bytes(buf[-6:])
            return "replay" if mine else "bad_signature"
        if before is None:  # a fresh timestamp but a bad signature: pymavlink stored the timestamp, undo that
            del self.stream_timestamps[stream]
        else:
            self.stream_timestamps[stream] = before
        return "bad_signature"

    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        """pymavlink asks this for unsigned frames and for signed frames that failed `_check`."""
        failed, self._failed = self._failed, ""
        if failed == "bad_signature":
            self.rejected_bad_signature += 1
            return False
        if failed == "replay":
            self.rejected_replay += 1
            return False
        if msg_id in self.allow_unsigned_ids:
            self.unsigned_allowed += 1
            return True
        self.rejected_unsigned += 1
        return False

    def summary(self) -> str:
        return (f"signing rejected {self.rejected} (unsigned {self.rejected_unsigned}, "
                f"bad signature {self.rejected_bad_signature}, replayed {self.rejected_replay}); "
                f"accepted {self.accepted} signed, {self.unsigned_allowed} unsigned heartbeat/radio")

    def report_due(self, wall_s: float) -> str | None:
        """The STATUSTEXT to send now about new rejections (running totals), at most one per REPORT_EVERY_S."""
        n = self.rejected
        if n == self._reported or wall_s - self._report_wall < REPORT_EVERY_S:
            return None
        self._reported, self._report_wall = n, wall_s
        return (f"Signing: {n} rejected (unsig {self.rejected_unsigned} "
                f"bad {self.rejected_bad_signature} old {self.rejected_replay})")[:50]
