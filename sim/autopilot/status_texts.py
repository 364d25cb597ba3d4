"""The autopilot's STATUSTEXTs: the queue of texts to send (the vehicle sends and empties it, sim/wire/telemetry.py
`send_texts`) and the rate limit of the ones that repeat (rejections, the lockstep's misses)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Event:
    """A STATUSTEXT to send."""

    severity: int
    text: str


class StatusTexts:
    """Texts queued for sending (`queue`), and when each rate-limited kind was last said."""

    def __init__(self) -> None:
        self.queue: list[Event] = []
        self._last_said_us: dict[str, int] = {}

    def say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (cut to 50 characters or sent in chunks when sent)."""
        self.queue.append(Event(severity, text[:200]))

    def say_limited(self, key: str, severity: int, text: str, now_us: int, every_s: float = 2.0) -> None:
        """Queue it unless a text of the same kind (`key`) was said less than every_s ago (sim time)."""
        last = self._last_said_us.get(key)
        if last is None or now_us - last >= every_s * 1e6:
            self._last_said_us[key] = now_us
            self.say(severity, text)
