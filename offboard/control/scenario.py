"""Scenario files: TOML -> a validated `Scenario` (paper axes x, y, z up, about the reference point; SI).

Every problem raises `offboard.errors.ConfigError("scenario <file>: [section] key: what is wrong; what to do")`.
The shipped default is the paper's scenario, `offboard/scenarios/paper.toml`.
This module is what a scenario holds (`Scenario`, `Disturbance`) and how the sections are put together
(`parse_scenario`, `load_scenario`); the checked reads of single values and their messages are
offboard/control/scenario_reader.py.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from offboard.control.scenario_reader import (
    KEYS,
    MAX_ACCEL,
    MAX_BOX,
    MAX_HALFSPACES,
    MAX_WEIGHT,
    Reader,
    check_poles,
    per_axis,
    shown,
    w_box,
)
from offboard.errors import ConfigError

AXES = ("x", "y", "z")
PAPER_SCENARIO = "paper.toml"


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
    # the setpoint arrival jitter (s, ±) that W holds a term for (offboard identify --link-jitter); 0: none.
    # Informational: W already includes it; `offboard fly` compares it with the link it measures
    link_jitter_s: float = 0.0
    # with the box: W = the box ⊕ the set derived from the accelerations above (wall pull, random, tracking), for
    # forces met in flight on top of the vehicle the box was identified on (e.g. the demo's wall and gusts)
    box_plus_forces: bool = False
    # the largest wall pull to assume (m/s^2) instead of the one inside X (set on a copy whose X is widened to build
    # only its tubes, e.g. offboard/identify/check.py; None: from X)
    wall_pull_max_mps2: float | None = None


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
    k_poles: tuple[float, float] | None  # None: LQR with (Q, P); every axis's, unless k_poles_axis says otherwise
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
    # [feedback.x] / [feedback.y] / [feedback.z]: one axis's own poles (None on an axis: the common ones above)
    k_poles_axis: tuple[tuple[float, float] | None, ...] = (None, None, None)
    kf_poles_axis: tuple[tuple[float, float] | None, ...] = (None, None, None)
    # [vehicle]: who the scenario was identified on (a vehicle profile, offboard calibrate); None: no vehicle
    vehicle: dict[str, Any] | None = None

    def axis_k_poles(self, i: int) -> tuple[float, float] | None:
        """The poles of A + BK on paper axis i (0, 1, 2): its own, else the common ones (None: LQR)."""
        return self.k_poles_axis[i] if self.k_poles_axis[i] is not None else self.k_poles

    def axis_kf_poles(self, i: int) -> tuple[float, float] | None:
        """The poles of A + BK_f on paper axis i: its own, else the common ones (None: LQR)."""
        return self.kf_poles_axis[i] if self.kf_poles_axis[i] is not None else self.kf_poles

    @property
    def per_axis_poles(self) -> bool:
        """True when some axis has poles of its own."""
        return any(p is not None for p in (*self.k_poles_axis, *self.kf_poles_axis))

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
        """A copy with other pole sets for A + BK and/or A + BK_f on every axis (None keeps the current one; a
        pole set given replaces the axes' own ones too)."""
        s = self
        if k_poles is not None:
            s = replace(s, k_poles=check_poles(s.name, "feedback", "k_poles", k_poles), k_poles_axis=(None,) * 3)
        if kf_poles is not None:
            s = replace(s, kf_poles=check_poles(s.name, "feedback", "kf_poles", kf_poles), kf_poles_axis=(None,) * 3)
        return s

    def with_axis_poles(self, k_poles: Sequence[tuple[float, float] | None] | None = None,
                        kf_poles: Sequence[tuple[float, float] | None] | None = None) -> Scenario:
        """A copy with each axis's own poles (three entries, x, y, z; None on an axis: the common poles)."""
        def checked(gain: str, poles: Sequence[tuple[float, float] | None]) -> tuple[tuple[float, float] | None, ...]:
            if len(poles) != 3:
                raise ConfigError(f"{gain}: one pole pair (or None) per axis x, y, z, got {len(poles)}")
            return tuple(None if p is None else check_poles(self.name, f"feedback.{ax}", gain, p)
                         for ax, p in zip(AXES, poles, strict=True))

        s = self
        if k_poles is not None:
            s = replace(s, k_poles_axis=checked("k_poles", k_poles))
        if kf_poles is not None:
            s = replace(s, kf_poles_axis=checked("kf_poles", kf_poles))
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


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate the TOML data of a scenario (see load_scenario)."""
    r = Reader(source, data)
    r.check_keys(data, "")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name.isprintable() or not 0 < len(name) <= 100:
        r.fail("", "name", f"must be a one-line string of 1..100 printable characters, got {shown(name)}")
    dt = r.number(data, "", "dt", lo=1e-3, hi=10.0, unit="s")
    N = r.integer(data, "", "horizon", lo=1, hi=200)
    axis_kind, tau_s, delay_s = "double_integrator", np.zeros(3), np.zeros(3)
    if isinstance(data.get("model"), dict):  # [model] table: the axis model (and the structure)
        mt = data["model"]
        r.check_keys(mt, "model")
        model = r.choice(mt, "model", "structure", ("auto", "per_axis", "coupled"), default="auto")
        axis_kind = r.choice(mt, "model", "kind", ("double_integrator", "first_order_lag"),
                             default="double_integrator")
        delay_s = per_axis(r, mt, "delay_s", 0.0, 0.0, 1.0)
        if axis_kind == "first_order_lag":
            if "tau_s" not in mt:
                r.fail("model", "tau_s", "missing; give the lag's time constant (s), one number or one per axis")
            tau_s = per_axis(r, mt, "tau_s", None, 0.0, 10.0)  # 0 on an axis: no lag there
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
            r.fail("feedback", gain, f'must be "lqr" (or give {key} = [a, b] instead), got {shown(f[gain])}')
        if gain in f and key in f:
            r.fail("feedback", gain, f'give either {gain} = "lqr" or {key} = [a, b], not both')
        if f.get(gain) == "lqr":
            return None
        if key in f:
            return check_poles(source, "feedback", key, r.vector(f, "feedback", key, (2,)))
        r.fail("feedback", key, f"missing; give {key} = [a, b] or {gain} = \"lqr\"")

    k_poles, kf_poles = gain_poles("k"), gain_poles("kf")
    k_axis: list[tuple[float, float] | None] = [None, None, None]
    kf_axis: list[tuple[float, float] | None] = [None, None, None]
    for i, ax in enumerate(AXES):  # [feedback.x] k_poles = [a, b]: that axis's own poles
        if ax not in f:
            continue
        sub = f[ax]
        if not isinstance(sub, dict):
            r.fail("feedback", ax, f"must be a table: write [feedback.{ax}] with k_poles and/or kf_poles")
        r.check_keys(sub, "feedback.axis", where=f"[feedback.{ax}]")
        if "k_poles" in sub:
            k_axis[i] = check_poles(source, f"feedback.{ax}", "k_poles",
                                    r.vector(sub, f"feedback.{ax}", "k_poles", (2,)))
        if "kf_poles" in sub:
            kf_axis[i] = check_poles(source, f"feedback.{ax}", "kf_poles",
                                     r.vector(sub, f"feedback.{ax}", "kf_poles", (2,)))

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
        r.fail("disturbance", "wall_axis", f"must be one of 'x', 'y', 'z', 'none', got {shown(wall_axis)}")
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
        link_jitter_s=r.number(d, "disturbance", "link_jitter_s", default=0.0, lo=0.0, hi=1.0, unit="s"),
    )
    if "w_lower" in d or "w_upper" in d:
        dist = replace(dist, **w_box(r, d, dk))
    elif "link_jitter_s" in d:
        r.fail("disturbance", "link_jitter_s", "only with W given as a box (w_lower/w_upper), which holds its term "
               "(offboard identify --link-jitter writes both); drop it")
    if (dist.w_lower is None or dist.box_plus_forces) and \
            dist.random_accel_max_mps2 + dist.tracking_accel_max_mps2 <= 0:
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

    vehicle = vehicle_section(r)
    # x0 (relative to the reference) is checked against X_N by the design, the reference by check_reference
    return Scenario(
        name=name, source=source, dt=dt, N=N, Q=Q, P=P, x_lower=xl, x_upper=xu, u_lower=ul, u_upper=uu,
        halfspaces_A=HA, halfspaces_b=Hb, k_poles=k_poles, kf_poles=kf_poles, tube_method=method,
        tube_iterations=iters, tube_eps=eps, terminal_rule=rule, terminal_tol=tol, terminal_max_iter=max_iter,
        x0=x0, reference=ref, disturbance=dist, model=model, axis_model=axis_kind, tau_s=tau_s, delay_s=delay_s,
        e_lower=e_lower, e_upper=e_upper, k_poles_axis=tuple(k_axis), kf_poles_axis=tuple(kf_axis), vehicle=vehicle,
    )


def vehicle_section(r: Reader) -> dict[str, Any] | None:
    """[vehicle]: who a vehicle profile was identified on (offboard calibrate writes it). autopilot, firmware,
    airframe, calibrated, made_by and uid (hex) are text; system_id a whole number; parameters a table of the
    autopilot parameters that shape the response (name = number). None when the scenario has none."""
    v = r.table("vehicle", required=False)
    if not v:
        return None
    r.check_keys(v, "vehicle")
    out: dict[str, Any] = {}
    for k in ("autopilot", "firmware", "airframe", "calibrated", "made_by", "uid"):
        if k in v:
            if not isinstance(v[k], str) or len(v[k]) > 200:
                r.fail("vehicle", k, f"must be text (at most 200 characters), got {shown(v[k])}")
            out[k] = v[k]
    if "uid" in out and not re.fullmatch(r"[0-9a-f]{1,16}", out["uid"]):
        r.fail("vehicle", "uid", f"must be the board's uid as hex text (AUTOPILOT_VERSION.uid), got "
               f"{shown(out['uid'])}")
    if "system_id" in v:
        if not isinstance(v["system_id"], int) or isinstance(v["system_id"], bool) or not 1 <= v["system_id"] <= 255:
            r.fail("vehicle", "system_id", f"must be a MAVLink system id 1..255, got {shown(v['system_id'])}")
        out["system_id"] = v["system_id"]
    params = v.get("parameters", {})
    if not isinstance(params, dict):
        r.fail("vehicle", "parameters", "must be a table of NAME = number")
    for name, value in params.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            r.fail("vehicle", f"parameters.{name}", f"must be a finite number, got {shown(value)}")
    out["parameters"] = {str(k): float(val) for k, val in params.items()}
    if "autopilot" not in out:
        r.fail("vehicle", "autopilot", 'missing; give the autopilot ("px4", "ardupilot") the profile was made on')
    return out
