"""The MQTT bridge's payloads as strict JSON: numpy arrays and scalars made plain, NaN/inf as null, and the
telemetry schema on ``<base>/state`` (`state_message`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np


def to_jsonable(obj: Any) -> Any:
    """numpy arrays/scalars -> lists/floats, NaN/inf -> None, recursively (strict JSON for dashboards)."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if hasattr(obj, "tolist"):  # numpy array or scalar
        return to_jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    return str(obj)


def encode(obj: Any) -> bytes:
    return json.dumps(to_jsonable(obj), separators=(",", ":"), allow_nan=False).encode()


def _floats(v: Any) -> list[float] | None:
    if v is None:
        return None
    return [float(a) for a in (v.tolist() if hasattr(v, "tolist") else v)]


def state_message(*, time_s: float, x: Sequence[float] | np.ndarray, x_bar: Sequence[float] | np.ndarray | None,
                  u: Sequence[float] | np.ndarray, u_bar: Sequence[float] | np.ndarray | None,
                  tube_distance: float | None,
                  mode: str, armed: bool, solve_time_s: float | None, **extra: Any) -> dict:
    """The telemetry schema on <base>/state (paper axes about the reference, SI units).

    time_s: vehicle time (s, from time_boot_ms); x, x_bar: (p_x, v_x, p_y, v_y, p_z, v_z) measured and
    nominal; u, u_bar: applied and nominal acceleration (m/s^2); tube_distance: <= 0 inside x_bar (+) Z;
    mode: flight mode name; armed; solve_time_s: QP time. Extra keyword fields are added as they are.
    Arrays are copied into lists here, so the caller may reuse its buffers afterwards.
    """
    msg = {"time": float(time_s), "x": _floats(x), "x_bar": _floats(x_bar), "u": _floats(u),
           "u_bar": _floats(u_bar),
           "tube_distance": None if tube_distance is None else float(tube_distance),
           "mode": str(mode), "armed": bool(armed),
           "solve_time_s": None if solve_time_s is None else float(solve_time_s)}
    msg.update(extra)
    return msg

