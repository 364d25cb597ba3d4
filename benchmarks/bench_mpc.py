"""Benchmark: one ModifiedTubeMPC step (all three axes) and one TubeMPC step over closed-loop runs of the paper's
scenario, against the same problems written with cvxpy Parameters (the way most Python users would), same run.

    python benchmarks/bench_mpc.py [--seeds 10] [--steps 60] [--cvxpy-seeds 2]

Prints median and p99 (microseconds) per controller and solver backend, and the ratio to cvxpy.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from offboard import ModifiedTubeMPC, TubeDesign, TubeMPC
from offboard.control.closed_loop import DisturbanceModel
from offboard.control.model import coupled_model


def closed_loop_times(design, ctrl, seeds: int, steps: int, step_fn=None) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU time of each controller step (s) over closed-loop runs (scenario disturbance model).

    On a shared machine the wall time includes waits for a core; the thread CPU time is this step's own cost.
    """
    A, B = coupled_model(design.dt)
    times, cpu = [], []
    NOT_OPTIMAL[0] = 0
    for seed in range(seeds):
        c = ctrl()
        dm = DisturbanceModel(design, seed=seed)
        x = design.scenario.x0.copy()
        for _ in range(steps):
            c0 = time.thread_time_ns()
            t0 = time.perf_counter()
            u = (step_fn or _step_u)(c, x)
            times.append(time.perf_counter() - t0)
            cpu.append((time.thread_time_ns() - c0) * 1e-9)
            x = A @ x + B @ u + dm.sample(x)
    return np.array(times), np.array(cpu)


NOT_OPTIMAL = [0]  # steps whose status was not "optimal" in the last closed_loop_times run


def _step_u(c, x):
    r = c.step(x)
    if r.status != "optimal":
        NOT_OPTIMAL[0] += 1
    return r.u


class CvxpyTube:
    """P̌_N (modified=True) or P_N per axis as cvxpy Problems with a Parameter for x (or x̄), built once."""

    def __init__(self, design, modified: bool, x0=None):
        import cvxpy as cp

        self.cp = cp
        self.design = design
        self.modified = modified
        self.blocks = []
        N = design.N
        for a in design.axes:
            n, m = a.B.shape
            p = cp.Parameter(n)
            xb = cp.Variable((N + 1, n))
            ub = cp.Variable((N, m))
            cons = []
            for i in range(N):
                cons += [xb[i + 1] == a.A @ xb[i] + a.B @ ub[i], a.U_bar.A @ ub[i] <= a.U_bar.b]
                if modified or i > 0:
                    cons += [a.X_bar.A @ xb[i] <= a.X_bar.b]
            cons += [a.X_f.A @ xb[N] <= a.X_f.b]
            cons += [a.Z.A @ (p - xb[0]) <= a.Z.b] if modified else [xb[0] == p]
            cost = sum(cp.quad_form(xb[i], a.Q) + cp.quad_form(ub[i], a.P) for i in range(N))
            cost += cp.quad_form(xb[N], a.Q_f)
            self.blocks.append((a, p, xb, ub, cp.Problem(cp.Minimize(cost), cons)))
        self.x_nominal = None if x0 is None else np.array(x0, float)

    def step(self, x) -> np.ndarray:
        u = np.zeros(3)
        xn = self.x_nominal  # controller 1: updated in place
        assert self.modified or xn is not None  # controller 1 starts from x0
        for a, p, xb, ub, prob in self.blocks:
            idx, iu = list(a.state_index), list(a.input_index)
            p.value = x[idx] if self.modified or xn is None else xn[idx]
            prob.solve(solver=self.cp.CLARABEL, warm_start=True)
            assert xb.value is not None and ub.value is not None  # solved
            xb0, ub0 = xb.value[0], ub.value[0]
            u[iu] = ub0 + a.K @ (x[idx] - xb0)
            if not self.modified and xn is not None:
                xn[idx] = a.A @ xb0 + a.B @ ub0
        return np.clip(u, self.design.u_lower, self.design.u_upper)


