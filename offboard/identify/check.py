"""The design check on an identified scenario (offboard identify): does the tube MPC design accept it, and
if not, what would fit.

The check runs TubeDesign on the written scenario. Whatever it says, the check also asks the design
for each axis's K and Z (a copy of the scenario with U and X opened wide, so that the tube is built even when
the real U or X cannot hold it) and states: KZ against U, Z ⊕ (-E) against X, and, when one fails, which pole
pairs of the family (p, p - 0.1) fit and which |u| bound would. The tightest box X the tube can guarantee is
the bounding box of Z ⊕ (-E) (the true state x = x̄ + (x̂ - x̄) - (x̂ - x) with x̂ - x̄ in Z and x̂ - x in E; at
the reference x̄ = 0): X must strictly contain it.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from offboard.control.scenario import AXES
from offboard.errors import ConfigError

POLE_FAMILY = tuple(round(p, 2) for p in np.arange(0.40, 0.96, 0.05))  # (p, p - 0.1)
WIDE_U = 100.0  # m/s^2: U of the copy that only builds K and Z
WIDE_X = 1000.0  # m, m/s: X of that copy


def _e_box(sc) -> tuple[np.ndarray, np.ndarray]:
    el, eu = getattr(sc, "e_lower", None), getattr(sc, "e_upper", None)
    if el is None:
        return np.zeros(6), np.zeros(6)
    return np.asarray(el, float), np.asarray(eu, float)


def _tube_facts(sc, poles=None) -> dict:
    """Per axis: KZ range, Z's (p, v) bounding box and Z ⊕ (-E)'s, from the design itself on a copy of sc with U
    and X opened wide (and a horizon of 1: only K and Z are wanted). poles: other K poles (p1, p2)."""
    from offboard.control.design import TubeDesign
    from offboard.control.disturbance import wall_pull_bound

    # the wall pull of the real X (the wide copy's X would reach the wall)
    dist = replace(sc.disturbance, wall_pull_max_mps2=wall_pull_bound(sc.disturbance, sc.x_lower, sc.x_upper))
    wide = replace(sc, disturbance=dist, u_lower=np.full(3, -WIDE_U), u_upper=np.full(3, WIDE_U),
                   x_lower=np.full(6, -WIDE_X), x_upper=np.full(6, WIDE_X), x0=np.zeros(6), reference=np.zeros(3), N=1,
                   halfspaces_A=np.zeros((0, 6)), halfspaces_b=np.zeros(0))
    if poles is not None:
        wide = wide.with_poles(k_poles=poles)
    d = TubeDesign(wide)
    el, eu = _e_box(sc)
    out = {}
    for i, ax in enumerate(AXES):
        if len(d.axes) == 1:  # coupled: the per-axis parts of the product
            a = d.axes[0]
            Z, kz = a.Z_parts[i], (float(a.kz_lower[i]), float(a.kz_upper[i]))
        else:
            a = d.axes[i]
            Z, kz = getattr(a, "Z_pv", a.Z), (float(a.kz_lower[0]), float(a.kz_upper[0]))
        V = Z.vertices[:, :2]
        zl, zu = V.min(axis=0), V.max(axis=0)
        s = slice(2 * i, 2 * i + 2)
        out[ax] = {"kz": kz, "z_lower": zl, "z_upper": zu, "g_lower": zl - eu[s], "g_upper": zu - el[s]}
    return out


def _fits(sc, i: int, f: dict) -> tuple[bool, bool]:
    ul, uu = sc.u_lower[i], sc.u_upper[i]
    kz_ok = ul - f["kz"][0] < 0 < uu - f["kz"][1]
    xl, xu = sc.x_lower[2 * i:2 * i + 2], sc.x_upper[2 * i:2 * i + 2]
    z_ok = bool(np.all(f["g_lower"] > xl) and np.all(f["g_upper"] < xu))
    return bool(kz_ok), z_ok


def check_design(sc) -> dict:
    """Run the design on scenario sc and explain a refusal (module docstring)."""
    from offboard.control.design import TubeDesign

    out: dict[str, Any] = {"accepted": False, "reason": None, "axes": {}, "guaranteed_x_lower": None,
                           "guaranteed_x_upper": None}
    try:
        d = TubeDesign(sc)
        if not d.contains_initial_state(sc.x0):
            raise ConfigError(f"scenario {sc.source}: [initial] x0: {sc.x0.tolist()} is outside X_N = X̄_N ⊕ Z")
        d.require_invariant_terminal_set()
        out["accepted"] = True
    except ConfigError as exc:
        out["reason"] = str(exc)
    except ValueError as exc:  # e.g. a set operation on a degenerate W
        out["reason"] = f"scenario {sc.source}: the design failed ({exc})"
    try:
        facts = _tube_facts(sc)
    except (ConfigError, ValueError) as exc:
        out["reason"] = out["reason"] or str(exc)
        out["tube_error"] = f"the tube itself cannot be built for this W and K: {exc}"
        return out
    family = {}  # poles -> facts (or None: the design refused those poles)

    def with_poles(p):
        if p not in family:
            try:
                family[p] = _tube_facts(sc, (p, round(p - 0.1, 2)))
            except (ConfigError, ValueError):
                family[p] = None
        return family[p]

    gl, gu = np.zeros(6), np.zeros(6)
    el, eu = _e_box(sc)
    for i, ax in enumerate(AXES):
        f = facts[ax]
        kz_ok, z_ok = _fits(sc, i, f)
        s = slice(2 * i, 2 * i + 2)
        info = {"kz": list(f["kz"]), "u": [float(sc.u_lower[i]), float(sc.u_upper[i])],
                "z_lower": f["z_lower"].tolist(), "z_upper": f["z_upper"].tolist(),
                "e_lower": el[s].tolist(), "e_upper": eu[s].tolist(),
                "x_lower": sc.x_lower[s].tolist(), "x_upper": sc.x_upper[s].tolist(),
                "kz_in_u": kz_ok, "z_in_x": z_ok, "poles_ok": None, "poles_kz_in_u": None,
                "u_needed": float(max(-f["kz"][0], f["kz"][1]))}
        gl[s], gu[s] = f["g_lower"], f["g_upper"]
        info["guaranteed_with"] = f"the scenario's K (poles {sc.axis_k_poles(i) or 'lqr'})"
        if not (kz_ok and z_ok):
            both, kz_only = [], []
            for p in POLE_FAMILY:
                fp = with_poles(p)
                if fp is None:
                    continue
                a, b = _fits(sc, i, fp[ax])
                if a:
                    kz_only.append((p, fp[ax]))
                if a and b:
                    both.append((p, fp[ax]))
            if both:
                info["poles_ok"] = [[p, round(p - 0.1, 2)] for p, _ in both]
            if kz_only:
                p, fp = kz_only[0]
                info["poles_kz_in_u"] = {"poles": [p, round(p - 0.1, 2)], "z_lower": fp["z_lower"].tolist(),
                                         "z_upper": fp["z_upper"].tolist(), "g_lower": fp["g_lower"].tolist(),
                                         "g_upper": fp["g_upper"].tolist()}
                if not kz_ok:  # the tube needs KZ in U first: the guarantee is with those poles
                    gl[s], gu[s] = fp["g_lower"], fp["g_upper"]
                    info["guaranteed_with"] = f"K poles ({p:g}, {p - 0.1:.2g}), the fastest of the family with KZ ⊂ U"
            elif not kz_ok:
                info["guaranteed_with"] = (f"the scenario's K (poles {sc.axis_k_poles(i) or 'lqr'}), once U holds KZ "
                                           f"(|u| > {info['u_needed']:.3g} m/s²)")
        info["guaranteed_lower"], info["guaranteed_upper"] = gl[s].tolist(), gu[s].tolist()
        out["axes"][ax] = info
    out["guaranteed_x_lower"], out["guaranteed_x_upper"] = gl.tolist(), gu.tolist()
    if not out["accepted"]:
        out["what_if"] = _what_if(sc, out)
    return out


def _what_if(sc, chk: dict) -> dict:
    """The design again with U widened to hold KZ (+10 %) and X widened to hold Z ⊕ (-E) (x 1.5) where they do
    not: does the tube then exist, with this W, E and the scenario's K? (x0 is kept.)"""
    from offboard.control.design import TubeDesign

    ul, uu = sc.u_lower.copy(), sc.u_upper.copy()
    xl, xu = sc.x_lower.copy(), sc.x_upper.copy()
    for i, ax in enumerate(AXES):
        a = chk["axes"][ax]
        need = 1.1 * a["u_needed"]
        ul[i], uu[i] = min(ul[i], -need), max(uu[i], need)
        s = slice(2 * i, 2 * i + 2)
        g_lo = np.array(chk["guaranteed_x_lower"][s]) if a["kz_in_u"] else np.array(a["z_lower"]) - a["e_upper"]
        g_hi = np.array(chk["guaranteed_x_upper"][s]) if a["kz_in_u"] else np.array(a["z_upper"]) - a["e_lower"]
        xl[s] = np.minimum(xl[s], 1.5 * g_lo)
        xu[s] = np.maximum(xu[s], 1.5 * g_hi)
    alt = replace(sc, u_lower=ul, u_upper=uu, x_lower=xl, x_upper=xu)
    res = {"u_lower": ul.tolist(), "u_upper": uu.tolist(), "x_lower": xl.tolist(), "x_upper": xu.tolist(),
           "accepted": False, "reason": None, "x0_in_X_N": None}
    try:
        d = TubeDesign(alt)
        d.require_invariant_terminal_set()
        res["accepted"] = True
        res["x0_in_X_N"] = bool(d.contains_initial_state(sc.x0))
    except (ConfigError, ValueError) as exc:
        res["reason"] = str(exc)
    return res


