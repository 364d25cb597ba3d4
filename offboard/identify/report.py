"""The identification's outputs: the scenario TOML text, the design check on it, and the report (text, JSON).

The scenario keeps everything of its base (X, U, x0, Q, P, N, K, ...) and replaces three sections:
  [model]        the prediction model, ONE for every axis: kind ("double_integrator" | "first_order_lag"), tau_s,
                 delay_s (the base's top-level `model = ...` structure moves into it as `structure`);
  [disturbance]  W as a box, `w_lower` / `w_upper` in (w_p [m], w_v [m/s]) per paper axis: the one-step residuals
                 of that model ON THE STATE ESTIMATE (the state the controller acts on; a lag state is the
                 model's own, computed from u);
  [estimation]   E as a box, `e_lower` / `e_upper` in (p [m], v [m/s]) per axis: estimate minus truth, where a
                 log has truth (else the section is left out: E = {0}).

The design check runs TubeDesign on the written scenario. Whatever it says, the check also asks the design
for each axis's K and Z (a copy of the scenario with U and X opened wide, so that the tube is built even when
the real U or X cannot hold it) and states: KZ against U, Z ⊕ (-E) against X, and, when one fails, which pole
pairs of the family (p, p - 0.1) fit and which |u| bound would. The tightest box X the tube can guarantee is
the bounding box of Z ⊕ (-E) (the true state x = x̄ + (x̂ - x̄) - (x̂ - x) with x̂ - x̄ in Z and x̂ - x in E; at
the reference x̄ = 0): X must strictly contain it.
"""

from __future__ import annotations

import re
from dataclasses import replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from offboard.errors import ConfigError

AXES = ("x", "y", "z")
POLE_FAMILY = tuple(round(p, 2) for p in np.arange(0.40, 0.96, 0.05))  # (p, p - 0.1)
WIDE_U = 100.0  # m/s^2: U of the copy that only builds K and Z
WIDE_X = 1000.0  # m, m/s: X of that copy
_HEADER = re.compile(r"^\s*\[")
REPLACED = ("[disturbance]", "[model]", "[estimation]", "[tube]")


def base_text(base: str | None) -> tuple[str, str]:
    """(text, name) of the base scenario (None: the package's paper scenario)."""
    if base is None:
        return resources.files("offboard").joinpath("scenarios", "paper.toml").read_text(), "paper.toml"
    p = Path(base)
    try:
        return p.read_text(encoding="utf-8"), p.name
    except FileNotFoundError:
        raise ConfigError(f"--base {base}: file not found; give an existing scenario TOML") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--base {base}: cannot read ({getattr(exc, 'strerror', None) or exc}); "
                          "check the path") from None


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"


