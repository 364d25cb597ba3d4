"""`offboard tune`: the paper's tuning study (sections 5-6) on a scenario: sweep the poles of A + BK and
A + BK_f (and the Z rule), write DIR/tuning.csv and trade-off plots, print the Pareto-best choices.

Every combination K x K_f x Z-rule gets its set metrics per paper axis (suffix _x, _y, _z: area and vertex
count of Z, |ū| bound, facets/area/iterations of X̄_f, area of X̄_N) and the closed-loop metrics of both
controllers (prefix tube_ = TubeMPC 4.1, modified_ = ModifiedTubeMPC 4.2) over --runs seeded disturbance
runs of the sampled model from the scenario's x0, over all three axes. Columns with "_time_" in their name
are wall-clock timings; all others are identical for a seed whatever --workers or --scheduler.

--scheduler tcp://HOST:PORT sends the same tasks to a running dask.distributed cluster (`dask scheduler`,
`dask worker tcp://HOST:PORT` on each machine); its workers need this package installed (pip install
'tubeflight[tune]'), not the scenario file (the parsed scenario travels with each task).

Example (the paper's grid): offboard tune --k-poles "0.3,0.2 0.7,0.6 0.9,0.8" \\
    --kf-poles "0.97,0.95 0.9,0.8 0.8,0.6" --runs 10 --out tune-out
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from offboard.errors import ConfigError

MAX_LISTED = 20  # infeasible rows listed in the printed summary
PLOTS = ("tune_z.png", "tune_u_bar.png", "tune_terminal.png", "tune_pareto.png")


def add_parser(subparsers) -> None:
    from offboard.commands.checks import integer

    p = subparsers.add_parser("tune", help="sweep K / K_f poles: set metrics, closed-loop runs, Pareto-best",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default=None, metavar="FILE", help="scenario TOML (default: the paper's)")
    p.add_argument("--k-poles", default=None, metavar="PAIRS",
                   help='pole pairs of A + BK, e.g. "0.3,0.2 0.7,0.6 0.9,0.8" (default: the scenario\'s)')
    p.add_argument("--kf-poles", default=None, metavar="PAIRS",
                   help='pole pairs of A + BK_f, e.g. "0.97,0.95 0.9,0.8 0.8,0.6" (default: the scenario\'s)')
    g = p.add_mutually_exclusive_group()
    g.add_argument("--z-iterations", default=None, metavar="I",
                   help="Z = Z_i of the RPI sequence: 6, 0..8 or 2,4,6 (default: the scenario's [tube])")
    g.add_argument("--eps", default=None, metavar="EPS",
                   help="Z = mrpi_outer with precision eps instead: 0.01 or 0.05,0.01")
    p.add_argument("--runs", type=integer(0, 1_000_000, what="a number of runs"), default=10, metavar="N",
                   help="seeded disturbance runs per combination and controller (default 10; 0: sets only)")
    p.add_argument("--steps", type=integer(1, 1_000_000, what="a number of control periods"), default=60, metavar="K",
                   help="control periods per run (default 60)")
    p.add_argument("--seed", type=integer(0, 2**31 - 1, what="a seed"), default=0, metavar="S",
                   help="base seed of the runs (default 0)")
    w = p.add_mutually_exclusive_group()
    w.add_argument("--workers", type=integer(1, 1024, what="a number of worker processes"), default=None,
                   metavar="W",
                   help="local worker processes (default: all cores; 1: in this process)")
    w.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on this running dask.distributed scheduler instead of local processes")
    p.add_argument("--axis", choices=("x", "y", "z"), default=None,
                   help="axis of the plotted sets and of the Pareto choice (default: the wall axis, else y)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output directory (tuning.csv, tuning_columns.txt with the meaning of each column, tune_*.png)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=run)


def build_spec(args):
    """The SweepSpec of the parsed arguments (ConfigError on bad ones)."""
    from offboard import tuning
    from offboard.control.scenario import load_scenario

    if args.runs < 0:
        raise ConfigError(f"--runs: must be >= 0, got {args.runs}")
    if args.steps < 1:
        raise ConfigError(f"--steps: must be >= 1, got {args.steps}")
    if args.seed < 0:
        raise ConfigError(f"--seed: must be >= 0, got {args.seed}")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    ks = tuning.parse_pole_pairs(args.k_poles, "--k-poles") if args.k_poles is not None else []
    kfs = tuning.parse_pole_pairs(args.kf_poles, "--kf-poles") if args.kf_poles is not None else []
    its = tuning.parse_iterations(args.z_iterations) if args.z_iterations is not None else None
    eps = tuning.parse_eps(args.eps) if args.eps is not None else None
    sc = load_scenario(args.scenario)
    if sc.coupled:
        raise ConfigError(f"--scenario: {sc.source} uses the coupled 6-D model; `offboard tune` sweeps per-axis "
                          "scenarios (box X and U) only")
    axis = args.axis or sc.disturbance.wall_axis or "y"
    combs = tuning.grid(ks, kfs, its, eps, base=sc)
    return tuning.SweepSpec(scenario=sc, combinations=combs, runs=args.runs, steps=args.steps, seed=args.seed,
                            axis=axis)


def run(args) -> int:
    from offboard import tuning
    from offboard.progress import Progress

    spec = build_spec(args)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out: cannot create {out} ({exc.strerror}); give a writable directory") from None
    where = f"dask scheduler {args.scheduler}" if args.scheduler else \
        f"{args.workers or tuning.cpu_count()} local worker(s)"
    print(f"offboard tune: {len(spec.combinations)} combination(s) x {spec.runs} run(s) x 2 controllers, "
          f"{spec.steps} steps, seed {spec.seed}, on {where}", flush=True)
    bar = Progress(0, "tune")
    def on_done(done, total):
        bar.total = total
        bar.update()
    with bar:
        result = tuning.run_sweep(spec, workers=args.workers, scheduler=args.scheduler, on_task_done=on_done)
    csv_path = out / "tuning.csv"
    csv_path.write_text(tuning.csv_text(result.rows))
    help_path = out / "tuning_columns.txt"
    help_path.write_text("".join(f"{c}: {tuning.COLUMN_HELP[c]}\n" for c in tuning.COLUMNS))
    print(pareto_text(result))
    written = [csv_path, help_path]
    if not args.no_plots:
        written += write_plots(result, out)
    for p in written:
        print(f"wrote {p}")
    return 0


# --------------------------------------------------------------------------------------------- text
def _z_label(row) -> str:
    if row["tube_method"] == "rpi_sequence":
        return f"Z_{row['z_iterations']}"
    return f"eps={row['z_eps']:g}" if row["tube_method"] == "mrpi_outer" else str(row["tube_method"])


def _f(v, fmt) -> str:
    """format(v, fmt), or "-" padded to the field width for a missing value."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        width = fmt.split(".")[0].rstrip("dfs")
        return "-".rjust(int(width) if width.isdigit() else 1)
    return format(v, fmt)


