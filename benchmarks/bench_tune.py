"""Benchmark of `offboard tune` backends on the paper's 3 x 3 grid (K and K_f poles of section 6), against the
baseline of one process (workers=1) run in the same script with the same spec.

Backends: local processes (ProcessPoolExecutor, 2 workers) and a dask.distributed LocalCluster (2 worker
processes on 127.0.0.1, started here; cluster start-up not timed). Each is checked to give the baseline's CSV
(minus the *_time_* columns). Also prints the per-task cost split (design vs closed-loop runs).

    python benchmarks/bench_tune.py [--repeat 3] [--runs 4] [--steps 60]
"""
from __future__ import annotations

import argparse
import statistics
import time

from offboard import tuning
from offboard.control.scenario import load_scenario

K = "0.3,0.2 0.7,0.6 0.9,0.8"
KF = "0.97,0.95 0.9,0.8 0.8,0.6"


def timed(fn, repeat):
    out, ts = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return out, ts


def summary(name, ts, base=None):
    med = statistics.median(ts)
    p_max = max(ts)
    ratio = f"  speed-up x{base / med:4.2f}" if base else ""
    print(f"{name:<28} median {med:6.2f} s  max {p_max:6.2f} s  (n={len(ts)}){ratio}")
    return med


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args()
    sc = load_scenario(None)
    combs = tuning.grid(tuning.parse_pole_pairs(K, "k"), tuning.parse_pole_pairs(KF, "kf"), base=sc)
    spec = tuning.SweepSpec(sc, combs, runs=args.runs, steps=args.steps, seed=0)
    print(f"paper grid: {len(combs)} combinations x {args.runs} runs x 2 controllers x {args.steps} steps, "
          f"{tuning.cpu_count()} cores")
    tuning.run_sweep(tuning.SweepSpec(sc, combs[:1], runs=1, steps=5), workers=1)  # warm imports and caches

    base_res, ts = timed(lambda: tuning.run_sweep(spec, workers=1), args.repeat)
    base = summary("baseline: 1 process", ts)
    ref = tuning.without_timing(tuning.csv_text(base_res.rows))

    res, ts = timed(lambda: tuning.run_sweep(spec, workers=2), args.repeat)
    summary("local: 2 worker processes", ts, base)
    assert tuning.without_timing(tuning.csv_text(res.rows)) == ref, "2 workers differ from 1"

    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, protocol="tcp", host="127.0.0.1",
                      dashboard_address=None) as cluster:
        tuning.run_sweep(tuning.SweepSpec(sc, combs, runs=1, steps=5), scheduler=cluster.scheduler_address)  # warm
        res, ts = timed(lambda: tuning.run_sweep(spec, scheduler=cluster.scheduler_address), args.repeat)
    summary("dask: 2 worker processes", ts, base)
    assert tuning.without_timing(tuning.csv_text(res.rows)) == ref, "dask differs from local"

    ok = [r for r in base_res.rows if r["status"] == "ok"]
    design = statistics.median(r["design_time_s"] for r in ok)
    solve = statistics.median(r["modified_solve_time_mean_s"] for r in ok)
    print(f"per feasible combination: design median {design:.3f} s; ModifiedTubeMPC QP median {solve * 1e3:.3f} ms "
          f"per step; all CSVs equal (minus *_time_* columns)")


if __name__ == "__main__":
    main()
