"""Scenario files: TOML -> a validated `Scenario` (paper axes x, y, z up, about the reference point; SI).

Every problem raises `offboard.errors.ConfigError("scenario <file>: [section] key: what is wrong; what to do")`.
The shipped default is the paper's scenario, `offboard/scenarios/paper.toml`.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from offboard.errors import ConfigError

AXES = ("x", "y", "z")
PAPER_SCENARIO = "paper.toml"

# every key a scenario may hold, per section ("" = top level); anything else is refused, naming the nearest
KEYS = {
    "": ("name", "dt", "horizon", "model", "weights", "constraints", "feedback", "tube", "terminal", "initial",
         "disturbance", "estimation"),
    "model": ("kind", "tau_s", "delay_s", "structure"),
    "estimation": ("e_lower", "e_upper"),
    "weights": ("Q", "P"),
    "constraints": ("x_lower", "x_upper", "u_lower", "u_upper", "halfspace"),
    "constraints.halfspace": ("a", "b"),
    "feedback": ("k_poles", "kf_poles", "k", "kf"),
    "tube": ("method", "iterations", "eps"),
    "terminal": ("rule", "tol", "max_iter"),
    "initial": ("x0", "reference"),
    "disturbance": ("wall_axis", "wall_position_m", "wall_normal", "wall_point_m", "wall_accel_max_mps2",
                    "wall_decay_m", "random_accel_max_mps2", "random_hold_s", "tracking_accel_max_mps2",
                    "arc_facets", "w_lower", "w_upper"),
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


def _shown(v: object) -> str:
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


@dataclass(frozen=True)
class Disturbance:
    """The [disturbance] section: accelerations per unit mass, paper axes, about the reference point."""

    wall_normal: np.ndarray | None  # (3,) unit normal from the wall into free space; None: no wall
    wall_point_m: np.ndarray | None  # (3,) a point of the wall plane
    wall_accel_max_mps2: float
    wall_decay_m: float
    random_accel_max_mps2: float
    random_hold_s: float
    tracking_accel_max_mps2: float
    arc_facets: int
    wall_axis: str | None = None  # "x" | "y" | "z" when the wall is normal to a paper axis
    wall_position_m: float | None = None
    # W given directly as a box in (w_p [m], w_v [m/s]) per axis, (6,) = (p_x, v_x, p_y, v_y, p_z, v_z);
    # None: W is derived from the accelerations above (offboard/control/disturbance.py)
    w_lower: np.ndarray | None = None
    w_upper: np.ndarray | None = None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario (see offboard/scenarios/paper.toml for every field, with units)."""

    name: str
    source: str
    dt: float
    N: int
    Q: np.ndarray  # (6, 6) diagonal state weight
    P: np.ndarray  # (3, 3) diagonal input weight
    x_lower: np.ndarray  # (6,) X box, paper axes, about the reference point
    x_upper: np.ndarray
    u_lower: np.ndarray  # (3,) U box
    u_upper: np.ndarray
    halfspaces_A: np.ndarray  # (h, 6) extra state half-spaces a.x <= b (coupled 6-D model when h > 0)
    halfspaces_b: np.ndarray  # (h,)
    k_poles: tuple[float, float] | None  # None: LQR with (Q, P)
    kf_poles: tuple[float, float] | None
    tube_method: str  # "rpi_sequence" | "mrpi_outer" | "template" (sets.template_rpi: a fixed template of normals)
    tube_iterations: int
    tube_eps: float
    terminal_rule: str  # "exact" | "hausdorff"
    terminal_tol: float
    terminal_max_iter: int
    x0: np.ndarray  # (6,) initial state, paper axes, relative to the reference
    reference: np.ndarray  # (3,) reference position, paper axes, about the reference point
    disturbance: Disturbance
    model: str = "auto"  # structure: "auto" | "per_axis" | "coupled"
    # [model]: the per-axis prediction model (offboard/control/model.py axis_model)
    axis_model: str = "double_integrator"  # or "first_order_lag" (3 states per axis: p, v, a)
    tau_s: np.ndarray = field(default_factory=lambda: np.zeros(3))  # per axis: lag of the achieved acceleration (s)
    delay_s: np.ndarray = field(default_factory=lambda: np.zeros(3))  # per axis: pure delay setpoint -> achieved
    #                                     acceleration (s), compensated by forward prediction
    # [estimation]: the estimation error set E (x_hat - x in E), a box in (p, v) per axis (6,); None: E = {0}
    e_lower: np.ndarray | None = None
    e_upper: np.ndarray | None = None

    @property
    def n_axis(self) -> int:
        """States per axis of the prediction model: 2 (p, v) or 3 (p, v, a)."""
        return 3 if self.axis_model == "first_order_lag" else 2

    @property
    def coupled(self) -> bool:
        """True when the 6-D coupled model is used (general half-spaces, or model = "coupled")."""
        return self.model == "coupled" or (self.model == "auto" and len(self.halfspaces_b) > 0)

    def with_poles(self, k_poles: tuple[float, ...] | None = None,
                   kf_poles: tuple[float, ...] | None = None) -> Scenario:
        """A copy with other pole sets for A + BK and/or A + BK_f (None keeps the current one)."""
        s = self
        if k_poles is not None:
            s = replace(s, k_poles=_check_poles(s.name, "feedback", "k_poles", k_poles))
        if kf_poles is not None:
            s = replace(s, kf_poles=_check_poles(s.name, "feedback", "kf_poles", kf_poles))
        return s


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Read and validate a scenario TOML file (None: the paper's scenario shipped with the package)."""
    if path is None:
        text = resources.files("offboard").joinpath("scenarios", PAPER_SCENARIO).read_text()
        source = PAPER_SCENARIO
    else:
        p = Path(path)
        source = p.name
        try:
            raw = p.read_bytes()
        except FileNotFoundError:
            raise ConfigError(f"scenario {path}: file not found; give an existing TOML file") from None
        except OSError as exc:
            raise ConfigError(f"scenario {path}: cannot read ({exc.strerror}); check the path") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            line = raw[:exc.start].count(b"\n") + 1
            raise ConfigError(f"scenario {path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} on line {line}); "
                              "save the file as UTF-8 (TOML is UTF-8)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {source}: not valid TOML ({exc}); fix the syntax") from None
    return parse_scenario(data, source)


class _Reader:
    def __init__(self, source: str, data: dict[str, Any]) -> None:
        self.source = source
        self.data = data

    def check_keys(self, t: dict[str, Any], section: str, where: str | None = None) -> None:
        """Refuse a key that `section` does not have, naming the nearest valid one."""
        for k in t:
            if k not in KEYS[section]:
                name = k if k.isidentifier() and len(k) <= 40 else _shown(k)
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
            self.fail(section, key, f"must be a finite number{f' ({unit})' if unit else ''}, got {_shown(v)}")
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
            self.fail(section, key, f"must be an integer, got {_shown(v)}")
        if lo is not None and v < lo:
            self.fail(section, key, f"must be >= {lo}, got {_shown(v)}")
        if hi is not None and v > hi:
            self.fail(section, key, f"must be <= {hi}, got {_shown(v)}")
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
            self.fail(section, key, f"must be a list of {' or '.join(map(str, sizes))} numbers, got {_shown(v)}")
        out = []
        for e in v:
            if not _finite(e):
                self.fail(section, key, f"entries must be finite numbers, got {_shown(e)}")
            if abs(e) > bound:
                self.fail(section, key, f"entries must be in [-{bound:g}, {bound:g}]{' ' + unit if unit else ''}, "
                          f"got {e:g}")
            out.append(float(e))
        return np.array(out)

    def choice(self, t: dict[str, Any], section: str, key: str, options: tuple[str, ...],
               default: str | None = None) -> str:
        v = t.get(key, default)
        if not isinstance(v, str) or v not in options:
            self.fail(section, key, f"must be one of {', '.join(repr(o) for o in options)}, got {_shown(v)}")
        return v


def _check_poles(source: str, section: str, key: str, poles: Any) -> tuple[float, float]:
    try:
        p = tuple(float(x) for x in poles)
    except (TypeError, ValueError):
        raise ConfigError(f"scenario {source}: [{section}] {key}: must be two numbers, got {_shown(poles)}") from None
    if len(p) != 2 or not all(math.isfinite(x) for x in p):
        raise ConfigError(f"scenario {source}: [{section}] {key}: must be two finite numbers, got {_shown(poles)}")
    if not all(-1.0 < x < 1.0 for x in p):
        raise ConfigError(f"scenario {source}: [{section}] {key}: poles {p} must lie in (-1, 1) for a Schur "
                          "closed loop; choose e.g. [0.7, 0.6]")
    if p[0] == p[1]:
        raise ConfigError(f"scenario {source}: [{section}] {key}: poles must be distinct, got {p}; "
                          "e.g. [0.7, 0.6]")
    return p


def _per_axis(r: _Reader, t: dict[str, Any], key: str, default: float | None, lo: float, hi: float) -> np.ndarray:
    """[model] tau_s / delay_s: one number (every axis) or a list of 3 (x, y, z), each in [lo, hi] s."""
    v = t.get(key, default)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        vals = np.array([r.number(t, "model", key, default=default, lo=lo, hi=hi, unit="s")])
    else:
        vals = r.vector(t, "model", key, (1, 3), default=default, bound=hi, unit="s")
    if np.any(vals < lo):
        r.fail("model", key, f"must be >= {lo:g} s, got {vals.tolist()}")
    return np.repeat(vals, 3) if len(vals) == 1 else vals


def _w_box(r: _Reader, d: dict[str, Any], dk: set[str]) -> dict[str, Any]:
    """[disturbance] w_lower / w_upper: W as a box in (w_p, w_v), 2 numbers (every axis) or 6 (per axis)."""
    for k in ("w_lower", "w_upper"):
        if k not in d:
            r.fail("disturbance", k, "missing; give both w_lower and w_upper (the corners of the W box)")
    accel = sorted(k for k in d if k in dk and not k.startswith("w_") and k != "arc_facets")
    if accel:
        r.fail("disturbance", accel[0], "cannot be combined with w_lower/w_upper (W given directly); give "
               "either the box or the acceleration model")
    lo, hi = (np.tile(v, 3) if len(v) == 2 else v
              for v in (r.vector(d, "disturbance", k, (2, 6), unit="m or m/s") for k in ("w_lower", "w_upper")))
    if np.any(lo >= 0) or np.any(hi <= 0):
        r.fail("disturbance", "w_lower/w_upper", f"the box must contain the origin in its interior: need "
               f"w_lower < 0 < w_upper, got {lo.tolist()} / {hi.tolist()}")
    return dict(w_lower=lo, w_upper=hi)


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate the TOML data of a scenario (see load_scenario)."""
    r = _Reader(source, data)
    r.check_keys(data, "")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name.isprintable() or not 0 < len(name) <= 100:
        r.fail("", "name", f"must be a one-line string of 1..100 printable characters, got {_shown(name)}")
    dt = r.number(data, "", "dt", lo=0.0, lo_open=True, hi=10.0, unit="s")
    N = r.integer(data, "", "horizon", lo=1, hi=200)
    axis_kind, tau_s, delay_s = "double_integrator", np.zeros(3), np.zeros(3)
    if isinstance(data.get("model"), dict):  # [model] table: the axis model (and the structure)
        mt = data["model"]
        r.check_keys(mt, "model")
        model = r.choice(mt, "model", "structure", ("auto", "per_axis", "coupled"), default="auto")
        axis_kind = r.choice(mt, "model", "kind", ("double_integrator", "first_order_lag"),
                             default="double_integrator")
        delay_s = _per_axis(r, mt, "delay_s", 0.0, 0.0, 1.0)
        if axis_kind == "first_order_lag":
            if "tau_s" not in mt:
                r.fail("model", "tau_s", "missing; give the lag's time constant (s), one number or one per axis")
            tau_s = _per_axis(r, mt, "tau_s", None, 0.0, 10.0)  # 0 on an axis: no lag there
        elif "tau_s" in mt and mt["tau_s"] not in (0, 0.0, [0, 0, 0], [0.0, 0.0, 0.0]):
            r.fail("model", "tau_s", 'applies to kind = "first_order_lag" only; set kind or drop tau_s')
    else:  # top-level model = "auto" | "per_axis" | "coupled" (the structure)
        model = r.choice(data, "", "model", ("auto", "per_axis", "coupled"), default="auto")

    w = r.table("weights")
    r.check_keys(w, "weights")
    q = r.vector(w, "weights", "Q", (2, 6), bound=MAX_WEIGHT)
    if np.any(q <= 0):
        r.fail("weights", "Q", f"entries must be > 0 (Q positive definite), got {q.tolist()}")
    Q = np.diag(np.tile(q, 3) if len(q) == 2 else q)
    p = r.vector(w, "weights", "P", (1, 3), bound=MAX_WEIGHT)
    if np.any(p <= 0):
        r.fail("weights", "P", f"entries must be > 0 (P positive definite), got {p.tolist()}")
    P = np.diag(np.repeat(p, 3) if len(p) == 1 else p)

    c = r.table("constraints")
    r.check_keys(c, "constraints")
    xl = r.vector(c, "constraints", "x_lower", (6,), unit="m or m/s")
    xu = r.vector(c, "constraints", "x_upper", (6,), unit="m or m/s")
    ul = r.vector(c, "constraints", "u_lower", (3,), bound=MAX_ACCEL, unit="m/s^2")
    uu = r.vector(c, "constraints", "u_upper", (3,), bound=MAX_ACCEL, unit="m/s^2")
    for lo, hi, kl, ku in ((xl, xu, "x_lower", "x_upper"), (ul, uu, "u_lower", "u_upper")):
        if np.any(lo >= 0) or np.any(hi <= 0):
            r.fail("constraints", f"{kl}/{ku}", f"the box must contain the origin (the reference) in its "
                   f"interior: need {kl} < 0 < {ku}, got {lo.tolist()} / {hi.tolist()}")
    hs = c.get("halfspace", [])
    if not isinstance(hs, list):
        r.fail("constraints", "halfspace", "must be an array of tables [[constraints.halfspace]] with a, b")
    if len(hs) > MAX_HALFSPACES:
        r.fail("constraints", "halfspace", f"at most {MAX_HALFSPACES} half-spaces, got {len(hs)}")
    HA, Hb = [], []
    for i, h in enumerate(hs):
        key = f"halfspace[{i}]"
        if not isinstance(h, dict):
            r.fail("constraints", key, "must be a table with a = [6 numbers], b = number")
        r.check_keys(h, "constraints.halfspace", where=f"[constraints] {key}")
        a = r.vector(h, "constraints", "a", (6,), label=f"{key}.a")
        b = r.number(h, "constraints", "b", label=f"{key}.b", hi=MAX_BOX)
        if np.linalg.norm(a) == 0:
            r.fail("constraints", f"{key}.a", "must not be all zeros")
        if b <= 0:
            r.fail("constraints", f"{key}.b", f"must be > 0 so that the origin is inside, got {b}")
        HA.append(a)
        Hb.append(b)
    HA = np.array(HA).reshape(-1, 6)
    Hb = np.array(Hb)

    f = r.table("feedback")
    r.check_keys(f, "feedback")

    def gain_poles(gain: str) -> tuple[float, float] | None:
        """[feedback] `<gain>_poles = [a, b]`, or None for `<gain> = "lqr"`."""
        key = f"{gain}_poles"
        if gain in f and f[gain] != "lqr":
            r.fail("feedback", gain, f'must be "lqr" (or give {key} = [a, b] instead), got {_shown(f[gain])}')
        if gain in f and key in f:
            r.fail("feedback", gain, f'give either {gain} = "lqr" or {key} = [a, b], not both')
        if f.get(gain) == "lqr":
            return None
        if key in f:
            return _check_poles(source, "feedback", key, r.vector(f, "feedback", key, (2,)))
        r.fail("feedback", key, f"missing; give {key} = [a, b] or {gain} = \"lqr\"")

    k_poles, kf_poles = gain_poles("k"), gain_poles("kf")

    t = r.table("tube", required=False)
    r.check_keys(t, "tube")
    # the paper's Z_i by default; the 3-state lag axes default to the template RPI set (few facets: the Minkowski
    # sums of the RPI sequence have ~1200 facets in 3-D, which every QP step would pay for)
    method = r.choice(t, "tube", "method", ("rpi_sequence", "mrpi_outer", "template"),
                      default="template" if axis_kind == "first_order_lag" else "rpi_sequence")
    iters = r.integer(t, "tube", "iterations", default=6, lo=0, hi=50)
    eps = r.number(t, "tube", "eps", default=0.01, lo=0.0, lo_open=True, hi=1.0)

    te = r.table("terminal", required=False)
    r.check_keys(te, "terminal")
    rule = r.choice(te, "terminal", "rule", ("exact", "hausdorff"), default="exact")
    tol = r.number(te, "terminal", "tol", default=1e-6, lo=0.0, lo_open=True, hi=1.0)
    max_iter = r.integer(te, "terminal", "max_iter", default=200, lo=1, hi=10000)

    ini = r.table("initial")
    r.check_keys(ini, "initial")
    x0 = r.vector(ini, "initial", "x0", (6,), unit="m or m/s")
    ref = r.vector(ini, "initial", "reference", (3,), default=[0.0, 0.0, 0.0], unit="m")

    d = r.table("disturbance")
    r.check_keys(d, "disturbance")
    dk = set(KEYS["disturbance"])
    wall_accel = r.number(d, "disturbance", "wall_accel_max_mps2", default=0.0, lo=0.0, hi=MAX_ACCEL, unit="m/s^2")
    wall_decay = r.number(d, "disturbance", "wall_decay_m", default=0.3, lo=0.0, lo_open=True, hi=MAX_BOX, unit="m")
    wall_axis = d.get("wall_axis", "none")
    wall_pos = None
    if "wall_normal" in d:
        n = r.vector(d, "disturbance", "wall_normal", (3,), unit="(a direction)")
        if np.linalg.norm(n) < 1e-9:
            r.fail("disturbance", "wall_normal", "must be a nonzero vector (from the wall into free space)")
        n = n / np.linalg.norm(n)
        pt = r.vector(d, "disturbance", "wall_point_m", (3,), unit="m")
        if float(n @ (np.zeros(3) - pt)) <= 0:
            r.fail("disturbance", "wall_normal", "must point from the wall toward the reference (free space); "
                   "flip its sign")
        wall_axis = None
    elif wall_axis in AXES:
        wall_pos = r.number(d, "disturbance", "wall_position_m", lo=-MAX_BOX, hi=MAX_BOX, unit="m")
        if wall_pos == 0:
            r.fail("disturbance", "wall_position_m", "the wall cannot pass through the reference; move it")
        i = AXES.index(wall_axis)
        n = np.zeros(3)
        n[i] = -math.copysign(1.0, wall_pos)
        pt = np.zeros(3)
        pt[i] = wall_pos
    elif wall_axis == "none":
        n = pt = None
        wall_axis = None
    else:
        r.fail("disturbance", "wall_axis", f"must be one of 'x', 'y', 'z', 'none', got {_shown(wall_axis)}")
    if n is not None and pt is not None:
        # X must stay on the free side of the wall (the pull is bounded only there)
        corners_min = sum(min(n[k] * xl[2 * k], n[k] * xu[2 * k]) for k in range(3))
        if corners_min - float(n @ pt) <= 0:
            r.fail("disturbance", "wall_position_m" if wall_axis else "wall_point_m",
                   "the state box X reaches the wall; move the wall outside X or shrink X")
    dist = Disturbance(
        wall_normal=n, wall_point_m=pt, wall_accel_max_mps2=wall_accel if n is not None else 0.0,
        wall_decay_m=wall_decay,
        random_accel_max_mps2=r.number(d, "disturbance", "random_accel_max_mps2", default=0.0, lo=0.0, hi=MAX_ACCEL,
                                       unit="m/s^2"),
        random_hold_s=r.number(d, "disturbance", "random_hold_s", default=dt, lo=1e-3, hi=10.0, unit="s"),
        tracking_accel_max_mps2=r.number(d, "disturbance", "tracking_accel_max_mps2", default=0.0, lo=0.0,
                                         hi=MAX_ACCEL, unit="m/s^2"),
        arc_facets=r.integer(d, "disturbance", "arc_facets", default=4, lo=1, hi=64),
        wall_axis=wall_axis, wall_position_m=wall_pos,
    )
    if "w_lower" in d or "w_upper" in d:
        dist = replace(dist, **_w_box(r, d, dk))
    elif dist.random_accel_max_mps2 + dist.tracking_accel_max_mps2 <= 0:
        r.fail("disturbance", "random_accel_max_mps2",
               "random + tracking allowance must be > 0 (W needs the origin in its interior)")

    e_lower = e_upper = None
    es = r.table("estimation", required=False)
    r.check_keys(es, "estimation")
    if es:
        for k in ("e_lower", "e_upper"):
            if k not in es:
                r.fail("estimation", k, "missing; give both e_lower and e_upper (the corners of the E box)")
        e_lower, e_upper = (np.tile(v, 3) if len(v) == 2 else v for v in
                            (r.vector(es, "estimation", k, (2, 6), unit="m or m/s") for k in ("e_lower", "e_upper")))
        if np.any(e_lower > 0) or np.any(e_upper < 0):
            r.fail("estimation", "e_lower/e_upper", f"the box must contain 0 (no estimation error): need "
                   f"e_lower <= 0 <= e_upper, got {e_lower.tolist()} / {e_upper.tolist()}")
    if axis_kind != "double_integrator" and (model == "coupled" or (model == "auto" and len(Hb))):
        r.fail("model", "kind", "the first-order lag is per axis; the coupled 6-D model (general half-spaces) uses "
               "the double integrator: drop [[constraints.halfspace]] or use kind = \"double_integrator\"")

    # x0 (relative to the reference) is checked against X_N by the design, the reference by check_reference
    return Scenario(
        name=name, source=source, dt=dt, N=N, Q=Q, P=P, x_lower=xl, x_upper=xu, u_lower=ul, u_upper=uu,
        halfspaces_A=HA, halfspaces_b=Hb, k_poles=k_poles, kf_poles=kf_poles, tube_method=method,
        tube_iterations=iters, tube_eps=eps, terminal_rule=rule, terminal_tol=tol, terminal_max_iter=max_iter,
        x0=x0, reference=ref, disturbance=dist, model=model, axis_model=axis_kind, tau_s=tau_s, delay_s=delay_s,
        e_lower=e_lower, e_upper=e_upper,
    )