def sparse_qp(a, N: int):
    """P̌_N of one axis in SPARSE form (x̄_0..x̄_N and ū all decision variables, dynamics as equalities), for
    daqp: returns (H, f, A, bupper, blower, sense, param_rows, param_E) with bupper = b + E x on param_rows."""
    n, m = a.B.shape
    nv = (N + 1) * n + N * m
    ix = lambda i: slice(i * n, (i + 1) * n)  # noqa: E731
    iu = lambda i: slice((N + 1) * n + i * m, (N + 1) * n + (i + 1) * m)  # noqa: E731
    H = np.zeros((nv, nv))
    for i in range(N):
        H[ix(i), ix(i)] = 2 * a.Q
        H[iu(i), iu(i)] = 2 * a.P
    H[ix(N), ix(N)] = 2 * a.Q_f
    rows, up, lo, sense = [], [], [], []

    def add(M, u, lower=None, eq=False):
        rows.append(M)
        up.append(u)
        lo.append(u if eq else (-1e30 * np.ones(len(u)) if lower is None else lower))
        sense.append(np.full(len(u), 5 if eq else 0))

    for i in range(N):  # x̄_{i+1} - A x̄_i - B ū_i = 0
        M = np.zeros((n, nv))
        M[:, ix(i + 1)] = np.eye(n)
        M[:, ix(i)] = -a.A
        M[:, iu(i)] = -a.B
        add(M, np.zeros(n), eq=True)
    for i in range(N):
        M = np.zeros((len(a.X_bar.b), nv))
        M[:, ix(i)] = a.X_bar.A
        add(M, a.X_bar.b)
        M = np.zeros((len(a.U_bar.b), nv))
        M[:, iu(i)] = a.U_bar.A
        add(M, a.U_bar.b)
    M = np.zeros((len(a.X_f.b), nv))
    M[:, ix(N)] = a.X_f.A
    add(M, a.X_f.b)
    start = sum(len(r) for r in rows)
    M = np.zeros((len(a.Z.b), nv))
    M[:, ix(0)] = -a.Z.A
    add(M, a.Z.b)
    A = np.vstack(rows)
    return (H, np.zeros(nv), A, np.concatenate(up), np.concatenate(lo), np.concatenate(sense).astype(np.int32),
            slice(start, len(A)), -a.Z.A)


def condensed_vs_sparse(design, seeds: int, steps: int) -> dict:
    """Solver time (daqp, persistent workspace) of each axis QP of P̌_N, condensed vs sparse, along closed loops."""
    import daqp

    out: dict[str, list[float]] = {"condensed": [], "sparse": []}
    for seed in range(seeds):
        ctrl = ModifiedTubeMPC(design)
        models = []
        for b in ctrl.blocks:
            H, f, A, bu, bl, sense, rows, E = sparse_qp(b.a, design.N)
            mdl = daqp.Model()
            mdl.setup(H, f, A, bu.copy(), bl, sense)
            models.append((mdl, bu, rows, E))
        Ad, Bd = coupled_model(design.dt)
        dm = DisturbanceModel(design, seed=seed)
        x = design.scenario.x0.copy()
        for _ in range(steps):
            r = ctrl.step(x)
            for b, (mdl, bu, rows, E) in zip(ctrl.blocks, models, strict=True):
                xb = x[b.sx]
                t0 = time.perf_counter()
                b.solver.solve(xb)
                out["condensed"].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                ub = bu.copy()
                ub[rows] = bu[rows] + E @ xb
                mdl.update(bupper=ub)
                z, _, flag, _ = mdl.solve()
                out["sparse"].append(time.perf_counter() - t0)
                assert flag == 1
                assert np.allclose(z[:b.n], r.x_bar[b.sx], atol=1e-6)  # same optimum
            x = Ad @ x + Bd @ r.u + dm.sample(x)
    return {k: (float(np.median(v) * 1e6), float(np.percentile(v, 99) * 1e6)) for k, v in out.items()}


