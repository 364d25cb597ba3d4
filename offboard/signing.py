"""MAVLink 2 message signing for the agent's link: the key file, and a guard that checks every signed frame.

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
A frame with a bad signature or a stale timestamp is always dropped (counted). Unsigned frames: accepted
(the agent still signs all it sends, so it flies an unsigned vehicle too) unless `require_signing`, then only
RADIO_STATUS may come unsigned (the signing spec allows it: radios cannot sign); every other unsigned frame is
dropped and counted, and an unsigned or badly signed autopilot HEARTBEAT makes offboard.link refuse the
vehicle before arming.

Sending: all frames are signed; the outgoing timestamp follows the wall clock (never below it, +1 per frame
as pymavlink does), so a peer that starts listening later never sees us "more than a minute behind".
This module imports nothing of sim (sim/signing.py is the vehicle's twin, with the same format).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import time

from pymavlink.dialects.v20 import ardupilotmega as _mavlink

from offboard.errors import ConfigError

MAVLINK_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
NEW_STREAM_MAX_BEHIND = 60 * 100_000  # 1 minute in 10 us units
KEY_FILE_MAX_BYTES = 4096
REQUIRED_ALLOW_UNSIGNED_IDS = frozenset({_mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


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
    """Read a key file (see the module docstring); ConfigError naming `what` and the fix when it is unusable."""
    try:
        return _load_key(path, what)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _load_key(path: str, what: str) -> bytes:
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
    """The link's key: signs what it sends, checks what it receives, counts what it drops."""

    def __init__(self, key: bytes, require_signing: bool = False):
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self.key = bytes(key)
        self.require_signing = bool(require_signing)
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}
        self.accepted = 0            # signed frames with our key and a fresh timestamp
        self.unsigned_accepted = 0
        self.dropped_unsigned = 0
        self.dropped_bad_signature = 0
        self.dropped_replay = 0      # good signature, timestamp not newer than the stream's last (or too old)
        self.last_drop = ""          # "unsigned" | "bad_signature" | "replay" for the frame just dropped
        self._failed = ""

    @property
    def dropped(self) -> int:
        return self.dropped_unsigned + self.dropped_bad_signature + self.dropped_replay

    def counters(self) -> dict:
        return {"signing_accepted": self.accepted, "signing_unsigned_accepted": self.unsigned_accepted,
                "signing_dropped_unsigned": self.dropped_unsigned,
                "signing_dropped_bad_signature": self.dropped_bad_signature,
                "signing_dropped_replay": self.dropped_replay}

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
            self.dropped_bad_signature += 1
        elif failed == "replay":
            self.dropped_replay += 1
        elif not self.require_signing or msg_id in REQUIRED_ALLOW_UNSIGNED_IDS:
            self.unsigned_accepted += 1
            return True
        else:
            self.dropped_unsigned += 1
            failed = "unsigned"
        self.last_drop = failed
        return False
