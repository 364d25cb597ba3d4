"""Monte Carlo throughput.

    python benchmarks/bench_montecarlo.py [--runs 50]
        linear closed-loop runs per second, per controller, against a baseline in the same process (the bare
        closed_loop.simulate call, without the montecarlo bookkeeping): median and p99 seconds per 10 s run
        (100 steps) and the overhead ratio of offboard.montecarlo.campaign.

    python benchmarks/bench_montecarlo.py --parallel [--loop udp] [--runs 10] [--workers 2]
        the whole table (both controllers, --runs each; udp: one simulator process per flight, lockstep) in
        this process and on --workers local processes, in the same run: wall times, their ratio (target <=
        0.6 with 2 workers), whether the tables are identical, and the machine (CPU, cores, load average
        before and after each table: other work on the machine slows both sides).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _machine() -> str:
    import os
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    cores: int | None
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    return f"{cpu}, {cores} core(s) usable, Python {platform.python_version()}"


def _load() -> str:
    import os

    try:
        return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    except OSError:
        return "load n/a"


def parallel(args) -> None:
    from offboard import TubeDesign
    from offboard.montecarlo.campaign import format_table, run_montecarlo

    design = TubeDesign.from_scenario(None)  # once, outside the timings (both sides use it)
    print(f"machine: {_machine()}")
    print(f"table: --loop {args.loop}, {args.runs} runs x 2 controllers, seed 0")
    walls, tables = {}, {}
    for workers in (None, args.workers):
        name = "sequential" if workers is None else f"--workers {workers}"
        before = _load()
        t0 = time.perf_counter()
        sums = run_montecarlo(design, runs=args.runs, loop=args.loop, seed=0, workers=workers, progress=False)
        walls[name] = time.perf_counter() - t0
        tables[name] = format_table(sums)
        print(f"{name:12s} wall {walls[name]:7.1f} s  ({walls[name] / (2 * args.runs):5.2f} s per run; "
              f"{before} before, {_load()} after)", flush=True)
    seq, par = walls.values()
    same = len(set(tables.values())) == 1
    print(f"ratio --workers {args.workers} / sequential: {par / seq:.3f} (target <= 0.6); tables identical: {same}")
    print(tables["sequential"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=None, help="runs per controller (default 50; --parallel: 10)")
    ap.add_argument("--parallel", action="store_true", help="the table sequential vs --workers (see above)")
    ap.add_argument("--loop", choices=("linear", "udp"), default="udp", help="--parallel: the loop (default udp)")
    ap.add_argument("--workers", type=int, default=2, help="--parallel: local worker processes (default 2)")
    args = ap.parse_args()
    if args.parallel:
        args.runs = args.runs or 10
        parallel(args)
        return
    args.runs = args.runs or 50
    from offboard import TubeDesign
    from offboard.control.closed_loop import simulate
    from offboard.montecarlo.campaign import linear_run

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
        print(f"{controller:8s} simulate: median {np.median(b) * 1e3:6.1f} ms  "
              f"p99 {np.percentile(b, 99) * 1e3:6.1f} ms | "
              f"montecarlo run: median {np.median(o) * 1e3:6.1f} ms  p99 {np.percentile(o, 99) * 1e3:6.1f} ms | "
              f"ratio {np.median(o) / np.median(b):.3f} | {1 / np.median(o):.1f} runs/s")


if __name__ == "__main__":
    main()
