"""Monte Carlo throughput: linear closed-loop runs per second, per controller, against a baseline in the same
process (the bare closed_loop.simulate call, without the montecarlo bookkeeping).

    python benchmarks/bench_montecarlo.py [--runs 50]

Prints median and p99 seconds per 10 s run (100 steps) and the overhead ratio of offboard.montecarlo.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=50)
    args = ap.parse_args()
    from offboard import TubeDesign
    from offboard.control.closed_loop import simulate
    from offboard.montecarlo import linear_run

    design = TubeDesign.from_scenario(None)
    for controller in ("tube", "modified"):
        base, ours = [], []
        for k in range(args.runs):  # interleaved: the same machine load for both
            t0 = time.perf_counter()
            simulate(design, controller, steps=100, seed=k)
            base.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            linear_run(design, controller, k, 100)
            ours.append(time.perf_counter() - t0)
        b, o = np.array(base), np.array(ours)
        print(f"{controller:8s} simulate: median {np.median(b) * 1e3:6.1f} ms  p99 {np.percentile(b, 99) * 1e3:6.1f} ms | "
              f"montecarlo run: median {np.median(o) * 1e3:6.1f} ms  p99 {np.percentile(o, 99) * 1e3:6.1f} ms | "
              f"ratio {np.median(o) / np.median(b):.3f} | {1 / np.median(o):.1f} runs/s")


if __name__ == "__main__":
    main()