def pareto_text(result) -> str:
    """The printed summary: the Pareto-best rows as a table, then the infeasible ones with their reasons."""
    from offboard.tuning.rows import pareto_objectives

    a = result.spec.axis
    rows = result.rows
    runs = result.spec.runs > 0
    obj = ", ".join(f"{c} {'min' if s == 'min' else 'max'}" for c, s in pareto_objectives(a, runs))
    which = "feasible rows without state-constraint violations" if runs else "feasible rows, no runs"
    lines = [f"Pareto-best of {len(rows)} (non-dominated over {obj}; {which}; sets on axis {a}"
             + (", costs over all axes):" if runs else "):")]
    head = (f"  {'#':>3} {'K poles':<10} {'K_f poles':<10} {'Z':<9} {'Z_area':>8} {'Z_vert':>6} {'|u_bar|':>7} "
            f"{'Xf_fac':>6} {'Xf_area':>8} {'XN_area':>8} {'cost_1':>8} {'cost_2':>8} {'settle_2_s':>10} "
            f"{'exits_1+2':>9}")
    lines.append(head)
    lines.append("      (1 = TubeMPC 4.1, 2 = ModifiedTubeMPC 4.2: mean cost, mean settling time to Z, tube exits)")
    for i in result.pareto:
        r = rows[i]
        lines.append(
            f"  {r['combination']:>3} {r['k_poles']:<10} {r['kf_poles']:<10} {_z_label(r):<9} "
            f"{_f(r[f'Z_area_{a}'], '8.5f')} {_f(r[f'Z_vertices_{a}'], '6d')} {_f(r[f'u_bar_bound_{a}'], '7.3f')} "
            f"{_f(r[f'Xf_facets_{a}'], '6d')} {_f(r[f'Xf_area_{a}'], '8.4f')} {_f(r[f'XN_area_{a}'], '8.4f')} "
            f"{_f(r['tube_cost_mean'], '8.3f')} {_f(r['modified_cost_mean'], '8.3f')} "
            f"{_f(r['modified_settle_s_mean'], '10.2f')} "
            f"{_f((r['tube_tube_exits'] or 0) + (r['modified_tube_exits'] or 0), '9d')}")
    if not result.pareto:
        lines.append("  (none: no feasible combination without violations)")
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        lines.append(f"infeasible: {len(bad)} of {len(rows)}")
        for r in bad[:MAX_LISTED]:
            lines.append(f"  {r['combination']:>3} K {r['k_poles']:<10} K_f {r['kf_poles']:<10} {_z_label(r):<9} "
                         f"{r['reason']}: {r['detail']}")
        if len(bad) > MAX_LISTED:
            lines.append(f"  ... and {len(bad) - MAX_LISTED} more (see the reason column of tuning.csv)")
    viol = [r for r in rows if r["status"] == "ok" and (r["tube_x_violations"] or r["modified_x_violations"])]
    if viol:
        lines.append("with state-constraint violations: " + " ".join(f"#{r['combination']}" for r in viol))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------- plots
