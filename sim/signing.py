"""MAVLink 2 message signing for the vehicle: the key file, and a guard that checks every signed frame.

Key file (`--signing-key FILE`): exactly 32 bytes are the raw secret key (unless they are a line of text
ending in a newline); anything else is a passphrase (surrounding whitespace and the trailing newline stripped)
and the key is SHA-256(passphrase), as MAVProxy's `signing setup` and QGroundControl make it. A file that its group or others may read (mode & 0o077) is
refused: the key is the only thing that tells our frames from anyone's.

Frames (mavlink.io "Message Signing"): a signed frame carries link id (8 bits), timestamp (48 bits, 10 us
units since 2015-01-01 GMT) and the first 48 bits of SHA-256(key + frame up to the timestamp). The guard
accepts a signed frame when
  the signature matches our key (checked FIRST: a forged frame never moves any stream's timestamp), and
  its timestamp is newer than the last accepted one of its stream (link id, system, component): a replay,
  or a frame re-ordered behind a newer one, is rejected; a stream not seen before is accepted when its
  timestamp is at most 1 minute behind our own clock.
The stream table is shared by all of the vehicle's links, so a frame captured on one link and replayed on
another is a replay too. Unsigned frames are accepted only for HEARTBEAT and RADIO_STATUS (the signing spec
lets a system accept RADIO_STATUS unsigned: radios cannot sign; a heartbeat commands nothing). Everything
else unsigned (setpoints, commands, parameter reads and writes, stream requests, TIMESYNC, ...) and every
frame with a bad signature (of any type) is dropped and counted.

Sending: all frames are signed; the outgoing timestamp follows the wall clock (never below it, +1 per frame
as pymavlink does), so a peer that starts listening later never sees us "more than a minute behind".
This module imports nothing of offboard (offboard/signing.py is the agent's twin, with the same format).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import time

from pymavlink.dialects.v20 import ardupilotmega as _mavlink

MAVLINK_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
NEW_STREAM_MAX_BEHIND = 60 * 100_000  # 1 minute in 10 us units
KEY_FILE_MAX_BYTES = 4096
ALLOW_UNSIGNED_IDS = frozenset({_mavlink.MAVLINK_MSG_ID_HEARTBEAT, _mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
REPORT_EVERY_S = 1.0  # at most one STATUSTEXT about rejections per wall second


def signing_timestamp(unix_s: float | None = None) -> int:
    """Wall time -> MAVLink signing timestamp (10 us units since 2015-01-01 GMT)."""
    t = time.time() if unix_s is None else unix_s
    return int((t - MAVLINK_EPOCH_UNIX_S) * 100_000)


def _is_text_line(data: bytes) -> bool:
    """A passphrase line: UTF-8 text ending in a newline, no control characters but whitespace."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return text.endswith("\n") and all(ch.isprintable() or ch in " \t\r\n" for ch in text)


def key_from_bytes(data: bytes) -> bytes:
    """The key file's content -> the 32-byte secret: 32 bytes as they are, else SHA-256 of the passphrase."""
    if len(data) == 32 and not _is_text_line(data):
        return bytes(data)
    phrase = data.strip()
    if not phrase:
        raise ValueError("is empty; put 32 raw bytes or a passphrase in it")
    return hashlib.sha256(phrase).digest()


def load_key(path: str, what: str = "--signing-key") -> bytes:
    """Read a key file (see the module docstring); ValueError naming `what` and the fix when it is unusable."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ValueError(f"{what}: cannot read {path!r}: {exc.strerror}; give a key file (32 bytes or a passphrase)") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{what}: {path!r} is not a regular file")
    if st.st_mode & 0o077:
        raise ValueError(f"{what}: {path!r} is readable or writable by group/others (mode {stat.S_IMODE(st.st_mode):04o}); "
                         f"run chmod 600 {path}")
    if st.st_size > KEY_FILE_MAX_BYTES:
        raise ValueError(f"{what}: {path!r} is {st.st_size} bytes; a key file holds 32 bytes or a short passphrase")
    try:
        with open(path, "rb") as f:
            data = f.read(KEY_FILE_MAX_BYTES + 1)
    except OSError as exc:
        raise ValueError(f"{what}: cannot read {path!r}: {exc.strerror}") from None
    try:
        return key_from_bytes(data)
    except ValueError as exc:
        raise ValueError(f"{what}: {path!r} {exc}") from None


class ClockedSigning(_mavlink.MAVLinkSigning):
    """pymavlink's signing state whose outgoing `timestamp` never falls behind the wall clock."""

    def __init__(self) -> None:
        self._ts = 0
        super().__init__()

    @property
    def timestamp(self) -> int:
        now = signing_timestamp()
        if now > self._ts:
            self._ts = now
        return self._ts

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._ts = int(value)


class SigningGuard:
    """One key for all the vehicle's links: signs what they send, checks what they receive, counts rejections."""

    def __init__(self, key: bytes, allow_unsigned_ids=ALLOW_UNSIGNED_IDS):
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self.key = bytes(key)
        self.allow_unsigned_ids = frozenset(allow_unsigned_ids)
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}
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
        s = ClockedSigning()
        s.secret_key = self.key
        s.link_id = int(link_id) & 0xFF
        s.sign_outgoing = True
        s.allow_unsigned_callback = self._allow_unsigned
        mav.signing = s
        mav.check_signature = lambda msgbuf, src_system, src_component: self._check(mav, msgbuf, src_system, src_component)

    def _check(self, mav, msgbuf, src_system: int, src_component: int) -> bool:
        """Signature first, then the stream's timestamp (pymavlink's own order lets a forgery move it)."""
        sig = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(sig, bytes(msgbuf[-6:])):
            self._failed = "bad_signature"
            return False
        link_id = msgbuf[-13]
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        key = (link_id, src_system, src_component)
        last = self.stream_timestamps.get(key)
        if last is not None:
            if ts <= last:
                self._failed = "replay"
                return False
        elif ts + NEW_STREAM_MAX_BEHIND < mav.signing.timestamp:
            self._failed = "replay"
            return False
        self.stream_timestamps[key] = ts
        if ts > mav.signing.timestamp:
            mav.signing.timestamp = ts
        self.accepted += 1
        return True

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
