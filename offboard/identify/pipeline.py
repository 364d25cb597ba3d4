"""The identification itself, from flight logs to a scenario: `offboard identify` and `offboard calibrate` run it.

``identify_logs(options, logs, text, base_name, base)`` reads the logs, checks that they excite every axis
enough to bound W (offboard.identify.sufficiency), fits the per-axis models, computes W (and E where the logs
have truth), writes the scenario text and runs the design check on it. ``options`` holds the fit's settings,
named as `offboard identify`'s options (coverage, margin, sigmas, holdout, window, same_flight, one_model,
link_jitter, jitter_budget, out, allow_weak_excitation).

Frames: the readers convert NED to the paper's axes; everything here is paper axes, SI units.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offboard.errors import ConfigError


@dataclass
class Identified:
    """What an identification gives: the scenario's text, the scenario (None when refused), the report dict."""

    text: str
    scenario: Any
    result: dict


def _split_sets(w, roles, coverage, margin, n_facets=4, symmetric=True) -> dict:
    from offboard.identify.residual_set import fit_set

    out = {}
    for i, ax in enumerate(("x", "y", "z")):
        wf, wh = w[roles == "fit", i], w[roles == "held", i]
        if len(wf) < 2:
            raise ConfigError("too few samples on acceleration setpoints to fit W (need at least 2 per axis in the "
                              "fit part); fly longer excitation segments")
        out[ax] = fit_set(wf, wh, coverage, margin, n_facets, symmetric=symmetric)
    return out


def _pair_logs(paths: list[str]) -> list[tuple[str, str | None]]:
    """LOG arguments -> [(flight log, truth log or None)]: a truth CSV gives truth to the tlog right before it."""
    from offboard.identify.readers import is_truth_log

    out: list[tuple[str, str | None]] = []
    for p in paths:
        if is_truth_log(p):
            if not out or out[-1][1] is not None:
                raise ConfigError(f"{p}: a truth log must follow the tlog of its flight (offboard identify "
                                  "flight.tlog truth.csv)")
            out[-1] = (out[-1][0], p)
        else:
            out.append((p, None))
    return out


def choose_model(models, fit, est, dt: float, coverage: float, margin: float) -> dict:
    """The ONE model the scenario holds for every axis, from the per-axis fits.

    Candidates: each axis's fitted model taken whole (kind, tau, delay: mixing one axis's tau with another's
    delay would make a model no axis fitted) and the double integrator. Each is scored by the W it leaves ON
    THE ESTIMATE on the horizontal axes (the fit part's box: sum over x and y of w_p / dt + w_v, m/s), the set
    the tube must absorb; the smallest wins. x and y fly through the same attitude loop and should agree; where
    they do not, this keeps the model under which both residual sets are small together. z's own fit is a
    candidate too, but z is not scored: its thrust response differs, and under the chosen model it lands in z's W."""
    from offboard.identify.residual_set import fit_set

    cands = {("di", 0.0, 0.0): "the double integrator"}
    for m in models:
        if m.excitation < fit.MIN_EXCITATION:
            continue
        lag = m.model in ("lag", "lag+delay") and m.tau_s >= 0.01 * dt
        key = ("lag" if lag else "di", round(m.tau_s, 6) if lag else 0.0, round(m.delay_s, 6))
        cands.setdefault(key, f"axis {m.axis}'s {m.model}")
    scored = []
    for (kind, tau, delay), src in cands.items():
        w, r = fit.residuals(est, tau, delay)
        score = 0.0
        for i in range(2):
            s = fit_set(w[r == "fit", i], None, coverage, margin, 4, symmetric=True)
            half = np.maximum(-s.lower, s.upper)
            score += half[0] / dt + half[1]
        scored.append((score, kind, tau, delay, src))
    score, kind, tau, delay, src = min(scored, key=lambda c: c[0])
    return {"kind": "first_order_lag" if kind == "lag" else "double_integrator", "tau_s": float(tau),
            "delay_s": float(delay), "from": src, "score": float(score),
            "candidates": [{"kind": k, "tau_s": t, "delay_s": d, "from": f, "score": float(sc)}
                           for sc, k, t, d, f in sorted(scored)]}