def scenario_text(text: str, name: str, w_lower: np.ndarray, w_upper: np.ndarray, comments: list[str],
                  model: dict | None = None, e_box: tuple | None = None, model_comments=(), e_comments=()) -> str:
    """The base TOML text with `name`, [disturbance], [model] and [estimation] replaced (others kept verbatim).

    model: {"kind", "tau_s", "delay_s"} (None: no [model] section, the base's top level `model` kept);
    e_box: (e_lower (6,), e_upper (6,)) or None (no [estimation]: E = {0})."""
    lines = text.splitlines()
    first_header = next((i for i, ln in enumerate(lines) if _HEADER.match(ln)), len(lines))
    out, named, structure = [], False, None
    for ln in lines[:first_header]:
        if re.match(r"^\s*name\s*=", ln):
            out.append(f"name = {_toml_str(name)}")
            named = True
        elif model is not None and re.match(r"^\s*model\s*=", ln):
            m = re.match(r'^\s*model\s*=\s*"([a-z_]+)"', ln)
            structure = m.group(1) if m else None  # moves into [model] structure (TOML: one key, one meaning)
        else:
            out.append(ln)
    if not named:
        out.insert(0, f"name = {_toml_str(name)}")
    kept, skip = [], False
    for ln in lines[first_header:]:
        if _HEADER.match(ln):
            head = ln.strip()
            skip = any(head.startswith(h) for h in REPLACED) or (
                model is not None and head.startswith("[model."))
            if not skip and model is not None and head.startswith("[model"):
                skip = True
        if not skip:
            kept.append(ln)
    while kept and not kept[-1].strip():
        kept.pop()
    blocks = []
    if model is not None:
        blocks += [""] + ["[model]"] + [f"# {c}" for c in model_comments] + [
            f"kind = {_toml_str(model['kind'])}",
            f"tau_s = {_num_or_list(model['tau_s'])}         # s, first-order lag of the achieved acceleration "
            "(0: none)",
            f"delay_s = {_num_or_list(model['delay_s'])}       # s, pure delay from the setpoint to the achieved "
            "acceleration",
        ] + ([f"structure = {_toml_str(structure)}"] if structure else []) + [
            "", "[tube]",
            "# the template RPI set (sets.template_rpi): the least RPI polytope of a fixed set of normals; its "
            "bound on",
            "# K z is tighter than Z_6's, and it has few facets in 3-D (the lag's (p, v, a) axes)",
            'method = "template"']
    blocks += [""] + ["[disturbance]"] + [f"# {c}" for c in comments] + [
        "# W as a box in (w_p [m], w_v [m/s]) per paper axis: (p_x, v_x, p_y, v_y, p_z, v_z)",
        f"w_lower = {_fmt(w_lower)}",
        f"w_upper = {_fmt(w_upper)}",
    ]
    if e_box is not None:
        blocks += [""] + ["[estimation]"] + [f"# {c}" for c in e_comments] + [
            "# E (estimate - truth) as a box in (p [m], v [m/s]) per paper axis: (p_x, v_x, p_y, v_y, p_z, v_z)",
            f"e_lower = {_fmt(e_box[0])}",
            f"e_upper = {_fmt(e_box[1])}",
        ]
    return "\n".join(out + kept + blocks) + "\n"


def _num_or_list(v) -> str:
    a = np.atleast_1d(np.asarray(v, float))
    if len(a) == 1 or np.all(a == a[0]):
        return f"{a[0]:.4g}"
    return "[" + ", ".join(f"{x:.4g}" for x in a) + "]"


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


# ------------------------------------------------------------------------------------------------ design check
def _e_box(sc) -> tuple[np.ndarray, np.ndarray]:
    el, eu = getattr(sc, "e_lower", None), getattr(sc, "e_upper", None)
    if el is None:
        return np.zeros(6), np.zeros(6)
    return np.asarray(el, float), np.asarray(eu, float)


