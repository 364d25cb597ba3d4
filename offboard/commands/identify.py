"""Identify per-axis models and the disturbance set W from recorded flights, write a scenario, run the design.

`offboard identify LOG... --out SCENARIO.toml [--base SCENARIO]`, or
`offboard identify --connect URL --out SCENARIO.toml [--base SCENARIO]` (fly the excitation first).

Reads flights flown on acceleration-only setpoints (our tlogs, PX4 ULog, ArduPilot DataFlash .bin; .xz too),
fits per paper axis the double integrator, a first-order lag and a pure delay (picked on held-out data),
computes the one-step residual set W with its held-out coverage and, where the log has truth, the estimation
error set E, writes a scenario (the base's X, U, x0, Q, P, N, K with the identified W) and runs the design on it.
Exit 0 when the scenario is written (whether or not the design accepts it: the report says), 2 on bad input.
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

import numpy as np

from offboard.errors import ConfigError


def add_parser(subparsers) -> None:
    from offboard.checks import finite_float, hertz, integer, seconds

    p = subparsers.add_parser("identify", help="identify per-axis models and W from flight logs; write a scenario",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("logs", nargs="*", metavar="LOG",
                   help="flight logs: .tlog, PX4 .ulg, ArduPilot .bin (or .xz); a truth CSV of the bundled simulator "
                        "(python -m sim --truth-log) right after a tlog gives that flight its truth")
    p.add_argument("--out", required=True, metavar="SCENARIO.toml", help="scenario file to write")
    p.add_argument("--base", metavar="SCENARIO", help="scenario to start from (default: the paper's)")
    p.add_argument("--coverage", type=finite_float(0.5, 1.0, what="a share", lo_open=True, hi_open=True),
                   default=0.995, metavar="Q", help="share of residuals W must hold (default 0.995)")
    p.add_argument("--margin", type=finite_float(0.0, 10.0, what="a fraction"), default=0.1, metavar="F",
                   help="widen each facet by F times the set's half-width (default 0.1)")
    p.add_argument("--sigmas", type=finite_float(0.0, 20.0, what="a number of standard deviations"), default=5.0,
                   metavar="K", help="with truth for every flight: W = the model's residual set on truth ⊕ the "
                   "estimator's one-step change at ±K standard deviations (default 5); 0: the empirical set of the "
                   "estimate's residuals (always so without truth)")
    p.add_argument("--holdout", choices=("halves", "last-flight"), default="halves",
                   help="held-out data: each segment's second half (default), or the last LOG")
    p.add_argument("--window", type=seconds(0.0, 10.0, lo_open=True), default=None, metavar="S",
                   help="prediction window of the fit score (default: one step on truth, 0.5 s on an estimate)")
    p.add_argument("--same-flight", action="store_true",
                   help="the LOGs record one flight (e.g. a tlog and the autopilot's log): setpoints from the one "
                        "that logs every setpoint, estimate and truth from the one with truth")
    p.add_argument("--one-model", action="store_true",
                   help="one model for every axis (the candidate with the smallest W on x and y) instead of each "
                        "axis's own fit (default: per axis: [model] tau_s and delay_s per axis)")
    p.add_argument("--link-jitter", type=seconds(0.0, 0.5), default=0.0, metavar="S",
                   help="the link the tube will fly over delivers a setpoint up to ±S off the time the controller "
                        "assumes (its latency's spread, plus a re-send interval where a setpoint can be lost): W "
                        "gets the worst-case term for it, ⊕ (2 S Δu, as m/s and × dt as m, Δu the width of U; "
                        "default 0: a W for the link the flights were flown over)")
    p.add_argument("--jitter-budget", action="store_true",
                   help="also find the largest --link-jitter the design still accepts (about a dozen designs)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    g = p.add_argument_group("flying the excitation (--connect)")
    g.add_argument("--connect", default=None, metavar="URL",
                   help="fly the excitation on this vehicle first (as offboard fly --connect: udpin:HOST:PORT, "
                        "udpout:HOST:PORT, tcp:HOST:PORT, DEV,BAUD), then identify from its tlog")
    g.add_argument("--tlog", default=None, metavar="FILE",
                   help="the excitation flight's tlog (default: --out with .tlog)")
    g.add_argument("--truth", default=None, metavar="FILE",
                   help="the vehicle's truth log of that flight (python -m sim --truth-log FILE), read after landing")
    g.add_argument("--amplitude", type=finite_float(0.05, 10.0, "m/s²", what="an acceleration"), default=None,
                   metavar="A", help="doublet acceleration (default: the scenario's U, per axis)")
    g.add_argument("--box", type=finite_float(0.2, 20.0, "m", what="a distance"), default=1.0, metavar="M",
                   help="stay within ±M of the hold point on every axis (default 1 m); a doublet whose predicted "
                        "position would leave it is cut short")
    g.add_argument("--doublets", type=integer(1, 20, what="a count"), default=2, metavar="N",
                   help="doublets per axis, alternating sign, full and half amplitude (default 2)")
    g.add_argument("--duration", type=seconds(0.2, 5.0), default=1.0, metavar="S",
                   help="doublet pulse length T: +a for T, -a for 2T, +a for T (default 1 s)")
    g.add_argument("--hold", type=seconds(0.5, 60.0), default=3.0, metavar="S",
                   help="position hold before each doublet (vehicle seconds, default 3)")
    g.add_argument("--altitude", type=finite_float(1.0, 50.0, "m", what="a height"), default=3.0, metavar="M",
                   help="take-off height above the ground (default 3 m)")
    g.add_argument("--rate", type=hertz(10, 1000), default=None, metavar="HZ",
                   help="setpoint re-send rate, 10..1000 Hz (default 20, or 1/dt if faster): fly the excitation "
                        "through the link as `offboard fly --rate` will, so that W holds what the link adds")
    g.add_argument("--setpoint-copies", type=integer(1, 5, what="a number of copies"), default=1, metavar="N",
                   help="send each new acceleration setpoint N times back to back, 1..5 (default 1), as "
                        "`offboard fly --setpoint-copies`")
    g.add_argument("--ready-timeout", type=seconds(1, 3600), default=120.0, metavar="S",
                   help="wait this long for the heartbeat, a valid estimate and arming accepted (default 120)")
    p.set_defaults(func=run)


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


def per_axis_model(models, one: dict, fit, dt: float) -> dict:
    """Each axis's own fitted model (an axis too weakly excited to be fitted keeps the one-model choice):
    kind "first_order_lag" when any axis has a lag (tau 0 on the others), tau_s and delay_s per axis."""
    tau, delay, src = [], [], []
    for _i, m in enumerate(models):
        if m.excitation < fit.MIN_EXCITATION:
            tau.append(float(one["tau_s"]) if one["kind"] == "first_order_lag" else 0.0)
            delay.append(float(one["delay_s"]))
            src.append(f"{m.axis}: the one-model choice (too little excitation)")
            continue
        lag = m.model in ("lag", "lag+delay") and m.tau_s >= 0.01 * dt
        tau.append(round(float(m.tau_s), 6) if lag else 0.0)
        delay.append(round(float(m.delay_s), 6))
        src.append(f"{m.axis}: {m.model}")
    kind = "first_order_lag" if any(t > 0 for t in tau) else "double_integrator"
    return {**one, "kind": kind, "tau_s": tau, "delay_s": delay, "from": "each axis's own fit (" + ", ".join(src)
            + ")", "one_model": {k: one[k] for k in ("kind", "tau_s", "delay_s", "from")}}


def _model_name(m: dict) -> str:
    tau, delay = np.atleast_1d(m["tau_s"]), np.atleast_1d(m["delay_s"])
    if len(tau) == 1 and len(delay) == 1:
        return ((f"first-order lag tau {tau[0]:.3f} s" if m["kind"] == "first_order_lag" else "double integrator")
                + (f" after a delay of {delay[0]:.3f} s" if delay[0] > 0 else ""))
    return "per axis: " + ", ".join(
        f"{ax} " + (f"lag tau {t:.3f} s" if t > 0 else "double integrator") + (f" + delay {d:.3f} s" if d > 0 else "")
        for ax, t, d in zip("xyz", np.broadcast_to(tau, 3), np.broadcast_to(delay, 3), strict=True))


def run(args) -> int:
    from offboard.control.scenario import parse_scenario
    from offboard.identify import fit
    from offboard.identify.check import check_design, feasibility_lines
    from offboard.identify.readers import attach_truth, merge_same_flight, read_flight, read_truth_log
    from offboard.identify.report import base_text, report_text, scenario_text
    from offboard.identify.residual_set import airborne_errors, fit_set

    connect = getattr(args, "connect", None)
    if connect and args.logs:
        raise ConfigError("--connect: flies its own excitation; give either LOGs or --connect, not both")
    if not connect and not args.logs:
        raise ConfigError("give flight LOGs to identify from, or --connect URL to fly the excitation first")
    if not connect and (args.truth or args.tlog):
        raise ConfigError(f"{'--truth' if args.truth else '--tlog'}: only with --connect (a truth log for LOGs "
                          "goes right after its tlog)")
    flown_only = [o for o, v in (("--rate", getattr(args, "rate", None)),
                                 ("--setpoint-copies", getattr(args, "setpoint_copies", 1) != 1)) if v]
    if not connect and flown_only:
        raise ConfigError(f"{flown_only[0]}: only with --connect (it sets how the excitation is flown); drop it "
                          "for LOGs")
    logs = list(args.logs)
    if args.same_flight and len(logs) < 2:
        raise ConfigError("--same-flight: needs two or more LOGs of one flight (e.g. its tlog and the autopilot's "
                          "log); give them, or drop --same-flight")
    if args.same_flight and args.holdout == "last-flight":
        raise ConfigError("--same-flight with --holdout last-flight: the logs are one flight; use --holdout halves")
    text, base_name = base_text(args.base)
    try:
        base = parse_scenario(tomllib.loads(text), base_name)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--base {base_name}: not valid TOML ({exc}); fix the syntax") from None
    dt = base.dt
    flown = None
    if connect:
        from offboard.identify.excite import ExcitationFailed, fly_excitation, plan_from_args

        plan = plan_from_args(args, base)
        tlog = args.tlog or str(Path(args.out).with_suffix(".tlog"))
        try:
            flown = fly_excitation(connect, plan, tlog, args)
        except ExcitationFailed as exc:
            print(f"offboard identify: the excitation flight failed: {exc}", file=sys.stderr)
            return 3
        logs = [tlog] + ([args.truth] if args.truth else [])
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
    all_truth = all(s == "truth" for s in data.sources)
    H = max(1, round(args.window / dt)) if args.window else (1 if all_truth else max(1, round(0.5 / dt)))
    models = fit.fit_axes(data, H)
    tau = np.array([m.tau_s for m in models])
    delay = np.array([m.delay_s for m in models])
    est = fit.sample(flights, dt, source="estimate", holdout=args.holdout)
    chosen = choose_model(models, fit, est, dt, args.coverage, args.margin)
    if not args.one_model:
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
    }
    if args.json:
        print(json.dumps(res, default=_json_default))
    else:
        print(report_text(res))
    return 0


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


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