def _per_axis(models, one: dict, fit, pick) -> tuple[list[float], list[float], list[str]]:
    """Per axis (tau, delay, where from) = pick(axis model); an axis too weakly excited to be fitted keeps the
    one-model choice ``one``."""
    tau, delay, src = [], [], []
    for m in models:
        if m.excitation < fit.MIN_EXCITATION:
            t, d, s = (float(one["tau_s"]) if one["kind"] == "first_order_lag" else 0.0, float(one["delay_s"]),
                       f"{m.axis}: the one-model choice (too little excitation)")
        else:
            t, d, s = pick(m)
        tau.append(t)
        delay.append(d)
        src.append(s)
    return tau, delay, src


def per_axis_model(models, one: dict, fit, dt: float) -> dict:
    """Each axis's own fitted model (an axis too weakly excited to be fitted keeps the one-model choice):
    kind "first_order_lag" when any axis has a lag (tau 0 on the others), tau_s and delay_s per axis."""
    def own(m) -> tuple[float, float, str]:
        lag = m.model in ("lag", "lag+delay") and m.tau_s >= 0.01 * dt
        return (round(float(m.tau_s), 6) if lag else 0.0), round(float(m.delay_s), 6), f"{m.axis}: {m.model}"

    tau, delay, src = _per_axis(models, one, fit, own)
    kind = "first_order_lag" if any(t > 0 for t in tau) else "double_integrator"
    return {**one, "kind": kind, "tau_s": tau, "delay_s": delay, "from": "each axis's own fit (" + ", ".join(src)
            + ")", "one_model": {k: one[k] for k in ("kind", "tau_s", "delay_s", "from")}}


W_TAUS = (0.0, 0.02, 0.04, 0.06, 0.08, 0.1, 0.125, 0.15, 0.175, 0.2, 0.25, 0.3, 0.4)
W_DELAYS = tuple(round(0.025 * k, 3) for k in range(13))  # 0 .. 0.3 s


def smallest_w_model(models, one: dict, fit, est, dt: float, coverage: float, margin: float) -> dict:
    """Per axis the (lag tau, delay) of a grid that leaves the smallest W on the estimate's fit part (w_p / dt +
    w_v, m/s): the tube absorbs W, so the model it wants is the one under which W is smallest (`offboard
    calibrate`; identify picks by the held-out prediction score). The held-out part then checks W's coverage.
    An axis too weakly excited to be fitted keeps the one-model choice."""
    from offboard.identify.residual_set import fit_set

    best = [(np.inf, 0.0, 0.0)] * 3
    for tau in W_TAUS:
        for delay in W_DELAYS:
            w, r = fit.residuals(est, tau, delay)
            for i in range(3):
                s = fit_set(w[r == "fit", i], None, coverage, margin, 4, symmetric=True)
                half = np.maximum(-s.lower, s.upper)
                score = float(half[0] / dt + half[1])
                if score < best[i][0]:
                    best[i] = (score, tau, delay)
    index = {m.axis: i for i, m in enumerate(models)}

    def smallest(m) -> tuple[float, float, str]:
        score, tau, delay = best[index[m.axis]]
        return float(tau), float(delay), f"{m.axis}: W {score:.3g} m/s"

    tau_s, delay_s, src = _per_axis(models, one, fit, smallest)
    kind = "first_order_lag" if any(t > 0 for t in tau_s) else "double_integrator"
    return {**one, "kind": kind, "tau_s": tau_s, "delay_s": delay_s,
            "from": "each axis's smallest W on a (tau, delay) grid (" + ", ".join(src) + ")",
            "one_model": {k: one[k] for k in ("kind", "tau_s", "delay_s", "from")}}


def _model_name(m: dict) -> str:
    tau, delay = np.atleast_1d(m["tau_s"]), np.atleast_1d(m["delay_s"])
    if len(tau) == 1 and len(delay) == 1:
        return ((f"first-order lag tau {tau[0]:.3f} s" if m["kind"] == "first_order_lag" else "double integrator")
                + (f" after a delay of {delay[0]:.3f} s" if delay[0] > 0 else ""))
    return "per axis: " + ", ".join(
        f"{ax} " + (f"lag tau {t:.3f} s" if t > 0 else "double integrator") + (f" + delay {d:.3f} s" if d > 0 else "")
        for ax, t, d in zip("xyz", np.broadcast_to(tau, 3), np.broadcast_to(delay, 3), strict=True))


