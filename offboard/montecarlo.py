"""Monte Carlo proof that the tube holds: many seeded closed loops of a tube MPC, with their worst cases.

Two loops:
  linear  the sampled model (eq. 6) x+ = A x + B u + w in-process (offboard.control.closed_loop), w drawn
          from the scenario's disturbance model ("model") or among the vertices of W ("extreme")
  udp     the full simulator process over UDP in lockstep (offboard.commands.demo.fly_demo), measured from
          the vehicle's own telemetry (tlog) and the agent's per-step CSV

Per run (`RunStats`) and per controller (`Summary`):
  state_violations   samples of the state outside X (linear: x[0..n]; udp: the vehicle's LOCAL_POSITION_NED
                     in the tube window)
  input_violations   inputs outside U (linear: the u applied; udp: the setpoints sent in the tube window)
  outside_tube       steps with x - x̄_0 outside Z (the controller's own in_tube flag)
  worst_state_margin smallest distance (m or m/s, unit-normal facets) of a state sample to the boundary of X:
                     > 0 inside, < 0 outside
  worst_input_margin the same for the inputs and U (m/s^2)
  infeasible         controller steps whose status was not "optimal" (infeasible, failed or fallback)
  max_z_gauge        max over steps of the Minkowski gauge of x - x̄_0 in Z, max_i (a_i . z) / b_i per axis
                     block: <= 1 exactly when x - x̄_0 is in Z (udp: the controller's own StepResult.z_gauge
                     when it gives one)
  in_tube_fraction   steps inside the tube / steps
  residual_steps     steps with a one-step residual w (linear: the w drawn; udp: the controller's
                     StepResult.residual, x_hat_{k+1} - A x_hat_k - B u_k), residual_outside_W those outside W
  tube_broken        the run had a step outside the tube or a residual outside W ("tube NOT held")
  udp only, the link under the flight: loss_fraction (MAVLink sequence-number gaps of the vehicle's frames),
  latency_p50_ms / latency_p99_ms (one-way, RTT / 2 of the agent's TIMESYNC requests; None in lockstep, where
  the vehicle's clock waits for each answer), stale_periods (control periods with no fresh state)
All in paper axes (x, y, z up) relative to the reference; the udp loop converts the NED telemetry.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.errors import ConfigError
from offboard.progress import Progress

CONTROLLERS = ("tube", "modified")


@dataclass
class RunStats:
    """One closed loop's worst cases (see the module docstring)."""

    controller: str
    loop: str
    seed: int
    steps: int = 0
    state_violations: int = 0
    input_violations: int = 0
    outside_tube: int = 0
    worst_state_margin: float = math.inf
    worst_input_margin: float = math.inf
    infeasible: int = 0
    max_z_gauge: float = 0.0
    completed: bool = True
    message: str = ""
    final_error_m: float | None = None
    outcome: str = "completed"
    in_tube_fraction: float | None = None
    residual_steps: int = 0
    residual_outside_W: int = 0
    tube_not_held_steps: int = 0
    loss_fraction: float | None = None
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    stale_periods: int = 0
    outcome_line: str = ""

    @property
    def tube_broken(self) -> bool:
        return self.tube_not_held_steps > 0


