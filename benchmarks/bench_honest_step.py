"""Benchmark: the cost of one honest-tube controller step (first-order lag axes (p, v, a), estimation error E in
the tightening, the template tube, delay compensation with the state's time and age) against today's paper
step (double integrator, E = {0}, Z_6, no prediction), both controllers, all three axes, in the same run.

    python benchmarks/bench_honest_step.py [--seeds 5] [--steps 60]

Prints median and p99 (microseconds, wall and thread CPU: the wall p99 includes the machine's preemptions) per
variant and the ratio to the BASELINE paper step: the step path as it was before the fast step (a frozen copy in
benchmarks/baseline_step.py), run here on the same closed loops, so the ratio compares two implementations on the
same machine at the same load. Each variant flies the closed loop of its own model (closed_loop.simulate's plant)
with the scenario's disturbance; the baseline and the current controller must agree on every step's u (checked,
max difference printed).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from offboard.control.closed_loop import DisturbanceModel
from offboard.control.design import TubeDesign
from offboard.control.model import axis_model
from offboard.control.mpc import ModifiedTubeMPC, TubeMPC
from offboard.control.scenario import parse_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
import baseline_step  # noqa: E402  (the frozen copy of the former step path)

IMPLEMENTATIONS = {"baseline": (baseline_step.TubeMPC, baseline_step.ModifiedTubeMPC),
                   "current": (TubeMPC, ModifiedTubeMPC)}


def paper(**sections) -> dict:
    d = tomllib.loads(resources.files("offboard").joinpath("scenarios", "paper.toml").read_text())
    d.update(sections)
    return d


def variants() -> dict:
    honest = paper(model={"kind": "first_order_lag", "tau_s": [0.03, 0.03, 0.02], "delay_s": [0.05, 0.05, 0.0]},
                   tube={"method": "template"},
                   estimation={"e_lower": [-0.003, -0.03], "e_upper": [0.003, 0.03]})
    return {"paper (DI, Z_6, E = {0})": paper(), "honest (lag, template Z, E, delay)": honest}


def run(design: TubeDesign, kind: str, seeds: int, steps: int, timed: bool,
        impl: str = "current") -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Per step: wall and thread-CPU seconds, the count of non-optimal steps, and the commands u (steps, 3)."""
    import scipy.linalg

    As, Bs = zip(*[axis_model(design.dt, design.scenario.axis_model, float(t)) for t in design.scenario.tau_s],
                 strict=True)
    A, B = scipy.linalg.block_diag(*As), scipy.linalg.block_diag(*Bs)
    tube, modified = IMPLEMENTATIONS[impl]
    wall, cpu, bad, us = [], [], 0, []
    for seed in range(seeds):
        x = design.full_state(design.scenario.x0)
        c = tube(design, design.scenario.x0) if kind == "tube" else modified(design)
        dm = DisturbanceModel(design, seed=seed)
        for k in range(steps):
            x6 = design.pv_part(x)
            c0, t0 = time.thread_time_ns(), time.perf_counter()
            r = c.step(x6, t_s=k * design.dt, age_s=0.0) if timed else c.step(x6)
            wall.append(time.perf_counter() - t0)
            cpu.append((time.thread_time_ns() - c0) * 1e-9)
            bad += r.status != "optimal"
            us.append(r.u)
            x = A @ x + B @ r.u + design.full_state(dm.sample(x6))
    return np.array(wall), np.array(cpu), bad, np.array(us)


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
    print("ratio: wall median / the baseline paper step's wall median (same controller); du: max |u - u_baseline|")
    for kind in ("tube", "modified"):
        base, u_base = 0.0, {}
        for impl in IMPLEMENTATIONS:
            for i, (name, d) in enumerate(designs.items()):
                run(d, kind, 1, 10, i > 0, impl)  # warm-up
                wall, cpu, bad, u = run(d, kind, a.seeds, a.steps, i > 0, impl)
                med, p99 = np.median(wall) * 1e6, np.percentile(wall, 99) * 1e6
                cmed, c99 = np.median(cpu) * 1e6, np.percentile(cpu, 99) * 1e6
                if impl == "baseline":
                    u_base[name] = u
                    base = base or med
                du = float(np.abs(u - u_base[name]).max())
                print(f"{kind:8s} {impl:8s} {name:36s} wall median {med:7.1f} µs  p99 {p99:7.1f} µs  "
                      f"cpu median {cmed:7.1f} p99 {c99:7.1f} µs  ratio {med / base:4.2f}  "
                      f"not optimal {bad}/{len(wall)}  du {du:.1e}")


if __name__ == "__main__":
    main()
