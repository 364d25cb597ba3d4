"""The identification's outputs: the scenario TOML text and the readable report (text; the JSON is its dict).

The scenario keeps everything of its base (X, U, x0, Q, P, N, K, ...) and replaces three sections:
  [model]        the prediction model, ONE for every axis: kind ("double_integrator" | "first_order_lag"), tau_s,
                 delay_s (the base's top-level `model = ...` structure moves into it as `structure`);
  [disturbance]  W as a box, `w_lower` / `w_upper` in (w_p [m], w_v [m/s]) per paper axis: the one-step residuals
                 of that model ON THE STATE ESTIMATE (the state the controller acts on; a lag state is the
                 model's own, computed from u);
  [estimation]   E as a box, `e_lower` / `e_upper` in (p [m], v [m/s]) per axis: estimate minus truth, where a
                 log has truth (else the section is left out: E = {0}).

The design check on that scenario is offboard/identify/check.py.
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

import numpy as np

from offboard.errors import ConfigError

AXES = ("x", "y", "z")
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


def load_base(base: str | None):
    """(text, name, Scenario) of the base scenario; ConfigError (one line) for a file that is not valid TOML."""
    import tomllib

    from offboard.control.scenario import parse_scenario

    text, name = base_text(base)
    try:
        return text, name, parse_scenario(tomllib.loads(text), name)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--base {name}: not valid TOML ({exc}); fix the syntax") from None


def vector_text(v: np.ndarray) -> str:
    """A vector as a TOML array of numbers, 6 significant digits."""
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"


def scenario_text(text: str, name: str, w_lower: np.ndarray, w_upper: np.ndarray, comments: list[str],
                  model: dict | None = None, e_box: tuple | None = None, model_comments=(), e_comments=(),
                  link_jitter_s: float = 0.0) -> str:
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
        f"w_lower = {vector_text(w_lower)}",
        f"w_upper = {vector_text(w_upper)}",
    ] + ([f"link_jitter_s = {link_jitter_s:.6g}   # s, ± setpoint arrival jitter that W holds a term for"]
         if link_jitter_s > 0 else [])
    if e_box is not None:
        blocks += [""] + ["[estimation]"] + [f"# {c}" for c in e_comments] + [
            "# E (estimate - truth) as a box in (p [m], v [m/s]) per paper axis: (p_x, v_x, p_y, v_y, p_z, v_z)",
            f"e_lower = {vector_text(e_box[0])}",
            f"e_upper = {vector_text(e_box[1])}",
        ]
    return "\n".join(out + kept + blocks) + "\n"


def _num_or_list(v) -> str:
    a = np.atleast_1d(np.asarray(v, float))
    if len(a) == 1 or np.all(a == a[0]):
        return f"{a[0]:.4g}"
    return "[" + ", ".join(f"{x:.4g}" for x in a) + "]"


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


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
    half = res.get("W_link_half_widths")
    if half:
        from offboard.identify.link_timing import half_widths_text

        L.append(f"  its W is the W above ⊕ W_link for a setpoint up to ±{1e3 * res['link_jitter_s']:g} ms off the "
                 f"time assumed (--link-jitter): half-widths {half_widths_text(half)}")
    if res.get("jitter_budget_s") is not None:
        L.append(f"link jitter budget: the design accepts W ⊕ W_link up to ±{1e3 * res['jitter_budget_s']:.1f} ms "
                 "(fly over a link whose setpoints arrive within that of the time assumed, and give it as "
                 "--link-jitter)")
    elif res.get("budget_asked"):
        L.append("link jitter budget: none (the design refuses this W without a link term)")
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
