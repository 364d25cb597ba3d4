"""Monte Carlo proof that the tube holds: many seeded closed loops of a tube MPC, with their worst cases.

Two loops (offboard/montecarlo/loops.py): "linear", the sampled model in this process, and "udp", the full
simulator process over UDP in lockstep.

The grid (scenarios x controllers x seeds, `run_grid`) is cut into picklable tasks (`RunTask`, a few seeds of
one scenario and controller) run by the shared runner (offboard.processes.runner: this process, local worker
processes or a dask.distributed cluster) and summed in seed order, whatever ran them.

One job per module:
  offboard/montecarlo/campaign.py (this) options, tasks, dispatch to the runner, the Summaries
  offboard/montecarlo/loops.py    one run of either loop -> RunStats
  offboard/montecarlo/stats.py    RunStats, Summary and the margins/gauge they are measured by (the metrics)
  offboard/montecarlo/report.py   the printed table and the CSV
All in paper axes (x, y, z up) relative to the reference; the udp loop converts the NED telemetry.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.errors import ConfigError
from offboard.montecarlo.loops import linear_run, sample_initial_state, udp_run
from offboard.montecarlo.report import format_table as format_table  # re-exported: benchmarks import it here
from offboard.montecarlo.stats import RunStats, Summary
from offboard.netem.model import Impairment
from offboard.progress import Progress

CONTROLLERS = ("tube", "modified")


@dataclass(frozen=True)
class RunTask:
    """Seeded runs of one (scenario, controller), picklable: what a worker runs (offboard.processes.runner). The design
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
    netem: Impairment | None = None  # udp loop: the impaired link between simulator and agent (each way)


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
    from offboard.processes.runner import run_async

    path = _task_scenario_path(t)
    for s in t.seeds:
        with tempfile.TemporaryDirectory(prefix="montecarlo-") as tmp:
            d = (Path(t.out_dir) if t.out_dir is not None else Path(tmp)) / f"{t.controller}-{s}"
            r = run_async(udp_run(design, t.controller, s, t.duration_s, d, path, t.estimate_noise, t.sim_extra,
                                  netem=t.netem))
        out.append(r)
        if r.outcome == "interrupted":
            break
    return out


def _check_options(loop, runs, controllers, disturbance, x0, estimate_noise, duration_s, netem=None) -> float:
    if loop not in ("linear", "udp"):
        raise ConfigError(f"--loop: must be 'linear' or 'udp', got {loop!r}")
    if netem is not None and loop != "udp":
        raise ConfigError("--netem-loss/--netem-delay/--netem-jitter: apply to --loop udp only (the link between "
                          "the simulator and the agent); drop them or use --loop udp")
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
                   sim_extra=(), workers: int | None = None, scheduler: str | None = None,
                   netem: Impairment | None = None) -> list[Summary]:
    """runs seeded closed loops per controller (seeds seed .. seed + runs - 1); one Summary per controller.
    estimate_noise, sim_extra: the udp loop's simulator (python -m sim --estimate-noise ..., extra flags);
    netem: the udp loop's link impaired so, each way (offboard.netem.UdpProxy, seeded per run).
    workers: local processes (None or 1: in this process); scheduler: a dask.distributed scheduler address
    instead. The Summaries are the same whatever workers or scheduler (runs are aggregated in seed order)."""
    return run_grid([(scenario_path, design)], controllers, runs=runs, loop=loop, seed=seed,
                    disturbance=disturbance, duration_s=duration_s, x0=x0, out_dir=out_dir, progress=progress,
                    estimate_noise=estimate_noise, sim_extra=sim_extra, workers=workers, scheduler=scheduler,
                    netem=netem)[0]


def _scenario_dirs(paths: list) -> list[str]:
    """Per scenario, the subdirectory of --out for its flights (its file stem; numbered when stems repeat)."""
    stems = [Path(p).stem if p is not None else "paper" for p in paths]
    return [s if stems.count(s) == 1 else f"{i}-{s}" for i, s in enumerate(stems)]


def run_grid(scenarios: list, controllers=CONTROLLERS, runs: int = 100, loop: str = "linear", seed: int = 0,
             disturbance: str = "model", duration_s: float | None = None, x0: str = "scenario", out_dir=None,
             progress: bool | None = None, estimate_noise: str = "off", sim_extra=(), workers: int | None = None,
             scheduler: str | None = None, netem: Impairment | None = None) -> list[list[Summary]]:
    """Scenarios x controllers x seeds: scenarios is a list of (scenario_path or None, TubeDesign); one list
    of Summaries (one per controller) per scenario. With one scenario, out_dir holds DIR/<ctrl>-<seed>;
    with several, DIR/<scenario stem>/<ctrl>-<seed>."""
    import hashlib

    from offboard.processes.runner import Runner

    duration_s = _check_options(loop, runs, controllers, disturbance, x0, estimate_noise, duration_s, netem)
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
                    preload=["offboard.montecarlo.campaign", "offboard.control.closed_loop"]
                    + (["offboard.flights.demo", "offboard.agent.agent"] if loop == "udp" else []))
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
                                         estimate_noise=estimate_noise, sim_extra=tuple(sim_extra),
                                         netem=netem))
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