@dataclass
class Summary:
    """All runs of one controller: sums of counts, worst of margins and gauges."""

    controller: str
    loop: str
    disturbance: str
    runs: int = 0
    failed_runs: int = 0
    steps: int = 0
    state_violations: int = 0
    input_violations: int = 0
    outside_tube: int = 0
    worst_state_margin: float = math.inf
    worst_input_margin: float = math.inf
    infeasible: int = 0
    max_z_gauge: float = 0.0
    worst_gauge_seed: int | None = None
    residual_steps: int = 0
    residual_outside_W: int = 0
    tube_broken_runs: int = 0
    worst_loss_fraction: float | None = None
    worst_latency_p99_ms: float | None = None
    stale_periods: int = 0
    runs_detail: list = field(default_factory=list)

    def add(self, r: RunStats) -> None:
        self.runs += 1
        self.failed_runs += int(not r.completed)
        self.steps += r.steps
        self.state_violations += r.state_violations
        self.input_violations += r.input_violations
        self.outside_tube += r.outside_tube
        self.worst_state_margin = min(self.worst_state_margin, r.worst_state_margin)
        self.worst_input_margin = min(self.worst_input_margin, r.worst_input_margin)
        self.infeasible += r.infeasible
        if r.max_z_gauge > self.max_z_gauge or self.worst_gauge_seed is None:
            self.max_z_gauge = max(self.max_z_gauge, r.max_z_gauge)
            self.worst_gauge_seed = r.seed
        self.residual_steps += r.residual_steps
        self.residual_outside_W += r.residual_outside_W
        self.tube_broken_runs += int(r.tube_broken)
        self.stale_periods += r.stale_periods
        if r.loss_fraction is not None:
            self.worst_loss_fraction = max(self.worst_loss_fraction or 0.0, r.loss_fraction)
        if r.latency_p99_ms is not None:
            self.worst_latency_p99_ms = max(self.worst_latency_p99_ms or 0.0, r.latency_p99_ms)
        self.runs_detail.append(r)

    @property
    def in_tube_fraction(self) -> float | None:
        return 1.0 - self.outside_tube / self.steps if self.steps else None

    @property
    def tube_held(self) -> bool:
        """No run had a step outside the tube or a one-step residual outside W."""
        return self.tube_broken_runs == 0

    @property
    def clean(self) -> bool:
        """No state or input violation and every run completed."""
        return self.failed_runs == 0 and self.state_violations == 0 and self.input_violations == 0

    def as_dict(self, detail: bool = True) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "runs_detail"}
        for k in ("worst_state_margin", "worst_input_margin", "max_z_gauge"):
            if not math.isfinite(d[k]):
                d[k] = None
        d["in_tube_fraction"] = self.in_tube_fraction
        d["tube_held"] = self.tube_held
        if detail:
            d["runs_detail"] = [_finite({**asdict(r), "tube_broken": r.tube_broken}) for r in self.runs_detail]
        return d