def identify_logs(args, logs: list[str], text: str, base_name: str, base, flown: dict | None = None,
                  write: bool = True) -> Identified:
    """Identify from ``logs`` on the base scenario (module docstring); with ``write``, the scenario goes to
    args.out."""
    from offboard.control.scenario import parse_scenario
    from offboard.identify import fit
    from offboard.identify.check import check_design, feasibility_lines
    from offboard.identify.readers import attach_truth, merge_same_flight, read_flight, read_truth_log
    from offboard.identify.report import scenario_text
    from offboard.identify.residual_set import airborne_errors, fit_set
    from offboard.identify.sufficiency import check_excitation

    dt = base.dt
    pairs = _pair_logs(logs)
    if args.holdout == "last-flight" and len(pairs) < 2:
        raise ConfigError("--holdout last-flight: needs two or more LOGs (the last one is held out); give more "
                          "logs or use --holdout halves")
    flights = []
    for log, truth in pairs:
        f = read_flight(log)
        if truth is not None:
            f = attach_truth(f, read_truth_log(truth), Path(truth).name)
        flights.append(f)
    if args.same_flight:
        flights = [merge_same_flight(flights)]

    data = fit.sample(flights, dt, source="auto", holdout=args.holdout)
    if not data.valid.any():
        raise ConfigError(f"the acceleration segments are too short for dt = {dt:g} s; fly longer segments")
    excitation = check_excitation(data, base, refuse=not getattr(args, "allow_weak_excitation", False))
    all_truth = all(s == "truth" for s in data.sources)
    H = max(1, round(args.window / dt)) if args.window else (1 if all_truth else max(1, round(0.5 / dt)))
    models = fit.fit_axes(data, H)
    tau = np.array([m.tau_s for m in models])
    delay = np.array([m.delay_s for m in models])
    est = fit.sample(flights, dt, source="estimate", holdout=args.holdout)
    chosen = choose_model(models, fit, est, dt, args.coverage, args.margin)
    if getattr(args, "model_by", "prediction") == "w":
        chosen = smallest_w_model(models, chosen, fit, est, dt, args.coverage, args.margin)
    elif not args.one_model:
        chosen = per_axis_model(models, chosen, fit, dt)
    w_est, r_est = fit.residuals(est, np.asarray(chosen["tau_s"]), np.asarray(chosen["delay_s"]))
    W_scn = _split_sets(w_est, r_est, args.coverage, args.margin)
    W = {"scenario": W_scn, "scenario_polytope": _split_sets(w_est, r_est, args.coverage, args.margin, n_facets=8)}
    split = None
    if args.sigmas > 0 and all_truth:  # W = the model's part (on truth) ⊕ the estimator's one-step change
        from offboard.identify.split_w import estimation_steps, gaussian_tail, summed_box

        steps = estimation_steps(flights, dt, args.sigmas)
        if steps is not None:
            w_m, r_m = fit.residuals(data, np.asarray(chosen["tau_s"]), np.asarray(chosen["delay_s"]))
            W_model = _split_sets(w_m, r_m, args.coverage, args.margin)
            W["estimate_empirical"] = W_scn
            W["model_on_truth"] = W_model
            W_scn = {ax: summed_box(W_model[ax], steps[ax], w_est[r_est == "held", i], args.coverage, args.margin)
                     for i, ax in enumerate(("x", "y", "z"))}
            W["scenario"] = W_scn
            split = {"sigmas": args.sigmas, "tail_per_component": gaussian_tail(args.sigmas),
                     "estimation": {ax: st.to_dict() for ax, st in steps.items()}}
    if chosen["kind"] != "double_integrator" or np.any(np.asarray(chosen["delay_s"]) > 0):
        w_di, r_di = fit.residuals(est, 0.0, 0.0)
        W["estimate_di"] = _split_sets(w_di, r_di, args.coverage, args.margin)
    if any(f.truth is not None for f in flights):
        w_t, r_t = fit.residuals(data, 0.0, 0.0)
        W["truth_di"] = _split_sets(w_t, r_t, args.coverage, args.margin)
    w_c, r_c = fit.residuals(data, tau, delay)
    W["chosen"] = _split_sets(w_c, r_c, args.coverage, args.margin)

    E = None
    errs = [(k, *airborne_errors(fl.estimate, fl.truth)) for k, fl in enumerate(flights)
            if fl.truth is not None and fl.truth.origin_known]
    errs = [x for x in errs if len(x[1]) >= 4]
    by_flight = args.holdout == "last-flight" and len(errs) >= 2
    parts_f: list[np.ndarray] = []
    parts_h: list[np.ndarray] = []
    for j, (_k, t, e) in enumerate(errs):
        if by_flight:  # the last flight with truth is held out
            (parts_h if j == len(errs) - 1 else parts_f).append(e)
        else:  # the later half of each flight is held out (a drifting error shows as poor coverage)
            mid = 0.5 * (t[0] + t[-1])
            parts_f.append(e[t < mid])
            parts_h.append(e[t >= mid])
    if parts_f:
        ef = np.concatenate(parts_f)
        eh = np.concatenate(parts_h) if parts_h else None
        if split is not None:  # the error's spread, not one flight's extremes (see offboard/identify/split_w.py)
            from offboard.identify.split_w import error_box

            E = {ax: error_box(ef[:, i], None if eh is None else eh[:, i], args.sigmas, args.coverage, args.margin)
                 for i, ax in enumerate(("x", "y", "z"))}
        else:
            E = {ax: fit_set(ef[:, i], None if eh is None else eh[:, i], args.coverage, args.margin)
                 for i, ax in enumerate(("x", "y", "z"))}

    lo = np.concatenate([W_scn[ax].lower for ax in ("x", "y", "z")])
    hi = np.concatenate([W_scn[ax].upper for ax in ("x", "y", "z")])
    jitter = float(args.link_jitter or 0.0)
    link_half = None
    if jitter > 0:  # W ⊕ W_link (offboard/identify/link_timing.py)
        from offboard.identify.link_timing import half_widths_text, link_timing_box

        link_half = link_timing_box(dt, chosen["tau_s"], base.u_lower, base.u_upper, jitter)
        lo, hi = lo - link_half, hi + link_half
    names = ", ".join(f"{f.name} ({f.kind})" for f in flights)
    held = ", ".join(f"{ax} {100 * (s.held_share or 0):.2f} %" for ax, s in W_scn.items())
    model_name = _model_name(chosen)
    w_text = (
        f"W: one-step residuals of the state estimate (the state the controller acts on) under [model] ({model_name};"
        " a lag state is the model's own, from u), box symmetric about their median at "
        f"{100 * args.coverage:.2f} % coverage + {args.margin:g} of its half-width; held-out share inside: {held}."
    ) if split is None else (
        f"W = W_model + W_estimation (a box sum): W_model, the residuals of the TRUE state under [model] ({model_name};"
        f" a lag state is the model's own, from u), box symmetric about their median at {100 * args.coverage:.2f} % "
        f"coverage + {args.margin:g} of its half-width; W_estimation, the estimator's one-step change "
        f"(e+ - A e, over every airborne sample) at its median ± {args.sigmas:g} standard deviations "
        f"({split['tail_per_component']:.2g} of a Gaussian's steps outside, per component); held-out share of the "
        f"estimate's residuals inside: {held}.")
    if link_half is not None:
        w_text += (f" Then ⊕ W_link, the link's timing: a setpoint taking effect up to ±{1e3 * jitter:g} ms off the "
                   "time assumed, at any change of command inside U (|w_v| <= 2 j Δu c, |w_p| <= that × dt; c "
                   f"for a lag's spread): half-widths {half_widths_text(link_half)} (link_jitter_s).")
    comments = [
        f"Identified by `offboard identify` from {names}; dt {dt} s; base {base_name}.",
        w_text,
        "This W replaces the base's [disturbance] model (wall, random, tracking): a log holds "
        "whatever the flight met.",
    ]
    model_comments = [
        "Per-axis fits: " + "; ".join(f"{m.axis} {m.model} tau {m.tau_s:.3f} s delay {m.delay_s:.3f} s"
                                      for m in models) + ".",
    ] + ([
        f"ONE model for every axis (--one-model): {chosen['from']}, of the candidates (each axis's fit, the double "
        "integrator) the one whose W on the",
        "estimate is smallest on x and y (sum of w_p / dt + w_v: "
        + ", ".join(f"{c['from']} {c['score']:.3g}" for c in chosen["candidates"]) + " m/s).",
    ] if args.one_model else [
        "Each axis keeps its own fit (tau_s and delay_s per axis x, y, z; tau 0: no lag on that axis).",
    ])
    e_box = e_comments = None
    if E is not None:
        e_lo = np.concatenate([E[ax].lower for ax in ("x", "y", "z")])
        e_hi = np.concatenate([E[ax].upper for ax in ("x", "y", "z")])
        e_box = (np.minimum(e_lo, 0.0), np.maximum(e_hi, 0.0))
        e_held = ", ".join(f"{ax} {100 * (s.held_share or 0):.2f} %" for ax, s in E.items())
        e_comments = [f"E: estimate minus truth while airborne, box at {100 * args.coverage:.2f} % coverage + "
                      f"{args.margin:g} of its half-width; held-out share inside: {e_held}."] if split is None else [
            f"E: estimate minus truth while airborne, box at its median ± {args.sigmas:g} standard deviations; "
            f"held-out share inside: {e_held}."]
    else:
        comments.append("No truth in these logs: no [estimation] section (E = {0}, the estimate taken as exact).")
    name = "identified-" + Path(logs[0]).name.split(".")[0]
    out_text = scenario_text(text, name, lo, hi, comments, model={k: chosen[k] for k in ("kind", "tau_s", "delay_s")},
                             e_box=e_box, model_comments=model_comments, e_comments=e_comments or (),
                             link_jitter_s=jitter)
    out_path = Path(args.out)
    if write:
        try:
            out_path.write_text(out_text, encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--out {args.out}: cannot write ({exc.strerror}); give a writable path") from None
    try:
        sc = parse_scenario(tomllib.loads(out_text), out_path.name)
    except ConfigError as exc:  # e.g. a design that does not know [model] / [estimation] yet
        sc = None
        design = {"accepted": False, "reason": f"the written scenario is refused: {exc}", "axes": {},
                  "guaranteed_x_lower": None, "guaranteed_x_upper": None, "feasibility": [], "unparsed": True}
    if sc is not None:
        design = check_design(sc)
        design["feasibility"] = feasibility_lines(sc, design)
    budget = None
    if args.jitter_budget and sc is not None:
        from offboard.identify.link_timing import jitter_budget, without_link

        budget = jitter_budget(without_link(sc))  # on the flights' W: the jitter the design can take in all

    res = {
        "dt": dt, "holdout": args.holdout, "window_steps": H, "coverage": args.coverage, "margin": args.margin,
        "out": str(out_path), "base": base_name,
        "flights": [{"name": f.name, "kind": f.kind, "segments": len(f.segments),
                     "seconds": float(sum(b - a for a, b in f.segments)), "fit_source": src,
                     "setpoint_resolution_s": f.setpoint_resolution_s, "notes": f.notes}
                    for f, src in zip(flights, data.sources, strict=True)],
        "models": {m.axis: {"model": m.model, "tau_s": m.tau_s, "delay_s": m.delay_s, "scores": m.scores,
                            "excitation_mps2": m.excitation, "warning": _warning(m, fit)} for m in models},
        "scenario_model": chosen,
        "W": {k: {ax: s.to_dict() for ax, s in v.items()} for k, v in W.items()},
        "W_split": split,
        "E": None if E is None else {ax: s.to_dict() for ax, s in E.items()},
        "E_holdout": "last-flight" if by_flight else "halves",
        "design": design,
        "link_jitter_s": jitter,
        "W_link_half_widths": None if link_half is None else link_half.tolist(),
        "jitter_budget_s": budget,
        "budget_asked": bool(args.jitter_budget),
        "excitation": flown,
        "excitation_check": excitation,
    }
    return Identified(out_text, sc, res)


def _warning(m, fit) -> str | None:
    if m.excitation < fit.MIN_EXCITATION:
        return (f"not excited (command std {m.excitation:.3g} m/s²): no model identified, the double integrator "
                "kept; W holds only what this flight met")
    bits = []
    for k in ("lag", "lag+delay"):
        if m.scores[k]["tau_s"] >= fit.TAUS[-1] - 1e-9:
            bits.append(f"{k}: tau at the search bound {fit.TAUS[-1]:g} s (not identified)")
    if m.delay_s >= fit.MAX_DELAY_S - 1e-9:
        bits.append(f"delay at the search bound {fit.MAX_DELAY_S:g} s (not identified)")
    return "; ".join(bits) or None


def json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
