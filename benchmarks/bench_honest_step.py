"""Benchmark: the cost of one honest-tube controller step (first-order lag axes (p, v, a), estimation error E in
the tightening, the template tube, delay compensation with the state's time and age) against today's paper
step (double integrator, E = {0}, Z_6, no prediction), both controllers, all three axes, in the same run.

    python benchmarks/bench_honest_step.py [--seeds 5] [--steps 60]

Prints median and p99 (microseconds, wall and thread CPU) per variant and the ratio to the paper step. Each
variant flies the closed loop of its own model (closed_loop.simulate's plant) with the scenario's disturbance.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import tomllib
from importlib import resources

import numpy as np

from offboard.control.closed_loop import DisturbanceModel
from offboard.control.design import TubeDesign
from offboard.control.model import axis_model
from offboard.control.mpc import ModifiedTubeMPC, TubeMPC
from offboard.control.scenario import parse_scenario


def paper(**sections) -> dict:
    d = tomllib.loads(resources.files("offboard").joinpath("scenarios", "paper.toml").read_text())
    d.update(sections)
    return d


def variants() -> dict:
    honest = paper(model={"kind": "first_order_lag", "tau_s": [0.03, 0.03, 0.02], "delay_s": [0.05, 0.05, 0.0]},
                   tube={"method": "template"},
                   estimation={"e_lower": [-0.003, -0.03], "e_upper": [0.003, 0.03]})
    return {"paper (DI, Z_6, E = {0})": paper(), "honest (lag, template Z, E, delay)": honest}


def run(design: TubeDesign, kind: str, seeds: int, steps: int, timed: bool) -> tuple[np.ndarray, np.ndarray, int]:
    import scipy.linalg

    As, Bs = zip(*[axis_model(design.dt, design.scenario.axis_model, float(t)) for t in design.scenario.tau_s])
    A, B = scipy.linalg.block_diag(*As), scipy.linalg.block_diag(*Bs)
    wall, cpu, bad = [], [], 0
    for seed in range(seeds):
        x = design.full_state(design.scenario.x0)
        c = TubeMPC(design, design.scenario.x0) if kind == "tube" else ModifiedTubeMPC(design)
        dm = DisturbanceModel(design, seed=seed)
        for k in range(steps):
            x6 = design.pv_part(x)
            c0, t0 = time.thread_time_ns(), time.perf_counter()
            r = c.step(x6, t_s=k * design.dt, age_s=0.0) if timed else c.step(x6)
            wall.append(time.perf_counter() - t0)
            cpu.append((time.thread_time_ns() - c0) * 1e-9)
            bad += r.status != "optimal"
            x = A @ x + B @ r.u + design.full_state(dm.sample(x6))
    return np.array(wall), np.array(cpu), bad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=60)
    a = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.2f}, python {platform.python_version()}")
    designs = {}
    for name, data in variants().items():
        t0 = time.perf_counter()
        designs[name] = TubeDesign(parse_scenario(data, name))
        print(f"design {name}: {time.perf_counter() - t0:.2f} s")
    base = {}
    for kind in ("tube", "modified"):
        for i, (name, d) in enumerate(designs.items()):
            run(d, kind, 1, 10, i > 0)  # warm-up
            wall, cpu, bad = run(d, kind, a.seeds, a.steps, i > 0)
            med, p99 = np.median(wall) * 1e6, np.percentile(wall, 99) * 1e6
            cmed = np.median(cpu) * 1e6
            if i == 0:
                base[kind] = med
            ratio = med / base[kind]
            print(f"{kind:8s} {name:38s} wall median {med:7.1f} µs  p99 {p99:7.1f} µs  cpu median {cmed:7.1f} µs"
                  f"  ratio {ratio:4.2f}  not optimal {bad}/{len(wall)}")


if __name__ == "__main__":
    main()
