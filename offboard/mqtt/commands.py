"""Commands received over MQTT (``<base>/cmd/reference``, ``hold``, ``land``): the payload decoded and
checked for structure (`parse_command` -> `Command`, or `CommandError` with the reason for ``cmd/ack``).
Whether a well-formed command may be flown is the caller's validator's question, not this module's.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any

from offboard.errors import TubeflightError

COMMAND_KINDS = ("reference", "hold", "land")
MAX_COMMAND_BYTES = 4096


@dataclass(frozen=True)
class Command:
    """A command received on <base>/cmd/<kind>, after structural checks (not yet the validator's)."""

    kind: str  # "reference" | "hold" | "land"
    id: str | None  # the sender's id, echoed in the ack (None when not given)
    reference: tuple[float, float, float] | None  # kind "reference": (x, y, z) paper axes, z up, metres
    payload: Mapping[str, Any]  # the JSON object as received ({} when empty)
    received_s: float  # time.monotonic() at arrival


Validator = Callable[[Command], "str | None | Awaitable[str | None]"]


class CommandError(TubeflightError, ValueError):
    """A malformed command payload (the reason goes to cmd/ack, with ``id`` when the payload had one)."""

    def __init__(self, reason: str, id: str | None = None):
        super().__init__(reason)
        self.id = id


def _command_id(data: Any) -> str | None:
    """The id of a decoded payload when it is a string or an integer (else None)."""
    cid = data.get("id") if isinstance(data, dict) else None
    if isinstance(cid, bool) or not isinstance(cid, (str, int)):
        return None
    return str(cid)[:256]


def parse_command(kind: str, raw: bytes, received_s: float | None = None) -> Command:
    """Decode a command payload; CommandError with the reason when it is malformed."""
    if kind not in COMMAND_KINDS:
        raise CommandError(f"unknown command {kind!r}; use one of {', '.join(COMMAND_KINDS)}")
    if len(raw) > MAX_COMMAND_BYTES:
        cid = None
        if len(raw) <= 16 * MAX_COMMAND_BYTES:  # still small enough to read the id back to the sender
            with contextlib.suppress(ValueError, RecursionError):
                cid = _command_id(json.loads(raw))
        raise CommandError(f"payload of {len(raw)} bytes is larger than {MAX_COMMAND_BYTES}", cid)
    try:
        text = raw.decode("utf-8", errors="strict").strip() if raw else ""
    except UnicodeDecodeError:
        raise CommandError("payload is not UTF-8 text: send JSON, e.g. {\"id\": \"h1\"}") from None
    try:
        data = json.loads(text) if text else {}
    except (ValueError, UnicodeDecodeError) as exc:
        raise CommandError(f"payload is not JSON ({exc.__class__.__name__}): send e.g. "
                           '{"id": "r1", "reference": [0, 0, 1]}') from None
    if kind == "reference" and isinstance(data, list):
        data = {"reference": data}
    if not isinstance(data, dict):
        raise CommandError("payload must be a JSON object, e.g. {\"id\": \"c1\"}")
    cid = _command_id(data)
    if data.get("id") is not None and cid is None:
        raise CommandError("id must be a string or an integer")
    ref: tuple[float, float, float] | None = None
    if kind == "reference":
        r = data.get("reference")
        if not isinstance(r, list) or len(r) != 3 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in r):
            raise CommandError("reference must be [x, y, z]: three numbers in metres (paper axes, z up)", cid)
        try:
            ref = (float(r[0]), float(r[1]), float(r[2]))
        except OverflowError:  # a JSON integer too large for a float
            ref = (math.inf, math.inf, math.inf)
        if not all(math.isfinite(v) for v in ref):
            raise CommandError("reference must be finite (no NaN or infinity)", cid)
    return Command(kind=kind, id=cid, reference=ref, payload=data,
                   received_s=time.monotonic() if received_s is None else received_s)

