"""The two closed loops of a Monte Carlo run, each giving its `RunStats` (offboard/montecarlo/stats.py).

Two loops:
  linear  the sampled model (eq. 6) x+ = A x + B u + w in-process (offboard.control.closed_loop), w drawn
          from the scenario's disturbance model ("model") or among the vertices of W ("extreme")
  udp     the full simulator process over UDP in lockstep (offboard.commands.demo.fly_demo), measured from
          the vehicle's own telemetry (tlog) and the agent's per-step CSV
x0 of the linear loop: the scenario's, or drawn in the set the controller can start from
(sample_initial_state). The udp loop's NED telemetry is converted to paper axes about the reference.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from offboard.errors import ConfigError
from offboard.montecarlo.stats import RunStats, input_margins, state_margins, z_gauge


def sample_initial_state(design, controller: str, rng: np.random.Generator, tries: int = 10_000) -> np.ndarray:
    """A random x0 (relative to the reference) the controller can start from: X̄_N for TubeMPC (x̄_0 = x0),
    X_N = X̄_N ⊕ Z for ModifiedTubeMPC; per axis by rejection in the set's bounding box."""
    x = np.zeros(6)
    for a in design.axes:
        S = a.X_N if controller == "tube" else a.X_N_full
        if S is None:
            raise ConfigError("--x0 random: not available for the coupled 6-D model (X_N is not computed); "
                              "use --x0 scenario")
        V = S.vertices
        lo, hi = V.min(axis=0), V.max(axis=0)
        for _ in range(tries):
            p = rng.uniform(lo, hi)
            if S.contains(p, tol=-1e-9):
                break
        else:  # pragma: no cover - a non-empty polytope is hit long before
            p = V.mean(axis=0)
        x[list(a.state_index)] = p
    return x


# ------------------------------------------------------------------------------------------ linear loop
def linear_run(design, controller: str, seed: int, steps: int, disturbance: str = "model",
               x0: np.ndarray | None = None) -> RunStats:
    """One closed loop of the sampled model (offboard.control.closed_loop.simulate)."""
    from offboard.control.closed_loop import simulate

    out = simulate(design, controller, x0=x0, steps=steps, seed=seed, disturbance=disturbance)
    sm = state_margins(design, out["x"])
    um = input_margins(design, out["u"])
    g = z_gauge(design, out["x"][:-1] - out["x_bar"])
    status = out["status"]
    outside = ~np.asarray(out["in_tube"], dtype=bool)
    r = RunStats(
        controller=controller, loop="linear", seed=seed, steps=steps,
        state_violations=int(np.sum(sm < -1e-9)), input_violations=int(np.sum(um < -1e-9)),
        outside_tube=int(np.sum(outside)), worst_state_margin=float(sm.min()),
        worst_input_margin=float(um.min()), infeasible=int(sum(s != "optimal" for s in status)),
        max_z_gauge=float(g.max()), final_error_m=float(np.linalg.norm(out["x"][-1][[0, 2, 4]])),
        in_tube_fraction=float(1.0 - np.mean(outside)) if steps else None)
    broken = outside.copy()
    contains = getattr(design, "W_contains", None)
    if contains is not None and "w" in out:
        try:
            in_w = np.array([bool(contains(w)) for w in np.asarray(out["w"], float)])
        except Exception:  # noqa: BLE001 - a design whose W_contains does not take these residuals
            in_w = None
        if in_w is not None and len(in_w) == len(broken):
            r.residual_steps, r.residual_outside_W = len(in_w), int(np.sum(~in_w))
            broken |= ~in_w
    r.tube_not_held_steps = int(np.sum(broken))
    return r


