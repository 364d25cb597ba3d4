"""A vehicle profile's text: an identified scenario with the gains the calibration chose and who it was made on.

The scenario's [feedback] section (and any [feedback.x], [vehicle] block) is replaced by the chosen gains, one
[feedback.AXIS] table per axis, and a [vehicle] section with its [vehicle.parameters] is added; every other line
is kept as identify wrote it (its comments say where W, E and the model came from).
"""

from __future__ import annotations

import json
import re
from typing import Any

_HEADER = re.compile(r"^\s*\[")
_REPLACED = ("[feedback", "[vehicle")
AXES = ("x", "y", "z")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    return json.dumps(str(v), ensure_ascii=False)  # a TOML basic string is a JSON string


def profile_text(text: str, k_poles: list[tuple[float, float]], kf_poles: tuple[float, float] | None,
                 vehicle: dict[str, Any], comments: list[str], name: str | None = None) -> str:
    """``text`` (a scenario) with the chosen gains and the [vehicle] section (module docstring); ``name``
    replaces the scenario's name."""
    kept, skip, top = [], False, True
    for ln in text.splitlines():
        if _HEADER.match(ln):
            skip = ln.strip().startswith(_REPLACED)
            top = False
        if top and name is not None and re.match(r"^\s*name\s*=", ln):
            ln = f"name = {_toml_value(name)}"
        if not skip:
            kept.append(ln)
    while kept and not kept[-1].strip():
        kept.pop()
    out = [*kept, "", "[feedback]", *(f"# {c}" for c in comments),
           f"k_poles = [{k_poles[0][0]:g}, {k_poles[0][1]:g}]       # x's; each axis's own below"]
    out.append(f"kf_poles = [{kf_poles[0]:g}, {kf_poles[1]:g}]" if kf_poles is not None else 'kf = "lqr"')
    for ax, p in zip(AXES, k_poles, strict=True):
        out += ["", f"[feedback.{ax}]", f"k_poles = [{p[0]:g}, {p[1]:g}]"]
    out += ["", "[vehicle]", "# who this profile was identified on: `offboard fly` flies it as certified only on this",
            "# vehicle with these parameters (offboard/profiles/certify.py)"]
    params = vehicle.get("parameters", {})
    for k, v in vehicle.items():
        if k != "parameters":
            out.append(f"{k} = {_toml_value(v)}")
    out += ["", "[vehicle.parameters]"] + [f"{k} = {_toml_value(float(v))}" for k, v in sorted(params.items())]
    return "\n".join(out) + "\n"
