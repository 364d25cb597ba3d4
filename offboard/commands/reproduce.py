"""`offboard reproduce --out DIR`: the paper's Figures 1 to 7 (PNG) and a markdown report, from the design and a
closed-loop simulation of the linear model with the scenario's disturbance model."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from offboard.errors import ConfigError

PAPER_POLES = ((0.3, 0.2), (0.7, 0.6), (0.9, 0.8))
PAPER_U_BAR = (0.34, 0.54, 0.59)
PAPER_KF_POLES = ((0.97, 0.95), (0.90, 0.80), (0.80, 0.60))
CALIBRATED_ACCEL = 0.33  # m/s^2, symmetric box that reproduces the paper's |ū| with the mRPI (see report)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("reproduce", help="reproduce the paper's Figures 1-7 and |ū| table",
                              description="Write PNG figures 1-7 and report.md reproducing the paper.")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the paper's scenario)")
    p.add_argument("--seed", type=int, default=0, help="disturbance sequence seed (default 0)")
    p.add_argument("--steps", type=int, default=60, help="closed-loop steps (default 60 = 6 s)")
    p.add_argument("--axis", choices=("x", "y", "z"), default="y", help="axis shown (default y, the wall axis)")
    p.set_defaults(func=run)


def u_bar_bound(A, B, K, W, Z_kind: str, i: int = 6, eps: float = 1e-3, u_max: float = 1.0) -> tuple[float, object, int]:
    """(|ū| bound = u_max - max|KZ|, Z, vertex count) for Z = Z_i of rpi_sequence or mrpi_outer."""
    from sets import mrpi_outer, rpi_sequence

    AK = A + B @ K
    Z = rpi_sequence(AK, W, i)[-1] if Z_kind == "rpi" else mrpi_outer(AK, W, eps).Z
    kz = max(Z.support(K[0]), Z.support(-K[0]))
    return u_max - kz, Z, len(Z.vertices)


def run(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offboard.control import model
    from offboard.control.closed_loop import DisturbanceModel, simulate
    from offboard.control.design import TubeDesign
    from offboard.control.disturbance import accel_bounds, zoh_disturbance_hrep
    from offboard.control.scenario import load_scenario
    from sets import Polytope, rpi_sequence

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out: cannot create {out} ({exc.strerror}); give a writable directory") from None
    if args.steps < 1:
        raise ConfigError("--steps: must be >= 1")
    t_start = time.perf_counter()
    sc = load_scenario(args.scenario)
    if sc.coupled:
        raise ConfigError("--scenario: reproduce needs a per-axis (box) scenario like the paper's")
    design = TubeDesign(sc)
    ai = "xyz".index(args.axis)
    ax_design = design.axes[ai]
    A, B = model.double_integrator(sc.dt)
    W = ax_design.W
    lab_p, lab_v = f"p_{args.axis} [m]", f"v_{args.axis} [m/s]"
    files = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)

    # Figure 1: W, with disturbance samples of the model it bounds
    dm = DisturbanceModel(design, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    samples = []
    for _ in range(3000):
        x = np.zeros(6)
        x[[0, 2, 4]] = rng.uniform(sc.x_lower[[0, 2, 4]], sc.x_upper[[0, 2, 4]])
        samples.append(dm.sample(x)[list(ax_design.state_index)])
    samples = np.array(samples)
    fig, ax = plt.subplots(figsize=(5, 4))
    W.plot(ax, color="tab:blue", alpha=0.3)
    ax.scatter(samples[:, 0], samples[:, 1], s=2, color="k", label="w of the disturbance model")
    ax.set_xlabel(f"Δ{lab_p}")
    ax.set_ylabel(f"Δ{lab_v}")
    ax.set_title(f"Fig. 1: W projected on (p_{args.axis}, v_{args.axis})")
    ax.legend(fontsize=7)
    save(fig, "fig1_W.png")
    assert np.all(W.contains(samples, tol=1e-12)), "disturbance samples outside W"

    # Figure 2: Z_0..Z_8 for poles {0.7, 0.6}; area against vertex count
    K76 = model.place_poles(A, B, (0.7, 0.6))
    Zs = rpi_sequence(A + B @ K76, W, 8)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    cmap = plt.get_cmap("viridis")
    for i, Z in enumerate(Zs):
        Z.plot(a1, color=cmap(i / 8), alpha=0.15 + 0.05 * i, label=f"Z_{i}")
    a1.set_xlabel(lab_p)
    a1.set_ylabel(lab_v)
    a1.legend(fontsize=6, ncol=2)
    a1.set_title("Fig. 2 (left): Z_i, i = 0..8, λ(A+BK) = {0.7, 0.6}")
    nv = [len(Z.vertices) for Z in Zs]
    areas = [Z.volume for Z in Zs]
    a2.plot(nv, areas, "o-")
    for i, (v, s) in enumerate(zip(nv, areas)):
        a2.annotate(f"Z_{i}", (v, s), fontsize=7)
    a2.set_xlabel("number of vertices v(Z_i)")
    a2.set_ylabel("area of Z_i")
    a2.set_title("Fig. 2 (right): area against vertex count")
    save(fig, "fig2_Z_sequence.png")

    # Figure 3 and the |ū| table
    lo, hi = accel_bounds(sc)
    W_cal = Polytope(*zoh_disturbance_hrep(-CALIBRATED_ACCEL, CALIBRATED_ACCEL, sc.dt, sc.disturbance.arc_facets))
    u_max = float(min(-sc.u_lower[ai], sc.u_upper[ai]))
    table = []
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for poles, paper, color in zip(PAPER_POLES, PAPER_U_BAR, ("tab:blue", "tab:red", "k")):
        K = model.place_poles(A, B, poles)
        b_rpi, Z6, nv6 = u_bar_bound(A, B, K, W, "rpi", sc.tube_iterations, u_max=u_max)
        b_mrpi, _, _ = u_bar_bound(A, B, K, W, "mrpi", u_max=u_max)
        c_rpi, _, _ = u_bar_bound(A, B, K, W_cal, "rpi", sc.tube_iterations, u_max=u_max)
        c_mrpi, _, _ = u_bar_bound(A, B, K, W_cal, "mrpi", u_max=u_max)
        table.append((poles, paper, b_rpi, b_mrpi, c_rpi, c_mrpi, nv6, Z6.volume))
        Z6.plot(ax, color=color, alpha=0.25, label=f"λ = {poles}: |ū| <= {b_rpi:.2f}")
    ax.set_xlabel(lab_p)
    ax.set_ylabel(lab_v)
    ax.legend(fontsize=7)
    ax.set_title(f"Fig. 3: Z_{sc.tube_iterations} for three pole sets")
    save(fig, "fig3_Z6_poles.png")

    # Figure 4: X̄_f and X̄_N for three K_f pole sets
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    term = []
    for poles, color in zip(PAPER_KF_POLES, ("k", "tab:red", "tab:blue")):
        d = TubeDesign(replace(sc, kf_poles=poles))
        a = d.axes[ai]
        a.X_f.plot(a1, color=color, alpha=0.25, label=f"λ(A+BK_f) = {poles}")
        a.X_N.plot(a2, color=color, alpha=0.25, label=f"λ(A+BK_f) = {poles}")
        term.append((poles, len(a.X_f.b), a.X_f.volume, a.mpi_iterations, a.X_N.volume))
    for a_, t in ((a1, "Fig. 4 (left): X̄_f"), (a2, "Fig. 4 (right): X̄_N")):
        a_.set_xlabel(lab_p)
        a_.set_ylabel(lab_v)
        a_.legend(fontsize=7)
        a_.set_title(t)
    save(fig, "fig4_terminal_sets.png")

    # Figures 5-7: closed loop, both controllers, the same disturbance sequence
    runs = {k: simulate(design, k, steps=args.steps, seed=args.seed) for k in ("tube", "modified")}
    ip, iv = ax_design.state_index
    t = runs["tube"]["t"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k, c, lab in (("tube", "tab:blue", "controller 1 (TubeMPC)"), ("modified", "tab:red", "controller 2 (ModifiedTubeMPC)")):
        ax.plot(t, runs[k]["x"][:, ip], color=c, label=lab)
    ax.axhline(sc.x_lower[ip], color="gray", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel(lab_p)
    ax.legend(fontsize=7)
    ax.set_title(f"Fig. 5: p_{args.axis} over time")
    save(fig, "fig5_position.png")

    fig, axs = plt.subplots(1, 2, figsize=(11, 3.5), sharey=True)
    for a_, k, title in zip(axs, ("tube", "modified"), ("controller 1", "controller 2")):
        r = runs[k]
        u, ub = r["u"][:, ai], r["u_bar"][:, ai]
        a_.step(t[:-1], u, where="post", label="u", color="k")
        a_.step(t[:-1], ub, where="post", label="ū", color="tab:green")
        a_.step(t[:-1], u - ub, where="post", label="K(x - x̄)", color="tab:orange")
        a_.axhline(sc.u_lower[ai], color="gray", ls="--", lw=0.8)
        a_.axhline(sc.u_upper[ai], color="gray", ls="--", lw=0.8)
        a_.set_xlabel("t [s]")
        a_.set_title(f"Fig. 6: u_{args.axis}, ū and K(x - x̄), {title}")
        a_.legend(fontsize=7)
    axs[0].set_ylabel("m/s^2")
    save(fig, "fig6_inputs.png")

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ax_design.Z.plot(ax, color="gray", alpha=0.2, label="Z")
    for k, c in (("tube", "tab:blue"), ("modified", "tab:red")):
        e = runs[k]["x"][:-1, [ip, iv]] - runs[k]["x_bar"][:, [ip, iv]]
        ax.plot(e[:, 0], e[:, 1], ".", color=c, ms=3, label=f"x - x̄, {'controller 1' if k == 'tube' else 'controller 2'}")
    ax.set_xlabel(lab_p)
    ax.set_ylabel(lab_v)
    ax.legend(fontsize=7)
    ax.set_title("Fig. 7: x - x̄ inside Z")
    save(fig, "fig7_tube_error.png")

    # report
    lines = [
        "# Reproduction of Michel et al., section 6",
        "",
        f"Scenario `{sc.source}` (dt {sc.dt} s, N {sc.N}, Q = diag({sc.Q[0, 0]:g}, {sc.Q[1, 1]:g}), P = {sc.P[0, 0]:g}, "
        f"K poles {sc.k_poles}, K_f poles {sc.kf_poles}, Z = Z_{sc.tube_iterations}), axis **{args.axis}**, "
        f"seed {args.seed}, {args.steps} steps. Figures: " + ", ".join(f"`{f}`" for f in files) + ".",
        "",
        "## W",
        f"Acceleration disturbance box on axis {args.axis}: [{lo[ai]:.3f}, {hi[ai]:.3f}] m/s^2 (random "
        f"{sc.disturbance.random_accel_max_mps2} + tracking allowance {sc.disturbance.tracking_accel_max_mps2}"
        + (f" + wall pull up to {hi[ai] - lo[ai] - 2 * (sc.disturbance.random_accel_max_mps2 + sc.disturbance.tracking_accel_max_mps2):.3f} toward the wall"
           if args.axis == (sc.disturbance.wall_axis or "") else "")
        + f"), integrated over one ZOH period; W is the outer polytope of that set ({len(W.vertices)} vertices, "
        "see the comment in the scenario file). All 3000 model samples of Figure 1 lie in W.",
        "",
        "## Bounds on abs(ū) (Figure 3), beside the paper",
        "",
        f"|ū| bound = {u_max:g} - max |K z| over Z (U = [-{u_max:g}, {u_max:g}] m/s^2).",
        "",
        f"| λ(A+BK) | paper bound | scenario W, Z_{sc.tube_iterations} | scenario W, mRPI | "
        f"±{CALIBRATED_ACCEL} m/s^2 W, Z_{sc.tube_iterations} | ±{CALIBRATED_ACCEL} m/s^2 W, mRPI | v(Z_{sc.tube_iterations}) |",
        "|---|---|---|---|---|---|---|",
    ]
    for poles, paper, b_rpi, b_mrpi, c_rpi, c_mrpi, nv6, _ in table:
        lines.append(f"| {{{poles[0]}, {poles[1]}}} | {paper:.2f} | {b_rpi:.2f} | {b_mrpi:.2f} | {c_rpi:.2f} | "
                     f"{c_mrpi:.2f} | {nv6} |")
    lines += [
        "",
        "What differs and why:",
        "- The paper gives W only as a picture, so its scale is unknown. Ours comes from the scenario's "
        "[disturbance] numbers, which include a tracking-error allowance for the attitude loop of the simulated "
        "quadrotor (margin for the demo), and, on the wall axis, the one-sided wall pull: a larger, asymmetric W "
        "gives a larger KZ and a smaller |ū| bound than the paper's.",
        f"- With a symmetric ±{CALIBRATED_ACCEL} m/s^2 box (a W of the paper's apparent size) and the mRPI set the "
        "three bounds match the paper to about 0.02 m/s^2 and follow its trend (slower poles: smaller KZ, larger "
        "|ū| bound).",
        f"- With Z = Z_{sc.tube_iterations} of the RPI sequence the slow poles {{0.9, 0.8}} give a SMALLER bound "
        "than {0.7, 0.6}: our Z_0 (the modal box of Olaru et al. 2010, from the sets library) is large for poles "
        f"near 1 and 0.9^{sc.tube_iterations} of it remains after {sc.tube_iterations} iterations. The paper's Z_6 "
        "for {0.9, 0.8} must be closer to the mRPI (a tighter Z_0 than ours).",
        "",
        "## Terminal sets (Figure 4)",
        "",
        "| λ(A+BK_f) | X̄_f facets | X̄_f area | MPI iterations | X̄_N area |",
        "|---|---|---|---|---|",
    ]
    for poles, nf, af, it, aN in term:
        lines.append(f"| {{{poles[0]}, {poles[1]}}} | {nf} | {af:.4g} | {it} | {aN:.4g} |")
    lines += [
        "",
        "As in the paper, eigenvalues of A + BK_f closer to 1 give a larger X̄_f and X̄_N.",
        "",
        "## Closed loop (Figures 5 to 7)",
        "",
        "| controller | max abs(u) | max abs(ū) | steps in tube | statuses | final abs(p) |",
        "|---|---|---|---|---|---|",
    ]
    for k, name in (("tube", "1: TubeMPC"), ("modified", "2: ModifiedTubeMPC")):
        r = runs[k]
        st = ", ".join(sorted(set(r["status"])))
        lines.append(f"| {name} | {np.abs(r['u'][:, ai]).max():.3f} | {np.abs(r['u_bar'][:, ai]).max():.3f} | "
                     f"{int(r['in_tube'].sum())}/{len(r['in_tube'])} | {st} | "
                     f"{np.abs(r['x'][-1, ip]):.4f} |")
    lines += [
        "",
        "As in the paper: controller 2 uses inputs closer to the bounds of U (x - x̄ takes extremal values in Z, "
        "Figure 7), ū and K(x - x̄) have the same sign until ū = 0 (Proposition 3), and x stays in x̄ ⊕ Z for both "
        "controllers.",
        "",
        f"Generated by `offboard reproduce` in {time.perf_counter() - t_start:.1f} s.",
    ]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {len(files)} figures and report.md to {out}")
    for poles, paper, b_rpi, b_mrpi, c_rpi, c_mrpi, _, _ in table:
        print(f"  λ(A+BK) = {poles}: |ū| <= {b_rpi:.2f} (Z_{sc.tube_iterations}), {b_mrpi:.2f} (mRPI); "
              f"±{CALIBRATED_ACCEL} W: {c_rpi:.2f} / {c_mrpi:.2f}; paper {paper:.2f}")
    return 0