def _tube_facts(sc, poles=None) -> dict:
    """Per axis: KZ range, Z's (p, v) bounding box and Z ⊕ (-E)'s, from the design itself on a copy of sc with U
    and X opened wide (and a horizon of 1: only K and Z are wanted). poles: other K poles (p1, p2)."""
    from offboard.control.design import TubeDesign

    wide = replace(sc, u_lower=np.full(3, -WIDE_U), u_upper=np.full(3, WIDE_U), x_lower=np.full(6, -WIDE_X),
                   x_upper=np.full(6, WIDE_X), x0=np.zeros(6), reference=np.zeros(3), N=1,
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
        info["guaranteed_with"] = f"the scenario's K (poles {sc.k_poles or 'lqr'})"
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
                info["guaranteed_with"] = (f"the scenario's K (poles {sc.k_poles or 'lqr'}), once U holds KZ "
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
    poles = sc.k_poles or "lqr"
    for ax, a in chk["axes"].items():
        if a["kz_in_u"] and a["z_in_x"]:
            continue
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


# ------------------------------------------------------------------------------------------------ report text
def _share(x) -> str:
    return "n/a" if x is None else f"{100 * x:.2f} %"


def report_text(res: dict) -> str:
    """The readable report of an identification result (the dict also printed by --json)."""
    L = []
    for f in res["flights"]:
        L.append(f"flight {f['name']} ({f['kind']}): {f['segments']} acceleration segments, {f['seconds']:.1f} s; "
                 f"fit on {f['fit_source']}")
        for n in f["notes"]:
            L.append(f"  note: {n}")
    L.append(f"paper axes x = N, y = E, z = up; dt {res['dt']} s; held-out split: {res['holdout']}; "
             f"fit score: RMS of the {res['window_steps']}-step velocity prediction error (m/s)")
    L.append("model per axis (fit / held-out score):")
    for ax, m in res["models"].items():
        sc = "  ".join(f"{k} {v['fit']:.4f}/{v['held']:.4f}" for k, v in m["scores"].items())
        flag = f"  [{m['warning']}]" if m.get("warning") else ""
        L.append(f"  {ax}: {m['model']:9s} tau {m['tau_s']:.3f} s, delay {m['delay_s']:.3f} s{flag}")
        L.append(f"      {sc}")
        lg = m["scores"]["lag"]
        L.append(f"      (lag alone: tau {lg['tau_s']:.3f} s; "
                 f"lag+delay: tau {m['scores']['lag+delay']['tau_s']:.3f} s, "
                 f"delay {m['scores']['lag+delay']['delay_s']:.3f} s)")
    sm = res["scenario_model"]
    if np.ndim(sm["tau_s"]) == 0:
        L.append(f"scenario [model]: kind {sm['kind']}, tau_s {sm['tau_s']:.3f}, delay_s {sm['delay_s']:.3f} "
                 f"(one model for every axis: {sm['from']}, the candidate with the smallest W on the estimate on x and"
                 " y: " + ", ".join(f"{c['from']} {c['score']:.3g}" for c in sm["candidates"]) + " m/s)")
    else:
        L.append(f"scenario [model]: kind {sm['kind']}, tau_s {_num_or_list(sm['tau_s'])}, delay_s "
                 f"{_num_or_list(sm['delay_s'])} s ({sm['from']}; --one-model would take "
                 f"{sm['one_model']['from']})")
    L.append(f"W, one-step residual set, coverage target {100 * res['coverage']:.2f} % "
             f"(margin {res['margin']:g} of its half-width):")
    sp = res.get("W_split")
    if sp:
        L.append(f"  written W = W_model ⊕ W_estimation: the model's residuals on truth (below) plus the estimator's "
                 f"one-step change e+ - A e at ±{sp['sigmas']:g} sigma ({sp['tail_per_component']:.2g} of a Gaussian's"
                 " steps outside, per component):")
        for ax, st in sp["estimation"].items():
            L.append(f"    {ax}: d_p sigma {st['sigma'][0]:.3g} m, d_v sigma {st['sigma'][1]:.3g} m/s over {st['n']} "
                     f"airborne steps; box p [{st['lower'][0]:.4g}, {st['upper'][0]:.4g}], v [{st['lower'][1]:.4g}, "
                     f"{st['upper'][1]:.4g}]")
    for key, title in (("scenario", "written ([model] above, on the estimate: the state the controller acts on)"),
                       ("model_on_truth", "W_model: [model] on the true state"),
                       ("estimate_empirical", "the estimate's own residuals as an empirical set (--sigmas 0)"),
                       ("estimate_di", "double integrator on the estimate (what the paper's model would need)"),
                       ("truth_di", "double integrator, on truth where the log has it (else the estimate)"),
                       ("chosen", "chosen model, on the fit source")):
        sets_ = res["W"].get(key)
        if not sets_:
            continue
        L.append(f"  {title}:")
        for ax, s in sets_.items():
            lo, hi = s["lower"], s["upper"]
            need = s.get("held_out_margin_needed")
            short = s["held_out_share_inside"] is not None and s["held_out_share_inside"] < res["coverage"]
            L.append(f"    {ax}: w_p in [{lo[0]:.4g}, {hi[0]:.4g}] m, w_v in [{lo[1]:.4g}, {hi[1]:.4g}] m/s; "
                     f"inside: fit {_share(s['fit_share_inside'])} of {s['n_fit']}, held-out "
                     f"{_share(s['held_out_share_inside'])} of {s['n_held_out']}"
                     + (f" (BELOW the target; --margin {need:.2g} would hold it)" if short and need is not None else
                        " (BELOW the target)" if short else ""))
    poly = res["W"].get("scenario_polytope")
    if poly:
        L.append("  the same residuals as an 8-facet polytope (the scenario takes a box; area against the box):")
        for ax, s in poly.items():
            L.append(f"    {ax}: area {s['area']:.3g} vs box {s['box_area']:.3g} "
                     f"({100 * s['area'] / s['box_area']:.0f} %); "
                     f"held-out inside {_share(s['held_out_share_inside'])}")
    if res.get("E"):
        L.append("E, estimation error (estimate - truth) while airborne (truth 1 m above its start), box; held out: "
                 + ("the last flight with truth" if res.get("E_holdout") == "last-flight" else
                    "the later half of each flight") + ":")
        for ax, s in res["E"].items():
            lo, hi = s["lower"], s["upper"]
            md = s["median"]
            L.append(f"    {ax}: p in [{lo[0]:.4g}, {hi[0]:.4g}] m, v in [{lo[1]:.4g}, {hi[1]:.4g}] m/s "
                     f"(median {md[0]:.3g} m, "
                     f"{md[1]:.3g} m/s); inside: fit {_share(s['fit_share_inside'])} of {s['n_fit']}, held-out "
                     f"{_share(s['held_out_share_inside'])} of {s['n_held_out']}")
    else:
        L.append("E: no truth in these logs")
    d = res["design"]
    ex = res.get("excitation")
    if ex:
        L.append(f"excitation flown on {ex['autopilot']} ({ex['url']}): {ex['doublets_flown']} doublets, "
                 f"{ex['doublets_cut']} cut short to stay in the ±{ex['box_m']:g} m box; largest excursion from the "
                 f"hold point {ex['max_excursion_m']:.3f} m; tlog {ex['tlog']}")
        for n in ex.get("cut", []):
            L.append(f"  {n}")
    L.append(f"scenario written: {res['out']} (base {res['base']})")
    if d["accepted"]:
        L.append("design: ACCEPTED")
    else:
        L.append(f"design: REFUSED: {d['reason']}")
        for ln in d.get("feasibility", []):
            L.append(f"  {ln}")
        wi = d.get("what_if")
        if wi:
            u = ", ".join(f"{ax} ±{max(-lo, hi):.3g}"
                          for ax, lo, hi in zip(AXES, wi["u_lower"], wi["u_upper"], strict=True))
            if wi["accepted"]:
                L.append(f"  with U widened to hold KZ (+10 %: {u} m/s²) and X to hold 1.5 Z, this W and K give a tube "
                         f"(design accepts; x0 {'in' if wi['x0_in_X_N'] else 'NOT in'} X_N)")
            else:
                L.append(f"  even with U widened to hold KZ ({u} m/s²) and X to hold 1.5 Z the design refuses: "
                         f"{wi['reason']}")
    gl, gu = d["guaranteed_x_lower"], d["guaranteed_x_upper"]
    if gl is None:
        return "\n".join(L)
    L.append("tightest X the tube can guarantee: the bounding box of Z ⊕ (-E) (the true x stays in x̄ ⊕ Z ⊕ (-E)); "
             "X must be strictly larger:")
    for i, ax in enumerate(AXES):
        L.append(f"    {ax}: p in [{gl[2 * i]:.4g}, {gu[2 * i]:.4g}] m, "
                 f"v in [{gl[2 * i + 1]:.4g}, {gu[2 * i + 1]:.4g}] m/s"
                 f"  with {d['axes'][ax]['guaranteed_with']}")
    L.append("per axis:")
    for i, ax in enumerate(AXES):
        w = res["W"]["scenario"][ax]
        e = (res.get("E") or {}).get(ax)
        a = d["axes"][ax]
        L.append(f"  {ax}: model {res['models'][ax]['model']} (scenario: {sm['kind']}); "
                 f"W p ±{max(-w['lower'][0], w['upper'][0]):.3g} m, "
                 f"v ±{max(-w['lower'][1], w['upper'][1]):.3g} m/s, "
                 f"held-out inside {_share(w['held_out_share_inside'])}; "
                 + (f"E p ±{max(-e['lower'][0], e['upper'][0]):.3g} m, "
                    f"v ±{max(-e['lower'][1], e['upper'][1]):.3g} m/s, "
                    f"held-out inside {_share(e['held_out_share_inside'])}; " if e else "E {0} (no truth); ")
                 + f"{'fits' if a['kz_in_u'] and a['z_in_x'] else 'does NOT fit'} (KZ ⊂ U {a['kz_in_u']}, "
                 f"Z ⊕ (-E) ⊂ X {a['z_in_x']}); guaranteed p ±{max(-gl[2 * i], gu[2 * i]):.3g} m, "
                 f"v ±{max(-gl[2 * i + 1], gu[2 * i + 1]):.3g} m/s")
    return "\n".join(L)
