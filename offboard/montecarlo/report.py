"""Monte Carlo results as text: the printed table (one row per controller, then the runs that broke the tube)
and the CSV (one row per controller, then one per run) of `Summary`s (offboard/montecarlo/stats.py).
"""

from __future__ import annotations

import math
from dataclasses import asdict

from offboard.montecarlo.stats import RunStats, Summary, finite_fields


def format_table(summaries: list[Summary]) -> str:
    """The printed table: one row per controller."""
    head = ("controller", "loop", "disturb", "runs", "failed", "steps", "state viol", "input viol",
            "outside tube", "in tube", "resid out W", "tube broken", "worst X margin", "worst U margin",
            "infeasible", "max Z gauge", "loss", "lat p99 ms", "stale")
    rows = []
    for s in summaries:
        it = s.in_tube_fraction
        rows.append((s.controller, s.loop, s.disturbance, str(s.runs), str(s.failed_runs), str(s.steps),
                     str(s.state_violations), str(s.input_violations), str(s.outside_tube),
                     "n/a" if it is None else f"{100 * it:.1f}%",
                     f"{s.residual_outside_W}/{s.residual_steps}" if s.residual_steps else "n/a",
                     f"{s.tube_broken_runs} runs", _fmt(s.worst_state_margin), _fmt(s.worst_input_margin),
                     str(s.infeasible), f"{s.max_z_gauge:.4f}",
                     "n/a" if s.worst_loss_fraction is None else f"{100 * s.worst_loss_fraction:.1f}%",
                     "n/a" if s.worst_latency_p99_ms is None else f"{s.worst_latency_p99_ms:.1f}",
                     str(s.stale_periods) if s.loop == "udp" else "n/a"))
    w = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]

    def line(cells):
        return "  ".join(c.rjust(w[i]) if i >= 3 else c.ljust(w[i]) for i, c in enumerate(cells))

    out = [line(head), line(["-" * n for n in w])] + [line(r) for r in rows]
    out.append("X/U margins: distance to the constraint boundary (> 0 inside; m, m/s, m/s^2); "
               "Z gauge of x - x̄: <= 1 inside the tube")
    out.append("resid out W: one-step residuals outside W / residuals; tube broken: runs with a step outside Z "
               "or a residual outside W; loss (worst run, MAVLink sequence numbers), lat p99 (worst run, one-way "
               "TIMESYNC RTT / 2; n/a in lockstep), stale: control periods with no fresh state")
    for s in summaries:
        broken = [r for r in s.runs_detail if r.tube_broken]
        for r in broken[:10]:
            out.append(f"{s.controller} seed {r.seed}: {r.outcome_line or _tube_line(r)}")
        if len(broken) > 10:
            out.append(f"{s.controller}: ... and {len(broken) - 10} more runs with the tube NOT held "
                       "(--json lists them)")
    return "\n".join(out)


def _tube_line(r: RunStats) -> str:
    from offboard.agent import outcome_line

    return outcome_line(r.outcome, {"tube_not_held_steps": r.tube_not_held_steps, "outside_tube": r.outside_tube,
                                    "residual_steps": r.residual_steps, "residual_outside_W": r.residual_outside_W})


def _fmt(v: float) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:+.4f}"


CSV_COLUMNS = ("scenario", "kind", "controller", "loop", "disturbance", "seed", "runs", "failed_runs", "steps",
               "state_violations", "input_violations", "outside_tube", "in_tube_fraction", "residual_outside_W",
               "residual_steps", "tube_broken_runs", "worst_state_margin", "worst_input_margin", "infeasible",
               "max_z_gauge", "worst_gauge_seed", "worst_loss_fraction", "worst_latency_p99_ms", "stale_periods",
               "outcome")


def csv_rows(scenario: str | None, summaries: list[Summary]) -> list[dict]:
    """The table's columns as CSV_COLUMNS rows: one per controller (kind "summary", seed empty), then one per
    run (kind "run": its seed, runs 1, failed_runs and tube_broken_runs 0/1, its own loss and latency p99)."""
    name = scenario if scenario is not None else "paper"
    out = []
    for s in summaries:
        d = s.as_dict(detail=False)
        out.append({**{c: d.get(c) for c in CSV_COLUMNS}, "scenario": name, "kind": "summary", "seed": None,
                    "outcome": None})
    for s in summaries:
        for r in s.runs_detail:
            d = finite_fields(asdict(r))
            out.append({"scenario": name, "kind": "run", "controller": s.controller, "loop": s.loop,
                        "disturbance": s.disturbance, "seed": r.seed, "runs": 1, "failed_runs": int(not r.completed),
                        "steps": r.steps, "state_violations": r.state_violations,
                        "input_violations": r.input_violations, "outside_tube": r.outside_tube,
                        "in_tube_fraction": r.in_tube_fraction, "residual_outside_W": r.residual_outside_W,
                        "residual_steps": r.residual_steps, "tube_broken_runs": int(r.tube_broken),
                        "worst_state_margin": d["worst_state_margin"], "worst_input_margin": d["worst_input_margin"],
                        "infeasible": r.infeasible, "max_z_gauge": d["max_z_gauge"], "worst_gauge_seed": r.seed,
                        "worst_loss_fraction": r.loss_fraction, "worst_latency_p99_ms": r.latency_p99_ms,
                        "stale_periods": r.stale_periods, "outcome": r.outcome})
    return out


def csv_text(grid: list) -> str:
    """The CSV of a grid [(scenario path or None, [Summary, ...]), ...]: header CSV_COLUMNS, per scenario its
    summary rows then its run rows (csv_rows); empty cell for n/a, floats in their shortest exact form."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for path, sums in grid:
        for row in csv_rows(path, sums):
            w.writerow(["" if row[c] is None else str(int(row[c])) if isinstance(row[c], bool)
                        else repr(row[c]) if isinstance(row[c], float) else str(row[c]) for c in CSV_COLUMNS])
    return buf.getvalue()
