"""A progress bar for long work (Monte Carlo, tuning sweeps, large designs).

Drawn on stderr only when stderr is a terminal and CI is not set; silent in pipes, logs and CI.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO, TypeVar

T = TypeVar("T")


def progress_enabled(stream: TextIO | None = None) -> bool:
    """True when a bar should be drawn: stream is a TTY and neither CI nor TUBEFLIGHT_NO_PROGRESS is set."""
    stream = sys.stderr if stream is None else stream
    if os.environ.get("CI") or os.environ.get("TUBEFLIGHT_NO_PROGRESS"):
        return False
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class Progress:
    """A counter with a one-line bar: `with Progress(total, "runs") as bar: bar.update()`."""

    def __init__(self, total: int, label: str = "", stream: TextIO | None = None, enabled: bool | None = None):
        self.total = max(int(total), 0)
        self.label = label
        self.done = 0
        self.stream = sys.stderr if stream is None else stream
        self.enabled = progress_enabled(self.stream) if enabled is None else enabled
        self._t0 = time.monotonic()
        self._last_draw = 0.0

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last_draw >= 0.1 or self.done >= self.total:
            self._last_draw = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        frac = self.done / self.total if self.total else 1.0
        width = 30
        filled = int(round(frac * width))
        elapsed = now - self._t0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        self.stream.write(
            f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total}"
            f" {elapsed:5.1f}s elapsed, {eta:5.1f}s left "
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def track(items: Iterable[T], total: int | None = None, label: str = "") -> Iterator[T]:
    """Iterate over items with a progress bar (see `Progress`)."""
    if total is None:
        total = len(items)  # type: ignore[arg-type]
    with Progress(total, label) as bar:
        for item in items:
            yield item
            bar.update()