def _loop(V):
    V = np.asarray(V, float)
    c = V.mean(axis=0)
    V = V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]
    return np.vstack([V, V[:1]])


def _reference_choice(rows, spec):
    """(K label, Z label) of the rows drawn as sets: the scenario's K if swept (else the first K with a
    feasible row), and the scenario's Z rule if swept (else the last one)."""
    from offboard.tuning.rows import _poles_text

    sc = spec.scenario
    zl = [_z_label(r) for r in rows]
    want_z = f"Z_{sc.tube_iterations}" if sc.tube_method == "rpi_sequence" else f"eps={sc.tube_eps:g}"
    z = want_z if want_z in zl else zl[-1]
    want_k = _poles_text(sc.k_poles, None)
    ks = [r["k_poles"] for r in rows if _z_label(r) == z]
    ok = [r["k_poles"] for r in rows if _z_label(r) == z and r["status"] == "ok"]
    k = want_k if want_k in ok else (ok[0] if ok else ks[0])
    return k, z


def write_plots(result, out: Path) -> list:
    """tune_z.png (Figs. 2-3), tune_u_bar.png (6.1's |ū| bounds), tune_terminal.png (Fig. 4), tune_pareto.png."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, pdata, spec = result.rows, result.plot_data, result.spec
    a = spec.axis
    ks = list(dict.fromkeys(r["k_poles"] for r in rows))
    kfs = list(dict.fromkeys(r["kf_poles"] for r in rows))
    zs = list(dict.fromkeys(_z_label(r) for r in rows))
    k_ref, z_ref = _reference_choice(rows, spec)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    lab = (f"p_{a} (m)", f"v_{a} (m/s)")
    paths = []

    # Figures 2 and 3: Z on the (p, v) plane; area against vertex count
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    first_kf = kfs[0]
    if len(zs) > 1:
        z_seq = [(i, row) for i, row in enumerate(rows) if row["k_poles"] == k_ref and row["kf_poles"] == first_kf]
        for j, (i, row) in enumerate(z_seq):
            if pdata[i] and pdata[i]["Z"] is not None:
                L = _loop(pdata[i]["Z"])
                ax1.plot(L[:, 0], L[:, 1], color=plt.cm.viridis(j / max(len(z_seq) - 1, 1)), lw=1, label=_z_label(row))
        ax1.set_title(f"Z sequence, K poles {k_ref} (Fig. 2)")
    else:
        for j, k in enumerate(ks):
            i = next(i for i, r in enumerate(rows) if r["k_poles"] == k)
            if pdata[i] and pdata[i]["Z"] is not None:
                L = _loop(pdata[i]["Z"])
                ax1.plot(L[:, 0], L[:, 1], color=colors[j % len(colors)], lw=1.2, label=f"K poles {k}")
        ax1.set_title(f"{zs[0]} for each K (Fig. 3)")
    ax1.set_xlabel(lab[0])
    ax1.set_ylabel(lab[1])
    ax1.legend(fontsize=7)
    ax1.grid(alpha=0.3)
    for j, k in enumerate(ks):
        sel = [r for r in rows if r["k_poles"] == k and r["kf_poles"] == first_kf and r[f"Z_area_{a}"] is not None]
        if sel:
            ax2.plot([r[f"Z_vertices_{a}"] for r in sel], [r[f"Z_area_{a}"] for r in sel], "o-",
                     color=colors[j % len(colors)], label=f"K poles {k}")
            for r in sel:
                ax2.annotate(_z_label(r), (r[f"Z_vertices_{a}"], r[f"Z_area_{a}"]), fontsize=6)
    ax2.set_xlabel(f"vertices of Z (axis {a})")
    ax2.set_ylabel(f"area of Z (axis {a}, m^2/s)")
    ax2.set_yscale("log")
    ax2.set_title("area against complexity of Z (Fig. 2 right)")
    ax2.legend(fontsize=7)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(_save(fig, out / "tune_z.png", plt))

    # 6.1: the bound on |ū| against the poles of A + BK
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    width = 0.8 / max(len(zs), 1)
    for j, z in enumerate(zs):
        vals = []
        for k in ks:
            r = next((r for r in rows if r["k_poles"] == k and _z_label(r) == z), None)
            v = r[f"u_bar_bound_{a}"] if r else None
            vals.append(np.nan if v is None else v)
        ax.bar(np.arange(len(ks)) + (j - (len(zs) - 1) / 2) * width, vals, width, label=z,
               color=colors[j % len(colors)])
    ax.set_xticks(np.arange(len(ks)), [f"{k}" for k in ks])
    ax.set_xlabel("poles of A + BK")
    ax.set_ylabel(f"bound on |u_bar_{a}| (m/s^2)")
    ax.set_title(f"room left in U_bar = U - KZ, axis {a} (6.1)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    paths.append(_save(fig, out / "tune_u_bar.png", plt))

    # Figure 4: X_f and X_N for each K_f; their areas and X_f's facets against K_f
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.5))
    for j, kf in enumerate(kfs):
        i_ref = next((i for i, r in enumerate(rows) if r["k_poles"] == k_ref and r["kf_poles"] == kf
                      and _z_label(r) == z_ref), None)
        if i_ref is None or not pdata[i_ref] or pdata[i_ref]["X_f"] is None:
            continue
        c = colors[j % len(colors)]
        L = _loop(pdata[i_ref]["X_f"])
        ax1.plot(L[:, 0], L[:, 1], color=c, label=f"K_f poles {kf}")
        L = _loop(pdata[i_ref]["X_N"])
        ax2.plot(L[:, 0], L[:, 1], color=c, label=f"K_f poles {kf}")
    for ax, name in ((ax1, "terminal set X_f_bar"), (ax2, "feasible set X_N_bar")):
        ax.set_title(f"{name}, K poles {k_ref}, {z_ref} (Fig. 4)")
        ax.set_xlabel(lab[0])
        ax.set_ylabel(lab[1])
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, f"no feasible design for K poles {k_ref}", ha="center", transform=ax.transAxes)
    x = np.arange(len(kfs))
    ax3b = ax3.twinx()
    for j, k in enumerate(ks):
        sel_kf = [next((r for r in rows if r["k_poles"] == k and r["kf_poles"] == kf and _z_label(r) == z_ref), None)
               for kf in kfs]

        def col(name, sel=sel_kf):
            return [np.nan if (r is None or r[name] is None) else r[name] for r in sel]

        c = colors[j % len(colors)]
        ax3.plot(x, col(f"Xf_area_{a}"), "o-", color=c, label=f"X_f area, K {k}")
        ax3.plot(x, col(f"XN_area_{a}"), "s--", color=c, label=f"X_N area, K {k}")
        ax3b.plot(x, col(f"Xf_facets_{a}"), "^:", color=c, alpha=0.6)
    ax3.set_xticks(x, kfs)
    ax3.set_xlabel("poles of A + BK_f")
    ax3.set_ylabel(f"area (axis {a}, m^2/s)")
    ax3b.set_ylabel("facets of X_f (triangles, dotted)")
    ax3.set_title("size and complexity against K_f")
    ax3.legend(fontsize=6)
    ax3.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(_save(fig, out / "tune_terminal.png", plt))

    # the Pareto choice: Z area against closed-loop cost, X_N area as colour
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    ok = [i for i, r in enumerate(rows) if r["status"] == "ok" and r["modified_cost_mean"] is not None]
    if ok:
        sc_ = ax.scatter([rows[i][f"Z_area_{a}"] for i in ok], [rows[i]["modified_cost_mean"] for i in ok],
                         c=[rows[i][f"XN_area_{a}"] for i in ok], cmap="viridis", s=40)
        fig.colorbar(sc_, ax=ax, label=f"area of X_N_bar (axis {a})")
        par = [i for i in result.pareto]
        ax.scatter([rows[i][f"Z_area_{a}"] for i in par], [rows[i]["modified_cost_mean"] for i in par],
                   s=140, facecolors="none", edgecolors="red", label="Pareto-best")
        for i in ok:
            ax.annotate(f"#{rows[i]['combination']}", (rows[i][f"Z_area_{a}"], rows[i]["modified_cost_mean"]),
                        fontsize=6)
        ax.set_xscale("log")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no feasible combination", ha="center", transform=ax.transAxes)
    ax.set_xlabel(f"area of Z (axis {a})")
    ax.set_ylabel("closed-loop cost, ModifiedTubeMPC (mean)")
    ax.set_title("trade-off: tube size against cost")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(_save(fig, out / "tune_pareto.png", plt))
    return paths


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

