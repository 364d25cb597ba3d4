"""What a demo flight's summary says: the summary object (`offboard demo --json`, DIR/summary.json) built from
the agent's report, the state and input violations counted in the vehicle's own telemetry against X and U in
absolute NED, the signing figures, and the text `offboard demo` prints. The flight itself is
offboard/commands/demo.py (`fly_demo`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from offboard.agent_report import with_violations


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
    from offboard.commands.fly import link_figures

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
        from offboard.commands.fly import format_tube_lines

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
