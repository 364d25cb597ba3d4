"""The checked reads of a scenario file's values: the keys each section may hold (an unknown key is refused,
naming the nearest valid one), the bounds on values, and a reader of numbers, integers, vectors, choices, pole
pairs, per-axis times and the W box that refuses a bad value with one line
`scenario <file>: [section] key: what is wrong; what to do` (offboard.errors.ConfigError). What a scenario
holds, and how the sections are put together, is offboard/control/scenario.py.
"""

from __future__ import annotations

import difflib
import math
from typing import Any, NoReturn

import numpy as np

from offboard.errors import ConfigError

# every key a scenario may hold, per section ("" = top level); anything else is refused, naming the nearest
KEYS = {
    "": ("name", "dt", "horizon", "model", "weights", "constraints", "feedback", "tube", "terminal", "initial",
         "disturbance", "estimation", "vehicle"),
    "model": ("kind", "tau_s", "delay_s", "structure"),
    "estimation": ("e_lower", "e_upper"),
    "weights": ("Q", "P"),
    "constraints": ("x_lower", "x_upper", "u_lower", "u_upper", "halfspace"),
    "constraints.halfspace": ("a", "b"),
    "feedback": ("k_poles", "kf_poles", "k", "kf", "x", "y", "z"),
    "feedback.axis": ("k_poles", "kf_poles"),
    "vehicle": ("autopilot", "system_id", "uid", "firmware", "airframe", "calibrated", "made_by", "parameters"),
    "tube": ("method", "iterations", "eps"),
    "terminal": ("rule", "tol", "max_iter"),
    "initial": ("x0", "reference"),
    "disturbance": ("wall_axis", "wall_position_m", "wall_normal", "wall_point_m", "wall_accel_max_mps2",
                    "wall_decay_m", "random_accel_max_mps2", "random_hold_s", "tracking_accel_max_mps2",
                    "arc_facets", "w_lower", "w_upper", "link_jitter_s", "box_plus_forces"),
}
# names other texts use for a key of ours: (section, name) -> our key
ALIASES = {("weights", "R"): "P", ("", "N"): "horizon", ("terminal", "iterations"): "max_iter"}
MAX_BOX = 1e3  # |X box| entries (m, m/s), x0, reference, wall geometry (m)
MAX_ACCEL = 100.0  # |U box| entries and disturbance accelerations (m/s^2)
MAX_WEIGHT = 1e6  # Q and P entries
MAX_HALFSPACES = 64  # [[constraints.halfspace]] tables


