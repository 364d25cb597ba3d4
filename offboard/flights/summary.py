"""What a flight's summary says, and how it is printed.

The demo's: the summary object (`offboard demo --json`, DIR/summary.json) built from the agent's report, the
state and input violations counted in the vehicle's own telemetry against X and U in absolute NED, the signing
figures, and the text `offboard demo` prints (the flight itself is offboard/flights/demo.py). `offboard fly`'s:
``flight_summary`` (start-up, the tube phase, the violations, the link) and its lines.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from offboard.agent.report import with_violations


def state_input_boxes_ned(scenario, frame) -> tuple[dict, dict]:
    """X and U of the scenario in absolute NED: X over (n, e, d, v_n, v_e, v_d), U over (a_n, a_e, a_d)."""
    from offboard.frames import paper_box_to_ned

    xlo, xhi = frame.paper_state_box_to_ned(scenario.x_lower, scenario.x_upper)
    ulo, uhi = paper_box_to_ned(scenario.u_lower, scenario.u_upper)
    return ({"lower": [float(v) for v in xlo], "upper": [float(v) for v in xhi]},
            {"lower": [float(v) for v in ulo], "upper": [float(v) for v in uhi]})


def count_violations(report, X_ned: dict, U_ned: dict, tol_state=1e-4, tol_input=1e-5) -> dict:
    """State and input violations over the tube window [t0, t1] (t0: the first state the MPC answered,
    t1: the state at which its last command, answering t1 - dt, had acted), from the vehicle's telemetry:
    LOCAL_POSITION_NED stamped in [t0, t1] against X; the vehicle's POSITION_TARGET_LOCAL_NED echo stamped
    in (t0, t1] (the setpoint it was applying) against U, or, when the vehicle does not stream it, the
    setpoints sent answering states in [t0, t1)."""
    t0, t1 = report.tube_start_ms, report.tube_end_ms
    out = {"state": 0, "input": 0, "state_samples": 0, "input_samples": 0, "input_source": "vehicle"}
    if t0 is None:
        return out
    lo, hi = np.array(X_ned["lower"]), np.array(X_ned["upper"])
    S = np.array([r[1:] for r in report.lpn if t0 <= r[0] <= t1]).reshape(-1, 6)
    out["state"] = int(np.sum(np.any((S < lo - tol_state) | (S > hi + tol_state), axis=1)))
    out["state_samples"] = len(S)
    ulo, uhi = np.array(U_ned["lower"]), np.array(U_ned["upper"])
    # (an echo with a position target, type_mask position bits clear, is the autopilot's own position control
    # still acting on a hold/transit setpoint, not an acceleration the agent commanded)
    T = np.array([r[1:4] for r in report.targets if t0 < r[0] <= t1 and (int(r[4]) & 0x7) == 0x7]).reshape(-1, 3)
    if len(T) == 0:
        out["input_source"] = "sent"
        T = np.array([r[1:4] for r in report.sent if t0 <= r[0] < t1]).reshape(-1, 3)
    out["input"] = int(np.sum(np.any((T < ulo - tol_input) | (T > uhi + tol_input), axis=1)))
    out["input_samples"] = len(T)
    return out


def strict_broken(summary: dict) -> bool:
    """What --strict exits 1 on (`fly`, `demo`): the tube was not held on some MPC step, or the vehicle's
    telemetry left X or U during the tube phase."""
    return not summary["tube"]["tube_held"] or any(summary["violations"].values())


def summarize(report, scenario, frame, *, seed, tlog_path, out_dir, mode, wall_s) -> dict:
    """The demo's summary (the --json object): outcome, steps, violations in the vehicle's own telemetry, errors,
    timings."""
    X_ned, U_ned = state_input_boxes_ned(scenario, frame)
    viol = count_violations(report, X_ned, U_ned)
    ref_ned = list(report.references_ned[-1]) if report.references_ned else list(frame.reference_ned)
    t0, t1 = report.tube_start_ms, report.tube_end_ms
    final_err = None
    if t0 is not None:
        window = [r for r in report.lpn if t0 <= r[0] <= t1]
        if window:
            final_err = float(np.linalg.norm(np.array(window[-1][1:4]) - np.array(ref_ned)))
    st = np.array(report.solve_times_s) * 1e3

    tube = report.tube_figures()
    return {
        "controller": report.controller,
        "autopilot": report.autopilot,
        "seed": seed,
        "outcome": report.outcome,
        "outcome_line": with_violations(report.outcome_line(tube), viol),
        "message": report.message,
        "mode": mode,
        "duration_s": (t1 - t0) / 1000.0 if t0 is not None else 0.0,
        "reference_ned": [float(v) for v in ref_ned],
        "origin_ned": [float(v) for v in frame.reference_ned],
        "X_ned": X_ned,
        "U_ned": U_ned,
        "tube_phase": {"start_boot_ms": t0, "end_boot_ms": t1},
        "violations": {"state": viol["state"], "input": viol["input"]},
        "telemetry_samples": {"state": viol["state_samples"], "input": viol["input_samples"],
                              "input_source": viol["input_source"]},
        "final_error_m": final_err,
        "in_tube_fraction": float(np.mean(report.in_tube)) if report.in_tube else None,
        "solve_time_ms": {"median": float(np.median(st)) if len(st) else None,
                          "p99": float(np.percentile(st, 99)) if len(st) else None},
        "steps": report.steps,
        "statuses": dict(report.statuses),
        "startup": {"time_to_ready_s": report.ready_wall_s,
                    "ready_boot_s": report.ready_boot_ms / 1000.0 if report.ready_boot_ms is not None else None,
                    "arming_tries": report.arming_tries, "picked_up_airborne": report.airborne_start,
                    "refusals": dict(report.refusals)},
        "tube": tube,
        "link": link_figures(report),
        "events": [text for _, text in report.events],
        "flight_s": ((report.last_boot_ms - report.first_boot_ms) / 1000.0) if report.lpn else 0.0,
        "wall_s": wall_s,
        "tlog": str(tlog_path),
        "out_dir": str(out_dir),
        "scenario": getattr(scenario, "source_path", None),
    }


def signing_summary(report, enabled: bool, sim_stats: dict | None) -> dict:
    """Signing figures: the vehicle's rejections (its exit statistics) and the agent's drops (link counters).
    ``vehicle_rejected`` is None (unknown) when the simulator gave no statistics (an older one, or killed)."""
    out: dict[str, Any] = {"enabled": enabled}
    if not enabled:
        return out
    vehicle = (sim_stats or {}).get("signing")
    vehicle = vehicle if isinstance(vehicle, dict) else None
    rejected = vehicle.get("rejected") if vehicle else None
    out["vehicle_rejected"] = int(rejected) if isinstance(rejected, (int, float)) else None
    out["vehicle"] = vehicle  # rejected, unsigned, bad, old, accepted (the simulator's counts), or None
    out["agent_dropped"] = {k[len("signing_dropped_"):]: int(report.counters.get(k, 0)) for k in
                            ("signing_dropped_unsigned", "signing_dropped_bad_signature", "signing_dropped_replay")}
    return out


def format_summary(s: dict) -> str:
    v = s["violations"]
    lines = [
        f"demo: {'TubeMPC' if s['controller'] == 'tube' else 'ModifiedTubeMPC'} on the {s['autopilot']} simulator "
        f"({s['mode']}, seed {s['seed']}): {s.get('outcome_line', s['outcome'])}",
        f"  tube phase: {s['duration_s']:.1f} s of vehicle time "
        f"(boot {s['tube_phase']['start_boot_ms']} .. {s['tube_phase']['end_boot_ms']} ms), {s['steps']} MPC steps",
        f"  violations in the vehicle's telemetry: state {v['state']}, input {v['input']} "
        f"({s['telemetry_samples']['state']} LOCAL_POSITION_NED samples; {s['telemetry_samples']['input']} input "
        + ("samples from the vehicle's POSITION_TARGET_LOCAL_NED)"
           if s['telemetry_samples']['input_source'] == "vehicle"
           else "samples from the setpoints sent: the vehicle does not stream POSITION_TARGET_LOCAL_NED)"),
    ]
    su = s.get("startup") or {}
    if su.get("time_to_ready_s") is not None:
        lines.append(f"  ready after {su['time_to_ready_s']:.1f} s wall "
                     f"(vehicle time {su['ready_boot_s'] or 0:.1f} s), "
                     + ("picked up in the air" if su["picked_up_airborne"] else f"armed at try {su['arming_tries']}")
                     + "".join(f"; refused {n}x: {r}" for r, n in su["refusals"].items()))
    if s["final_error_m"] is not None:
        lines.append(f"  final error {s['final_error_m']:.3f} m; in tube {100 * (s['in_tube_fraction'] or 0):.0f}% "
                     f"of steps; solve time median {s['solve_time_ms']['median']:.2f} ms, "
                     f"p99 {s['solve_time_ms']['p99']:.2f} ms")
    if "tube" in s:

        lines += [f"  {line}" for line in format_tube_lines(s["tube"], s["link"])]
    lines.append(f"  wall time {s['wall_s']:.1f} s; logs in {s['out_dir']} (flight.tlog, steps.csv, summary.json"
                 + (", plots" if s.get("plots") else "") + ")")
    ne = s.get("netem")
    if ne:
        imp, cnt = ne["impairment"], ne["counters"]
        st = s.get("sim_stats") or {}
        lines.append(f"  netem: loss {100 * imp['loss']:g} %, delay {1e3 * imp['delay_s']:g} +- "
                     f"{1e3 * imp['jitter_s']:g} ms each way; dropped {cnt['forward']['dropped_loss']} of "
                     f"{cnt['forward']['received']} from the vehicle, {cnt['reverse']['dropped_loss']} of "
                     f"{cnt['reverse']['received']} to it"
                     + (f"; lockstep states re-sent {st['lockstep_resends']}, misses {st['lockstep_misses']}"
                        if st.get("lockstep") else ""))
    sg = s.get("signing") or {}
    if sg.get("enabled"):
        rejected = sg.get("vehicle_rejected")
        said = "unknown (no simulator statistics)" if rejected is None else rejected
        lines.append(f"  signing: vehicle rejected {said}, agent dropped "
                     + ", ".join(f"{k} {v}" for k, v in (sg.get("agent_dropped") or {}).items()))
    if s["outcome"] != "completed":
        lines.append(f"  {s['message']}")
    return "\n".join(lines)


def flight_summary(report, design, frame) -> dict:
    """What `offboard fly` reports (and prints with --json): start-up (time to ready, arming tries, the
    autopilot's refusal reasons), the tube phase (in-tube fraction, final error) and the constraint violations
    in the vehicle's own telemetry (LOCAL_POSITION_NED against X, setpoints against U) during the tube phase."""
    import numpy as np

    from offboard.agent.report import with_violations

    X_ned, U_ned = state_input_boxes_ned(design.scenario, frame)
    viol = count_violations(report, X_ned, U_ned)
    t0, t1 = report.tube_start_ms, report.tube_end_ms
    ref_ned = list(report.references_ned[-1]) if report.references_ned else list(frame.reference_ned)
    final_err = None
    if t0 is not None:
        window = [r for r in report.lpn if t0 <= r[0] <= t1]
        if window:
            final_err = float(np.linalg.norm(np.array(window[-1][1:4]) - np.array(ref_ned)))
    tube = report.tube_figures()
    dist = design.scenario.disturbance  # None: W is derived from accelerations (no link term can be in it)
    tube["link_jitter_covered_s"] = float(dist.link_jitter_s) if dist.w_lower is not None else None
    return {
        "outcome": report.outcome, "outcome_line": with_violations(report.outcome_line(tube), viol),
        "message": report.message,
        "autopilot": report.autopilot, "controller": report.controller,
        "time_to_ready_s": report.ready_wall_s,
        "ready_boot_s": report.ready_boot_ms / 1000.0 if report.ready_boot_ms is not None else None,
        "arming_tries": report.arming_tries, "picked_up_airborne": report.airborne_start,
        "refusals": dict(report.refusals),
        "tube_phase": {"start_boot_ms": t0, "end_boot_ms": t1, "steps": report.steps,
                       "warm_step_ms": report.counters.get("warm_step_ms")},
        "in_tube_fraction": float(np.mean(report.in_tube)) if report.in_tube else None,
        "final_error_m": final_err,
        "violations": {"state": viol["state"], "input": viol["input"]},
        "telemetry_samples": {"state": viol["state_samples"], "input": viol["input_samples"],
                              "input_source": viol["input_source"]},
        "X_ned": X_ned, "U_ned": U_ned,
        "not_optimal": sum(v for k, v in report.statuses.items() if k != "optimal"),
        "tube": tube,
        "link": link_figures(report),
        "wall_s": report.wall_s,
    }


def link_figures(report) -> dict:
    """The link under the flight: MAVLink loss (the vehicle's sequence numbers), one-way latency (RTT / 2 of
    our TIMESYNC requests, ms), stale control periods of the tube window, and the link's counters."""
    ls = report.link or {}
    lat = ls.get("latency_ms") or {"samples": 0, "p50": None, "p99": None, "max": None}
    return {"mavlink_received": ls.get("mavlink_received", 0), "mavlink_lost": ls.get("mavlink_lost", 0),
            "loss_fraction": ls.get("loss_fraction"), "duplicates": ls.get("duplicates", 0),
            "reordered": ls.get("reordered", 0), "per_component": ls.get("per_component", {}),
            "latency_ms": lat, "timesync_probes": ls.get("timesync_probes", {}), "clock": ls.get("clock"),
            "stale_periods": report.stale_periods,
            **{k: report.counters.get(k, 0) for k in
               ("sent", "received", "resent", "stale_drops", "bad_data", "other_system")}}


def format_tube_lines(tube: dict, link: dict) -> list[str]:
    """The guarantee's lines of the closing summary (fly and demo)."""
    lines = []
    if tube["steps"]:
        g = tube["max_z_gauge"]
        res = (f"{tube['residual_outside_W']} of {tube['residual_steps']} one-step residuals outside W"
               if tube["residual_steps"] else "no one-step residuals from the controller")
        lines.append(f"tube: in tube {100 * (tube['in_tube_fraction'] or 0):.1f}% of {tube['steps']} MPC steps, "
                     f"worst Z gauge {'n/a' if g is None else f'{g:.3f}'} (<= 1 inside), {res}"
                     + (f"; state age given p50 {1e3 * tube['age_s']['p50']:.1f} ms, max "
                        f"{1e3 * tube['age_s']['max']:.1f} ms" if tube["age_s"]["max"] else ""))
    lat = link["latency_ms"]
    loss = link["loss_fraction"]
    lines.append(f"link: MAVLink loss {'n/a' if loss is None else f'{100 * loss:.1f}%'} "
                 f"({link['mavlink_lost']} lost of {link['mavlink_received'] + link['mavlink_lost']} by sequence "
                 f"number; {link['duplicates']} duplicated, {link['reordered']} reordered), latency "
                 + (f"p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms ({lat['samples']} TIMESYNC round trips / 2)"
                    if lat["samples"] else "n/a (no TIMESYNC round trips)")
                 + f", {link['stale_periods']} stale control periods")
    excess = tube.get("w_excess") or {}
    if tube["steps"] and tube["residual_outside_W"] and excess:
        worst = max(excess, key=lambda k: excess[k])
        left = ", ".join(f"{ax} (up to {g:.2f} x W)" for ax, g in sorted(excess.items()))
        lines.append(f"  residuals left W on {left}"
                     + f": recalibrate (offboard calibrate --connect URL), or a W {100 * (excess[worst] - 1):.0f} % "
                     f"wider on {worst} would have held this flight (offboard calibrate --update FLIGHT.tlog "
                     "folds it into the profile)")
    if tube["steps"] and tube["residual_outside_W"] and lat["samples"] and tube.get("link_jitter_covered_s") \
            is not None:  # an identified W (a box): its link term, or none, against this link
        j = 1e3 * float(tube["link_jitter_covered_s"])
        spread = lat["p99"] - lat["p50"]
        if spread > j:
            lines.append(f"  W holds a term for setpoints up to ±{j:g} ms off the time assumed; this link's latency "
                         f"spread (p99 - p50) was {spread:.1f} ms: offboard identify --link-jitter S puts the link "
                         "in W (--jitter-budget: how much the design takes)")
    return lines


def format_flight_summary(s: dict) -> list[str]:
    lines = []
    if s["time_to_ready_s"] is not None:
        lines.append(f"ready after {s['time_to_ready_s']:.1f} s"
                     + (f" (vehicle time {s['ready_boot_s']:.1f} s)" if s["ready_boot_s"] is not None else "")
                     + (", picked up in the air" if s["picked_up_airborne"] else
                        f", armed at try {s['arming_tries']}"))
    for reason, n in s["refusals"].items():
        lines.append(f"refused {n}x: {reason}")
    t = s["tube_phase"]
    if t["start_boot_ms"] is not None:
        lines.append(f"tube phase boot {t['start_boot_ms']} .. {t['end_boot_ms']} ms, {t['steps']} MPC steps, "
                     f"{s['not_optimal']} not optimal; in tube {100 * (s['in_tube_fraction'] or 0):.0f}% of steps"
                     + (f"; final error {s['final_error_m']:.3f} m" if s["final_error_m"] is not None else ""))
        v, n = s["violations"], s["telemetry_samples"]
        lines.append(f"violations in the vehicle's telemetry: state {v['state']} ({n['state']} LOCAL_POSITION_NED), "
                     f"input {v['input']} ({n['input']} "
                     f"{'POSITION_TARGET_LOCAL_NED' if n['input_source'] == 'vehicle' else 'setpoints sent'})")
    if "tube" in s:
        lines += format_tube_lines(s["tube"], s["link"])
    return lines