def feasibility_lines(sc, chk: dict) -> list[str]:
    """What would make the design feasible, one line per axis that does not fit (and one per remedy)."""
    lines = []
    if chk.get("tube_error"):
        return [chk["tube_error"]]
    for ax, a in chk["axes"].items():
        if a["kz_in_u"] and a["z_in_x"]:
            continue
        poles = sc.axis_k_poles(AXES.index(ax)) or "lqr"
        ps = a["poles_ok"]
        fix_poles = f"K poles >= ({ps[0][0]:g}, {ps[0][1]:g})" if ps else None
        if not a["kz_in_u"]:
            lo, hi = a["kz"]
            ul, uu = a["u"]
            over = max(ul - lo, hi - uu)
            q = a["poles_kz_in_u"]
            alt = fix_poles or (f"K poles >= ({q['poles'][0]:g}, {q['poles'][1]:g}) (KZ ⊂ U only)" if q else None)
            lines.append(f"KZ ⊄ U on {ax} by {over:.3g} m/s²: |u| <= {a['u_needed'] * 1.001:.3g}"
                         + (f" or {alt}" if alt else "") + f" (K poles {poles}: K(x̂ - x̄) spans [{lo:.3g}, {hi:.3g}], "
                         f"U is [{ul:g}, {uu:g}])")
        if not a["z_in_x"]:
            gl, gu = a["guaranteed_lower"], a["guaranteed_upper"]
            lines.append(f"Z ⊕ (-E) ⊄ X on {ax}: it spans p in [{gl[0]:.3g}, {gu[0]:.3g}] m, v in [{gl[1]:.3g}, "
                         f"{gu[1]:.3g}] m/s; X is p in [{a['x_lower'][0]:g}, {a['x_upper'][0]:g}], v in "
                         f"[{a['x_lower'][1]:g}, {a['x_upper'][1]:g}]: X strictly larger than that"
                         + (f", or {fix_poles}" if fix_poles else ""))
        if ps:
            lines.append(f"  on {ax}, K poles from ({ps[0][0]:g}, {ps[0][1]:g}) to ({ps[-1][0]:g}, {ps[-1][1]:g}) "
                         "fit both KZ ⊂ U and Z ⊕ (-E) ⊂ X")
        elif a["poles_kz_in_u"]:
            q = a["poles_kz_in_u"]
            gl, gu = q["g_lower"], q["g_upper"]
            lines.append(f"  on {ax}, K poles >= ({q['poles'][0]:g}, {q['poles'][1]:g}) give KZ ⊂ U, but then Z ⊕ (-E) "
                         f"spans p in [{gl[0]:.3g}, {gu[0]:.3g}] m, v in [{gl[1]:.3g}, {gu[1]:.3g}] m/s: X must "
                         "contain that")
        else:
            lines.append(f"  on {ax}, no K poles (p, p - 0.1) with p in [{POLE_FAMILY[0]}, {POLE_FAMILY[-1]}] give "
                         "KZ ⊂ U: a larger U, or a smaller W (a better model, a better estimate)")
    if not lines and not chk.get("accepted", True) and chk.get("reason"):
        lines.append("KZ ⊂ U and Z ⊕ (-E) ⊂ X hold on (p, v) of every axis; the design refuses for another reason "
                     f"(its own words above), e.g. a lag state's tube against U: {chk['reason']}")
    return lines
