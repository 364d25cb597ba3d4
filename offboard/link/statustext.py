"""STATUSTEXT reassembly: MAVLink 2 sends a text longer than 50 characters in chunks.

Each chunk carries the message's ``id`` and its ``chunk_seq`` (0, 1, ...). ArduPilot gives a text that fits one
frame id 0; PX4 numbers every text, chunked or not, from 0 on each link: so id 0 is reassembled like any other.
A chunk shorter than 50 characters (NUL-terminated on the wire) is the last one; a text of exactly 50 characters
per chunk has no terminator, so a partial text is also completed when another text starts, or after ``max_age_s``
(wall seconds). A missing chunk is shown as "…"; a chunk seen twice counts once. Autopilots pad or end texts with
whitespace (PX4 ends its texts with a tab): stripped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

CHUNK_LEN = 50


@dataclass
class _Partial:
    severity: int
    chunks: dict = field(default_factory=dict)  # chunk_seq -> text
    last_seq: int | None = None                 # the chunk_seq of the terminating chunk, once seen
    started_s: float = 0.0


@dataclass
class Text:
    """One complete text: severity (MAV_SEVERITY) and the reassembled words."""

    severity: int
    text: str
    id: int = 0


class StatusTextAssembler:
    """Feed every STATUSTEXT of one sender; get each complete text once (``feed`` and ``expire`` return
    lists, oldest first)."""

    def __init__(self, max_age_s: float = 1.0, clock=time.monotonic):
        self.max_age_s = max_age_s
        self.clock = clock
        self._partial: dict[int, _Partial] = {}

    def feed(self, severity: int, text, id: int = 0, chunk_seq: int = 0) -> list[Text]:
        text = _as_str(text)
        now = self.clock()
        done = self.expire(now)
        p = self._partial.get(id)
        if p is not None and int(chunk_seq) in p.chunks:
            if chunk_seq or id:
                return done  # a chunk seen twice counts once
            done.append(self._finish(id))  # chunk 0 of id 0 again: a new text (id 0 is reused)
            p = None
        if p is None:
            # a new chunked text: any other partial one is over (autopilots send one text at a time)
            for other in list(self._partial):
                done.append(self._finish(other))
            p = self._partial[id] = _Partial(int(severity), started_s=now)
        p.chunks.setdefault(int(chunk_seq), text)
        if len(text) < CHUNK_LEN:
            p.last_seq = int(chunk_seq)
        if p.last_seq is not None and all(k in p.chunks for k in range(p.last_seq + 1)):
            done.append(self._finish(id))
        return done

    def expire(self, now: float | None = None) -> list[Text]:
        """Complete the partial texts older than max_age_s (a lost last chunk, or a text of exactly 50 * n)."""
        now = self.clock() if now is None else now
        return [self._finish(k) for k, p in list(self._partial.items()) if now - p.started_s >= self.max_age_s]

    def flush(self) -> list[Text]:
        return [self._finish(k) for k in list(self._partial)]

    def _finish(self, id: int) -> Text:
        p = self._partial.pop(id)
        end = max(p.chunks) if p.last_seq is None else p.last_seq
        parts = [p.chunks.get(k, "…") for k in range(end + 1)]
        return Text(p.severity, _clean("".join(parts)), id)


def _as_str(text) -> str:
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).split(b"\0", 1)[0].decode("utf-8", errors="replace")
    return str(text).split("\0", 1)[0]


def _clean(text: str) -> str:
    return text.strip()
