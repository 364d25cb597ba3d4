"""MAVLink 2 message signing for the agent's link: the key file, and the policy on top of pymavlink's signing.

Key file (`--signing-key FILE`, mode 600: a file its group or others may read or write is refused): exactly 32
bytes are the raw secret key (unless they are a line of text ending in a newline); anything else is a passphrase
(surrounding whitespace stripped) and the key is SHA-256(passphrase), as MAVProxy's `signing setup` and
QGroundControl make it.

pymavlink signs every frame the link sends and checks every signed frame it receives (the signature, and a
timestamp newer than the last one of the frame's stream (link id, system, component), or for a new stream at most
a minute behind our clock). On top, this module
- undoes what pymavlink's check leaves behind for a refused frame: it stores the timestamp before it checks the
  signature, so a forged frame stamped in the future would lock out the vehicle's real stream;
- keeps the outgoing timestamp on the wall clock (pymavlink only adds 1 per frame sent), so a vehicle that starts
  listening later never sees us "more than a minute behind";
- accepts unsigned frames (the agent still signs all it sends, so it flies an unsigned vehicle too) unless
  `require_signing`, then only RADIO_STATUS (the signing spec allows it: radios cannot sign); a frame with a bad
  signature or a stale timestamp is always dropped; drops are counted (`counters()`), and an unsigned or badly
  signed autopilot HEARTBEAT makes offboard.link.connection refuse the vehicle before arming.
This module imports nothing of sim (both ends read the same key file format).
"""

from __future__ import annotations

import hashlib
import os
import stat
import time

from pymavlink.dialects.v20 import ardupilotmega as _mavlink

from offboard.errors import ConfigError

MAVLINK_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
MAVLINK_EPOCH_10US = MAVLINK_EPOCH_UNIX_S * 100_000
KEY_FILE_MAX_BYTES = 4096
REQUIRED_ALLOW_UNSIGNED_IDS = frozenset({_mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


def signing_timestamp(unix_s: float | None = None) -> int:
    """Wall time (default now) -> MAVLink signing timestamp (10 us units since 2015-01-01 GMT)."""
    if unix_s is None:
        return time.time_ns() // 10_000 - MAVLINK_EPOCH_10US
    return int((unix_s - MAVLINK_EPOCH_UNIX_S) * 100_000)


def load_key(path: str | os.PathLike[str], what: str = "--signing-key") -> bytes:
    """Read a key file (see the module docstring); ValueError naming `what` and the fix when it is unusable."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{what}: {path!r} is not a regular file")
        if st.st_mode & 0o077:
            raise ConfigError(f"{what}: {path!r} is readable or writable by group/others (mode "
                              f"{stat.S_IMODE(st.st_mode):04o}); run chmod 600 {path}")
        if st.st_size > KEY_FILE_MAX_BYTES:
            raise ConfigError(f"{what}: {path!r} is {st.st_size} bytes; a key file holds 32 bytes or a short "
                              "passphrase")
        with open(path, "rb") as f:
            data = f.read(KEY_FILE_MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{what}: cannot read {path!r}: {exc.strerror}; give a key file (32 bytes or a passphrase)"
                          ) from None
    try:
        line = data.decode("utf-8")  # a line of text ending in a newline is a passphrase, whatever its length
        raw = not (line.endswith("\n") and all(ch.isprintable() or ch in " \t\r\n" for ch in line))
    except UnicodeDecodeError:
        raw = True
    if len(data) == 32 and raw:
        return data
    if not data.strip():
        raise ConfigError(f"{what}: {path!r} is empty; put 32 raw bytes or a passphrase in it")
    return hashlib.sha256(data.strip()).digest()


class ClockedSigning(_mavlink.MAVLinkSigning):
    """pymavlink's signing state; its outgoing `timestamp` never falls behind the wall clock."""

    _ts = 0

    @property
    def timestamp(self) -> int:
        now = time.time_ns() // 10_000 - MAVLINK_EPOCH_10US  # signing_timestamp(), inline: read every frame
        return now if now > self._ts else self._ts

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._ts = value


class SigningGuard:
    """The link's key: signs what it sends, checks what it receives (pymavlink), counts what it drops."""

    def __init__(self, key: bytes, require_signing: bool = False):
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self.key = bytes(key)
        self.require_signing = bool(require_signing)
        self.accepted = 0            # signed frames with our key and a fresh timestamp
        self.unsigned_accepted = 0
        self.dropped_unsigned = 0
        self.dropped_bad_signature = 0
        self.dropped_replay = 0      # good signature, timestamp not newer than the stream's last (or too old)
        self.last_drop = ""          # "unsigned" | "bad_signature" | "replay" for the frame just dropped
        self._why = ""               # why pymavlink refused the signed frame it is about to ask us about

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
        mav.signing = s = ClockedSigning()
        s.secret_key, s.link_id, s.sign_outgoing = self.key, int(link_id) & 0xFF, True
        s.allow_unsigned_callback = self._allow_unsigned
        verify, streams = type(mav).check_signature, s.stream_timestamps  # pymavlink's own check, its own table

        def check(buf, src_system: int, src_component: int) -> bool:
            stream = (buf[-13], src_system, src_component)
            before = streams.get(stream)
            if verify(mav, buf, src_system, src_component):
                self.accepted += 1
                return True
            self._why = self._refused(buf, streams, stream, before)
            return False

        mav.check_signature = check

    def _refused(self, buf, streams: dict, stream: tuple, before: int | None) -> str:
        """Why pymavlink refused a signed frame ("replay" | "bad_signature"); the stream is left as it was."""
        if streams.get(stream) == before:  # refused for its timestamp, before the signature was looked at
            mine = hashlib.sha256(self.key + bytes(buf[:-6])).digest()[:6] == bytes(buf[-6:])
            return "replay" if mine else "bad_signature"
        if before is None:  # a fresh timestamp but a bad signature: pymavlink stored the timestamp, undo that
            del streams[stream]
        else:
            streams[stream] = before
        return "bad_signature"

    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        """pymavlink asks this for unsigned frames and for signed frames that the check refused."""
        why, self._why = self._why, ""
        if why == "bad_signature":
            self.dropped_bad_signature += 1
        elif why == "replay":
            self.dropped_replay += 1
        elif not self.require_signing or msg_id in REQUIRED_ALLOW_UNSIGNED_IDS:
            self.unsigned_accepted += 1
            return True
        else:
            self.dropped_unsigned += 1
            why = "unsigned"
        self.last_drop = why
        return False