def stats(t: tuple[np.ndarray, np.ndarray]) -> tuple[float, float, float, float]:
    """(wall median, wall p99, cpu median, cpu p99) in microseconds."""
    w, c = t
    return (float(np.median(w) * 1e6), float(np.percentile(w, 99) * 1e6), float(np.median(c) * 1e6),
            float(np.percentile(c, 99) * 1e6))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--cvxpy-seeds", type=int, default=2)
    args = ap.parse_args(argv)
    design = TubeDesign.from_scenario()
    x0 = design.scenario.x0
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    print(f"machine: {os.cpu_count()} cores ({cpu}), load average {os.getloadavg()[0]:.2f} (shared with other "
          f"jobs); python {platform.python_version()}")
    print(f"paper scenario, N = {design.N}, three 2-D axes; {args.seeds} closed-loop runs x {args.steps} steps "
          f"(cvxpy: {args.cvxpy_seeds} runs)")
    rows = []
    bad = {}
    for name, make in (("ModifiedTubeMPC", lambda s: (lambda: ModifiedTubeMPC(design, solver=s))),
                       ("TubeMPC", lambda s: (lambda: TubeMPC(design, x0, solver=s)))):
        res = {}
        for solver in ("daqp", "proxsuite"):
            closed_loop_times(design, make(solver), 1, 5)  # warm up imports and caches
            res[solver] = stats(closed_loop_times(design, make(solver), args.seeds, args.steps))
            bad[(name, solver)] = NOT_OPTIMAL[0]
        modified = name == "ModifiedTubeMPC"
        res["cvxpy"] = stats(closed_loop_times(
            design, lambda modified=modified: CvxpyTube(design, modified, x0), args.cvxpy_seeds, args.steps,
            step_fn=lambda c, x: c.step(x)))
        rows.append((name, res))
    print(f"{'controller step (3 axes)':18s} {'backend':26s} {'wall med':>9s} {'wall p99':>9s} {'cpu med':>9s} "
          f"{'cpu p99':>9s}   (us)   {'x faster: wall med':>18s} {'wall p99':>9s} {'cpu med':>8s}")
    for name, res in rows:
        cw, cw99, cc, cc99 = res["cvxpy"]
        for backend, label in (("daqp", "daqp (default)"), ("proxsuite", "proxsuite"),
                               ("cvxpy", "cvxpy Parameters+Clarabel")):
            w, w99, c, c99 = res[backend]
            print(f"{name:18s} {label:26s} {w:9.1f} {w99:9.1f} {c:9.1f} {c99:9.1f}          "
                  f"{cw / w:18.1f} {cw99 / w99:9.1f} {cc / c:8.1f}")
    print("steps not solved to optimality (all are feasible: recursive feasibility; each falls back): "
          + ", ".join(f"{n} {s}: {k}/{args.seeds * args.steps}" for (n, s), k in bad.items()))
    cs = condensed_vs_sparse(design, max(1, args.seeds // 2), args.steps)
    (cm_, c99_), (sm_, s99_) = cs["condensed"], cs["sparse"]
    print(f"one axis QP of P̌_N with daqp (the solve alone, same optima): condensed (17 variables) median "
          f"{cm_:.1f} us, p99 {c99_:.1f} us; sparse (47 variables, 30 equalities) median {sm_:.1f} us, p99 "
          f"{s99_:.1f} us -> condensed is {sm_ / cm_:.1f}x faster (median)")
    w, w99, c, c99 = rows[0][1]["daqp"]
    print(f"aim (ModifiedTubeMPC, default backend): median < 100 us: wall {'met' if w < 100 else 'NOT met'}, "
          f"cpu {'met' if c < 100 else 'NOT met'}; p99 < 300 us: wall {'met' if w99 < 300 else 'NOT met'}, cpu "
          f"{'met' if c99 < 300 else 'NOT met'}; >= 30x cvxpy (median): "
          f"{'met' if rows[0][1]['cvxpy'][0] / w >= 30 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