# ------------------------------------------------------------------------------------------ udp loop
def udp_stats(summary: dict, design, controller: str, seed: int) -> RunStats:
    """A demo flight's RunStats from its summary, its tlog (the vehicle's telemetry) and its steps.csv."""
    from offboard.logs import read_steps, read_tlog

    r = RunStats(controller=controller, loop="udp", seed=seed, completed=summary["outcome"] == "completed",
                 message=summary.get("message", ""), final_error_m=summary.get("final_error_m"),
                 outcome=summary["outcome"])
    t0, t1 = summary["tube_phase"]["start_boot_ms"], summary["tube_phase"]["end_boot_ms"]
    if t0 is None:
        r.completed = False
        return r
    origin = np.asarray(summary["reference_ned"], float)  # the last reference: margins about it
    lpn, sent = [], []
    for m in read_tlog(summary["tlog"], ["LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED"]):
        if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcComponent() == 1:
            if t0 <= m.time_boot_ms <= t1:
                lpn.append((m.x, m.y, m.z, m.vx, m.vy, m.vz))
        elif m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and t0 <= m.time_boot_ms <= t1:
            sent.append((m.afx, m.afy, m.afz))
    sign = np.array([1.0, 1.0, -1.0])
    if lpn:
        S = np.asarray(lpn)
        x = np.empty((len(S), 6))
        x[:, [0, 2, 4]] = (S[:, :3] - origin[None, :]) * sign
        x[:, [1, 3, 5]] = S[:, 3:] * sign
        sm = state_margins(design.with_reference(_paper_reference(summary)) if _moved(summary) else design, x)
        r.state_violations = int(np.sum(sm < -1e-4))
        r.worst_state_margin = float(sm.min())
    if sent:
        um = input_margins(design, np.asarray(sent) * sign)
        r.input_violations = int(np.sum(um < -1e-5))
        r.worst_input_margin = float(um.min())
    st = read_steps(Path(summary["out_dir"]) / "steps.csv")
    win = (st["time_boot_ms"] >= t0) & (st["time_boot_ms"] < t1)  # the MPC steps of the window: t0 .. t1 - dt
    r.steps = int(np.sum(win))
    if r.steps:
        r.outside_tube = int(np.sum(~st["in_tube"][win]))
        r.infeasible = int(sum(s != "optimal" for s, w in zip(st["status"], win, strict=True) if w))
        r.max_z_gauge = float(z_gauge(design, st["x"][win] - st["x_bar"][win]).max())
    tube, link = summary.get("tube") or {}, summary.get("link") or {}
    if tube.get("max_z_gauge") is not None and tube.get("z_gauge_source") == "controller":
        r.max_z_gauge = float(tube["max_z_gauge"])  # the controller's own gauge (e.g. 3-state lag axes)
    if tube.get("z_gauge_nonfinite"):
        r.max_z_gauge = math.inf
    r.in_tube_fraction = tube.get("in_tube_fraction")
    r.residual_steps = int(tube.get("residual_steps") or 0)
    r.residual_outside_W = int(tube.get("residual_outside_W") or 0)
    r.tube_not_held_steps = int(tube.get("tube_not_held_steps") or 0)
    r.stale_periods = int(tube.get("stale_periods") or 0)
    r.loss_fraction = link.get("loss_fraction")
    lat = link.get("latency_ms") or {}
    r.latency_p50_ms, r.latency_p99_ms = lat.get("p50"), lat.get("p99")
    r.outcome_line = summary.get("outcome_line", r.outcome)
    return r


def _moved(summary: dict) -> bool:
    return not np.allclose(summary["reference_ned"], summary["origin_ned"])


def _paper_reference(summary: dict) -> np.ndarray:
    d = np.asarray(summary["reference_ned"], float) - np.asarray(summary["origin_ned"], float)
    return d * np.array([1.0, 1.0, -1.0])


LOCKSTEP_TIMEOUT_S = 10.0  # wall seconds the simulator waits for each setpoint in a Monte Carlo flight


async def udp_run(design, controller: str, seed: int, duration_s: float, out_dir: Path,
                  scenario_path=None, estimate_noise: str = "off", sim_extra=(), netem=None) -> RunStats:
    """One demo flight (simulator process over UDP, lockstep; through netem, an offboard.netem.model.Impairment
    applied each way, when given) and its RunStats."""
    from offboard.flights.demo import DemoConfig, fly_demo

    config = DemoConfig(controller=controller, seed=seed, out=out_dir, scenario_path=scenario_path,
                        duration_s=duration_s, plots=False, estimate_noise=estimate_noise, netem=netem,
                        # a loaded machine must not break lockstep (the simulator would run on without our
                        # setpoint: a disturbance of the harness, not of the vehicle)
                        sim_extra=("--lockstep-timeout", str(LOCKSTEP_TIMEOUT_S), *sim_extra))
    try:
        s = await fly_demo(config, design=design)
    except (RuntimeError, OSError) as exc:
        return RunStats(controller=controller, loop="udp", seed=seed, completed=False, message=str(exc),
                        outcome="error")
    return udp_stats(s, design, controller, seed)