def _finite(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


# ------------------------------------------------------------------------------------------ geometry
def _unit_rows(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(A, axis=1)
    return A / n[:, None], b / n


def state_margins(design, X: np.ndarray) -> np.ndarray:
    """Per sample (m, 6) relative to the reference: min over X's unit-normal facets of b_i - a_i . x
    (> 0 inside X)."""
    X = np.atleast_2d(np.asarray(X, float))
    out = np.full(len(X), np.inf)
    for a in design.axes:
        Xp = a.X_pv  # X on (p, v) (a lag model's third state is the controller's own)
        A, b = _unit_rows(Xp.A, Xp.b)
        out = np.minimum(out, np.min(b[None, :] - X[:, list(a.state_index)] @ A.T, axis=1))
    return out


def input_margins(design, U: np.ndarray) -> np.ndarray:
    """Per input sample (m, 3), paper axes: min over U's faces of the distance to the boundary (> 0 inside)."""
    U = np.atleast_2d(np.asarray(U, float))
    lo, hi = np.asarray(design.scenario.u_lower), np.asarray(design.scenario.u_upper)
    return np.min(np.minimum(U - lo[None, :], hi[None, :] - U), axis=1)


def z_gauge(design, D: np.ndarray) -> np.ndarray:
    """Minkowski gauge of each deviation x - x̄ (m, 6) in Z (per block, max over blocks): <= 1 iff in Z."""
    D = np.atleast_2d(np.asarray(D, float))
    out = np.zeros(len(D))
    for a in design.axes:
        Zp = a.Z_pv  # Z on (p, v): the gauge of a (p, v) deviation (the steps' own z_gauge is on the full state)
        A, b = _unit_rows(Zp.A, Zp.b)
        if np.any(b <= 0):
            raise ValueError("Z must contain the origin in its interior for its gauge to be defined")
        out = np.maximum(out, np.max((D[:, list(a.state_index)] @ A.T) / b[None, :], axis=1))
    return out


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
                  scenario_path=None, estimate_noise: str = "off", sim_extra=()) -> RunStats:
    """One demo flight (simulator process over UDP, lockstep) and its RunStats."""
    from offboard.commands.demo import DemoConfig, fly_demo

    config = DemoConfig(controller=controller, seed=seed, out=out_dir, scenario_path=scenario_path,
                        duration_s=duration_s, plots=False, estimate_noise=estimate_noise,
                        # a loaded machine must not break lockstep (the simulator would run on without our
                        # setpoint: a disturbance of the harness, not of the vehicle)
                        sim_extra=("--lockstep-timeout", str(LOCKSTEP_TIMEOUT_S), *sim_extra))
    try:
        s = await fly_demo(config, design=design)
    except (RuntimeError, OSError) as exc:
        return RunStats(controller=controller, loop="udp", seed=seed, completed=False, message=str(exc),
                        outcome="error")
    return udp_stats(s, design, controller, seed)


# ------------------------------------------------------------------------------------------ driver
@dataclass(frozen=True)
class RunTask:
    """Seeded runs of one (scenario, controller), picklable: what a worker runs (offboard.runner). The design
    travels pickled (built once, in the caller; a worker keeps it by design_key) and the scenario as its
    text, so that a worker on another machine needs neither the file nor the design time."""

    scenario_index: int
    design_key: str
    design_blob: bytes | None = field(repr=False)
    scenario_path: str | None
    scenario_text: str | None = field(repr=False)
    controller: str
    loop: str
    seeds: tuple
    steps: int
    duration_s: float
    disturbance: str = "model"
    x0: str = "scenario"
    out_dir: str | None = None
    estimate_noise: str = "off"
    sim_extra: tuple = ()


_DESIGNS: dict = {}  # design_key -> TubeDesign, per process
_SCENARIO_COPIES: dict = {}  # design_key -> a copy of the scenario file written by this process


def _task_design(t: RunTask):
    d = _DESIGNS.get(t.design_key)
    if d is None:
        if t.design_blob is not None:
            import pickle

            d = pickle.loads(t.design_blob)
        else:  # a design that does not pickle: built again here from the same scenario text
            from offboard.control.design import TubeDesign

            d = TubeDesign.from_scenario(_task_scenario_path(t))
        _DESIGNS[t.design_key] = d
    return d


def _design_blob(design) -> bytes | None:
    """The design pickled (cloudpickle for one with local functions), or None when it does not pickle."""
    import pickle

    try:
        return pickle.dumps(design)
    except (pickle.PicklingError, AttributeError, TypeError):
        pass
    try:
        import cloudpickle

        return cloudpickle.dumps(design)
    except Exception:  # noqa: BLE001 - not installed, or a part no pickler handles
        return None


def _task_scenario_path(t: RunTask):
    """The scenario file for the udp loop's flight: the caller's when it is here with the same text, else a
    copy in a temporary directory of this process."""
    if t.scenario_text is None:
        return None
    assert t.scenario_path is not None  # given with scenario_text
    try:
        if Path(t.scenario_path).read_text(encoding="utf-8") == t.scenario_text:
            return t.scenario_path
    except (OSError, UnicodeDecodeError):
        pass
    p = _SCENARIO_COPIES.get(t.design_key)
    if p is None:
        import atexit
        import shutil

        d = tempfile.mkdtemp(prefix="montecarlo-scenario-")
        atexit.register(shutil.rmtree, d, True)
        p = Path(d) / Path(t.scenario_path).name
        p.write_text(t.scenario_text, encoding="utf-8")
        _SCENARIO_COPIES[t.design_key] = p = str(p)
    return p


def run_task(t: RunTask) -> list[RunStats]:
    """The RunStats of the task's seeds, in seed order (in this process: the runner's unit of work)."""
    design = _task_design(t)
    out = []
    if t.loop == "linear":
        for s in t.seeds:
            x_init = None
            if t.x0 == "random":
                x_init = sample_initial_state(design, t.controller, np.random.default_rng((s, 1)))
            out.append(linear_run(design, t.controller, s, t.steps, t.disturbance, x_init))
        return out
    from offboard.runner import run_async

    path = _task_scenario_path(t)
    for s in t.seeds:
        with tempfile.TemporaryDirectory(prefix="montecarlo-") as tmp:
            d = (Path(t.out_dir) if t.out_dir is not None else Path(tmp)) / f"{t.controller}-{s}"
            r = run_async(udp_run(design, t.controller, s, t.duration_s, d, path, t.estimate_noise, t.sim_extra))
        out.append(r)
        if r.outcome == "interrupted":
            break
    return out


def _check_options(loop, runs, controllers, disturbance, x0, estimate_noise, duration_s) -> float:
    if loop not in ("linear", "udp"):
        raise ConfigError(f"--loop: must be 'linear' or 'udp', got {loop!r}")
    if estimate_noise not in ("off", "px4-sih", "mocap"):
        raise ConfigError(f"--estimate-noise: must be off, px4-sih or mocap, got {estimate_noise!r}")
    if loop != "udp" and estimate_noise != "off":
        raise ConfigError("--estimate-noise: applies to --loop udp only (the simulator's published estimate); "
                          "drop it or use --loop udp")
    if disturbance not in ("model", "extreme"):
        raise ConfigError(f"--disturbance: must be 'model' or 'extreme', got {disturbance!r}")
    if loop == "udp" and disturbance != "model":
        raise ConfigError("--disturbance: 'extreme' applies to --loop linear only (over UDP the disturbance is "
                          "the simulator's physics); drop it or use --loop linear")
    if loop == "udp" and x0 != "scenario":
        raise ConfigError("--x0: 'random' applies to --loop linear only (the demo flies to the scenario's x0)")
    if not isinstance(runs, int) or isinstance(runs, bool) or runs < 1:
        raise ConfigError(f"--runs: must be a positive integer, got {runs!r}")
    for c in controllers:
        if c not in CONTROLLERS:
            raise ConfigError(f"--controller: must be tube, modified or both, got {c!r}")
    duration_s = 10.0 if duration_s is None else float(duration_s)
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ConfigError("--duration: must be > 0 seconds of vehicle time; e.g. --duration 10")
    return duration_s


def run_montecarlo(design, controllers=CONTROLLERS, runs: int = 100, loop: str = "linear", seed: int = 0,
                   disturbance: str = "model", duration_s: float | None = None, x0: str = "scenario",
                   scenario_path=None, out_dir=None, progress: bool | None = None, estimate_noise: str = "off",
                   sim_extra=(), workers: int | None = None, scheduler: str | None = None) -> list[Summary]:
    """runs seeded closed loops per controller (seeds seed .. seed + runs - 1); one Summary per controller.
    estimate_noise, sim_extra: the udp loop's simulator (python -m sim --estimate-noise ..., extra flags).
    workers: local processes (None or 1: in this process); scheduler: a dask.distributed scheduler address
    instead. The Summaries are the same whatever workers or scheduler (runs are aggregated in seed order)."""
    return run_grid([(scenario_path, design)], controllers, runs=runs, loop=loop, seed=seed,
                    disturbance=disturbance, duration_s=duration_s, x0=x0, out_dir=out_dir, progress=progress,
                    estimate_noise=estimate_noise, sim_extra=sim_extra, workers=workers, scheduler=scheduler)[0]


def _scenario_dirs(paths: list) -> list[str]:
    """Per scenario, the subdirectory of --out for its flights (its file stem; numbered when stems repeat)."""
    stems = [Path(p).stem if p is not None else "paper" for p in paths]
    return [s if stems.count(s) == 1 else f"{i}-{s}" for i, s in enumerate(stems)]


def run_grid(scenarios: list, controllers=CONTROLLERS, runs: int = 100, loop: str = "linear", seed: int = 0,
             disturbance: str = "model", duration_s: float | None = None, x0: str = "scenario", out_dir=None,
             progress: bool | None = None, estimate_noise: str = "off", sim_extra=(), workers: int | None = None,
             scheduler: str | None = None) -> list[list[Summary]]:
    """Scenarios x controllers x seeds: scenarios is a list of (scenario_path or None, TubeDesign); one list
    of Summaries (one per controller) per scenario. With one scenario, out_dir holds DIR/<ctrl>-<seed>;
    with several, DIR/<scenario stem>/<ctrl>-<seed>."""
    import hashlib

    from offboard.runner import Runner

    duration_s = _check_options(loop, runs, controllers, disturbance, x0, estimate_noise, duration_s)
    if not scenarios:
        raise ConfigError("--scenario: no scenario given; give one or more TOML files")
    sub: list[str | None] = [*_scenario_dirs([p for p, _ in scenarios])] if len(scenarios) > 1 else [None]
    bases: list[dict[str, Any]] = []
    for i, (path, design) in enumerate(scenarios):
        blob = _design_blob(design)
        text = None if path is None else Path(path).read_text(encoding="utf-8")
        key = hashlib.sha256(blob if blob is not None else f"{path}\0{text}".encode()).hexdigest()
        _DESIGNS.setdefault(key, design)  # in this process: the caller's own design object
        sub_i = sub[i]
        d = None if out_dir is None else str(Path(out_dir) / sub_i) if sub_i else str(out_dir)
        bases.append(dict(scenario_index=i, design_key=key, design_blob=blob,
                          scenario_path=None if path is None else str(path), scenario_text=text, out_dir=d))
    summaries = [[Summary(controller=c, loop=loop, disturbance=disturbance) for c in controllers]
                 for _ in scenarios]
    runner = Runner(workers=1 if workers is None else workers, scheduler=scheduler,
                    preload=["offboard.montecarlo", "offboard.control.closed_loop"]
                    + (["offboard.commands.demo", "offboard.agent"] if loop == "udp" else []))
    total = runs * len(controllers) * len(scenarios)
    results: dict = {}
    with runner, Progress(total, f"montecarlo {loop}", enabled=progress) as bar:
        chunk = 1  # udp: one flight a task; linear in this process: one run a task (the bar moves per run)
        if loop == "linear" and runner.parallelism > 1:
            chunk = max(1, min(50, math.ceil(total / (4 * runner.parallelism))))
        tasks = []
        for b, (_path, design) in zip(bases, scenarios, strict=True):
            steps = max(1, int(round(duration_s / design.dt)))
            for c in controllers:
                for k in range(0, runs, chunk):
                    seeds = tuple(range(seed + k, seed + min(k + chunk, runs)))
                    tasks.append(RunTask(**b, controller=c, loop=loop, seeds=seeds, steps=steps,
                                         duration_s=duration_s, disturbance=disturbance, x0=x0,
                                         estimate_noise=estimate_noise, sim_extra=tuple(sim_extra)))
        for i, stats in runner.map(run_task, tasks):
            t = tasks[i]
            if any(r.outcome == "interrupted" for r in stats):  # Ctrl-C: the flight was ended; stop the loop
                raise KeyboardInterrupt
            results.setdefault((t.scenario_index, t.controller), []).extend(stats)
            bar.update(len(stats))
    for i, sums in enumerate(summaries):
        for s in sums:
            for r in sorted(results.get((i, s.controller), []), key=lambda r: r.seed):
                s.add(r)
    return summaries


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
            d = _finite(asdict(r))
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