def _finite(v: object) -> bool:
    """A finite int or float (not a bool; an int too large for a float is not finite)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def shown(v: object) -> str:
    """repr of a bad value, at most 40 characters (error messages stay one short line)."""
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 10**30:
        return f"a{' negative' if v < 0 else ''} {len(str(abs(v))) if abs(v) < 10**4000 else 'many'}-digit integer"
    r = repr(v)
    return r if len(r) <= 40 else r[:36] + "...'"


def nearest_key(section: str, key: str) -> str:
    """'did you mean ...' text for an unknown key: the closest key of its section, or of another section
    when that one is much closer (e.g. a top-level `refrence` -> [initial] reference)."""
    own = KEYS.get(section, ())
    if (section, key) in ALIASES:
        return f"{ALIASES[(section, key)]!r}"

    def score(k: str) -> float:
        return difflib.SequenceMatcher(None, key.lower(), k.lower()).ratio()

    best = max(own, key=score) if own else None
    other = max(((s, k) for s, ks in KEYS.items() if s != section and "." not in s for k in ks),
                key=lambda sk: score(sk[1]))
    if best is None or (score(other[1]) >= 0.75 and score(other[1]) > score(best) + 0.2):
        return f"{other[1]!r} in [{other[0]}]" if other[0] else f"{other[1]!r} (top level)"
    return f"{best!r}"


class Reader:
    def __init__(self, source: str, data: dict[str, Any]) -> None:
        self.source = source
        self.data = data

    def check_keys(self, t: dict[str, Any], section: str, where: str | None = None) -> None:
        """Refuse a key that `section` does not have, naming the nearest valid one."""
        for k in t:
            if k not in KEYS[section]:
                name = k if k.isidentifier() and len(k) <= 40 else shown(k)
                label = f"{where}.{name}" if where is not None else (f"[{section}] {name}" if section else name)
                raise ConfigError(f"scenario {self.source}: {label}: unknown key; did you mean "
                                  f"{nearest_key(section, str(k))}? (valid here: {', '.join(KEYS[section])})")

    def fail(self, section: str, key: str, what: str) -> NoReturn:
        where = f"[{section}] {key}" if section else key
        raise ConfigError(f"scenario {self.source}: {where}: {what}")

    def table(self, section: str, required: bool = True) -> dict[str, Any]:
        t = self.data.get(section)
        if t is None:
            if required:
                raise ConfigError(f"scenario {self.source}: [{section}]: missing section; add it (see paper.toml)")
            return {}
        if not isinstance(t, dict):
            raise ConfigError(f"scenario {self.source}: [{section}]: must be a table; write [{section}]")
        return t

    def number(self, t: dict[str, Any], section: str, key: str, default: float | None = None,
               lo: float | None = None, hi: float | None = None, lo_open: bool = False, label: str | None = None,
               unit: str = "") -> float:
        v = t.get(key, default)
        key = label or key
        u = f" {unit}" if unit else ""
        if v is None:
            self.fail(section, key, "missing; add it (see offboard/scenarios/paper.toml)")
        if not _finite(v):
            self.fail(section, key, f"must be a finite number{f' ({unit})' if unit else ''}, got {shown(v)}")
        v = float(v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            self.fail(section, key, f"must be {'>' if lo_open else '>='} {lo:g}{u}, got {v:g}{u}")
        if hi is not None and v > hi:
            self.fail(section, key, f"must be <= {hi:g}{u}, got {v:g}{u}")
        return v

    def integer(self, t: dict[str, Any], section: str, key: str, default: int | None = None, lo: int | None = None,
                hi: int | None = None) -> int:
        v = t.get(key, default)
        if v is None:
            self.fail(section, key, "missing; add it (see offboard/scenarios/paper.toml)")
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(section, key, f"must be an integer, got {shown(v)}")
        if lo is not None and v < lo:
            self.fail(section, key, f"must be >= {lo}, got {shown(v)}")
        if hi is not None and v > hi:
            self.fail(section, key, f"must be <= {hi}, got {shown(v)}")
        return int(v)

    def vector(self, t: dict[str, Any], section: str, key: str, sizes: tuple[int, ...], default: Any = None,
               label: str | None = None, bound: float = MAX_BOX, unit: str = "") -> np.ndarray:
        """A list of finite numbers, each |entry| <= bound (`unit` names it in the message)."""
        v = t.get(key, default)
        key = label or key
        if v is None:
            self.fail(section, key, f"missing; give {' or '.join(map(str, sizes))} numbers")
        if isinstance(v, (int, float)) and not isinstance(v, bool) and 1 in sizes:
            v = [v]
        if not isinstance(v, list) or len(v) not in sizes:
            self.fail(section, key, f"must be a list of {' or '.join(map(str, sizes))} numbers, got {shown(v)}")
        out = []
        for e in v:
            if not _finite(e):
                self.fail(section, key, f"entries must be finite numbers, got {shown(e)}")
            if abs(e) > bound:
                self.fail(section, key, f"entries must be in [-{bound:g}, {bound:g}]{' ' + unit if unit else ''}, "
                          f"got {e:g}")
            out.append(float(e))
        return np.array(out)

    def choice(self, t: dict[str, Any], section: str, key: str, options: tuple[str, ...],
               default: str | None = None) -> str:
        v = t.get(key, default)
        if not isinstance(v, str) or v not in options:
            self.fail(section, key, f"must be one of {', '.join(repr(o) for o in options)}, got {shown(v)}")
        return v


def check_poles(source: str, section: str, key: str, poles: Any) -> tuple[float, float]:
    try:
        p = tuple(float(x) for x in poles)
    except (TypeError, ValueError):
        raise ConfigError(f"scenario {source}: [{section}] {key}: must be two numbers, got {shown(poles)}") from None
    if len(p) != 2 or not all(math.isfinite(x) for x in p):
        raise ConfigError(f"scenario {source}: [{section}] {key}: must be two finite numbers, got {shown(poles)}")
    if not all(-1.0 < x < 1.0 for x in p):
        raise ConfigError(f"scenario {source}: [{section}] {key}: poles {p} must lie in (-1, 1) for a Schur "
                          "closed loop; choose e.g. [0.7, 0.6]")
    if p[0] == p[1]:
        raise ConfigError(f"scenario {source}: [{section}] {key}: poles must be distinct, got {p}; "
                          "e.g. [0.7, 0.6]")
    return p


def per_axis(r: Reader, t: dict[str, Any], key: str, default: float | None, lo: float, hi: float) -> np.ndarray:
    """[model] tau_s / delay_s: one number (every axis) or a list of 3 (x, y, z), each in [lo, hi] s."""
    v = t.get(key, default)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        vals = np.array([r.number(t, "model", key, default=default, lo=lo, hi=hi, unit="s")])
    else:
        vals = r.vector(t, "model", key, (1, 3), default=default, bound=hi, unit="s")
    if np.any(vals < lo):
        r.fail("model", key, f"must be >= {lo:g} s, got {vals.tolist()}")
    return np.repeat(vals, 3) if len(vals) == 1 else vals


def w_box(r: Reader, d: dict[str, Any], dk: set[str]) -> dict[str, Any]:
    """[disturbance] w_lower / w_upper: W as a box in (w_p, w_v), 2 numbers (every axis) or 6 (per axis)."""
    for k in ("w_lower", "w_upper"):
        if k not in d:
            r.fail("disturbance", k, "missing; give both w_lower and w_upper (the corners of the W box)")
    plus = d.get("box_plus_forces", False)
    if not isinstance(plus, bool):
        r.fail("disturbance", "box_plus_forces", f"must be true or false, got {shown(plus)}")
    accel = sorted(k for k in d if k in dk and not k.startswith("w_")
                   and k not in ("arc_facets", "link_jitter_s", "box_plus_forces"))
    if accel and not plus:
        r.fail("disturbance", accel[0], "cannot be combined with w_lower/w_upper (W given directly); give "
               "either the box or the acceleration model, or box_plus_forces = true for W = the box ⊕ the forces")
    if plus and not accel:
        r.fail("disturbance", "box_plus_forces", "names no force: give wall_* and/or random_accel_max_mps2 beside "
               "the box, or drop it")
    lo, hi = (np.tile(v, 3) if len(v) == 2 else v
              for v in (r.vector(d, "disturbance", k, (2, 6), unit="m or m/s") for k in ("w_lower", "w_upper")))
    if np.any(lo >= 0) or np.any(hi <= 0):
        r.fail("disturbance", "w_lower/w_upper", f"the box must contain the origin in its interior: need "
               f"w_lower < 0 < w_upper, got {lo.tolist()} / {hi.tolist()}")
    return dict(w_lower=lo, w_upper=hi, box_plus_forces=plus)
